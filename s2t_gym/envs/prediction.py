"""The prediction env: one class for every scene source."""

from __future__ import annotations

import math
from collections.abc import Mapping
from typing import Any, cast

import gymnasium as gym
import numpy as np
from gymnasium import spaces
from gymnasium.error import ResetNeeded

from s2t_gym.data.scenes import (
    FEATURES,
    FUTURE_STEPS,
    HISTORY_STEPS,
    NUM_CATEGORY_VALUES,
    NUM_FEATURES,
    SceneBatch,
)
from s2t_gym.envs.config import PredictionConfig, unknown_option_message
from s2t_gym.envs.registration import source_config_class
from s2t_gym.envs.source import SceneSource
from s2t_gym.metrics import METRIC_CATEGORIES, DisplacementMetrics

SIZE_LIMIT = 100.0
"""Bound (m) on an agent's observed length and width."""
HEADING_LIMIT = 2 * math.pi
"""Bound (rad) on |heading|; sources give headings in about [-pi, pi]."""
RESET_OPTIONS = ("episode",)


class PredictionEnv(gym.Env[dict[str, np.ndarray], np.ndarray]):
    """Trajectory prediction as an episodic env: observe 3 s of traffic, predict the next 3 s.

    ## Description

    Each step shows one *window* of a scene: every agent's last 6 frames (2 Hz). The action
    predicts each agent's x, y at the next 6 frames; the reward scores it against the ground
    truth with the official ApolloScape metric. An episode walks a source's episode (for
    ApolloScape: one sequence file, or the official test file's blocks) window by window.
    Positions are centred on the window's agents (``global = local + info["offset"]``).

    ## Observation Space

    A ``Dict`` of fixed-size arrays; ``N`` is ``max_agents``. Agents fill slots ``0..n-1``,
    the rest is zero padding. ``L`` is ``position_limit``.

    | key          | shape     | dtype   | units, frame              | range                     |
    |--------------|-----------|---------|---------------------------|---------------------------|
    | history      | (N, 6, 6) | float32 | x, y (m, centred),        | x, y in [-L, L];          |
    |              |           |         | length, width (m),        | length, width [0, 100];   |
    |              |           |         | heading (rad, see below), | heading [-2 pi, 2 pi];    |
    |              |           |         | category                  | category [0, 5]           |
    | history_mask | (N, 6)    | int8    | 1 = observed at the frame | MultiBinary               |
    | category     | (N,)      | int64   | category at last observed | MultiDiscrete: 0 padding, |
    |              |           |         | frame                     | 1 small / 2 big vehicle,  |
    |              |           |         |                           | 3 pedestrian, 4 cyclist,  |
    |              |           |         |                           | 5 others                  |

    History frames are oldest first; unobserved frames are zeros. Headings are the source's:
    ApolloScape's are turned from the positions' frame by an angle shared within a scene
    (see ``s2t_gym.data.scenes``).

    ## Action Space

    ``Box(-L, L, (N, 6, 2), float32)``: predicted x, y (m) of every slot at the 6 future
    frames, in the observation's centred frame (``Predictor.predict(obs)`` gives exactly
    this). Agents considered are those observed at the last history frame; other slots are
    ignored. A wrong shape or a NaN/inf anywhere is a ``ValueError``; values outside the Box
    are scored as given, not clipped.

    ## Rewards

    ``-(window's weighted displacement error)``: the WSADE of the window (0.20 vehicles, 0.58
    pedestrians, 0.22 cyclists) with its weights renormalised over the categories the window
    has (``DisplacementMetrics.weighted_error``), in metres. 0 for a window with nothing to
    score (e.g. the test split, which has no ground truth).

    ## Starting State

    ``reset(seed=...)`` picks an episode with the env's generator (or takes
    ``options={"episode": name}``, a name of ``env.unwrapped.source.episodes()``) and shows
    its first window. ``info`` then names that window: ``source`` (the source's name),
    ``sequence`` (the window's sequence, e.g. its file), ``window``, ``num_windows``,
    ``frame_id`` (12: history then future frames), ``agent_id`` (N, -1 for padding) and
    ``offset`` (2, float64). ``env.unwrapped.current_scene`` is the current window as a
    one-window ``SceneBatch`` (with ground truth), ``None`` once the episode is over.

    ## Episode End

    Terminated after the episode's last window has been predicted; the observation returned
    then is all padding. Never truncated by the env itself (``truncated`` is always False,
    episodes are as long as their source's): cap them with ``max_episode_steps`` or
    ``gymnasium.wrappers.TimeLimit``. The ``info`` of a step names the window just scored
    (keys as at reset) and adds its scores: ``ADEv ADEp ADEb FDEv FDEp FDEb`` (m; ``None``
    where the window has no scored pair of that category), ``count_ADE*``, ``count_FDE*``
    (scored pairs) and ``weighted_error`` (= -reward).

    ## Arguments

    ``gymnasium.make("s2t_gym/ApolloScape-v0", **options)`` or ``PredictionEnv(source,
    config, render_mode, **options)``:

    * ``source``: a ``SceneSource``, or the name of a registered source config
      (``"apolloscape"``) or ``"package.module:ConfigClass"``.
    * ``config``: a config instance or dict; keyword options override it. An unknown name is
      an error suggesting the nearest valid one.
    * every source: ``max_agents=128`` (slots; a window with more agents is an error, never
      truncated), ``position_limit=1000.0`` (m, the ``L`` above; 2000.0 for highway traffic).
    * ApolloScape: ``data_dir=None`` (default ``$S2T_APOLLOSCAPE_DIR``), ``files=None``
      (names, stems or paths; default the split's), ``stride=1`` (frames between window
      starts), ``split="all"`` (the 53 training files) | ``"train"`` (the 45 outside
      ``"validation"``) | ``"validation"`` (the 8 held-out files) | ``"test"`` (the official
      test file, no ground truth).
    * ``render_mode``: ``None`` or ``"rgb_array"`` (history, prediction and ground truth of
      the window last scored, or of the current one right after reset).

    ## Version History

    * v0: initial version. Since 2026-12-19 ApolloScape's ``split="train"`` holds the 45 files
      outside ``"validation"`` (before: all 53, now ``split="all"``, the default).

    ## Example

    >>> import gymnasium as gym
    >>> import s2t_gym
    >>> env = gym.make("s2t_gym/ApolloScape-v0", files=["result_9048_1_frame.txt"], stride=6)
    >>> obs, info = env.reset(seed=0)
    >>> obs["history"].shape, obs["history_mask"].dtype, info["num_windows"]
    ((128, 6, 6), dtype('int8'), 5)
    >>> cv = s2t_gym.make_predictor("cv")
    >>> obs, reward, terminated, truncated, info = env.step(cv.predict(obs))
    >>> round(reward, 3), round(info["ADEv"], 3), info["count_ADEv"], terminated
    (-1.845, 4.925, 33, False)
    >>> while not terminated:
    ...     obs, reward, terminated, truncated, info = env.step(cv.predict(obs))
    >>> info["window"], truncated, env.unwrapped.current_scene is None
    (4, False, True)
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": 2}

    def __init__(
        self,
        source: SceneSource | str = "apolloscape",
        config: PredictionConfig | Mapping[str, Any] | None = None,
        render_mode: str | None = None,
        **options: Any,
    ) -> None:
        if isinstance(source, str):
            self.config: PredictionConfig = source_config_class(source).from_options(
                config, **options
            )
            self.source: SceneSource = self.config.make_source()
        elif isinstance(source, SceneSource):
            config_class = type(config) if isinstance(config, PredictionConfig) else None
            self.config = (config_class or PredictionConfig).from_options(config, **options)
            self.source = source
        else:
            raise TypeError(
                f"source: expected a SceneSource or a registered source name, got {source!r}"
            )
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError(
                f"render_mode: expected None or one of {self.metadata['render_modes']}, "
                f"got {render_mode!r}"
            )
        self.render_mode = render_mode
        n, limit = self.config.max_agents, self.config.position_limit
        low = np.array([-limit, -limit, 0, 0, -HEADING_LIMIT, 0], np.float32)
        high = np.array(
            [limit, limit, SIZE_LIMIT, SIZE_LIMIT, HEADING_LIMIT, NUM_CATEGORY_VALUES - 1]
        )
        observation_space = spaces.Dict(
            {
                "history": spaces.Box(
                    np.broadcast_to(low, (n, HISTORY_STEPS, NUM_FEATURES)),
                    np.broadcast_to(high.astype(np.float32), (n, HISTORY_STEPS, NUM_FEATURES)),
                    dtype=np.float32,
                ),
                "history_mask": spaces.MultiBinary((n, HISTORY_STEPS)),
                "category": spaces.MultiDiscrete(np.full(n, NUM_CATEGORY_VALUES, np.int64)),
            }
        )
        # gymnasium types a Dict space's samples as dict[str, Space]; they are arrays.
        self.observation_space = cast(spaces.Space[dict[str, np.ndarray]], observation_space)
        self.action_space = spaces.Box(-limit, limit, (n, FUTURE_STEPS, 2), np.float32)
        self._episode: SceneBatch | None = None
        self._index = 0
        self._scored: tuple[SceneBatch, np.ndarray] | None = None

    @property
    def current_scene(self) -> SceneBatch | None:
        """The window of the current observation (one scene, with ground truth)."""
        if self._episode is None or self._index >= self._episode.batch_size:
            return None
        return self._episode[self._index]

    @property
    def episode(self) -> SceneBatch | None:
        """Every window of the current episode, padded to ``max_agents`` slots."""
        return self._episode

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
        super().reset(seed=seed)
        options = dict(options or {})
        for key in options:
            if key not in RESET_OPTIONS:
                raise ValueError(unknown_option_message("reset(options=...)", key, RESET_OPTIONS))
        # A reset that fails (e.g. a crowded window) leaves no half-replaced episode behind.
        self._episode, self._index, self._scored = None, 0, None
        windows = self.source.sample_episode(self.np_random, options.get("episode"))
        self._episode = self._prepare(windows)
        return self._observation(0), self._window_info(0)

    def step(
        self, action: np.ndarray
    ) -> tuple[dict[str, np.ndarray], float, bool, bool, dict[str, Any]]:
        episode, scene = self._episode, self.current_scene
        if episode is None or scene is None:
            raise ResetNeeded("call reset() before step(): no episode is running")
        prediction = self._check_action(action)
        metrics = DisplacementMetrics()
        metrics.update_scenes(prediction[None], scene)
        error = metrics.weighted_error()
        info = self._window_info(self._index) | _score_info(metrics) | {"weighted_error": error}
        self._scored = (scene, prediction)
        self._index += 1
        terminated = self._index == episode.batch_size
        observation = self._observation(None if terminated else self._index)
        # Not -error: a window with nothing to score rewards 0.0, not -0.0.
        return observation, 0.0 - error, terminated, False, info

    def render(self) -> np.ndarray | None:
        """RGB frame (H, W, 3) uint8 of the window last scored, or the current one."""
        if self.render_mode is None:
            gym.logger.warn(
                "render() called without a render_mode; make the env with render_mode='rgb_array'"
            )
            return None
        from s2t_gym.render import render_scene

        if self._scored is not None:
            scene, prediction = self._scored
        elif self.current_scene is not None:
            scene, prediction = self.current_scene, None
        else:
            raise ResetNeeded("call reset() before render(): there is no scene to draw")
        return render_scene(scene, prediction, title=self.source.name)

    def close(self) -> None:
        """Release the source's resources (e.g. a simulator), if it has a ``close()``."""
        close = getattr(self.source, "close", None)
        if callable(close):
            close()
        super().close()

    def _prepare(self, windows: SceneBatch) -> SceneBatch:
        """Pad an episode to ``max_agents`` slots and check it fits the observation space."""
        name = windows.source[0] if windows.batch_size else self.source.name
        if windows.batch_size == 0:
            raise ValueError(f"{name}: the source gave an episode with no windows")
        counts = windows.agent_mask.sum(axis=1)
        crowded = int(np.argmax(counts))
        if counts[crowded] > self.config.max_agents:
            raise ValueError(
                f"{windows.source[crowded]}: window {crowded} (frames "
                f"{windows.frame_id[crowded, 0]}..{windows.frame_id[crowded, -1]}) has "
                f"{counts[crowded]} agents, more than max_agents={self.config.max_agents}; "
                f"make the env with max_agents={counts[crowded]} or more (s2t-gym: --max-agents)"
            )
        windows = windows.pad_agents(self.config.max_agents)
        space = cast(spaces.Box, cast(spaces.Dict, self.observation_space)["history"])
        outside = (windows.history < space.low) | (windows.history > space.high)
        if outside.any():
            b, agent, t, feature = np.argwhere(outside)[0]
            value = windows.history[b, agent, t, feature]
            raise ValueError(
                f"{windows.source[b]}: window {b}, agent {windows.agent_id[b, agent]}, history "
                f"frame {t}: feature {FEATURES[feature]} = {value} is outside the observation "
                f"bounds [{space.low[agent, t, feature]}, {space.high[agent, t, feature]}]"
                + (" (raise position_limit; s2t-gym: --position-limit)" if feature < 2 else "")
            )
        return windows

    def _observation(self, index: int | None) -> dict[str, np.ndarray]:
        """Fresh arrays of window ``index``, or an all-padding observation for ``None``."""
        if index is None:
            n = self.config.max_agents
            return {
                "history": np.zeros((n, HISTORY_STEPS, NUM_FEATURES), np.float32),
                "history_mask": np.zeros((n, HISTORY_STEPS), np.int8),
                "category": np.zeros(n, np.int64),
            }
        episode = self._episode
        assert episode is not None, "called after reset() has set the episode"
        return {
            "history": episode.history[index].copy(),
            "history_mask": episode.history_mask[index].astype(np.int8),
            "category": episode.category[index].copy(),
        }

    def _window_info(self, index: int) -> dict[str, Any]:
        episode = self._episode
        assert episode is not None, "called after reset() has set the episode"
        return {
            "source": self.source.name,
            "sequence": str(episode.source[index]),
            "window": index,
            "num_windows": episode.batch_size,
            "frame_id": episode.frame_id[index].copy(),
            "agent_id": episode.agent_id[index].copy(),
            "offset": episode.offset[index].copy(),
        }

    def _check_action(self, action: np.ndarray) -> np.ndarray:
        shape = self.action_space.shape
        expected = f"a float array of shape {shape} (max_agents, future frames, x y)"
        try:
            raw = np.asarray(action)
        except (TypeError, ValueError, RuntimeError) as error:
            raise ValueError(f"action: expected {expected}, got {type(action).__name__}") from error
        if raw.dtype.kind not in "iuf":
            raise ValueError(f"action: expected {expected}, got dtype {raw.dtype}")
        if raw.shape != shape:
            raise ValueError(f"action: expected {expected}, got shape {raw.shape}")
        representable = np.isfinite(raw) & (np.abs(raw) <= np.finfo(np.float32).max)
        if not representable.all():
            index = tuple(int(i) for i in np.argwhere(~representable)[0])
            raise ValueError(
                f"action: the {shape} prediction has the value {raw[index]} at index {index}, "
                "not a finite float32"
            )
        return raw.astype(np.float32)


def _score_info(metrics: DisplacementMetrics) -> dict[str, Any]:
    """A window's ADE/FDE per category (None where it has none) and pair counts."""
    info: dict[str, Any] = {}
    for kind, sums, counts in (
        ("ADE", metrics.ade_sum, metrics.ade_count),
        ("FDE", metrics.fde_sum, metrics.fde_count),
    ):
        for name in METRIC_CATEGORIES:
            info[f"{kind}{name}"] = sums[name] / counts[name] if counts[name] else None
            info[f"count_{kind}{name}"] = counts[name]
    return info
