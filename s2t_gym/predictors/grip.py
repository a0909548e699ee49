"""GRIP++: graph convolution over a proximity graph plus GRU seq2seq decoders.

Li, Ying and Chuah, "GRIP++: Enhanced Graph-based Interaction-aware Trajectory Prediction for
Autonomous Driving", arXiv:1907.07792 (2019/2020); the ApolloScape recipe of its public code.
Scene -> per-frame displacement features -> input normalisation -> 3 graph-convolution blocks
(spatial graph convolution over hops 0, 1, 2 of the 10 m graph at the last observed frame, then
a temporal convolution, residual) -> per agent, GRU encoder and autoregressive GRU decoders
(the mean of three) -> 6 future displacements, summed onto the last observed position.

``GripConfig()`` is the published recipe. Five switches change what it does poorly, or
not at all:

* ``published=False``: all inputs, heading as (cos, sin) so that a rotated scene gives
  rotated inputs, length, width and a category embedding;
* ``local_graph=True``: a weight per hop scaling the fixed graph, instead of a dense
  slot-indexed matrix added to it (which ties a learned weight to an agent's slot number and
  links every pair of agents, however far apart);
* ``start_at_cv=True``: decoding starts from the mean history velocity rather than the last,
  noisy, displacement, with zero-initialised output layers: the untrained model is constant
  velocity;
* ``agent_frame=True``: the decoders work in each agent's own frame (x along its constant
  velocity, its heading when slow), and their encoder GRU also reads the agent's own history
  displacements in that frame, so a learned change of velocity ("slow down", "keep turning")
  is the same in every direction;
* ``heading_offset=True``: each scene's headings are first turned by the angle from them to
  its agents' directions of motion (ApolloScape's are turned by an angle per scene;
  ``frames.heading_offset``), so that a heading says where an agent goes.

On the held-out files (benchmarks/RESULTS.md), the constant-velocity start alone lowers
WSADE from 0.966 to 0.907 x constant velocity's, in every category; pedestrians, whose last
displacement is the noisiest start, go from worse than constant velocity to better. The
local graph with the constant-velocity start stayed near constant velocity's score.
Decoding in the agent frame on top of it lowers WSADE to 0.896 x (vehicles gain most) and
makes the model learn faster and overfit sooner, so its recipe stops at 1800 steps; a
decoder GRU twice as wide (``hidden=120``) then reaches 0.885 x. The extra inputs, no
better than the published ones in the scene frame, help in the agent frame together with a
loss weighted like the metric (``--category-weights``): 0.875 x; at three times the
published learning rate (``--lr 3e-3``), 0.859 x over three seeds; with a fifth of each
training scene's agents removed at random (``--agent-dropout 0.2``: changing neighbours,
against the overfitting that set in after 1200 steps), 0.848 x over four seeds (0.841 to
0.853 x); with headings turned back into the positions' frame (``heading_offset=True``,
most of its gain on agents seen in one frame only), 0.833 x over two seeds. The shipped
ApolloScape weights use ``published=False``, ``start_at_cv=True``, ``agent_frame=True``,
``hidden=120`` and ``heading_offset=True``, trained with that loss, rate and agent dropout on
scenes turned by right angles only (``--rotation-step 90``: the recordings' streets form a
grid, and a half-turn keeps it), and average the scene and its half-turn.

Padding never reaches a real agent: padded slots have no edges, normalisation statistics
count real agents only, and padded outputs are zeroed after every layer.

Shape legend: B scenes, N agent slots, T history steps, F scene features, C channels,
K graph hops (in the temporal convolution: its kernel's frames), E category embedding,
R agents of the batch present at the last history frame, S future steps.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from torch import nn

from s2t_gym.data.scenes import (
    FUTURE_STEPS,
    HEADING,
    HISTORY_STEPS,
    LENGTH,
    NUM_CATEGORY_VALUES,
    NUM_FEATURES,
    WIDTH,
)
from s2t_gym.predictors.frames import (
    agent_frame,
    constant_velocity,
    displacement_features,
    to_agent,
    to_scene,
    turn_headings,
)
from s2t_gym.predictors.learned import LearnedPredictor


@dataclass(frozen=True)
class GripConfig:
    """Every knob of the model; the defaults are the published ApolloScape model."""

    published: bool = True
    """True: the published inputs (dx, dy, heading, mask); False: all features."""
    local_graph: bool = False
    """Scale the fixed graph per hop instead of adding GRIP++'s dense trainable graph."""
    start_at_cv: bool = False
    """Decode from the mean history velocity with zero output layers (untrained = CV)."""
    agent_frame: bool = False
    """Decode in each agent's own frame, reading its own history displacements in it."""
    heading_offset: bool = False
    """Turn each scene's headings by ``frames.heading_offset`` so that they say where agents
    go (ApolloScape's are turned by an angle per scene)."""
    channels: int = 64
    num_blocks: int = 3
    temporal_kernel: int = 5
    max_hop: int = 2
    neighbour_distance: float = 10.0
    """Metres; agents closer than this at the last observed frame are neighbours."""
    max_agents: int = 120
    """Slots of the dense trainable graph (its size is fixed); more agents are an error."""
    hidden: int = 60
    gru_layers: int = 2
    num_decoders: int = 3
    dropout: float = 0.5
    """On the decoder GRU's output, as published."""
    category_embedding: int = 4
    """Size of the category embedding (published=False only)."""

    def __post_init__(self) -> None:
        if self.temporal_kernel < 1 or self.temporal_kernel % 2 != 1:
            raise ValueError(
                f"GripConfig.temporal_kernel: expected an odd size >= 1, got {self.temporal_kernel}"
            )
        for name in (
            "channels",
            "num_blocks",
            "hidden",
            "gru_layers",
            "num_decoders",
            "max_agents",
            "category_embedding",
        ):
            if getattr(self, name) < 1:
                raise ValueError(f"GripConfig.{name} must be positive, got {getattr(self, name)}")
        if self.max_hop < 0 or not self.neighbour_distance >= 0:
            raise ValueError(
                f"GripConfig.max_hop and neighbour_distance: expected >= 0, got {self.max_hop} "
                f"and {self.neighbour_distance}"
            )
        if not 0.0 <= self.dropout < 1.0:
            raise ValueError(f"GripConfig.dropout: expected a share in [0, 1), got {self.dropout}")

    @property
    def num_hops(self) -> int:
        return self.max_hop + 1

    @property
    def in_channels(self) -> int:
        # published: dx, dy, heading, mask; else dx, dy, cos, sin, mask, length, width, category.
        return 4 if self.published else 7 + self.category_embedding


def neighbour_graph(
    position: torch.Tensor,
    present: torch.Tensor,
    real: torch.Tensor,
    distance: float,
    max_hop: int,
) -> torch.Tensor:
    """The fixed graph of each scene, split by hop and degree-normalised.

    Args:
        position: (B, N, 2) x, y at the last observed frame.
        present: (B, N) bool, present at that frame: only these have neighbours.
        real: (B, N) bool, real agents: each has its hop-0 self loop, padding has nothing.
        distance: agents closer than this are one hop apart.
        max_hop: hops kept.

    Returns:
        (B, max_hop + 1, N, N) float: ``A[b, k, i, j]`` weighs agent i's message to agent j when
        they are exactly k hops apart; each column j sums to 1 over i and k (0 for padding).
    """
    n = position.shape[1]
    eye = torch.eye(n, dtype=torch.bool, device=position.device)
    close = torch.cdist(position, position) < distance  # (B, N, N)
    edges = close & present[:, :, None] & present[:, None, :]  # (B, N, N)
    reach = (eye & real[:, :, None]) | edges  # (B, N, N) within one hop
    link = reach.float()
    hop = torch.full(reach.shape, max_hop + 1, dtype=torch.long, device=position.device)
    hop[eye & real[:, :, None]] = 0
    within = reach
    for k in range(1, max_hop + 1):
        hop[within & (hop > max_hop)] = k
        within = (within.float() @ link) > 0  # (B, N, N) within k + 1 hops
    adjacency = (hop <= max_hop).float()  # (B, N, N)
    degree = adjacency.sum(dim=1, keepdim=True)  # (B, 1, N) column sums
    normalised = adjacency / degree.clamp(min=1.0)
    hops = torch.arange(max_hop + 1, device=position.device)
    return normalised[:, None] * (hop[:, None] == hops[None, :, None, None])  # (B, K, N, N)


class MaskedBatchNorm(nn.Module):
    """Batch normalisation per channel whose statistics count real agents only.

    Padded slots are left out of the mean and variance (so padding cannot shift real agents'
    features while training) and are zero on output.
    """

    running_mean: torch.Tensor
    running_var: torch.Tensor

    def __init__(self, channels: int, momentum: float = 0.1, eps: float = 1e-5) -> None:
        super().__init__()
        self.momentum, self.eps = momentum, eps
        self.weight = nn.Parameter(torch.ones(channels))
        self.bias = nn.Parameter(torch.zeros(channels))
        self.register_buffer("running_mean", torch.zeros(channels))
        self.register_buffer("running_var", torch.ones(channels))

    def forward(self, x: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
        """(B, N, T, C), (B, N, 1, 1) float 0/1 -> (B, N, T, C)."""
        if self.training:
            count = (mask.sum() * x.shape[2]).clamp(min=1.0)
            mean = (x * mask).sum(dim=(0, 1, 2)) / count  # (C,)
            var = ((x - mean) * mask).pow(2).sum(dim=(0, 1, 2)) / count  # (C,)
            with torch.no_grad():
                unbiased = var * count / (count - 1).clamp(min=1.0)
                self.running_mean.lerp_(mean, self.momentum)
                self.running_var.lerp_(unbiased, self.momentum)
        else:
            mean, var = self.running_mean, self.running_var
        scale = self.weight * torch.rsqrt(var + self.eps)  # (C,)
        return (x * scale + (self.bias - mean * scale)) * mask


class GraphConvolution(nn.Module):
    """Spatial graph convolution: per hop, a 1x1 convolution then a sum over that hop's graph."""

    def __init__(self, in_channels: int, out_channels: int, num_hops: int) -> None:
        super().__init__()
        self.num_hops = num_hops
        self.linear = nn.Linear(in_channels, out_channels * num_hops)

    def forward(self, x: torch.Tensor, graph: torch.Tensor) -> torch.Tensor:
        """(B, N, T, C_in), (B, K, N, N) -> (B, N, T, C_out)."""
        b, n, t, _ = x.shape
        x = self.linear(x).view(b, n, t, self.num_hops, -1)  # (B, N, T, K, C_out)
        return torch.einsum("bntkc,bknm->bmtc", x, graph)  # (B, N, T, C_out)


class TemporalConvolution(nn.Module):
    """Normalise, ReLU, convolve each agent's features over time (kernel K x 1), normalise.

    The convolution is a linear layer over K time-shifted, zero-padded copies: the (K, 1)
    convolution of the published model in the (B, N, T, C) layout used throughout.
    """

    def __init__(self, channels: int, kernel: int) -> None:
        super().__init__()
        self.kernel = kernel
        self.norm_in = MaskedBatchNorm(channels)
        self.conv = nn.Linear(channels * kernel, channels)
        self.norm_out = MaskedBatchNorm(channels)

    def forward(self, x: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
        """(B, N, T, C), (B, N, 1, 1) -> (B, N, T, C)."""
        t = x.shape[2]
        x = torch.relu(self.norm_in(x, mask))
        half = self.kernel // 2
        padded = nn.functional.pad(x, (0, 0, half, half))  # (B, N, T + K - 1, C)
        shifted = [padded[:, :, k : k + t] for k in range(self.kernel)]  # K x (B, N, T, C)
        windows = torch.cat(shifted, dim=-1)  # (B, N, T, K*C)
        return self.norm_out(self.conv(windows), mask)  # (B, N, T, C)


class GraphConvBlock(nn.Module):
    """Spatial graph convolution, temporal convolution, residual connection, ReLU."""

    def __init__(self, in_channels: int, out_channels: int, config: GripConfig) -> None:
        super().__init__()
        self.spatial = GraphConvolution(in_channels, out_channels, config.num_hops)
        self.temporal = TemporalConvolution(out_channels, config.temporal_kernel)
        self.project = None if in_channels == out_channels else nn.Linear(in_channels, out_channels)
        self.project_norm = None if self.project is None else MaskedBatchNorm(out_channels)

    def forward(self, x: torch.Tensor, graph: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
        """(B, N, T, C_in), (B, K, N, N), (B, N, 1, 1) -> (B, N, T, C_out)."""
        residual = x
        if self.project is not None and self.project_norm is not None:  # both or neither
            residual = self.project_norm(self.project(x), mask)
        x = self.temporal(self.spatial(x, graph), mask)
        return torch.relu(x + residual)


class Seq2SeqDecoder(nn.Module):
    """Per agent: a GRU encodes the graph features, a GRU decodes displacements one at a time.

    Each step's output is added to its input (the previous displacement), so the decoder
    learns a change of velocity; its first input is the last observed displacement, or with
    ``start_at_cv`` the mean history velocity (in the agent's frame with ``agent_frame``).
    """

    def __init__(self, config: GripConfig) -> None:
        super().__init__()
        inputs = config.channels + (2 if config.agent_frame else 0)
        self.encoder = nn.GRU(inputs, config.hidden, config.gru_layers, batch_first=True)
        self.decoder = nn.GRU(2, config.hidden, config.gru_layers, batch_first=True)
        self.dropout = nn.Dropout(config.dropout)
        self.output = nn.Linear(config.hidden, 2)

    def forward(self, features: torch.Tensor, last_step: torch.Tensor, steps: int) -> torch.Tensor:
        """(R, T, C), (R, 2) -> (R, S, 2) future displacements."""
        _, state = self.encoder(features)  # (layers, R, hidden)
        step = last_step[:, None]  # (R, 1, 2)
        out = []
        for _ in range(steps):
            decoded, state = self.decoder(step, state)  # (R, 1, hidden)
            step = self.output(self.dropout(decoded)) + step  # (R, 1, 2)
            out.append(step)
        return torch.cat(out, dim=1)  # (R, S, 2)


class Grip(nn.Module):
    """GRIP++ on scene tensors: (history, history_mask, category) -> future x, y."""

    def __init__(self, config: GripConfig | None = None) -> None:
        super().__init__()
        self.config = config = config or GripConfig()
        self.input_norm = MaskedBatchNorm(config.in_channels)
        widths = [config.in_channels] + [config.channels] * config.num_blocks
        pairs = zip(widths[:-1], widths[1:], strict=True)
        self.blocks = nn.ModuleList(GraphConvBlock(c_in, c_out, config) for c_in, c_out in pairs)
        if not config.local_graph:
            # GRIP++'s trainable graph: added to the fixed one, indexed by slot, starts at ones.
            shape = (config.num_hops, config.max_agents, config.max_agents)
        else:
            # A weight per hop scaling the fixed graph: local and independent of slot order.
            shape = (config.num_hops, 1, 1)
        self.edge_importance = nn.ParameterList(
            nn.Parameter(torch.ones(shape)) for _ in self.blocks
        )
        self.category_embedding = (
            None
            if config.published
            else nn.Embedding(NUM_CATEGORY_VALUES, config.category_embedding)
        )
        decoders = [Seq2SeqDecoder(config) for _ in range(config.num_decoders)]
        if config.start_at_cv:
            # Start exactly at constant velocity: the decoders learn corrections to it.
            for decoder in decoders:
                nn.init.zeros_(decoder.output.weight)
                nn.init.zeros_(decoder.output.bias)
        self.decoders = nn.ModuleList(decoders)

    def features(
        self,
        history: torch.Tensor,
        history_mask: torch.Tensor,
        category: torch.Tensor,
        step: torch.Tensor,
    ) -> torch.Tensor:
        """(B, N, T, F), (B, N, T) bool, (B, N) int and the (B, N, T, 2) displacement features
        -> (B, N, T, C_in) model inputs."""
        present = history_mask.unsqueeze(-1).to(history.dtype)  # (B, N, T, 1)
        # Wrapped, since rotations may leave it anywhere; ignored at missing frames.
        heading = torch.remainder(history[..., HEADING : HEADING + 1] + math.pi, 2 * math.pi)
        heading = (heading - math.pi) * present  # (B, N, T, 1)
        if self.category_embedding is None:  # the published inputs
            parts = [step, heading, present]
        else:
            embedded = self.category_embedding(category)  # (B, N, E)
            parts = [
                step,
                torch.cos(heading) * present,
                torch.sin(heading) * present,
                present,
                history[..., LENGTH : WIDTH + 1] * present,
                embedded[:, :, None].expand(-1, -1, history.shape[2], -1),  # (B, N, T, E)
            ]
        return torch.cat(parts, dim=-1)  # (B, N, T, C_in)

    def forward(
        self, history: torch.Tensor, history_mask: torch.Tensor, category: torch.Tensor
    ) -> torch.Tensor:
        """(B, N, 6, 6) float, (B, N, 6) bool, (B, N) int -> (B, N, 6, 2) future x, y.

        Agents absent at the last history frame are not scored and stay at their last
        observed position; padded slots predict zeros.
        """
        b, n = history.shape[:2]
        if history.shape[2:] != (HISTORY_STEPS, NUM_FEATURES) or history_mask.shape != (
            b,
            n,
            HISTORY_STEPS,
        ):
            raise ValueError(
                f"Grip: expected history (B, N, {HISTORY_STEPS}, {NUM_FEATURES}) and "
                f"history_mask (B, N, {HISTORY_STEPS}), got {tuple(history.shape)} and "
                f"{tuple(history_mask.shape)}"
            )
        if not self.config.local_graph and n > self.config.max_agents:
            raise ValueError(
                f"Grip: {n} agent slots exceed the trainable graph's {self.config.max_agents}; "
                "compact the batch or raise GripConfig.max_agents"
            )
        history_mask = history_mask.bool()
        if self.config.heading_offset:
            history = turn_headings(history, history_mask)
        real = history_mask.any(dim=2)  # (B, N)
        present = history_mask[:, :, -1]  # (B, N)
        mask = real[:, :, None, None].to(history.dtype)  # (B, N, 1, 1)
        pair = (real[:, :, None] & real[:, None, :]).to(history.dtype)[:, None]  # (B, 1, N, N)

        fixed = neighbour_graph(
            history[:, :, -1, :2],
            present,
            real,
            self.config.neighbour_distance,
            self.config.max_hop,
        )  # (B, K, N, N)
        step = displacement_features(history, history_mask)  # (B, N, T, 2)
        x = self.input_norm(self.features(history, history_mask, category, step), mask)
        for block, importance in zip(self.blocks, self.edge_importance, strict=True):
            if not self.config.local_graph:
                graph = (fixed + importance[:, :n, :n]) * pair  # (B, K, N, N)
            else:
                graph = fixed * importance  # (B, K, N, N)
            x = block(x, graph, mask)  # (B, N, T, C)

        _, velocity, last_xy = constant_velocity(history, history_mask)  # (B, N, 2) each
        # Decode only agents present at the last frame, the ones scored (as published).
        displacement = step[present]  # (R, T, 2)
        start = velocity[present] if self.config.start_at_cv else displacement[:, -1]  # (R, 2)
        encoded = x[present]  # (R, T, C)
        if self.config.agent_frame:
            axis = agent_frame(velocity[present], history[present][:, -1, HEADING])  # (R, 2)
            own = to_agent(displacement, axis)  # (R, T, 2)
            encoded = torch.cat([encoded, own], dim=-1)  # (R, T, C + 2)
            start = to_agent(start, axis)
        steps = torch.stack(
            [decoder(encoded, start, FUTURE_STEPS) for decoder in self.decoders]
        ).mean(dim=0)  # (R, S, 2)
        if self.config.agent_frame:
            steps = to_scene(steps, axis)  # (R, S, 2)

        last_xy = last_xy[:, :, None]  # (B, N, 1, 2)
        future = history.new_zeros(b, n, FUTURE_STEPS, 2)  # (B, N, S, 2)
        future[present] = steps.cumsum(dim=1)
        return (future + last_xy) * real[:, :, None, None].to(history.dtype)  # (B, N, S, 2)


class GripPredictor(LearnedPredictor):
    """GRIP++ behind the predictor interface; ``load()`` gives the shipped ApolloScape weights."""

    name = "grip"
    model_class = Grip
    config_class = GripConfig
    # The model is only roughly rotation invariant; averaging 4 turns of the scene cut the
    # held-out WSADE of uniformly rotated training by about 0.02 (benchmarks/RESULTS.md).
    # Checkpoints say their own count: the shipped ApolloScape ones (right-angle trained) 2.
    default_test_rotations = 4
