"""ApolloScape leaderboard submissions: predictions for the official test file.

The test file is made of 12-frame blocks of which the first 6 frames are given. A submission
has, for every block, every object present at the block's last history frame (type 5
included) at each of the 6 following frame ids, one line each::

    frame_id object_id object_type x y

in global coordinates, frames in ascending order, all rows of a frame together.
"""

from __future__ import annotations

import io
import os

import numpy as np

from s2t_gym.atomic import write_text_atomic
from s2t_gym.data.apolloscape import read_sequence
from s2t_gym.data.scenes import HISTORY_STEPS, SceneBatch
from s2t_gym.data.windows import make_test_windows
from s2t_gym.predictors.base import Predictor

COORDINATE_FORMAT = "%.3f"
"""Millimetres, the precision of the ApolloScape files themselves."""


def submission_rows(scenes: SceneBatch, prediction: np.ndarray) -> np.ndarray:
    """The submission's rows for scenes and their (B, N, 6, 2) local-frame prediction.

    Returns:
        (R, 5) float64 array of frame_id, object_id, object_type, x, y in global coordinates,
        ordered by scene, then future frame, then agent slot (object id order).
    """
    expected = (scenes.batch_size, scenes.num_agents, scenes.future.shape[2], 2)
    if prediction.shape != expected:
        raise ValueError(f"prediction: expected shape {expected}, got {prediction.shape}")
    considered = scenes.considered  # (B, N)
    future_frames = scenes.frame_id[:, HISTORY_STEPS:]  # (B, T)
    # Global coordinates in float64: local float32 prediction plus the float64 offset.
    xy = prediction.astype(np.float64) + scenes.offset[:, None, None, :]  # (B, N, T, 2)
    # (B, T, N) order: one block of rows per future frame within each scene.
    mask = np.broadcast_to(considered[:, None, :], (*future_frames.shape, scenes.num_agents))
    frames = np.broadcast_to(future_frames[:, :, None], mask.shape)
    ids = np.broadcast_to(scenes.agent_id[:, None, :], mask.shape)
    types = np.broadcast_to(scenes.category[:, None, :], mask.shape)
    xy = xy.transpose(0, 2, 1, 3)  # (B, T, N, 2)
    return np.column_stack([frames[mask], ids[mask], types[mask], xy[mask]])


def write_submission(
    predictor: Predictor, test_path: str | os.PathLike[str], out_path: str | os.PathLike[str]
) -> int:
    """Predict every block of the official test file and write the submission atomically.

    Returns:
        The number of rows written.
    """
    scenes = make_test_windows(read_sequence(test_path))
    try:
        prediction = predictor.predict(scenes.observation())
    except ValueError as error:
        raise ValueError(f"{test_path}, its blocks as scenes in file order: {error}") from error
    rows = submission_rows(scenes, prediction)
    if (np.diff(rows[:, 0]) < 0).any():
        raise ValueError(f"{test_path}: test blocks overlap in frame ids; cannot order the rows")
    text = io.StringIO()
    np.savetxt(text, rows, fmt=["%d", "%d", "%d", COORDINATE_FORMAT, COORDINATE_FORMAT])
    write_text_atomic(out_path, text.getvalue())
    return len(rows)
