"""The highway-env source: each episode is freshly simulated traffic, window by window.

``gymnasium.make("s2t_gym/HighwayPrediction-v0", scenario="highway-fast-v0", ...)`` is the
prediction env (same observation, action and reward as ``s2t_gym/ApolloScape-v0``) over a
highway-env scenario recorded at 2 Hz by ``s2t_gym.data.highway``. Its scenes hold only
vehicles (categories 1 and 2), so only ADEv/FDEv are reported (``info["ADEp"]`` and
``info["ADEb"]`` are ``None``) and the reward is minus the window's ADEv: the official
weights renormalised over the categories present.

>>> import gymnasium as gym
>>> import s2t_gym
>>> env = gym.make("s2t_gym/HighwayPrediction-v0", scenario="merge-v0", max_frames=16)
>>> observation, info = env.reset(seed=0)
>>> info["sequence"], info["num_windows"], observation["history"].shape
('merge-v0_seed1826701615', 5, (128, 6, 6))
>>> cv = s2t_gym.make_predictor("cv")
>>> observation, reward, terminated, truncated, info = env.step(cv.predict(observation))
>>> round(reward, 3), round(info["ADEv"], 3), info["ADEp"], info["count_ADEv"]
(-6.654, 6.654, None, 30)
"""

from __future__ import annotations

import difflib
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np

from s2t_gym.data.highway import (
    DEFAULT_SIMULATION_FREQUENCY,
    EGO_POLICIES,
    check_ego_actions,
    check_highway_env_options,
    highway_config,
    make_highway_env,
    record_episode,
)
from s2t_gym.data.scenes import BIG_VEHICLE, SMALL_VEHICLE, WINDOW_STEPS, SceneBatch
from s2t_gym.data.windows import make_windows
from s2t_gym.envs.config import PredictionConfig, check_int

MAX_ATTEMPTS = 20
"""Simulated episodes tried per reset before giving up on getting one window."""


@dataclass(frozen=True)
class HighwayConfig(PredictionConfig):
    """Options of ``s2t_gym/HighwayPrediction-v0`` (and the fields of ``PredictionConfig``).

    ``position_limit`` defaults to 2000 m: highway-v0's 50 vehicles spread over ~700 m
    around a window's centre.
    """

    position_limit: float = 2000.0
    scenario: str = "highway-fast-v0"
    """A highway-env id: highway-fast-v0, highway-v0, merge-v0, roundabout-v0, intersection-v0."""
    stride: int = 1
    """Frames between the starts of consecutive windows of an episode."""
    max_frames: int | None = None
    """Cap on the frames simulated per episode (at least 12); None: the scenario's own end."""
    ego_policy: str = "headway"
    """How the ego drives: 'headway' (slow down under a 1.5 s gap) or 'idle'."""
    simulation_frequency: int = DEFAULT_SIMULATION_FREQUENCY
    """highway-env's integration rate (Hz), a multiple of 2 so a frame is whole steps."""
    highway_env_config: Mapping[str, Any] | None = None
    """highway-env config on top of the scenario's (e.g. ``{"vehicles_count": 20,
    "other_vehicles_type": ...}``); its frequencies are the two above."""

    def __post_init__(self) -> None:
        super().__post_init__()
        owner = type(self).__name__
        object.__setattr__(self, "stride", check_int(owner, "stride", self.stride, 1))
        if self.max_frames is not None:
            frames = check_int(owner, "max_frames", self.max_frames, WINDOW_STEPS)
            object.__setattr__(self, "max_frames", frames)
        if self.ego_policy not in EGO_POLICIES:
            close = difflib.get_close_matches(str(self.ego_policy), EGO_POLICIES, n=1)
            hint = f" (did you mean {close[0]!r}?)" if close else ""
            raise ValueError(
                f"{owner}.ego_policy: expected one of {', '.join(EGO_POLICIES)}, "
                f"got {self.ego_policy!r}{hint}"
            )
        check_ego_actions(self.scenario)
        extra = self.highway_env_config
        if extra is not None and not (
            isinstance(extra, Mapping) and all(isinstance(key, str) for key in extra)
        ):
            raise TypeError(
                f"{owner}.highway_env_config: expected a dict of highway-env options, got {extra!r}"
            )
        if extra is not None:
            check_highway_env_options(self.scenario, extra)
            object.__setattr__(self, "highway_env_config", dict(extra))
        highway_config(self.simulation_frequency, extra)

    def make_source(self) -> HighwaySource:
        return HighwaySource(self)


class HighwaySource:
    """Episodes simulated on demand (``SceneSource``); ``episodes()`` is empty.

    ``sample_episode(rng)`` draws a highway-env seed from ``rng``, records that episode and
    returns its windows; an episode too short for one window (an early ego crash) is
    replaced by the next draw. The highway-env instance is rebuilt after unpickling.
    """

    name = "highway"
    categories: tuple[int, ...] = (SMALL_VEHICLE, BIG_VEHICLE)

    def __init__(self, config: HighwayConfig) -> None:
        self.config = config
        self._env: Any = None

    def episodes(self) -> tuple[str, ...]:
        return ()

    def sample_episode(self, rng: np.random.Generator, episode: str | None = None) -> SceneBatch:
        if episode is not None:
            raise ValueError(
                f"episode {episode!r}: the highway source simulates its episodes and has no "
                "named ones; reset with seed=... instead of options={'episode': ...}"
            )
        if self._env is None:
            self._env = make_highway_env(
                self.config.scenario,
                simulation_frequency=self.config.simulation_frequency,
                config=self.config.highway_env_config,
            )
        for _ in range(MAX_ATTEMPTS):
            sequence = record_episode(
                self.config.scenario,
                int(rng.integers(2**31)),
                max_frames=self.config.max_frames,
                ego_policy=self.config.ego_policy,
                env=self._env,
            )
            windows = make_windows(sequence, self.config.stride)
            if windows.batch_size:
                return windows
        hint = "" if self.config.ego_policy == "headway" else "; try ego_policy='headway'"
        raise RuntimeError(
            f"{self.config.scenario}: {MAX_ATTEMPTS} simulated episodes in a row ended before "
            f"{WINDOW_STEPS} frames{hint}"
        )

    def close(self) -> None:
        """Close the highway-env instance (a new one is made on the next draw)."""
        if self._env is not None:
            self._env.close()
            self._env = None

    def __getstate__(self) -> dict[str, Any]:
        return {"config": self.config, "_env": None}
