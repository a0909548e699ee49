"""Data loading speed: read, validate and window all training files, versus ``numpy.loadtxt``.

    python benchmarks/data_speed.py [--data-dir DIR] [--repeats 5] [--stride 1] [--json OUT]

Both sides read the same 53 files from disk in each repeat; the ratio is taken within a
repeat (so machine load hits both sides alike) and the median over repeats is reported.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path

import numpy as np

from s2t_gym.atomic import write_json_atomic
from s2t_gym.cli.common import positive_int
from s2t_gym.data import load_windows, read_sequence, train_files

# The scripts run as files (python benchmarks/NAME.py) or as modules (python -m).
sys.path.insert(0, str(Path(__file__).resolve().parent))
from machine import machine  # noqa: E402

DEFAULT_JSON = Path(__file__).parent / "results" / "data_speed.json"


def _seconds(work) -> float:
    start = time.perf_counter()
    work()
    return time.perf_counter() - start


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--data-dir", default=None, help="default: $S2T_APOLLOSCAPE_DIR")
    parser.add_argument("--repeats", type=positive_int, default=5)
    parser.add_argument("--stride", type=positive_int, default=1)
    parser.add_argument("--json", type=Path, default=DEFAULT_JSON)
    args = parser.parse_args()

    files = train_files(args.data_dir)
    windows = load_windows(files, args.stride)  # warm the file cache for both sides
    runs = []
    for _ in range(args.repeats):
        loadtxt = _seconds(lambda: [np.loadtxt(f, ndmin=2) for f in files])
        parse = _seconds(lambda: [read_sequence(f) for f in files])
        full = _seconds(lambda: load_windows(files, args.stride))
        runs.append({"loadtxt_s": loadtxt, "read_validate_s": parse, "load_windows_s": full})
    median = {key: statistics.median(r[key] for r in runs) for key in runs[0]}
    ratios = {
        "read_validate_over_loadtxt": statistics.median(
            r["read_validate_s"] / r["loadtxt_s"] for r in runs
        ),
        "load_windows_over_loadtxt": statistics.median(
            r["load_windows_s"] / r["loadtxt_s"] for r in runs
        ),
    }
    print(
        f"{len(files)} files, {windows.batch_size} windows (stride {args.stride}), "
        f"{args.repeats} repeats, medians; {machine()}"
    )
    print(f"{'step':<34} {'seconds':>8} {'x loadtxt':>10}")
    print(f"{'numpy.loadtxt':<34} {median['loadtxt_s']:>8.3f} {1.0:>10.2f}")
    print(
        f"{'read + validate':<34} {median['read_validate_s']:>8.3f} "
        f"{ratios['read_validate_over_loadtxt']:>10.2f}"
    )
    print(
        f"{'read + validate + window (all)':<34} {median['load_windows_s']:>8.3f} "
        f"{ratios['load_windows_over_loadtxt']:>10.2f}"
    )
    args.json.parent.mkdir(parents=True, exist_ok=True)
    write_json_atomic(
        args.json,
        {
            "files": len(files),
            "windows": windows.batch_size,
            "stride": args.stride,
            "repeats": args.repeats,
            "machine": machine(),
            **{f"median_{k}": v for k, v in median.items()},
            **{f"median_{k}": v for k, v in ratios.items()},
        },
    )


if __name__ == "__main__":
    main()
