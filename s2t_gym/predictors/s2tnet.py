"""S2TNet: spatio-temporal Transformer networks for trajectory prediction.

Chen, Zhang, Wang, Ma, "S2TNet: Spatio-Temporal Transformer Networks for Trajectory
Prediction in Autonomous Driving", ACML 2021. Embedded history features pass a stack of
spatio-temporal Transformer encoder layers (spatial self-attention over the agents of each
frame, then a temporal convolution), a stack of temporal Transformer encoder layers (per
agent), and a temporal Transformer decoder that predicts the 6 future steps one at a time.

Departures from the public implementation, each for a reason:

* padded agent slots and unobserved frames are masked out of every attention; there is no
  batch norm, so padding never changes a real agent's prediction;
* the temporal stacks run only on the agents to predict (present at the last observed
  frame); the others get constant velocity, as they are never scored;
* the generator predicts a correction to the constant-velocity step, so an untrained model
  starts at constant velocity's score;
* the correction lives in each agent's own frame (x along its motion) and has a part
  proportional to its speed, so one learned rule ("slow down a little", "keep turning")
  holds in every direction and at every speed; the encoder also gets the agent's own
  history in that frame (``agent_frame``, ``speed_relative``);
* ApolloScape's headings are turned from the positions' frame by an angle per scene; with
  ``heading_offset`` the model first turns them back (``frames.heading_offset``, estimated
  from the agents that moved), so that an agent seen in one frame only has a direction;
* a tracker that loses an agent and finds it again gives it a new object id; with
  ``join_tracks`` the model first joins such broken tracks (``tracks.join_tracks``), so
  that the found agent has its past, and a velocity;
* the inputs are the paper's (positions, centred on the scene, with velocities beside
  them), not the public code's velocities alone; attention has 4 heads of 8 dims, not 8 of
  4 (an inefficient kernel size on CPU), and the temporal convolution a kernel of 3 frames,
  not 7 over a 6-frame history, without batch norm (``heads``, ``tcn_kernel``);
* the encoder runs once; decoding is causal in training and inference alike. Inference
  decodes one position at a time from per-layer caches; training feeds the decoder its own
  detached rollout (teacher forcing learns to copy the previous true step and drifts at
  test time), then runs one parallel causal pass with gradients, which computes the same.

Shape legend: B scenes, N agent slots, T frames, C channels (d_model), H heads, M agents
to predict, F input features, L decoder positions; in attention, S sequences (B*T frames or
M agents) of L queries over K keys; in the convolutions, K kernel frames.
"""

from __future__ import annotations

import contextlib
import dataclasses
import math
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from typing import ClassVar, cast

import torch
import torch.nn.functional as F
from torch import nn

from s2t_gym.data.scenes import CATEGORY, FUTURE_STEPS, HEADING, HISTORY_STEPS, LENGTH, WIDTH
from s2t_gym.predictors.frames import (
    agent_frame,
    constant_velocity,
    displacement_features,
    to_agent,
    to_scene,
    turn_headings,
)
from s2t_gym.predictors.learned import LearnedPredictor
from s2t_gym.predictors.tracks import join_tracks

NUM_CATEGORIES = 5
# The per-frame layout of ``history_features``: x, y, velocity x, y and the observed flag
# (the "coordinates" features), then with "all" length, width, cos and sin of the heading
# (the shape features) and the category one-hot.
FEATURE_XY = slice(0, 2)
FEATURE_VELOCITY = slice(2, 4)
FEATURE_OBSERVED = slice(4, 5)
NUM_COORDINATE_FEATURES = 5
NUM_SHAPE_FEATURES = 4
# The decoder reads each step and the CV velocity, x and y each.
NUM_DECODER_INPUTS = 4


@dataclass
class S2TNetConfig:
    """Every knob of the model; saved in checkpoints. Flags marked (Table 2) are ablations."""

    d_model: int = 32
    heads: int = 4
    spatio_temporal_layers: int = 6
    temporal_encoder_layers: int = 6
    decoder_layers: int = 6
    ffn_dim: int = 64
    tcn_kernel: int = 3
    sc_kernel: int = 3
    dropout: float = 0.1
    spatial_attention: bool = True
    """(Table 2, SS) spatial self-attention in the spatio-temporal encoder."""
    temporal_convolution: bool = True
    """(Table 2, TCN) temporal convolution in the spatio-temporal encoder."""
    temporal_encoder: bool = True
    """(Table 2, TE) the temporal Transformer encoder stack."""
    sublayer: str = "sc"
    """(Table 2, SC/FC) "sc" separable convolution or "fc" feed-forward, in TE and TD."""
    features: str = "all"
    """(Table 2, HF) "all" features or "coordinates" only."""
    neighbour_radius: float = 0.0
    """(Table 2, LM) 0: attend to the whole scene; r > 0: only to agents within r metres."""
    position_scale: float = 20.0
    velocity_scale: float = 2.0
    residual_to_cv: bool = True
    speed_relative: bool = True
    """The generator's correction has a part proportional to the agent's CV speed, so that
    "slow down by a tenth" is one weight for every speed."""
    agent_frame: bool = True
    """Decode in each agent's own frame (x along its motion): corrections become turning and
    speeding up, the same in every direction. The encoder also gets the agent's own history
    in that frame."""
    heading_offset: bool = False
    """Turn each scene's headings by ``frames.heading_offset``, the angle from its headings
    to its agents' directions of motion, so that a heading says where an agent goes (for one
    seen in a single frame, the only clue)."""
    join_tracks: float = 0.0
    """Radius (m) within which a track broken by a new object id is joined again
    (``tracks.join_tracks``) before anything else reads the history; 0: never."""
    decoder_training: str = "detached"
    """"detached": train on the model's own detached rollout; "unrolled": backprop through it."""

    def __post_init__(self) -> None:
        for name in (
            "d_model",
            "heads",
            "spatio_temporal_layers",
            "temporal_encoder_layers",
            "decoder_layers",
            "ffn_dim",
            "tcn_kernel",
            "sc_kernel",
        ):
            if getattr(self, name) < 1:
                raise ValueError(
                    f"S2TNetConfig.{name}: expected at least 1, got {getattr(self, name)}"
                )
        if not 0.0 <= self.dropout < 1.0:
            raise ValueError(
                f"S2TNetConfig.dropout: expected a share in [0, 1), got {self.dropout}"
            )
        if not self.neighbour_radius >= 0:
            raise ValueError(
                f"S2TNetConfig.neighbour_radius: expected >= 0, got {self.neighbour_radius}"
            )
        for name in ("position_scale", "velocity_scale"):
            if not getattr(self, name) > 0:
                raise ValueError(f"S2TNetConfig.{name}: expected > 0, got {getattr(self, name)}")
        if self.d_model % self.heads:
            raise ValueError(f"d_model {self.d_model} is not a multiple of heads {self.heads}")
        if self.join_tracks < 0:
            raise ValueError(f"S2TNetConfig.join_tracks: a radius >= 0, got {self.join_tracks}")
        choices = {
            "sublayer": ("sc", "fc"),
            "features": ("all", "coordinates"),
            "decoder_training": ("detached", "unrolled"),
        }
        for name, allowed in choices.items():
            if getattr(self, name) not in allowed:
                raise ValueError(
                    f"S2TNetConfig.{name}: expected one of {allowed}, got {getattr(self, name)!r}"
                )

    @property
    def num_features(self) -> int:
        if self.features == "coordinates":
            return NUM_COORDINATE_FEATURES
        return NUM_COORDINATE_FEATURES + NUM_SHAPE_FEATURES + NUM_CATEGORIES


def sinusoid_encoding(length: int, channels: int) -> torch.Tensor:
    """(length, channels) sinusoidal positional encodings (the paper's eq. 15-16)."""
    position = torch.arange(length, dtype=torch.float32)[:, None]  # (length, 1)
    rate = torch.exp(
        torch.arange(0, channels, 2, dtype=torch.float32) * (-math.log(1e4) / channels)
    )
    table = torch.zeros(length, channels)
    table[:, 0::2] = torch.sin(position * rate)
    table[:, 1::2] = torch.cos(position * rate)
    return table


def history_features(
    history: torch.Tensor, history_mask: torch.Tensor, config: S2TNetConfig
) -> torch.Tensor:
    """(B, N, T, 6), (B, N, T) -> (B, N, T, F) scaled input features, zero where unobserved.

    Per frame: x, y, velocity (step from the previous frame, zero when either is missing),
    observed flag; with "all" also length, width, cos/sin heading and the category one-hot.
    """
    observed = history_mask.to(history.dtype)[..., None]  # (B, N, T, 1)
    velocity = displacement_features(history, history_mask)  # (B, N, T, 2)
    # In the order of FEATURE_XY, FEATURE_VELOCITY, FEATURE_OBSERVED. Clamp: a few tracking
    # glitches jump tens of metres in one frame.
    parts = [
        (history[..., :2] / config.position_scale).clamp(-10, 10),
        (velocity / config.velocity_scale).clamp(-10, 10),
        observed,
    ]
    if config.features == "all":
        heading = history[..., HEADING]
        category = history[..., CATEGORY].long().clamp(0, NUM_CATEGORIES)
        parts += [
            history[..., LENGTH : LENGTH + 1] / 5.0,
            history[..., WIDTH : WIDTH + 1] / 2.0,
            torch.stack([torch.cos(heading), torch.sin(heading)], dim=-1),
            F.one_hot(category, NUM_CATEGORIES + 1)[..., 1:].to(history.dtype),
        ]
    return torch.cat(parts, dim=-1) * observed


def additive_mask(mask: torch.Tensor, dtype: torch.dtype) -> torch.Tensor:
    """A bool attention mask (True: may attend) as the additive one of its shape: 0 or -inf."""
    return torch.zeros(mask.shape, dtype=dtype, device=mask.device).masked_fill(~mask, -math.inf)


class MultiHeadAttention(nn.Module):
    """Multi-head scaled dot-product attention with one fused input projection."""

    def __init__(self, config: S2TNetConfig) -> None:
        super().__init__()
        self.heads = config.heads
        self.qkv = nn.Linear(config.d_model, 3 * config.d_model)
        self.out = nn.Linear(config.d_model, config.d_model)

    def forward(
        self,
        x: torch.Tensor,
        memory: torch.Tensor | None = None,
        mask: torch.Tensor | None = None,
        causal: bool = False,
    ) -> torch.Tensor:
        """(S, L, C) queries over (S, K, C) memory (x itself if None); mask (S, 1, L|1, K)
        bool or additive float."""
        if memory is None:
            q, k, v = self.qkv(x).chunk(3, dim=-1)  # (S, L, C) each
        else:
            q = self._query(x)  # (S, L, C)
            k, v = self._key_value(memory).chunk(2, dim=-1)  # (S, K, C) each
        q, k, v = (self._heads(t) for t in (q, k, v))  # (S, H, L|K, C/H)
        return self._attend(q, k, v, mask, causal)

    def _query(self, x: torch.Tensor) -> torch.Tensor:
        """(S, L, C) -> (S, L, C) queries, from the first C rows of the fused projection."""
        c = x.shape[-1]
        return F.linear(x, self.qkv.weight[:c], self.qkv.bias[:c])

    def _key_value(self, memory: torch.Tensor) -> torch.Tensor:
        """(S, K, C) -> (S, K, 2C) keys then values, from the fused projection's other rows."""
        c = memory.shape[-1]
        return F.linear(memory, self.qkv.weight[c:], self.qkv.bias[c:])

    def _heads(self, x: torch.Tensor) -> torch.Tensor:
        return x.unflatten(-1, (self.heads, -1)).transpose(1, 2)  # (S, L, C) -> (S, H, L, C/H)

    def _attend(
        self,
        q: torch.Tensor,
        k: torch.Tensor,
        v: torch.Tensor,
        mask: torch.Tensor | None,
        causal: bool = False,
    ) -> torch.Tensor:
        if torch.compiler.is_compiling():
            # The CPU attention kernel is opaque to the compiler; written out, the scaling,
            # mask and softmax fuse into its own kernels (a few per cent more windows/s).
            scores = q @ k.transpose(-1, -2) * q.shape[-1] ** -0.5  # (S, H, L, K)
            if causal:
                length = scores.shape[-1]
                later = torch.ones(length, length, dtype=torch.bool, device=q.device).triu(1)
                scores = scores.masked_fill(later, -math.inf)
            if mask is not None:
                scores = (
                    scores.masked_fill(~mask, -math.inf)
                    if mask.dtype == torch.bool
                    else scores + mask
                )
            y = scores.softmax(dim=-1) @ v  # (S, H, L, C/H)
        else:
            y = F.scaled_dot_product_attention(
                q, k, v, attn_mask=mask, is_causal=causal
            )  # (S, H, L, C/H)
        return self.out(y.transpose(1, 2).flatten(2))  # (S, H, L, C/H) -> (S, L, C)

    def step(self, x: torch.Tensor, cache: dict[str, torch.Tensor]) -> torch.Tensor:
        """Causal self-attention of one new position (S, 1, C) over the cached earlier ones."""
        q, k, v = self.qkv(x).view(x.shape[0], 1, 3, self.heads, -1).unbind(2)  # (S, 1, H, C/H)
        if "k" in cache:
            k, v = torch.cat([cache["k"], k], dim=1), torch.cat([cache["v"], v], dim=1)
        cache["k"], cache["v"] = k, v  # (S, L, H, C/H)
        return self._attend_one(q, k, v, None)

    def step_memory(
        self,
        x: torch.Tensor,
        memory: torch.Tensor,
        mask: torch.Tensor,
        cache: dict[str, torch.Tensor],
    ) -> torch.Tensor:
        """Attention of (S, 1, C) over a fixed memory (S, K, C) with key mask (S, 1, 1, K)
        bool, whose projections are computed once."""
        s = x.shape[0]
        if "memory_k" not in cache:
            kv = self._key_value(memory).unflatten(-1, (2, self.heads, -1))  # (S, K, 2, H, C/H)
            cache["memory_k"], cache["memory_v"] = kv.unbind(2)  # (S, K, H, C/H) each
            cache["memory_mask"] = additive_mask(mask, x.dtype).view(s, -1, 1)  # (S, K, 1)
        q = self._query(x).view(s, 1, self.heads, -1)  # (S, 1, H, C/H)
        return self._attend_one(q, cache["memory_k"], cache["memory_v"], cache["memory_mask"])

    def _attend_one(
        self, q: torch.Tensor, k: torch.Tensor, v: torch.Tensor, mask: torch.Tensor | None
    ) -> torch.Tensor:
        """One query (S, 1, H, C/H) over keys and values (S, K, H, C/H), additive mask
        (S, K, 1) -> (S, 1, C). Broadcast products: the attention kernels are slow on
        thousands of 1 x K problems."""
        scores = (q * k).sum(-1) * q.shape[-1] ** -0.5  # (S, K, H)
        if mask is not None:
            scores = scores + mask
        y = (scores.softmax(dim=1)[..., None] * v).sum(dim=1)  # (S, H, C/H)
        return self.out(y.flatten(1)[:, None])  # (S, H, C/H) -> (S, 1, C)


class SpatialSelfAttention(nn.Module):
    """Self-attention across the agents of each frame (the spatial edges of the graph)."""

    def __init__(self, config: S2TNetConfig) -> None:
        super().__init__()
        self.attention = MultiHeadAttention(config)

    def forward(self, x: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
        """(B, N, T, C), additive mask (B, T, N, N) (query, key) -> (B, N, T, C)."""
        b, n, t, c = x.shape
        frames = x.transpose(1, 2).reshape(b * t, n, c)  # (B*T, N, C)
        per_frame = mask.reshape(b * t, 1, n, n)  # (B*T, 1, N, N)
        y = self.attention(frames, mask=per_frame)  # (B*T, N, C)
        return y.reshape(b, t, n, c).transpose(1, 2)  # (B, N, T, C)


class TemporalConvolution(nn.Module):
    """A K x 1 convolution along time for each agent (the temporal edges of the graph)."""

    def __init__(self, config: S2TNetConfig) -> None:
        super().__init__()
        k = config.tcn_kernel
        # forward computes this "same"-padded convolution as one matmul over frame windows.
        self.conv = nn.Conv1d(config.d_model, config.d_model, k, padding=k // 2)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """(B, N, T, C) -> (B, N, T, C)."""
        k, t = self.conv.kernel_size[0], x.shape[2]
        padded = F.pad(x, (0, 0, k // 2, (k - 1) // 2))  # (B, N, T + K - 1, C)
        # One matmul over the K-frame windows: a small CPU convolution call costs far more.
        # Stacked shifted slices, not unfold: their backward is much cheaper on CPU.
        windows = torch.stack([padded[:, :, i : i + t] for i in range(k)], -1)  # (B, N, T, C, K)
        windows = windows.flatten(3)  # (B, N, T, C*K), the order of the weight's flatten(1)
        return F.relu(F.linear(windows, self.conv.weight.flatten(1), self.conv.bias))


class SeparableConvolution(nn.Module):
    """Depthwise convolution along time, then a pointwise two-layer mixing; causal if asked."""

    def __init__(self, config: S2TNetConfig, causal: bool) -> None:
        super().__init__()
        k = self.kernel = config.sc_kernel
        self.padding = (k - 1, 0) if causal else (k // 2, (k - 1) // 2)
        self.depthwise = nn.Conv1d(config.d_model, config.d_model, k, groups=config.d_model)
        self.expand = nn.Linear(config.d_model, config.ffn_dim)
        self.project = nn.Linear(config.ffn_dim, config.d_model)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """(S, L, C) -> (S, L, C)."""
        padded, length = F.pad(x, (0, 0, *self.padding)), x.shape[1]  # (S, L + K - 1, C)
        weight = self.depthwise.weight[:, 0]  # (C, K)
        bias = cast(torch.Tensor, self.depthwise.bias)  # the convolution is built with one
        # A sum over shifted slices, not unfold: its backward is much cheaper on CPU.
        y = bias + sum(
            padded[:, i : i + length] * weight[:, i] for i in range(self.kernel)
        )  # (S, L, C)
        return self.project(F.relu(self.expand(y)))

    def step(self, x: torch.Tensor, cache: dict[str, torch.Tensor]) -> torch.Tensor:
        """The causal convolution's output at one new position (S, 1, C), from cached inputs."""
        if "conv" not in cache:
            cache["conv"] = x.new_zeros(x.shape[0], self.kernel - 1, x.shape[2])
        window = torch.cat([cache["conv"], x], dim=1)  # (S, K, C), zeros before the start
        cache["conv"] = window[:, 1:]
        weight = self.depthwise.weight[:, 0, :].t()  # (K, C)
        bias = cast(torch.Tensor, self.depthwise.bias)  # the convolution is built with one
        y = (window * weight).sum(dim=1, keepdim=True) + bias  # (S, 1, C)
        return self.project(F.relu(self.expand(y)))


class FeedForward(nn.Module):
    """The vanilla Transformer's position-wise feed-forward block (Table 2's FC)."""

    def __init__(self, config: S2TNetConfig) -> None:
        super().__init__()
        self.expand = nn.Linear(config.d_model, config.ffn_dim)
        self.project = nn.Linear(config.ffn_dim, config.d_model)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.project(F.relu(self.expand(x)))

    def step(self, x: torch.Tensor, cache: dict[str, torch.Tensor]) -> torch.Tensor:
        return self(x)


def _sublayer(config: S2TNetConfig, causal: bool) -> SeparableConvolution | FeedForward:
    return SeparableConvolution(config, causal) if config.sublayer == "sc" else FeedForward(config)


class SpatioTemporalEncoderLayer(nn.Module):
    """Spatial self-attention then temporal convolution, each with residual + LayerNorm."""

    def __init__(self, config: S2TNetConfig) -> None:
        super().__init__()
        self.spatial = SpatialSelfAttention(config) if config.spatial_attention else None
        self.temporal = TemporalConvolution(config) if config.temporal_convolution else None
        self.norm_spatial = nn.LayerNorm(config.d_model)
        self.norm_temporal = nn.LayerNorm(config.d_model)
        self.dropout = nn.Dropout(config.dropout)

    def forward(self, x: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
        """(B, N, T, C), additive spatial mask (B, T, N, N) -> (B, N, T, C)."""
        if self.spatial is not None:
            x = self.norm_spatial(x + self.dropout(self.spatial(x, mask)))
        if self.temporal is not None:
            x = self.norm_temporal(x + self.dropout(self.temporal(x)))
        return x


class TemporalEncoderLayer(nn.Module):
    """Temporal self-attention of each agent over its frames, then the SC (or FC) sub-layer."""

    def __init__(self, config: S2TNetConfig) -> None:
        super().__init__()
        self.attention = MultiHeadAttention(config)
        self.sublayer = _sublayer(config, causal=False)
        self.norm_attention = nn.LayerNorm(config.d_model)
        self.norm_sublayer = nn.LayerNorm(config.d_model)
        self.dropout = nn.Dropout(config.dropout)

    def forward(self, x: torch.Tensor, key_mask: torch.Tensor) -> torch.Tensor:
        """(M, T, C), observed frames (M, 1, 1, T) bool -> (M, T, C)."""
        x = self.norm_attention(x + self.dropout(self.attention(x, mask=key_mask)))
        return self.norm_sublayer(x + self.dropout(self.sublayer(x)))


class TemporalDecoderLayer(nn.Module):
    """Causal self-attention, attention over the agent's encoding, causal SC sub-layer."""

    def __init__(self, config: S2TNetConfig) -> None:
        super().__init__()
        self.self_attention = MultiHeadAttention(config)
        self.cross_attention = MultiHeadAttention(config)
        self.sublayer = _sublayer(config, causal=True)
        self.norms = nn.ModuleList(nn.LayerNorm(config.d_model) for _ in range(3))
        self.dropout = nn.Dropout(config.dropout)

    def forward(
        self, y: torch.Tensor, memory: torch.Tensor, key_mask: torch.Tensor
    ) -> torch.Tensor:
        """(M, L, C) decoder states, (M, T, C) encoder output, (M, 1, 1, T) -> (M, L, C)."""
        y = self.norms[0](y + self.dropout(self.self_attention(y, causal=True)))
        y = self.norms[1](y + self.dropout(self.cross_attention(y, memory, key_mask)))
        return self.norms[2](y + self.dropout(self.sublayer(y)))

    def step(
        self,
        y: torch.Tensor,
        memory: torch.Tensor,
        key_mask: torch.Tensor,
        cache: dict[str, torch.Tensor],
    ) -> torch.Tensor:
        """``forward``'s output at one new position (M, 1, C), the earlier ones in ``cache``."""
        y = self.norms[0](y + self.dropout(self.self_attention.step(y, cache)))
        attended = self.cross_attention.step_memory(y, memory, key_mask, cache)
        y = self.norms[1](y + self.dropout(attended))
        return self.norms[2](y + self.dropout(self.sublayer.step(y, cache)))


class TrajectoryGenerator(nn.Module):
    """Linear map of decoder states to a step correction (m); zero at initialisation."""

    def __init__(self, config: S2TNetConfig) -> None:
        super().__init__()
        self.scale = config.velocity_scale
        self.speed_relative = config.speed_relative
        self.linear = nn.Linear(config.d_model, 4 if config.speed_relative else 2)
        if config.residual_to_cv:
            nn.init.zeros_(self.linear.weight)
            nn.init.zeros_(self.linear.bias)

    def forward(self, y: torch.Tensor, speed: torch.Tensor) -> torch.Tensor:
        """(M, L, C) states and (M, 1, 1) CV speed (m per step) -> (M, L, 2) correction."""
        out = self.linear(y)
        if not self.speed_relative:
            return out * self.scale
        return out[..., :2] * self.scale + out[..., 2:] * speed


@contextmanager
def _dropout(model: nn.Module, enabled: bool) -> Iterator[None]:
    """Switch the model's dropout layers on or off for a block, then restore them."""
    layers = [m for m in model.modules() if isinstance(m, nn.Dropout)]
    before = [m.training for m in layers]
    for m in layers:
        m.train(enabled)
    try:
        yield
    finally:
        for m, mode in zip(layers, before, strict=True):
            m.train(mode)


class S2TNet(nn.Module):
    """The whole network: (B, N, 6, 6) history -> (B, N, 6, 2) future positions."""

    positional: torch.Tensor

    def __init__(self, config: S2TNetConfig) -> None:
        super().__init__()
        self.config = config
        c = config.d_model
        self.embedding = nn.Linear(config.num_features, c)
        self.decoder_embedding = nn.Linear(NUM_DECODER_INPUTS, c)
        # The agent's own history in its frame, laid out as the coordinate features.
        self.agent_embedding = nn.Linear(NUM_COORDINATE_FEATURES, c) if config.agent_frame else None
        self.register_buffer(
            "positional", sinusoid_encoding(HISTORY_STEPS + FUTURE_STEPS, c), persistent=False
        )
        use_st = config.spatial_attention or config.temporal_convolution
        self.spatio_temporal = nn.ModuleList(
            SpatioTemporalEncoderLayer(config)
            for _ in range(config.spatio_temporal_layers if use_st else 0)
        )
        self.temporal_encoder = nn.ModuleList(
            TemporalEncoderLayer(config)
            for _ in range(config.temporal_encoder_layers if config.temporal_encoder else 0)
        )
        self.decoder = nn.ModuleList(
            TemporalDecoderLayer(config) for _ in range(config.decoder_layers)
        )
        self.generator = TrajectoryGenerator(config)
        self.dropout = nn.Dropout(config.dropout)

    def spatial_mask(self, history: torch.Tensor, history_mask: torch.Tensor) -> torch.Tensor:
        """(B, T, N, N) bool: query i may attend key j (j observed, near enough; or j == i)."""
        observed = history_mask.transpose(1, 2)  # (B, T, N)
        n = observed.shape[-1]
        itself = torch.eye(n, dtype=torch.bool, device=observed.device)
        mask = observed[:, :, None, :] | itself  # (B, T, N, N)
        if self.config.neighbour_radius > 0:
            xy = history[..., :2].transpose(1, 2)  # (B, T, N, 2)
            near = torch.cdist(xy, xy) <= self.config.neighbour_radius  # (B, T, N, N)
            mask = mask & (near | itself)
        return mask

    def encode(
        self,
        history: torch.Tensor,
        history_mask: torch.Tensor,
        index: tuple[torch.Tensor, ...],
        axis: torch.Tensor,
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Encoder output (M, T, C) and observed-frame mask (M, 1, 1, T) of agents ``index``,
        whose frames have x ``axis`` (M, 2)."""
        x = self.embedding(history_features(history, history_mask, self.config))  # (B, N, T, C)
        x = self.dropout(x + self.positional[:HISTORY_STEPS])
        if len(self.spatio_temporal):
            # As an additive mask, converted once rather than in every layer.
            mask = additive_mask(self.spatial_mask(history, history_mask), x.dtype)  # (B, T, N, N)
            for layer in self.spatio_temporal:
                x = layer(x, mask)
        memory = x[index]  # (M, T, C)
        key_mask = history_mask[index][:, None, None, :]  # (M, 1, 1, T)
        if self.agent_embedding is not None:
            # Each agent as a scene of its own: (M, 1, T, 6) history, (M, 1, T) mask.
            own = history_features(
                history[index][:, None],
                history_mask[index][:, None],
                dataclasses.replace(self.config, features="coordinates"),
            )[:, 0]  # (M, T, 5)
            observed = own[..., FEATURE_OBSERVED]  # (M, T, 1)
            xy = own[..., FEATURE_XY]  # (M, T, 2)
            # Positions from the last frame (where every agent to predict is observed).
            relative = (xy - xy[:, -1:]) * observed  # (M, T, 2)
            velocity = to_agent(own[..., FEATURE_VELOCITY], axis)  # (M, T, 2)
            local = torch.cat([to_agent(relative, axis), velocity, observed], dim=-1)  # (M, T, 5)
            memory = memory + self.agent_embedding(local)
        for layer in self.temporal_encoder:
            memory = layer(memory, key_mask)
        return memory, key_mask

    def _embed_decoder_inputs(
        self, steps: torch.Tensor, cv_local: torch.Tensor, position: int
    ) -> torch.Tensor:
        """(M, L, 2) steps and (M, 1, 2) CV velocity, in the agent frames, at future positions
        ``position`` onwards -> (M, L, C) decoder input."""
        inputs = torch.cat([steps, cv_local.expand_as(steps)], dim=-1)  # (M, L, 4)
        inputs = inputs / self.config.velocity_scale
        start = HISTORY_STEPS + position
        positional = self.positional[start : start + steps.shape[1]]  # (L, C)
        return self.dropout(self.decoder_embedding(inputs.clamp(-10, 10)) + positional)

    def decode(
        self,
        memory: torch.Tensor,
        key_mask: torch.Tensor,
        steps: torch.Tensor,
        cv: torch.Tensor,
        axis: torch.Tensor,
    ) -> torch.Tensor:
        """Step corrections (M, L, 2) from the previous steps (M, L, 2) and CV velocity (M, 2);
        inputs and outputs in the scene frame, the work in the agent frames of x ``axis``."""
        steps, cv = to_agent(steps, axis), to_agent(cv, axis)  # (M, L, 2), (M, 2)
        y = self._embed_decoder_inputs(steps, cv[:, None], 0)  # (M, L, C)
        for layer in self.decoder:
            y = layer(y, memory, key_mask)
        return to_scene(self.generator(y, cv.norm(dim=-1)[:, None, None]), axis)  # (M, L, 2)

    def decode_step(
        self,
        memory: torch.Tensor,
        key_mask: torch.Tensor,
        step: torch.Tensor,
        cv_local: torch.Tensor,
        speed: torch.Tensor,
        axis: torch.Tensor,
        position: int,
        caches: list[dict[str, torch.Tensor]],
    ) -> torch.Tensor:
        """``decode``'s correction (M, 2) at ``position`` from its input step (M, 2) alone.

        ``cv_local`` (M, 1, 2) is the CV velocity in the agent frames and ``speed`` (M, 1, 1)
        its norm, the same at every position. The earlier positions live in ``caches`` (one
        dict per layer, filled in order), so decoding 6 steps costs 6 positions, not
        1 + 2 + ... + 6.
        """
        local = to_agent(step, axis)[:, None]  # (M, 1, 2)
        y = self._embed_decoder_inputs(local, cv_local, position)  # (M, 1, C)
        for layer, cache in zip(self.decoder, caches, strict=True):
            y = cast(TemporalDecoderLayer, layer).step(y, memory, key_mask, cache)
        return to_scene(self.generator(y, speed)[:, 0], axis)  # (M, 2)

    def forward(
        self, history: torch.Tensor, history_mask: torch.Tensor, category: torch.Tensor
    ) -> torch.Tensor:
        """(B, N, 6, 6) float, (B, N, 6) bool, (B, N) long -> (B, N, 6, 2) future x, y.

        ``category`` is part of the predictor protocol; the per-frame category in
        ``history`` is what the model reads.
        """
        b, n = history.shape[:2]
        if history.shape[2:] != (HISTORY_STEPS, 6) or history_mask.shape != (b, n, HISTORY_STEPS):
            raise ValueError(
                f"S2TNet: expected history (B, N, {HISTORY_STEPS}, 6) and history_mask "
                f"(B, N, {HISTORY_STEPS}), got {tuple(history.shape)} and "
                f"{tuple(history_mask.shape)}"
            )
        history_mask = history_mask.bool()
        baseline, velocity, last_xy = constant_velocity(history, history_mask)
        if self.config.join_tracks:
            # The agents not predicted keep the baseline of their own, unjoined track.
            history, history_mask = join_tracks(history, history_mask, self.config.join_tracks)
            _, velocity, last_xy = constant_velocity(history, history_mask)
        if self.config.heading_offset:
            history = turn_headings(history, history_mask)
        index = history_mask[:, :, -1].nonzero(as_tuple=True)  # agents to predict: (M,), (M,)
        if index[0].numel() == 0:
            return baseline
        cv = velocity[index]  # (M, 2)
        if self.config.agent_frame:
            axis = agent_frame(cv, history[index][:, -1, HEADING])  # (M, 2)
        else:
            axis = torch.zeros_like(cv)  # (M, 2): the scene's x for every agent
            axis[:, 0] = 1.0
        memory, key_mask = self.encode(history, history_mask, index, axis)
        base = cv if self.config.residual_to_cv else torch.zeros_like(cv)
        # The first decoder input is the last observed step (CV where that is unknown).
        last_step = history[index][:, -1, :2] - history[index][:, -2, :2]  # (M, 2)
        first = torch.where(history_mask[index][:, -2:-1], last_step, cv)  # (M, 2)
        detached = self.training and self.config.decoder_training == "detached"
        # The detached rollout runs without dropout, as the decoder's inputs will at test time,
        # and in inference mode (no autograd bookkeeping at all on its many small operations).
        with (
            torch.inference_mode() if detached else contextlib.nullcontext(),
            _dropout(self, enabled=self.training and not detached),
        ):
            caches: list[dict[str, torch.Tensor]] = [{} for _ in self.decoder]
            cv_local = to_agent(cv, axis)[:, None]  # (M, 1, 2)
            speed = cv.norm(dim=-1)[:, None, None]  # (M, 1, 1)
            rollout = [first]
            # The parallel pass reads the rollout's inputs only: its last step is not needed.
            for position in range(FUTURE_STEPS - 1 if detached else FUTURE_STEPS):
                correction = self.decode_step(
                    memory, key_mask, rollout[-1], cv_local, speed, axis, position, caches
                )  # (M, 2)
                rollout.append(base + correction)
            steps = torch.stack(rollout, dim=1)  # (M, 7, 2); (M, 6, 2) when detached
        if detached:
            # One parallel causal pass on the model's own rollout, with gradients.
            steps = base[:, None] + self.decode(memory, key_mask, steps, cv, axis)  # (M, 6, 2)
        else:
            steps = steps[:, 1:]  # (M, 6, 2)
        future = last_xy[index][:, None] + steps.cumsum(dim=1)  # (M, 6, 2)
        return baseline.index_put(index, future.to(baseline.dtype))


class S2TNetPredictor(LearnedPredictor):
    """S2TNet behind the predictor interface.

    It averages ``test_rotations`` evenly turned copies of each scene: as many as its
    checkpoint says (2 for the shipped ApolloScape weights, trained on scenes turned by right
    angles only, so half-turns keep their street-grid prior), else 4.
    """

    name: ClassVar[str] = "s2tnet"
    model_class: ClassVar[type[nn.Module]] = S2TNet
    config_class: ClassVar[type] = S2TNetConfig
    default_test_rotations: ClassVar[int] = 4
