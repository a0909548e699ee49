"""Tracks that the recording's tracker broke in two, joined again.

When a tracker loses an agent and finds it again it often gives it a new object id: the
history then holds an agent that vanished before the last frame and, where it would have
been, a "new" agent seen for a few frames only, often the last one alone. Constant velocity
and a learned predictor see the new agent with no past, and so no velocity. Joining the
two gives the new agent its past back (how often, and what it is worth: the section on
broken tracks in ``benchmarks/RESULTS.md``).
"""

from __future__ import annotations

import math

import torch

from s2t_gym.data.scenes import BIG_VEHICLE, CATEGORY, CYCLIST, PEDESTRIAN, SMALL_VEHICLE
from s2t_gym.predictors.frames import first_and_last_observed, mean_velocity


def _kind(category: torch.Tensor) -> torch.Tensor:
    """(...) category -> (...) kind that may be joined: 1 vehicle, 2 pedestrian, 3 cyclist,
    0 other (never joined). A tracker may call one vehicle small in one frame, big in the next."""
    vehicle = (category == SMALL_VEHICLE) | (category == BIG_VEHICLE)
    kind = torch.zeros_like(category, dtype=torch.long)
    kind = kind.masked_fill(vehicle, 1).masked_fill(category == PEDESTRIAN, 2)
    return kind.masked_fill(category == CYCLIST, 3)


def join_tracks(
    history: torch.Tensor, history_mask: torch.Tensor, radius: float
) -> tuple[torch.Tensor, torch.Tensor]:
    """(B, N, T, F) history, (B, N, T) bool observed -> the same with broken tracks joined.

    A *new* agent (first seen after the first frame, seen in the last) takes over the frames
    of a *vanished* one (seen, last seen before the new one's first frame) of the same kind
    when the vanished agent's constant velocity, carried to the new agent's first frame,
    lands within ``radius`` metres of it, and each of the two is the other's nearest such
    partner. The vanished agent's slot is then emptied (its frames live on in the new one's).
    Agents of kind "other" are never joined; padding slots are never touched.
    """
    b, n, steps = history_mask.shape
    first, last, first_xy, last_xy = first_and_last_observed(history[..., :2], history_mask)
    seen = history_mask.any(dim=2)  # (B, N)
    category = torch.gather(history[..., CATEGORY], 2, last[..., None])[..., 0]  # (B, N)
    kind = _kind(category.round())  # only read for seen agents (``new``, ``vanished``)
    velocity = mean_velocity(first, last, first_xy, last_xy)  # (B, N, 2)

    # Pairs (new i, vanished j): j carried over the frames from its last to i's first.
    gap = first[:, :, None] - last[:, None, :]  # (B, N, N)
    guess = last_xy[:, None] + velocity[:, None] * gap[..., None]  # (B, N, N, 2)
    distance = (guess - first_xy[:, :, None]).norm(dim=-1)  # (B, N, N)
    new = history_mask[:, :, -1] & (first > 0)
    vanished = seen & ~history_mask[:, :, -1]
    allowed = (
        new[:, :, None]
        & vanished[:, None, :]
        & (gap > 0)
        & (kind[:, :, None] == kind[:, None, :])
        & (kind[:, :, None] > 0)
        & (distance < radius)
    )
    distance = distance.masked_fill(~allowed, math.inf)
    partner = distance.argmin(dim=2)  # (B, N): the nearest vanished agent of each new one
    claimant = distance.argmin(dim=1)  # (B, N): the nearest new agent of each vanished one
    slots = torch.arange(n, device=history.device).expand(b, n)
    joined = allowed.any(dim=2) & (claimant.gather(1, partner) == slots)  # (B, N)

    their_mask = history_mask.gather(1, partner[..., None].expand(-1, -1, steps))
    their_mask = their_mask & joined[..., None]  # (B, N, T): frames taken over
    their = history.gather(1, partner[..., None, None].expand(-1, -1, steps, history.shape[3]))
    merged = torch.where(their_mask[..., None], their, history)
    emptied = torch.zeros(b, n, device=history.device).scatter_add(1, partner, joined.float())
    kept = (emptied == 0)[..., None]  # (B, N, 1)
    mask = (history_mask | their_mask) & kept
    return torch.where(mask[..., None], merged, 0.0), mask
