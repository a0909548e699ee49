"""s2t_gym: trajectory prediction as a Gymnasium benchmark.

Importing the package registers the env ids (``s2t_gym/ApolloScape-v0``, ...) with Gymnasium.
"""

from s2t_gym.data.scenes import SceneBatch
from s2t_gym.envs import (
    ApolloScapeConfig,
    EpisodeTooShort,
    PredictionConfig,
    PredictionEnv,
    SceneSource,
    register_envs,
    register_source,
)
from s2t_gym.evaluation import evaluate
from s2t_gym.metrics import DisplacementMetrics
from s2t_gym.predictors import (
    ConstantVelocity,
    Predictor,
    make_predictor,
    register_predictor,
    registered_predictors,
)

register_envs()

__all__ = [
    "ApolloScapeConfig",
    "ConstantVelocity",
    "DisplacementMetrics",
    "EpisodeTooShort",
    "PredictionConfig",
    "PredictionEnv",
    "Predictor",
    "SceneBatch",
    "SceneSource",
    "evaluate",
    "make_predictor",
    "register_envs",
    "register_predictor",
    "register_source",
    "registered_predictors",
]
