"""``s2t-gym``: the command line, a thin layer over the library.

Every subcommand is an entry of ``COMMANDS``: a module and the names of two functions in it,
``add_arguments(parser)`` and ``run(args) -> exit code``. The module is imported only when its
subcommand runs, so one subcommand's missing or broken module cannot break the others.
User errors (bad arguments, bad data, a user's class that does not fit) are raised as
``ValueError``, ``TypeError``, ``RuntimeError`` or ``OSError`` by the library and reported
here on one line (a user's class raising one of them included); an exception of any other
type keeps its traceback and exits with 3, so that exit code 1 always means a failed gate.

Exit codes: 0 success, 1 a ``--fail-above`` gate failed, 2 bad arguments or data, 3 an
unexpected error, 130 interrupted.
"""

from __future__ import annotations

import argparse
import importlib
import json
import math
import os
import sys
import traceback
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any, NoReturn

from s2t_gym.atomic import write_text_atomic
from s2t_gym.data.scenes import WINDOW_STEPS
from s2t_gym.metrics import TABLE_COLUMNS, DisplacementMetrics

if TYPE_CHECKING:
    from s2t_gym.predictors.base import Predictor

EXIT_OK, EXIT_GATE_FAILED, EXIT_USAGE, EXIT_UNEXPECTED = 0, 1, 2, 3


@dataclass(frozen=True)
class Command:
    """A subcommand: ``module.add_arguments(parser)`` adds its options, ``module.run(args)``."""

    module: str
    add_arguments: str
    run: str
    help: str


COMMANDS: dict[str, Command] = {
    "evaluate": Command(
        "s2t_gym.cli",
        "add_evaluate_arguments",
        "run_evaluate",
        "run evaluation episodes of a predictor and print the paper's Table 1 columns",
    ),
    "export": Command(
        "s2t_gym.cli",
        "add_export_arguments",
        "run_export",
        "write an ApolloScape leaderboard submission for the official test file",
    ),
    "record": Command(
        "s2t_gym.record",
        "add_record_arguments",
        "run_record",
        "simulate highway-env traffic and write ApolloScape-format sequence files",
    ),
    "train": Command(
        "s2t_gym.train_command",
        "add_train_arguments",
        "run_train",
        "train a learned predictor on ApolloScape windows (resumable; runs under torchrun)",
    ),
}


def add_data_arguments(parser: argparse.ArgumentParser) -> None:
    """``--data-dir``, ``--files`` and ``--stride``: which ApolloScape windows to use."""
    parser.add_argument(
        "--data-dir",
        default=None,
        help="ApolloScape folder holding prediction_train/ and prediction_test/ "
        "(default: $S2T_APOLLOSCAPE_DIR)",
    )
    parser.add_argument(
        "--files",
        nargs="+",
        default=None,
        metavar="F",
        help="training sequences by name (result_9048_1_frame.txt or its stem) or path; "
        "default: all",
    )
    parser.add_argument(
        "--stride", type=positive_int, default=None, help="frames between window starts (1)"
    )
    parser.add_argument(
        "--split",
        choices=("all", "train", "validation"),
        default=None,
        help="all 53 training files (all, the default), the 8 held-out validation files, or "
        "the 45 others (train); not with --files, which chooses them itself",
    )


def add_predictor_arguments(parser: argparse.ArgumentParser) -> None:
    """``--predictor`` (a registered name or ``package.module:Class``) and ``--checkpoint``."""
    parser.add_argument(
        "--predictor",
        required=True,
        help="registered predictor name (e.g. cv) or package.module:Class of your own",
    )
    parser.add_argument(
        "--checkpoint",
        default=None,
        help="checkpoint file, or the name of shipped weights: apolloscape (trained on all "
        "53 sequences), heldout (on the 45 outside --split validation), highway, highway-mix "
        "(S2TNet's) (default: apolloscape; evaluate --source highway: highway)",
    )
    parser.add_argument(
        "--compile",
        action="store_true",
        help="a learned predictor runs through torch.compile: faster per window once "
        "compiled, after minutes of compiling at the start",
    )
    parser.add_argument(
        "--test-rotations",
        type=positive_int,
        default=None,
        metavar="K",
        help="a learned predictor averages its forecasts over K evenly spaced turns of each "
        "scene (default: the checkpoint's)",
    )


def build_predictor(args: argparse.Namespace, traffic: str = "apolloscape") -> Predictor:
    """The predictor of ``--predictor``/``--checkpoint``, with ``--test-rotations`` and
    ``--compile``."""
    from s2t_gym.predictors import make_predictor

    predictor = make_predictor(args.predictor, args.checkpoint, traffic=traffic)
    if args.test_rotations is not None:
        if not hasattr(predictor, "test_rotations"):
            raise ValueError(
                f"--test-rotations: predictor {args.predictor!r} has no learned model to turn"
            )
        predictor.test_rotations = args.test_rotations
    if args.compile:
        compile_model = getattr(predictor, "compile", None)
        if not callable(compile_model):
            raise ValueError(f"--compile: predictor {args.predictor!r} has no torch model")
        compile_model()
    return predictor


def output_file(text: str) -> str:
    """argparse type of a file to write: its folder must exist, checked before any work."""
    folder = Path(text).parent
    if not folder.is_dir():
        raise argparse.ArgumentTypeError(f"the folder {folder} of {text} does not exist")
    if Path(text).is_dir():
        raise argparse.ArgumentTypeError(f"{text} is a folder; name the file to write in it")
    if not os.access(folder, os.W_OK | os.X_OK):
        raise argparse.ArgumentTypeError(f"{text}: cannot write in {folder}")
    return text


def write_json_atomic(path: str | os.PathLike[str], data: Mapping[str, Any]) -> None:
    """Write ``data`` as JSON (NaN as null) through a temporary file and ``os.replace``."""
    write_text_atomic(path, json.dumps(_json_safe(data), indent=2, allow_nan=False) + "\n")


def _json_safe(value: Any) -> Any:
    """NaN (a category without scored pairs) becomes null, at any depth."""
    if isinstance(value, float) and math.isnan(value):
        return None
    if isinstance(value, Mapping):
        return {key: _json_safe(item) for key, item in value.items()}
    if isinstance(value, (list, tuple)):
        return [_json_safe(item) for item in value]
    return value


def format_table(rows: Mapping[str, Mapping[str, Any]]) -> str:
    """Table 1's columns, one line per named result (e.g. per predictor)."""
    name_width = max(len("predictor"), *(len(name) for name in rows))
    header = f"{'predictor':<{name_width}} {'windows':>8} " + " ".join(
        f"{c:>7}" for c in TABLE_COLUMNS
    )
    lines = [header]
    for name, result in rows.items():
        values = " ".join(f"{result[c]:>7.4f}" for c in TABLE_COLUMNS)
        lines.append(f"{name:<{name_width}} {result['windows']:>8d} {values}")
    return "\n".join(lines)


def format_counts(result: Mapping[str, Any]) -> str:
    """The number of scored (object, frame) pairs behind each ADE and FDE."""
    return "scored pairs: " + ", ".join(
        f"{key.removeprefix('count_')} {result[key]}"
        for key in sorted(result)
        if key.startswith("count_")
    )


def _integer_at_least(minimum: int, expected: str) -> Callable[[str], int]:
    """An argparse type: an integer of at least ``minimum``, else "expected <expected>"."""

    def parse(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected {expected}, got {text!r}") from None
        if value < minimum:
            raise argparse.ArgumentTypeError(f"expected {expected}, got {value}")
        return value

    return parse


positive_int = _integer_at_least(1, "a positive integer")
nonnegative_int = _integer_at_least(0, "an integer >= 0")
window_frames = _integer_at_least(WINDOW_STEPS, f"an integer >= {WINDOW_STEPS} (one window)")


def finite_float(text: str) -> float:
    """argparse type: a finite number."""
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None
    if not math.isfinite(value):
        raise argparse.ArgumentTypeError(f"expected a finite number, got {text!r}")
    return value


def positive_float(text: str) -> float:
    """argparse type: a finite number > 0."""
    value = finite_float(text)
    if value <= 0:
        raise argparse.ArgumentTypeError(f"expected a number > 0, got {text!r}")
    return value


def add_evaluate_arguments(parser: argparse.ArgumentParser) -> None:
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


def run_evaluate(args: argparse.Namespace) -> int:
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


def add_export_arguments(parser: argparse.ArgumentParser) -> None:
    add_predictor_arguments(parser)
    parser.add_argument(
        "--test-file",
        default=None,
        help="the official test histories (default: prediction_test/prediction_test.txt "
        "under --data-dir)",
    )
    parser.add_argument(
        "--data-dir", default=None, help="ApolloScape folder (default: $S2T_APOLLOSCAPE_DIR)"
    )
    parser.add_argument("--out", type=output_file, required=True, help="submission file to write")


def run_export(args: argparse.Namespace) -> int:
    from s2t_gym.data import test_file
    from s2t_gym.submission import write_submission

    predictor = build_predictor(args)
    path = args.test_file if args.test_file is not None else test_file(args.data_dir)
    rows = write_submission(predictor, path, args.out)
    print(f"wrote {rows} rows to {args.out}")
    return EXIT_OK


class _Parser(argparse.ArgumentParser):
    """An argument parser whose errors are one line (with a pointer to ``--help``)."""

    def error(self, message: str) -> NoReturn:
        self.exit(EXIT_USAGE, f"{self.prog}: error: {message} (see {self.prog} --help)\n")


def build_parser(command: str | None = None) -> argparse.ArgumentParser:
    """The parser; only ``command``'s module is imported to add its options."""
    parser = _Parser(prog="s2t-gym", description="Trajectory prediction as a Gymnasium benchmark.")
    subparsers = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    for name, spec in COMMANDS.items():
        sub = subparsers.add_parser(name, help=spec.help, description=spec.help)
        if name == command:
            getattr(importlib.import_module(spec.module), spec.add_arguments)(sub)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of ``s2t-gym``; returns the exit code."""
    argv = list(sys.argv[1:] if argv is None else argv)
    command = next((a for a in argv if not a.startswith("-")), None)
    command = command if command in COMMANDS else None
    try:
        parser = build_parser(command)
    except ImportError as error:
        print(f"s2t-gym {command}: error: not available here ({error})", file=sys.stderr)
        return EXIT_USAGE
    args = parser.parse_args(argv)
    spec = COMMANDS[args.command]
    try:
        return getattr(importlib.import_module(spec.module), spec.run)(args)
    except (ValueError, TypeError, RuntimeError, OSError) as error:
        message = str(error).splitlines()[0] if str(error) else type(error).__name__
        print(f"s2t-gym {args.command}: error: {message}", file=sys.stderr)
        return EXIT_USAGE
    except KeyboardInterrupt as error:
        print(f"s2t-gym {args.command}: {error or 'interrupted'}", file=sys.stderr)
        return 130
    except Exception as error:
        traceback.print_exc()
        print(f"s2t-gym {args.command}: unexpected {type(error).__name__}", file=sys.stderr)
        return EXIT_UNEXPECTED


if __name__ == "__main__":
    sys.exit(main())
