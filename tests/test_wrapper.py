"""PredictiveFeatureWrapper on real highway-env traffic, with Gymnasium's and SB3's checkers."""

from __future__ import annotations

import hashlib
import os
import subprocess
import sys
import warnings

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.error import ResetNeeded
from gymnasium.utils.env_checker import check_env as gymnasium_check_env
from stable_baselines3.common.env_checker import check_env as sb3_check_env

from s2t_gym.data.highway import SCENARIOS, make_highway_env, record_episode
from s2t_gym.data.scenes import FUTURE_STEPS, HISTORY_STEPS
from s2t_gym.data.windows import make_windows
from s2t_gym.metrics import DisplacementMetrics
from s2t_gym.predictors import make_predictor
from s2t_gym.predictors.constant_velocity import ConstantVelocity
from s2t_gym.wrappers import PREDICTION_COLOUR, PredictiveFeatureWrapper

IDLE = 1
EGO_ID = 1  # highway-env puts the ego first on the road, so it gets the first id

ALLOWED = {
    # A wrapper is what is being checked, so it cannot be the unwrapped env.
    "is different from the unwrapped version": "the wrapper itself is checked",
    # The issue asks for 2-D arrays; SB3's MultiInputPolicy flattens each key.
    "has an unconventional shape": "2-D (vehicles, features) arrays by design",
}


def wrapped(**options) -> PredictiveFeatureWrapper:
    render_mode = options.pop("render_mode", None)
    return PredictiveFeatureWrapper(
        make_highway_env("highway-fast-v0", render_mode=render_mode), **options
    )


def test_both_checkers_pass() -> None:
    env = wrapped()
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        gymnasium_check_env(env)
        sb3_check_env(env)
    unexpected = [
        str(w.message) for w in caught if not any(text in str(w.message) for text in ALLOWED)
    ]
    assert unexpected == []


def test_spaces_are_finite_2d_float32_and_hold_every_observation() -> None:
    env = wrapped(num_vehicles=4)
    for key, space in env.observation_space.spaces.items():
        assert space.dtype == np.float32 and len(space.shape) == 2, key
        assert np.isfinite(space.low).all() and np.isfinite(space.high).all(), key
    assert env.observation_space["predicted_future"].shape == (4, 2 * FUTURE_STEPS)
    observation, info = env.reset(seed=1)
    for _ in range(20):
        assert env.observation_space.contains(observation)
        rows = observation["predicted_mask"][:, 0] == 1
        assert np.array_equal(rows, info["predicted_vehicle_id"] >= 0)
        assert np.all(observation["predicted_future"][~rows] == 0)
        observation, _, terminated, truncated, info = env.step(IDLE)
        if terminated or truncated:
            break


@pytest.mark.parametrize("scenario", SCENARIOS)
def test_every_scenario_gives_observations_inside_the_space(scenario: str) -> None:
    env = PredictiveFeatureWrapper(make_highway_env(scenario), num_vehicles=4)
    observation, _ = env.reset(seed=0)
    inner = env.env.observation_space
    for _ in range(8):
        assert env.observation_space.contains(observation)
        assert observation["observation"].shape == inner.shape  # Kinematics: (vehicles, features)
        assert observation["predicted_mask"].sum() >= 1
        observation, _, terminated, truncated, _ = env.step(IDLE)
        if terminated or truncated:
            break


def test_an_observation_with_more_axes_is_folded_to_2d() -> None:
    config = {"observation": {"type": "TimeToCollision", "horizon": 10}}
    env = PredictiveFeatureWrapper(make_highway_env("highway-fast-v0", config=config))
    speeds, lanes, horizon = env.env.observation_space.shape
    observation, _ = env.reset(seed=0)
    assert observation["observation"].shape == (speeds, lanes * horizon)
    assert env.observation_space.contains(observation)
    raw = env.env.unwrapped.observation_type.observe()
    np.testing.assert_array_equal(observation["observation"], raw.reshape(speeds, -1))


def test_features_are_cv_futures_in_the_ego_frame() -> None:
    # The same seed and ego actions give the same traffic as a recording with the idle ego.
    sequence = record_episode("highway-fast-v0", seed=2, ego_policy="idle", max_frames=9)
    env = wrapped(num_vehicles=3, normalize=False)
    env.reset(seed=2)
    for _ in range(8):
        observation, *_, info = env.step(IDLE)
    now = 8

    def position(object_id: int, frame: int) -> np.ndarray:
        rows = (sequence.object_id == object_id) & (sequence.frame_id == frame)
        return sequence.position[rows][0]

    ego = position(EGO_ID, now)
    ego_heading = sequence.heading[(sequence.object_id == EGO_ID) & (sequence.frame_id == now)][0]
    ahead = np.array([np.cos(ego_heading), np.sin(ego_heading)])
    left = np.array([-np.sin(ego_heading), np.cos(ego_heading)])
    vehicle_ids = info["predicted_vehicle_id"]
    assert (vehicle_ids >= 0).sum() == 3
    distances = [np.linalg.norm(position(i, now) - ego) for i in vehicle_ids]
    assert distances == sorted(distances)
    for row, object_id in enumerate(vehicle_ids):
        first = position(object_id, now - HISTORY_STEPS + 1)
        last = position(object_id, now)
        velocity = (last - first) / (HISTORY_STEPS - 1)
        future = last + velocity * np.arange(1, FUTURE_STEPS + 1)[:, None] - ego
        expected = np.stack([future @ ahead, future @ left], axis=1).reshape(-1)
        np.testing.assert_allclose(observation["predicted_future"][row], expected, atol=2e-3)


class Recorder(ConstantVelocity):
    """Constant velocity that keeps the last history it was given."""

    def predict_batch(self, history, history_mask, category):
        self.seen = history[0], history_mask[0]
        return super().predict_batch(history, history_mask, category)


def test_the_predictor_gets_the_scene_as_the_source_centres_it() -> None:
    # Learned predictors are not invariant to the origin: the wrapper's scene must be the
    # one they were trained on, where a recording of the same traffic centres it.
    window = make_windows(record_episode("highway-fast-v0", seed=2, ego_policy="idle",
                                         max_frames=12))[0]  # fmt: skip
    recorder = Recorder()
    env = wrapped(predictor=recorder)
    env.reset(seed=2)
    for _ in range(HISTORY_STEPS - 1):
        env.step(IDLE)
    history, mask = recorder.seen  # (M, 6, 6): the vehicles on the road now
    present = window.considered[0]
    assert mask.shape[0] == present.sum()
    order = np.argsort(window.agent_id[0][present])  # the wrapper's ids count up from the ego
    np.testing.assert_array_equal(mask, window.history_mask[0][present][order])
    np.testing.assert_allclose(history, window.history[0][present][order], atol=1e-4)


def test_normalised_features_are_the_metres_over_max_distance() -> None:
    features = {}
    for normalize in (False, True):
        env = wrapped(num_vehicles=4, max_distance=40.0, normalize=normalize)
        env.reset(seed=2)
        for _ in range(7):
            observation, *_ = env.step(IDLE)
        features[normalize] = observation["predicted_future"]
        # As far as a vehicle 40 m away gets in 3 s at highway-env's top speed of 40 m/s.
        limit = 160.0 / (40.0 if normalize else 1.0)
        assert env.observation_space["predicted_future"].high.max() == limit
    assert np.abs(features[False]).max() > 40.0  # metres, not units of 40 m; not clipped
    np.testing.assert_allclose(features[True], features[False] / 40.0, rtol=1e-6)


def test_no_vehicle_in_range_gives_an_empty_mask() -> None:
    env = wrapped(max_distance=1.0)
    observation, _ = env.reset(seed=0)
    for _ in range(3):
        assert not observation["predicted_mask"].any()
        assert not observation["predicted_future"].any()
        assert env.observation_space.contains(observation)
        observation, *_ = env.step(IDLE)


def test_copies_drive_their_own_traffic_and_forecast_like_the_original() -> None:
    import copy
    import pickle

    env = wrapped()
    env.reset(seed=3)
    for _ in range(3):
        env.step(IDLE)
    ego = env.unwrapped.vehicle.position.copy()
    copies = [copy.deepcopy(env), pickle.loads(pickle.dumps(env))]
    steps = [duplicate.step(IDLE)[0] for duplicate in copies]
    np.testing.assert_array_equal(env.unwrapped.vehicle.position, ego)  # not moved by them
    expected = env.step(IDLE)[0]
    for observation in steps:
        for key, value in expected.items():
            np.testing.assert_array_equal(observation[key], value)


def test_a_new_config_is_checked_at_reset() -> None:
    env = wrapped()
    eight = {"observation": {"type": "Kinematics", "vehicles_count": 8}}
    with pytest.raises(ValueError, match="changed the env's observation space"):
        env.reset(seed=0, options={"config": eight})
    with pytest.raises(ValueError, match="one step must be one 0.5 s frame"):
        env.reset(seed=0, options={"config": {"policy_frequency": 1}})
    # highway-env keeps a config given at reset: set back what the two calls above changed.
    same = {"observation": {"type": "Kinematics", "vehicles_count": 5}, "policy_frequency": 2}
    observation, _ = env.reset(seed=0, options={"config": same})
    assert env.observation_space.contains(observation)
    env.unwrapped.configure({"observation": {"type": "OccupancyGrid"}})  # the other way in
    with pytest.raises(ValueError, match="changed the env's observation space"):
        env.reset(seed=0)
    env.unwrapped.configure({**same, "policy_frequency": 1})
    with pytest.raises(ValueError, match="one step must be one 0.5 s frame"):
        env.reset(seed=0)


def test_an_image_observation_stays_an_image_that_sb3_reads_with_a_cnn() -> None:
    from stable_baselines3 import PPO
    from stable_baselines3.common.torch_layers import NatureCNN

    grayscale = {
        "type": "GrayscaleObservation",
        "observation_shape": (64, 36),
        "stack_size": 4,
        "weights": [0.2989, 0.5870, 0.1140],
    }
    inner, alone = (
        make_highway_env("highway-fast-v0", config={"observation": grayscale}) for _ in range(2)
    )
    env = PredictiveFeatureWrapper(inner)
    assert env.observation_space["observation"] == inner.observation_space  # (4, 64, 36) uint8
    observation, _ = env.reset(seed=0)
    assert observation["observation"][-1].any()  # the newest of the 4 stacked frames
    np.testing.assert_array_equal(observation["observation"], alone.reset(seed=0)[0])
    assert env.observation_space.contains(env.step(IDLE)[0])
    policy = PPO("MultiInputPolicy", env, n_steps=8, batch_size=8).policy
    assert isinstance(policy.features_extractor.extractors["observation"], NatureCNN)


def test_features_highway_env_leaves_unbounded_need_a_bound() -> None:
    ok = {"features": ["presence", "x", "y", "vx", "vy", "cos_h", "sin_h"]}
    for kinematics, unbounded in (
        ({"normalize": False}, "'x', 'y', 'vx', 'vy'"),  # presence stays in [0, 1]
        ({"features": ["presence", "x", "heading", "long_off"]}, "'heading', 'long_off'"),
        ({"clip": False}, "'x', 'y', 'vx', 'vy'"),
    ):
        config = {"observation": {"type": "Kinematics", **kinematics}}
        with pytest.raises(ValueError, match=f"leaves the features \\[{unbounded}\\]") as error:
            PredictiveFeatureWrapper(make_highway_env("highway-fast-v0", config=config))
        assert "pass observation_bound=B" in str(error.value)
    config = {"observation": {"type": "Kinematics", **ok}}
    observation, _ = PredictiveFeatureWrapper(
        make_highway_env("highway-fast-v0", config=config)
    ).reset(seed=0)
    assert np.abs(observation["observation"]).max() <= 1.0


def test_a_reset_to_unbounded_features_is_refused_too() -> None:
    env = wrapped()
    env.reset(seed=0)
    features = ["presence", "x", "y", "vx", "heading"]  # the same (5, 5) space of +-inf
    with pytest.raises(ValueError, match="leaves the features \\['heading'\\]"):
        env.reset(options={"config": {"observation": {"type": "Kinematics", "features": features}}})


def test_a_failed_prediction_needs_a_reset() -> None:
    class Failing(ConstantVelocity):
        fail = False

        def predict_batch(self, history, history_mask, category):
            if self.fail:
                raise RuntimeError("the predictor failed")
            return super().predict_batch(history, history_mask, category)

    predictor = Failing()
    env = wrapped(predictor=predictor)
    env.reset(seed=0)
    predictor.fail = True
    with pytest.raises(RuntimeError, match="the predictor failed"):
        env.step(IDLE)
    predictor.fail = False
    with pytest.raises(ResetNeeded):  # not a step over half-recorded frames
        env.step(IDLE)
    env.reset(seed=0)
    env.step(IDLE)


def test_observations_out_of_bounds_are_clipped_with_a_warning() -> None:
    raw = {"observation": {"type": "Kinematics", "normalize": False}}
    env = PredictiveFeatureWrapper(
        make_highway_env("highway-fast-v0", config=raw), observation_bound=30.0
    )
    with pytest.warns(UserWarning, match="out of its bounds .* 30\\): they are clipped"):
        observation, _ = env.reset(seed=0)
    assert np.abs(observation["observation"]).max() == 30.0
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # once per wrapper
        env.step(IDLE)


def test_online_scores_are_the_metric_of_the_window_three_seconds_back() -> None:
    sequence = record_episode("highway-fast-v0", seed=4, ego_policy="idle", max_frames=12)
    window = make_windows(sequence)[0]  # history frames 0..5, future 6..11
    cv = make_predictor("cv").predict(window.observation())
    scored = window.considered & (window.agent_id != EGO_ID)
    expected = DisplacementMetrics()
    expected.update(cv, window.future, window.future_mask, window.future_category, scored)
    env = wrapped()
    env.reset(seed=4)
    infos = [env.step(IDLE)[-1] for _ in range(11)]
    # Predictions of frames 0..4 are scored at steps 6..10; frame 5's (the window's) at 11.
    assert all("prediction_ADE" not in info for info in infos[:5])
    assert all("prediction_ADE" in info for info in infos[5:])
    last = infos[-1]
    assert last["prediction_ADE"] == pytest.approx(expected.result()["ADEv"], abs=1e-3)
    assert last["prediction_FDE"] == pytest.approx(expected.result()["FDEv"], abs=1e-3)
    # Early predictions see short histories (one frame: standing still), so they are worse.
    assert infos[5]["prediction_ADE"] > last["prediction_ADE"]
    assert last["prediction_episode_ADE"] < infos[5]["prediction_ADE"]


def test_without_online_scoring_info_has_no_scores() -> None:
    env = wrapped(score_online=False)
    env.reset(seed=0)
    infos = [env.step(IDLE)[-1] for _ in range(8)]
    assert not any("prediction_ADE" in info for info in infos)


def test_rgb_array_frame_shows_the_predictions() -> None:
    env = wrapped(render_mode="rgb_array")
    bare = make_highway_env("highway-fast-v0", render_mode="rgb_array")
    env.reset(seed=3)
    bare.reset(seed=3)
    for _ in range(6):
        env.step(IDLE)
        bare.step(IDLE)
    frame, plain = env.render(), bare.render()
    assert frame.shape == plain.shape and frame.dtype == np.uint8
    assert frame.std() > 5, "blank frame"
    marked = np.all(frame == PREDICTION_COLOUR, axis=-1)
    assert marked.sum() > 50 and not np.all(plain == PREDICTION_COLOUR, axis=-1).any()
    assert np.array_equal(frame[~marked], plain[~marked])


def test_identical_in_another_process() -> None:
    code = (
        "import hashlib\n"
        "from s2t_gym.data.highway import make_highway_env\n"
        "from s2t_gym.wrappers import PredictiveFeatureWrapper\n"
        "env = PredictiveFeatureWrapper(make_highway_env('highway-fast-v0'))\n"
        "digest = hashlib.sha256()\n"
        "observation, _ = env.reset(seed=9)\n"
        "for _ in range(10):\n"
        "    digest.update(observation['predicted_future'].tobytes())\n"
        "    observation, *_ = env.step(3)\n"
        "print(digest.hexdigest())\n"
    )
    other = subprocess.run(
        [sys.executable, "-c", code],
        capture_output=True,
        text=True,
        check=True,
        env={**os.environ, "PYTHONHASHSEED": "7"},
    ).stdout.strip()
    env = wrapped()
    digest = hashlib.sha256()
    observation, _ = env.reset(seed=9)
    for _ in range(10):
        digest.update(observation["predicted_future"].tobytes())
        observation, *_ = env.step(3)
    assert other == digest.hexdigest()


def test_spec_rebuilds_the_wrapped_env() -> None:
    env = wrapped(num_vehicles=3, max_distance=60.0)
    rebuilt = gym.make(env.spec)
    assert isinstance(rebuilt, PredictiveFeatureWrapper)
    assert rebuilt.observation_space == env.observation_space


def test_misuse_is_a_clear_error() -> None:
    with pytest.raises(TypeError, match="expected a highway-env env"):
        PredictiveFeatureWrapper(gym.make("CartPole-v1"))
    with pytest.raises(ValueError, match="got 1 and 5; make it with"):
        PredictiveFeatureWrapper(gym.make("highway-fast-v0"))
    numpy_rates = {"policy_frequency": 2, "simulation_frequency": np.int64(10)}
    PredictiveFeatureWrapper(gym.make("highway-fast-v0", config=numpy_rates))  # accepted
    with pytest.raises(ValueError, match="num_vehicles: expected a positive finite integer"):
        wrapped(num_vehicles=0)
    with pytest.raises(ValueError, match="max_distance: expected a positive finite number"):
        wrapped(max_distance=float("inf"))
    with pytest.raises(
        ValueError, match="unknown predictor 'cvv'.*Did you mean 'cv'.* own process"
    ):
        wrapped(predictor="cvv")
    with pytest.raises(ResetNeeded):
        wrapped().step(IDLE)
    with pytest.raises(TypeError, match="checkpoint 'highway' is for a predictor given by name"):
        wrapped(predictor=ConstantVelocity(), checkpoint="highway")
    env = wrapped(num_vehicles=3)
    env.reset(seed=0)
    with pytest.raises(ValueError, match="changed the env's observation space"):
        env.reset(options={"config": {"observation": {"type": "Kinematics", "vehicles_count": 8}}})
    with pytest.raises(ResetNeeded):  # not an error from deep in the simulator
        env.step(IDLE)


def test_nan_features_read_zero_with_a_warning() -> None:
    # merge-v0's obstacle is a road object: no heading, so highway-env observes NaN for it.
    features = ["presence", "x", "y", "vx", "vy", "heading"]
    config = {"observation": {"type": "Kinematics", "features": features}}
    merge = make_highway_env("merge-v0", config=config)
    raw = []  # what highway-env observed, step by step
    seen = gym.wrappers.TransformObservation(merge, lambda o: raw.append(o) or o, None)
    env = PredictiveFeatureWrapper(seen, observation_bound=4.0)
    observation, _ = env.reset(seed=0)
    with pytest.warns(UserWarning, match="holds NaN .* they read 0"):
        for _ in range(12):
            observation, *_ = env.step(IDLE)
            assert env.observation_space.contains(observation)
    assert np.isnan(raw[-1]).any() and np.array_equal(
        observation["observation"], np.nan_to_num(raw[-1])
    )


def test_a_user_s_traffic_settings_survive_reset() -> None:
    from highway_env.vehicle.behavior import IDMVehicle

    default = IDMVehicle.DISTANCE_WANTED
    env = PredictiveFeatureWrapper(make_highway_env("intersection-v0"))
    env.reset(seed=0)  # intersection-v0 sets its own DISTANCE_WANTED of 7 m
    assert IDMVehicle.DISTANCE_WANTED == 7
    try:
        wrapped().reset(seed=0)  # undoes intersection-v0's
        assert IDMVehicle.DISTANCE_WANTED == default
        IDMVehicle.DISTANCE_WANTED = 25.0  # a user's
        wrapped().reset(seed=0)
        assert IDMVehicle.DISTANCE_WANTED == 25.0
    finally:
        IDMVehicle.DISTANCE_WANTED = default


@pytest.mark.filterwarnings("ignore::UserWarning")
def test_ppo_trains_through_the_wrapper() -> None:
    import torch
    from stable_baselines3 import PPO
    from stable_baselines3.common.logger import Logger

    torch.set_num_threads(1)
    env = wrapped()
    model = PPO("MultiInputPolicy", env, n_steps=128, batch_size=64, n_epochs=2, seed=0)
    model.set_logger(Logger(folder=None, output_formats=[]))  # no SB3-* folder in the temp dir
    before = [p.detach().clone() for p in model.policy.parameters()]
    model.learn(total_timesteps=256)
    assert model.num_timesteps >= 256
    assert any(
        not torch.equal(a, b) for a, b in zip(before, model.policy.parameters(), strict=True)
    )
    observation, _ = env.reset(seed=0)
    action, _ = model.predict(observation, deterministic=True)
    assert env.action_space.contains(int(action))


def test_docstring_example_runs() -> None:
    import doctest

    import s2t_gym.wrappers

    assert doctest.testmod(s2t_gym.wrappers, raise_on_error=True).attempted > 0


def test_readme_driving_example_runs(capsys) -> None:
    import re
    from pathlib import Path

    import torch

    torch.set_num_threads(1)
    readme = (Path(__file__).resolve().parents[1] / "README.md").read_text()
    blocks = re.findall(r"^```python\n(.*?)^```", readme, flags=re.S | re.M)
    (example,) = [block for block in blocks if "PredictiveFeatureWrapper" in block]
    # The same code on a smoke-test budget: one PPO rollout of 64 steps.
    quick = example.replace("total_timesteps=20_000", "total_timesteps=64")
    quick = quick.replace("n_steps=256", "n_steps=64")
    assert quick.count("64") >= 2, "the README example changed: update this test"
    namespace: dict = {}
    exec(compile(quick, "README.md", "exec"), namespace)
    assert namespace["model"].num_timesteps >= 64
    assert namespace["env"].action_space.contains(int(namespace["action"]))
    assert set(namespace["observation"]) == {"observation", "predicted_future", "predicted_mask"}


def test_weights_of_another_scenario_are_flagged() -> None:
    """The shipped highway weights come from highway-fast recordings; elsewhere, a warning."""
    s2tnet = make_predictor("s2tnet", traffic="highway")
    with pytest.warns(UserWarning, match="trained on highway-fast-v0 traffic, not roundabout"):
        PredictiveFeatureWrapper(make_highway_env("roundabout-v0"), s2tnet)
    for name, hint in (("s2tnet", True), ("grip", False)):  # only S2TNet ships mixed weights
        with pytest.warns(UserWarning, match="not roundabout") as caught:
            PredictiveFeatureWrapper(make_highway_env("roundabout-v0"), name)
        flagged = [str(w.message) for w in caught if "not roundabout" in str(w.message)]
        assert ("ships `highway-mix`" in flagged[0]) is hint
    highway_fast, roundabout = (
        make_highway_env("highway-fast-v0"),
        make_highway_env("roundabout-v0"),
    )
    with warnings.catch_warnings():
        warnings.simplefilter("error", UserWarning)
        PredictiveFeatureWrapper(highway_fast, s2tnet)
        PredictiveFeatureWrapper(roundabout, "cv")
