"""One training loop for every learned predictor (``s2t-gym train``).

The predictor is named in the registry; its class (a ``LearnedPredictor``) gives the model
and config classes. The loop: windows of the training files bucketed by agent count and
padded per batch; a random true rotation of each scene (and, optionally, agents removed at
random); a masked loss on future positions or steps, weighted per category by the metric's
weight over the category's frequency; Adam (AdamW with weight decay) with the Noam or a
constant schedule and an optional final linear decay; an exponential moving average of the
weights (or their plain mean from a given step); validation with the official metric on
held-out whole files, keeping the best checkpoint; TensorBoard logs; atomic checkpoints
from which a killed run resumes.

All randomness of a step (batch order, rotations, removed agents, dropout) is a function of
the seed, the step and the rank, so a resumed run is the same as an uninterrupted one. Under
``torchrun`` the same command trains with DistributedDataParallel (gloo on CPU, nccl on GPU).
"""

from s2t_gym.training.batches import (
    WindowSet,
    augmented,
    category_weights,
    drop_agents,
    rotate_scenes,
)
from s2t_gym.training.config import LOSSES, SCHEDULES, TARGETS, Recipe, TrainConfig, noam_rate
from s2t_gym.training.loop import SELECTION_KEY, train, validation_scores
from s2t_gym.training.step import make_optimizer, optimizer_step, trajectory_loss, update_average

__all__ = [
    "LOSSES",
    "SCHEDULES",
    "SELECTION_KEY",
    "TARGETS",
    "Recipe",
    "TrainConfig",
    "WindowSet",
    "augmented",
    "category_weights",
    "drop_agents",
    "make_optimizer",
    "noam_rate",
    "optimizer_step",
    "rotate_scenes",
    "train",
    "trajectory_loss",
    "update_average",
    "validation_scores",
]
