"""Names of scene sources and the Gymnasium ids of their envs.

``import s2t_gym`` registers every id here. A new source registers its config class under a
name (``register_source``) and gets an id whose ``kwargs`` name that source; see ENV_IDS.
"""

from __future__ import annotations

import difflib

import gymnasium as gym

from s2t_gym.envs.apolloscape import ApolloScapeConfig
from s2t_gym.envs.config import PredictionConfig
from s2t_gym.plugins import import_named

ENTRY_POINT = "s2t_gym.envs.prediction:PredictionEnv"

_SOURCES: dict[str, type[PredictionConfig] | str] = {
    "apolloscape": ApolloScapeConfig,
    "highway": "s2t_gym.envs.highway:HighwayConfig",
}
"""Source name -> its config class, or ``package.module:ConfigClass`` imported on first use."""

ENV_IDS: dict[str, str] = {
    "s2t_gym/ApolloScape-v0": "apolloscape",
    "s2t_gym/HighwayPrediction-v0": "highway",
}
"""Env id -> the source (a name of ``_SOURCES`` or ``package.module:ConfigClass``) it plays."""


def register_source(
    name: str, config_class: type[PredictionConfig] | str
) -> type[PredictionConfig] | str:
    """Make ``PredictionEnv(source=name)`` build ``config_class`` and its ``make_source()``.

    ``config_class`` may be a ``package.module:ConfigClass`` string, imported on first use (so
    that registering a source does not import its simulator).
    """
    if isinstance(config_class, str):
        if ":" not in config_class:
            raise ValueError(
                f"register_source: expected 'package.module:ConfigClass', got {config_class!r}"
            )
    elif not (isinstance(config_class, type) and issubclass(config_class, PredictionConfig)):
        raise TypeError(
            f"register_source: expected a PredictionConfig subclass, got {config_class!r}"
        )
    _SOURCES[name] = config_class
    return config_class


def registered_sources() -> list[str]:
    """Names of the registered sources, sorted."""
    return sorted(_SOURCES)


def source_config_class(name: str) -> type[PredictionConfig]:
    """The config class of a registered source, or of ``package.module:ConfigClass``."""
    target = _SOURCES.get(name, name)
    if isinstance(target, type):
        return target
    if ":" not in target:
        close = difflib.get_close_matches(name, _SOURCES, n=1)
        hint = f" Did you mean {close[0]!r}?" if close else ""
        raise ValueError(
            f"unknown scene source {name!r}; registered: {', '.join(registered_sources())}, "
            f"or give 'package.module:ConfigClass'.{hint}"
        )
    try:
        found = import_named(target)
    except (ImportError, AttributeError) as error:
        raise ValueError(
            f"cannot import the config of source {name!r} ({target}): {error}"
        ) from error
    if not (isinstance(found, type) and issubclass(found, PredictionConfig)):
        raise TypeError(f"source {name!r}: {target} is not a PredictionConfig subclass")
    _SOURCES[name] = found
    return found


def register_envs() -> None:
    """Register every id of ``ENV_IDS`` with Gymnasium (once per process)."""
    for env_id, source in ENV_IDS.items():
        if env_id not in gym.registry:
            gym.register(env_id, entry_point=ENTRY_POINT, kwargs={"source": source})
