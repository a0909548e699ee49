"""The prediction env (one class, any scene source), its sources and their registration."""

from s2t_gym.envs.apolloscape import ApolloScapeConfig, ApolloScapeSource
from s2t_gym.envs.config import PredictionConfig
from s2t_gym.envs.prediction import PredictionEnv
from s2t_gym.envs.registration import (
    ENV_IDS,
    register_envs,
    register_source,
    registered_sources,
    source_config_class,
)
from s2t_gym.envs.source import EpisodeTooShort, SceneSource

__all__ = [
    "ENV_IDS",
    "ApolloScapeConfig",
    "ApolloScapeSource",
    "EpisodeTooShort",
    "PredictionConfig",
    "PredictionEnv",
    "SceneSource",
    "register_envs",
    "register_source",
    "registered_sources",
    "source_config_class",
]
