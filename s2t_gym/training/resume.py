"""What a run may write over and resume from: its ``out`` and its saved state."""

from __future__ import annotations

import dataclasses
import logging
import math
from pathlib import Path
from typing import Any

import torch

from s2t_gym.predictors.learned import LearnedPredictor, load_checkpoint_file
from s2t_gym.training.config import TrainConfig, noam_rate

logger = logging.getLogger(__name__)


def _differences(saved: dict[str, Any], current: dict[str, Any], ignore: tuple[str, ...]) -> list:
    keys = sorted((set(saved) | set(current)) - set(ignore))
    return [
        f"{k}: {saved.get(k)!r} -> {current.get(k)!r}"
        for k in keys
        if saved.get(k) != current.get(k)
    ]


def _brief(value: Any) -> str:
    """A setting for an error message: lists by their length and first items."""
    if isinstance(value, list) and len(value) > 3:
        return f"{len(value)} files ({', '.join(map(str, value[:2]))}, ...)"
    return repr(value)


def published_by(
    out: Path, predictor: str, model_config: Any, config: TrainConfig, train_files: list[str]
) -> bool:
    """Whether ``out`` holds weights that a run of exactly these settings published before
    its first state (the first is saved at step ``checkpoint_every``, after publishing)."""
    try:
        checkpoint = load_checkpoint_file(out)
    except ValueError:
        return False
    return (
        checkpoint.get("step", math.inf) <= config.checkpoint_every
        and checkpoint.get("predictor") == predictor
        and checkpoint.get("config") == dataclasses.asdict(model_config)
        and checkpoint.get("train_config") == dataclasses.asdict(config)
        and checkpoint.get("train_files") == train_files
    )


def check_out(
    out: Path,
    state_path: Path,
    resume: bool,
    predictor: str,
    model_config: Any,
    config: TrainConfig,
    train_files: list[str],
) -> None:
    """Refuse an ``out`` that a new run would write over, or that has no run to resume."""
    if not resume and (state_path.exists() or out.exists()):
        raise ValueError(
            f"{out}: a run's files are there already ({out.name}"
            f"{' and its state' if state_path.exists() else ''}); pass --resume "
            "(resume=True) to continue that run, or choose another --out"
        )
    if resume and out.exists() and not state_path.exists():
        if published_by(out, predictor, model_config, config, train_files):
            # Killed before its first state was saved: it starts afresh and writes them again.
            logger.warning(
                "%s: this run's weights from before its first state; starting afresh", out
            )
        else:
            raise ValueError(
                f"{out}: a model is there without its state {state_path.name}, so there is no "
                "run to resume and a new one would overwrite it; choose another --out"
            )


def load_state(
    state_path: Path,
    cls: type[LearnedPredictor],
    model_config: Any,
    config: TrainConfig,
    d_model: int,
    recorded: dict[str, Any],
) -> dict[str, Any]:
    """The training state at ``state_path``, checked to be a run of these very settings
    (``recorded``: its training and validation files and its number of processes)."""
    state = load_checkpoint_file(
        state_path, "training state to resume from", "delete it to start the run afresh"
    )
    missing = sorted({"predictor", "model", "optimizer", "step", "summary"} - set(state))
    if missing:
        raise ValueError(
            f"{state_path}: not a training state (no {', '.join(missing)}); it is written "
            "by `s2t-gym train` beside --out, delete it to start the run afresh"
        )
    if state["predictor"] != cls.name:
        raise ValueError(
            f"{state_path}: cannot resume, it is a run of {state['predictor']!r}, not {cls.name!r}"
        )
    if state["step"] > config.steps:
        raise ValueError(
            f"{state_path}: cannot resume, the run is at step {state['step']}, beyond "
            f"steps={config.steps}"
        )
    # Fields added to either config after a run started take their defaults there.
    saved = {**dataclasses.asdict(TrainConfig()), **state["train_config"]}
    # A run may be lengthened, or its final decay changed, where the steps already taken
    # keep their rates: its weights then go on as a run started with the new settings
    # would (its validations stay at the old schedule's steps). How often it saves
    # changes nothing it learns.
    changed = _differences(
        saved, dataclasses.asdict(config), ("steps", "decay_steps", "checkpoint_every")
    )
    saved_model = {**dataclasses.asdict(cls.config_class()), **state["config"]}
    changed += _differences(saved_model, dataclasses.asdict(model_config), ())
    # States saved before the files and processes were recorded resume unchecked.
    for key, current in recorded.items():
        if state.get(key, current) != current:
            changed.append(f"{key}: {_brief(state[key])} -> {_brief(current)}")
    before = TrainConfig(**{f.name: saved[f.name] for f in dataclasses.fields(TrainConfig)})
    if any(
        noam_rate(s, before, d_model) != noam_rate(s, config, d_model) for s in range(state["step"])
    ):
        changed.append(
            f"the rate of steps already taken (steps {before.steps} -> {config.steps}, "
            f"decay_steps {before.decay_steps} -> {config.decay_steps})"
        )
    if changed:
        raise ValueError(f"{state_path}: cannot resume, the run's settings differ: {changed}")
    threads = torch.get_num_threads()
    if state.get("threads", threads) != threads:
        logger.warning(
            "resuming on %d threads a run saved on %d: it goes on as it would have, but not "
            "to the bit (float sums split otherwise); --threads %d repeats it exactly",
            threads,
            state["threads"],
            state["threads"],
        )
    return state
