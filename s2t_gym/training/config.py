"""Training settings: ``TrainConfig``, the ``Recipe`` a checkpoint records, the rate schedule."""

from __future__ import annotations

import os
from dataclasses import dataclass
from typing import Any

from s2t_gym.predictors.learned import config_from_dict, learned_predictor_class

LOSSES = ("l2", "mse", "l1")
TARGETS = ("positions", "displacements")
SCHEDULES = ("noam", "constant")


@dataclass
class TrainConfig:
    """The training recipe; saved in every checkpoint (model knobs live in the model config)."""

    steps: int = 3000
    batch_size: int = 64
    loss: str = "l2"
    """"l2" Euclidean distance per point (what ADE measures), "mse" its square, "l1" |dx|+|dy|."""
    target: str = "positions"
    """Loss on future "positions" or per-step "displacements"."""
    category_weights: bool = True
    rotate: bool = True
    rotation_step: float = 0.0
    """Degrees; > 0: turn scenes by random multiples of it only (90 keeps a street grid's
    four directions, a prior the uniform rotation of 0 wipes out)."""
    rotation_jitter: float = 0.0
    """Degrees: with ``rotation_step``, a further random turn within +-this (near the grid)."""
    agent_dropout: float = 0.0
    """Share of the agents removed from each training scene at random, so the model sees
    each agent among changing neighbours; 0: none (and nothing drawn)."""
    backwards: bool = False
    """Train on every file played backwards and mirrored too (``played_backwards``)."""
    warmup: int = 5000
    lr_scale: float = 1.0
    schedule: str = "noam"
    """"noam" (the paper's warm-up then 1/sqrt decay) or "constant" (``lr``, GRIP++'s)."""
    lr: float = 1e-3
    """The rate of the "constant" schedule."""
    decay_steps: int = 0
    """Linear decay of the learning rate to zero over the last ``decay_steps`` steps."""
    ema_decay: float = 0.0
    """Decay of the moving average of weights that is validated and saved; 0: none. Step s
    (from 0, or from ``ema_start``) uses min(ema_decay, (1 + s) / (ema_warmup + s))."""
    ema_warmup: int = 10
    """How fast the average's decay rises to ``ema_decay``: with 10 (TensorFlow's) it is 0.995
    at step 1800 and reaches 0.998 at step 4490; with 2 the average is the plain mean of all
    weights so far until the decay is reached (0.998 from step 498)."""
    ema_start: int = 0
    """The average follows the model until this step, then averages from it on (s counts from
    it): with ``ema_warmup`` 2 and a decay near 1 it is the plain mean of the weights since
    (stochastic weight averaging)."""
    grad_clip: float = 1.0
    weight_decay: float = 0.0
    """Decoupled weight decay (AdamW) on every weight; 0: plain Adam."""
    val_every: int = 250
    val_rotations: int = 1
    test_rotations: int = 0
    """Test-time rotations the saved predictor averages; 0: the predictor's default."""
    checkpoint_every: int = 50
    seed: int = 0

    def __post_init__(self) -> None:
        if self.loss not in LOSSES:
            raise ValueError(f"TrainConfig.loss: expected one of {LOSSES}, got {self.loss!r}")
        if self.target not in TARGETS:
            raise ValueError(f"TrainConfig.target: expected one of {TARGETS}, got {self.target!r}")
        if self.schedule not in SCHEDULES:
            raise ValueError(
                f"TrainConfig.schedule: expected one of {SCHEDULES}, got {self.schedule!r}"
            )
        if not 0.0 <= self.rotation_step <= 360.0:
            raise ValueError(
                f"TrainConfig.rotation_step: expected 0 to 360 degrees, got {self.rotation_step}"
            )
        if self.rotation_step > 0:
            turns = 360.0 / self.rotation_step
            if abs(turns - round(turns)) > 1e-6:
                raise ValueError(
                    f"TrainConfig.rotation_step: {self.rotation_step} degrees does not divide "
                    "360; use a divisor such as 90, 45 or 30"
                )
            if not self.rotate:
                raise ValueError(
                    "TrainConfig.rotation_step is set but rotate is False: drop one of the two"
                )
        if not 0.0 <= self.rotation_jitter <= 180.0:
            raise ValueError(
                f"TrainConfig.rotation_jitter: expected 0 to 180 degrees, got "
                f"{self.rotation_jitter}"
            )
        if self.rotation_jitter > 0 and not self.rotation_step > 0:
            raise ValueError(
                "TrainConfig.rotation_jitter needs rotation_step (any angle is already drawn "
                "without it): set rotation_step, e.g. 90"
            )
        if not 0.0 <= self.agent_dropout < 1.0:
            raise ValueError(
                f"TrainConfig.agent_dropout: expected a share in [0, 1), got {self.agent_dropout}"
            )
        for name in ("steps", "batch_size", "warmup", "val_every", "checkpoint_every"):
            if getattr(self, name) < 1:
                raise ValueError(
                    f"TrainConfig.{name}: expected at least 1, got {getattr(self, name)}"
                )
        if not 0 <= self.decay_steps <= self.steps:
            raise ValueError(
                f"TrainConfig.decay_steps: expected 0 to steps ({self.steps}), got "
                f"{self.decay_steps}; a shorter run wants a shorter decay (--decay-steps)"
            )
        for name in ("lr", "lr_scale"):
            if not getattr(self, name) > 0:
                raise ValueError(f"TrainConfig.{name}: expected > 0, got {getattr(self, name)}")
        if not self.grad_clip >= 0:
            raise ValueError(
                f"TrainConfig.grad_clip: expected >= 0 (0: no clipping), got {self.grad_clip}"
            )
        if self.val_rotations < 1:
            raise ValueError(f"TrainConfig.val_rotations: expected >= 1, got {self.val_rotations}")
        if not 0.0 <= self.ema_decay < 1.0:
            raise ValueError(
                f"TrainConfig.ema_decay: expected 0 <= decay < 1, got {self.ema_decay}"
            )
        if not self.weight_decay >= 0.0:
            raise ValueError(
                f"TrainConfig.weight_decay: expected a decay >= 0, got {self.weight_decay}"
            )
        if self.test_rotations < 0:
            raise ValueError(
                f"TrainConfig.test_rotations: expected 0 (the predictor's default) or more, got "
                f"{self.test_rotations}"
            )
        if self.ema_start < 0:
            raise ValueError(f"TrainConfig.ema_start: expected a step >= 0, got {self.ema_start}")
        if self.ema_warmup < 2:
            raise ValueError(
                f"TrainConfig.ema_warmup: expected at least 2 (1 would freeze the average at "
                f"the initial weights), got {self.ema_warmup}"
            )


@dataclass
class Recipe:
    """How a checkpoint was trained: the settings ``s2t-gym train --recipe`` starts from."""

    train_config: TrainConfig
    model_config: Any
    train_files: list[str] | None
    """The sequence files it learned; None where the checkpoint does not say."""
    processes: int
    """Training processes (the global batch is ``processes`` x ``train_config.batch_size``)."""

    @classmethod
    def of(cls, predictor_name: str, checkpoint: str | os.PathLike[str]) -> Recipe:
        """The recipe recorded in ``checkpoint``: a file or shipped weights' name.

        Fields a checkpoint predates take their defaults, which are what it was trained with;
        the test rotations are those its predictor averages.
        """
        predictor = learned_predictor_class(predictor_name)
        data, source = predictor.read_checkpoint(checkpoint)
        if data.get("predictor") != predictor.name:
            raise ValueError(
                f"{source}: checkpoint of predictor {data.get('predictor')!r}, expected "
                f"{predictor.name!r}"
            )
        if "train_config" not in data:
            raise ValueError(
                f"{source}: no 'train_config' entry, so no recipe; name shipped weights "
                f"({', '.join(predictor.shipped_datasets())}) or a file from `s2t-gym train`"
            )
        settings = {**data["train_config"], "test_rotations": int(data.get("test_rotations") or 0)}
        return cls(
            train_config=config_from_dict(TrainConfig, settings),
            model_config=config_from_dict(predictor.config_class, data.get("config", {})),
            train_files=data.get("train_files"),
            processes=int(data.get("processes", 1)),
        )


def noam_rate(step: int, config: TrainConfig, d_model: int) -> float:
    """The paper's rate d^-0.5 min(s^-0.5, s w^-1.5) at 0-based ``step`` (or the constant
    ``lr``), then the decay."""
    s = step + 1
    if config.schedule == "constant":
        rate = config.lr
    else:
        rate = config.lr_scale * d_model**-0.5 * min(s**-0.5, s * config.warmup**-1.5)
    if config.decay_steps and step >= config.steps - config.decay_steps:
        rate *= max(config.steps - step, 0) / config.decay_steps
    return rate
