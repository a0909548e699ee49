"""Windows: the rows of a ``Sequence`` cut into the scenes of a ``SceneBatch``.

A window is ``WINDOW_STEPS`` frame ids, ``HISTORY_STEPS`` observed then ``FUTURE_STEPS`` to
predict. Its agents are the objects with a row in one of its history frames, in slots
``0 .. n-1`` in order of object id; its positions are centred on ``scene_centre``.
"""

from __future__ import annotations

import logging

import numpy as np

from s2t_gym.data.scenes import (
    CATEGORY,
    FUTURE_STEPS,
    HEADING,
    HISTORY_STEPS,
    LENGTH,
    NUM_FEATURES,
    WIDTH,
    WINDOW_STEPS,
    SceneBatch,
    X,
    Y,
    scene_centre,
)
from s2t_gym.data.sequence import DataFormatError, Sequence

logger = logging.getLogger(__name__)


def _fill_slots(
    sequence: Sequence, window_frames: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Which object fills each agent slot of each window, and its rows of ``sequence``.

    ``window_frames`` is (W, T) frame ids. Returns ``SceneBatch.agent_id`` and ``agent_mask``
    (W, N), then (W, N, T) bool whether the slot's object has a row at the frame and (W, N, T)
    int64 the index of that row (0 where it has none: safe to index with).
    """
    objects, object_index = np.unique(sequence.object_id, return_inverse=True)
    # One grid row per frame id in use, not per frame of the range: gaps cost nothing.
    frame_ids = np.unique(np.concatenate([sequence.frame_id, window_frames.ravel()]))
    grid = np.full((frame_ids.size, objects.size), -1, np.int64)  # row of (frame, object)
    grid[np.searchsorted(frame_ids, sequence.frame_id), object_index] = np.arange(sequence.num_rows)
    rows = grid[np.searchsorted(frame_ids, window_frames)]  # (W, T, M)
    in_history = (rows[:, :HISTORY_STEPS] >= 0).any(axis=1)  # (W, M)
    width = max(int(in_history.sum(axis=1).max()), 1)
    # Stable sort puts each window's agents first, in order of object id.
    slots = np.argsort(~in_history, axis=1, kind="stable")[:, :width]  # (W, N)
    used = np.take_along_axis(in_history, slots, axis=1)  # (W, N)
    rows = np.take_along_axis(rows, slots[:, None, :], axis=2).transpose(0, 2, 1)  # (W, N, T)
    present = (rows >= 0) & used[:, :, None]
    return np.where(used, objects[slots], -1), used, present, np.where(present, rows, 0)


def _history_features(
    sequence: Sequence, local_xy: np.ndarray, rows: np.ndarray, history_mask: np.ndarray
) -> np.ndarray:
    """(W, N, HISTORY_STEPS, NUM_FEATURES) float32 history features, zeros where not observed.

    ``local_xy`` (W, N, HISTORY_STEPS, 2) are the centred positions; the other features are
    those of the sequence's rows ``rows`` (W, N, HISTORY_STEPS).
    """
    history = np.zeros(history_mask.shape + (NUM_FEATURES,), np.float32)
    history[..., [X, Y]] = local_xy
    history[..., LENGTH] = sequence.length[rows]
    history[..., WIDTH] = sequence.width[rows]
    history[..., HEADING] = sequence.heading[rows]
    history[..., CATEGORY] = sequence.object_type[rows]
    history *= history_mask[..., None]
    return history


def _gather(sequence: Sequence, window_frames: np.ndarray) -> SceneBatch:
    """Cut windows out of a sequence; ``window_frames`` is (W, WINDOW_STEPS) frame ids."""
    agent_id, agent_mask, present, rows = _fill_slots(sequence, window_frames)
    history_mask = present[:, :, :HISTORY_STEPS]
    future_mask = present[:, :, HISTORY_STEPS:]
    local = sequence.position[rows]  # (W, N, T, 2), global until centred in place
    offset = scene_centre(local[:, :, :HISTORY_STEPS], history_mask)
    local -= offset[:, None, None, :]
    types = np.where(present, sequence.object_type[rows], 0)  # (W, N, T)
    last_seen = HISTORY_STEPS - 1 - np.argmax(history_mask[:, :, ::-1], axis=2)
    # (W, N, 1): each agent's type at its last observed history frame, 0 for padding
    category = np.take_along_axis(types[:, :, :HISTORY_STEPS], last_seen[..., None], axis=2)
    return SceneBatch(
        history=_history_features(
            sequence, local[:, :, :HISTORY_STEPS], rows[:, :, :HISTORY_STEPS], history_mask
        ),
        history_mask=history_mask,
        category=category[..., 0],
        future=np.multiply(local[:, :, HISTORY_STEPS:], future_mask[..., None], dtype=np.float32),
        future_mask=future_mask,
        future_category=types[:, :, HISTORY_STEPS:].astype(np.int64),
        agent_mask=agent_mask,
        agent_id=agent_id,
        frame_id=window_frames.astype(np.int64),
        offset=offset,
        source=np.array([sequence.name] * len(window_frames), dtype=object),
    )


def make_windows(sequence: Sequence, stride: int = 1) -> SceneBatch:
    """Every window of 6 history + 6 future consecutive frames, starting every ``stride`` frames.

    Windows are cut over the file's frame-id range, so every window has all twelve frames;
    a file shorter than twelve frames gives an empty batch. A window whose six history frames
    hold no row has nothing to predict and is skipped, with a warning naming the gap.
    """
    if stride < 1:
        raise ValueError(f"stride must be a positive integer, got {stride}")
    frames = np.unique(sequence.frame_id)
    first, last = int(frames[0]), int(frames[-1])
    # The starts whose history holds a row, found from the rows, so that a long gap (a
    # pause, or a mistyped frame id) is never walked frame by frame.
    starts = np.unique(frames[:, None] - np.arange(HISTORY_STEPS)[None, :])
    starts = starts[(starts >= first) & (starts <= last - WINDOW_STEPS + 1)]
    starts = starts[(starts - first) % stride == 0]
    every = len(range(first, last - WINDOW_STEPS + 2, stride))
    if starts.size < every:
        gap = np.argmax(np.diff(frames))
        logger.warning(
            "%s: %d of its %d windows skipped, their history frames hold no row (e.g. none "
            "between frames %d and %d)",
            sequence.name,
            every - starts.size,
            every,
            frames[gap],
            frames[gap + 1],
        )
    if starts.size == 0:
        return SceneBatch.empty()
    return _gather(sequence, starts[:, None] + np.arange(WINDOW_STEPS)[None, :])


def make_test_windows(sequence: Sequence) -> SceneBatch:
    """The official test file's scenes: runs of 6 consecutive history frames each.

    The 6 frame ids after each run's last frame are the ones to predict (no ground truth).
    """
    frames = np.unique(sequence.frame_id)
    breaks = np.flatnonzero(np.diff(frames) != 1) + 1
    blocks = []
    for run in np.split(frames, breaks):
        if run.size % HISTORY_STEPS:
            raise DataFormatError(
                f"{sequence.name}: frames {run[0]}..{run[-1]} form a run of {run.size} frames, "
                f"not a multiple of {HISTORY_STEPS} history frames"
            )
        blocks.append(run.reshape(-1, HISTORY_STEPS))
    history = np.concatenate(blocks)
    future = history[:, -1:] + np.arange(1, FUTURE_STEPS + 1)[None, :]
    windows = np.concatenate([history, future], axis=1)  # (W, WINDOW_STEPS)
    # Each block from its own rows: one grid would span every frame and object of the file
    # (10 000 frames by 6 000 objects for the official one).
    order = np.argsort(sequence.frame_id, kind="stable")
    starts = np.searchsorted(sequence.frame_id[order], windows[:, 0], side="left")
    stops = np.searchsorted(sequence.frame_id[order], windows[:, -1], side="right")
    return SceneBatch.concatenate(
        [
            _gather(sequence.take(order[start:stop]), block[None])
            for block, start, stop in zip(windows, starts, stops, strict=True)
        ]
    )
