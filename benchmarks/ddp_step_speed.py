"""Training steps under two processes: batches paired at random against batches of like width.

Usage: python benchmarks/ddp_step_speed.py [--data-dir DIR] [--steps N] [--rounds R] [--json OUT]

Two gloo processes of one thread each train S2TNet (the shipped recipe's model, batch 16 per
process, right-angle turns, a fifth of the agents removed) on the held-out recipe's windows:
the 45 files outside ``VALIDATION_FILES`` and their copies played backwards. A DDP step lasts
as long as its slower process. Each round times ``--steps`` steps with the epoch's batches
shuffled one by one (``WindowSet.batches(..., together=1)``: the two processes of a step get
batches of unrelated width) and as many with runs of two like-width batches
(``together=2``, what ``s2t-gym train`` does under ``torchrun``), in alternating order.
"""

from __future__ import annotations

import argparse
import datetime
import os
import socket
import statistics
import sys
import time
from pathlib import Path

import torch
import torch.distributed as dist
import torch.multiprocessing as mp
from torch import nn

sys.path.insert(0, str(Path(__file__).resolve().parent))
from machine import machine  # noqa: E402

from s2t_gym.cli import write_json_atomic  # noqa: E402
from s2t_gym.data.apolloscape import load_windows, train_files  # noqa: E402
from s2t_gym.data.splits import VALIDATION_FILES  # noqa: E402
from s2t_gym.predictors.s2tnet import S2TNet, S2TNetConfig  # noqa: E402
from s2t_gym.training import (  # noqa: E402
    TrainConfig,
    WindowSet,
    augment,
    category_weights,
    drop_agents,
    trajectory_loss,
)

DEFAULT_JSON = Path(__file__).parent / "results" / "ddp_step_speed.json"
BATCH = 16


def _rank(rank: int, port: int, args: argparse.Namespace, out: dict) -> None:
    torch.set_num_threads(1)
    os.environ.update(MASTER_ADDR="127.0.0.1", MASTER_PORT=str(port))
    dist.init_process_group("gloo", rank=rank, world_size=2)
    try:
        files = [f for f in train_files(args.data_dir) if f.name not in VALIDATION_FILES]
        data = WindowSet(load_windows(files, backwards=True))
        torch.manual_seed(0)
        model = S2TNet(S2TNetConfig(heading_offset=True))
        trained = nn.parallel.DistributedDataParallel(model)
        optimizer = torch.optim.Adam(model.parameters(), lr=1e-4, betas=(0.9, 0.98), eps=1e-9)
        weights, config = category_weights(data.windows), TrainConfig()
        seconds: dict[int, list[float]] = {1: [], 2: []}
        for round_ in range(args.rounds):
            for together in (1, 2) if round_ % 2 == 0 else (2, 1):
                epoch = data.batches(BATCH, torch.Generator().manual_seed(round_), together)
                generator = torch.Generator().manual_seed(rank)
                dist.barrier()
                start = time.perf_counter()
                for step in range(args.steps):
                    batch = data.batch(epoch[2 * step + rank])
                    batch = augment(batch, generator, 90.0)
                    batch = drop_agents(batch, generator, 0.2)
                    prediction = trained(batch["history"], batch["history_mask"], batch["category"])
                    loss = trajectory_loss(prediction, batch, config, weights)
                    optimizer.zero_grad(set_to_none=True)
                    loss.backward()
                    optimizer.step()
                dist.barrier()
                seconds[together].append((time.perf_counter() - start) / args.steps)
        if rank == 0:
            out.update({str(k): v for k, v in seconds.items()})
    finally:
        dist.destroy_process_group()


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--data-dir", default=None)
    parser.add_argument("--steps", type=int, default=150, help="steps per timed block")
    parser.add_argument("--rounds", type=int, default=2)
    parser.add_argument("--json", type=Path, default=DEFAULT_JSON)
    args = parser.parse_args()
    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        port = probe.getsockname()[1]
    with mp.Manager() as manager:
        shared = manager.dict()
        mp.spawn(_rank, args=(port, args, shared), nprocs=2, join=True)
        seconds = {int(k): list(v) for k, v in shared.items()}
    random_pairs, like_width = statistics.median(seconds[1]), statistics.median(seconds[2])
    print(f"machine: {machine()}; {args.rounds} rounds of {args.steps} steps per ordering")
    print("| batches of a step | s per step (each round) | median |")
    print("| --- | --- | --- |")
    for name, key, median in (("paired at random", 1, random_pairs), ("like width", 2, like_width)):
        rounds = ", ".join(f"{s:.3f}" for s in seconds[key])
        print(f"| {name} | {rounds} | {median:.3f} |")
    print(f"like width / at random: {like_width / random_pairs:.3f}")
    write_json_atomic(
        args.json,
        {
            "machine": machine(),
            "date": datetime.date.today().isoformat(),
            "steps_per_block": args.steps,
            "seconds_per_step_random_pairs": seconds[1],
            "seconds_per_step_like_width": seconds[2],
            "ratio": like_width / random_pairs,
        },
    )


if __name__ == "__main__":
    main()
