"""The official ApolloScape trajectory metric, as an accumulator over an evaluation run.

Rules (the leaderboard's, to the last digit):

* considered objects: every object present at the last history frame, of any type;
* an (object, future frame) pair is scored where ground truth exists at that frame and its
  ground-truth type is not 5 (others); its category is the ground-truth type there:
  1 and 2 vehicle, 3 pedestrian, 4 bicycle;
* ADE of a category is the mean displacement over all its scored pairs, pooled over every
  window of the run (not a mean of per-object means); FDE is the same at the 6th future frame;
* a considered object without a prediction costs 100 m at each of its scored pairs;
* WSADE = 0.20 ADEv + 0.58 ADEp + 0.22 ADEb, and WSFDE with the same weights.

Arrays follow the ``(batch, agents, time, xy)`` order of ``s2t_gym.data.scenes``; this module
needs nothing else from the package.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

METRIC_CATEGORIES = ("v", "p", "b")
CATEGORY_WEIGHTS = {"v": 0.20, "p": 0.58, "b": 0.22}
CATEGORY_TYPES = {"v": (1, 2), "p": (3,), "b": (4,)}
"""The ApolloScape object types each metric category scores (5, others, is never scored)."""
MISSING_PREDICTION_ERROR = 100.0
TABLE_COLUMNS = ("WSADE", "ADEv", "ADEp", "ADEb", "WSFDE", "FDEv", "FDEp", "FDEb")


def _check(name: str, value: np.ndarray, shape: tuple[int, ...]) -> np.ndarray:
    if value.shape != shape:
        raise ValueError(f"{name}: expected shape {shape}, got {value.shape}")
    return value


@dataclass
class DisplacementMetrics:
    """Accumulates ADE/FDE per category over windows; ``result()`` gives Table 1's columns."""

    ade_sum: dict[str, float] = field(default_factory=lambda: dict.fromkeys(METRIC_CATEGORIES, 0.0))
    ade_count: dict[str, int] = field(default_factory=lambda: dict.fromkeys(METRIC_CATEGORIES, 0))
    fde_sum: dict[str, float] = field(default_factory=lambda: dict.fromkeys(METRIC_CATEGORIES, 0.0))
    fde_count: dict[str, int] = field(default_factory=lambda: dict.fromkeys(METRIC_CATEGORIES, 0))
    windows: int = 0

    def update(
        self,
        prediction: np.ndarray,
        future: np.ndarray,
        future_mask: np.ndarray,
        future_category: np.ndarray,
        considered: np.ndarray,
        predicted: np.ndarray | None = None,
    ) -> dict[str, float]:
        """Score a batch of windows and add it to the run.

        Args:
            prediction: (B, N, T, 2) predicted x, y, in the frame of ``future``.
            future: (B, N, T, 2) ground-truth x, y.
            future_mask: (B, N, T) bool, ground truth exists.
            future_category: (B, N, T) int, ground-truth object type (1..5).
            considered: (B, N) bool, present at the last history frame.
            predicted: (B, N) bool, the object has a prediction; default: all considered do.

        Returns:
            The batch's own scores (same keys as ``result()``).
        """
        future = np.asarray(future, np.float64)
        if future.ndim != 4 or future.shape[-1] != 2:
            raise ValueError(f"future: expected shape (B, N, T, 2), got {future.shape}")
        b, n, t, _ = future.shape
        prediction = _check("prediction", np.asarray(prediction, np.float64), (b, n, t, 2))
        future_mask = _check("future_mask", np.asarray(future_mask, bool), (b, n, t))
        future_category = _check("future_category", np.asarray(future_category), (b, n, t))
        considered = _check("considered", np.asarray(considered, bool), (b, n))
        if predicted is None:
            predicted = np.ones((b, n), bool)
        predicted = _check("predicted", np.asarray(predicted, bool), (b, n))

        scored = future_mask & considered[:, :, None] & (future_category != 5)
        error = np.linalg.norm(prediction - future, axis=-1)
        error = np.where(predicted[:, :, None], error, MISSING_PREDICTION_ERROR)
        unknown = scored & ~np.isfinite(future).all(-1)
        if unknown.any():
            index = tuple(int(i) for i in np.argwhere(unknown)[0])
            raise ValueError(
                f"future: the {future.shape} ground truth holds {future[index]} at the scored "
                f"(scene, agent, frame) {index}, not a finite x, y"
            )
        unscorable = scored & ~np.isfinite(error)
        if unscorable.any():
            index = tuple(int(i) for i in np.argwhere(unscorable)[0])
            raise ValueError(
                f"prediction: the {prediction.shape} prediction holds {prediction[index]} at "
                f"the scored (scene, agent, frame) {index}, not a finite x, y"
            )

        batch = DisplacementMetrics()
        for name, types in CATEGORY_TYPES.items():
            pairs = scored & np.isin(future_category, types)
            final = pairs[:, :, -1]
            batch.ade_sum[name] = float(error[pairs].sum())
            batch.ade_count[name] = int(pairs.sum())
            batch.fde_sum[name] = float(error[:, :, -1][final].sum())
            batch.fde_count[name] = int(final.sum())
        batch.windows = b
        self.merge(batch)
        return batch.result()

    def update_scenes(self, prediction: np.ndarray, scenes: Any) -> dict[str, float]:
        """Score ``prediction`` (B, N, T, 2) against a scene batch's ground truth.

        ``scenes`` is anything with ``future``, ``future_mask``, ``future_category`` and
        ``considered`` arrays (a ``SceneBatch``); this module stays free of its type.
        """
        return self.update(
            prediction,
            scenes.future,
            scenes.future_mask,
            scenes.future_category,
            scenes.considered,
        )

    def merge(self, other: DisplacementMetrics) -> None:
        """Add another accumulator's sums and counts to this one."""
        for name in METRIC_CATEGORIES:
            self.ade_sum[name] += other.ade_sum[name]
            self.ade_count[name] += other.ade_count[name]
            self.fde_sum[name] += other.fde_sum[name]
            self.fde_count[name] += other.fde_count[name]
        self.windows += other.windows

    def result(self) -> dict[str, float]:
        """Table 1's columns, plus counts per category and the number of windows.

        A category with no scored pair has NaN errors, and then so do WSADE and WSFDE.
        """
        out: dict[str, float] = {}
        for kind, sums, counts in (
            ("ADE", self.ade_sum, self.ade_count),
            ("FDE", self.fde_sum, self.fde_count),
        ):
            for name in METRIC_CATEGORIES:
                out[f"{kind}{name}"] = sums[name] / counts[name] if counts[name] else float("nan")
            out[f"WS{kind}"] = sum(
                CATEGORY_WEIGHTS[c] * out[f"{kind}{c}"] for c in METRIC_CATEGORIES
            )
        for name in METRIC_CATEGORIES:
            out[f"count_ADE{name}"] = self.ade_count[name]
            out[f"count_FDE{name}"] = self.fde_count[name]
        out["windows"] = self.windows
        return {key: out[key] for key in (*TABLE_COLUMNS, *sorted(set(out) - set(TABLE_COLUMNS)))}

    def share_of(self, whole: DisplacementMetrics) -> dict[str, float]:
        """This part's share of ``whole``'s WSADE and WSFDE, where this accumulator scored a
        subset of ``whole``'s pairs (e.g. one group of agents): its error sums over
        ``whole``'s counts, weighted. The shares of disjoint parts add up to ``whole``'s.
        """
        return {
            f"WS{kind}": sum(
                CATEGORY_WEIGHTS[c] * sums[c] / counts[c] for c in METRIC_CATEGORIES if counts[c]
            )
            for kind, sums, counts in (
                ("ADE", self.ade_sum, whole.ade_count),
                ("FDE", self.fde_sum, whole.fde_count),
            )
        }

    def weighted_error(self) -> float:
        """WSADE with its weights renormalised over the categories that have scored pairs.

        Equal to WSADE when every category is present; for a window with, say, no cyclist
        it is the weighted mean of the categories there. Used as the env's per-window reward.
        """
        present = [c for c in METRIC_CATEGORIES if self.ade_count[c]]
        if not present:
            return 0.0
        total = sum(CATEGORY_WEIGHTS[c] for c in present)
        return (
            sum(CATEGORY_WEIGHTS[c] * self.ade_sum[c] / self.ade_count[c] for c in present) / total
        )
