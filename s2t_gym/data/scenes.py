"""The one data type of s2t_gym: a padded batch of scenes.

Axis order everywhere: ``(batch, agents, time, features)``, written ``(B, N, T, F)``.
A *scene* (or *window*) is ``HISTORY_STEPS`` observed frames followed by ``FUTURE_STEPS``
frames to predict, at 2 Hz. Agent slots are padded; every array with holes has a boolean
mask. Positions are centred on the scene (``scene_centre``): ``global_xy = local_xy +
offset[b]``, with the offset kept in float64 so that predictions map back to global
coordinates exactly.

History features, in this order (see ``FEATURES``): x, y (m, centred), length, width (m),
heading (rad), category (1 small vehicle, 2 big vehicle, 3 pedestrian, 4 cyclist, 5 others).
ApolloScape's headings are not in the positions' frame: within one scene they are all turned
from the agents' directions of motion by one shared angle, which changes from scene to scene
(``s2t_gym.predictors.frames.heading_offset`` estimates it). highway-env's are in the
positions' frame.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, fields

import numpy as np

HISTORY_STEPS = 6
FUTURE_STEPS = 6
WINDOW_STEPS = HISTORY_STEPS + FUTURE_STEPS
FRAME_SECONDS = 0.5

FEATURES = ("x", "y", "length", "width", "heading", "category")
X, Y, LENGTH, WIDTH, HEADING, CATEGORY = range(len(FEATURES))
NUM_FEATURES = len(FEATURES)

SMALL_VEHICLE, BIG_VEHICLE, PEDESTRIAN, CYCLIST, OTHERS = 1, 2, 3, 4, 5
CATEGORIES = (SMALL_VEHICLE, BIG_VEHICLE, PEDESTRIAN, CYCLIST, OTHERS)
NUM_CATEGORY_VALUES = max(CATEGORIES) + 1
"""Category values 0 (padding) .. 5 (others)."""

_PER_SCENE_FIELDS = ("frame_id", "offset", "source")


@dataclass
class SceneBatch:
    """A padded batch of ``B`` scenes with up to ``N`` agents each.

    Agents of a scene are those observed in at least one history frame; they fill slots
    ``0 .. n-1`` in order of object id, the rest of the slots are padding.
    """

    history: np.ndarray
    """(B, N, HISTORY_STEPS, NUM_FEATURES) float32; zeros where ``history_mask`` is False."""
    history_mask: np.ndarray
    """(B, N, HISTORY_STEPS) bool: the agent was observed at that frame."""
    category: np.ndarray
    """(B, N) int64: the agent's category at its last observed history frame; 0 for padding."""
    future: np.ndarray
    """(B, N, FUTURE_STEPS, 2) float32: ground-truth future x, y (centred); zeros where unknown."""
    future_mask: np.ndarray
    """(B, N, FUTURE_STEPS) bool: ground truth exists at that future frame."""
    future_category: np.ndarray
    """(B, N, FUTURE_STEPS) int64: ground-truth category at each future frame; 0 where unknown."""
    agent_mask: np.ndarray
    """(B, N) bool: the slot holds a real agent."""
    agent_id: np.ndarray
    """(B, N) int64: the source's object id; -1 for padding."""
    frame_id: np.ndarray
    """(B, WINDOW_STEPS) int64: frame ids of the history then the future frames."""
    offset: np.ndarray
    """(B, 2) float64: the centring offset added back to get global coordinates."""
    source: np.ndarray
    """(B,) object (str): name of the sequence each scene comes from."""

    def __post_init__(self) -> None:
        self.validate()

    @property
    def batch_size(self) -> int:
        return int(self.history.shape[0])

    @property
    def num_agents(self) -> int:
        return int(self.history.shape[1])

    @property
    def considered(self) -> np.ndarray:
        """(B, N) bool: agents present at the last history frame, the ones to predict."""
        return self.history_mask[:, :, -1]

    def observation(self) -> dict[str, np.ndarray]:
        """The predictor/env observation dict of these scenes (views, no copies)."""
        return {
            "history": self.history,
            "history_mask": self.history_mask,
            "category": self.category,
        }

    def validate(self) -> None:
        """Check every array's shape and dtype; raise ValueError naming the field."""
        b, n = self.history.shape[:2] if self.history.ndim == 4 else (-1, -1)
        expected = {
            "history": ((b, n, HISTORY_STEPS, NUM_FEATURES), np.float32),
            "history_mask": ((b, n, HISTORY_STEPS), np.bool_),
            "category": ((b, n), np.int64),
            "future": ((b, n, FUTURE_STEPS, 2), np.float32),
            "future_mask": ((b, n, FUTURE_STEPS), np.bool_),
            "future_category": ((b, n, FUTURE_STEPS), np.int64),
            "agent_mask": ((b, n), np.bool_),
            "agent_id": ((b, n), np.int64),
            "frame_id": ((b, WINDOW_STEPS), np.int64),
            "offset": ((b, 2), np.float64),
            "source": ((b,), np.object_),
        }
        for name, (shape, dtype) in expected.items():
            value = getattr(self, name)
            if not isinstance(value, np.ndarray):
                raise TypeError(f"SceneBatch.{name}: expected a numpy array, got {type(value)}")
            if value.shape != shape or value.dtype != dtype:
                raise ValueError(
                    f"SceneBatch.{name}: expected shape {shape} and dtype {np.dtype(dtype)}, "
                    f"got shape {value.shape} and dtype {value.dtype}"
                )

    def __len__(self) -> int:
        return self.batch_size

    def __getitem__(self, index: int | slice | np.ndarray) -> SceneBatch:
        """Select scenes along the batch axis (an int keeps a batch axis of one)."""
        chosen = [int(index)] if isinstance(index, (int, np.integer)) else index
        return SceneBatch(**{f.name: getattr(self, f.name)[chosen] for f in fields(self)})

    def pad_agents(self, num_agents: int) -> SceneBatch:
        """Return the batch with exactly ``num_agents`` slots (extra slots are padding).

        Raises ValueError when a scene holds more real agents than that: never truncates.
        """
        used = int(self.agent_mask.sum(axis=1).max()) if self.batch_size else 0
        if used > num_agents:
            raise ValueError(
                f"a scene has {used} agents but only {num_agents} slots were requested; "
                "raise max_agents"
            )
        if num_agents == self.num_agents:
            return self
        if num_agents > self.num_agents:
            return SceneBatch.concatenate([self, self.empty(num_agents)])
        return SceneBatch(
            **{
                f.name: getattr(self, f.name)
                if f.name in _PER_SCENE_FIELDS
                else getattr(self, f.name)[:, :num_agents]
                for f in fields(self)
            }
        )

    @staticmethod
    def empty(num_agents: int = 1) -> SceneBatch:
        """A batch of no scenes with ``num_agents`` slots."""
        return SceneBatch(
            history=np.zeros((0, num_agents, HISTORY_STEPS, NUM_FEATURES), np.float32),
            history_mask=np.zeros((0, num_agents, HISTORY_STEPS), bool),
            category=np.zeros((0, num_agents), np.int64),
            future=np.zeros((0, num_agents, FUTURE_STEPS, 2), np.float32),
            future_mask=np.zeros((0, num_agents, FUTURE_STEPS), bool),
            future_category=np.zeros((0, num_agents, FUTURE_STEPS), np.int64),
            agent_mask=np.zeros((0, num_agents), bool),
            agent_id=np.zeros((0, num_agents), np.int64),
            frame_id=np.zeros((0, WINDOW_STEPS), np.int64),
            offset=np.zeros((0, 2)),
            source=np.zeros((0,), object),
        )

    @staticmethod
    def concatenate(batches: Sequence[SceneBatch]) -> SceneBatch:
        """Stack scenes of several batches, padding agents to the widest one."""
        if not batches:
            raise ValueError("SceneBatch.concatenate: got no batches")
        width = max(b.num_agents for b in batches)
        total = sum(b.batch_size for b in batches)
        stacked = {}
        for f in fields(SceneBatch):
            first = getattr(batches[0], f.name)
            per_agent = f.name not in _PER_SCENE_FIELDS
            shape = (total, width, *first.shape[2:]) if per_agent else (total, *first.shape[1:])
            # np.zeros gets pages the OS zeroed already: only the copy below writes memory.
            if f.name == "agent_id":
                out = np.full(shape, -1, dtype=first.dtype)
            else:
                out = np.zeros(shape, dtype=first.dtype)
            start = 0
            for b in batches:
                value = getattr(b, f.name)
                stop = start + b.batch_size
                if per_agent:
                    out[start:stop, : b.num_agents] = value
                else:
                    out[start:stop] = value
                start = stop
            stacked[f.name] = out
        return SceneBatch(**stacked)

    def compact(self) -> SceneBatch:
        """Drop trailing padding slots that no scene of the batch uses."""
        used = int(self.agent_mask.sum(axis=1).max()) if self.batch_size else 0
        return self.pad_agents(max(used, 1))


def scene_centre(history_xy: np.ndarray, history_mask: np.ndarray) -> np.ndarray:
    """(B, 2) float64 centres of scenes: the ``offset`` their positions are centred on.

    The mean x, y of the agents present at the last history frame; a scene with none there
    takes the mean of all its observed positions, and a scene with none at all 0, 0.
    ``history_xy`` (B, N, T, 2) float64 global positions, ``history_mask`` (B, N, T) bool.
    """
    present = history_mask[:, :, -1]  # (B, N)
    centre = np.zeros((history_xy.shape[0], 2))
    count = present.sum(axis=1)
    has_any = count > 0
    total = (history_xy[:, :, -1] * present[:, :, None]).sum(axis=1)  # (B, 2)
    centre[has_any] = total[has_any] / count[has_any, None]
    fallback = ~has_any
    if fallback.any():
        seen = history_mask[fallback]  # (F, N, T)
        total = (history_xy[fallback] * seen[..., None]).sum(axis=(1, 2))  # (F, 2)
        centre[fallback] = total / np.maximum(seen.sum(axis=(1, 2)), 1)[:, None]
    return centre
