"""highway-env traffic as a source of sequences, recorded at the dataset's 2 Hz.

A scenario (``highway-fast-v0``, ``highway-v0``, ``merge-v0``, ``roundabout-v0``,
``intersection-v0``, ...) is run with ``policy_frequency`` 2, so one env step is one 0.5 s
frame, and a ``simulation_frequency`` that is an integer multiple of 2 Hz (10 by default),
so that the frame is made of whole simulator steps. The frame length is *measured*: every
``dt`` the road integrates is summed (``SimulatorClock``) and a frame that is not 0.5 s is an
error. highway-env's own ``env.time`` only counts ``1 / policy_frequency`` per step; with
highway-fast's default 5 Hz it claims 0.5 s while the road moves 0.4 s.

Every vehicle on the road is recorded at every frame: x, y (m, highway-env's world frame),
length, width (m), heading (rad, wrapped to [-pi, pi)) and a category: 1 (small vehicle) for
vehicles shorter than ``BIG_VEHICLE_LENGTH``, 2 (big vehicle) for longer ones (highway-env's
stock vehicles are all 5 m cars; a configured truck class would be 2). Static road objects
(merge-v0's obstacle) are not vehicles and are not recorded. Ids are our own, assigned in
order of first appearance from 1 (Python object ids are reused once a vehicle leaves).

The ego vehicle is recorded like any other. It drives with ``ego_policy``:

* ``"headway"`` (default): ``SLOWER`` when the vehicle ahead in its lane is less than
  ``HEADWAY_SECONDS`` away at the ego's speed, ``IDLE`` otherwise (few ego crashes, so longer
  episodes);
* ``"idle"``: always ``IDLE`` (keep lane and target speed).

An episode ends when the scenario terminates or truncates (ego crash or arrival, duration)
or after ``max_frames`` frames. The same scenario, seed and settings give the same sequence,
in any process.
"""

from __future__ import annotations

import difflib
import math
import os
import re
from collections.abc import Iterator, Mapping
from pathlib import Path
from typing import TYPE_CHECKING, Any, cast

import gymnasium as gym
import numpy as np
from gymnasium.envs.registration import load_env_creator

from s2t_gym.data.scenes import BIG_VEHICLE, FRAME_SECONDS, HEADING, LENGTH, SMALL_VEHICLE, WIDTH
from s2t_gym.data.sequence import Sequence

if TYPE_CHECKING:
    from highway_env.envs.common.abstract import AbstractEnv

SCENARIOS = ("highway-fast-v0", "highway-v0", "merge-v0", "roundabout-v0", "intersection-v0")
"""Scenarios that are tested. Other highway-env ids are accepted where their env takes the
``config`` keyword and observes a Box (not parking's dict, nor lane-keeping); recording them
needs an ego that takes meta-actions (not racetrack's continuous ones)."""
POLICY_FREQUENCY = 2
DEFAULT_SIMULATION_FREQUENCY = 10
BIG_VEHICLE_LENGTH = 6.0
HEADWAY_SECONDS = 1.5
EGO_POLICIES = ("headway", "idle")
META_ACTIONS = "DiscreteMetaAction"
"""The highway-env action type that the recorded ego's policies choose from."""
_CLOCK_TOLERANCE = 1e-9
_RECORDING_NAME = re.compile(r"(?P<scenario>[\w.-]+-v\d+)_seed\d+")

# intersection-v0 sets these IDMVehicle class attributes on reset and never restores them,
# which would change every later scenario of the process. Restoring the import-time values
# before each reset keeps a recording independent of what the process ran before; values
# set otherwise (a user's own traffic settings) are left alone.
_INTERSECTION_IDM = {"DISTANCE_WANTED": 7, "COMFORT_ACC_MAX": 6, "COMFORT_ACC_MIN": -3}


def _idm_class() -> type:
    from highway_env.vehicle.behavior import IDMVehicle

    return IDMVehicle


_IDM_DEFAULTS = {name: getattr(_idm_class(), name) for name in _INTERSECTION_IDM}


class SimulatorClockError(RuntimeError):
    """A frame did not last 0.5 s of simulated time."""


def restore_simulator_defaults() -> None:
    """Undo the class-level settings intersection-v0 leaves in highway-env (call before
    reset); any other values of them are a user's, and stay."""
    idm = _idm_class()
    if all(getattr(idm, name) == value for name, value in _INTERSECTION_IDM.items()):
        for name, value in _IDM_DEFAULTS.items():
            setattr(idm, name, value)


def highway_config(
    simulation_frequency: int = DEFAULT_SIMULATION_FREQUENCY,
    config: Mapping[str, Any] | None = None,
) -> dict[str, Any]:
    """highway-env config for 2 Hz frames: ``policy_frequency`` 2 and a validated sim rate."""
    if (
        isinstance(simulation_frequency, bool)
        or not isinstance(simulation_frequency, (int, np.integer))
        or simulation_frequency <= 0
        or simulation_frequency % POLICY_FREQUENCY
    ):
        raise ValueError(
            f"simulation_frequency: expected a positive multiple of {POLICY_FREQUENCY} Hz "
            f"(e.g. 10 or 20), got {simulation_frequency!r}"
        )
    merged = dict(config or {})
    for key, wanted in (
        ("policy_frequency", POLICY_FREQUENCY),
        ("simulation_frequency", int(simulation_frequency)),
    ):
        if key in merged and merged[key] != wanted:
            raise ValueError(
                f"config[{key!r}]: frames are 0.5 s, so expected {wanted}, got {merged[key]!r}"
                + ("; pass simulation_frequency= instead" if key == "simulation_frequency" else "")
            )
        merged[key] = wanted
    return merged


def check_scenario(scenario: str) -> str:
    """Return ``scenario`` if it is a registered highway-env id, else raise naming the options."""
    import highway_env  # noqa: F401  (registers the highway-env ids)

    registry = gym.envs.registry
    spec = registry.get(scenario)
    if spec is None or not str(spec.entry_point).startswith("highway_env."):
        ids = sorted(k for k, s in registry.items() if str(s.entry_point).startswith("highway_env"))
        close = difflib.get_close_matches(str(scenario), ids, n=1)
        hint = f" Did you mean {close[0]!r}?" if close else ""
        raise ValueError(
            f"scenario: expected a highway-env id such as {', '.join(SCENARIOS)}, "
            f"got {scenario!r}.{hint}"
        )
    return scenario


def make_highway_env(
    scenario: str,
    *,
    simulation_frequency: int = DEFAULT_SIMULATION_FREQUENCY,
    config: Mapping[str, Any] | None = None,
    render_mode: str | None = None,
) -> gym.Env:
    """A highway-env scenario configured for 2 Hz frames (one step = 0.5 s)."""
    check_scenario(scenario)
    return gym.make(
        scenario,
        config=highway_config(simulation_frequency, config),
        render_mode=render_mode,
    )


class _CountedStep:
    """``road.step`` that adds each ``dt`` to a clock first.

    An object, not a closure over the road: a deep copy of the env (highway-env makes them,
    and so do planners) then steps its own road, and the env still pickles.
    """

    def __init__(self, clock: SimulatorClock, road: Any) -> None:
        self.clock, self.road = clock, road

    def __call__(self, dt: float, *args: Any, **kwargs: Any) -> Any:
        self.clock.elapsed += dt
        return type(self.road).step(self.road, dt, *args, **kwargs)


class SimulatorClock:
    """Measures simulated time by summing the ``dt`` of every ``road.step`` call."""

    def __init__(self) -> None:
        self._road: Any = None
        self.elapsed = 0.0
        """Seconds integrated since the clock was attached or last ``lap``."""

    def attach(self, road: Any) -> None:
        """Start counting on ``road`` (a new road after every env reset)."""
        if road is self._road:
            return
        road.step = _CountedStep(self, road)
        self._road = road
        self.elapsed = 0.0

    def lap(self) -> float:
        """Seconds since the last lap; the counter restarts."""
        elapsed, self.elapsed = self.elapsed, 0.0
        return elapsed

    def check_frame(self) -> None:
        """Raise ``SimulatorClockError`` unless exactly one 0.5 s frame passed since the lap."""
        elapsed = self.lap()
        if abs(elapsed - FRAME_SECONDS) > _CLOCK_TOLERANCE:
            raise SimulatorClockError(
                f"one env step simulated {elapsed:.6f} s, expected {FRAME_SECONDS} s: use "
                f"policy_frequency {POLICY_FREQUENCY} and a simulation_frequency that is a "
                f"multiple of {POLICY_FREQUENCY}"
            )


class VehicleTracker:
    """Gives each simulator vehicle an id of our own, stable while it stays on the road.

    Holding a reference to every tracked vehicle keeps its Python ``id()`` from being reused
    until the tracker has seen it leave.
    """

    def __init__(self) -> None:
        self._live: dict[int, tuple[Any, int]] = {}
        self._next_id = 1

    def reset(self) -> None:
        self._live = {}
        self._next_id = 1

    def __getstate__(self) -> dict[str, Any]:
        return {"tracked": list(self._live.values()), "next_id": self._next_id}

    def __setstate__(self, state: dict[str, Any]) -> None:
        # A copy (deepcopy, pickle) holds copies of the vehicles, at addresses of their own.
        self._live = {id(vehicle): (vehicle, i) for vehicle, i in state["tracked"]}
        self._next_id = state["next_id"]

    def ids(self, vehicles: list[Any]) -> np.ndarray:
        """(M,) int64 ids of ``vehicles``, new ids for vehicles not seen on the last call."""
        live: dict[int, tuple[Any, int]] = {}
        out = np.empty(len(vehicles), np.int64)
        for i, vehicle in enumerate(vehicles):
            entry = self._live.get(id(vehicle))
            if entry is None or entry[0] is not vehicle:
                entry = (vehicle, self._next_id)
                self._next_id += 1
            live[id(vehicle)] = entry
            out[i] = entry[1]
        self._live = live
        return out


def vehicle_state(vehicles: list[Any]) -> tuple[np.ndarray, np.ndarray]:
    """(M, 5) float64 x, y, length, width, heading and (M,) int64 category of ``vehicles``.

    The state's columns are the history features but the category, in their order (``X`` ..
    ``HEADING`` of ``s2t_gym.data.scenes``).
    """
    state = np.empty((len(vehicles), 5), np.float64)
    for i, vehicle in enumerate(vehicles):
        x, y = vehicle.position
        state[i] = (x, y, vehicle.LENGTH, vehicle.WIDTH, vehicle.heading)
    state[:, HEADING] = (state[:, HEADING] + math.pi) % (2 * math.pi) - math.pi
    category = np.where(state[:, LENGTH] >= BIG_VEHICLE_LENGTH, BIG_VEHICLE, SMALL_VEHICLE)
    return state, category.astype(np.int64)


def check_ego_actions(scenario: str) -> str:
    """Return ``scenario`` if its ego takes highway-env's meta-actions by default (the ones
    ``ego_action`` chooses from), else raise naming the scenarios to use instead."""
    # check_scenario accepts only a "highway_env...." module path as the entry point.
    entry_point = cast(str, gym.spec(check_scenario(scenario)).entry_point)
    default_config = getattr(load_env_creator(entry_point), "default_config", None)
    action = default_config()["action"]["type"] if default_config else META_ACTIONS
    if action != META_ACTIONS:
        raise ValueError(
            f"scenario {scenario!r}: its ego takes {action}, but a recording drives the ego "
            f"with highway-env's {META_ACTIONS} (IDLE, SLOWER); choose a scenario such as "
            f"{', '.join(SCENARIOS)}"
        )
    return scenario


def check_highway_env_options(scenario: str, config: Mapping[str, Any]) -> None:
    """Raise on a key of ``config`` that ``scenario``'s env has no option of (highway-env
    would ignore it without a word)."""
    entry_point = cast(str, gym.spec(check_scenario(scenario)).entry_point)
    default_config = getattr(load_env_creator(entry_point), "default_config", None)
    known = sorted(default_config()) if default_config else []
    for key in config:
        if known and key not in known:
            close = difflib.get_close_matches(str(key), known, n=1)
            hint = f" (did you mean {close[0]!r}?)" if close else ""
            raise ValueError(
                f"highway_env_config: {scenario} has no option {key!r}{hint}; its options: "
                f"{', '.join(known)}"
            )


def _check_ego_policy(policy: str) -> None:
    if policy not in EGO_POLICIES:
        raise ValueError(f"ego_policy: expected one of {', '.join(EGO_POLICIES)}, got {policy!r}")


def highway_base(env: gym.Env) -> AbstractEnv:
    """The highway-env env under ``env``'s wrappers, typed as one (not checked)."""
    return cast("AbstractEnv", env.unwrapped)


def ego_action(env: gym.Env, policy: str = "headway") -> int:
    """The ego's next action under ``policy`` (see the module docstring)."""
    base = highway_base(env)
    actions = getattr(base.action_type, "actions_indexes", None)
    if actions is None:
        raise ValueError(
            f"ego_policy {policy!r} drives the ego with highway-env's {META_ACTIONS} (IDLE, "
            f"SLOWER), but this env's ego takes {type(base.action_type).__name__}; configure "
            f"'action': {{'type': '{META_ACTIONS}'}} or choose a scenario such as "
            f"{', '.join(SCENARIOS)}"
        )
    if policy == "idle":
        return int(actions["IDLE"])
    _check_ego_policy(policy)  # "headway" from here on
    ego = base.vehicle
    front, _ = base.road.neighbour_vehicles(ego, ego.lane_index)
    if front is not None and ego.speed > 0:
        gap = np.linalg.norm(front.position - ego.position) - (front.LENGTH + ego.LENGTH) / 2
        if gap / ego.speed < HEADWAY_SECONDS and "SLOWER" in actions:
            return int(actions["SLOWER"])
    return int(actions["IDLE"])


class TrafficRecorder:
    """Records the vehicles of a 2 Hz highway-env env frame by frame, checking the clock."""

    def __init__(self) -> None:
        self.clock = SimulatorClock()
        self.tracker = VehicleTracker()
        self._columns: list[tuple[np.ndarray, ...]] = []
        self.frame = -1

    def start(self, env: gym.Env) -> None:
        """Call right after ``env.reset()``: records frame 0."""
        self.tracker.reset()
        self._columns = []
        self.frame = -1
        self.clock = SimulatorClock()
        self.clock.attach(highway_base(env).road)
        self._record(env)

    def step(self, env: gym.Env) -> None:
        """Call right after ``env.step()``: checks that 0.5 s passed and records the frame."""
        self.clock.attach(highway_base(env).road)
        self.clock.check_frame()
        self._record(env)

    def _record(self, env: gym.Env) -> None:
        vehicles = list(highway_base(env).road.vehicles)
        ids = self.tracker.ids(vehicles)
        state, category = vehicle_state(vehicles)
        self.frame += 1
        self._columns.append((np.full(len(vehicles), self.frame), ids, category, state))

    def sequence(self, name: str) -> Sequence:
        """Everything recorded since ``start`` as a validated ``Sequence``."""
        if not self._columns:
            raise RuntimeError("TrafficRecorder.sequence: call start(env) first")
        frame, ids, category, state = (np.concatenate(c) for c in zip(*self._columns, strict=True))
        return Sequence.from_columns(
            name=name,
            frame_id=frame,
            object_id=ids,
            object_type=category,
            position=state[:, :2],
            length=state[:, LENGTH],
            width=state[:, WIDTH],
            heading=state[:, HEADING],
        )


def episode_name(scenario: str, seed: int) -> str:
    """Name (and file stem) of the recording of ``scenario`` under ``seed``."""
    return f"{scenario}_seed{seed}"


def recorded_scenario(name: str | os.PathLike[str]) -> str | None:
    """The scenario whose recording a file's ``name`` is (``episode_name``'s form), or None."""
    match = _RECORDING_NAME.fullmatch(Path(name).stem)
    return match["scenario"] if match else None


def record_episode(
    scenario: str,
    seed: int,
    *,
    max_frames: int | None = None,
    ego_policy: str = "headway",
    simulation_frequency: int = DEFAULT_SIMULATION_FREQUENCY,
    config: Mapping[str, Any] | None = None,
    env: gym.Env | None = None,
) -> Sequence:
    """Simulate one episode of ``scenario`` from ``reset(seed=seed)`` and record it at 2 Hz.

    ``env`` reuses an env made by ``make_highway_env`` (the other settings are then its own).
    """
    _check_ego_policy(ego_policy)
    if max_frames is not None and max_frames < 1:
        raise ValueError(f"max_frames: expected a positive integer or None, got {max_frames}")
    owned = env is None
    if env is None:
        env = make_highway_env(scenario, simulation_frequency=simulation_frequency, config=config)
    try:
        restore_simulator_defaults()
        env.reset(seed=int(seed))
        recorder = TrafficRecorder()
        recorder.start(env)
        done = False
        while not done and (max_frames is None or recorder.frame + 1 < max_frames):
            _, _, terminated, truncated, _ = env.step(ego_action(env, ego_policy))
            recorder.step(env)
            done = terminated or truncated
        return recorder.sequence(episode_name(scenario, seed))
    finally:
        if owned:
            env.close()


def record_episodes(
    scenario: str,
    episodes: int,
    seed: int,
    **kwargs: Any,
) -> Iterator[Sequence]:
    """Episodes ``seed, seed + 1, ..., seed + episodes - 1`` of ``scenario``, one env reused."""
    if episodes < 1:
        raise ValueError(f"episodes: expected a positive integer, got {episodes}")
    settings = {k: kwargs.pop(k) for k in ("simulation_frequency", "config") if k in kwargs}
    env = make_highway_env(scenario, **settings)
    try:
        for index in range(episodes):
            yield record_episode(scenario, seed + index, env=env, **kwargs)
    finally:
        env.close()
