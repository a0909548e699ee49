"""``s2t-gym train``: its options (one per ``TrainConfig`` field) and the run.

The loop itself is ``s2t_gym.training.train``; this module only turns the command line into
its arguments: the files, the recipe, the model settings and, under ``torchrun``, the
process group.
"""

from __future__ import annotations

import argparse
import ast
import dataclasses
import logging
import os
from pathlib import Path
from typing import Any

import torch
import torch.distributed as dist

from s2t_gym.cli import EXIT_OK
from s2t_gym.cli.common import finite_float, nonnegative_int, positive_float, positive_int
from s2t_gym.data.apolloscape import load_windows, select_files, train_files
from s2t_gym.data.highway import recorded_scenario
from s2t_gym.data.scenes import WINDOW_STEPS
from s2t_gym.data.splits import VALIDATION_FILES
from s2t_gym.predictors.learned import LearnedPredictor, config_from_dict, learned_predictor_class
from s2t_gym.training import SELECTION_KEY, Recipe, TrainConfig, train

logger = logging.getLogger(__name__)


_HELP = {
    "steps": "optimizer steps in all (the schedule's length)",
    "batch_size": "windows per step and process",
    "loss": "l2 (Euclidean distance, the metric's), mse (its square, the paper's) or l1 "
    "(the public code's)",
    "target": "loss on future positions or on per-step displacements",
    "category_weights": "weight each point by metric weight / frequency of its category",
    "rotate": "random rotation of every scene",
    "rotation_step": "degrees: rotate by random multiples of it only (90: keep a street grid's "
    "directions); 0: any angle",
    "rotation_jitter": "degrees: with --rotation-step, a further random turn within +-this",
    "agent_dropout": "share of agents removed from each training scene at random",
    "backwards": "also train on every file played backwards in time and mirrored",
    "warmup": "Noam warm-up steps",
    "lr_scale": "factor on the Noam learning rate",
    "schedule": "noam (warm-up, then 1/sqrt(step)) or constant (--lr)",
    "lr": "learning rate of the constant schedule",
    "decay_steps": "linear decay of the rate to zero over the last N steps",
    "ema_decay": "moving average of the weights that is validated and saved (0: off; capped "
    "at (1 + step) / (W + step), W = --ema-warmup)",
    "ema_warmup": "W of the average's cap: 10 (TensorFlow's) reaches 0.998 at step 4490; 2 "
    "averages all weights so far until the decay is reached",
    "ema_start": "the average follows the model until this step, then averages (with "
    "--ema-warmup 2: the plain mean of the weights since)",
    "grad_clip": "clip the gradient norm (0: off)",
    "weight_decay": "decoupled weight decay of every weight (AdamW; 0: plain Adam)",
    "val_every": "steps between validations",
    "val_rotations": "test-time rotations averaged in validation",
    "test_rotations": "test-time rotations the saved predictor averages (0: its default)",
    "checkpoint_every": "steps between resumable checkpoints",
    "seed": "seed of every random choice",
}


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Options of ``s2t-gym train`` (one per ``TrainConfig`` field, plus data and output)."""
    parser.add_argument(
        "--predictor", required=True, help="learned predictor to train (s2tnet or grip)"
    )
    parser.add_argument(
        "--data-dir", default=None, help="ApolloScape folder ($S2T_APOLLOSCAPE_DIR)"
    )
    parser.add_argument(
        "--train-files",
        nargs="+",
        default=None,
        metavar="F",
        help="training sequences (default: the recipe's, else every file not in --val-files)",
    )
    parser.add_argument(
        "--val-files",
        nargs="+",
        default=None,
        metavar="F",
        help="held-out sequences (default: the fixed split, less the recipe's training files; "
        "'none': no validation)",
    )
    parser.add_argument(
        "--out",
        type=checkpoint_file,
        required=True,
        help="checkpoint of the best (or last) model (its folder is made if missing)",
    )
    parser.add_argument(
        "--minutes",
        type=positive_float,
        default=None,
        help="stop at the first step to end past this wall-clock time (resumable)",
    )
    parser.add_argument(
        "--resume", action="store_true", help="continue from <out>.state.pt if it exists"
    )
    parser.add_argument("--log-dir", default=None, help="TensorBoard folder (default: <out>.logs)")
    parser.add_argument(
        "--threads",
        type=positive_int,
        default=None,
        help="torch threads per process (default: cores / processes)",
    )
    parser.add_argument(
        "--device",
        default="cpu",
        choices=("cpu", "cuda"),
        help="cpu (the documented recipe) or cuda (one GPU per process: the LOCAL_RANK-th)",
    )
    parser.add_argument(
        "--set",
        nargs="+",
        default=[],
        metavar="KEY=VALUE",
        help="model config fields, e.g. temporal_encoder=False sublayer=fc",
    )
    parser.add_argument(
        "--recipe",
        default=None,
        metavar="WEIGHTS",
        help="start from the settings these weights were trained with (shipped weights' name, "
        "e.g. apolloscape or heldout, or a checkpoint file): training options, model config, "
        "training files and global batch; options given here override them, and they replace "
        "the defaults in parentheses below",
    )
    # Options default to None so that a recipe can tell the ones given from the ones not.
    for field in dataclasses.fields(TrainConfig):
        flag = "--" + field.name.replace("_", "-")
        if field.type in ("bool", bool):
            parser.add_argument(
                flag,
                action=argparse.BooleanOptionalAction,
                default=None,
                help=f"{_HELP[field.name]} ({'on' if field.default else 'off'})",
            )
        else:
            kind = {"int": positive_int, "float": finite_float}.get(str(field.type), str)
            if field.name in ("decay_steps", "seed", "ema_start", "test_rotations"):
                kind = nonnegative_int
            parser.add_argument(
                flag,
                type=kind,
                default=None,
                help=f"{_HELP[field.name]} ({field.default})",
            )


def checkpoint_file(text: str) -> str:
    """argparse type of ``--out``: a file that can be written (checked before training)."""
    path = Path(text)
    if path.is_dir() or text.endswith(("/", os.sep)):
        raise argparse.ArgumentTypeError(f"{text} is a folder; name the checkpoint file in it")
    folder = next((p for p in path.absolute().parents if p.exists()), None)
    if folder is not None and not folder.is_dir():
        raise argparse.ArgumentTypeError(f"{text}: {folder} is a file, not a folder")
    if folder is not None and not os.access(folder, os.W_OK | os.X_OK):
        raise argparse.ArgumentTypeError(f"{text}: cannot write in {folder}")
    return text


def parse_model_settings(cls: type[LearnedPredictor], settings: list[str], base: Any = None) -> Any:
    """The model config from ``KEY=VALUE`` strings (values as Python literals) over ``base``
    (a config of ``cls``; default: its defaults)."""
    values: dict[str, Any] = dataclasses.asdict(base) if base is not None else {}
    for item in settings:
        key, sep, text = item.partition("=")
        if not sep:
            raise ValueError(f"--set {item!r}: expected KEY=VALUE")
        try:
            values[key] = ast.literal_eval(text)
        except (ValueError, SyntaxError):
            values[key] = text
    return config_from_dict(cls.config_class, values)


def train_config(args: argparse.Namespace, recipe: Recipe | None, world: int) -> TrainConfig:
    """The options given, then the recipe's settings, then ``TrainConfig``'s defaults.

    A recipe's global batch is kept: its per-process batch is scaled to this run's number
    of processes, unless ``--batch-size`` is given.
    """
    base = dataclasses.asdict(recipe.train_config if recipe else TrainConfig())
    given = {
        f.name: getattr(args, f.name)
        for f in dataclasses.fields(TrainConfig)
        if getattr(args, f.name) is not None
    }
    if recipe is not None and "batch_size" not in given and recipe.processes != world:
        total = recipe.processes * recipe.train_config.batch_size
        if total % world:
            raise ValueError(
                f"recipe {args.recipe}: its global batch of {total} windows does not split "
                f"over {world} processes; pass --batch-size"
            )
        base["batch_size"] = total // world
        logger.info(
            "recipe %s ran %d process(es) of batch %d; %d of batch %d here keep its global "
            "batch of %d",
            args.recipe,
            recipe.processes,
            recipe.train_config.batch_size,
            world,
            total // world,
            total,
        )
    return TrainConfig(**{**base, **given})


def run(args: argparse.Namespace) -> int:
    """``s2t-gym train``: load the files, train, print the best validation scores."""
    world = int(os.environ.get("WORLD_SIZE", "1"))
    torch.set_num_threads(args.threads or max(1, (os.cpu_count() or 1) // world))
    device = torch.device(args.device)
    if device.type == "cuda":
        if not torch.cuda.is_available():
            raise ValueError("--device cuda: this torch build sees no CUDA GPU; use --device cpu")
        device = torch.device("cuda", int(os.environ.get("LOCAL_RANK", "0")))
        torch.cuda.set_device(device)
    if world > 1 and not dist.is_initialized():
        dist.init_process_group("nccl" if device.type == "cuda" else "gloo")
    if not logging.getLogger().handlers:
        logging.basicConfig(level=logging.INFO, format="%(asctime)s %(message)s")
    cls = learned_predictor_class(args.predictor)
    recipe = Recipe.of(args.predictor, args.recipe) if args.recipe is not None else None
    model_config = parse_model_settings(cls, args.set, recipe.model_config if recipe else None)
    config = train_config(args, recipe, world)
    recipe_files = recipe.train_files if recipe is not None else None
    # Without --train-files or a recipe's: every file of the folder, less the held-out ones.
    listed = train_files(args.data_dir) if args.train_files is None and recipe_files is None else []
    named_train = args.train_files or recipe_files or [path.name for path in listed]
    if args.val_files is not None:
        val_names = args.val_files
    elif named_train and all(map(recorded_scenario, named_train)):
        raise ValueError(
            f"the training files ({Path(named_train[0]).name}, ...) are highway-env recordings, "
            "which the default validation on ApolloScape's held-out files does not fit; name "
            "the files to validate on with --val-files (other recordings), or --val-files none"
        )
    elif recipe_files is not None:
        val_names = [n for n in VALIDATION_FILES if n not in recipe_files]
    else:
        val_names = list(VALIDATION_FILES)
    val_names = [] if [n.lower() for n in val_names] == ["none"] else val_names
    val_paths = select_files(args.data_dir, val_names) if val_names else []
    if args.train_files is None and recipe_files is not None:
        train_paths = select_files(args.data_dir, recipe_files)
    elif args.train_files is None:
        held = {p.name for p in val_paths}
        train_paths = [p for p in listed if p.name not in held]
    else:
        train_paths = select_files(args.data_dir, args.train_files)
    train_windows = load_windows(train_paths, backwards=config.backwards)
    logger.info(
        "training on %d files (%d windows%s), validating on %d",
        len(train_paths),
        len(train_windows),
        ", half of them played backwards" if config.backwards else "",
        len(val_paths),
    )
    val_windows = load_windows(val_paths) if val_paths else None
    if val_windows is not None and len(val_windows) == 0:
        raise ValueError(
            f"--val-files {val_paths[0].name} ...: no window of {WINDOW_STEPS} frames in "
            "them; validate on longer sequences (record them with a larger --max-frames)"
        )
    summary = train(
        args.predictor,
        train_windows,
        val_windows,
        args.out,
        config,
        model_config,
        resume=args.resume,
        minutes=args.minutes,
        log_dir=args.log_dir or f"{args.out}.logs",
        device=device,
    )
    if int(os.environ.get("RANK", "0")) == 0:
        best = summary["best"]
        rotations = config.test_rotations or cls.default_test_rotations
        scores = (
            f"best WSADE {best['WSADE']:.4f} WSFDE {best['WSFDE']:.4f} "
            f"(over the categories present {best.get(SELECTION_KEY, float('nan')):.4f})"
            f" at step {summary['best_step']}, validated with {config.val_rotations} test "
            f"rotation(s), where the checkpoint averages {rotations}"
            if best
            else "stopped before its first validation: the weights so far, not yet selected"
            if val_paths
            else "no validation"
        )
        seconds = f"{summary['seconds']:.0f} s"
        if summary["train_seconds"] > summary["seconds"]:
            seconds += f" ({summary['train_seconds']:.0f} s with the calls it resumed)"
        print(f"trained {summary['step']} steps in {seconds}; {scores}; wrote {args.out}")
    if world > 1:
        dist.destroy_process_group()
    return EXIT_OK
