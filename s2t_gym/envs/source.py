"""Where an env's scenes come from: the ``SceneSource`` protocol.

A source hands out *episodes*: a ``SceneBatch`` of consecutive windows (6 history + 6 future
frames each) that the env steps through one window per step. A file-backed source names its
episodes (``episodes()`` lists them, ``sample_episode(rng, name)`` loads one); a simulator
generates them (``episodes()`` is empty and ``sample_episode(rng)`` draws a new one from
``rng``). Every draw must depend only on ``rng`` so that ``env.reset(seed=...)`` is
deterministic. A source holding resources (a simulator) may add a ``close()`` method;
``env.close()`` calls it.
"""

from __future__ import annotations

from typing import Protocol, runtime_checkable

import numpy as np

from s2t_gym.data.scenes import SceneBatch


@runtime_checkable
class SceneSource(Protocol):
    """What ``PredictionEnv`` needs from a source of scenes."""

    name: str
    """Short name of the source, e.g. ``"apolloscape"``; shown in logs and renders."""

    categories: tuple[int, ...]
    """The agent categories (1 small vehicle .. 5 others) its scenes can contain."""

    def episodes(self) -> tuple[str, ...]:
        """Names of the episodes it can load, in a fixed order; empty for a simulator."""
        ...

    def sample_episode(self, rng: np.random.Generator, episode: str | None = None) -> SceneBatch:
        """One episode's windows, in time order.

        Args:
            rng: the env's generator; the only randomness a draw may use.
            episode: one of ``episodes()`` to load that one; ``None`` to pick one with ``rng``
                (or, for a simulator, generate one).

        Returns:
            A ``SceneBatch`` of at least one window; the env pads its agent axis. Raise
            ``ValueError`` for an unknown ``episode``, naming the valid ones, and
            ``EpisodeTooShort`` for a named one without a window.
        """
        ...


class EpisodeTooShort(ValueError):
    """A named episode spans fewer frames than one window, so it has nothing to play.

    ``evaluate`` skips such episodes (a recorded drive that crashed early, say) and names
    them in a warning; an env asked to reset onto one raises it.
    """
