"""``s2t-gym record``: highway-env traffic to ApolloScape-format sequence files.

Episode ``k`` is simulated from ``reset(seed=--seed + k)`` and written to
``--out/<scenario>_seed<seed + k>.txt``; the same options write byte-identical files, and a
file of that name from other options is an error, never replaced.
"""

from __future__ import annotations

import argparse
import os
from pathlib import Path

from s2t_gym.atomic import write_text_atomic
from s2t_gym.cli import EXIT_OK
from s2t_gym.cli.common import nonnegative_int, positive_int, window_frames
from s2t_gym.data.apolloscape import format_sequence
from s2t_gym.data.highway import (
    DEFAULT_SIMULATION_FREQUENCY,
    EGO_POLICIES,
    SCENARIOS,
    check_ego_actions,
    highway_config,
    record_episodes,
)
from s2t_gym.data.scenes import WINDOW_STEPS


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--scenario",
        default="highway-fast-v0",
        help=f"highway-env id ({', '.join(SCENARIOS)}, ...); default highway-fast-v0",
    )
    parser.add_argument("--episodes", type=positive_int, default=10, help="episodes to record (10)")
    parser.add_argument(
        "--seed",
        type=nonnegative_int,
        default=0,
        help="seed of the first episode, then +1, +2, ... (0)",
    )
    parser.add_argument("--out", required=True, help="folder for the sequence files")
    parser.add_argument(
        "--max-frames",
        type=window_frames,
        default=None,
        metavar="N",
        help=f"stop an episode after N frames (at least {WINDOW_STEPS} for one window)",
    )
    parser.add_argument(
        "--ego-policy",
        choices=EGO_POLICIES,
        default="headway",
        help="how the ego drives: headway (slow down under a 1.5 s gap) or idle",
    )
    parser.add_argument(
        "--simulation-frequency",
        type=int,
        default=DEFAULT_SIMULATION_FREQUENCY,
        metavar="HZ",
        help=f"highway-env integration rate, a multiple of 2 ({DEFAULT_SIMULATION_FREQUENCY})",
    )
    parser.add_argument("--quiet", action="store_true", help="no progress bar")


def run(args: argparse.Namespace) -> int:
    from tqdm.auto import tqdm

    check_ego_actions(args.scenario)
    highway_config(args.simulation_frequency)
    if not args.out:
        raise ValueError("--out: name the folder to write the recordings in")
    out = Path(args.out)
    if out.exists() and not out.is_dir():
        raise NotADirectoryError(f"--out {out}: exists and is not a folder")
    out.mkdir(parents=True, exist_ok=True)
    if not os.access(out, os.W_OK | os.X_OK):
        raise PermissionError(f"--out {out}: cannot write in it")
    episodes = record_episodes(
        args.scenario,
        args.episodes,
        args.seed,
        max_frames=args.max_frames,
        ego_policy=args.ego_policy,
        simulation_frequency=args.simulation_frequency,
    )
    frames = rows = 0
    short = []
    for sequence in tqdm(episodes, total=args.episodes, unit="episode", disable=args.quiet):
        path, text = out / f"{sequence.name}.txt", format_sequence(sequence)
        # A name holds the scenario and seed only: the same name recorded with other options
        # is another recording, which must not silently replace (or sit beside) the first.
        if path.exists() and path.read_text() != text:
            raise FileExistsError(
                f"{path}: another recording of this scenario and seed is there (other "
                "--max-frames, --ego-policy or --simulation-frequency, or another highway-env); "
                "record into another --out, or delete it"
            )
        write_text_atomic(path, text)
        length = int(sequence.frame_id.max()) + 1
        frames += length
        rows += sequence.num_rows
        if length < WINDOW_STEPS:
            short.append(f"{sequence.name}.txt")
    print(
        f"wrote {args.episodes} episodes of {args.scenario} ({frames} frames, {rows} rows) to {out}"
    )
    if short:
        print(
            f"{len(short)} of them highway-env ended (a crash, or the ego arrived) before "
            f"{WINDOW_STEPS} frames, so they hold no window to score or learn: {', '.join(short)}"
        )
    return EXIT_OK
