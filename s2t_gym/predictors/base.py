"""The predictor interface and the registry that names predictors.

A predictor maps an observation dict (the env's, or ``SceneBatch.observation()``) to the
future x, y of every agent slot, in the observation's (centred) coordinates::

    history       (B, N, 6, 6) float32  x, y, length, width, heading, category
    history_mask  (B, N, 6)    0/1      the agent was observed at that frame
    category      (B, N)       int      category at the last observed frame, 0 for padding
    ->            (B, N, 6, 2) float32  predicted x, y at the 6 future frames

The batch axis is optional: an unbatched observation gives an unbatched prediction.
"""

from __future__ import annotations

import difflib
import inspect
from abc import ABC, abstractmethod
from collections.abc import Mapping
from typing import ClassVar

import numpy as np

from s2t_gym.data.scenes import (
    CATEGORY,
    FUTURE_STEPS,
    HISTORY_STEPS,
    NUM_CATEGORY_VALUES,
    NUM_FEATURES,
)
from s2t_gym.plugins import import_named

OBSERVATION_KEYS = ("history", "history_mask", "category")


def _check_values(name: str, values: np.ndarray, largest: int, batched: bool) -> None:
    """Raise unless every entry of ``values`` (the observation's ``name``) is an integer from
    0 to ``largest``, naming the first that is not and its index."""
    if values.dtype == bool:
        return
    bad = ~np.isin(values, np.arange(largest + 1))
    if bad.any():
        index = tuple(int(i) for i in np.argwhere(bad)[0])
        raise ValueError(
            f"{name}: the value {values[index].item()} at index "
            f"{index if batched else index[1:]} is not an integer from 0 to {largest}"
        )


class Predictor(ABC):
    """Base class of every predictor; subclasses implement ``predict_batch``."""

    name: ClassVar[str] = ""

    def predict(self, observation: Mapping[str, np.ndarray]) -> np.ndarray:
        """Predict the future of every agent slot of a (batched or single) observation.

        The forecast of an agent present at the last history frame (one that is scored or
        submitted) must be finite, else this is a ValueError naming its index; the other
        slots' non-finite values read 0.
        """
        missing = [key for key in OBSERVATION_KEYS if key not in observation]
        if missing:
            raise KeyError(f"observation lacks {missing}; expected keys {OBSERVATION_KEYS}")
        history = np.asarray(observation["history"], np.float32)
        batched = history.ndim == 4
        if not batched:
            history = history[None]
        if history.ndim != 4 or history.shape[2:] != (HISTORY_STEPS, NUM_FEATURES):
            raise ValueError(
                f"observation['history']: expected shape ([B,] N, {HISTORY_STEPS}, "
                f"{NUM_FEATURES}), got {np.shape(observation['history'])}"
            )
        b, n = history.shape[:2]
        history_mask = np.asarray(observation["history_mask"])
        category = np.asarray(observation["category"])
        lead = (b, n) if batched else (n,)
        if history_mask.shape != (*lead, HISTORY_STEPS) or category.shape != lead:
            raise ValueError(
                f"observation['history_mask'] and ['category']: expected shapes "
                f"{(*lead, HISTORY_STEPS)} and {lead} to match 'history', got "
                f"{history_mask.shape} and {category.shape}"
            )
        history_mask, category = history_mask.reshape(b, n, HISTORY_STEPS), category.reshape(b, n)
        _check_values("observation['history_mask']", history_mask, 1, batched)
        _check_values("observation['category']", category, NUM_CATEGORY_VALUES - 1, batched)
        history_mask, category = history_mask.astype(bool), category.astype(np.int64)
        bad = ~np.isfinite(history) & history_mask[..., None]
        if bad.any():
            index = tuple(int(i) for i in np.argwhere(bad)[0])
            raise ValueError(
                f"observation['history']: the value {history[index]} at observed index "
                f"{index if batched else index[1:]} is not finite"
            )
        if n == 0:  # no agent slot: nothing to predict
            empty = np.zeros((b, 0, FUTURE_STEPS, 2), np.float32)
            return empty if batched else empty[0]
        observed_category = np.where(history_mask, history[..., CATEGORY], 0)
        label = "observation['history'] (its category feature, at an observed frame)"
        _check_values(label, observed_category, NUM_CATEGORY_VALUES - 1, batched)
        # Unobserved entries may hold anything (NaN included): models see zeros there.
        history = np.where(history_mask[..., None], history, np.float32(0))
        prediction = self.predict_batch(history, history_mask, category)
        with np.errstate(over="ignore"):  # beyond float32's range reads inf, refused below
            prediction = np.asarray(prediction, np.float32)
        if prediction.shape != (b, n, FUTURE_STEPS, 2):
            raise ValueError(
                f"{type(self).__name__}.predict_batch returned shape {prediction.shape}, "
                f"expected {(b, n, FUTURE_STEPS, 2)}"
            )
        finite = np.isfinite(prediction)
        present = history_mask[:, :, -1]  # the agents that are scored and submitted
        bad = ~finite & present[..., None, None]
        if bad.any():
            index = tuple(int(i) for i in np.argwhere(bad)[0])
            raise ValueError(
                f"{type(self).__name__}.predict_batch returned {prediction[index]} at index "
                f"{index if batched else index[1:]} "
                f"({'scene, ' if batched else ''}agent, step, x|y), an agent present at the "
                "last history frame: its forecast must be finite"
            )
        # The other slots are never scored: their non-finite values read 0, as in any action.
        prediction = np.where(finite, prediction, np.float32(0))
        return prediction if batched else prediction[0]

    @abstractmethod
    def predict_batch(
        self, history: np.ndarray, history_mask: np.ndarray, category: np.ndarray
    ) -> np.ndarray:
        """(B, N, 6, 6) float32, (B, N, 6) bool, (B, N) int64 -> (B, N, 6, 2) float32."""

    @classmethod
    def default_checkpoint(cls, traffic: str) -> str | None:
        """The checkpoint ``make_predictor`` loads for ``traffic`` when none is named."""
        return None

    @classmethod
    def load(cls, checkpoint: str | None = None) -> Predictor:
        """The predictor from a checkpoint, or its default (shipped weights, if learned)."""
        if checkpoint is not None:
            raise ValueError(
                f"predictor {cls.name or cls.__name__!r} takes no checkpoint, got {checkpoint!r}"
            )
        return cls()


_REGISTRY: dict[str, type[Predictor]] = {}


def register_predictor(name: str, predictor_class: type[Predictor]) -> type[Predictor]:
    """Make ``predictor_class`` available as ``name`` to ``make_predictor`` in this process
    (the command line, a process of its own, takes ``package.module:Class``)."""
    if not (isinstance(predictor_class, type) and issubclass(predictor_class, Predictor)):
        raise TypeError(f"register_predictor: expected a Predictor subclass, got {predictor_class}")
    if inspect.isabstract(predictor_class):
        missing = ", ".join(sorted(predictor_class.__abstractmethods__))
        raise TypeError(f"register_predictor: {predictor_class.__name__} does not define {missing}")
    shipped = _REGISTRY.get(name)
    if shipped is not None and shipped is not predictor_class and _is_shipped(shipped):
        raise ValueError(
            f"register_predictor: {name!r} is s2t_gym's {shipped.__name__}; register "
            f"{predictor_class.__name__} under a name of its own"
        )
    _REGISTRY[name] = predictor_class
    return predictor_class


def _is_shipped(cls: type) -> bool:
    return cls.__module__.split(".")[0] == __name__.split(".")[0]


def registered_predictors() -> list[str]:
    """Names of all registered predictors, sorted."""
    return sorted(_REGISTRY)


def predictor_class(name: str) -> type[Predictor]:
    """The class registered as ``name``; ``package.module:Class`` imports a user's class."""
    if name in _REGISTRY:
        return _REGISTRY[name]
    if ":" in name:
        try:
            found = import_named(name)
        except (ImportError, AttributeError) as error:
            raise ValueError(f"cannot import predictor {name!r}: {error}") from error
        if not (isinstance(found, type) and issubclass(found, Predictor)):
            raise ValueError(f"predictor {name!r} is {found!r}, not a Predictor subclass")
        return register_predictor(name, found)
    close = difflib.get_close_matches(name, _REGISTRY, n=1)
    hint = f" Did you mean {close[0]!r}?" if close else ""
    raise ValueError(
        f"unknown predictor {name!r}; registered: {', '.join(registered_predictors())}.{hint} "
        "A registration holds in its own process only: where envs run in worker processes "
        "(SubprocVecEnv, AsyncVectorEnv), name the class as 'package.module:Class' or pass "
        "the Predictor object"
    )


def make_predictor(
    name: str, checkpoint: str | None = None, *, traffic: str = "apolloscape"
) -> Predictor:
    """Build a registered predictor by name, from ``checkpoint`` or its default weights.

    Without a checkpoint, a learned predictor loads the shipped weights trained on
    ``traffic`` ("apolloscape" or "highway"), where they exist.
    """
    cls = predictor_class(name)
    return cls.load(checkpoint if checkpoint is not None else cls.default_checkpoint(traffic))
