"""Rendering windows: real frames of the env, with history, ground truth and prediction."""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest

import s2t_gym
from s2t_gym.data import load_windows, select_files
from s2t_gym.render import render_scene

CROWDED = "result_9048_1_frame.txt"
SMALL_VEHICLE_BLUE = np.array([31, 119, 180])  # matplotlib's tab:blue


def colour_pixels(frame: np.ndarray, colour: np.ndarray) -> int:
    return int((np.abs(frame.astype(int) - colour).sum(axis=-1) < 30).sum())


@pytest.fixture
def env(data_dir):
    return gym.make(
        "s2t_gym/ApolloScape-v0", data_dir=data_dir, files=[CROWDED], render_mode="rgb_array"
    )


def test_env_frames_show_the_scene_then_the_prediction(env):
    observation, _ = env.reset(seed=0)
    before = env.render()
    assert before.shape == (480, 640, 3) and before.dtype == np.uint8
    assert len(np.unique(before.reshape(-1, 3), axis=0)) > 50
    assert colour_pixels(before, SMALL_VEHICLE_BLUE) > 100
    env.step(s2t_gym.make_predictor("cv").predict(observation))
    after = env.render()
    assert after.shape == before.shape
    assert (after != before).any(axis=-1).sum() > 500


def test_render_scene_draws_at_the_requested_size(data_dir):
    scene = load_windows(select_files(data_dir, [CROWDED]))[3]
    prediction = s2t_gym.make_predictor("cv").predict(scene.observation())[0]
    frame = render_scene(scene, prediction, title="cv", size=(400, 300))
    assert frame.shape == (300, 400, 3)
    assert colour_pixels(frame, SMALL_VEHICLE_BLUE) > 50
    blank = np.full_like(frame, 255)
    assert (frame != blank).any(axis=-1).mean() > 0.05


def test_render_scene_rejects_bad_input(data_dir):
    windows = load_windows(select_files(data_dir, [CROWDED]))
    with pytest.raises(ValueError, match="expected a batch of one window, got 2"):
        render_scene(windows[np.arange(2)])
    n = windows.num_agents
    with pytest.raises(ValueError, match=rf"prediction: expected shape \({n}, 6, 2\)"):
        render_scene(windows[0], np.zeros((n, 5, 2)))
    assert render_scene(windows[0], size=(np.int64(64), 48)).shape == (48, 64, 3)
    for size in ((0, 100), (-10, 100), (640.5, 480)):
        with pytest.raises(ValueError, match=r"size: expected \(width, height\) > 0 pixels"):
            render_scene(windows[0], size=size)
    unknown = np.zeros((n, 6, 2))
    unknown[np.flatnonzero(windows[0].considered[0])[0], 2] = np.nan
    with pytest.raises(ValueError, match="non-finite x, y for an agent to predict"):
        render_scene(windows[0], unknown)


def test_render_without_a_mode_warns_and_returns_none(data_dir):
    env = s2t_gym.PredictionEnv(data_dir=data_dir, files=[CROWDED])
    env.reset(seed=0)
    with pytest.warns(UserWarning, match="render_mode='rgb_array'"):
        assert env.render() is None
