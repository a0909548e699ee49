"""Shared fixtures: the real ApolloScape data beside the repository (``../shared``), and
scores on one simulated highway-fast episode."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

import pytest

REPO_ROOT = Path(__file__).resolve().parents[1]
DATA_DIR = REPO_ROOT.parent / "shared" / "data" / "apolloscape"


@pytest.fixture(scope="session")
def data_dir() -> Path:
    """The shared ApolloScape folder; its absence is a failure, not a skip."""
    if not (DATA_DIR / "prediction_train").is_dir():
        raise FileNotFoundError(f"{DATA_DIR}: the shared ApolloScape data is missing")
    return DATA_DIR


@pytest.fixture(scope="session")
def highway_scores() -> Callable[[str], dict[str, float]]:
    """Scores of a registered predictor (its default weights for highway traffic) on one
    fresh highway-fast episode, the same for every test; each predictor is run once."""
    from s2t_gym.evaluation import evaluate

    cache: dict[str, dict[str, float]] = {}

    def scores(name: str) -> dict[str, float]:
        if name not in cache:
            cache[name] = evaluate(
                name,
                source="highway",
                scenario="highway-fast-v0",
                episodes=1,
                seed=4321,
                max_frames=30,
                progress=False,
            ).result()
        return cache[name]

    return scores
