"""S2TNet: shapes, masking of padding, permutation equivariance, causal decoding, checkpoints."""

from __future__ import annotations

import copy
import dataclasses
import datetime
import math
import os
import re
import struct
import zipfile

import numpy as np
import pytest
import torch

from s2t_gym.data.apolloscape import load_windows, select_files
from s2t_gym.data.scenes import HEADING, SceneBatch
from s2t_gym.evaluation import evaluate
from s2t_gym.predictors import learned, make_predictor, registered_predictors
from s2t_gym.predictors.constant_velocity import ConstantVelocity
from s2t_gym.predictors.frames import (
    agent_frame,
    constant_velocity,
    heading_offset,
    to_agent,
    turn_headings,
)
from s2t_gym.predictors.s2tnet import (
    MultiHeadAttention,
    S2TNet,
    S2TNetConfig,
    S2TNetPredictor,
    SeparableConvolution,
    TemporalConvolution,
)

torch.set_num_threads(1)

# The ablations of the paper's Table 2, as config changes from the full model (row 8).
ABLATIONS = {
    "1 no SS, no TCN": {"spatial_attention": False, "temporal_convolution": False},
    "2 no SS": {"spatial_attention": False},
    "3 no TCN": {"temporal_convolution": False},
    "4 no TE": {"temporal_encoder": False},
    "5 FC sub-layers": {"sublayer": "fc"},
    "6 coordinates only": {"features": "coordinates"},
    "7 15 m neighbours": {"neighbour_radius": 15.0},
}
# The steps before the network that rewrite its inputs: none, turned headings, joined tracks.
INPUT_STEPS = {
    "headings": {},
    "turned-headings": {"heading_offset": True},
    "joined-tracks": {"heading_offset": True, "join_tracks": 2.0},
}


@pytest.fixture(scope="module")
def scenes(data_dir) -> SceneBatch:
    """Eight real windows with three extra padding slots."""
    windows = load_windows(select_files(data_dir, ["result_9048_1_frame.txt"]))
    chosen = windows[np.arange(0, 24, 3)].compact()
    return chosen.pad_agents(chosen.num_agents + 3)


def random_model(**changes) -> S2TNet:
    """An untrained model whose generator is not zero (so outputs depend on every input)."""
    torch.manual_seed(0)
    return S2TNet(S2TNetConfig(residual_to_cv=False, **changes)).eval()


def inputs(batch: SceneBatch) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    return (
        torch.from_numpy(batch.history.copy()),
        torch.from_numpy(batch.history_mask.copy()),
        torch.from_numpy(batch.category.copy()),
    )


def test_shapes_and_size(scenes):
    model = S2TNet(S2TNetConfig())
    with torch.no_grad():
        out = model.eval()(*inputs(scenes))
    assert out.shape == (scenes.batch_size, scenes.num_agents, 6, 2)
    assert out.dtype == torch.float32
    # The paper's model is small: d_model 32, 6 layers per stack.
    assert 150_000 < sum(p.numel() for p in model.parameters()) < 250_000


def test_untrained_model_is_constant_velocity(scenes):
    predictor = S2TNetPredictor()
    expected = ConstantVelocity().predict(scenes.observation())
    np.testing.assert_allclose(predictor.predict(scenes.observation()), expected, atol=1e-4)


@pytest.mark.parametrize("changes", list(INPUT_STEPS.values()), ids=list(INPUT_STEPS))
def test_padded_slots_never_change_real_agents(scenes, changes):
    model = random_model(**changes)
    history, mask, category = inputs(scenes)
    with torch.no_grad():
        reference = model(history, mask, category)
        padded = ~torch.from_numpy(scenes.agent_mask)
        history[padded] = torch.randn_like(history[padded]) * 100
        category[padded] = 3
        perturbed = model(history, mask, category)
        compact = scenes.compact()
        narrow = model(*inputs(compact))
    real = torch.from_numpy(scenes.agent_mask)
    assert torch.equal(perturbed[real], reference[real])
    # Without the padding slots at all, the same predictions up to float rounding.
    torch.testing.assert_close(narrow, reference[:, : compact.num_agents], atol=1e-4, rtol=0)


@pytest.mark.parametrize("changes", list(INPUT_STEPS.values()), ids=list(INPUT_STEPS))
def test_unobserved_frames_are_ignored(scenes, changes):
    model = random_model(**changes)
    history, mask, category = inputs(scenes)
    with torch.no_grad():
        reference = model(history, mask, category)
        history[~mask] = 55.0
        perturbed = model(history, mask, category)
    assert torch.equal(perturbed, reference)


@pytest.mark.parametrize("changes", list(INPUT_STEPS.values()), ids=list(INPUT_STEPS))
def test_permuting_agent_slots_permutes_outputs(scenes, changes):
    model = random_model(**changes)
    history, mask, category = inputs(scenes)
    order = torch.randperm(scenes.num_agents, generator=torch.Generator().manual_seed(1))
    with torch.no_grad():
        reference = model(history, mask, category)
        permuted = model(history[:, order], mask[:, order], category[:, order])
    torch.testing.assert_close(permuted, reference[:, order], atol=1e-4, rtol=0)


def _turned(batch: SceneBatch, angle: float) -> tuple[torch.Tensor, ...]:
    """Positions, headings and mask of ``batch``, positions turned by ``angle``."""
    history, mask, _ = inputs(batch)
    c, s = math.cos(angle), math.sin(angle)
    xy = history[..., :2] @ torch.tensor([[c, s], [-s, c]])
    return xy, history[..., HEADING] + angle, mask


def test_heading_offset_recovers_the_turn_of_a_heading_frame(scenes):
    # Real positions of the agents seen in every frame; headings replaced by each one's
    # direction of motion, turned by 0.7.
    xy, _, mask = _turned(scenes, 0.0)
    mask = mask & mask.all(dim=2, keepdim=True)
    moved = xy[:, :, -1] - xy[:, :, 0]
    heading = (torch.atan2(moved[..., 1], moved[..., 0]) - 0.7)[:, :, None].expand_as(mask)
    offset = heading_offset(xy, heading, mask)
    moving = (mask[:, :, 0] & (moved.norm(dim=-1) > 2.0)).any(dim=1)
    assert moving.sum() >= 4
    torch.testing.assert_close(offset[moving], torch.full_like(offset[moving], 0.7))
    # No agent moved: no offset, rather than a guess.
    still = xy[:, :, :1].expand_as(xy).contiguous()
    assert torch.equal(heading_offset(still, heading, mask), torch.zeros(len(offset)))


def test_heading_offset_turns_with_the_scene(scenes):
    offset = heading_offset(*_turned(scenes, 0.0))
    turned = heading_offset(*_turned(scenes, 1.1))
    difference = (turned - offset + math.pi) % (2 * math.pi) - math.pi
    torch.testing.assert_close(difference, torch.zeros_like(difference), atol=1e-4, rtol=0)


def test_heading_offset_turns_the_headings_the_model_reads(scenes):
    history, mask, category = inputs(scenes)
    with torch.no_grad():
        turning = random_model(heading_offset=True)(history, mask, category)
        plain = random_model()  # the same weights
        pre_turned = plain(turn_headings(history, mask), mask, category)
        raw = plain(history, mask, category)
    torch.testing.assert_close(turning, pre_turned, atol=1e-6, rtol=0)
    assert (turning - raw).abs().max() > 1e-3


def test_turned_headings_point_where_agents_go(data_dir):
    # The offset comes from the history; the check is on the future, which it never saw.
    windows = load_windows(select_files(data_dir, ["result_9048_1_frame.txt"]))
    history, mask, _ = inputs(windows)
    offset = heading_offset(history[..., :2], history[..., HEADING], mask)
    ahead = torch.from_numpy(windows.future[:, :, -1]) - history[:, :, -1, :2]
    goes = mask[:, :, -1] & torch.from_numpy(windows.future_mask[:, :, -1])
    goes &= ahead.norm(dim=-1) > 3.0
    direction = torch.atan2(ahead[..., 1], ahead[..., 0])[goes]

    def within_20_degrees(heading: torch.Tensor) -> float:
        error = (direction - heading + math.pi) % (2 * math.pi) - math.pi
        return float((error.abs() < math.radians(20)).float().mean())

    raw = history[:, :, -1, HEADING]
    assert goes.sum() > 100
    assert within_20_degrees(raw[goes]) < 0.1
    assert within_20_degrees((raw + offset[:, None])[goes]) > 0.6


def _encoded(model: S2TNet, scenes: SceneBatch):
    history, mask, _ = inputs(scenes)
    index = mask[:, :, -1].nonzero(as_tuple=True)
    _, velocity, _ = constant_velocity(history, mask)
    axis = agent_frame(velocity[index], history[index][:, -1, HEADING])
    memory, key_mask = model.encode(history, mask, index, axis)
    return memory, key_mask, velocity[index], axis


def test_decoder_is_causal(scenes):
    model = random_model()
    with torch.no_grad():
        memory, key_mask, cv, axis = _encoded(model, scenes)
        steps = torch.randn(cv.shape[0], 6, 2)
        reference = model.decode(memory, key_mask, steps, cv, axis)
        later = steps.clone()
        later[:, 4:] += 3.0
        changed = model.decode(memory, key_mask, later, cv, axis)
    assert torch.equal(changed[:, :4], reference[:, :4])
    assert not torch.allclose(changed[:, 4:], reference[:, 4:])


def test_cached_step_decoding_equals_the_parallel_causal_pass(scenes):
    """Inference decodes one position at a time from caches; training runs all positions at
    once under the causal mask. Both give the same outputs."""
    model = random_model()
    with torch.no_grad():
        memory, key_mask, cv, axis = _encoded(model, scenes)
        caches = [{} for _ in model.decoder]
        cv_local, speed = to_agent(cv, axis)[:, None], cv.norm(dim=-1)[:, None, None]
        steps = cv[:, None] + 0.1
        for position in range(6):
            correction = model.decode_step(
                memory, key_mask, steps[:, -1], cv_local, speed, axis, position, caches
            )
            steps = torch.cat([steps, correction[:, None]], dim=1)
        parallel = model.decode(memory, key_mask, steps[:, :-1], cv, axis)
    torch.testing.assert_close(parallel, steps[:, 1:], atol=1e-5, rtol=0)


@pytest.mark.parametrize("sublayer", ["sc", "fc"])
def test_training_pass_matches_inference_without_dropout(scenes, sublayer):
    """With dropout off, the training forward (detached rollout, then one parallel pass with
    gradients) predicts exactly what inference does."""
    model = random_model(sublayer=sublayer, dropout=0.0)
    with torch.no_grad():
        inference = model.eval()(*inputs(scenes))
    training = model.train()(*inputs(scenes))
    assert training.requires_grad
    torch.testing.assert_close(training.detach(), inference, atol=1e-4, rtol=0)


def test_convolutions_equal_torch_convolutions():
    """The frame-window matmuls compute the modules' own Conv1d (padded, or causal)."""
    torch.manual_seed(0)
    config = S2TNetConfig()
    x = torch.randn(3, 5, 6, config.d_model)  # (B, N, T, C)
    tcn = TemporalConvolution(config)
    expected = torch.relu(tcn.conv(x.flatten(0, 1).transpose(1, 2))).transpose(1, 2)
    torch.testing.assert_close(tcn(x), expected.unflatten(0, (3, 5)))
    for causal, padding in ((False, (1, 1)), (True, (2, 0))):
        sc = SeparableConvolution(config, causal=causal)
        y = torch.nn.functional.pad(x[0].transpose(1, 2), padding)
        depthwise = sc.depthwise(y).transpose(1, 2)  # (N, T, C)
        expected = sc.project(torch.relu(sc.expand(depthwise)))
        torch.testing.assert_close(sc(x[0]), expected)


def test_encoder_runs_once_per_prediction(scenes):
    model = random_model()
    calls = []
    model.spatio_temporal[0].register_forward_hook(lambda *_: calls.append(1))
    model.temporal_encoder[0].register_forward_hook(lambda *_: calls.append(2))
    with torch.no_grad():
        model(*inputs(scenes))
    assert calls == [1, 2]


@pytest.mark.parametrize("name", sorted(ABLATIONS))
def test_ablation_configs_run_and_change_the_model(scenes, name):
    config = S2TNetConfig(**ABLATIONS[name])
    model = S2TNet(config).eval()
    with torch.no_grad():
        out = model(*inputs(scenes))
    assert out.shape == (scenes.batch_size, scenes.num_agents, 6, 2)
    assert torch.isfinite(out).all()
    full = S2TNet(S2TNetConfig())
    changed_structure = sum(p.numel() for p in model.parameters()) != sum(
        p.numel() for p in full.parameters()
    )
    assert changed_structure or config.neighbour_radius > 0


def test_neighbour_radius_cuts_far_agents_off(scenes):
    """With a 15 m limit, an agent 1 km away cannot influence the others; without, it does."""
    history, mask, category = inputs(scenes)
    far = 1  # slot 1 of scene 0, moved far away and then changed
    history[0, far, :, :2] += 1000.0
    for radius, influences in ((15.0, False), (0.0, True)):
        model = random_model(neighbour_radius=radius)
        with torch.no_grad():
            reference = model(history, mask, category)
            changed = history.clone()
            changed[0, far, :, 2:5] += 2.0
            out = model(changed, mask, category)
        others = torch.ones(scenes.num_agents, dtype=torch.bool)
        others[far] = False
        assert torch.equal(out[0, others], reference[0, others]) != influences


def test_config_rejects_bad_values():
    with pytest.raises(ValueError, match="sublayer"):
        S2TNetConfig(sublayer="conv")
    with pytest.raises(ValueError, match="multiple of heads"):
        S2TNetConfig(d_model=30, heads=4)
    with pytest.raises(ValueError, match="join_tracks"):
        S2TNetConfig(join_tracks=-1.0)
    with pytest.raises(ValueError, match="history"):
        S2TNet(S2TNetConfig())(torch.zeros(1, 2, 5, 6), torch.ones(1, 2, 5, dtype=torch.bool), None)


def test_checkpoint_round_trip(tmp_path, scenes):
    config = S2TNetConfig(features="coordinates", residual_to_cv=False)
    torch.manual_seed(3)
    predictor = S2TNetPredictor(config, test_rotations=2)
    path = tmp_path / "model.pt"
    predictor.save(path)
    loaded = make_predictor("s2tnet", str(path))
    assert loaded.config == config and loaded.test_rotations == 2
    np.testing.assert_array_equal(
        loaded.predict(scenes.observation()), predictor.predict(scenes.observation())
    )
    data = torch.load(path, weights_only=True)
    assert data["predictor"] == "s2tnet" and data["config"] == dataclasses.asdict(config)


def test_bad_checkpoints_are_clear_errors(tmp_path, monkeypatch):
    assert "s2tnet" in registered_predictors()
    with pytest.raises(FileNotFoundError, match="no such checkpoint"):
        S2TNetPredictor.load(tmp_path / "missing.pt")
    wrong = tmp_path / "wrong.pt"
    torch.save({"predictor": "grip", "config": {}, "model": {}}, wrong)
    with pytest.raises(ValueError, match="expected 's2tnet'"):
        S2TNetPredictor.load(wrong)
    unknown = tmp_path / "unknown.pt"
    torch.save({"predictor": "s2tnet", "config": {"d_modle": 32}, "model": {}}, unknown)
    with pytest.raises(ValueError, match="d_modle"):
        S2TNetPredictor.load(unknown)
    good = S2TNetPredictor().checkpoint()
    broken = {
        "d_model='x'": ({**good, "config": {"d_model": "x"}}, "S2TNetConfig.d_model: expected int"),
        "heads=0": ({**good, "config": {"heads": 0}}, "S2TNetConfig.heads: expected at least 1"),
        "model=1": ({**good, "model": 1}, "'model' is not a state dict"),
        "rotations='2'": (
            {**good, "test_rotations": "2"},
            "test_rotations must be an integer >= 1",
        ),
        "rotations=0": ({**good, "test_rotations": 0}, "test_rotations must be an integer >= 1"),
        "a training state": ({**good, "optimizer": {}}, "a training state, the raw weights"),
    }
    for case, (checkpoint, message) in broken.items():
        path = tmp_path / f"{case}.pt"
        torch.save(checkpoint, path)
        with pytest.raises(ValueError, match=f"{re.escape(str(path))}: .*{message}"):
            S2TNetPredictor.load(path)
    monkeypatch.setattr(learned, "WEIGHTS_DIR", tmp_path)
    with pytest.raises(FileNotFoundError, match="s2t-gym train --predictor s2tnet"):
        S2TNetPredictor.load()


def test_model_settings_are_read_as_their_fields_types():
    from s2t_gym.cli.train import parse_model_settings

    config = parse_model_settings(S2TNetPredictor, ["temporal_encoder=false", "dropout=0"])
    assert config.temporal_encoder is False and config.dropout == 0.0
    numpy_values = {
        "d_model": np.int64(16),
        "dropout": np.float32(0.25),
        "agent_frame": np.bool_(0),
    }
    read = learned.config_from_dict(S2TNetConfig, numpy_values)
    assert (read.d_model, read.dropout, read.agent_frame) == (16, 0.25, False)
    assert type(read.d_model) is int and type(read.agent_frame) is bool
    assert parse_model_settings(S2TNetPredictor, ["agent_frame=True"]).agent_frame is True
    for setting, message in (
        ("agent_frame=no", "S2TNetConfig.agent_frame: expected bool, got 'no'"),
        ("d_model=abc", "S2TNetConfig.d_model: expected int, got 'abc'"),
        ("heads=0", "S2TNetConfig.heads: expected at least 1, got 0"),
        ("spatio_temporal_layers=-1", "spatio_temporal_layers: expected at least 1, got -1"),
        ("position_scale=0", "S2TNetConfig.position_scale: expected > 0, got 0.0"),
    ):
        with pytest.raises(ValueError, match=message):
            parse_model_settings(S2TNetPredictor, [setting])


def test_compiled_predictions_equal_eager_ones(scenes):
    """Compiled inference changes the speed, not the predictions nor the checkpoint.

    A backend that runs the captured graphs as they are takes seconds, not inductor's
    minutes; inductor's kernels are compared with eager by the slow test below and in
    ``benchmarks/s2tnet_speed.py``.
    """
    graphs = []

    def run_as_captured(graph, example_inputs):
        graphs.append(graph)
        return graph.forward

    config = S2TNetConfig(
        d_model=8, heads=2, ffn_dim=8, residual_to_cv=False,
        spatio_temporal_layers=1, temporal_encoder_layers=1, decoder_layers=1,
    )  # fmt: skip
    torch.manual_seed(4)
    eager = S2TNetPredictor(config, test_rotations=2)
    compiled = S2TNetPredictor(config, eager.model, test_rotations=2)
    compiled.compile(backend=run_as_captured)
    observation = scenes.observation()
    np.testing.assert_allclose(compiled.predict(observation), eager.predict(observation), atol=1e-4)
    assert graphs, "the compiled predictor did not run through torch.compile"
    assert compiled.checkpoint()["model"].keys() == eager.model.state_dict().keys()


@pytest.mark.slow
def test_inductor_kernels_predict_what_eager_does(scenes):
    """Inductor's own C++ kernels for the held-out weights (about 2 minutes of compiling on
    2 cores: ``make test-all`` runs it)."""
    eager = make_predictor("s2tnet", "heldout")
    compiled = S2TNetPredictor(eager.config, copy.deepcopy(eager.model), 2).compile()
    observation = scenes.observation()
    np.testing.assert_allclose(compiled.predict(observation), eager.predict(observation), atol=1e-4)


def test_written_out_attention_equals_the_fused_kernel():
    """Under torch.compile attention is written out as products and a softmax: the same
    result as the fused kernel, with boolean, additive and causal masks."""
    torch.manual_seed(5)
    config = S2TNetConfig(d_model=8, heads=2)
    attention = MultiHeadAttention(config)
    compiled = torch.compile(attention, backend=lambda graph, _: graph.forward, dynamic=True)
    x = torch.randn(3, 5, 8)
    allowed = torch.rand(3, 1, 5, 5) > 0.4
    allowed |= torch.eye(5, dtype=torch.bool)
    additive = torch.zeros(allowed.shape).masked_fill(~allowed, -math.inf)
    for mask, causal in ((None, True), (allowed, False), (additive, False), (None, False)):
        torch.testing.assert_close(
            compiled(x, mask=mask, causal=causal), attention(x, mask=mask, causal=causal)
        )


def test_rotation_averaging_keeps_an_equivariant_model(scenes):
    """Constant velocity turns with the scene, so averaging over rotations changes nothing."""
    predictor = S2TNetPredictor(test_rotations=4)
    expected = ConstantVelocity().predict(scenes.observation())
    np.testing.assert_allclose(predictor.predict(scenes.observation()), expected, atol=1e-3)


@pytest.mark.parametrize("weights", ["apolloscape", "heldout"])
def test_shipped_weights_beat_constant_velocity(data_dir, weights):
    """Both packaged models beat constant velocity on a file of the validation split: one
    the held-out weights never saw, the other a file the apolloscape weights learned."""
    if not S2TNetPredictor.shipped_weights(weights).is_file():
        pytest.fail(f"{S2TNetPredictor.shipped_weights(weights)}: the shipped weights are missing")
    from s2t_gym.data.splits import VALIDATION_FILES
    from s2t_gym.metrics import DisplacementMetrics

    predictor = make_predictor("s2tnet", weights)
    assert weights == "apolloscape" or not set(VALIDATION_FILES) & set(predictor.train_files)
    windows = load_windows(select_files(data_dir, VALIDATION_FILES[:1]), stride=2)
    scores = {}
    for name, model in (("cv", make_predictor("cv")), ("s2tnet", predictor)):
        metrics = DisplacementMetrics()
        metrics.update_scenes(model.predict(windows.observation()), windows)
        scores[name] = metrics.result()
    assert scores["s2tnet"]["WSADE"] < scores["cv"]["WSADE"]
    assert scores["s2tnet"]["WSFDE"] < scores["cv"]["WSFDE"]


def test_shipped_weights_by_name(tmp_path, monkeypatch):
    assert {"apolloscape", "heldout"} <= set(S2TNetPredictor.shipped_datasets())
    by_name = make_predictor("s2tnet", "heldout")
    saved = torch.load(S2TNetPredictor.shipped_weights("heldout"), weights_only=True)
    for key, value in saved["model"].items():
        torch.testing.assert_close(by_name.model.state_dict()[key], value, rtol=0, atol=0)
    with pytest.raises(FileNotFoundError, match="shipped: .*apolloscape"):
        make_predictor("s2tnet", "no_such_weights")
    # A file of that name in the working directory wins over the shipped weights.
    monkeypatch.chdir(tmp_path)
    (tmp_path / "heldout").write_text("not a checkpoint")
    with pytest.raises(ValueError, match="heldout: cannot read the checkpoint: it is not a torch"):
        make_predictor("s2tnet", "heldout")


def test_a_checkpoint_with_python_objects_is_refused_plainly(tmp_path):
    """Only tensors and plain values are loaded; the error says so instead of torch's advice
    to load the file unsafely."""
    path = tmp_path / "objects.pt"
    torch.save({"predictor": "s2tnet", "model": {}, "when": datetime.date(2026, 1, 1)}, path)
    with pytest.raises(ValueError, match="objects.pt: .*Python objects besides tensors") as error:
        make_predictor("s2tnet", str(path))
    assert "weights_only" not in str(error.value)


def test_a_zip_that_is_no_torch_archive_is_called_damaged(tmp_path):
    path = tmp_path / "other.pt"
    with zipfile.ZipFile(path, "w") as archive:
        archive.writestr("notes.txt", "not a checkpoint")
    with pytest.raises(ValueError, match=r"other\.pt: cannot read the checkpoint: it is damaged"):
        make_predictor("s2tnet", str(path))


def test_a_checkpoint_with_a_flipped_byte_is_called_damaged(tmp_path):
    path = tmp_path / "flipped.pt"
    S2TNetPredictor.load("heldout").save(path)
    with zipfile.ZipFile(path) as archive:
        tensors = [info for info in archive.infolist() if "/data/" in info.filename]
        largest = max(tensors, key=lambda info: info.file_size)  # a weight matrix's bytes
    raw = bytearray(path.read_bytes())
    # The entry's data follows its 30-byte local header, name and extra field.
    name_length, extra_length = struct.unpack("<HH", raw[largest.header_offset + 26 :][:4])
    start = largest.header_offset + 30 + name_length + extra_length
    raw[start + largest.file_size // 2] ^= 0xFF  # one weight's byte: torch alone loads it
    path.write_bytes(bytes(raw))
    with pytest.raises(ValueError, match=rf"it is damaged .*{largest.filename} fails its checksum"):
        make_predictor("s2tnet", str(path))


def test_a_failed_checkpoint_write_keeps_the_old_file(tmp_path):
    """save_checkpoint replaces the file whole or not at all, with a plain file's mode."""

    class Unsaveable:
        def __reduce__(self):
            raise RuntimeError("refuses to be pickled")

    path = tmp_path / "m.pt"
    previous = os.umask(0o022)
    try:
        learned.save_checkpoint(path, {"step": 1})
        with pytest.raises(RuntimeError, match="refuses to be pickled"):
            learned.save_checkpoint(path, {"step": 2, "unsaveable": Unsaveable()})
    finally:
        os.umask(previous)
    assert torch.load(path, weights_only=True) == {"step": 1}
    assert path.stat().st_mode & 0o777 == 0o644
    assert [p.name for p in tmp_path.iterdir()] == ["m.pt"]


def test_shipped_weights_are_the_documented_recipe() -> None:
    """benchmarks/RESULTS.md's S2TNet recipe: the default model, headings turned back,
    broken tracks joined within 2 m."""
    for name in ("apolloscape", "heldout"):
        predictor = make_predictor("s2tnet", name)
        assert predictor.config == S2TNetConfig(heading_offset=True, join_tracks=2.0), name
        assert predictor.test_rotations == 2, name


def test_held_out_weights_never_saw_a_held_out_file() -> None:
    """``s2tnet_heldout.pt`` is the held-out run that benchmarks/accuracy.py scores."""
    from s2t_gym.data.splits import VALIDATION_FILES

    predictor = make_predictor("s2tnet", "heldout")
    assert len(predictor.train_files) == 45
    assert not set(predictor.train_files) & set(VALIDATION_FILES)


def _same_weights(predictor, dataset):
    saved = torch.load(S2TNetPredictor.shipped_weights(dataset), weights_only=True)["model"]
    return all(torch.equal(predictor.model.state_dict()[k], v) for k, v in saved.items())


def test_default_weights_follow_the_traffic():
    """Without a checkpoint, highway traffic gets the highway weights, ApolloScape its own."""
    from s2t_gym.data.highway import make_highway_env
    from s2t_gym.wrappers import PredictiveFeatureWrapper

    assert _same_weights(make_predictor("s2tnet"), "apolloscape")
    assert _same_weights(make_predictor("s2tnet", traffic="highway"), "highway")
    assert not _same_weights(make_predictor("s2tnet", traffic="highway"), "apolloscape")
    assert _same_weights(make_predictor("s2tnet", "apolloscape", traffic="highway"), "apolloscape")
    wrapper = PredictiveFeatureWrapper(make_highway_env("highway-fast-v0"), "s2tnet")
    assert _same_weights(wrapper.predictor, "highway")
    with pytest.warns(UserWarning, match="no s2tnet weights trained on 'roundabout'"):
        assert _same_weights(make_predictor("s2tnet", traffic="roundabout"), "apolloscape")


def test_highway_weights_beat_constant_velocity_on_simulated_traffic(highway_scores):
    """The highway-env weights (the default there) beat CV on a fresh highway-fast episode."""
    assert highway_scores("s2tnet")["ADEv"] < highway_scores("cv")["ADEv"]


def test_mixed_highway_weights_beat_constant_velocity_on_a_roundabout():
    """``highway-mix`` learned roundabout traffic too: it beats CV on fresh roundabout
    episodes (seeds it never saw), where the highway-fast weights are warned about."""
    run = {"source": "highway", "scenario": "roundabout-v0", "episodes": 3, "seed": 4321}
    cv = evaluate("cv", progress=False, **run).result()["ADEv"]
    mixed = evaluate(make_predictor("s2tnet", "highway-mix"), progress=False, **run).result()
    assert mixed["ADEv"] < cv
