"""What the subcommands share: argument types and groups, the predictor they build, Table 1's
printed form."""

from __future__ import annotations

import argparse
import math
import os
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import TYPE_CHECKING, Any

from s2t_gym.data.scenes import WINDOW_STEPS
from s2t_gym.metrics import TABLE_COLUMNS

if TYPE_CHECKING:
    from s2t_gym.predictors.base import Predictor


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
