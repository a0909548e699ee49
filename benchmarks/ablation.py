"""The paper's Table 2 ablations of S2TNet, trained at a reduced budget, on held-out files.

Usage: python benchmarks/ablation.py [--data-dir DIR] [--steps 1000] [--rows 1 2 ...]
                                     [--seeds 2] [--jobs CPUS] [--out-dir runs/ablation]
                                     [--json OUT]

Every row trains the same recipe (``recipe`` below: the held-out recipe's peak rate of 1e-3
and right-angle rotations, its schedule scaled to ``--steps``) on the files outside
``VALIDATION_FILES`` and reports the best validated WSADE / WSFDE on those 8 files, beside
constant velocity. The full model (row 8) is trained with ``--seeds`` seeds, whose spread is
the noise against which the other rows read. Rows run ``--jobs`` at a time, one thread
each; an interrupted run resumes every row from its checkpoint in ``--out-dir``. The budget
is below the shipped recipe's: read the rows against each other and against row (8), not
against the paper's test-set numbers.
"""

from __future__ import annotations

import argparse
import dataclasses
import datetime
import math
import multiprocessing
import os
import sys
from pathlib import Path

import torch

from s2t_gym.atomic import write_json_atomic
from s2t_gym.cli.common import positive_int
from s2t_gym.data.apolloscape import load_windows, select_files, train_files
from s2t_gym.data.scenes import SceneBatch
from s2t_gym.data.splits import VALIDATION_FILES
from s2t_gym.metrics import DisplacementMetrics
from s2t_gym.predictors.constant_velocity import ConstantVelocity
from s2t_gym.predictors.s2tnet import S2TNetConfig
from s2t_gym.training import TrainConfig, train

# The scripts run as files (python benchmarks/NAME.py) or as modules (python -m).
sys.path.insert(0, str(Path(__file__).resolve().parent))
from machine import machine  # noqa: E402

RESULTS_DIR = Path(__file__).parent / "results"
# Table 2: row -> (description, config changes from the full model, paper's WSADE/WSFDE).
ROWS = {
    1: (
        "no SS, no TCN",
        {"spatial_attention": False, "temporal_convolution": False},
        (1.2300, 2.2949),
    ),
    2: ("no SS", {"spatial_attention": False}, (1.2189, 2.2570)),
    3: ("no TCN", {"temporal_convolution": False}, (1.2500, 2.3561)),
    4: ("no temporal encoder", {"temporal_encoder": False}, (1.2674, 2.4086)),
    5: ("FC sub-layers", {"sublayer": "fc"}, (1.1945, 2.2613)),
    6: ("coordinates only", {"features": "coordinates"}, (1.2170, 2.3036)),
    7: ("15 m neighbours", {"neighbour_radius": 15.0}, (1.2686, 2.3548)),
    8: ("full model", {}, (1.1679, 2.1798)),
}


FULL_MODEL = 8


def recipe(steps: int, seed: int) -> TrainConfig:
    """The held-out recipe's shape at ``steps`` steps: warm-up to 1e-3 over a quarter, 1/sqrt
    decay, a linear decay to zero over the last third, EMA weights, right-angle rotations."""
    warmup = max(steps // 4, 1)
    d_model = S2TNetConfig().d_model
    return TrainConfig(
        steps=steps,
        batch_size=32,
        warmup=warmup,
        # The Noam rate peaks at lr_scale / sqrt(d_model * warmup): 1e-3 here.
        lr_scale=1e-3 * math.sqrt(d_model * warmup),
        decay_steps=steps // 3,
        ema_decay=0.995,
        val_every=max(steps // 4, 1),
        checkpoint_every=50,
        rotation_step=90.0,
        seed=seed,
    )


# Each worker process reads the windows once (``load_worker_data``) for all its rows.
_worker_windows: dict[str, SceneBatch] = {}


def load_worker_data(data_dir: str | None) -> None:
    """Pool initializer: one thread, and the training and held-out windows of this worker."""
    torch.set_num_threads(1)
    files = [f for f in train_files(data_dir) if f.name not in VALIDATION_FILES]
    _worker_windows["train"] = load_windows(files)
    _worker_windows["held_out"] = load_windows(select_files(data_dir, VALIDATION_FILES))


def train_row(task: tuple[int, int, int, Path]) -> dict[str, object]:
    """Train one (row, seed) in this worker; its best validation scores."""
    row, seed, steps, out_dir = task
    name, changes, paper = ROWS[row]
    summary = train(
        "s2tnet",
        _worker_windows["train"],
        _worker_windows["held_out"],
        out_dir / f"row{row}_seed{seed}.pt",
        recipe(steps, seed),
        S2TNetConfig(**changes),
        resume=True,
        progress=False,
    )
    best = summary["best"]
    return {
        "row": row,
        "seed": seed,
        "name": name,
        "changes": changes,
        "WSADE": best["WSADE"],
        "WSFDE": best["WSFDE"],
        "best_step": summary["best_step"],
        "paper": paper,
        "seconds": summary["train_seconds"],
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--data-dir", default=os.environ.get("S2T_APOLLOSCAPE_DIR"))
    parser.add_argument("--steps", type=positive_int, default=1000)
    parser.add_argument("--rows", type=int, nargs="+", default=sorted(ROWS), choices=sorted(ROWS))
    parser.add_argument(
        "--seeds", type=positive_int, default=2, help="seeds of the full model (row 8)"
    )
    parser.add_argument(
        "--jobs", type=positive_int, default=os.cpu_count(), help="rows trained at once"
    )
    parser.add_argument("--out-dir", type=Path, default=Path("runs/ablation"))
    parser.add_argument(
        "--json", type=Path, default=None, help="default: results/ablation_<steps>.json"
    )
    args = parser.parse_args()
    args.json = args.json or RESULTS_DIR / f"ablation_{args.steps}.json"
    held_out = load_windows(select_files(args.data_dir, VALIDATION_FILES))
    cv = DisplacementMetrics()
    cv.update_scenes(ConstantVelocity().predict(held_out.observation()), held_out)
    tasks = [
        (row, seed, args.steps, args.out_dir)
        for row in sorted(set(args.rows))
        for seed in range(args.seeds if row == FULL_MODEL else 1)
    ]
    results: dict[str, object] = {
        "machine": machine(),
        "date": datetime.date.today().isoformat(),
        "recipe": dataclasses.asdict(recipe(args.steps, 0)),
        "cv": {k: cv.result()[k] for k in ("WSADE", "WSFDE")},
        "rows": {},
    }
    args.out_dir.mkdir(parents=True, exist_ok=True)
    args.json.parent.mkdir(parents=True, exist_ok=True)
    rows: dict[str, dict[str, object]] = {}
    context = multiprocessing.get_context("spawn")
    with context.Pool(
        min(args.jobs, len(tasks)), initializer=load_worker_data, initargs=(args.data_dir,)
    ) as pool:
        for done in pool.imap_unordered(train_row, tasks):
            key = f"{done['row']}" + (f" seed {done['seed']}" if done["seed"] else "")
            rows[key] = done
            print(f"row {key} ({done['name']}): WSADE {done['WSADE']:.4f}", flush=True)
            results["rows"] = dict(sorted(rows.items()))
            write_json_atomic(args.json, results)
    cv_scores = results["cv"]
    print("| row | model | WSADE | WSFDE | paper (test set) |\n| --- | --- | --- | --- | --- |")
    print(f"| - | constant velocity | {cv_scores['WSADE']:.4f} | {cv_scores['WSFDE']:.4f} | |")
    for r in (rows[key] for key in sorted(rows)):
        seed = f" (seed {r['seed']})" if r["seed"] else ""
        paper = r["paper"]
        print(
            f"| {r['row']} | {r['name']}{seed} | {r['WSADE']:.4f} | {r['WSFDE']:.4f} | "
            f"{paper[0]:.4f} / {paper[1]:.4f} |"
        )
    print(f"machine: {results['machine']}; {args.steps} steps of batch 32 per row")


if __name__ == "__main__":
    main()
