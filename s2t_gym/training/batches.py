"""Training windows as batches: bucketed by agent count, padded per batch, augmented."""

from __future__ import annotations

import math

import numpy as np
import torch

from s2t_gym.data.scenes import NUM_CATEGORY_VALUES, SceneBatch
from s2t_gym.metrics import CATEGORY_TYPES, CATEGORY_WEIGHTS
from s2t_gym.predictors.learned import rotate_history, rotate_xy
from s2t_gym.training.config import TrainConfig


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
    """(NUM_CATEGORY_VALUES,) loss weight per object type: metric weight / frequency, mean 1
    over scored points."""
    scored = windows.future_mask & windows.considered[:, :, None]
    scored_types = windows.future_category[scored]
    counts = np.bincount(scored_types, minlength=NUM_CATEGORY_VALUES).astype(np.float64)
    weights = np.zeros(NUM_CATEGORY_VALUES)
    for c, types in CATEGORY_TYPES.items():
        share = counts[list(types)].sum()
        if share:
            weights[list(types)] = CATEGORY_WEIGHTS[c] / share
    weights *= counts.sum() / max((weights * counts).sum(), 1e-12)
    return torch.tensor(weights, dtype=torch.float32)


def rotate_scenes(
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
        batch = rotate_scenes(batch, generator, config.rotation_step, config.rotation_jitter)
    if config.agent_dropout:
        batch = drop_agents(batch, generator, config.agent_dropout)
    return batch


def seeded_generator(seed: int, index: int, stream: int) -> torch.Generator:
    """A generator for one (epoch or step, stream): randomness that survives a restart."""
    return torch.Generator().manual_seed(((seed * 1_000_003 + index) * 1009 + stream) % 2**63)
