"""``s2t-gym``: the command line, a thin layer over the library.

Every subcommand is an entry of ``COMMANDS``: a module of this package with two functions,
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
import sys
import traceback
from collections.abc import Sequence
from dataclasses import dataclass
from typing import NoReturn

EXIT_OK, EXIT_GATE_FAILED, EXIT_USAGE, EXIT_UNEXPECTED, EXIT_INTERRUPTED = 0, 1, 2, 3, 130


@dataclass(frozen=True)
class Command:
    """A subcommand: ``module.add_arguments(parser)`` adds its options, ``module.run(args)``."""

    module: str
    help: str


COMMANDS: dict[str, Command] = {
    "evaluate": Command(
        "s2t_gym.cli.evaluate",
        "run evaluation episodes of a predictor and print the paper's Table 1 columns",
    ),
    "export": Command(
        "s2t_gym.cli.export",
        "write an ApolloScape leaderboard submission for the official test file",
    ),
    "record": Command(
        "s2t_gym.cli.record",
        "simulate highway-env traffic and write ApolloScape-format sequence files",
    ),
    "train": Command(
        "s2t_gym.cli.train",
        "train a learned predictor on ApolloScape windows (resumable; runs under torchrun)",
    ),
}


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
            importlib.import_module(spec.module).add_arguments(sub)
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
        return importlib.import_module(spec.module).run(args)
    except (ValueError, TypeError, RuntimeError, OSError) as error:
        message = str(error).splitlines()[0] if str(error) else type(error).__name__
        print(f"s2t-gym {args.command}: error: {message}", file=sys.stderr)
        return EXIT_USAGE
    except KeyboardInterrupt as error:
        print(f"s2t-gym {args.command}: {str(error) or 'interrupted'}", file=sys.stderr)
        return EXIT_INTERRUPTED
    except Exception as error:
        traceback.print_exc()
        print(f"s2t-gym {args.command}: unexpected {type(error).__name__}", file=sys.stderr)
        return EXIT_UNEXPECTED
