"""``s2t-gym export``: an ApolloScape leaderboard submission for the official test file."""

from __future__ import annotations

import argparse

from s2t_gym.cli import EXIT_OK
from s2t_gym.cli.common import add_predictor_arguments, build_predictor, output_file


def add_arguments(parser: argparse.ArgumentParser) -> None:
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


def run(args: argparse.Namespace) -> int:
    from s2t_gym.data import test_file
    from s2t_gym.submission import write_submission

    predictor = build_predictor(args)
    path = args.test_file if args.test_file is not None else test_file(args.data_dir)
    rows = write_submission(predictor, path, args.out)
    print(f"wrote {rows} rows to {args.out}")
    return EXIT_OK
