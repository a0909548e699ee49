"""Joining tracks broken by a new object id: which pairs join, what moves, what stays."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch

from s2t_gym.data.apolloscape import load_windows, select_files
from s2t_gym.data.scenes import BIG_VEHICLE, CYCLIST, PEDESTRIAN, SMALL_VEHICLE
from s2t_gym.predictors.frames import constant_velocity
from s2t_gym.predictors.s2tnet import S2TNet, S2TNetConfig
from s2t_gym.predictors.tracks import join_tracks

torch.set_num_threads(1)


def scene(*agents: tuple[int, dict[int, tuple[float, float]]]) -> tuple[torch.Tensor, ...]:
    """One scene of the given agents (category, {frame: (x, y)}) and one padding slot."""
    history = torch.zeros(1, len(agents) + 1, 6, 6)
    mask = torch.zeros(1, len(agents) + 1, 6, dtype=torch.bool)
    for slot, (category, frames) in enumerate(agents):
        for frame, (x, y) in frames.items():
            history[0, slot, frame] = torch.tensor([x, y, 0.5, 0.5, 0.3, category])
            mask[0, slot, frame] = True
    return history, mask


# A pedestrian walking 1 m a frame along x, lost after frame 3 (its frame 5 would be x = 5).
WALKER = {0: (0.0, 0.0), 1: (1.0, 0.0), 2: (2.0, 0.0), 3: (3.0, 0.0)}
FAR_CAR = (SMALL_VEHICLE, {f: (40.0 + 3 * f, 20.0) for f in range(6)})


def test_a_broken_track_is_joined() -> None:
    history, mask = scene((PEDESTRIAN, WALKER), (PEDESTRIAN, {5: (5.3, 0.4)}), FAR_CAR)
    joined, joined_mask = join_tracks(history, mask, radius=2.0)
    # The new pedestrian (slot 1) has the lost one's frames 0-3 and its own frame 5.
    assert joined_mask[0, 1].tolist() == [True, True, True, True, False, True]
    assert torch.equal(joined[0, 1, :4], history[0, 0, :4])
    assert torch.equal(joined[0, 1, 5], history[0, 1, 5])
    # The lost one's slot is emptied; the car and the padding slot are untouched.
    assert not joined_mask[0, 0].any() and not joined[0, 0].any()
    assert torch.equal(joined[0, 2:], history[0, 2:])
    assert torch.equal(joined_mask[0, 2:], mask[0, 2:])


@pytest.mark.parametrize(
    "new_agent",
    [
        (CYCLIST, {5: (5.3, 0.4)}),  # another kind of agent
        (PEDESTRIAN, {5: (8.0, 0.0)}),  # 3 m from where the walker would be
        (PEDESTRIAN, {3: (3.2, 0.0), 4: (4.1, 0.0), 5: (5.0, 0.0)}),  # seen while it was
    ],
    ids=["other-kind", "too-far", "seen-together"],
)
def test_tracks_that_do_not_fit_stay_apart(new_agent) -> None:
    history, mask = scene((PEDESTRIAN, WALKER), new_agent, FAR_CAR)
    joined, joined_mask = join_tracks(history, mask, radius=2.0)
    assert torch.equal(joined, history) and torch.equal(joined_mask, mask)


def test_small_and_big_vehicles_join() -> None:
    """Trackers flip a vehicle between small and big; the track is still one vehicle's."""
    lost = (SMALL_VEHICLE, {0: (0.0, 0.0), 1: (3.0, 0.0), 2: (6.0, 0.0)})
    history, mask = scene(lost, (BIG_VEHICLE, {4: (12.5, 0.3), 5: (15.4, 0.4)}))
    _, joined_mask = join_tracks(history, mask, radius=2.0)
    assert joined_mask[0, 1].tolist() == [True, True, True, False, True, True]


def test_a_lost_track_joins_its_nearest_new_agent_only() -> None:
    history, mask = scene(
        (PEDESTRIAN, WALKER), (PEDESTRIAN, {5: (5.0, 1.0)}), (PEDESTRIAN, {5: (5.0, -0.3)})
    )
    _, joined_mask = join_tracks(history, mask, radius=2.0)
    # The walker's 4 frames go to the pedestrian 0.3 m from its path, not the one 1 m off.
    assert joined_mask[0].sum(dim=1).tolist() == [0, 1, 5, 0]


@pytest.fixture(scope="module")
def windows(data_dir):
    return load_windows(select_files(data_dir, ["result_9051_5_frame.txt"]))


def test_joining_real_windows_moves_frames_and_never_loses_them(windows) -> None:
    history, mask = torch.from_numpy(windows.history), torch.from_numpy(windows.history_mask)
    joined, joined_mask = join_tracks(history, mask, radius=2.0)
    grown = joined_mask.sum(dim=2) > mask.sum(dim=2)
    emptied = mask.any(dim=2) & ~joined_mask.any(dim=2)
    assert grown.sum() == emptied.sum() > 10  # each join moves one lost track into a new one
    assert joined_mask.sum() == mask.sum()  # every observed frame lives on, none twice
    # The agents to predict are the same; their own frames are kept as they were.
    assert torch.equal(joined_mask[:, :, -1], mask[:, :, -1])
    assert torch.equal(joined[mask & joined_mask], history[mask & joined_mask])
    assert not emptied[mask[:, :, -1]].any()


def test_a_joined_model_predicts_lost_tracks_as_before(windows) -> None:
    """The agents not predicted keep constant velocity on their own track; joined new
    agents are predicted from the longer history."""
    torch.manual_seed(0)
    config = S2TNetConfig(residual_to_cv=False, join_tracks=2.0)
    joined_model = S2TNet(config).eval()
    plain = S2TNet(dataclasses.replace(config, join_tracks=0.0)).eval()
    plain.load_state_dict(joined_model.state_dict())
    history, mask = torch.from_numpy(windows.history), torch.from_numpy(windows.history_mask)
    category = torch.from_numpy(windows.category)
    _, joined_mask = join_tracks(history, mask, radius=2.0)
    with torch.no_grad():
        joined_out = joined_model(history, mask, category)
        plain_out = plain(history, mask, category)
    not_predicted = ~mask[:, :, -1]
    baseline = constant_velocity(history, mask)[0]
    assert torch.equal(joined_out[not_predicted], baseline[not_predicted])
    grown = (joined_mask.sum(dim=2) > mask.sum(dim=2)).numpy()
    differ = (joined_out != plain_out).flatten(2).any(dim=2).numpy()
    assert grown.any() and differ[grown].all()
    # Scenes without a join predict exactly as without joining.
    untouched = ~np.asarray(grown.any(axis=1))
    torch.testing.assert_close(joined_out[untouched], plain_out[untouched], atol=1e-5, rtol=0)
