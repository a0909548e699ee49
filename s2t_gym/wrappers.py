"""Forecasts of the surrounding traffic as observation features for RL driving agents.

``PredictiveFeatureWrapper`` wraps a highway-env driving env (the agent drives as usual):
every step it records all vehicles at 2 Hz, runs a predictor once over the whole scene and
adds the predicted next 3 s of the K nearest vehicles, in the ego frame, to the observation.
"""

from __future__ import annotations

import math
import warnings
from collections import deque
from typing import Any, SupportsFloat, cast

import gymnasium as gym
import numpy as np
from gymnasium import spaces
from gymnasium.error import ResetNeeded
from gymnasium.utils import RecordConstructorArgs

from s2t_gym.data.highway import (
    POLICY_FREQUENCY,
    SimulatorClock,
    VehicleTracker,
    highway_base,
    restore_simulator_defaults,
    vehicle_state,
)
from s2t_gym.data.scenes import (
    CATEGORY,
    FUTURE_STEPS,
    HEADING,
    HISTORY_STEPS,
    NUM_FEATURES,
    scene_centre,
)
from s2t_gym.metrics import DisplacementMetrics
from s2t_gym.predictors.base import Predictor, make_predictor
from s2t_gym.predictors.learned import warn_if_not_trained_on

OBSERVATION_KEY = "observation"
FUTURE_KEY = "predicted_future"
MASK_KEY = "predicted_mask"
PREDICTION_COLOUR = (220, 30, 200)
# highway-env features that lie in [-1, 1] whatever the observation's settings.
UNIT_FEATURES = frozenset({"presence", "on_road", "cos_h", "sin_h", "cos_d", "sin_d"})
# Kinematics normalises these when its config has no features_range.
DEFAULT_RANGED_FEATURES = frozenset({"x", "y", "vx", "vy"})
FUTURE_SECONDS = 3.0


def _check_positive(name: str, value: object, integer: bool = False) -> None:
    kinds = (int, np.integer) if integer else (int, float, np.integer, np.floating)
    if (
        not isinstance(value, kinds)
        or isinstance(value, bool)
        or not math.isfinite(value)
        or value <= 0
    ):
        kind = "integer" if integer else "number"
        raise ValueError(f"{name}: expected a positive finite {kind}, got {value!r}")


class PredictiveFeatureWrapper(gym.Wrapper, RecordConstructorArgs):
    """Adds predicted futures of the nearest vehicles to a highway-env observation.

    ## Observation Space

    A flat ``Dict`` of finite ``Box``es: float32 and 2-D but for an image observation.
    ``K`` is ``num_vehicles``; ``D`` is ``max_distance`` (m); ``u`` is the unit of positions:
    ``D`` metres when ``normalize`` (the default), else 1 m.

    | key              | shape    | content                                                  |
    |------------------|----------|----------------------------------------------------------|
    | observation      | (R, C)   | the wrapped env's observation (Kinematics: vehicles x    |
    |                  |          | features; a flat vector as (1, n), more axes folded into |
    |                  |          | C), infinite bounds made finite (see Arguments), values  |
    |                  |          | clipped to them and NaN read as 0; an image (a 3-D uint8 |
    |                  |          | Box, e.g. GrayscaleObservation) as it is, for a CNN      |
    | predicted_future | (K, 12)  | x0 y0 x1 y1 .. x5 y5: each vehicle's predicted position  |
    |                  |          | 0.5, 1.0, .. 3.0 s ahead, in the ego frame now (origin   |
    |                  |          | the ego, x along its heading, y 90 degrees from x toward |
    |                  |          | highway-env's +y), in units of ``u``, clipped to         |
    |                  |          | +-(D + 3 s x highway-env's top speed)                    |
    | predicted_mask   | (K, 1)   | 1 for a real vehicle, 0 for an empty row (zeros)         |

    Rows are the K nearest other vehicles within ``D`` of the ego (straight-line distance,
    behind it too), nearest first: not Kinematics' rows, which follow the lane and have
    their own scales; ``info["predicted_vehicle_id"]`` names each row's vehicle. They are
    read after the env's step, so on intersection-v0, which removes and spawns vehicles after
    computing its observation, they may hold a vehicle its observation does not yet show.

    ## How it predicts

    Each step (one 0.5 s frame; checked on the simulator's own clock, see
    ``s2t_gym.data.highway``) the wrapper records every vehicle on the road with a stable
    id. The scene of the last 6 frames goes to the predictor in one batched call over all
    vehicles (the ego included, as context), centred as the data sources centre a scene (on
    the mean position of the vehicles on the road now); a vehicle seen for fewer than 6
    frames has a partial history mask, as in ApolloScape. At reset every vehicle has been
    seen in one frame, so constant velocity forecasts it standing still; the forecasts move
    from the first step on.

    ## Online scoring

    With ``score_online`` each step's predictions wait in a buffer until their 6 future
    frames have happened; then ``info`` gets ``prediction_ADE`` and ``prediction_FDE`` (m,
    over the other vehicles still on the road; ``nan`` without any) of the predictions
    made 3 s earlier, and ``prediction_episode_ADE`` / ``prediction_episode_FDE`` pooled
    over the episode so far. Predictions whose future is cut off by the episode's end are
    not scored. ``info["predicted_vehicle_id"]`` (K,) names each row's vehicle (-1 empty).

    ## Arguments

    * ``env``: a highway-env env (``gymnasium.make("highway-fast-v0", config=...)``) with
      ``policy_frequency`` 2 and a ``simulation_frequency`` that is a multiple of 2;
      ``s2t_gym.data.highway.make_highway_env(scenario)`` makes one.
    * ``predictor``: a registered predictor name (``"cv"``, ``"s2tnet"``, ...) or a
      ``Predictor``; ``checkpoint``: its weights when given by name (default: the shipped
      weights trained on highway-env traffic, where they exist).
    * ``num_vehicles=5``, ``max_distance=100.0``, ``normalize=True``,
      ``score_online=True``.
    * ``observation_bound=None``: the bound of the wrapped observation where its space has
      none. ``None`` takes the bound highway-env keeps, 1 (its Kinematics observation
      normalises and clips x, y, vx, vy to [-1, 1] by default, and ``presence``, ``cos_h``,
      ``sin_h`` lie there), and refuses an observation with features it leaves unbounded
      (``heading``, ``long_off``, ... or any with ``normalize`` or ``clip`` off, as in
      exit-v0), at construction and at a reset with a new config. A number B bounds every
      feature of such a space by +-B instead, and values beyond it are clipped (with a
      warning the first time). NaN, which highway-env gives for a feature an object lacks
      (an obstacle's heading in merge-v0), reads 0, with a warning the first time.

    ``render()`` with ``render_mode="rgb_array"`` draws the predicted futures of the K
    vehicles onto highway-env's frame.

    Some highway-env scenarios (intersection-v0) change its vehicles' class-level settings
    for every env of the process; each reset here restores highway-env's defaults first. So
    envs of different scenarios in one process change each other's traffic: give each its
    own process (``gymnasium.vector.AsyncVectorEnv``, SB3's ``SubprocVecEnv``).

    ## Example

    >>> from s2t_gym.data.highway import make_highway_env
    >>> env = PredictiveFeatureWrapper(make_highway_env("highway-fast-v0"), "cv", num_vehicles=3)
    >>> observation, info = env.reset(seed=0)
    >>> sorted(observation), observation["predicted_future"].shape, info["predicted_vehicle_id"]
    (['observation', 'predicted_future', 'predicted_mask'], (3, 12), array([2, 3, 4]))
    >>> for _ in range(12):
    ...     observation, reward, terminated, truncated, info = env.step(1)  # IDLE
    >>> round(info["prediction_ADE"], 2), round(info["prediction_episode_ADE"], 2)
    (1.75, 7.32)

    The episode's score so far is worse than the last window's: the first predictions saw a
    single frame of history, so constant velocity had them stand still.
    """

    def __init__(
        self,
        env: gym.Env,
        predictor: str | Predictor = "cv",
        *,
        checkpoint: str | None = None,
        num_vehicles: int = 5,
        max_distance: float = 100.0,
        normalize: bool = True,
        score_online: bool = True,
        observation_bound: float | None = None,
    ) -> None:
        RecordConstructorArgs.__init__(
            self,
            predictor=predictor,
            checkpoint=checkpoint,
            num_vehicles=num_vehicles,
            max_distance=max_distance,
            normalize=normalize,
            score_online=score_online,
            observation_bound=observation_bound,
        )
        gym.Wrapper.__init__(self, env)
        _check_highway_env(env)
        _check_positive("num_vehicles", num_vehicles, integer=True)
        _check_positive("max_distance", max_distance)
        if observation_bound is not None:
            _check_positive("observation_bound", observation_bound)
        if isinstance(predictor, str):
            predictor = make_predictor(predictor, checkpoint, traffic="highway")
        elif not isinstance(predictor, Predictor):
            raise TypeError(
                f"predictor: expected a registered name or a Predictor, got {predictor!r}"
            )
        elif checkpoint is not None:
            raise TypeError(
                f"checkpoint {checkpoint!r} is for a predictor given by name; the Predictor "
                "object given has its weights already (load them when making it)"
            )
        if env.unwrapped.spec is not None:
            warn_if_not_trained_on(predictor, env.unwrapped.spec.id)
        self.predictor = predictor
        self.num_vehicles = int(num_vehicles)
        self.max_distance = float(max_distance)
        self.unit = self.max_distance if normalize else 1.0
        self.score_online = bool(score_online)

        inner = self._inner_space = env.observation_space
        if not isinstance(inner, spaces.Box):
            raise TypeError(
                f"env.observation_space: expected a Box (e.g. highway-env's Kinematics), got "
                f"{inner}"
            )
        self._warned_clipping = self._warned_nan = False
        # Images stay as they are, so that a policy can read them with a CNN.
        self._image = inner.dtype == np.uint8 and len(inner.shape) == 3
        self._bound_given = observation_bound is not None
        if not self._image:
            bound = observation_bound if self._bound_given else self._kept_bound()
            self._observation_bound = 1.0 if bound is None else float(bound)
        # The farthest a vehicle within D can get in the 3 s forecast.
        limit = (self.max_distance + FUTURE_SECONDS * _top_speed()) / self.unit
        self.observation_space = spaces.Dict(
            {
                OBSERVATION_KEY: inner if self._image else self._folded_space(inner),
                FUTURE_KEY: spaces.Box(
                    -limit, limit, (self.num_vehicles, 2 * FUTURE_STEPS), np.float32
                ),
                MASK_KEY: spaces.Box(0.0, 1.0, (self.num_vehicles, 1), np.float32),
            }
        )
        self._clock = SimulatorClock()
        self._tracker = VehicleTracker()
        self._frames: deque[tuple[np.ndarray, np.ndarray, np.ndarray]] = deque(maxlen=HISTORY_STEPS)
        self._pending: deque[tuple[int, np.ndarray, np.ndarray]] = deque()
        self._frame = -1
        self._episode_metrics = DisplacementMetrics()
        self._drawn: np.ndarray | None = None
        self._row_ids = np.full(self.num_vehicles, -1, np.int64)

    def _kept_bound(self) -> float | None:
        """The bound highway-env keeps where the observation space has none (an error where
        it keeps none); None where the space is bounded."""
        inner = self.env.observation_space
        assert isinstance(inner, spaces.Box)  # checked when the wrapper was made
        if np.isfinite(np.r_[inner.low.ravel(), inner.high.ravel()]).all():
            return None
        return _highway_env_bound(highway_base(self.env).observation_type)

    def _folded_space(self, inner: spaces.Box) -> spaces.Box:
        """The 2-D float32 Box of a non-image observation, with finite bounds."""
        bound = self._observation_bound
        # 2-D for every observation type: (1, n) for a flat vector, (rows, rest) beyond 2-D.
        rows = inner.shape[0] if len(inner.shape) >= 2 else 1
        shape = (rows, int(np.prod(inner.shape)) // rows)
        low = np.where(np.isfinite(inner.low), inner.low, -bound).reshape(shape)
        high = np.where(np.isfinite(inner.high), inner.high, bound).reshape(shape)
        return spaces.Box(low.astype(np.float32), high.astype(np.float32), dtype=np.float32)

    def _box(self, key: str) -> spaces.Box:
        """The ``Box`` of ``key`` in the observation space (every key's is one)."""
        return cast(spaces.Box, cast(spaces.Dict, self.observation_space)[key])

    def _observation_feature(self, observation: np.ndarray) -> np.ndarray:
        """The wrapped env's observation as the ``observation`` key holds it."""
        if self._image:
            return np.asarray(observation, np.uint8)
        space = self._box(OBSERVATION_KEY)
        inner = np.asarray(observation, np.float32).reshape(space.shape)
        missing = np.isnan(inner)
        if missing.any():
            if not self._warned_nan:
                self._warned_nan = True
                warnings.warn(
                    "the env's observation holds NaN (highway-env's value for a feature an "
                    "object lacks, e.g. an obstacle's heading): they read 0",
                    stacklevel=4,
                )
            inner = np.where(missing, np.float32(0.0), inner)
        if not self._warned_clipping and ((inner < space.low) | (inner > space.high)).any():
            self._warned_clipping = True
            warnings.warn(
                f"the env's observation holds values out of its bounds (up to "
                f"{np.abs(inner).max():.3g}; infinite bounds read as +-observation_bound, "
                f"{self._observation_bound:g}): they are clipped; keep highway-env's "
                "normalised observation or raise observation_bound",
                stacklevel=4,
            )
        return np.clip(inner, space.low, space.high)

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
        self._frame = -1  # until this reset has succeeded
        restore_simulator_defaults()
        observation, info = self.env.reset(seed=seed, options=options)
        # A config given here or by env.unwrapped.configure(...) since the last reset may have
        # changed the frame rate or the observation that the spaces were built on.
        _check_highway_env(self.env)
        if self.env.observation_space != self._inner_space:
            raise ValueError(
                f"a new config changed the env's observation space to "
                f"{self.env.observation_space}, from {self._inner_space} that this wrapper's "
                "spaces were built on; wrap an env made with that config instead"
            )
        if not self._image and not self._bound_given:
            self._kept_bound()  # a new config may observe features highway-env leaves unbounded
        self._clock = SimulatorClock()
        self._clock.attach(highway_base(self.env).road)
        self._tracker.reset()
        self._frames.clear()
        self._pending.clear()
        self._frame = -1
        self._episode_metrics = DisplacementMetrics()
        return self._augment(observation, info)

    def step(
        self, action: Any
    ) -> tuple[dict[str, np.ndarray], SupportsFloat, bool, bool, dict[str, Any]]:
        if self._frame < 0:
            raise ResetNeeded("call reset() before step()")
        observation, reward, terminated, truncated, info = self.env.step(action)
        self._clock.attach(highway_base(self.env).road)
        self._clock.check_frame()
        observation, info = self._augment(observation, info)
        return observation, reward, terminated, truncated, info

    def _augment(
        self, observation: np.ndarray, info: dict[str, Any]
    ) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
        """The observation with its forecasts; after an error (e.g. in the predictor) the
        frames recorded are incomplete, so the next ``step`` needs a reset first."""
        try:
            return self._with_forecasts(observation, info)
        except BaseException:
            self._frame = -1
            raise

    def _with_forecasts(
        self, observation: np.ndarray, info: dict[str, Any]
    ) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
        base = highway_base(self.env)
        vehicles = list(base.road.vehicles)
        ids = self._tracker.ids(vehicles)
        state, category = vehicle_state(vehicles)
        self._frame += 1
        self._frames.append((ids, state, category))
        ego = next(i for i, v in enumerate(vehicles) if v is base.vehicle)
        ego_xy, heading = state[ego, :2], state[ego, HEADING]

        # Centred as the sources centre their scenes (the learned predictors were trained on
        # those and are not invariant to where the origin lies): the agents present at this
        # scene's last history frame are the vehicles on the road now.
        centre = scene_centre(state[None, :, None, :2], np.ones((1, len(ids), 1), bool))[0]
        history, mask = self._history(ids, centre)  # (M, 6, 6), (M, 6)
        local = self.predictor.predict(
            {"history": history[None], "history_mask": mask[None], "category": category[None]}
        )[0]  # (M, 6, 2), centred
        predicted = local.astype(np.float64) + centre  # (M, 6, 2) global
        if self.score_online:
            others = np.arange(len(ids)) != ego
            self._pending.append((self._frame, ids[others], predicted[others]))
            info = info | self._score_due()

        cos, sin = math.cos(heading), math.sin(heading)
        rotation = np.array([[cos, -sin], [sin, cos]])  # columns: ego x, ego y
        ego_future = ((predicted - ego_xy) @ rotation).astype(np.float32)  # (M, 6, 2) ego frame
        distance = np.linalg.norm(state[:, :2] - ego_xy, axis=1)
        distance[ego] = np.inf
        nearest = np.argsort(distance, kind="stable")[: self.num_vehicles]
        nearest = nearest[distance[nearest] <= self.max_distance]
        k = nearest.size
        future = np.zeros((self.num_vehicles, 2 * FUTURE_STEPS), np.float32)
        limit = self._box(FUTURE_KEY).high[0, 0]
        flat = ego_future[nearest].reshape(k, 2 * FUTURE_STEPS)  # k may be 0: none in range
        future[:k] = np.clip(flat / self.unit, -limit, limit)
        row_mask = np.zeros((self.num_vehicles, 1), np.float32)
        row_mask[:k] = 1.0
        self._row_ids = np.full(self.num_vehicles, -1, np.int64)
        self._row_ids[:k] = ids[nearest]
        # Current positions then predicted ones, global: (k, 7, 2), for render().
        self._drawn = np.concatenate([state[nearest, None, :2], predicted[nearest]], axis=1)
        features = {
            OBSERVATION_KEY: self._observation_feature(observation),
            FUTURE_KEY: future,
            MASK_KEY: row_mask,
        }
        return features, info | {"predicted_vehicle_id": self._row_ids.copy()}

    def _history(self, ids: np.ndarray, centre: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(M, 6, 6) float32 features and (M, 6) bool mask of the current vehicles, their
        positions relative to ``centre``."""
        history = np.zeros((ids.size, HISTORY_STEPS, NUM_FEATURES), np.float32)
        mask = np.zeros((ids.size, HISTORY_STEPS), bool)
        first = HISTORY_STEPS - len(self._frames)
        for t, (frame_ids, state, category) in enumerate(self._frames, start=first):
            row, found = _lookup(frame_ids, ids)
            observed = state[row[found]]  # (k, 5): the features before CATEGORY, in order
            observed[:, :2] -= centre
            history[found, t, :CATEGORY] = observed
            history[found, t, CATEGORY] = category[row[found]]
            mask[found, t] = True
        return history, mask

    def _score_due(self) -> dict[str, float]:
        """Scores of the predictions whose 6 future frames are now all recorded."""
        if not self._pending or self._pending[0][0] + FUTURE_STEPS > self._frame:
            return {}
        _, ids, prediction = self._pending.popleft()  # (M,), (M, 6, 2) global
        truth = np.zeros(prediction.shape, np.float64)
        present = np.zeros(prediction.shape[:2], bool)
        classes = np.zeros(prediction.shape[:2], np.int64)
        for t, (frame_ids, state, category) in enumerate(self._frames):
            row, found = _lookup(frame_ids, ids)
            truth[found, t] = state[row[found], :2]
            present[found, t] = True
            classes[found, t] = category[row[found]]
        # Positions are global here; subtract one shared point to keep float32 sums exact.
        centre = prediction[:, -1].mean(axis=0) if len(ids) else np.zeros(2)
        window = DisplacementMetrics()
        window.update(
            (prediction - centre)[None],
            (truth - centre)[None],
            present[None],
            classes[None],
            np.ones((1, len(ids)), bool),
        )
        self._episode_metrics.merge(window)
        now, total = window.result(), self._episode_metrics.result()
        return {
            "prediction_ADE": now["ADEv"],
            "prediction_FDE": now["FDEv"],
            "prediction_episode_ADE": total["ADEv"],
            "prediction_episode_FDE": total["FDEv"],
        }

    def render(self) -> Any:
        """highway-env's frame with the predicted futures drawn on it (``rgb_array``)."""
        frame = self.env.render()
        viewer = getattr(self.env.unwrapped, "viewer", None)
        if self.render_mode != "rgb_array" or viewer is None or self._drawn is None:
            return frame
        import pygame

        surface = viewer.sim_surface
        for path in self._drawn:
            points = [surface.pos2pix(float(x), float(y)) for x, y in path]
            pygame.draw.lines(surface, PREDICTION_COLOUR, False, points, 2)
            for point in points[1:]:
                pygame.draw.circle(surface, PREDICTION_COLOUR, point, 3)
        return viewer.get_image()


def _lookup(frame_ids: np.ndarray, ids: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Row of each of ``ids`` in a frame's ``frame_ids`` and whether it is there."""
    order = np.argsort(frame_ids)
    position = np.searchsorted(frame_ids[order], ids).clip(0, max(frame_ids.size - 1, 0))
    row = order[position] if frame_ids.size else np.zeros(ids.size, np.int64)
    found = frame_ids[row] == ids if frame_ids.size else np.zeros(ids.size, bool)
    return row, found


def _top_speed() -> float:
    from highway_env.vehicle.kinematics import Vehicle

    return float(Vehicle.MAX_SPEED)


def _highway_env_bound(observation_type: Any) -> float:
    """1.0 where highway-env keeps every feature of ``observation_type`` in [-1, 1]; else
    a ValueError naming the features it leaves unbounded."""
    from highway_env.envs.common.observation import (
        KinematicObservation,
        OccupancyGridObservation,
    )

    features = list(getattr(observation_type, "features", []))
    if isinstance(observation_type, OccupancyGridObservation) and observation_type.clip:
        return 1.0
    if isinstance(observation_type, KinematicObservation):
        ranged = set(observation_type.features_range or DEFAULT_RANGED_FEATURES)
        clipped = ranged if observation_type.normalize and observation_type.clip else set()
        unbounded = [f for f in features if f not in clipped | UNIT_FEATURES]
        if not unbounded:
            return 1.0
        kept = (
            f"it normalises and clips {sorted(clipped)}" if clipped else "normalize or clip is off"
        )
        raise ValueError(
            f"env.observation_space: highway-env leaves the features {unbounded} of its "
            f"{type(observation_type).__name__} unbounded ({kept}); pass observation_bound=B "
            "to clip their values to +-B, or observe others (cos_h and sin_h for heading)"
        )
    raise ValueError(
        f"env.observation_space: {type(observation_type).__name__} has infinite bounds, which "
        "highway-env does not keep; pass observation_bound=B to clip its values to +-B"
    )


def _check_highway_env(env: gym.Env) -> None:
    """Raise unless ``env`` is a highway-env env whose steps are 0.5 s frames."""
    from highway_env.envs.common.abstract import AbstractEnv

    base = env.unwrapped
    if not isinstance(base, AbstractEnv):
        raise TypeError(
            f"env: expected a highway-env env (e.g. gymnasium.make('highway-fast-v0')), got "
            f"{type(base).__name__}"
        )
    policy = base.config.get("policy_frequency")
    simulation = base.config.get("simulation_frequency")
    whole = isinstance(simulation, (int, np.integer)) and not isinstance(simulation, bool)
    if policy != POLICY_FREQUENCY or not whole or simulation % policy:
        raise ValueError(
            f"env: one step must be one 0.5 s frame: expected policy_frequency "
            f"{POLICY_FREQUENCY} and a simulation_frequency multiple of it, got "
            f"{policy} and {simulation}; make it with s2t_gym.data.highway.make_highway_env"
            f"(scenario) or config={{'policy_frequency': 2, 'simulation_frequency': 10}}"
        )
