"""The training loop: schedule, augmentation, loss, learning, checkpoints, resume, DDP, CLI."""

from __future__ import annotations

import math
import os
import re
import signal
import socket

import numpy as np
import pytest
import torch
import torch.distributed as dist
import torch.multiprocessing as mp

import s2t_gym.training.loop
import s2t_gym.training.runtime
from s2t_gym.cli import build_parser, main
from s2t_gym.cli.train import train_config
from s2t_gym.data.apolloscape import load_windows, select_files
from s2t_gym.data.scenes import HEADING, SceneBatch
from s2t_gym.data.splits import VALIDATION_FILES
from s2t_gym.predictors import make_predictor
from s2t_gym.predictors.s2tnet import S2TNet, S2TNetConfig
from s2t_gym.training import (
    SELECTION_KEY,
    Recipe,
    TrainConfig,
    WindowSet,
    augmented,
    category_weights,
    drop_agents,
    make_optimizer,
    noam_rate,
    optimizer_step,
    rotate_scenes,
    train,
    trajectory_loss,
    update_average,
)

torch.set_num_threads(1)
SMALL = S2TNetConfig(spatio_temporal_layers=1, temporal_encoder_layers=1, decoder_layers=1)
FAST = {"batch_size": 8, "warmup": 20, "lr_scale": 0.3, "checkpoint_every": 2, "val_every": 4}


@pytest.fixture(scope="module")
def windows(data_dir) -> SceneBatch:
    return load_windows(select_files(data_dir, ["result_9048_3_frame.txt"]))


@pytest.fixture(scope="module")
def held_out(data_dir) -> SceneBatch:
    return load_windows(select_files(data_dir, ["result_9048_1_frame.txt"]), stride=3)


def test_noam_schedule_warms_up_then_decays():
    config = TrainConfig(steps=100, warmup=10, decay_steps=20)
    rates = [noam_rate(s, config, 32) for s in range(100)]
    peak = 32**-0.5 * 10**-0.5
    assert math.isclose(rates[9], peak) and max(rates) == rates[9]
    assert all(a < b for a, b in zip(rates[:9], rates[1:10], strict=True))
    assert math.isclose(rates[50], 32**-0.5 * 51**-0.5)
    assert math.isclose(rates[90], 32**-0.5 * 91**-0.5 * 10 / 20) and rates[99] < rates[90]


def distances(points: torch.Tensor) -> torch.Tensor:
    """(P, 2) -> (P, P) distances between every pair of points."""
    return (points[:, None] - points[None]).norm(dim=-1)


def test_augmentation_is_a_true_rotation(windows):
    batch = WindowSet(windows[np.arange(16)]).batch(np.arange(16))
    turned = rotate_scenes(batch, torch.Generator().manual_seed(0))
    mask = batch["history_mask"]
    for b in range(4):
        xy, new = batch["history"][b, :, :, :2][mask[b]], turned["history"][b, :, :, :2][mask[b]]
        # Distances between every pair of points (so speeds too) are preserved...
        torch.testing.assert_close(distances(new), distances(xy), atol=1e-3, rtol=0)
        # ...and it is one rotation, not a reflection: the same angle for points and headings.
        angle = torch.atan2(new[:, 1], new[:, 0]) - torch.atan2(xy[:, 1], xy[:, 0])
        far = xy.norm(dim=-1) > 1.0
        turn = torch.remainder(angle[far] - angle[far][0] + math.pi, 2 * math.pi) - math.pi
        assert turn.abs().max() < 1e-3
        heading = (
            turned["history"][b, :, :, HEADING][mask[b]]
            - batch["history"][b, :, :, HEADING][mask[b]]
        )
        assert torch.allclose(torch.cos(heading), torch.cos(angle[far][0]), atol=1e-4)
        future = batch["future"][b][batch["future_mask"][b]]
        turned_future = turned["future"][b][batch["future_mask"][b]]
        torch.testing.assert_close(
            turned_future.norm(dim=-1), future.norm(dim=-1), atol=1e-3, rtol=0
        )
    assert not torch.equal(turned["history"], batch["history"])
    # The input is left untouched.
    assert torch.equal(
        batch["history"], WindowSet(windows[np.arange(16)]).batch(np.arange(16))["history"]
    )


def test_right_angle_augmentation_turns_by_multiples_of_90_degrees(windows):
    batch = WindowSet(windows[np.arange(32)]).batch(np.arange(32))
    turned = rotate_scenes(batch, torch.Generator().manual_seed(0), step_degrees=90.0)
    mask = batch["history_mask"]
    xy, new = batch["history"][..., :2][mask], turned["history"][..., :2][mask]
    far = xy.norm(dim=-1) > 1.0
    angle = torch.atan2(new[far, 1], new[far, 0]) - torch.atan2(xy[far, 1], xy[far, 0])
    quarter_turns = torch.remainder(angle, 2 * math.pi) / (math.pi / 2)
    torch.testing.assert_close(quarter_turns, quarter_turns.round(), atol=1e-3, rtol=0)
    seen = {int(q) % 4 for q in quarter_turns.round()}
    assert len(seen) > 1, "every scene turned by the same angle"
    with pytest.raises(ValueError, match="rotation_step"):
        TrainConfig(rotation_step=-90.0)
    with pytest.raises(ValueError, match="does not divide 360"):
        TrainConfig(rotation_step=100.0)
    with pytest.raises(ValueError, match="rotate is False"):
        TrainConfig(rotation_step=90.0, rotate=False)
    # A jitter keeps every turn within its range of a right angle, and not on it.
    jittered = rotate_scenes(batch, torch.Generator().manual_seed(0), 90.0, jitter_degrees=10.0)
    new = jittered["history"][..., :2][mask]
    angle = torch.atan2(new[far, 1], new[far, 0]) - torch.atan2(xy[far, 1], xy[far, 0])
    off = torch.remainder(angle + math.pi / 4, math.pi / 2) - math.pi / 4  # from the nearest
    assert off.abs().max() <= math.radians(10.0) + 1e-3
    assert off.abs().max() > math.radians(1.0)
    # No jitter draws nothing more, so recipes from before the setting repeat their batches.
    turns_only, unjittered = torch.Generator().manual_seed(0), torch.Generator().manual_seed(0)
    torch.randint(4, (32,), generator=turns_only)
    rotate_scenes(batch, unjittered, 90.0, jitter_degrees=0.0)
    assert torch.equal(unjittered.get_state(), turns_only.get_state())
    with pytest.raises(ValueError, match="needs rotation_step"):
        TrainConfig(rotation_jitter=10.0)
    with pytest.raises(ValueError, match="rotation_jitter"):
        TrainConfig(rotation_step=90.0, rotation_jitter=-1.0)


def test_training_turns_scenes_by_the_configured_step(tmp_path, windows):
    """A 360-degree step turns by nothing: the same weights as no rotation at all."""
    few = windows[np.arange(0, 32, 2)]
    recipe = {"steps": 2, "batch_size": 16, "warmup": 1, "lr_scale": 0.1, "val_every": 2}
    weights = {}
    for name, turning in {
        "none": {"rotate": False},
        "full_turns": {"rotation_step": 360.0},
        "any_angle": {},
    }.items():
        config = TrainConfig(**recipe, **turning)
        summary = train("s2tnet", few, None, tmp_path / f"{name}.pt", config, SMALL, progress=False)
        weights[name] = summary["model"].state_dict()
    assert _weights_equal(weights["full_turns"], weights["none"])
    assert not _weights_equal(weights["any_angle"], weights["none"])


def test_dropped_agents_become_padding_the_others_do_not_see(windows):
    batch = WindowSet(windows[np.arange(8)]).batch(np.arange(8))
    dropped = drop_agents(batch, torch.Generator().manual_seed(0), share=0.3)
    real = batch["history_mask"].any(-1)  # (B, N)
    kept = dropped["history_mask"].any(-1)
    removed = real & ~kept
    assert 0.2 < removed.sum() / real.sum() < 0.4
    assert not dropped["future_mask"][removed].any() and not dropped["history"][removed].any()
    assert (dropped["category"][removed] == 0).all()
    for key in batch:
        assert torch.equal(dropped[key][kept], batch[key][kept])
        assert not dropped[key][removed].any(), key
    # The kept agents are predicted as if the removed ones had never been in the scene.
    model = make_predictor("s2tnet", checkpoint="heldout").model.eval()
    with torch.no_grad():
        holes = model(dropped["history"], dropped["history_mask"], dropped["category"])
        for b in range(8):
            keep = kept[b].nonzero()[:, 0]
            alone = model(
                batch["history"][b : b + 1, keep],
                batch["history_mask"][b : b + 1, keep],
                batch["category"][b : b + 1, keep],
            )
            torch.testing.assert_close(alone[0], holes[b, keep], atol=1e-4, rtol=0)
    # GRIP++'s graph weights are tied to slots, so it cannot be compared with a compacted
    # scene; instead, whatever the holes hold never reaches the kept agents.
    grip = make_predictor("grip", checkpoint="heldout").model.eval()
    noisy = dropped["history"].clone()
    noisy[removed] = torch.randn(noisy[removed].shape, generator=torch.Generator().manual_seed(1))
    with torch.no_grad():
        clean = grip(dropped["history"], dropped["history_mask"], dropped["category"])
        filled = grip(noisy, dropped["history_mask"], dropped["category"])
    torch.testing.assert_close(filled[kept], clean[kept])
    with pytest.raises(ValueError, match="agent_dropout"):
        TrainConfig(agent_dropout=1.0)


def test_training_removes_agents_when_asked(tmp_path, windows):
    few = windows[np.arange(0, 32, 2)]
    recipe = {"steps": 2, "batch_size": 16, "warmup": 1, "lr_scale": 0.1, "val_every": 2}
    weights = {}
    for share in (0.0, 0.5):
        config = TrainConfig(**recipe, agent_dropout=share)
        summary = train(
            "s2tnet", few, None, tmp_path / f"{share}.pt", config, SMALL, progress=False
        )
        weights[share] = summary["model"].state_dict()
    assert not _weights_equal(weights[0.5], weights[0.0])


def test_category_weights_follow_the_metric(windows):
    weights = category_weights(windows)
    scored = windows.future_mask & windows.considered[:, :, None]
    types = windows.future_category[scored]
    assert weights[5] == 0 and weights[0] == 0
    assert math.isclose(float(weights[torch.from_numpy(types)].mean()), 1.0, rel_tol=1e-5)
    share_p = float(weights[3] * (types == 3).sum())
    share_v = float(weights[1] * (types == 1).sum() + weights[2] * (types == 2).sum())
    assert math.isclose(share_p / share_v, 0.58 / 0.20, rel_tol=1e-4)


@pytest.mark.parametrize("target", ["positions", "displacements"])
@pytest.mark.parametrize("loss", ["l2", "mse", "l1"])
def test_loss_ignores_unscored_points(windows, loss, target):
    batch = WindowSet(windows[np.arange(8)]).batch(np.arange(8))
    config = TrainConfig(loss=loss, target=target)
    noise = torch.randn(batch["future"].shape, generator=torch.Generator().manual_seed(0))
    prediction = batch["future"] + noise
    reference = trajectory_loss(prediction, batch, config, None)
    unscored = ~(batch["future_mask"] & batch["history_mask"][:, :, -1:])
    if target == "displacements":
        # A point's step also uses the point before it: only perturb where neither counts.
        unscored = unscored & torch.cat([unscored[:, :, 1:], unscored[:, :, -1:]], dim=2)
    moved = prediction + 40.0 * unscored[..., None]
    assert torch.equal(trajectory_loss(moved, batch, config, None), reference)
    assert trajectory_loss(batch["future"], batch, config, None) < 1e-3
    assert reference > 0.5


def test_displacement_loss_is_the_mean_over_the_steps_it_scores():
    """A future point missing at frame 2 leaves 4 known steps (frames 0, 1, 4, 5)."""
    future = torch.arange(12, dtype=torch.float32).reshape(1, 1, 6, 2)
    batch = {
        "history": torch.zeros(1, 1, 6, 6),
        "history_mask": torch.ones(1, 1, 6, dtype=torch.bool),
        "future": future,
        "future_mask": torch.tensor([[[True, True, False, True, True, True]]]),
        "future_category": torch.ones(1, 1, 6, dtype=torch.long),
    }
    # Every predicted step is 1 m longer in x than the true one.
    ahead = torch.zeros(1, 1, 6, 2)
    ahead[..., 0] = torch.arange(1, 7, dtype=torch.float32)
    config = TrainConfig(loss="l1", target="displacements")
    assert float(trajectory_loss(future + ahead, batch, config, None)) == 1.0


def test_training_batch_is_augmented_only_as_the_recipe_says(windows):
    batch = WindowSet(windows[np.arange(8)]).batch(np.arange(8))
    plain = augmented(batch, torch.Generator(), TrainConfig(rotate=False))
    assert all(torch.equal(plain[k], batch[k]) for k in batch)
    config = TrainConfig(rotation_step=90, rotation_jitter=10, agent_dropout=0.5)
    both = augmented(batch, torch.Generator().manual_seed(0), config)
    generator = torch.Generator().manual_seed(0)
    expected = drop_agents(rotate_scenes(batch, generator, 90, 10), generator, 0.5)
    assert all(torch.equal(both[k], expected[k]) for k in batch)
    assert not torch.equal(both["history_mask"], batch["history_mask"])


@pytest.mark.parametrize("grad_clip", [0.0, 1e-3])
def test_optimizer_step_clips_gradients_only_when_asked(windows, grad_clip):
    batch = WindowSet(windows[np.arange(8)]).batch(np.arange(8))
    config = TrainConfig(grad_clip=grad_clip)
    torch.manual_seed(0)
    model = S2TNet(SMALL)
    before = [p.detach().clone() for p in model.parameters()]
    loss = optimizer_step(model, make_optimizer(model, config), batch, config, None, 1e-3)
    norm = torch.linalg.vector_norm(torch.stack([p.grad.norm() for p in model.parameters()]))
    assert loss > 0
    assert (norm <= 1e-3 * 1.0001) == (grad_clip > 0)
    assert any(not torch.equal(a, b) for a, b in zip(before, model.parameters(), strict=True))


def _weights_equal(a: dict, b: dict) -> bool:
    return a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)


def test_training_lowers_the_loss_and_writes_loadable_checkpoints(tmp_path, windows, held_out):
    from s2t_gym.predictors.s2tnet import S2TNet

    few = windows[np.arange(0, 64, 2)]
    config = TrainConfig(
        steps=40,
        batch_size=32,
        warmup=10,
        lr_scale=0.1,
        rotate=False,
        val_every=10,
        checkpoint_every=10,
    )
    summary = train(
        "s2tnet",
        few,
        held_out,
        tmp_path / "m.pt",
        config,
        SMALL,
        progress=False,
        log_dir=tmp_path / "logs",
    )
    assert summary["step"] == 40 and len(summary["history"]) == 4
    predictor = make_predictor("s2tnet", str(tmp_path / "m.pt"))
    assert predictor.config == SMALL
    assert predictor.train_files == ["result_9048_3_frame.txt"]
    assert predictor.test_rotations == predictor.default_test_rotations
    state = torch.load(tmp_path / "m.pt.state.pt", weights_only=True)
    assert state["step"] == 40 and state["optimizer"]["state"]
    assert any(f.startswith("events.out.tfevents") for f in os.listdir(tmp_path / "logs"))
    # The loss on the training windows, before and after (the model starts at CV).
    batch = WindowSet(few).batch(np.arange(few.batch_size))
    torch.manual_seed(config.seed)
    losses = []
    for weights in (S2TNet(SMALL).state_dict(), state["model"]):
        model = S2TNet(SMALL).eval()
        model.load_state_dict(weights)
        with torch.no_grad():
            prediction = model(batch["history"], batch["history_mask"], batch["category"])
        losses.append(float(trajectory_loss(prediction, batch, config, None)))
    assert losses[1] < 0.95 * losses[0]
    # The published model is the best validated one.
    best = min(summary["history"], key=lambda h: h["WSADE"])
    assert torch.load(tmp_path / "m.pt", weights_only=True)["step"] == best["step"]


@pytest.mark.parametrize("warmup", [2, 10])
def test_weight_average_rises_to_its_decay(warmup):
    config = TrainConfig(ema_decay=0.9, ema_warmup=warmup)
    model = torch.nn.Linear(1, 1, bias=False)
    average = torch.nn.Linear(1, 1, bias=False)
    values = [float(v) for v in range(1, 101)]
    average.weight.data.fill_(0.0)
    expected = 0.0
    for step, value in enumerate(values):
        model.weight.data.fill_(value)
        update_average(average, model, step, config)
        decay = min(0.9, (1 + step) / (warmup + step))
        expected = decay * expected + (1 - decay) * value
        if warmup == 2 and decay < 0.9:
            # Until the decay is reached, the plain mean of the start (0) and every step so far.
            assert math.isclose(expected, sum(values[: step + 1]) / (step + 2))
        assert math.isclose(float(average.weight), expected, rel_tol=1e-6)
    assert (1 + 99) / (warmup + 99) > 0.9  # the decay was reached
    with pytest.raises(ValueError, match="ema_warmup"):
        TrainConfig(ema_decay=0.9, ema_warmup=1)


def test_weight_average_from_a_later_step_is_the_mean_of_the_weights_since():
    config = TrainConfig(ema_decay=0.9999, ema_warmup=2, ema_start=50)
    model = torch.nn.Linear(1, 1, bias=False)
    average = torch.nn.Linear(1, 1, bias=False)
    values = [float(v) ** 2 for v in range(1, 101)]
    for step, value in enumerate(values):
        model.weight.data.fill_(value)
        update_average(average, model, step, config)
        if step < 50:
            assert float(average.weight) == value  # follows the model
        else:
            # The weights of step 49 (where the average stood) and of every step since.
            assert math.isclose(
                float(average.weight), sum(values[49 : step + 1]) / (step - 48), rel_tol=1e-6
            )
    with pytest.raises(ValueError, match="ema_start"):
        TrainConfig(ema_start=-1)


def test_resume_gives_the_same_state_as_an_uninterrupted_run(tmp_path, windows):
    # Lengthened, with a final decay that starts after the steps already taken.
    config = TrainConfig(steps=6, decay_steps=2, ema_decay=0.9, **FAST)
    train("s2tnet", windows, None, tmp_path / "a.pt", config, SMALL, progress=False)
    first = TrainConfig(steps=3, ema_decay=0.9, **FAST)
    earlier = train("s2tnet", windows, None, tmp_path / "b.pt", first, SMALL, progress=False)
    later = train(
        "s2tnet", windows, None, tmp_path / "b.pt", config, SMALL, resume=True, progress=False
    )
    # The run's time counts both calls (the first up to its last saved state).
    before = later["train_seconds"] - later["seconds"]
    assert 0.5 * earlier["train_seconds"] < before <= earlier["train_seconds"]
    a = torch.load(tmp_path / "a.pt.state.pt", weights_only=True)
    b = torch.load(tmp_path / "b.pt.state.pt", weights_only=True)
    assert a["step"] == b["step"] == 6
    assert _weights_equal(a["model"], b["model"]) and _weights_equal(a["ema"], b["ema"])
    assert _weights_equal(a["optimizer"]["state"][0], b["optimizer"]["state"][0])


def test_weight_decay_shrinks_the_weights(tmp_path, windows):
    norms = {}
    for decay in (0.0, 0.5):
        config = TrainConfig(steps=3, weight_decay=decay, **FAST)
        out = tmp_path / f"wd{decay}.pt"
        train("s2tnet", windows, None, out, config, SMALL, progress=False)
        state = torch.load(f"{out}.state.pt", weights_only=True)
        assert state["optimizer"]["param_groups"][0]["weight_decay"] == decay
        norms[decay] = sum(float(w.norm() ** 2) for w in state["model"].values())
    assert norms[0.5] < norms[0.0]
    with pytest.raises(ValueError, match="weight_decay"):
        TrainConfig(weight_decay=-0.1)


def test_resume_refuses_changed_settings(tmp_path, windows):
    train(
        "s2tnet",
        windows,
        None,
        tmp_path / "m.pt",
        TrainConfig(steps=2, **FAST),
        SMALL,
        progress=False,
    )
    changed = TrainConfig(steps=4, **{**FAST, "batch_size": 4})
    with pytest.raises(ValueError, match="batch_size"):
        train(
            "s2tnet", windows, None, tmp_path / "m.pt", changed, SMALL, resume=True, progress=False
        )
    # A decay over the last 4 of 4 steps would have changed the 2 steps already taken.
    decayed = TrainConfig(steps=4, decay_steps=4, **FAST)
    with pytest.raises(ValueError, match="rate of steps already taken"):
        train(
            "s2tnet", windows, None, tmp_path / "m.pt", decayed, SMALL, resume=True, progress=False
        )


def test_resume_refuses_other_training_files(tmp_path, windows, held_out):
    out = tmp_path / "m.pt"
    train("s2tnet", windows, None, out, TrainConfig(steps=2, **FAST), SMALL, progress=False)
    config = TrainConfig(steps=4, **FAST)
    with pytest.raises(ValueError, match=r"train_files: \['result_9048_3_frame.txt'\] -> \['res"):
        train("s2tnet", held_out, None, out, config, SMALL, resume=True, progress=False)
    state = torch.load(f"{out}.state.pt", weights_only=True)
    torch.save({**state, "processes": 2}, f"{out}.state.pt")  # as if two processes ran it
    with pytest.raises(ValueError, match="processes: 2 -> 1"):
        train("s2tnet", windows, None, out, config, SMALL, resume=True, progress=False)


def test_a_run_is_never_overwritten_nor_resumed_onto_other_terms(
    tmp_path, windows, held_out, caplog
):
    out = tmp_path / "m.pt"
    config = TrainConfig(steps=4, **FAST)
    train("s2tnet", windows, held_out, out, config, SMALL, progress=False)
    with pytest.raises(ValueError, match=r"m.pt: a run's files are there already \(m.pt and its"):
        train("s2tnet", windows, held_out, out, config, SMALL, progress=False)
    longer = TrainConfig(steps=8, **FAST)
    with pytest.raises(ValueError, match=r"val_files: \['result_9048_1_frame.txt'\] -> \[\]"):
        train("s2tnet", windows, None, out, longer, SMALL, resume=True, progress=False)
    with pytest.raises(ValueError, match="it is a run of 's2tnet', not 'grip'"):
        train("grip", windows, held_out, out, longer, resume=True, progress=False)
    with pytest.raises(ValueError, match="the run is at step 4, beyond steps=2"):
        shorter = TrainConfig(steps=2, **FAST)
        train("s2tnet", windows, held_out, out, shorter, SMALL, resume=True, progress=False)
    saving_less = TrainConfig(steps=6, **{**FAST, "checkpoint_every": 3})  # learns the same
    state = torch.load(f"{out}.state.pt", weights_only=True)
    threads = torch.get_num_threads()
    torch.save({**state, "threads": threads + 1}, f"{out}.state.pt")  # saved on more threads
    with caplog.at_level("WARNING", logger="s2t_gym.training"):
        summary = train(
            "s2tnet", windows, held_out, out, saving_less, SMALL, resume=True, progress=False
        )
    assert summary["step"] == 6
    assert f"resuming on {threads} threads a run saved on {threads + 1}" in caplog.text
    published = torch.load(out, weights_only=True)
    torch.save(published, f"{out}.state.pt")  # a model where the state should be
    with pytest.raises(ValueError, match=r"m.pt.state.pt: not a training state \(no optimizer"):
        train("s2tnet", windows, held_out, out, longer, SMALL, resume=True, progress=False)
    os.remove(f"{out}.state.pt")  # a model kept, its state cleaned up: nothing to resume
    with pytest.raises(ValueError, match="m.pt: a model is there without its state m.pt.state"):
        train("s2tnet", windows, held_out, out, longer, SMALL, resume=True, progress=False)
    assert torch.equal(torch.load(out, weights_only=True)["model"]["embedding.weight"],
                       published["model"]["embedding.weight"])  # fmt: skip


def _signal_at(step: int, *signums: int):
    """An ``update_average`` that sends this process ``signums`` after the 0-based ``step``
    (the weight average is updated only where ``ema_decay`` is set)."""
    average = s2t_gym.training.update_average

    def update(ema, model, at, config):
        average(ema, model, at, config)
        if at == step:
            for signum in signums:
                os.kill(os.getpid(), signum)

    return update


@pytest.mark.parametrize("signums", [(signal.SIGINT,), (signal.SIGTERM, signal.SIGINT)])
def test_an_interrupted_run_saves_its_step_and_resumes_as_an_unbroken_run(
    tmp_path, windows, monkeypatch, signums
):
    """A signal ends the step in progress; a second at once (torchrun relaying a terminal's
    Ctrl-C) is the same interruption."""
    config = TrainConfig(steps=7, ema_decay=0.9, **{**FAST, "checkpoint_every": 100})
    train("s2tnet", windows, None, tmp_path / "a.pt", config, SMALL, progress=False)
    average = s2t_gym.training.update_average
    monkeypatch.setattr(s2t_gym.training.loop, "update_average", _signal_at(2, *signums))
    out = tmp_path / "b.pt"
    with pytest.raises(KeyboardInterrupt, match="interrupted at step 3; its state is in"):
        train("s2tnet", windows, None, out, config, SMALL, progress=False)
    assert torch.load(f"{out}.state.pt", weights_only=True)["step"] == 3
    assert signal.getsignal(signal.SIGINT) is signal.default_int_handler  # handlers restored
    assert signal.getsignal(signal.SIGTERM) is signal.SIG_DFL
    monkeypatch.setattr(s2t_gym.training.loop, "update_average", average)
    train("s2tnet", windows, None, out, config, SMALL, resume=True, progress=False)
    a, b = (torch.load(tmp_path / f"{n}.pt.state.pt", weights_only=True) for n in "ab")
    assert a["step"] == b["step"] == 7
    assert _weights_equal(a["model"], b["model"]) and _weights_equal(a["ema"], b["ema"])


def test_a_second_signal_later_stops_at_once(tmp_path, windows, monkeypatch):
    monkeypatch.setattr(s2t_gym.training.runtime.Interrupts, "RELAYED_SECONDS", 0.0)
    monkeypatch.setattr(
        s2t_gym.training.loop, "update_average", _signal_at(2, signal.SIGINT, signal.SIGINT)
    )
    config = TrainConfig(steps=7, ema_decay=0.9, **{**FAST, "checkpoint_every": 100})
    with pytest.raises(KeyboardInterrupt) as stopped:
        train("s2tnet", windows, None, tmp_path / "m.pt", config, SMALL, progress=False)
    assert "state" not in str(stopped.value)  # raised in the step, nothing saved
    assert not (tmp_path / "m.pt.state.pt").exists()
    assert signal.getsignal(signal.SIGINT) is signal.default_int_handler


def test_a_resumed_log_drops_what_a_killed_call_logged_past_its_state(tmp_path, windows):
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    out, logs = tmp_path / "m.pt", tmp_path / "logs"
    state = tmp_path / "m.pt.state.pt"
    first, whole = TrainConfig(steps=2, **FAST), TrainConfig(steps=4, **FAST)
    train("s2tnet", windows, None, out, first, SMALL, log_dir=logs, progress=False)
    at_step_2 = state.read_bytes()
    train("s2tnet", windows, None, out, whole, SMALL, resume=True, log_dir=logs, progress=False)
    state.write_bytes(at_step_2)  # as if killed after logging steps 3 and 4, before saving
    train("s2tnet", windows, None, out, whole, SMALL, resume=True, log_dir=logs, progress=False)
    events = EventAccumulator(str(logs))
    events.Reload()
    assert [event.step for event in events.Scalars("train/loss")] == [1, 2, 3, 4]


def test_a_run_locks_its_out_and_clears_what_a_killed_write_left(tmp_path, windows):
    import fcntl

    out = tmp_path / "m.pt"
    config = TrainConfig(steps=2, **FAST)
    with open(tmp_path / ".m.pt.lock", "w") as held:  # as the first run holds it
        fcntl.flock(held, fcntl.LOCK_EX | fcntl.LOCK_NB)
        with pytest.raises(ValueError, match="m.pt: another run is training into it now"):
            train("s2tnet", windows, None, out, config, SMALL, progress=False)
    assert not out.exists()
    killed = [tmp_path / ".m.pt.state.pt.x1.tmp", tmp_path / ".m.pt.x2.tmp"]  # mid-write
    others = [tmp_path / ".m.pt.txt.x3.tmp", tmp_path / ".m.pt.v2.state.pt.x4.tmp"]
    for path in killed + others:
        path.write_bytes(b"half a checkpoint")
    assert train("s2tnet", windows, None, out, config, SMALL, progress=False)["step"] == 2
    assert not any(path.exists() for path in killed)
    assert all(path.exists() for path in others)  # other files' writes, maybe in progress
    assert not (tmp_path / ".m.pt.lock").exists()  # gone with the run that held it


def test_a_refused_run_leaves_nothing_behind(tmp_path, windows):
    out = tmp_path / "new" / "deeper" / "m.pt"
    with pytest.raises(ValueError, match="both trained on and validated on"):
        train("s2tnet", windows, windows, out, TrainConfig(steps=2, **FAST), SMALL, progress=False)
    assert list(tmp_path.iterdir()) == []
    (tmp_path / "new").mkdir()
    (tmp_path / "new" / "notes.txt").write_text("the user's")
    with pytest.raises(ValueError, match="both trained on and validated on"):
        train("s2tnet", windows, windows, out, TrainConfig(steps=2, **FAST), SMALL, progress=False)
    assert sorted(p.name for p in (tmp_path / "new").iterdir()) == ["notes.txt"]


def test_a_run_killed_before_its_first_state_starts_afresh(tmp_path, windows, held_out, caplog):
    out = tmp_path / "m.pt"
    config = TrainConfig(steps=4, **{**FAST, "val_every": 2, "checkpoint_every": 3})
    train("s2tnet", windows, held_out, out, config, SMALL, progress=False)
    unbroken = torch.load(out, weights_only=True)
    os.remove(f"{out}.state.pt")
    torch.save({**unbroken, "step": 4}, out)  # a finished run's weights, its state cleaned up
    with pytest.raises(ValueError, match="m.pt: a model is there without its state"):
        train("s2tnet", windows, held_out, out, config, SMALL, resume=True, progress=False)
    torch.save({**unbroken, "step": 2}, out)  # as if killed after the validation of step 2
    with caplog.at_level("WARNING", logger="s2t_gym.training"):
        train("s2tnet", windows, held_out, out, config, SMALL, resume=True, progress=False)
    assert "m.pt: this run's weights from before its first state; starting afresh" in caplog.text
    resumed = torch.load(out, weights_only=True)
    assert resumed["step"] == unbroken["step"]
    assert all(torch.equal(resumed["model"][k], v) for k, v in unbroken["model"].items())


def test_an_ignored_signal_stays_ignored(tmp_path, windows, monkeypatch):
    monkeypatch.setattr(s2t_gym.training.loop, "update_average", _signal_at(0, signal.SIGINT))
    previous = signal.signal(signal.SIGINT, signal.SIG_IGN)  # as in a background job
    try:
        config = TrainConfig(steps=3, ema_decay=0.9, **FAST)
        summary = train("s2tnet", windows, None, tmp_path / "m.pt", config, SMALL, progress=False)
        assert summary["step"] == 3 and signal.getsignal(signal.SIGINT) is signal.SIG_IGN
    finally:
        signal.signal(signal.SIGINT, previous)


def test_files_both_trained_on_and_validated_on_are_refused(tmp_path, windows):
    with pytest.raises(ValueError, match=r"\['result_9048_3_frame.txt'\] are both trained on"):
        train("s2tnet", windows, windows[np.arange(8)], tmp_path / "m.pt", TrainConfig(**FAST))


def test_a_run_stopped_by_the_clock_publishes_and_resumes_as_an_unbroken_run(
    tmp_path, windows, held_out
):
    config = TrainConfig(steps=8, **FAST)
    unbroken = train("s2tnet", windows, held_out, tmp_path / "a.pt", config, SMALL, progress=False)
    out = tmp_path / "b.pt"
    summary = train("s2tnet", windows, held_out, out, config, SMALL, minutes=0, progress=False)
    assert summary["step"] == 1  # a call trains one step at least
    # Its weights are published before any validation, outside the selection ...
    assert summary["best"] is None and summary["history"] == []
    assert make_predictor("s2tnet", str(out)).train_files == ["result_9048_3_frame.txt"]
    # ... so that resuming picks the same best, with the same weights, as the unbroken run.
    resumed = train("s2tnet", windows, held_out, out, config, SMALL, resume=True, progress=False)
    assert resumed["best_step"] == unbroken["best_step"]
    assert resumed["history"] == unbroken["history"]
    a, b = (torch.load(tmp_path / name, weights_only=True)["model"] for name in ("a.pt", "b.pt"))
    assert all(torch.equal(a[key], b[key]) for key in a)


def test_a_batch_with_every_agent_removed_still_takes_a_step(windows):
    model = S2TNet(SMALL)
    config = TrainConfig(**FAST)
    batch = WindowSet(windows[np.arange(2)]).batch(np.arange(2))
    emptied = drop_agents(batch, torch.Generator().manual_seed(0), share=1.0 - 1e-9)
    assert not emptied["history_mask"].any()
    before = [p.detach().clone() for p in model.parameters()]
    loss = optimizer_step(model, make_optimizer(model, config), emptied, config, None, 1e-3)
    assert float(loss) == 0.0
    assert all(torch.equal(a, b) for a, b in zip(before, model.parameters(), strict=True))


@pytest.mark.parametrize(
    ("setting", "message"),
    [
        ({"lr": -1.0, "schedule": "constant"}, "TrainConfig.lr: expected > 0, got -1.0"),
        ({"lr_scale": 0.0}, "TrainConfig.lr_scale: expected > 0"),
        ({"grad_clip": -1.0}, r"TrainConfig.grad_clip: expected >= 0 \(0: no clipping\)"),
        ({"val_rotations": 0}, "TrainConfig.val_rotations: expected >= 1"),
    ],
)
def test_settings_that_would_train_backwards_are_refused(setting, message):
    with pytest.raises(ValueError, match=message):
        TrainConfig(**setting)


def test_validation_without_windows_is_refused(tmp_path, windows):
    empty = windows[np.zeros(0, np.int64)]
    with pytest.raises(ValueError, match="val_windows: no validation windows"):
        train("s2tnet", windows, empty, tmp_path / "m.pt", TrainConfig(steps=1), progress=False)


def test_the_noam_schedule_needs_a_model_width(tmp_path, windows):
    with pytest.raises(ValueError, match="which GripConfig has not; train grip with schedule"):
        train("grip", windows, None, tmp_path / "m.pt", TrainConfig(steps=1), progress=False)


def test_resume_from_a_state_older_than_a_config_field(tmp_path, windows):
    """A run saved before a config field existed resumes with that field at its default."""
    out = tmp_path / "m.pt"
    train("s2tnet", windows, None, out, TrainConfig(steps=2, **FAST), SMALL, progress=False)
    state = torch.load(f"{out}.state.pt", weights_only=True)
    del state["config"]["decoder_training"], state["train_config"]["agent_dropout"]
    del state["train_files"], state["processes"]
    torch.save(state, f"{out}.state.pt")
    config = TrainConfig(steps=4, **FAST)
    resumed = train("s2tnet", windows, None, out, config, SMALL, resume=True, progress=False)
    assert resumed["step"] == 4


def test_resume_from_a_damaged_state_names_the_file(tmp_path, windows):
    """A state file cut short says so and how to go on, and is left as it was."""
    out = tmp_path / "m.pt"
    train("s2tnet", windows, None, out, TrainConfig(steps=2, **FAST), SMALL, progress=False)
    state_path = tmp_path / "m.pt.state.pt"
    state_path.write_bytes(state_path.read_bytes()[:1000])
    with pytest.raises(ValueError, match=r"m\.pt\.state\.pt: .*not a torch archive.*afresh"):
        train("s2tnet", windows, None, out, TrainConfig(steps=4, **FAST), SMALL, resume=True)
    assert state_path.stat().st_size == 1000


def test_only_learned_predictors_train(windows, tmp_path):
    with pytest.raises(ValueError, match="not a learned predictor"):
        train("cv", windows, None, tmp_path / "m.pt")


def _ddp_rank(
    rank: int, port: int, folder: str, windows: SceneBatch, signalled_rank: int | None = None
) -> None:
    os.environ.update(MASTER_ADDR="127.0.0.1", MASTER_PORT=str(port))
    torch.set_num_threads(1)
    dist.init_process_group("gloo", rank=rank, world_size=2)
    if rank == signalled_rank:
        s2t_gym.training.loop.update_average = _signal_at(1, signal.SIGTERM)
    losses = []
    step = s2t_gym.training.loop.optimizer_step

    def recorded_step(*args):
        loss = step(*args)
        losses.append(float(loss))
        return loss

    s2t_gym.training.loop.optimizer_step = recorded_step
    try:
        config = TrainConfig(steps=4, ema_decay=0.9, **FAST)  # the average's update signals
        summary = train(
            "s2tnet",
            windows,
            None,
            f"{folder}/m.pt",
            config,
            SMALL,
            log_dir=f"{folder}/logs",
            progress=False,
        )
        torch.save(summary["model"].state_dict(), f"{folder}/rank{rank}.pt")
        torch.save(losses, f"{folder}/rank{rank}.losses.pt")
    except KeyboardInterrupt as error:
        with open(f"{folder}/rank{rank}.interrupted", "w") as note:
            note.write(str(error))
    finally:
        dist.destroy_process_group()


def test_ddp_two_processes_end_with_identical_weights(tmp_path, windows):
    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        port = probe.getsockname()[1]
    mp.spawn(_ddp_rank, args=(port, str(tmp_path), windows[np.arange(80)]), nprocs=2, join=True)
    zero = torch.load(tmp_path / "rank0.pt", weights_only=True)
    one = torch.load(tmp_path / "rank1.pt", weights_only=True)
    assert _weights_equal(zero, one)
    # They trained: the weights moved away from the common start.
    from s2t_gym.predictors.s2tnet import S2TNet

    torch.manual_seed(0)
    assert not _weights_equal(zero, S2TNet(SMALL).state_dict())
    assert torch.load(tmp_path / "m.pt.state.pt", weights_only=True)["step"] == 4
    # The logged loss is the mean of the two processes' batches, not rank 0's alone.
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    events = EventAccumulator(str(tmp_path / "logs"))
    events.Reload()
    logged = [event.value for event in events.Scalars("train/loss")]
    each = [torch.load(tmp_path / f"rank{r}.losses.pt") for r in (0, 1)]
    assert each[0] != each[1]
    assert logged == pytest.approx([(a + b) / 2 for a, b in zip(*each, strict=True)], rel=1e-6)


def test_ddp_a_signal_to_one_process_stops_both_at_one_step(tmp_path, windows):
    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        port = probe.getsockname()[1]
    args = (port, str(tmp_path), windows[np.arange(80)], 1)  # SIGTERM to rank 1 alone
    mp.spawn(_ddp_rank, args=args, nprocs=2, join=True)
    for rank in (0, 1):
        note = (tmp_path / f"rank{rank}.interrupted").read_text()
        assert note.startswith("interrupted at step 2; its state is in")
    assert torch.load(tmp_path / "m.pt.state.pt", weights_only=True)["step"] == 2


def test_cli_train_writes_a_checkpoint_that_evaluates(tmp_path, data_dir, capsys):
    out = tmp_path / "cli.pt"
    args = [
        "train",
        "--predictor",
        "s2tnet",
        "--data-dir",
        str(data_dir),
        "--train-files",
        "result_9048_3_frame.txt",
        "--val-files",
        "result_9048_1_frame.txt",
        "--out",
        str(out),
        "--steps",
        "4",
        "--batch-size",
        "8",
        "--warmup",
        "10",
        "--val-every",
        "2",
        "--threads",
        "1",
        "--set",
        "spatio_temporal_layers=1",
        "temporal_encoder_layers=1",
        "decoder_layers=1",
        "--no-rotate",
        "--test-rotations",
        "2",
    ]
    assert main(args) == 0
    first = capsys.readouterr().out
    assert "best WSADE" in first and "resumed" not in first
    assert "validated with 1 test rotation(s), where the checkpoint averages 2" in first
    # Lengthened and resumed: the time of the call, then that of the whole run.
    assert main([*args, "--steps", "6", "--resume"]) == 0
    assert re.search(
        r"trained 6 steps in \d+ s \(\d+ s with the calls it resumed\)", capsys.readouterr().out
    )
    trained = make_predictor("s2tnet", str(out))
    assert trained.config == SMALL and trained.test_rotations == 2
    assert (
        main(
            [
                "train",
                "--predictor",
                "s2tnet",
                "--data-dir",
                str(data_dir),
                "--out",
                str(out),
                "--set",
                "d_modle=3",
            ]
        )
        == 2
    )


def test_cli_trains_on_the_files_played_backwards_too(tmp_path, data_dir, caplog):
    name = "result_9048_3_frame.txt"
    args = ["train", "--predictor", "s2tnet", "--data-dir", str(data_dir), "--val-files", "none"]
    args += ["--train-files", name, "--steps", "1", "--batch-size", "8", "--threads", "1"]
    args += ["--set", "spatio_temporal_layers=1", "temporal_encoder_layers=1", "decoder_layers=1"]
    forwards = len(load_windows(select_files(data_dir, [name])))
    for flag, windows in (("--no-backwards", forwards), ("--backwards", 2 * forwards)):
        caplog.clear()
        with caplog.at_level("INFO"):
            assert main([*args, flag, "--out", str(tmp_path / f"{flag}.pt")]) == 0
        assert f"training on 1 files ({windows} windows" in caplog.text
        saved = torch.load(tmp_path / f"{flag}.pt", weights_only=True)
        assert saved["train_config"]["backwards"] == (flag == "--backwards")


def test_vehicles_only_validation_still_selects_checkpoints(tmp_path, windows, held_out):
    # Simulated highway traffic has vehicles only: WSADE is NaN there, selection must not be.
    vehicles = held_out[np.arange(held_out.batch_size)]
    vehicles.future_category[np.isin(vehicles.future_category, (3, 4))] = 1
    config = TrainConfig(
        steps=12, val_every=4, **{k: v for k, v in FAST.items() if k != "val_every"}
    )
    summary = train(
        "s2tnet", windows[np.arange(24)], vehicles, tmp_path / "v.pt", config, SMALL, progress=False
    )
    scores = [entry[SELECTION_KEY] for entry in summary["history"]]
    assert all(math.isnan(entry["WSADE"]) for entry in summary["history"])
    assert len(scores) == 3 and all(math.isfinite(s) for s in scores)
    assert summary["best"][SELECTION_KEY] == min(scores)
    assert summary["best_step"] == summary["history"][int(np.argmin(scores))]["step"]


def test_cli_train_accepts_zero_where_zero_means_something(capsys):
    parser = build_parser("train")
    given = ["--seed", "0", "--ema-start", "0", "--agent-dropout", "0"]
    args = parser.parse_args(["train", "--predictor", "grip", "--out", "m.pt", *given])
    config = train_config(args, None, world=1)
    assert config.seed == 0 and config.decay_steps == 0 and config.ema_start == 0
    assert config.agent_dropout == 0.0
    plain = parser.parse_args(["train", "--predictor", "grip", "--out", "m.pt"])
    assert train_config(plain, None, world=1) == TrainConfig()
    with pytest.raises(SystemExit):
        parser.parse_args(["train", "--predictor", "grip", "--out", "m.pt", "--seed", "-1"])
    assert "--seed: expected an integer >= 0, got -1" in capsys.readouterr().err


@pytest.mark.parametrize(
    ("given", "message"),
    [
        (["--out", "."], "argument --out: . is a folder; name the checkpoint file in it"),
        (["--device", "gpu"], "argument --device: invalid choice: 'gpu'"),
        (["--minutes", "0"], "argument --minutes: expected a number > 0, got '0'"),
        (["--out", "runs/new/"], "argument --out: runs/new/ is a folder; name the checkpoint"),
        (["--out", "{file}/m.pt"], "{file} is a file, not a folder"),
    ],
)
def test_cli_train_checks_where_and_on_what_before_training(given, message, capsys, tmp_path):
    a_file = tmp_path / "file"
    a_file.write_text("")
    given = [item.format(file=a_file) for item in given]
    with pytest.raises(SystemExit) as error:
        main(["train", "--predictor", "s2tnet", "--out", "m.pt", *given])
    assert error.value.code == 2 and message.format(file=a_file) in capsys.readouterr().err


def test_shipped_weights_carry_the_recipe_that_trained_them():
    heldout = Recipe.of("s2tnet", "heldout")
    assert heldout.processes == 2 and heldout.train_config.batch_size == 16
    assert heldout.train_config.backwards and heldout.train_config.steps == 10000
    assert heldout.train_config.test_rotations == 2 and heldout.model_config.heading_offset
    assert heldout.model_config.join_tracks == 2.0
    assert len(heldout.train_files) == 45 and not set(heldout.train_files) & set(VALIDATION_FILES)
    assert Recipe.of("grip", "heldout").processes == 1
    with pytest.raises(ValueError, match="expected 's2tnet'"):
        Recipe.of("s2tnet", make_predictor("grip").shipped_weights("heldout"))


def test_a_recipe_must_be_a_training_checkpoint(tmp_path, capsys):
    bare = tmp_path / "bare.pt"
    make_predictor("s2tnet").save(bare)  # weights and config, no training recipe
    with pytest.raises(ValueError, match="no 'train_config' entry, so no recipe"):
        Recipe.of("s2tnet", bare)
    args = ["train", "--predictor", "s2tnet", "--out", str(tmp_path / "m.pt"), "--recipe"]
    assert main([*args, "nosuch"]) == 2
    assert "nosuch: no such checkpoint file, nor shipped weights" in capsys.readouterr().err


def test_recipe_options_yield_to_the_ones_given_and_keep_the_global_batch():
    parser = build_parser("train")
    base = ["train", "--predictor", "s2tnet", "--recipe", "heldout", "--out", "m.pt"]
    recipe = Recipe.of("s2tnet", "heldout")
    short = [*base, "--steps", "3", "--no-backwards"]
    with pytest.raises(ValueError, match="decay_steps: expected 0 to steps \\(3\\), got 1500"):
        train_config(parser.parse_args(short), recipe, 1)  # the recipe's decay is longer
    alone = train_config(parser.parse_args([*short, "--decay-steps", "1"]), recipe, 1)
    assert alone.steps == 3 and not alone.backwards and alone.batch_size == 32
    assert alone.lr_scale == recipe.train_config.lr_scale == 0.127
    pair = train_config(parser.parse_args(base), recipe, 2)
    assert pair == recipe.train_config
    given = train_config(parser.parse_args([*base, "--batch-size", "8"]), recipe, 1)
    assert given.batch_size == 8
    with pytest.raises(ValueError, match="does not split over 3 processes"):
        train_config(parser.parse_args(base), recipe, 3)


def test_cli_train_repeats_a_checkpoints_recipe(tmp_path, data_dir, caplog):
    first, second = tmp_path / "first.pt", tmp_path / "second.pt"
    name = "result_9048_3_frame.txt"
    args = ["train", "--predictor", "s2tnet", "--data-dir", str(data_dir), "--threads", "1"]
    small = ["spatio_temporal_layers=1", "temporal_encoder_layers=1", "decoder_layers=1"]
    assert main([*args, "--train-files", name, "--val-files", "none", "--out", str(first),
                 "--steps", "2", "--batch-size", "8", "--warmup", "7", "--agent-dropout",
                 "0.3", "--set", *small, "dropout=0.2"]) == 0  # fmt: skip
    with caplog.at_level("INFO"):
        assert main([*args, "--recipe", str(first), "--out", str(second), "--steps", "1"]) == 0
    # The same files, the same model, the same recipe but for the option given.
    assert "training on 1 files" in caplog.text and "validating on 8" in caplog.text
    repeated = torch.load(second, weights_only=True)
    original = torch.load(first, weights_only=True)
    assert repeated["train_files"] == original["train_files"] == [name]
    assert repeated["config"] == original["config"] and repeated["config"]["dropout"] == 0.2
    # 0 test rotations meant the predictor's default; the recipe names the number it used.
    rotations = original["test_rotations"]
    assert repeated["train_config"] == {
        **original["train_config"],
        "steps": 1,
        "test_rotations": rotations,
    }
    assert repeated["test_rotations"] == rotations == 4
    assert repeated["processes"] == 1


def test_a_batch_larger_than_the_data_is_warned_of(tmp_path, windows, caplog):
    config = TrainConfig(steps=1, **FAST)  # batches of 8
    with caplog.at_level("WARNING", logger="s2t_gym.training"):
        train("s2tnet", windows[np.arange(5)], None, tmp_path / "m.pt", config, SMALL)
    assert "batch size 8 is more than the 5 training windows" in caplog.text
