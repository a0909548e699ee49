"""GRIP++: shapes, padding never reaching real agents, the proximity graph, rotations,
learning with the shared training loop, checkpoints, shipped weights."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest
import torch

from s2t_gym.data.apolloscape import load_windows, read_sequence, select_files
from s2t_gym.data.scenes import HEADING, SceneBatch
from s2t_gym.data.splits import VALIDATION_FILES
from s2t_gym.data.windows import make_windows
from s2t_gym.metrics import DisplacementMetrics
from s2t_gym.predictors import ConstantVelocity, make_predictor, registered_predictors
from s2t_gym.predictors.frames import displacement_features, turn_headings
from s2t_gym.predictors.grip import (
    Grip,
    GripConfig,
    GripPredictor,
    neighbour_graph,
)
from s2t_gym.predictors.learned import rotate_history, rotate_xy
from s2t_gym.training import TrainConfig, WindowSet, train, trajectory_loss

torch.set_num_threads(1)


@pytest.fixture(scope="module")
def scenes(data_dir: Path) -> SceneBatch:
    """Sixteen real windows, spread over one sequence file."""
    path = data_dir / "prediction_train" / "result_9048_4_frame.txt"
    windows = make_windows(read_sequence(path), stride=5)
    return windows[np.arange(16)].compact()


def tensors(batch: SceneBatch) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    return (
        torch.from_numpy(batch.history),
        torch.from_numpy(batch.history_mask),
        torch.from_numpy(batch.category),
    )


VARIANTS = {
    "published": GripConfig(),
    "all-features": GripConfig(published=False),
    "local-cv-start": GripConfig(published=False, local_graph=True, start_at_cv=True),
    "agent-frame": GripConfig(start_at_cv=True, agent_frame=True),
    "without-turned-headings": GripConfig(
        published=False, start_at_cv=True, agent_frame=True, hidden=120
    ),
    "shipped": GripConfig(
        published=False, start_at_cv=True, agent_frame=True, hidden=120, heading_offset=True
    ),
}


def model(config: GripConfig, seed: int = 0) -> Grip:
    torch.manual_seed(seed)
    return Grip(config)


@pytest.mark.parametrize("variant", VARIANTS)
def test_shapes_and_padding_outputs(scenes: SceneBatch, variant: str) -> None:
    grip = model(VARIANTS[variant]).eval()
    with torch.no_grad():
        future = grip(*tensors(scenes))
    assert future.shape == (scenes.batch_size, scenes.num_agents, 6, 2)
    assert torch.isfinite(future).all()
    assert (future[torch.from_numpy(~scenes.agent_mask)] == 0).all()
    # Agents absent at the last frame stay at their last observed position.
    absent = scenes.agent_mask & ~scenes.considered
    assert absent.any()
    b, n = np.argwhere(absent)[0]
    last = np.flatnonzero(scenes.history_mask[b, n])[-1]
    expected = np.broadcast_to(scenes.history[b, n, last, :2], (6, 2))
    np.testing.assert_allclose(future[b, n].numpy(), expected)


def test_rejects_bad_shapes(scenes: SceneBatch) -> None:
    history, mask, category = tensors(scenes)
    with pytest.raises(ValueError, match="history"):
        model(GripConfig())(history[:, :, :5], mask[:, :, :5], category)
    with pytest.raises(ValueError, match="max_agents"):
        Grip(GripConfig(max_agents=4))(history, mask, category)


@pytest.mark.parametrize(
    ("setting", "message"),
    [
        ({"temporal_kernel": -1}, "temporal_kernel: expected an odd size >= 1, got -1"),
        ({"max_agents": 0}, "max_agents must be positive, got 0"),
        ({"max_hop": -1}, "max_hop and neighbour_distance: expected >= 0, got -1"),
        ({"dropout": 1.0}, r"dropout: expected a share in \[0, 1\), got 1.0"),
    ],
)
def test_configs_that_cannot_build_a_model_are_refused(setting: dict, message: str) -> None:
    with pytest.raises(ValueError, match=message):
        GripConfig(**setting)


@pytest.mark.parametrize("variant", VARIANTS)
@pytest.mark.parametrize("training", [True, False])
def test_padded_slots_never_reach_real_agents(
    scenes: SceneBatch, variant: str, training: bool
) -> None:
    """Extra padded slots holding garbage (and garbage at missing frames) change no real
    agent's output, in training mode too (normalisation statistics skip padding)."""
    grip = model(VARIANTS[variant]).train(training)
    torch.manual_seed(1)
    reference = grip(*tensors(scenes))

    padded = scenes.pad_agents(scenes.num_agents + 3)
    history, mask, category = tensors(padded)
    noisy = history.clone()
    rng = np.random.default_rng(0)
    noise = torch.from_numpy(rng.normal(0, 50, noisy.shape).astype(np.float32))
    noisy[~mask] = noise[~mask]  # every unobserved (slot, frame), padding included
    noisy_category = category.clone()
    noisy_category[:, -3:] = 2
    torch.manual_seed(1)
    perturbed = grip(noisy, mask, noisy_category)

    real = torch.from_numpy(padded.agent_mask)
    torch.testing.assert_close(perturbed[real], reference[real[:, : scenes.num_agents]])
    assert (perturbed[~real] == 0).all()


def test_agents_beyond_two_hops_do_not_interact(scenes: SceneBatch) -> None:
    """The local graph: an agent far from everyone changes nobody's prediction."""
    grip = model(GripConfig(local_graph=True)).eval()
    one = scenes[0].pad_agents(scenes.num_agents + 1)
    history, mask, category = tensors(one)
    with torch.no_grad():
        reference = grip(history, mask, category)
        history[0, -1, :, 0] = 500.0 + torch.arange(6.0)  # 500 m away, moving
        history[0, -1, :, 1] = 500.0
        history[0, -1, :, HEADING] = 0.3
        mask[0, -1] = True
        category[0, -1] = 1
        history[0, -1, :, 5] = 1
        joined = grip(history, mask, category)
    torch.testing.assert_close(joined[:, :-1], reference[:, :-1])
    assert (joined[0, -1] != 0).any()


def test_neighbour_graph_on_a_hand_made_scene() -> None:
    """A-B and B-C are 6 m apart (1 hop), A-C 12 m (2 hops), D is alone, E absent at the
    last frame, F padding."""
    position = torch.tensor([[[0, 0], [6, 0], [12, 0], [40, 0], [3, 0], [1, 0]]], dtype=torch.float)
    present = torch.tensor([[True, True, True, True, False, False]])
    real = torch.tensor([[True, True, True, True, True, False]])
    graph = neighbour_graph(position, present, real, distance=10.0, max_hop=2)
    assert graph.shape == (1, 3, 6, 6)
    hop = torch.full((6, 6), -1)
    for k in range(3):
        hop[graph[0, k] > 0] = k
    expected = torch.tensor(
        [
            [0, 1, 2, -1, -1, -1],
            [1, 0, 1, -1, -1, -1],
            [2, 1, 0, -1, -1, -1],
            [-1, -1, -1, 0, -1, -1],
            [-1, -1, -1, -1, 0, -1],  # E is within 10 m of A, B but absent: no edges
            [-1, -1, -1, -1, -1, -1],
        ]
    )
    torch.testing.assert_close(hop, expected)
    # Degree normalisation: every real agent's column sums to one over all hops.
    columns = graph[0].sum(dim=(0, 1))
    torch.testing.assert_close(columns, torch.tensor([1.0, 1, 1, 1, 1, 0]))
    torch.testing.assert_close(graph[0, 2, 0, 2], torch.tensor(1 / 3))
    # A larger radius links A and C directly.
    wide = neighbour_graph(position, present, real, distance=13.0, max_hop=2)
    assert wide[0, 1, 0, 2] > 0 and wide[0, 2].sum() == 0


@pytest.mark.parametrize("agent_frame", [False, True])
def test_untrained_cv_start_is_constant_velocity(scenes: SceneBatch, agent_frame: bool) -> None:
    """Decoding starts at the mean history velocity with zero output layers, in either frame."""
    grip = model(GripConfig(start_at_cv=True, agent_frame=agent_frame)).eval()
    with torch.no_grad():
        future = grip(*tensors(scenes)).numpy()
    expected = ConstantVelocity().predict(scenes.observation())
    considered = scenes.considered
    np.testing.assert_allclose(future[considered], expected[considered], atol=1e-4)


def test_heading_offset_turns_the_headings_the_model_reads(scenes: SceneBatch) -> None:
    history, mask, category = tensors(scenes)
    # Not started at CV: its zero output layers would hide every input.
    config = dataclasses.replace(VARIANTS["shipped"], start_at_cv=False)
    with torch.no_grad():
        turning = model(config).eval()(history, mask, category)
        plain = model(dataclasses.replace(config, heading_offset=False)).eval()  # same weights
        pre_turned = plain(turn_headings(history, mask), mask, category)
        raw = plain(history, mask, category)
    torch.testing.assert_close(turning, pre_turned, atol=1e-6, rtol=0)
    assert (turning - raw).abs().max() > 1e-3


def test_improved_inputs_turn_with_the_scene(scenes: SceneBatch) -> None:
    """Rotating a scene rotates the displacement and heading inputs and leaves the rest."""
    grip = model(GripConfig(published=False))
    history, mask, category = tensors(scenes)
    angle = torch.full((scenes.batch_size,), 2.0)
    turned_history = rotate_history(history, angle)
    plain = grip.features(history, mask, category, displacement_features(history, mask))
    turned = grip.features(
        turned_history, mask, category, displacement_features(turned_history, mask)
    )  # (B, N, T, C)
    turn = angle[:, None, None]
    torch.testing.assert_close(turned[..., :2], rotate_xy(plain[..., :2], turn), atol=1e-4, rtol=0)
    torch.testing.assert_close(
        turned[..., 2:4], rotate_xy(plain[..., 2:4], turn) * mask[..., None], atol=1e-5, rtol=0
    )
    torch.testing.assert_close(turned[..., 4:], plain[..., 4:])


def test_training_lowers_the_loss(tmp_path: Path, data_dir: Path) -> None:
    """A few steps of the shared loop, GRIP++'s recipe, on real windows."""
    few = load_windows(select_files(data_dir, ["result_9048_3_frame.txt"]))[np.arange(0, 64, 2)]
    held_out = load_windows(select_files(data_dir, ["result_9048_1_frame.txt"]), stride=3)
    config = TrainConfig(
        steps=16,
        batch_size=8,
        schedule="constant",
        lr=1e-3,
        loss="l1",
        target="displacements",
        category_weights=False,
        rotate=False,
        val_every=8,
        checkpoint_every=8,
    )
    published = GripConfig(published=True)
    summary = train("grip", few, held_out, tmp_path / "g.pt", config, published, progress=False)
    assert summary["step"] == 16 and len(summary["history"]) == 2
    state = torch.load(tmp_path / "g.pt.state.pt", weights_only=True)
    batch = WindowSet(few).batch(np.arange(few.batch_size))
    losses = []
    torch.manual_seed(config.seed)
    for weights in (Grip(published).state_dict(), state["model"]):
        grip = Grip(published).eval()
        grip.load_state_dict(weights)
        with torch.no_grad():
            prediction = grip(batch["history"], batch["history_mask"], batch["category"])
        losses.append(float(trajectory_loss(prediction, batch, config, None)))
    assert losses[1] < 0.9 * losses[0]
    assert make_predictor("grip", str(tmp_path / "g.pt")).config == published


@pytest.mark.parametrize("variant", VARIANTS)
def test_checkpoint_round_trip(tmp_path: Path, scenes: SceneBatch, variant: str) -> None:
    config = dataclasses.replace(VARIANTS[variant], hidden=20, channels=16)
    torch.manual_seed(3)
    predictor = GripPredictor(config, test_rotations=2)
    # Non-trivial normalisation statistics, so that the buffers must round-trip too.
    predictor.model.train()
    predictor.model(*tensors(scenes))
    predictor.model.eval()
    path = tmp_path / "grip.pt"
    predictor.save(path)
    loaded = make_predictor("grip", str(path))
    assert isinstance(loaded, GripPredictor) and "grip" in registered_predictors()
    assert loaded.config == config and loaded.test_rotations == 2
    np.testing.assert_array_equal(
        loaded.predict(scenes.observation()), predictor.predict(scenes.observation())
    )
    # One line that names a tensor (the CLI shows an error's first line), not torch's heading.
    fits = r"^checkpoint: weights do not fit grip's model: "
    tensor = r"(size mismatch for|Unexpected key\(s\) in state_dict:) [^\n]+ \(and \d+ more\)$"
    with pytest.raises(ValueError, match=fits + tensor):
        GripPredictor.from_checkpoint({**predictor.checkpoint(), "config": {}})


def test_shipped_weights_beat_constant_velocity(data_dir: Path) -> None:
    """The packaged model loads by name and beats constant velocity.

    The shipped weights were trained on all 53 files, these included, so this checks that the
    package holds working weights; the held-out comparison is benchmarks/accuracy.py's.
    """
    if not GripPredictor.shipped_weights().is_file():
        pytest.fail(f"{GripPredictor.shipped_weights()}: the shipped weights are missing")
    assert GripPredictor.load().config == VARIANTS["shipped"], "not the documented recipe"
    windows = load_windows(select_files(data_dir, VALIDATION_FILES[:2]), stride=2)
    scores = {}
    for name in ("cv", "grip"):
        metrics = DisplacementMetrics()
        prediction = make_predictor(name).predict(windows.observation())
        metrics.update_scenes(prediction, windows)
        scores[name] = metrics.result()
    assert scores["grip"]["WSADE"] < scores["cv"]["WSADE"]
    assert scores["grip"]["WSFDE"] < scores["cv"]["WSFDE"]


def test_highway_weights_are_the_default_on_highway_traffic_and_beat_cv(highway_scores) -> None:
    """The highway-env weights load for highway traffic and beat CV on a fresh episode."""
    shipped = torch.load(GripPredictor.shipped_weights("highway"), weights_only=True)["model"]
    highway = make_predictor("grip", traffic="highway")
    assert all(torch.equal(highway.model.state_dict()[k], v) for k, v in shipped.items())
    assert highway_scores("grip")["ADEv"] < highway_scores("cv")["ADEv"]
    assert highway_scores("grip")["FDEv"] < highway_scores("cv")["FDEv"]


def test_held_out_weights_never_saw_a_held_out_file() -> None:
    """``grip_heldout.pt`` is the held-out run that benchmarks/accuracy.py scores."""
    predictor = make_predictor("grip", "heldout")
    assert predictor.config.start_at_cv
    assert predictor.train_files and not set(predictor.train_files) & set(VALIDATION_FILES)
