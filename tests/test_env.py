"""Every registered s2t_gym env id: Gymnasium and SB3 checkers, episodes, seeding, pickling,
vector envs. Ids are collected from Gymnasium's registry, so a new source's id gets all of it."""

from __future__ import annotations

import pickle
import re
import warnings
from collections.abc import Iterator

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env as gymnasium_check_env
from gymnasium.utils.env_checker import data_equivalence
from stable_baselines3.common.env_checker import check_env as sb3_check_env

import s2t_gym

ENV_IDS = sorted(env_id for env_id in gym.registry if env_id.startswith("s2t_gym/"))

SMALL_FILES = ["result_9048_1_frame.txt", "result_9049_4_frame.txt"]
TEST_OPTIONS = {
    "s2t_gym/ApolloScape-v0": {"files": SMALL_FILES, "stride": 4},
    "s2t_gym/HighwayPrediction-v0": {"max_frames": 20},
}
"""Options that keep each id's tests small (data_dir comes from $S2T_APOLLOSCAPE_DIR)."""

MAX_STEPS = 40
"""Steps of an episode the tests play at most (ApolloScape test episodes are 7 and 16)."""

# SB3's checker warnings that do not apply, each with the reason.
SB3_ALLOWED = {
    # history is (agents, time, features), not an image; SB3 takes any 3-D Box for one.
    r"observation history is an image but its `dtype`": "3-D history is not an image",
    r"observation space history is an image but the upper and lower": "3-D history, no image",
    r"Treating image space as channels-last": "3-D history is not an image",
    r"minimal resolution for an image is 36x36": "3-D history is not an image",
    # The action is a position in metres (what predictors output), not a control signal.
    r"symmetric and normalized Box action space": "actions are positions in metres",
}


@pytest.fixture(autouse=True)
def apolloscape_dir(data_dir, monkeypatch):
    monkeypatch.setenv("S2T_APOLLOSCAPE_DIR", str(data_dir))


def make(env_id: str, **options) -> gym.Env:
    return gym.make(env_id, **(TEST_OPTIONS.get(env_id, {}) | options))


def cv_actions(env: gym.Env, observation: dict) -> np.ndarray:
    return s2t_gym.make_predictor("cv").predict(observation)


def play(env: gym.Env, seed: int, steps: int = MAX_STEPS) -> Iterator[tuple]:
    """(observation, reward, terminated, truncated, info) of a CV run, reset first."""
    observation, info = env.reset(seed=seed)
    yield observation, None, False, False, info
    for _ in range(steps):
        observation, reward, terminated, truncated, info = env.step(cv_actions(env, observation))
        yield observation, reward, terminated, truncated, info
        if terminated or truncated:
            return


def unexpected(caught: list[warnings.WarningMessage], allowed: dict[str, str]) -> list[str]:
    return [
        str(w.message)
        for w in caught
        if not any(re.search(pattern, str(w.message)) for pattern in allowed)
    ]


def test_the_registry_has_the_apolloscape_env():
    assert "s2t_gym/ApolloScape-v0" in ENV_IDS


@pytest.mark.parametrize("env_id", ENV_IDS)
def test_gymnasium_checker_passes_without_warnings(env_id):
    env = make(env_id)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        gymnasium_check_env(env.unwrapped)
    assert unexpected(caught, {}) == []
    env.close()


@pytest.mark.parametrize("env_id", ENV_IDS)
def test_sb3_checker_passes_with_only_explained_warnings(env_id):
    env = make(env_id)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        sb3_check_env(env.unwrapped, warn=True)
    assert unexpected(caught, SB3_ALLOWED) == []
    env.close()


@pytest.mark.parametrize("env_id", ENV_IDS)
def test_a_full_episode_stays_in_the_spaces_and_terminates(env_id):
    env = make(env_id)
    steps = list(play(env, seed=3, steps=10_000))
    observation, _, _, _, info = steps[0]
    num_windows = info["num_windows"]
    assert len(steps) == num_windows + 1
    for observation, _, _, truncated, _ in steps:
        assert env.observation_space.contains(observation)
        assert truncated is False
    for index, (_, reward, terminated, _, info) in enumerate(steps[1:]):
        assert info["window"] == index
        assert terminated == (index == num_windows - 1)
        assert np.isfinite(reward) and reward <= 0
        assert reward == -info["weighted_error"]
    assert env.unwrapped.current_scene is None
    with pytest.raises(gym.error.ResetNeeded, match="reset"):
        env.unwrapped.step(env.action_space.sample())


@pytest.mark.parametrize("env_id", ENV_IDS)
def test_same_seed_same_run_and_seeds_pick_different_episodes(env_id):
    first = list(play(make(env_id), seed=11, steps=5))
    second = list(play(make(env_id), seed=11, steps=5))
    assert len(first) == len(second)
    for a, b in zip(first, second, strict=True):
        assert data_equivalence(a, b, exact=True)
    env = make(env_id)
    episodes = set()
    for seed in range(4):
        _, info = env.reset(seed=seed)
        episodes.add((info["sequence"], info["frame_id"].tobytes(), info["agent_id"].tobytes()))
    assert len(episodes) > 1


@pytest.mark.parametrize("env_id", ENV_IDS)
def test_a_pickled_env_continues_like_the_original(env_id):
    env = make(env_id)
    observation, _ = env.reset(seed=5)
    observation, *_ = env.step(cv_actions(env, observation))
    copy = pickle.loads(pickle.dumps(env))
    action = cv_actions(env, observation)
    assert data_equivalence(env.step(action), copy.step(action), exact=True)


@pytest.mark.parametrize("env_id", ENV_IDS)
@pytest.mark.parametrize("mode", ["sync", "async"])
def test_vector_env_matches_single_envs_through_an_autoreset(env_id, mode):
    seeds = [0, 1]
    vector = gym.make_vec(
        env_id, num_envs=2, vectorization_mode=mode, **TEST_OPTIONS.get(env_id, {})
    )
    singles = [make(env_id) for _ in seeds]
    observations, infos = vector.reset(seed=seeds)
    single_observations = [env.reset(seed=s)[0] for env, s in zip(singles, seeds, strict=True)]
    lengths = [int(n) for n in infos["num_windows"]]
    ended = [False, False]
    for _ in range(min(max(lengths), MAX_STEPS)):
        assert vector.observation_space.contains(observations)
        for i in range(len(singles)):
            if not ended[i]:
                for key in observations:
                    np.testing.assert_array_equal(observations[key][i], single_observations[i][key])
        actions = s2t_gym.make_predictor("cv").predict(observations)
        observations, rewards, terminated, truncated, infos = vector.step(actions)
        for i, env in enumerate(singles):
            if ended[i]:
                continue
            single_observations[i], reward, done, _, _ = env.step(actions[i])
            assert rewards[i] == pytest.approx(reward, abs=0.0)
            ended[i] = done
        assert not truncated.any()
    assert any(ended), "the run should reach the end of an episode"
    vector.close()
