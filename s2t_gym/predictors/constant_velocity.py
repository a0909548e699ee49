"""Constant velocity: the paper's CV baseline, "the average velocity of history trajectories"."""

from __future__ import annotations

from typing import cast

import numpy as np

from s2t_gym.data.scenes import FUTURE_STEPS, HISTORY_STEPS
from s2t_gym.predictors.base import Predictor


class ConstantVelocity(Predictor):
    """Extrapolates each agent's average history velocity from its last observed position.

    The velocity is (last observed - first observed position) / frames between them, so
    gaps in the history are bridged; an agent seen once stands still.
    """

    name = "cv"

    def predict_batch(
        self, history: np.ndarray, history_mask: np.ndarray, category: np.ndarray
    ) -> np.ndarray:
        seen = cast(np.ndarray, history_mask.any(axis=2))  # (B, N)
        first = np.argmax(history_mask, axis=2)  # (B, N)
        last = HISTORY_STEPS - 1 - np.argmax(history_mask[:, :, ::-1], axis=2)  # (B, N)
        xy = history[..., :2]  # (B, N, T, 2)
        first_xy = np.take_along_axis(xy, first[..., None, None], axis=2)[:, :, 0]  # (B, N, 2)
        last_xy = np.take_along_axis(xy, last[..., None, None], axis=2)[:, :, 0]  # (B, N, 2)
        span = np.maximum(last - first, 1)[..., None]
        velocity = np.where((last > first)[..., None], (last_xy - first_xy) / span, 0.0)
        # Frames from the last observation to each future frame (more when it was seen early).
        ahead = (HISTORY_STEPS - 1 - last)[..., None] + np.arange(1, FUTURE_STEPS + 1)
        future = last_xy[:, :, None, :] + velocity[:, :, None, :] * ahead[..., None]
        return np.where(seen[:, :, None, None], future, 0.0).astype(np.float32)
