"""One training loop for every learned predictor (``s2t-gym train``).

The predictor is named in the registry; its class (a ``LearnedPredictor``) gives the model
and config classes. The loop: windows of the training files bucketed by agent count and
padded per batch; a random true rotation of each scene (and, optionally, agents removed at
random); a masked loss on future positions or steps, weighted per category by the metric's
weight over the category's frequency; Adam (AdamW with weight decay) with the Noam or a
constant schedule and an optional final linear decay; an exponential moving average of the
weights (or their plain mean from a given step); validation with the official metric on
held-out whole files, keeping the best checkpoint; TensorBoard logs; atomic checkpoints
from which a killed run resumes.

All randomness of a step (batch order, rotations, removed agents, dropout) is a function of
the seed, the step and the rank, so a resumed run is the same as an uninterrupted one. Under
``torchrun`` the same command trains with DistributedDataParallel (gloo on CPU, nccl on GPU).
"""

from __future__ import annotations

import contextlib
import copy
import dataclasses
import logging
import math
import os
import re
import signal
import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import IO, Any

import numpy as np
import torch
import torch.distributed as dist
from torch import nn

try:
    import fcntl
except ImportError:  # Windows: runs are not locked there
    fcntl = None  # type: ignore[assignment]

from s2t_gym.data.scenes import SceneBatch
from s2t_gym.metrics import CATEGORY_TYPES, CATEGORY_WEIGHTS, DisplacementMetrics
from s2t_gym.predictors.base import predictor_class
from s2t_gym.predictors.learned import (
    LearnedPredictor,
    config_from_dict,
    load_checkpoint_file,
    rotate_history,
    rotate_xy,
    save_checkpoint,
)

logger = logging.getLogger(__name__)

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
        predictor = predictor_class(predictor_name)
        if not (isinstance(predictor, type) and issubclass(predictor, LearnedPredictor)):
            raise ValueError(f"predictor {predictor_name!r} is not a learned predictor")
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


def update_average(average: nn.Module, model: nn.Module, step: int, config: TrainConfig) -> None:
    """Move the weight average toward ``model`` after 0-based ``step`` (``TrainConfig.ema_*``).

    The decay starts low, so the start's weights fade out quickly. Buffers (batch-norm
    statistics) are not averaged: the average takes the current ones.
    """
    since = step - config.ema_start
    decay = min(config.ema_decay, (1 + since) / (config.ema_warmup + since)) if since >= 0 else 0
    with torch.no_grad():
        for kept, current in zip(average.parameters(), model.parameters(), strict=True):
            kept.lerp_(current, 1.0 - decay)
        for kept_buffer, buffer in zip(average.buffers(), model.buffers(), strict=True):
            kept_buffer.copy_(buffer)


def _tensors(batch: SceneBatch) -> dict[str, torch.Tensor]:
    return {
        "history": torch.from_numpy(batch.history),
        "history_mask": torch.from_numpy(batch.history_mask),
        "category": torch.from_numpy(batch.category),
        "future": torch.from_numpy(batch.future),
        "future_mask": torch.from_numpy(batch.future_mask),
        "future_category": torch.from_numpy(batch.future_category),
    }


class WindowSet:
    """Windows of some files as tensors, cut into batches padded only to their widest scene."""

    def __init__(self, windows: SceneBatch) -> None:
        scored = (windows.future_mask & windows.considered[:, :, None]).any(axis=(1, 2))
        # Windows with nothing to score carry no loss (and would leave DDP with unused weights).
        self.windows = windows[np.flatnonzero(scored)].compact()
        self.data = _tensors(self.windows)
        self.width = windows.agent_mask.sum(axis=1)[scored]
        self.size = int(scored.sum())

    def batch(self, index: np.ndarray) -> dict[str, torch.Tensor]:
        """The windows ``index`` with trailing padding slots dropped."""
        width = max(int(self.width[index].max()), 1)
        return {k: v[index, :width] for k, v in self.data.items()}

    def batches(self, batch_size: int, generator: torch.Generator) -> list[np.ndarray]:
        """One epoch: shuffled windows, sorted by agent count within chunks of 16 batches."""
        order = torch.randperm(self.size, generator=generator).numpy()
        chunk = 16 * batch_size
        out = []
        for start in range(0, self.size, chunk):
            part = order[start : start + chunk]
            part = part[np.argsort(self.width[part], kind="stable")]
            out += [part[i : i + batch_size] for i in range(0, part.size, batch_size)]
        shuffled = torch.randperm(len(out), generator=generator).tolist()
        return [out[i] for i in shuffled]


def category_weights(windows: SceneBatch) -> torch.Tensor:
    """(6,) loss weight per object type: metric weight / frequency, mean 1 over scored points."""
    scored = windows.future_mask & windows.considered[:, :, None]
    types = windows.future_category[scored]
    counts = np.bincount(types, minlength=6).astype(np.float64)
    weights = np.zeros(6)
    for c, types in CATEGORY_TYPES.items():
        share = counts[list(types)].sum()
        if share:
            weights[list(types)] = CATEGORY_WEIGHTS[c] / share
    weights *= counts.sum() / max((weights * counts).sum(), 1e-12)
    return torch.tensor(weights, dtype=torch.float32)


def trajectory_loss(
    prediction: torch.Tensor,
    batch: dict[str, torch.Tensor],
    config: TrainConfig,
    weights: torch.Tensor | None,
) -> torch.Tensor:
    """Masked loss over the considered agents' known future points; (B, N, 6, 2) prediction."""
    future = batch["future"]
    scored = batch["future_mask"] & batch["history_mask"][:, :, -1:]  # (B, N, 6)
    diff = prediction - future  # (B, N, 6, 2)
    if config.target == "displacements":
        last = batch["history"][:, :, -1:, :2]  # (B, N, 1, 2)
        step_pred = prediction - torch.cat([last, prediction[:, :, :-1]], dim=2)
        step_true = future - torch.cat([last, future[:, :, :-1]], dim=2)
        diff = step_pred - step_true
        # A step is known where the point before it is too.
        scored = scored & torch.cat([scored[:, :, :1], scored[:, :, :-1]], dim=2)
    weight = scored.float()
    if weights is not None:
        weight = weight * weights[batch["future_category"]]
    if config.loss == "l2":
        per_point = (diff.pow(2).sum(-1) + 1e-9).sqrt()
    elif config.loss == "mse":
        per_point = diff.pow(2).sum(-1)
    else:
        per_point = diff.abs().sum(-1)
    return (per_point * weight).sum() / scored.sum().clamp(min=1)


def augment(
    batch: dict[str, torch.Tensor],
    generator: torch.Generator,
    step_degrees: float = 0.0,
    jitter_degrees: float = 0.0,
) -> dict[str, torch.Tensor]:
    """Turn every scene by its own random angle about the scene centre (a true rotation).

    Any angle when ``step_degrees`` is 0, else a random multiple of ``step_degrees`` plus a
    uniform turn within +-``jitter_degrees``.
    """
    scenes = batch["history"].shape[0]
    if step_degrees > 0:
        turns = round(360.0 / step_degrees)
        multiple = torch.randint(turns, (scenes,), generator=generator)
        angle = multiple.to(torch.float32) * math.radians(step_degrees)
        if jitter_degrees > 0:
            jitter = torch.rand(scenes, generator=generator) * 2 - 1
            angle = angle + jitter * math.radians(jitter_degrees)
    else:
        angle = torch.rand(scenes, generator=generator) * (2 * math.pi)
    out = dict(batch)
    out["history"] = rotate_history(batch["history"], angle)
    out["future"] = rotate_xy(batch["future"], angle[:, None, None])
    return out


def drop_agents(
    batch: dict[str, torch.Tensor], generator: torch.Generator, share: float
) -> dict[str, torch.Tensor]:
    """Remove each agent slot with probability ``share``: it holds padding's values from then
    on (masks off, zeros), so it is neither an input to the others nor scored. The slots
    left keep their places: the batch may have holes, which every model masks out."""
    kept = torch.rand(batch["history"].shape[:2], generator=generator) >= share  # (B, N)
    out = {}
    for key, value in batch.items():  # every value is (B, N, ...)
        slot_kept = kept.view(*kept.shape, *[1] * (value.dim() - 2))
        out[key] = value & slot_kept if value.dtype == torch.bool else value * slot_kept
    return out


def augmented(
    batch: dict[str, torch.Tensor], generator: torch.Generator, config: TrainConfig
) -> dict[str, torch.Tensor]:
    """The recipe's augmentations of a training batch: its turns, then its removed agents."""
    if config.rotate:
        batch = augment(batch, generator, config.rotation_step, config.rotation_jitter)
    if config.agent_dropout:
        batch = drop_agents(batch, generator, config.agent_dropout)
    return batch


def make_optimizer(model: nn.Module, config: TrainConfig) -> torch.optim.Optimizer:
    """The recipe's Adam (AdamW with weight decay); its rate is set at every step."""
    adam = torch.optim.AdamW if config.weight_decay else torch.optim.Adam
    # The fused step updates all of the model's small tensors in one kernel: on CPU about 7 x
    # faster than the default multi-tensor step (benchmarks/RESULTS.md).
    return adam(
        model.parameters(),
        lr=0.0,
        betas=(0.9, 0.98),
        eps=1e-9,
        weight_decay=config.weight_decay,
        fused=True,
    )


def optimizer_step(
    trained: nn.Module,
    optimizer: torch.optim.Optimizer,
    batch: dict[str, torch.Tensor],
    config: TrainConfig,
    weights: torch.Tensor | None,
    rate: float,
) -> torch.Tensor:
    """One step at learning rate ``rate``: forward in training mode, the loss, backward,
    clipping, the update; returns the loss. ``trained``: the model or its DDP wrapper."""
    for group in optimizer.param_groups:
        group["lr"] = rate
    trained.train()
    prediction = trained(batch["history"], batch["history_mask"], batch["category"])
    loss = trajectory_loss(prediction, batch, config, weights)
    if not loss.requires_grad:
        # No agent left to predict (all removed at random): nothing to learn, but backward
        # must run, as DDP's other processes wait for this one's gradients.
        loss = loss + sum(0.0 * p.sum() for p in trained.parameters())
    optimizer.zero_grad(set_to_none=True)
    loss.backward()
    if config.grad_clip:
        nn.utils.clip_grad_norm_(trained.parameters(), config.grad_clip)
    optimizer.step()
    return loss


SELECTION_KEY = "weighted_ADE"
"""Validation key that picks the best checkpoint: WSADE renormalised over present categories."""


def validate(
    predictor: LearnedPredictor, windows: WindowSet, batch_size: int = 128
) -> dict[str, float]:
    """The official metric of ``predictor`` over ``windows`` (batched by agent count)."""
    metrics = DisplacementMetrics()
    order = np.argsort(windows.width, kind="stable")
    device = next(predictor.model.parameters()).device
    for start in range(0, order.size, batch_size):
        index = order[start : start + batch_size]
        batch = windows.batch(index)
        prediction = predictor.predict_tensors(
            *(batch[k].to(device) for k in ("history", "history_mask", "category"))
        )
        metrics.update(
            prediction.cpu().numpy(),
            batch["future"].numpy(),
            batch["future_mask"].numpy(),
            batch["future_category"].numpy(),
            batch["history_mask"][:, :, -1].numpy(),
        )
    # WSADE is NaN where a category never occurs (highway traffic has vehicles only); the
    # renormalised weighted error equals WSADE otherwise, so it selects checkpoints everywhere.
    return {**metrics.result(), SELECTION_KEY: metrics.weighted_error()}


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


def train(
    predictor_name: str,
    train_windows: SceneBatch,
    val_windows: SceneBatch | None,
    out: str | os.PathLike[str],
    config: TrainConfig | None = None,
    model_config: Any = None,
    resume: bool = False,
    minutes: float | None = None,
    log_dir: str | os.PathLike[str] | None = None,
    progress: bool = True,
    device: str | torch.device = "cpu",
) -> dict[str, Any]:
    """Train ``predictor_name``; write the best (or last) model to ``out``.

    The resumable training state goes to ``<out>.state.pt`` every ``checkpoint_every`` steps;
    ``resume=True`` continues from it. Without ``resume``, an ``out`` or state already there
    is an error, never overwritten; so is a resume whose predictor, configs, training or
    validation files or processes differ from the state's, except a new ``checkpoint_every``,
    or a new ``steps`` (not below the state's step) or ``decay_steps`` that leaves the rates
    of the steps taken unchanged. An ``out`` without its state is refused too, unless a run of
    these very settings wrote it before its first state was saved: that run starts afresh.

    Stops after ``config.steps`` steps, or at the first step to end past ``minutes`` of
    wall-clock time; a SIGINT or SIGTERM ends the step in progress, saves the state and
    raises ``KeyboardInterrupt``. Returns a summary: step reached, best validation scores,
    seconds spent by this call and by all the calls of the run (``train_seconds``, resumed
    ones included), and this process's trained ``model`` (the nn.Module).
    """
    distributed = dist.is_available() and dist.is_initialized()
    with _run_lock(Path(out), enabled=not distributed or dist.get_rank() == 0):
        return _train(
            predictor_name,
            train_windows,
            val_windows,
            out,
            config,
            model_config,
            resume,
            minutes,
            log_dir,
            progress,
            device,
        )


@contextlib.contextmanager
def _run_lock(out: Path, enabled: bool) -> Iterator[None]:
    """Hold ``.<out>.lock`` for the run: a second run on the same ``out`` is refused rather
    than writing over this one's files. The lock file goes when the run ends, and so do the
    folders made for ``out`` if the run wrote nothing into them (a run refused by its checks)."""
    if not enabled or fcntl is None:
        yield
        return
    made = [folder for folder in (out.parent, *out.parent.parents) if not folder.exists()]
    out.parent.mkdir(parents=True, exist_ok=True)
    path = out.with_name(f".{out.name}.lock")
    try:
        handle = _locked(path, out)
        try:
            # Half-written checkpoints of a run killed mid-write: no one else writes them now.
            # ``replace_atomically`` names them .<name>.<random>.tmp; other files' are left.
            written = re.compile(rf"\.{re.escape(out.name)}(\.state\.pt)?\.[^.]+\.tmp")
            left = [p for p in out.parent.glob(f".{out.name}.*.tmp") if written.fullmatch(p.name)]
            for temporary in left:
                temporary.unlink(missing_ok=True)
            if left:
                logger.info(
                    "removed %d temporary file(s) a killed run left beside %s", len(left), out
                )
            yield
        finally:
            # Removed while still held, so a run that opened it meanwhile sees it gone.
            path.unlink(missing_ok=True)
            handle.close()
    finally:
        for folder in made:  # the deepest first; one that holds anything stays, and its parents
            try:
                folder.rmdir()
            except OSError:
                break


def _locked(path: Path, out: Path) -> IO[str]:
    """``path`` opened and locked, the file that is at ``path`` now (not one a finished run
    removed after this run opened it)."""
    while True:
        handle = open(path, "w")
        try:
            fcntl.flock(handle, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            handle.close()
            raise ValueError(
                f"{out}: another run is training into it now; wait for it to end or choose "
                "another --out"
            ) from None
        try:
            current = os.stat(path).st_ino == os.fstat(handle.fileno()).st_ino
        except FileNotFoundError:
            current = False
        if current:
            return handle
        handle.close()


def _train(
    predictor_name: str,
    train_windows: SceneBatch,
    val_windows: SceneBatch | None,
    out: str | os.PathLike[str],
    config: TrainConfig | None,
    model_config: Any,
    resume: bool,
    minutes: float | None,
    log_dir: str | os.PathLike[str] | None,
    progress: bool,
    device: str | torch.device,
) -> dict[str, Any]:
    config = config or TrainConfig()
    cls = predictor_class(predictor_name)
    if not (isinstance(cls, type) and issubclass(cls, LearnedPredictor)):
        raise ValueError(
            f"predictor {predictor_name!r} is not a learned predictor; nothing to train"
        )
    model_config = model_config if model_config is not None else cls.config_class()
    out = Path(out)
    state_path = out.with_name(out.name + ".state.pt")
    distributed = dist.is_available() and dist.is_initialized()
    rank, world = (dist.get_rank(), dist.get_world_size()) if distributed else (0, 1)

    train_files = sorted({Path(str(source)).name for source in train_windows.source})
    if val_windows is not None and len(val_windows) == 0:
        val_windows = None  # no windows: a run without validation
    val_files = (
        sorted({Path(str(s)).name for s in val_windows.source}) if val_windows is not None else []
    )
    shared = sorted(set(train_files) & set(val_files))
    if shared:
        raise ValueError(
            f"the files {shared} are both trained on and validated on, so validation would "
            "pick weights by data they learned; validate on other files (or on none)"
        )
    if not resume and (state_path.exists() or out.exists()):
        raise ValueError(
            f"{out}: a run's files are there already ({out.name}"
            f"{' and its state' if state_path.exists() else ''}); pass --resume "
            "(resume=True) to continue that run, or choose another --out"
        )
    if resume and out.exists() and not state_path.exists():
        if _published_by(out, cls.name, model_config, config, train_files):
            # Killed before its first state was saved: it starts afresh and writes them again.
            logger.warning(
                "%s: this run's weights from before its first state; starting afresh", out
            )
        else:
            raise ValueError(
                f"{out}: a model is there without its state {state_path.name}, so there is no "
                "run to resume and a new one would overwrite it; choose another --out"
            )
    device = torch.device(device)
    torch.manual_seed(config.seed)
    model = cls.model_class(model_config).to(device)
    ema = copy.deepcopy(model) if config.ema_decay else None
    optimizer = make_optimizer(model, config)
    summary: dict[str, Any] = {"best": None, "best_step": None, "history": []}
    step = 0
    width = getattr(model_config, "d_model", None)
    d_model = int(width or 1)  # unused by the constant schedule
    if resume and state_path.is_file():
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
                f"{state_path}: cannot resume, it is a run of {state['predictor']!r}, "
                f"not {cls.name!r}"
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
        recorded = (("train_files", train_files), ("val_files", val_files), ("processes", world))
        for key, current in recorded:
            if state.get(key, current) != current:
                changed.append(f"{key}: {_brief(state[key])} -> {_brief(current)}")
        before = TrainConfig(**{f.name: saved[f.name] for f in dataclasses.fields(TrainConfig)})
        if any(
            noam_rate(s, before, d_model) != noam_rate(s, config, d_model)
            for s in range(state["step"])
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
        model.load_state_dict(state["model"])
        optimizer.load_state_dict(state["optimizer"])
        if ema is not None:
            ema.load_state_dict(state["ema"])
        step, summary = state["step"], state["summary"]
        logger.info("resuming %s from step %d", state_path, step)

    if config.schedule == "noam" and width is None:
        raise ValueError(
            f"schedule 'noam' scales the rate by the model's width d_model, which "
            f"{type(model_config).__name__} has not; train {cls.name} with schedule "
            "'constant' (--schedule constant --lr RATE) or its recipe (--recipe apolloscape)"
        )
    trained: nn.Module = model
    if distributed:
        ids = [device.index] if device.type == "cuda" else None
        trained = nn.parallel.DistributedDataParallel(model, device_ids=ids)
    data = WindowSet(train_windows)
    validation = WindowSet(val_windows) if val_windows is not None else None
    weights = category_weights(data.windows).to(device) if config.category_weights else None
    per_epoch = len(data.batches(config.batch_size, torch.Generator())) // world
    if per_epoch < 1:
        raise ValueError(f"{data.size} training windows are too few for {world} x batch size")
    if data.size < config.batch_size and rank == 0:
        logger.warning(
            "batch size %d is more than the %d training windows: each step trains on all of them",
            config.batch_size,
            data.size,
        )
    # A resumed run's log drops what a killed call logged after its last saved step.
    writer = _writer(log_dir, step) if rank == 0 and log_dir is not None else None
    bar = _progress(step, config.steps, enabled=progress and rank == 0)
    started = time.monotonic()
    epoch_cache: tuple[int, list[np.ndarray]] = (-1, [])
    earlier_seconds = summary.get("train_seconds", 0.0)  # of the runs this one resumes

    def save_state() -> None:
        summary["train_seconds"] = earlier_seconds + time.monotonic() - started
        state = {
            "predictor": cls.name,
            "config": dataclasses.asdict(model_config),
            "train_config": dataclasses.asdict(config),
            "model": model.state_dict(),
            "optimizer": optimizer.state_dict(),
            "ema": ema.state_dict() if ema is not None else None,
            "step": step,
            "summary": summary,
            "train_files": train_files,
            "val_files": val_files,
            "processes": world,
            "threads": torch.get_num_threads(),
        }
        save_checkpoint(state_path, state)

    def publish(scores: dict[str, float] | None, select: bool = True) -> None:
        """Write ``out`` when the validated weights are the best so far (or no validation);
        with ``select`` False, write them without making them the best to beat."""
        final = ema if ema is not None else model
        best = summary["best"]
        # States saved before the selection key existed resume with their WSADE.
        if (
            scores is None
            or best is None
            or scores[SELECTION_KEY] < best.get(SELECTION_KEY, best["WSADE"])
        ):
            if scores is not None and select:
                summary["best"], summary["best_step"] = scores, step
            cls(
                model_config,
                copy.deepcopy(final),
                config.test_rotations or None,
                train_files=train_files,
            ).save(
                out,
                train_config=dataclasses.asdict(config),
                processes=world,
                step=step,
                scores=scores,
            )

    def validate_and_publish(windows: WindowSet, select: bool = True) -> None:
        final = ema if ema is not None else model
        scores = validate(cls(model_config, final, config.val_rotations), windows)
        if select:
            summary["history"].append(
                {"step": step, **{k: scores[k] for k in ("WSADE", "WSFDE", SELECTION_KEY)}}
            )
        publish(scores, select)
        logger.info(
            "step %d loss %.4f val WSADE %.4f WSFDE %.4f %s %.4f%s",
            step,
            loss_value,
            scores["WSADE"],
            scores["WSFDE"],
            SELECTION_KEY,
            scores[SELECTION_KEY],
            "" if select else " (published outside the selection)",
        )
        if writer is not None and select:
            for key in ("WSADE", "WSFDE", "ADEv", "ADEp", "ADEb", SELECTION_KEY):
                writer.add_scalar(f"val/{key}", scores[key], step)

    loss_value, signalled = float("nan"), False
    interrupted = _Interrupts()
    try:
        while step < config.steps:
            epoch, position = divmod(step, per_epoch)
            if epoch_cache[0] != epoch:
                epoch_cache = (
                    epoch,
                    data.batches(config.batch_size, _generator(config.seed, epoch, 0)),
                )
            index = epoch_cache[1][position * world + rank]
            generator = _generator(config.seed, step, rank + 1)
            torch.manual_seed(int(torch.randint(2**62, (1,), generator=generator)))
            batch = augmented(data.batch(index), generator, config)
            batch = {k: v.to(device) for k, v in batch.items()}
            rate = noam_rate(step, config, d_model)
            loss = optimizer_step(trained, optimizer, batch, config, weights, rate)
            if ema is not None:
                update_average(ema, model, step, config)
            step += 1
            # Checked after a step, so that every call trains at least one and never publishes
            # weights it did not train; under DDP every rank stops at the same step.
            late = minutes is not None and time.monotonic() - started > 60 * minutes
            late, signalled, loss_value = _across_ranks(
                late, interrupted.received, float(loss.detach()), distributed, device
            )
            if writer is not None:
                writer.add_scalar("train/loss", loss_value, step)
                writer.add_scalar("train/lr", noam_rate(step - 1, config, d_model), step)
            if rank == 0:
                if validation is not None and (
                    step % config.val_every == 0 or step == config.steps
                ):
                    validate_and_publish(validation)
                elif validation is None and step % config.checkpoint_every == 0:
                    publish(None)
                if step % config.checkpoint_every == 0 or step == config.steps:
                    save_state()
                bar.update(1)
                best = summary["best"]
                bar.set_postfix(
                    loss=f"{loss_value:.3f}",
                    val_WSADE=f"{best.get(SELECTION_KEY, best['WSADE']):.3f}" if best else "-",
                    refresh=False,  # redraws follow the bar's mininterval, not every step
                )
            if late or signalled:
                break
    finally:
        interrupted.restore()
    stopped = step < config.steps
    if rank == 0:
        if stopped and signalled:
            logger.warning("interrupted at step %d; resume with --resume", step)
        elif stopped:
            logger.info("stopping after %.1f minutes at step %d", minutes, step)
        if validation is None:
            publish(None)
        elif stopped and summary["best"] is None and not signalled:
            # Stopped by the clock before the first validation: the weights so far, outside
            # the selection, so that resuming picks the same best as an unbroken run.
            validate_and_publish(validation, select=False)
        save_state()
        bar.close()
        if writer is not None:
            writer.close()
    if distributed:
        dist.barrier()
    if stopped and signalled:
        raise KeyboardInterrupt(f"interrupted at step {step}; its state is in {state_path}")
    seconds = time.monotonic() - started
    summary.update(
        step=step,
        loss=loss_value,
        seconds=seconds,
        train_seconds=earlier_seconds + seconds,
        model=model,
    )
    return summary


def _published_by(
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


def _across_ranks(
    late: bool, signalled: bool, loss: float, distributed: bool, device: torch.device
) -> tuple[bool, bool, float]:
    """Whether time is up and whether a signal came, on this rank or (under DDP) any; and the
    step's loss, averaged over the ranks."""
    if not distributed:
        return late, signalled, loss
    world = dist.get_world_size()
    # On the training device: nccl reduces GPU tensors only.
    totals = torch.tensor([float(late), float(signalled), loss], dtype=torch.float64, device=device)
    dist.all_reduce(totals)
    return bool(totals[0]), bool(totals[1]), float(totals[2]) / world


class _Interrupts:
    """Ctrl-C and SIGTERM during training: the first is noted, so that the step in progress
    ends and its state is saved; another, a second or more later, stops at once."""

    RELAYED_SECONDS = 1.0
    """torchrun relays a terminal's Ctrl-C to its workers, which the terminal sent them too:
    one key press arrives twice within this time."""

    def __init__(self) -> None:
        self.received = False
        self._first = 0.0
        self._before: dict[int, Any] = {}
        if threading.current_thread() is threading.main_thread():
            for signum in (signal.SIGINT, signal.SIGTERM):
                before = signal.getsignal(signum)
                # A signal the process ignores stays ignored; one handled outside Python
                # (None) is left alone, as it could not be put back.
                if before not in (signal.SIG_IGN, None):
                    self._before[signum] = signal.signal(signum, self._note)

    def _note(self, signum: int, frame: Any) -> None:
        if not self.received:
            self.received, self._first = True, time.monotonic()
            logger.warning("%s: stopping after this step", signal.Signals(signum).name)
        elif time.monotonic() - self._first > self.RELAYED_SECONDS:
            raise KeyboardInterrupt

    def restore(self) -> None:
        for signum, handler in self._before.items():
            signal.signal(signum, handler)
        self._before.clear()


def _generator(seed: int, index: int, stream: int) -> torch.Generator:
    """A generator for one (epoch or step, stream): randomness that survives a restart."""
    return torch.Generator().manual_seed(((seed * 1_000_003 + index) * 1009 + stream) % 2**63)


def _writer(log_dir: str | os.PathLike[str], step: int) -> Any:
    from torch.utils.tensorboard import SummaryWriter

    return SummaryWriter(str(log_dir), purge_step=step + 1 if step else None)


def _progress(start: int, total: int, enabled: bool) -> Any:
    from tqdm import tqdm

    return tqdm(total=total, initial=start, disable=not enabled, mininterval=5.0, desc="train")
