"""Scoring a predictor through the prediction env, pooled over every window (Table 1).

``evaluate`` plays every episode of the env's source (for ApolloScape: every file) and adds
each window's prediction to one ``DisplacementMetrics``, so ADE/FDE are means over all scored
(agent, frame) pairs of the run, not means of per-window scores.
"""

from __future__ import annotations

import logging
import warnings
from collections.abc import Callable, Iterator, Mapping
from collections.abc import Sequence as SequenceOf
from pathlib import Path
from typing import Any, cast

import gymnasium as gym
import numpy as np
from tqdm.auto import tqdm

from s2t_gym.data.highway import recorded_scenario
from s2t_gym.data.scenes import SceneBatch
from s2t_gym.envs.config import PredictionConfig, check_int
from s2t_gym.envs.highway import HighwaySource
from s2t_gym.envs.prediction import PredictionEnv
from s2t_gym.envs.source import EpisodeTooShort
from s2t_gym.metrics import CATEGORY_TYPES, DisplacementMetrics
from s2t_gym.predictors.base import Predictor, make_predictor
from s2t_gym.predictors.learned import warn_if_not_trained_on

logger = logging.getLogger(__name__)

ProgressCallback = Callable[[int, "int | None"], None]
"""Called after every window with (windows done, windows in the run or None if unknown)."""


def evaluate(
    predictor: Predictor | str,
    env_or_config: gym.Env | PredictionConfig | Mapping[str, Any] | None = None,
    *,
    source: str = "apolloscape",
    max_windows: int | None = None,
    progress: bool | ProgressCallback = True,
    batched: bool = False,
    batch_size: int = 256,
    episodes: SequenceOf[str] | int | None = None,
    seed: int = 0,
    metrics: DisplacementMetrics | None = None,
    **options: Any,
) -> DisplacementMetrics:
    """Score ``predictor`` on every window of an env's episodes with the official metric.

    Args:
        predictor: a ``Predictor``, or a registered name (``"cv"``) built with its defaults
            (a learned one with its shipped weights for the env's traffic).
        env_or_config: a prediction env (``gymnasium.make(...)`` or ``PredictionEnv``), or a
            config / dict of options for ``PredictionEnv(source, config)``; None: defaults.
        source: the source to build the env from when no env is given.
        max_windows: stop after this many windows (in episode order); None: all.
        progress: True for a tqdm bar on stderr, False for none, or a callback
            ``(done, total)`` called after each window.
        batched: predict a whole episode per ``predict`` call (``batch_size`` windows at a
            time) instead of stepping the env; the same windows, inputs and metric order, so
            the same numbers for any predictor whose output for a window does not depend on
            the other windows of its batch. It reads the episode from the env after
            ``reset``, so wrappers' ``step`` (e.g. a ``TimeLimit``) do not apply.
        batch_size: windows per ``predict`` call when ``batched``.
        episodes: names of the source's episodes to play, each once (default: all
            ``episodes()``, in order); or a number of episodes: a simulator's, each ``reset``
            with the seeds ``seed``, ``seed + 1``...; a file source's, drawn at random
            (by ``seed``) without repeats.
        seed: first reset seed of a simulator's episodes; the draw of a file source's.
        metrics: the accumulator that scores the run (each window through its
            ``update_scenes``), e.g. a subclass that also keeps scores per group of agents;
            default: a new ``DisplacementMetrics``.
        **options: env options (``data_dir``, ``files``, ``stride``, ``split``, ...) on top of
            ``env_or_config``; not allowed together with an env.

    Returns:
        The run's accumulator: ``.result()`` gives WSADE, ADEv, ... and counts.
    """
    if max_windows is not None:
        max_windows = check_int("evaluate", "max_windows", max_windows, 1)
    batch_size = check_int("evaluate", "batch_size", batch_size, 1)
    if metrics is not None and not isinstance(metrics, DisplacementMetrics):
        raise TypeError(
            f"evaluate: metrics must be a DisplacementMetrics, got {type(metrics).__name__}"
        )
    env: gym.Env
    if not isinstance(env_or_config, gym.Env):
        env, owned = PredictionEnv(source, config=env_or_config, **options), True
    elif options:
        raise ValueError(
            f"evaluate: options {sorted(options)} cannot change an existing env; "
            "pass a config instead of the env"
        )
    else:
        env, owned = env_or_config, False
    base = env.unwrapped
    if not isinstance(base, PredictionEnv):
        raise TypeError(f"evaluate: expected a PredictionEnv, got {type(base).__name__}")
    try:
        if isinstance(predictor, str):
            predictor = make_predictor(predictor, traffic=base.source.name)
        if not isinstance(predictor, Predictor):
            made = "; pass an instance of it" if isinstance(predictor, type) else ""
            raise TypeError(
                f"evaluate: expected a Predictor or a predictor's name, got {predictor!r}{made}"
            )
        plan, total = _playable(base, _episode_plan(base, episodes, seed), max_windows)
        if isinstance(base.source, HighwaySource):
            warn_if_not_trained_on(predictor, base.source.config.scenario)
        # Files recorded from highway-env traffic (``s2t-gym record``), named for their scenario.
        recorded = {s for s in map(recorded_scenario, _played_files(plan)) if s is not None}
        for scenario in sorted(recorded):
            warn_if_not_trained_on(predictor, scenario)
        _warn_if_learned(predictor, plan)
        metrics = DisplacementMetrics() if metrics is None else metrics
        bar = tqdm(
            total=total,
            unit="window",
            desc=f"evaluate {predictor.name or type(predictor).__name__}",
            disable=progress is not True,
        )
        with bar:
            done = 0
            for reset_kwargs in plan:
                remaining = None if max_windows is None else max_windows - done
                if batched:
                    windows = _play_batched(
                        env, predictor, metrics, reset_kwargs, remaining, batch_size
                    )
                else:
                    windows = _play_steps(env, predictor, metrics, reset_kwargs, remaining)
                for _ in windows:
                    done += 1
                    bar.update(1)
                    if callable(progress):
                        progress(done, total)
                if max_windows is not None and done >= max_windows:
                    break
    finally:
        if owned:
            env.close()
    # Only categories the source can produce: highway traffic never holds a pedestrian.
    possible = set(base.source.categories)
    missing = [
        name
        for name, count in metrics.ade_count.items()
        if count == 0 and possible.intersection(CATEGORY_TYPES[name])
    ]
    if missing:
        logger.warning(
            "no scored pairs of categories %s in %d windows of source %r: their ADE/FDE, WSADE "
            "and WSFDE are NaN",
            ", ".join(missing),
            metrics.windows,
            base.source.name,
        )
    logger.info("evaluated %d windows: %s", metrics.windows, metrics.result())
    return metrics


def _played_files(plan: list[dict[str, Any]]) -> list[str]:
    """The named episodes (files) among the ``reset`` arguments of a plan."""
    return [kwargs["options"]["episode"] for kwargs in plan if "options" in kwargs]


def _warn_if_learned(predictor: Predictor, plan: list[dict[str, Any]]) -> None:
    """Warn where the weights were trained on sequences of the run: its scores are not
    held-out ones."""
    learned = {Path(name).stem for name in getattr(predictor, "train_files", None) or ()}
    named = _played_files(plan)
    seen = sorted(name for name in named if Path(name).stem in learned)
    if seen:
        warnings.warn(
            f"the {predictor.name or type(predictor).__name__} weights were trained on "
            f"{len(seen)} of the {len(named)} sequences scored (e.g. {seen[0]}), so the scores "
            "are not held-out ones; pass weights that never saw them (`heldout` for the "
            "validation split) or score other files (for recordings: other seeds)",
            stacklevel=3,
        )


def _episode_plan(
    base: PredictionEnv, episodes: SequenceOf[str] | int | None, seed: int
) -> list[dict[str, Any]]:
    """The ``reset`` keyword arguments of each episode to play."""
    named = base.source.episodes()
    if isinstance(episodes, int):
        check_int("evaluate", "episodes", episodes, 1)  # a bool is refused here
        if not named:
            return [{"seed": seed + i} for i in range(episodes)]
        if episodes > len(named):
            raise ValueError(
                f"evaluate: episodes={episodes}, but source {base.source.name!r} has "
                f"{len(named)} episodes; each is played once at most"
            )
        # Files drawn without repeats: one scored twice would count its windows twice.
        drawn = np.random.default_rng(seed).permutation(len(named))[:episodes]
        episodes = [named[i] for i in drawn]
    if episodes is None:
        if not named:
            raise ValueError(
                f"evaluate: source {base.source.name!r} has no named episodes; "
                "pass episodes=<number of episodes to generate> (`--episodes N`)"
            )
        episodes = named
    if isinstance(episodes, str):
        raise TypeError(f"evaluate: episodes must be a list of names, got {episodes!r}")
    episodes = list(episodes)
    if not episodes:
        raise ValueError("evaluate: episodes is empty; pass None to play every episode")
    repeated = sorted({name for name in episodes if episodes.count(name) > 1})
    if repeated:
        raise ValueError(f"evaluate: episodes {repeated} are named more than once")
    return [{"options": {"episode": name}} for name in episodes]


def _playable(
    base: PredictionEnv, plan: list[dict[str, Any]], max_windows: int | None
) -> tuple[list[dict[str, Any]], int | None]:
    """The plan without named episodes too short for a window, and the windows it will
    score where the source names its episodes (each is loaded once here)."""
    if any("seed" in kwargs for kwargs in plan):
        return plan, max_windows
    rng = np.random.default_rng(0)  # unused by named episodes
    playable, total, short = [], 0, []
    # id of an episode's windows -> the name that loaded them, and the windows, kept alive
    # so that no later episode's windows can take over their id.
    loaded: dict[int, tuple[str, SceneBatch]] = {}
    for kwargs in plan:
        name = kwargs["options"]["episode"]
        try:
            windows = base.source.sample_episode(rng, name)
        except EpisodeTooShort as error:
            short.append((name, error))
            continue
        # A file named twice (by its name and its stem, say) comes back as the same windows.
        if id(windows) in loaded:
            raise ValueError(
                f"evaluate: episodes {loaded[id(windows)][0]!r} and {name!r} are the same one"
            )
        loaded[id(windows)] = name, windows
        total += windows.batch_size
        playable.append(kwargs)
    if not playable:
        raise EpisodeTooShort(
            f"evaluate: each of the {len(plan)} episodes is shorter than one window, e.g. "
            f"{short[0][1]}"
        )
    if short:
        logger.warning(
            "skipped %d of %d episodes, each shorter than one window: %s",
            len(short),
            len(plan),
            ", ".join(name for name, _ in short),
        )
    return playable, total if max_windows is None else min(total, max_windows)


def _play_steps(
    env: gym.Env,
    predictor: Predictor,
    metrics: DisplacementMetrics,
    reset_kwargs: dict[str, Any],
    limit: int | None,
) -> Iterator[None]:
    """Step one episode (at most ``limit`` windows) through the env, scoring each window."""
    observation, _ = env.reset(**reset_kwargs)
    base = cast(PredictionEnv, env.unwrapped)  # evaluate checked it
    done = 0
    while limit is None or done < limit:
        scene = base.current_scene
        prediction = _predict(predictor, observation, f"{_label(reset_kwargs)}, window {done}")
        metrics.update_scenes(prediction[None], scene)
        observation, _, terminated, truncated, _ = env.step(prediction)
        done += 1
        yield
        if terminated or truncated:
            return


def _play_batched(
    env: gym.Env,
    predictor: Predictor,
    metrics: DisplacementMetrics,
    reset_kwargs: dict[str, Any],
    limit: int | None,
    batch_size: int,
) -> Iterator[None]:
    """Predict one episode (at most ``limit`` windows) ``batch_size`` windows at a time."""
    env.reset(**reset_kwargs)
    windows = cast(PredictionEnv, env.unwrapped).episode  # evaluate checked the env
    if windows is None:
        raise RuntimeError("evaluate: the env's reset() did not reset its PredictionEnv")
    count = windows.batch_size if limit is None else min(windows.batch_size, limit)
    for start in range(0, count, batch_size):
        chunk = windows[np.arange(start, min(start + batch_size, count))]
        where = f"{_label(reset_kwargs)}, windows {start} to {start + chunk.batch_size - 1}"
        prediction = _predict(predictor, chunk.observation(), where)
        for i in range(chunk.batch_size):
            # One update per window, as the env path does, so that the float sums match.
            metrics.update_scenes(prediction[i : i + 1], chunk[i])
            yield


def _label(reset_kwargs: dict[str, Any]) -> str:
    if "options" in reset_kwargs:
        return f"episode {reset_kwargs['options']['episode']!r}"
    return f"the episode of seed {reset_kwargs['seed']}"


def _predict(predictor: Predictor, observation: Mapping[str, np.ndarray], where: str) -> np.ndarray:
    """``predictor.predict``, its errors (a bad forecast, say) prefixed with ``where``."""
    try:
        return predictor.predict(observation)
    except ValueError as error:
        raise ValueError(f"{where}: {error}") from error
