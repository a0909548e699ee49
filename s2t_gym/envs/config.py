"""Env configuration: typed frozen dataclasses, one per source, with their defaults here.

``PredictionConfig`` holds what every prediction env has (agent slots, coordinate bound); a
source's config subclasses it, adds its own fields and ``make_source()``. A variant replaces
fields of its parent's defaults by subclassing. Options arrive as a config instance, a dict,
keyword arguments, or all three (later ones win); an unknown name is an error that suggests
the nearest valid one.
"""

from __future__ import annotations

import difflib
import math
import numbers
from collections.abc import Mapping
from dataclasses import dataclass, fields
from typing import Any, TypeVar

import numpy as np

from s2t_gym.envs.source import SceneSource

ConfigT = TypeVar("ConfigT", bound="PredictionConfig")


def check_int(owner: str, name: str, value: object, minimum: int) -> int:
    """``value`` as an int; raise unless it is an integer (numpy's too, not a bool) of at
    least ``minimum``."""
    if isinstance(value, (bool, np.bool_)) or not isinstance(value, numbers.Integral):
        raise TypeError(f"{owner}.{name}: expected an int, got {value!r}")
    if value < minimum:
        raise ValueError(f"{owner}.{name}: expected an int >= {minimum}, got {value}")
    return int(value)


@dataclass(frozen=True)
class PredictionConfig:
    """Options shared by every prediction env."""

    max_agents: int = 128
    """Agent slots of the observation and action; a window with more agents is an error."""
    position_limit: float = 1000.0
    """Bound (m) on |x| and |y| of observed and predicted positions in the centred frame."""

    def __post_init__(self) -> None:
        owner = type(self).__name__
        object.__setattr__(self, "max_agents", check_int(owner, "max_agents", self.max_agents, 1))
        limit = self.position_limit
        if isinstance(limit, (bool, np.bool_)) or not isinstance(limit, numbers.Real):
            raise TypeError(f"{owner}.position_limit: expected a number, got {limit!r}")
        if not (math.isfinite(limit) and limit > 0):
            raise ValueError(f"{owner}.position_limit: expected a finite number > 0, got {limit}")
        object.__setattr__(self, "position_limit", float(limit))

    def make_source(self) -> SceneSource:
        """The scene source this config describes (implemented by each source's config)."""
        raise TypeError(
            f"{type(self).__name__} describes no scene source; use a source's config "
            "(e.g. ApolloScapeConfig) or pass a SceneSource to PredictionEnv"
        )

    @classmethod
    def field_names(cls) -> tuple[str, ...]:
        return tuple(f.name for f in fields(cls))

    @classmethod
    def from_options(
        cls: type[ConfigT],
        config: PredictionConfig | Mapping[str, Any] | None = None,
        **overrides: Any,
    ) -> ConfigT:
        """Build a config from an instance or dict, then keyword overrides on top.

        Raises:
            ValueError: an option name is not a field; the message suggests the nearest one.
        """
        if config is None:
            values: dict[str, Any] = {}
        elif isinstance(config, PredictionConfig):
            values = {name: getattr(config, name) for name in config.field_names()}
        elif isinstance(config, Mapping):
            values = dict(config)
        else:
            raise TypeError(
                f"{cls.__name__}: expected a {cls.__name__}, a dict or None as config, "
                f"got {type(config).__name__}"
            )
        values.update(overrides)
        valid = cls.field_names()
        for key in values:
            if key not in valid:
                raise ValueError(unknown_option_message(cls.__name__, key, valid))
        return cls(**values)


def unknown_option_message(owner: str, key: object, valid: tuple[str, ...]) -> str:
    """``unknown option 'strid' ... did you mean 'stride'?`` with the valid names."""
    close = difflib.get_close_matches(str(key), valid, n=1, cutoff=0.5)
    hint = f"; did you mean {close[0]!r}?" if close else "."
    return f"{owner}: unknown option {key!r}{hint} Valid options: {', '.join(valid)}."
