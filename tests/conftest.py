"""Shared fixtures: the real ApolloScape data beside the repository (``../shared``)."""

from __future__ import annotations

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
