"""The ApolloScape env on real files: windows, ids, errors, splits, config, docstring example."""

from __future__ import annotations

import dataclasses
import doctest
import warnings

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import s2t_gym
from s2t_gym.data import make_windows, read_sequence, select_files
from s2t_gym.data.splits import VALIDATION_FILES
from s2t_gym.envs import ApolloScapeConfig, PredictionConfig, PredictionEnv
from s2t_gym.envs.prediction import PredictionEnv as PredictionEnvClass
from s2t_gym.metrics import DisplacementMetrics

CROWDED = "result_9048_1_frame.txt"  # 26 windows, up to 36 agents
SPARSE = "result_9049_4_frame.txt"  # 62 windows, up to 7 agents


@pytest.fixture
def env(data_dir):
    return gym.make("s2t_gym/ApolloScape-v0", data_dir=data_dir, files=[CROWDED, SPARSE], stride=3)


def test_docstring_example_runs(data_dir, monkeypatch):
    monkeypatch.setenv("S2T_APOLLOSCAPE_DIR", str(data_dir))
    finder = doctest.DocTestFinder()
    runner = doctest.DocTestRunner(optionflags=doctest.ELLIPSIS)
    tests = finder.find(PredictionEnvClass, "PredictionEnv", globs={})
    examples = sum(len(t.examples) for t in tests)
    assert examples >= 5
    for test in tests:
        runner.run(test)
    assert runner.summarize(verbose=False).failed == 0


def test_an_episode_is_the_given_files_windows_padded(env, data_dir):
    observation, info = env.reset(options={"episode": CROWDED})
    path = select_files(data_dir, [CROWDED])[0]
    expected = make_windows(read_sequence(path), stride=3).pad_agents(128)
    assert info["num_windows"] == expected.batch_size == 9
    assert info["sequence"] == str(path)
    for index in range(expected.batch_size):
        np.testing.assert_array_equal(observation["history"], expected.history[index])
        np.testing.assert_array_equal(observation["history_mask"], expected.history_mask[index])
        np.testing.assert_array_equal(observation["category"], expected.category[index])
        scene = env.unwrapped.current_scene
        np.testing.assert_array_equal(scene.future, expected.future[index : index + 1])
        prediction = s2t_gym.make_predictor("cv").predict(observation)
        observation, reward, terminated, _, info = env.step(prediction)
        direct = DisplacementMetrics()
        direct.update(
            prediction[None],
            expected.future[index : index + 1],
            expected.future_mask[index : index + 1],
            expected.future_category[index : index + 1],
            expected.considered[index : index + 1],
        )
        assert reward == -direct.weighted_error()
        assert info["count_ADEv"] == direct.ade_count["v"]
        np.testing.assert_array_equal(info["frame_id"], expected.frame_id[index])
        assert terminated == (index == expected.batch_size - 1)


def test_info_maps_observations_back_to_global_coordinates(env, data_dir):
    observation, info = env.reset(options={"episode": SPARSE})
    sequence = read_sequence(select_files(data_dir, [SPARSE])[0])
    last_frame = info["frame_id"][5]
    checked = 0
    for slot in np.flatnonzero(observation["history_mask"][:, 5]):
        row = np.flatnonzero(
            (sequence.frame_id == last_frame) & (sequence.object_id == info["agent_id"][slot])
        )
        assert row.size == 1
        global_xy = observation["history"][slot, 5, :2] + info["offset"]
        np.testing.assert_allclose(global_xy, sequence.position[row[0]], atol=1e-4)
        checked += 1
    assert checked >= 2


def test_seeded_resets_draw_files_from_the_rng(env):
    names = {env.reset(seed=seed)[1]["sequence"].rsplit("/", 1)[-1] for seed in range(10)}
    assert names == {CROWDED, SPARSE}


@pytest.mark.parametrize(
    ("action", "message"),
    [
        (np.zeros((127, 6, 2), np.float32), r"shape \(128, 6, 2\).*got shape \(127, 6, 2\)"),
        (np.zeros((128, 6), np.float32), r"shape \(128, 6, 2\).*got shape \(128, 6\)"),
        (np.full((128, 6, 2), np.nan, np.float32), r"value nan at index \(0, 0, 0\)"),
        (
            np.where(np.arange(1536).reshape(128, 6, 2) == 7, np.inf, 0.0),
            r"inf at index \(0, 3, 1\)",
        ),
        (
            np.where(np.arange(1536).reshape(128, 6, 2) == 2, 1e39, 0.0),
            r"1e\+39 at index \(0, 1, 0\), not a finite float32",
        ),
        (np.array([["a", "b"]]), r"expected a float array of shape \(128, 6, 2\).*got dtype <U1"),
        (np.zeros((128, 6, 2), bool), r"got dtype bool"),
        (np.zeros((128, 6, 2), complex), r"got dtype complex128"),
        ([[1.0], [1.0, 2.0]], r"expected a float array of shape \(128, 6, 2\).*got list"),
    ],
)
def test_bad_actions_raise_naming_the_shape(env, action, message):
    env.reset(seed=0)
    with pytest.raises(ValueError, match=message):
        env.step(action)


def test_step_before_reset_raises(data_dir):
    env = PredictionEnv(data_dir=data_dir, files=[SPARSE])
    with pytest.raises(gym.error.ResetNeeded, match=r"call reset\(\)"):
        env.step(np.zeros((128, 6, 2), np.float32))


def test_a_window_with_more_agents_than_slots_is_an_error(data_dir):
    env = gym.make("s2t_gym/ApolloScape-v0", data_dir=data_dir, files=[CROWDED], max_agents=20)
    with pytest.raises(
        ValueError,
        match=rf"{CROWDED}: window \d+ .* has 36 agents, more than "
        r"max_agents=20; make the env with max_agents=36",
    ):
        env.reset(seed=0)
    small = PredictionEnv(data_dir=data_dir, files=[SPARSE, CROWDED], max_agents=7)
    observation, _ = small.reset(options={"episode": SPARSE})
    assert observation["history"].shape == (7, 6, 6)
    with pytest.raises(ValueError, match="more than max_agents=7"):
        small.reset(options={"episode": CROWDED})
    with pytest.raises(gym.error.ResetNeeded):  # the failed reset left no stale episode
        small.step(np.zeros((7, 6, 2), np.float32))


def test_positions_beyond_the_limit_are_an_error(data_dir):
    env = PredictionEnv(data_dir=data_dir, files=[CROWDED], position_limit=20.0)
    message = r"feature [xy] = \S+ is outside the observation bounds.*raise position_limit"
    with pytest.raises(ValueError, match=message):
        env.reset(seed=0)


@pytest.mark.parametrize(
    ("options", "error", "message"),
    [
        ({"strid": 2}, ValueError, r"unknown option 'strid'; did you mean 'stride'\?"),
        ({"max_agent": 9}, ValueError, r"did you mean 'max_agents'\?"),
        ({"zzz": 1}, ValueError, r"unknown option 'zzz'\. Valid options: max_agents"),
        (
            {"split": "tset"},
            ValueError,
            r"split: expected one of all, train, validation, test, got "
            r"'tset' \(did you mean 'test'\?\)",
        ),
        ({"split": "val"}, ValueError, r"got 'val' \(did you mean 'validation'\?\)"),
        ({"stride": 0}, ValueError, r"stride: expected an int >= 1, got 0"),
        ({"stride": 1.5}, TypeError, r"stride: expected an int, got 1.5"),
        ({"max_agents": True}, TypeError, r"max_agents: expected an int, got True"),
        ({"stride": np.True_}, TypeError, r"stride: expected an int, got np.True_"),
        ({"position_limit": float("inf")}, ValueError, r"position_limit: expected a finite"),
        ({"position_limit": "20"}, TypeError, r"position_limit: expected a number, got '20'"),
        ({"files": SPARSE}, TypeError, r"files: expected a list of file names"),
        ({"files": []}, ValueError, r"files: got an empty list"),
        ({"split": "test", "files": [SPARSE]}, ValueError, r"split='test' by its own list; give"),
        ({"split": "train", "files": [SPARSE]}, ValueError, r"split='train' by its own list"),
        ({"split": "test", "stride": 6}, ValueError, r"stride of 6 has no meaning there"),
        ({"files": ["result_1_frame.txt"]}, FileNotFoundError, r"no such training sequence"),
    ],
)
def test_bad_options_raise_clear_errors(data_dir, options, error, message):
    with pytest.raises(error, match=message):
        gym.make("s2t_gym/ApolloScape-v0", data_dir=data_dir, **options)


def test_config_from_instance_dict_and_keywords(data_dir):
    config = ApolloScapeConfig(data_dir=data_dir, files=[SPARSE], stride=2)
    assert config.files == (SPARSE,) and config.data_dir == str(data_dir)
    layered = ApolloScapeConfig.from_options(config, stride=5)
    assert (layered.stride, layered.files, layered.max_agents) == (5, (SPARSE,), 128)
    env = PredictionEnv(config={"data_dir": data_dir, "files": [SPARSE]}, stride=31)
    assert env.config.stride == 31 and env.reset(seed=0)[1]["num_windows"] == 2
    swept = ApolloScapeConfig(data_dir=data_dir, stride=np.arange(3, 4)[0], max_agents=np.int32(64))
    assert (swept.stride, swept.max_agents) == (3, 64) and type(swept.stride) is int
    numpy_limit = ApolloScapeConfig(data_dir=data_dir, position_limit=np.float32(2000))
    assert type(numpy_limit.position_limit) is float and numpy_limit.position_limit == 2000.0
    with pytest.raises(ValueError, match="did you mean 'stride'"):
        PredictionEnv(config={"data_dir": data_dir, "strde": 2})
    with pytest.raises(ValueError, match=r"render_mode: expected None or one of \['rgb_array'\]"):
        PredictionEnv(data_dir=data_dir, render_mode="human")
    with pytest.raises(TypeError, match="describes no scene source"):
        PredictionConfig().make_source()
    with pytest.raises(dataclasses.FrozenInstanceError):
        config.stride = 3


def test_reset_options_are_checked(env):
    with pytest.raises(ValueError, match=r"unknown option 'episod'; did you mean 'episode'\?"):
        env.reset(options={"episod": CROWDED})
    with pytest.raises(
        ValueError,
        match=r"'result_9048_2_frame.txt' is not one of this env's 2 "
        r"files; did you mean 'result_9048_1_frame.txt'\?",
    ):
        env.reset(options={"episode": "result_9048_2_frame.txt"})
    _, info = env.reset(options={"episode": "result_9049_4_frame"})  # a stem works too
    assert info["sequence"].endswith(SPARSE)


def test_the_splits_hold_out_the_validation_files(data_dir):
    validation = PredictionEnv(data_dir=data_dir, split="validation").source.episodes()
    assert validation == VALIDATION_FILES
    every = PredictionEnv(data_dir=data_dir).source.episodes()
    assert (
        len(every) == 53
        and every == PredictionEnv(data_dir=data_dir, split="all").source.episodes()
    )
    train = PredictionEnv(data_dir=data_dir, split="train").source.episodes()
    assert len(train) == 45 and sorted(train + validation) == sorted(every)


def test_test_split_walks_the_test_blocks_without_ground_truth(data_dir):
    env = gym.make("s2t_gym/ApolloScape-v0", data_dir=data_dir, split="test")
    observation, info = env.reset(seed=0)
    assert info["num_windows"] == 415
    assert info["sequence"].endswith("prediction_test.txt")
    for _ in range(3):
        observation, reward, terminated, truncated, info = env.step(
            s2t_gym.make_predictor("cv").predict(observation)
        )
        assert reward == 0.0 and info["count_ADEv"] == 0 and info["ADEv"] is None
        assert str(reward) == "0.0"  # not -0.0
    # The frames to predict follow the history block.
    np.testing.assert_array_equal(np.diff(info["frame_id"]), np.ones(11))


def test_a_custom_source_plugs_in(data_dir):
    class HalvesSource:
        """A real file's windows served as two named episodes (its halves)."""

        name = "halves"
        categories = (1, 2, 3, 4, 5)

        def __init__(self):
            windows = make_windows(read_sequence(select_files(data_dir, [SPARSE])[0]))
            half = windows.batch_size // 2
            self.parts = {"first": windows[np.arange(half)], "second": windows[half:]}
            self.closed = 0

        def episodes(self):
            return tuple(self.parts)

        def sample_episode(self, rng, episode=None):
            return self.parts[episode or self.episodes()[int(rng.integers(2))]]

        def close(self):
            self.closed += 1

    env = PredictionEnv(HalvesSource(), max_agents=8)
    assert isinstance(env.source, s2t_gym.SceneSource)
    observation, info = env.reset(options={"episode": "second"})
    assert observation["history"].shape == (8, 6, 6) and info["num_windows"] == 31
    assert info["source"] == "halves"
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        check_env(env, skip_render_check=True)
    env.close()
    assert env.source.closed == 1


def test_the_reward_renormalises_over_the_categories_of_the_window(env):
    observation, _ = env.reset(options={"episode": SPARSE})
    _, reward, _, _, info = env.step(s2t_gym.make_predictor("cv").predict(observation))
    # The first window of this file has vehicles and pedestrians but no cyclist.
    assert info["ADEb"] is None and info["FDEb"] is None and info["count_ADEb"] == 0
    assert info["count_ADEv"] == 4 and info["count_ADEp"] == 7
    expected = (0.20 * info["ADEv"] + 0.58 * info["ADEp"]) / (0.20 + 0.58)
    assert reward == pytest.approx(-expected, rel=1e-12)
