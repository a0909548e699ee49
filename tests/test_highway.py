"""Recording highway-env traffic: frame clock, ids, categories, files, determinism."""

from __future__ import annotations

import os
import subprocess
import sys

import numpy as np
import pytest

from s2t_gym.data.apolloscape import format_sequence, read_sequence, write_sequence
from s2t_gym.data.highway import (
    SCENARIOS,
    SimulatorClock,
    SimulatorClockError,
    VehicleTracker,
    check_ego_actions,
    check_scenario,
    highway_config,
    make_highway_env,
    record_episode,
    record_episodes,
    vehicle_state,
)
from s2t_gym.data.scenes import FRAME_SECONDS
from s2t_gym.data.windows import make_windows
from s2t_gym.metrics import DisplacementMetrics
from s2t_gym.predictors import make_predictor

# Vehicles of highway-env stay under 40 m/s; a larger jump between frames would mean two
# vehicles sharing an id.
MAX_STEP_METRES = 40.0 * FRAME_SECONDS


def test_one_step_is_half_a_second_of_simulated_time() -> None:
    env = make_highway_env("highway-fast-v0")
    env.reset(seed=0)
    clock = SimulatorClock()
    clock.attach(env.unwrapped.road)
    for _ in range(3):
        env.step(1)
        assert clock.lap() == pytest.approx(FRAME_SECONDS, abs=1e-12)
    env.close()


def test_clock_catches_highway_fast_default_rate() -> None:
    import gymnasium as gym

    # highway-fast's own 5 Hz with 2 Hz decisions runs 2 sim steps (0.4 s) per env step,
    # while env.time claims 0.5 s.
    env = gym.make("highway-fast-v0", config={"policy_frequency": 2})
    env.reset(seed=0)
    clock = SimulatorClock()
    clock.attach(env.unwrapped.road)
    env.step(1)
    assert env.unwrapped.time == pytest.approx(0.5)
    with pytest.raises(SimulatorClockError, match="simulated 0.400000 s"):
        clock.check_frame()
    env.close()


@pytest.mark.parametrize(
    ("frequency", "config", "message"),
    [
        (5, None, "positive multiple of 2"),
        (0, None, "positive multiple of 2"),
        (10.0, None, "positive multiple of 2"),
        (10, {"policy_frequency": 1}, r"config\['policy_frequency'\]: .* expected 2, got 1"),
        (10, {"simulation_frequency": 20}, "pass simulation_frequency"),
    ],
)
def test_config_rejects_rates_that_break_the_frame(frequency, config, message) -> None:
    with pytest.raises(ValueError, match=message):
        highway_config(frequency, config)


def test_unknown_scenario_suggests_a_name() -> None:
    with pytest.raises(ValueError, match="Did you mean 'highway-fast-v0'"):
        check_scenario("highway-fats-v0")
    with pytest.raises(ValueError, match="expected a highway-env id"):
        check_scenario("CartPole-v1")


def test_an_ego_that_takes_no_meta_actions_is_a_clear_error() -> None:
    assert [check_ego_actions(scenario) for scenario in SCENARIOS] == list(SCENARIOS)
    with pytest.raises(ValueError, match="'parking-v0': its ego takes ContinuousAction"):
        check_ego_actions("parking-v0")
    # A scenario made to steer fails at its first step, naming the config that would do.
    with pytest.raises(ValueError, match="ego takes ContinuousAction; configure 'action'"):
        record_episode("highway-fast-v0", 0, config={"action": {"type": "ContinuousAction"}})


@pytest.mark.parametrize("scenario", SCENARIOS)
def test_every_scenario_records_windows_the_metric_scores(scenario: str) -> None:
    sequence = record_episode(scenario, seed=3, max_frames=14)
    frames = np.unique(sequence.frame_id)
    assert frames[0] == 0 and np.array_equal(frames, np.arange(frames.size))
    assert frames.size >= 12, "episode too short for one window"
    assert set(np.unique(sequence.object_type)) == {1}
    assert np.all((sequence.length == 5.0) & (sequence.width == 2.0))
    assert np.all((sequence.heading >= -np.pi) & (sequence.heading < np.pi))
    for object_id in np.unique(sequence.object_id):
        rows = np.flatnonzero(sequence.object_id == object_id)
        seen = sequence.frame_id[rows]
        # An id covers one unbroken stretch of frames and moves physically between them.
        assert np.array_equal(seen, np.arange(seen[0], seen[0] + seen.size))
        steps = np.linalg.norm(np.diff(sequence.position[rows], axis=0), axis=1)
        assert np.all(steps < MAX_STEP_METRES), (object_id, steps.max())
    windows = make_windows(sequence)
    assert windows.batch_size == frames.size - 11
    prediction = make_predictor("cv").predict(windows.observation())
    result = DisplacementMetrics().update(
        prediction,
        windows.future,
        windows.future_mask,
        windows.future_category,
        windows.considered,
    )
    assert result["count_ADEv"] > 0 and result["count_ADEp"] == result["count_ADEb"] == 0
    assert 0.0 <= result["ADEv"] < 50.0


def test_vehicles_spawned_mid_episode_get_new_ids() -> None:
    sequence = record_episode("intersection-v0", seed=1)
    ids, first_index = np.unique(sequence.object_id, return_index=True)
    first_frame = sequence.frame_id[first_index]
    assert (first_frame > 0).sum() >= 3, "too few vehicles spawned during the episode"
    # Ids are handed out in order of first appearance, so a spawned vehicle never takes
    # the id of one already recorded.
    assert np.all(np.diff(first_frame[np.argsort(ids)]) >= 0)


def test_tracker_gives_a_new_id_to_a_vehicle_that_arrives_as_another_leaves() -> None:
    """Were the leaver freed on leaving, CPython would hand its address to the newcomer (an
    object of the same size), and a lookup by ``id()`` would give the newcomer its id."""
    tracker = VehicleTracker()
    a, b = object(), object()
    assert tracker.ids([a, b]).tolist() == [1, 2]
    del a
    c = object()
    assert tracker.ids([c, b]).tolist() == [3, 2]
    assert tracker.ids([c]).tolist() == [3]


def test_long_vehicles_are_big_vehicles() -> None:
    env = make_highway_env("highway-fast-v0")
    env.reset(seed=0)
    vehicles = list(env.unwrapped.road.vehicles[:3])
    vehicles[1].LENGTH = 12.0
    _, category = vehicle_state(vehicles)
    assert category.tolist() == [1, 2, 1]
    env.close()


def test_written_file_loads_back_through_the_apolloscape_reader(tmp_path) -> None:
    sequence = record_episode("highway-fast-v0", seed=5, max_frames=20)
    path = write_sequence(sequence, tmp_path / "highway.txt")
    loaded = read_sequence(path)
    order = np.lexsort((sequence.object_id, sequence.frame_id))
    assert np.array_equal(loaded.frame_id, sequence.frame_id[order])
    assert np.array_equal(loaded.object_id, sequence.object_id[order])
    assert np.array_equal(loaded.object_type, sequence.object_type[order])
    np.testing.assert_allclose(loaded.position, sequence.position[order], atol=5e-4)
    np.testing.assert_allclose(loaded.heading, sequence.heading[order], atol=5e-4)
    assert make_windows(loaded).batch_size == 9


def test_recording_is_deterministic_and_seeds_differ() -> None:
    first = [
        format_sequence(s) for s in record_episodes("highway-fast-v0", 2, seed=7, max_frames=12)
    ]
    again = format_sequence(record_episode("highway-fast-v0", seed=7, max_frames=12))
    other = format_sequence(record_episode("highway-fast-v0", seed=8, max_frames=12))
    assert first[0] == again and first[1] == other
    assert first[0] != first[1]


def test_recording_does_not_depend_on_earlier_scenarios() -> None:
    before = format_sequence(record_episode("highway-fast-v0", seed=2, max_frames=12))
    record_episode("intersection-v0", seed=0, max_frames=3)
    assert format_sequence(record_episode("highway-fast-v0", seed=2, max_frames=12)) == before


def test_recording_is_identical_in_another_process() -> None:
    code = (
        "import sys\n"
        "from s2t_gym.data.apolloscape import format_sequence\n"
        "from s2t_gym.data.highway import record_episode\n"
        "sys.stdout.write(format_sequence(record_episode('merge-v0', seed=4, max_frames=12)))\n"
    )
    other = subprocess.run(
        [sys.executable, "-c", code],
        capture_output=True,
        text=True,
        check=True,
        env={**os.environ, "PYTHONHASHSEED": "123"},
    ).stdout
    here = format_sequence(record_episode("merge-v0", seed=4, max_frames=12))
    assert other == here and len(here.splitlines()) > 12
