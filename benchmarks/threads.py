"""S2TNet's speed with 1 and with 2 torch threads in one process, interleaved.

Usage: python benchmarks/threads.py [--data-dir DIR] [--files 12] [--blocks 3] [--compile]
                                   [--json OUT]

What a user's single process does with the shipped held-out weights and recipe:

* a training step of the held-out recipe (its turns and removed agents, forward with the
  detached rollout, the category-weighted loss, backward, clipping, fused Adam) at the
  recipe's per-process batch and at the batch one process runs to keep its global batch;
* inference at batch 64 and at batch 1 (the predictive-feature wrapper's case) with the
  weights' own test-time rotations;
* with ``--compile``, the same inference through ``S2TNetPredictor.compile()``: one compiled
  copy per thread count, each compiled under its own count (inductor builds its kernels for
  the threads in force), after an untimed warm-up that includes the compiling.

Each measure alternates its thread counts in blocks (1, 2, 2, 1, repeated ``--blocks``
times), so that the machine's swings hit both alike; the table gives each count's median
block and the ratio of the medians. Windows: training from the first ``--files`` of the
recipe's training files, inference from the held-out files (``VALIDATION_FILES``).
"""

from __future__ import annotations

import argparse
import copy
import datetime
import os
import statistics
import sys
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
import torch

from s2t_gym.atomic import write_json_atomic
from s2t_gym.cli.common import positive_int
from s2t_gym.data.apolloscape import load_windows, select_files
from s2t_gym.data.splits import VALIDATION_FILES
from s2t_gym.predictors.s2tnet import S2TNetPredictor
from s2t_gym.training import (
    Recipe,
    WindowSet,
    augmented,
    category_weights,
    make_optimizer,
    noam_rate,
    optimizer_step,
)

# The scripts run as files (python benchmarks/NAME.py) or as modules (python -m).
sys.path.insert(0, str(Path(__file__).resolve().parent))
from machine import machine  # noqa: E402

DEFAULT_JSON = Path(__file__).parent / "results" / "threads.json"
THREADS = (1, 2)


def training_steps(
    recipe: Recipe, windows: WindowSet, batch_size: int, steps: int
) -> Callable[[], float]:
    """A block of ``steps`` recipe steps on a fresh model; returns seconds per step."""
    config = recipe.train_config
    weights = category_weights(windows.windows)
    generator = torch.Generator().manual_seed(0)
    order = windows.batches(batch_size, generator)
    if len(order) < steps:
        raise SystemExit(
            f"threads.py: the --files chosen give {windows.size} training windows, "
            f"{len(order)} batches of {batch_size}, and a block takes {steps}: use more files"
        )
    d_model = recipe.model_config.d_model

    def block() -> float:
        torch.manual_seed(0)
        model = S2TNetPredictor.model_class(recipe.model_config)
        optimizer = make_optimizer(model, config)
        start = time.perf_counter()
        for step, index in enumerate(order[:steps]):
            batch = augmented(windows.batch(index), generator, config)
            rate = noam_rate(step, config, d_model)
            optimizer_step(model, optimizer, batch, config, weights, rate)
        return (time.perf_counter() - start) / steps

    return block


def inference(
    predictor: S2TNetPredictor, windows: WindowSet, batch_size: int, count: int
) -> Callable[[], float]:
    """A block predicting ``count`` batches of ``batch_size``; returns ms per window."""
    picks = np.linspace(0, windows.size - batch_size, count).astype(int)
    data = [windows.batch(np.arange(i, i + batch_size)) for i in picks]

    def block() -> float:
        start = time.perf_counter()
        with torch.inference_mode():
            for b in data:
                predictor.predict_tensors(b["history"], b["history_mask"], b["category"])
        return 1e3 * (time.perf_counter() - start) / (count * batch_size)

    return block


def interleave(blocks: dict[int, Callable[[], float]], rounds: int) -> dict[int, list[float]]:
    """Run each thread count's block under it in the order 1, 2, 2, 1, ... after a warm-up."""
    times: dict[int, list[float]] = {n: [] for n in THREADS}
    for n in THREADS:
        torch.set_num_threads(n)
        blocks[n]()
    for _ in range(rounds):
        for n in THREADS + THREADS[::-1]:
            torch.set_num_threads(n)
            times[n].append(blocks[n]())
    return times


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--data-dir", default=os.environ.get("S2T_APOLLOSCAPE_DIR"))
    parser.add_argument("--files", type=positive_int, default=12, help="training files used")
    parser.add_argument("--blocks", type=positive_int, default=3, help="rounds of 1, 2, 2, 1")
    parser.add_argument("--compile", action="store_true", help="also time compiled inference")
    parser.add_argument("--json", type=Path, default=DEFAULT_JSON)
    args = parser.parse_args()

    recipe = Recipe.of("s2tnet", "heldout")
    predictor = S2TNetPredictor.load("heldout")
    train_windows = WindowSet(
        load_windows(select_files(args.data_dir, recipe.train_files[: args.files]))
    )
    held_out = WindowSet(load_windows(select_files(args.data_dir, VALIDATION_FILES)))
    per_process = recipe.train_config.batch_size
    rotations = predictor.test_rotations
    training = {
        f"training step, batch {per_process} (s)": training_steps(
            recipe, train_windows, per_process, 30
        ),
        f"training step, batch {per_process * recipe.processes} (s)": training_steps(
            recipe, train_windows, per_process * recipe.processes, 15
        ),
    }
    blocks = {name: dict.fromkeys(THREADS, block) for name, block in training.items()}
    # Compiled kernels are built for the thread count in force: one compiled copy per count.
    predictors = {"": dict.fromkeys(THREADS, predictor)}
    if args.compile:
        predictors[", compiled"] = {
            n: S2TNetPredictor(
                predictor.config, copy.deepcopy(predictor.model), test_rotations=rotations
            ).compile()
            for n in THREADS
        }
    for label, by_threads in predictors.items():
        for batch_size, count in ((64, 6), (1, 100)):
            name = f"inference, batch {batch_size}, {rotations} rotations{label} (ms per window)"
            blocks[name] = {
                n: inference(by_threads[n], held_out, batch_size, count) for n in THREADS
            }
    results: dict[str, object] = {
        "machine": machine(),
        "date": datetime.date.today().isoformat(),
        "torch": torch.__version__,
        "omp_wait_policy": os.environ.get("OMP_WAIT_POLICY"),
        "load_average_start": os.getloadavg()[0],
        "blocks": args.blocks,
        "measures": {},
    }
    print("| measure | 1 thread (median) | 2 threads (median) | 2 / 1 |")
    print("| --- | --- | --- | --- |")
    for name, by_threads in blocks.items():
        times = interleave(by_threads, args.blocks)
        medians = {n: statistics.median(t) for n, t in times.items()}
        results["measures"][name] = {"blocks": times, "medians": medians}
        print(
            f"| {name} | {medians[1]:.4g} | {medians[2]:.4g} | {medians[2] / medians[1]:.2f} |",
            flush=True,
        )
    results["load_average_end"] = os.getloadavg()[0]
    args.json.parent.mkdir(parents=True, exist_ok=True)
    write_json_atomic(args.json, results)
    print(f"wrote {args.json}")


if __name__ == "__main__":
    main()
