"""The paper's Table 2 ablations of S2TNet, trained at a reduced budget, on held-out files.

Usage: python benchmarks/ablation.py [--data-dir DIR] [--steps 400] [--rows 1 2 ...]
                                     [--out-dir runs/ablation] [--json OUT]

Every row trains the same recipe (``TrainConfig`` below, one process) on the files outside
``VALIDATION_FILES`` and reports the best validated WSADE / WSFDE on those 8 files, beside
constant velocity. The budget is far below the shipped recipe's: read the rows against
each other and against row (8), not against the paper's test-set numbers.
"""

from __future__ import annotations

import argparse
import datetime
import os
import sys
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
from machine import machine  # noqa: E402

from s2t_gym.cli import write_json_atomic  # noqa: E402
from s2t_gym.data.apolloscape import load_windows, select_files, train_files  # noqa: E402
from s2t_gym.data.splits import VALIDATION_FILES  # noqa: E402
from s2t_gym.metrics import DisplacementMetrics  # noqa: E402
from s2t_gym.predictors.constant_velocity import ConstantVelocity  # noqa: E402
from s2t_gym.predictors.s2tnet import S2TNetConfig  # noqa: E402
from s2t_gym.training import TrainConfig, train  # noqa: E402

DEFAULT_JSON = Path(__file__).parent / "results" / "ablation.json"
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


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--data-dir", default=os.environ.get("S2T_APOLLOSCAPE_DIR"))
    parser.add_argument("--steps", type=int, default=400)
    parser.add_argument("--rows", type=int, nargs="+", default=sorted(ROWS), choices=sorted(ROWS))
    parser.add_argument("--out-dir", type=Path, default=Path("runs/ablation"))
    parser.add_argument("--threads", type=int, default=os.cpu_count())
    parser.add_argument("--json", type=Path, default=DEFAULT_JSON)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    files = [f for f in train_files(args.data_dir) if f.name not in VALIDATION_FILES]
    training = load_windows(files)
    held_out = load_windows(select_files(args.data_dir, VALIDATION_FILES))
    cv = DisplacementMetrics()
    cv.update_scenes(ConstantVelocity().predict(held_out.observation()), held_out)
    recipe = TrainConfig(
        steps=args.steps,
        batch_size=32,
        warmup=min(500, args.steps // 4),
        lr_scale=0.038,
        decay_steps=args.steps // 3,
        ema_decay=0.99,
        val_every=max(args.steps // 4, 1),
        checkpoint_every=args.steps,
    )
    results = {
        "machine": machine(),
        "date": datetime.date.today().isoformat(),
        "recipe": recipe.__dict__,
        "cv": {k: cv.result()[k] for k in ("WSADE", "WSFDE")},
        "rows": {},
    }
    print("| row | model | WSADE | WSFDE | paper (test set) |\n| --- | --- | --- | --- | --- |")
    cv_scores = results["cv"]
    print(f"| - | constant velocity | {cv_scores['WSADE']:.4f} | {cv_scores['WSFDE']:.4f} | |")
    for row in args.rows:
        name, changes, paper = ROWS[row]
        summary = train(
            "s2tnet",
            training,
            held_out,
            args.out_dir / f"row{row}.pt",
            recipe,
            S2TNetConfig(**changes),
            progress=False,
        )
        best = summary["best"]
        results["rows"][row] = {
            "name": name,
            "changes": changes,
            "WSADE": best["WSADE"],
            "WSFDE": best["WSFDE"],
            "paper": paper,
            "seconds": summary["seconds"],
        }
        print(
            f"| {row} | {name} | {best['WSADE']:.4f} | {best['WSFDE']:.4f} | "
            f"{paper[0]:.4f} / {paper[1]:.4f} |",
            flush=True,
        )
        args.json.parent.mkdir(parents=True, exist_ok=True)
        write_json_atomic(args.json, results)
    print(f"machine: {results['machine']}; {args.steps} steps of batch 32 per row")


if __name__ == "__main__":
    main()
