"""Each agent's own frame: x along its motion, y to its left.

Predicting in this frame makes one learned rule ("slow down a little", "keep turning") hold
in every direction. M agents; vectors carry their x, y in the last axis.
"""

from __future__ import annotations

import torch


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
