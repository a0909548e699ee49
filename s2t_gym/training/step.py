"""One optimizer step: the masked trajectory loss, Adam, the weight average."""

from __future__ import annotations

import torch
from torch import nn

from s2t_gym.training.config import TrainConfig


def trajectory_loss(
    prediction: torch.Tensor,
    batch: dict[str, torch.Tensor],
    config: TrainConfig,
    weights: torch.Tensor | None,
) -> torch.Tensor:
    """Masked loss over the considered agents' known future points; (B, N, 6, 2) prediction."""
    future = batch["future"]
    scored = batch["future_mask"] & batch["history_mask"][:, :, -1:]  # (B, N, 6)
    diff = prediction - future  # (B, N, 6, 2)
    if config.target == "displacements":
        last = batch["history"][:, :, -1:, :2]  # (B, N, 1, 2)
        step_pred = prediction - torch.cat([last, prediction[:, :, :-1]], dim=2)
        step_true = future - torch.cat([last, future[:, :, :-1]], dim=2)
        diff = step_pred - step_true
        # A step is known where the point before it is too.
        scored = scored & torch.cat([scored[:, :, :1], scored[:, :, :-1]], dim=2)
    weight = scored.float()
    if weights is not None:
        weight = weight * weights[batch["future_category"]]
    if config.loss == "l2":
        per_point = (diff.pow(2).sum(-1) + 1e-9).sqrt()
    elif config.loss == "mse":
        per_point = diff.pow(2).sum(-1)
    else:
        per_point = diff.abs().sum(-1)
    return (per_point * weight).sum() / scored.sum().clamp(min=1)


def make_optimizer(model: nn.Module, config: TrainConfig) -> torch.optim.Optimizer:
    """The recipe's Adam (AdamW with weight decay); its rate is set at every step."""
    adam = torch.optim.AdamW if config.weight_decay else torch.optim.Adam
    # The fused step updates all of the model's small tensors in one kernel: on CPU about 7 x
    # faster than the default multi-tensor step (benchmarks/RESULTS.md).
    return adam(
        model.parameters(),
        lr=0.0,
        betas=(0.9, 0.98),
        eps=1e-9,
        weight_decay=config.weight_decay,
        fused=True,
    )


def optimizer_step(
    trained: nn.Module,
    optimizer: torch.optim.Optimizer,
    batch: dict[str, torch.Tensor],
    config: TrainConfig,
    weights: torch.Tensor | None,
    rate: float,
) -> torch.Tensor:
    """One step at learning rate ``rate``: forward in training mode, the loss, backward,
    clipping, the update; returns the loss. ``trained``: the model or its DDP wrapper."""
    for group in optimizer.param_groups:
        group["lr"] = rate
    trained.train()
    prediction = trained(batch["history"], batch["history_mask"], batch["category"])
    loss = trajectory_loss(prediction, batch, config, weights)
    if not loss.requires_grad:
        # No agent left to predict (all removed at random): nothing to learn, but backward
        # must run, as DDP's other processes wait for this one's gradients.
        loss = loss + sum(0.0 * p.sum() for p in trained.parameters())
    optimizer.zero_grad(set_to_none=True)
    loss.backward()
    if config.grad_clip:
        nn.utils.clip_grad_norm_(trained.parameters(), config.grad_clip)
    optimizer.step()
    return loss


def update_average(average: nn.Module, model: nn.Module, step: int, config: TrainConfig) -> None:
    """Move the weight average toward ``model`` after 0-based ``step`` (``TrainConfig.ema_*``).

    The decay starts low, so the start's weights fade out quickly. Buffers (batch-norm
    statistics) are not averaged: the average takes the current ones.
    """
    since = step - config.ema_start
    decay = min(config.ema_decay, (1 + since) / (config.ema_warmup + since)) if since >= 0 else 0
    with torch.no_grad():
        for kept, current in zip(average.parameters(), model.parameters(), strict=True):
            kept.lerp_(current, 1.0 - decay)
        for kept_buffer, buffer in zip(average.buffers(), model.buffers(), strict=True):
            kept_buffer.copy_(buffer)
