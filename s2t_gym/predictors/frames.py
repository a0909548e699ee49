"""Each agent's own frame: x along its motion, y to its left; the frame of headings; and the
motion both models read from a history (displacements, constant velocity).

Predicting in this frame makes one learned rule ("slow down a little", "keep turning") hold
in every direction. B scenes, N agent slots, T frames, F features, M agents; vectors carry
their x, y in the last axis.
"""

from __future__ import annotations

import torch

from s2t_gym.data.scenes import FUTURE_STEPS, HEADING, HISTORY_STEPS


def agent_frame(cv: torch.Tensor, heading: torch.Tensor) -> torch.Tensor:
    """(M, 2) unit x axis of each agent's frame: its CV direction, its heading when slow."""
    speed = cv.norm(dim=-1, keepdim=True)  # (M, 1)
    facing = torch.stack([torch.cos(heading), torch.sin(heading)], dim=-1)
    return torch.where(speed > 0.2, cv / speed.clamp(min=1e-6), facing)


def to_agent(v: torch.Tensor, axis: torch.Tensor) -> torch.Tensor:
    """Scene-frame vectors (M, ..., 2) in the agent frames of x ``axis`` (M, 2)."""
    ux, uy = (axis[:, 0], axis[:, 1]) if v.dim() == 2 else (axis[:, None, 0], axis[:, None, 1])
    return torch.stack([v[..., 0] * ux + v[..., 1] * uy, v[..., 1] * ux - v[..., 0] * uy], -1)


def to_scene(v: torch.Tensor, axis: torch.Tensor) -> torch.Tensor:
    """Agent-frame vectors (M, ..., 2) back in the scene frame; inverse of ``to_agent``."""
    ux, uy = (axis[:, 0], axis[:, 1]) if v.dim() == 2 else (axis[:, None, 0], axis[:, None, 1])
    return torch.stack([v[..., 0] * ux - v[..., 1] * uy, v[..., 0] * uy + v[..., 1] * ux], -1)


def first_and_last_observed(
    history_xy: torch.Tensor, history_mask: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """First and last observed frame (B, N) of each agent and its x, y there (B, N, 2).

    From (B, N, T, 2) positions and (B, N, T) bool observed; a slot never observed gets
    first = T - 1 and last = 0, so that ``last > first`` marks agents seen in two frames.
    """
    steps = history_mask.shape[2]
    frames = torch.arange(steps, device=history_mask.device)
    first = torch.where(history_mask, frames, steps).amin(dim=2).clamp(max=steps - 1)
    last = torch.where(history_mask, frames, -1).amax(dim=2).clamp(min=0)  # (B, N)
    first_xy = torch.gather(history_xy, 2, first[..., None, None].expand(-1, -1, 1, 2))[:, :, 0]
    last_xy = torch.gather(history_xy, 2, last[..., None, None].expand(-1, -1, 1, 2))[:, :, 0]
    return first, last, first_xy, last_xy


def mean_velocity(
    first: torch.Tensor, last: torch.Tensor, first_xy: torch.Tensor, last_xy: torch.Tensor
) -> torch.Tensor:
    """(B, N, 2) constant velocity's velocity from ``first_and_last_observed``'s outputs:
    (last - first observed position) / frames between them; zero for an agent seen once."""
    span = (last - first).clamp(min=1)[..., None]
    return torch.where((last > first)[..., None], (last_xy - first_xy) / span, 0.0)


def displacement_features(history: torch.Tensor, history_mask: torch.Tensor) -> torch.Tensor:
    """(B, N, T, F), (B, N, T) bool -> (B, N, T, 2) step from the previous frame.

    Zero at the first frame and wherever this or the previous frame is missing.
    """
    xy = history[..., :2]  # (B, N, T, 2)
    both = (history_mask[:, :, 1:] & history_mask[:, :, :-1]).unsqueeze(-1)  # (B, N, T-1, 1)
    step = torch.where(both, xy[:, :, 1:] - xy[:, :, :-1], 0.0)  # (B, N, T-1, 2)
    return torch.cat([torch.zeros_like(step[:, :, :1]), step], dim=2)  # (B, N, T, 2)


def constant_velocity(
    history: torch.Tensor, history_mask: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Constant velocity as ``ConstantVelocity``: (B, N, 6, 2) future, (B, N, 2) velocity, last xy.

    The velocity is (last - first observed position) / frames between them.
    """
    seen = history_mask.any(dim=2)  # (B, N)
    first, last, first_xy, last_xy = first_and_last_observed(history[..., :2], history_mask)
    velocity = mean_velocity(first, last, first_xy, last_xy)  # (B, N, 2)
    ahead = (HISTORY_STEPS - 1 - last)[..., None] + torch.arange(
        1, FUTURE_STEPS + 1, device=history.device
    )  # (B, N, 6)
    future = last_xy[:, :, None] + velocity[:, :, None] * ahead[..., None]  # (B, N, 6, 2)
    return torch.where(seen[..., None, None], future, 0.0), velocity, last_xy


def heading_offset(
    history_xy: torch.Tensor,
    history_heading: torch.Tensor,
    history_mask: torch.Tensor,
    min_distance: float = 2.0,
) -> torch.Tensor:
    """(B,) angle from the headings of each scene to its agents' directions of motion.

    ApolloScape's headings live in a frame turned against the positions' by an angle that
    changes from scene to scene but is shared by every agent of a scene (to a few degrees).
    This estimates it as the circular mean of (direction of motion - heading) over the agents
    that moved more than ``min_distance`` metres between their first and last observed frame,
    weighted by that distance; 0 where none did. Adding it to a heading makes the heading say
    where the agent goes, which matters most for agents seen in one frame only.

    Args: (B, N, T, 2) positions, (B, N, T) headings, (B, N, T) bool observed.
    """
    first, last, first_xy, last_xy = first_and_last_observed(history_xy, history_mask)
    heading = torch.gather(history_heading, 2, last[..., None])[:, :, 0]  # (B, N)
    moved = last_xy - first_xy  # (B, N, 2)
    far = (moved.norm(dim=-1) > min_distance) & (last > first)
    # The move in each agent's heading frame; its length weights the mean of directions.
    facing = torch.stack([torch.cos(heading), torch.sin(heading)], dim=-1)
    local = to_agent(moved.flatten(0, 1), facing.flatten(0, 1)).unflatten(0, moved.shape[:2])
    total = (local * far[..., None]).sum(dim=1)  # (B, 2)
    return torch.atan2(total[:, 1], total[:, 0])


def turn_headings(history: torch.Tensor, history_mask: torch.Tensor) -> torch.Tensor:
    """(B, N, T, F) history with each scene's headings turned by its ``heading_offset``."""
    heading = history[..., HEADING]  # (B, N, T)
    offset = heading_offset(history[..., :2], heading, history_mask)  # (B,)
    turned = (heading + offset[:, None, None])[..., None]
    return torch.cat([history[..., :HEADING], turned, history[..., HEADING + 1 :]], dim=-1)
