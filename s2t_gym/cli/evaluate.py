"""``s2t-gym evaluate``: evaluation episodes of a predictor, scored as Table 1."""

from __future__ import annotations

import argparse
import sys

from s2t_gym.atomic import write_json_atomic
from s2t_gym.cli import EXIT_GATE_FAILED, EXIT_OK
from s2t_gym.cli.common import (
    add_data_arguments,
    add_predictor_arguments,
    build_predictor,
    finite_float,
    format_counts,
    format_table,
    nonnegative_int,
    output_file,
    positive_float,
    positive_int,
    window_frames,
)
from s2t_gym.data.scenes import WINDOW_STEPS
from s2t_gym.metrics import DisplacementMetrics


def add_arguments(parser: argparse.ArgumentParser) -> None:
    add_predictor_arguments(parser)
    add_data_arguments(parser)
    parser.add_argument(
        "--source",
        default="apolloscape",
        help="scene source: a registered name (apolloscape, highway) or package.module:ConfigClass",
    )
    parser.add_argument(
        "--episodes",
        type=positive_int,
        default=None,
        metavar="N",
        help="the number of episodes: for a simulator source, to generate (reset seeds "
        "--seed, +1, ...); for files, to draw at random without repeats",
    )
    parser.add_argument(
        "--seed",
        type=nonnegative_int,
        default=0,
        help="first reset seed of a simulator's episodes (the env's seed, from which it draws "
        "highway-env's), or the seed of the draw of --episodes files",
    )
    parser.add_argument(
        "--scenario", default=None, help="for --source highway: the highway-env scenario id"
    )
    parser.add_argument(
        "--max-frames",
        type=window_frames,
        default=None,
        metavar="N",
        help=f"for --source highway: frames simulated per episode (at least {WINDOW_STEPS})",
    )
    parser.add_argument(
        "--max-agents",
        type=positive_int,
        default=None,
        metavar="N",
        help="agent slots of a window (128); a window with more is an error",
    )
    parser.add_argument(
        "--position-limit",
        type=positive_float,
        default=None,
        metavar="M",
        help="bound (m) on |x| and |y| about a window's centre (1000; highway traffic 2000)",
    )
    parser.add_argument(
        "--max-windows",
        type=positive_int,
        default=None,
        metavar="N",
        help="stop after N windows (a quick run, e.g. in CI)",
    )
    parser.add_argument(
        "--fail-above",
        type=finite_float,
        default=None,
        metavar="WSADE",
        help="exit with code 1 when WSADE is above this value (weights renormalised over the "
        "categories present when one has no scored pair; a run that scores nothing fails)",
    )
    parser.add_argument(
        "--json",
        type=output_file,
        default=None,
        metavar="OUT",
        help="write the Table 1 columns and the counts to this JSON file",
    )
    parser.add_argument("--quiet", action="store_true", help="no progress bar")


def run(args: argparse.Namespace) -> int:
    from s2t_gym.evaluation import evaluate

    if args.split is not None and args.files is not None:
        raise ValueError("--split and --files both choose the files; give one of the two")
    predictor = build_predictor(args, traffic=args.source)
    # Only the options given reach the source's config, so that a source without files or
    # strides (a simulator) gets no ApolloScape defaults and rejects ApolloScape options.
    given = {
        "data_dir": args.data_dir,
        "files": args.files,
        "stride": args.stride,
        "split": args.split,
        "scenario": args.scenario,
        "max_frames": args.max_frames,
        "max_agents": args.max_agents,
        "position_limit": args.position_limit,
    }
    options = {key: value for key, value in given.items() if value is not None}
    metrics = evaluate(
        predictor,
        source=args.source,
        max_windows=args.max_windows,
        progress=not args.quiet,
        batched=True,
        episodes=args.episodes,
        seed=args.seed,
        **options,
    )
    result = metrics.result()
    print(format_table({args.predictor: result}))
    print(format_counts(result))
    if args.json is not None:
        write_json_atomic(args.json, {"predictor": args.predictor, **result})
    if args.fail_above is not None:
        return _gate(metrics, args.fail_above)
    return EXIT_OK


def _gate(metrics: DisplacementMetrics, threshold: float) -> int:
    """``--fail-above``: WSADE against the threshold, over the categories the run scored.

    With every category present this is WSADE itself; a source without pedestrians or
    cyclists (a highway simulator) is judged on the weights renormalised over the rest.
    A run that scored nothing fails.
    """
    present = [name for name, count in metrics.ade_count.items() if count]
    if not present:
        print(
            "s2t-gym evaluate: no scored (object, frame) pair, --fail-above fails", file=sys.stderr
        )
        return EXIT_GATE_FAILED
    score = metrics.weighted_error()
    label = "WSADE" if len(present) == len(metrics.ade_count) else f"WSADE over {'/'.join(present)}"
    if score > threshold:
        print(
            f"s2t-gym evaluate: {label} {score!r} is above --fail-above {threshold}",
            file=sys.stderr,
        )
        return EXIT_GATE_FAILED
    return EXIT_OK
