"""S2TNet speed on this machine: inference throughput and latency, FLOPs, training step.

Usage: python benchmarks/s2tnet_speed.py [--data-dir DIR] [--checkpoint PT] [--threads N]
                                        [--rotations K ...] [--max-windows N] [--compile]
                                        [--json OUT]

Windows are the held-out files' (``VALIDATION_FILES``, stride 1), padded per batch.
Figures, each for every count of test-time rotations in ``--rotations`` (default: 1 and the
checkpoint's own, the shipped default):

* throughput at batch 64 (windows per second over every held-out window);
* latency at batch 1 (median milliseconds per window over 100 windows);
* FLOPs per window (``torch.utils.flop_counter``) and the achieved fraction of the rate of a
  1024 x 1024 float32 matmul measured in the same run;
* one training step at batch 64 of the checkpoint's recipe (its turns and removed agents,
  forward with the detached rollout, the category-weighted loss, backward, clipping, fused
  Adam; ``TrainConfig``'s defaults where the checkpoint records no recipe).

``--compile`` adds the same throughput and latency through ``S2TNetPredictor.compile()``
(``torch.compile``), after a warm-up pass whose wall time (compiling included) is reported,
and the largest difference between compiled and eager predictions over every window.
"""

from __future__ import annotations

import argparse
import copy
import datetime
import math
import os
import statistics
import sys
import time
from pathlib import Path

import numpy as np
import torch
from torch.utils.flop_counter import FlopCounterMode

from s2t_gym.atomic import write_json_atomic
from s2t_gym.cli.common import positive_int
from s2t_gym.data.apolloscape import load_windows, select_files
from s2t_gym.data.splits import VALIDATION_FILES
from s2t_gym.predictors.s2tnet import S2TNetPredictor
from s2t_gym.training import (
    Recipe,
    TrainConfig,
    WindowSet,
    augmented,
    category_weights,
    make_optimizer,
    optimizer_step,
)

# The scripts run as files (python benchmarks/NAME.py) or as modules (python -m).
sys.path.insert(0, str(Path(__file__).resolve().parent))
from machine import machine  # noqa: E402

DEFAULT_JSON = Path(__file__).parent / "results" / "s2tnet_speed.json"
PUBLIC = {"windows_per_s_b64": 5.0, "ms_per_window_b1": 321.0, "train_step_s_b64": 9.5}


def matmul_rate(repeats: int = 20) -> float:
    """Best GFLOP/s of a 1024 x 1024 float32 matmul."""
    a, b = torch.randn(1024, 1024), torch.randn(1024, 1024)
    best = math.inf
    for _ in range(repeats):
        start = time.perf_counter()
        a @ b
        best = min(best, time.perf_counter() - start)
    return 2 * 1024**3 / best / 1e9


def batches(windows: WindowSet, size: int) -> list[dict[str, torch.Tensor]]:
    order = np.argsort(windows.width, kind="stable")
    return [windows.batch(order[i : i + size]) for i in range(0, order.size, size)]


def throughput(predictor: S2TNetPredictor, data: list[dict[str, torch.Tensor]]) -> float:
    count = sum(b["history"].shape[0] for b in data)
    predictor.predict_tensors(data[0]["history"], data[0]["history_mask"], data[0]["category"])
    start = time.perf_counter()
    for b in data:
        predictor.predict_tensors(b["history"], b["history_mask"], b["category"])
    return count / (time.perf_counter() - start)


def latency(predictor: S2TNetPredictor, windows: WindowSet, count: int = 100) -> float:
    picks = np.linspace(0, windows.size - 1, count).astype(int)
    times = []
    for i in picks:
        b = windows.batch(np.array([i]))
        start = time.perf_counter()
        predictor.predict_tensors(b["history"], b["history_mask"], b["category"])
        times.append(time.perf_counter() - start)
    return 1e3 * statistics.median(times)


def flops_per_window(predictor: S2TNetPredictor, data: list[dict[str, torch.Tensor]]) -> float:
    counter = FlopCounterMode(display=False)
    count = 0
    with counter:
        for b in data:
            predictor.predict_tensors(b["history"], b["history_mask"], b["category"])
            count += b["history"].shape[0]
    return counter.get_total_flops() / count


def train_step(
    predictor: S2TNetPredictor,
    windows: WindowSet,
    data: list[dict[str, torch.Tensor]],
    config: TrainConfig,
) -> float:
    """Mean seconds of a recipe step on a copy of the model, over batches 3 to 12 (the
    first two warm up; fewer batches than 3 are all timed)."""
    model = copy.deepcopy(predictor.model)
    optimizer = make_optimizer(model, config)
    weights = category_weights(windows.windows)
    generator = torch.Generator().manual_seed(0)
    times = []
    for b in data[:12]:
        start = time.perf_counter()
        optimizer_step(model, optimizer, augmented(b, generator, config), config, weights, 1e-4)
        times.append(time.perf_counter() - start)
    return statistics.mean(times[2:] or times)


def recipe_config(checkpoint: str | None) -> TrainConfig:
    """The training settings ``checkpoint`` records; the defaults where it records none."""
    try:
        return Recipe.of("s2tnet", checkpoint).train_config
    except (FileNotFoundError, ValueError):
        return TrainConfig()


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--data-dir", default=os.environ.get("S2T_APOLLOSCAPE_DIR"))
    parser.add_argument("--checkpoint", default=None, help="weights (default: shipped/untrained)")
    parser.add_argument("--threads", type=positive_int, default=os.cpu_count())
    parser.add_argument("--max-windows", type=positive_int, default=None, help="a quick check")
    parser.add_argument("--compile", action="store_true", help="also time torch.compile")
    parser.add_argument("--json", type=Path, default=DEFAULT_JSON)
    parser.add_argument(
        "--rotations",
        type=positive_int,
        nargs="+",
        default=None,
        metavar="K",
        help="test-time rotation counts to time (default: 1 and the checkpoint's)",
    )
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    scenes = load_windows(select_files(args.data_dir, VALIDATION_FILES))
    if args.max_windows:
        scenes = scenes[np.arange(min(args.max_windows, scenes.batch_size))]
    windows = WindowSet(scenes)
    try:
        base = S2TNetPredictor.load(args.checkpoint)
    except FileNotFoundError as error:
        if args.checkpoint is not None:
            raise SystemExit(f"s2tnet_speed.py: {error}") from error
        base = S2TNetPredictor()  # no shipped weights: the speed of an untrained model
    counts = sorted(set(args.rotations or (1, base.test_rotations)))
    data64 = batches(windows, 64)
    rate = matmul_rate()
    results: dict[str, object] = {
        "machine": machine(),
        "date": datetime.date.today().isoformat(),
        "torch": torch.__version__,
        "threads": args.threads,
        "load_average": os.getloadavg()[0],
        "windows": windows.size,
        "checkpoint": args.checkpoint,
        "trained": base.train_files is not None,
        "parameters": sum(p.numel() for p in base.model.parameters()),
        "matmul_gflops": rate,
    }
    with torch.inference_mode():
        for rotations in counts:
            predictor = S2TNetPredictor(base.config, base.model, test_rotations=rotations)
            speed = throughput(predictor, data64)
            flops = flops_per_window(predictor, data64)
            results[f"rotations_{rotations}"] = {
                "windows_per_s_b64": speed,
                "ms_per_window_b1": latency(predictor, windows),
                "flops_per_window": flops,
                "fraction_of_matmul_rate_b64": speed * flops / (rate * 1e9),
            }
            if args.compile:
                compiled = S2TNetPredictor(base.config, base.model, rotations).compile()
                start = time.perf_counter()
                throughput(compiled, data64)
                latency(compiled, windows, count=5)
                warm_up = time.perf_counter() - start
                speed = throughput(compiled, data64)
                inputs = [(b["history"], b["history_mask"], b["category"]) for b in data64]
                difference = max(
                    (compiled.predict_tensors(*x) - predictor.predict_tensors(*x))
                    .abs()
                    .max()
                    .item()
                    for x in inputs
                )
                results[f"rotations_{rotations}_compiled"] = {
                    "warm_up_s": warm_up,
                    "max_abs_difference_to_eager_m": difference,
                    "windows_per_s_b64": speed,
                    "ms_per_window_b1": latency(compiled, windows),
                    "flops_per_window": flops,
                    "fraction_of_matmul_rate_b64": speed * flops / (rate * 1e9),
                }
    results["train_step_s_b64"] = train_step(base, windows, data64, recipe_config(args.checkpoint))
    rows = [
        ("parameters", f"{results['parameters']:,}", "222,210 trained"),
        ("1024^2 matmul GFLOP/s", f"{rate:.1f}", ""),
    ]
    for compiled in ("", "_compiled"):
        for rotations in counts:
            r = results.get(f"rotations_{rotations}{compiled}")
            if r is None:
                continue
            label = f"{rotations} rot." + (", compiled" if compiled else "")
            if "warm_up_s" in r:
                rows.append((f"warm-up s (compiling), {label}", f"{r['warm_up_s']:.0f}", ""))
                difference = f"{r['max_abs_difference_to_eager_m']:.1e}"
                rows.append((f"max abs difference to eager (m), {label}", difference, ""))
            rows += [
                (
                    f"windows/s, batch 64, {label}",
                    f"{r['windows_per_s_b64']:.1f}",
                    f"{PUBLIC['windows_per_s_b64']} ({r['windows_per_s_b64'] / 5.0:.0f}x)",
                ),
                (
                    f"ms/window, batch 1, {label}",
                    f"{r['ms_per_window_b1']:.1f}",
                    f"{PUBLIC['ms_per_window_b1']:.0f}",
                ),
                (f"MFLOP/window, {label}", f"{r['flops_per_window'] / 1e6:.1f}", "1670"),
                (
                    f"fraction of matmul rate, {label}",
                    f"{r['fraction_of_matmul_rate_b64']:.3f}",
                    "",
                ),
            ]
    rows.append(
        (
            "train step s, batch 64",
            f"{results['train_step_s_b64']:.2f}",
            f"{PUBLIC['train_step_s_b64']}",
        )
    )
    print("| measure | s2t_gym | public code |\n| --- | --- | --- |")
    for name, ours, public in rows:
        print(f"| {name} | {ours} | {public} |")
    print(f"machine: {results['machine']}, load average {results['load_average']:.1f}")
    args.json.parent.mkdir(parents=True, exist_ok=True)
    write_json_atomic(args.json, results)


if __name__ == "__main__":
    main()
