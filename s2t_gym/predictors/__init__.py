"""Predictors behind one interface, picked by name from a registry."""

from s2t_gym.predictors.base import (
    Predictor,
    make_predictor,
    predictor_class,
    register_predictor,
    registered_predictors,
)
from s2t_gym.predictors.constant_velocity import ConstantVelocity
from s2t_gym.predictors.grip import GripPredictor
from s2t_gym.predictors.s2tnet import S2TNetPredictor

register_predictor("cv", ConstantVelocity)
register_predictor("grip", GripPredictor)
register_predictor("s2tnet", S2TNetPredictor)

__all__ = [
    "ConstantVelocity",
    "GripPredictor",
    "Predictor",
    "make_predictor",
    "predictor_class",
    "register_predictor",
    "registered_predictors",
]
