"""Table 1 on held-out training sequences: every requested predictor, one row each.

    python benchmarks/accuracy.py [--predictors cv grip s2tnet] [--checkpoint NAME=PATH ...]
                                  [--data-dir DIR] [--stride 1] [--json OUT]

The held-out sequences are ``s2t_gym.data.splits.VALIDATION_FILES`` (whole files that
held-out training runs leave out). A predictor joins the table once it is registered and its
weights load (shipped weights by default, or ``--checkpoint``); one that cannot be built is
listed with the reason instead of a row, and the command then exits with code 1.

The default shipped weights are trained on all 53 files, held-out ones included; each
learned predictor also ships ``heldout`` weights that never saw them (``--checkpoint
s2tnet=heldout``). Checkpoints name the files they were trained on: a learned predictor whose
weights saw a held-out file, or whose checkpoint does not say (older ones), gets a warning
and its row is marked, since only held-out weights give a fair row here.

A second table splits each row by how many of the 6 history frames an agent was seen in
(1, 2-5, all 6): each group's ADE per category and its share of WSADE / WSFDE (the shares
add up to the row). Agents seen once have no velocity to extrapolate; they weigh far more in
WSADE than their number of pairs suggests.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

from s2t_gym.atomic import write_json_atomic
from s2t_gym.cli.common import format_counts, format_table, positive_int
from s2t_gym.data.splits import VALIDATION_FILES
from s2t_gym.evaluation import evaluate
from s2t_gym.metrics import DisplacementMetrics
from s2t_gym.predictors import make_predictor
from s2t_gym.predictors.learned import LearnedPredictor

# The scripts run as files (python benchmarks/NAME.py) or as modules (python -m).
sys.path.insert(0, str(Path(__file__).resolve().parent))
from machine import machine  # noqa: E402

DEFAULT_JSON = Path(__file__).parent / "results" / "accuracy.json"
FRAME_GROUPS = {"1": (1, 1), "2-5": (2, 5), "6": (6, 6)}
"""Groups of agents by the number of history frames they were seen in: (fewest, most)."""


class FramesSeenMetrics(DisplacementMetrics):
    """The official metric, and the same once more per ``FRAME_GROUPS`` group of agents."""

    def __init__(self) -> None:
        super().__init__()
        self.groups = {name: DisplacementMetrics() for name in FRAME_GROUPS}

    def update_scenes(self, prediction: np.ndarray, scenes: Any) -> dict[str, float]:
        frames = scenes.history_mask.sum(axis=2)  # (B, N)
        for name, (fewest, most) in FRAME_GROUPS.items():
            in_group = scenes.considered & (frames >= fewest) & (frames <= most)
            self.groups[name].update(
                prediction, scenes.future, scenes.future_mask, scenes.future_category, in_group
            )
        return super().update_scenes(prediction, scenes)

    def group_rows(self) -> dict[str, dict[str, float]]:
        """Per group: ADE/FDE per category, scored pairs, and its share of WSADE / WSFDE."""
        rows = {}
        for name, group in self.groups.items():
            result, share = group.result(), group.share_of(self)
            rows[name] = {
                **{k: v for k, v in result.items() if k[:2] != "WS" and k != "windows"},
                "share_WSADE": share["WSADE"],
                "share_WSFDE": share["WSFDE"],
            }
        return rows


def format_group_table(rows: dict[str, dict[str, dict[str, float]]]) -> str:
    """One line per predictor and group of frames seen."""
    columns = ("ADEv", "ADEp", "ADEb", "share_WSADE", "share_WSFDE")
    width = max(len("predictor"), *(len(name) for name in rows))
    lines = [
        f"{'predictor':<{width}} {'seen':>5} {'pairs':>6} "
        + " ".join(f"{c.replace('share_', 'of '):>8}" for c in columns)
    ]
    for name, groups in rows.items():
        for group, row in groups.items():
            pairs = sum(row[f"count_ADE{c}"] for c in "vpb")
            values = " ".join(f"{row[c]:>8.4f}" for c in columns)
            lines.append(f"{name:<{width}} {group:>5} {pairs:>6d} {values}")
    return "\n".join(lines)


def _checkpoints(pairs: list[str]) -> dict[str, str]:
    out = {}
    for pair in pairs:
        name, sep, path = pair.partition("=")
        if not sep or not name or not path:
            raise SystemExit(f"accuracy.py: error: --checkpoint expects NAME=PATH, got {pair!r}")
        out[name] = path
    return out


def held_out_files_seen(predictor: LearnedPredictor) -> int | None:
    """How many ``VALIDATION_FILES`` the predictor's weights were trained on; None: unknown."""
    if predictor.train_files is None:
        return None
    return len(set(predictor.train_files) & set(VALIDATION_FILES))


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--predictors", nargs="+", default=["cv"], metavar="NAME")
    parser.add_argument("--checkpoint", nargs="*", default=[], metavar="NAME=PATH")
    parser.add_argument("--data-dir", default=None, help="default: $S2T_APOLLOSCAPE_DIR")
    parser.add_argument("--stride", type=positive_int, default=1)
    parser.add_argument("--json", type=Path, default=DEFAULT_JSON)
    args = parser.parse_args()
    checkpoints = _checkpoints(args.checkpoint)

    rows, seconds, unavailable, seen_files, frame_rows = {}, {}, {}, {}, {}
    for name in args.predictors:
        try:
            predictor = make_predictor(name, checkpoints.get(name))
        except (ValueError, OSError) as error:
            unavailable[name] = str(error).splitlines()[0]
            continue
        if isinstance(predictor, LearnedPredictor):
            seen = seen_files[name] = held_out_files_seen(predictor)
            if seen is None:  # where the files are known, evaluate() warns of those seen
                print(
                    f"warning: {name}'s checkpoint does not say which files it was trained "
                    f"on; pass --checkpoint {name}=heldout (or other held-out weights) for a "
                    "fair row",
                    file=sys.stderr,
                )
        start = time.perf_counter()
        metrics = evaluate(
            predictor,
            split="validation",
            data_dir=args.data_dir,
            stride=args.stride,
            batched=True,
            progress=False,
            metrics=FramesSeenMetrics(),
        )
        seconds[name] = time.perf_counter() - start
        rows[name] = metrics.result()
        frame_rows[name] = metrics.group_rows()

    print(f"Held-out sequences: {len(VALIDATION_FILES)} files, stride {args.stride}; {machine()}")
    if rows:
        unfair = {n for n, seen in seen_files.items() if seen != 0}
        print(
            format_table({f"{n} (not held out)" if n in unfair else n: r for n, r in rows.items()})
        )
        for name, result in rows.items():
            print(f"{name}: {format_counts(result)}; {seconds[name]:.1f} s")
        print("\nBy history frames seen (share: the group's part of WSADE / WSFDE):")
        print(format_group_table(frame_rows))
    for name, reason in unavailable.items():
        print(f"{name}: not available ({reason})", file=sys.stderr)
    args.json.parent.mkdir(parents=True, exist_ok=True)
    write_json_atomic(
        args.json,
        {
            "split": "validation",
            "files": list(VALIDATION_FILES),
            "stride": args.stride,
            "machine": machine(),
            "results": {
                name: {
                    **result,
                    "seconds": seconds[name],
                    "checkpoint": checkpoints.get(name),
                    "held_out_files_seen": seen_files.get(name, 0),
                    "by_frames_seen": frame_rows[name],
                }
                for name, result in rows.items()
            },
            "unavailable": unavailable,
        },
    )
    return 1 if unavailable else 0


if __name__ == "__main__":
    sys.exit(main())
