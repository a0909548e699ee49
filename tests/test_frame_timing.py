"""Frames unevenly spaced in time: the intervals read off a scene, and S2TNet's use of them."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from s2t_gym.data.apolloscape import load_windows, select_files
from s2t_gym.data.scenes import PEDESTRIAN, SMALL_VEHICLE
from s2t_gym.predictors.frames import frame_intervals
from s2t_gym.predictors.s2tnet import S2TNet, S2TNetConfig

torch.set_num_threads(1)

# The times of the 6 history frames when the recording misses the frame between the
# third and the fourth: the fourth interval ("2 -> 3") is twice as long as the others.
MISSING_FRAME = torch.tensor([0.0, 1.0, 2.0, 4.0, 5.0, 6.0])


def scene(
    *agents: tuple[int, tuple[float, float], tuple[float, float]],
) -> tuple[torch.Tensor, ...]:
    """One scene of agents (category, start, velocity per typical interval) seen at the
    ``MISSING_FRAME`` times, and one padding slot."""
    history = torch.zeros(1, len(agents) + 1, 6, 6)
    mask = torch.zeros(1, len(agents) + 1, 6, dtype=torch.bool)
    for slot, (category, start, velocity) in enumerate(agents):
        xy = torch.tensor(start) + MISSING_FRAME[:, None] * torch.tensor(velocity)
        history[0, slot, :, :2] = xy
        history[0, slot, :, 2:] = torch.tensor([4.0, 2.0, 0.0, category])
        mask[0, slot] = True
    return history, mask


CARS = ((SMALL_VEHICLE, (0.0, 0.0), (3.0, 0.0)), (SMALL_VEHICLE, (5.0, 9.0), (0.0, -2.0)))


def test_a_missing_frame_reads_as_an_interval_twice_as_long() -> None:
    history, mask = scene(*CARS, (PEDESTRIAN, (2.0, 2.0), (0.1, 0.1)))
    log_length, estimated = frame_intervals(history[..., :2], mask)
    assert estimated.tolist() == [True]
    expected = torch.tensor([[0.0, 0.0, math.log(2.0), 0.0, 0.0]])
    torch.testing.assert_close(log_length, expected, atol=1e-5, rtol=0)


@pytest.mark.parametrize(
    "agents",
    [
        CARS[:1],  # one moving agent is no scene-wide clock
        (CARS[0], (PEDESTRIAN, (2.0, 2.0), (0.3, 0.0))),  # the walker moves under 1 m a step
    ],
    ids=["one-mover", "slow-second-agent"],
)
def test_scenes_without_two_movers_read_every_interval_as_typical(agents) -> None:
    history, mask = scene(*agents)
    log_length, estimated = frame_intervals(history[..., :2], mask)
    assert estimated.tolist() == [False]
    assert torch.equal(log_length, torch.zeros(1, 5))


def test_agents_not_seen_in_every_frame_are_not_clocks() -> None:
    history, mask = scene(*CARS)
    mask[0, 1, 0] = False
    assert frame_intervals(history[..., :2], mask)[1].tolist() == [False]


def test_the_untrained_model_extrapolates_per_typical_interval() -> None:
    """With the generator at zero, S2TNet is constant velocity: with ``frame_timing`` a
    constant velocity per typical interval, for tracks across the long interval too."""
    walker = (PEDESTRIAN, (2.0, 2.0), (0.5, 0.0))
    history, mask = scene(*CARS, walker)
    mask[0, 2, :2] = False  # the walker is seen from frame 2 on: one long, two short steps
    category = history[:, :, -1, 5].long()
    plain = S2TNet(S2TNetConfig()).eval()
    timed = S2TNet(S2TNetConfig(frame_timing=True)).eval()
    with torch.no_grad():
        per_frame, per_interval = plain(history, mask, category), timed(history, mask, category)
    ahead = torch.arange(1.0, 7.0)[:, None]
    for slot, (_, _, velocity) in enumerate((*CARS, walker)):
        last = history[0, slot, -1, :2]
        expected = last + ahead * torch.tensor(velocity)
        torch.testing.assert_close(per_interval[0, slot], expected, atol=1e-4, rtol=0)
        # Per frame, the 6 typical intervals of the history are read as 5 frames.
        assert not torch.allclose(per_frame[0, slot], expected, atol=1e-2)


def test_real_missing_frames_move_back_one_interval_a_window(data_dir) -> None:
    """On real windows (one file, a window starting at every frame) some scenes miss a
    frame, and the long interval found in one window is found again one interval earlier
    in the next: it is an event of the recording, not noise of the estimate."""
    windows = load_windows(select_files(data_dir, ["result_9048_1_frame.txt"]))
    log_length, estimated = frame_intervals(
        torch.from_numpy(windows.history[..., :2]), torch.from_numpy(windows.history_mask)
    )
    length = log_length.exp()
    assert np.isfinite(log_length.numpy()).all() and estimated.float().mean() > 0.5
    missing = (length > 1.7) & (length < 2.3) & estimated[:, None]  # (W, 5)
    assert 0.05 < missing.any(dim=1).float().mean() < 0.8
    both = estimated[:-1] & estimated[1:]
    later = missing[:-1, 1:] & both[:, None]  # a long interval 1 to 4 in window w
    found_again = length[1:, :-1][later] > 1.5  # the same interval in window w + 1
    assert later.sum() >= 5 and found_again.float().mean() > 0.8
