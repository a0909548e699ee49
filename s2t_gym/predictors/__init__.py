"""Predictors behind one interface, picked by name from a registry."""

from s2t_gym.predictors.base import (
    Predictor,
    make_predictor,
    predictor_class,
    register_predictor,
    registered_predictors,
)
from s2t_gym.predictors.constant_velocity import ConstantVelocity

register_predictor("cv", ConstantVelocity)

__all__ = [
    "ConstantVelocity",
    "Predictor",
    "make_predictor",
    "predictor_class",
    "register_predictor",
    "registered_predictors",
]
