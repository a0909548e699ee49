"""The official ApolloScape metric on hand-computed cases."""

from __future__ import annotations

import math

import numpy as np
import pytest

from s2t_gym.metrics import TABLE_COLUMNS, DisplacementMetrics

T = 6


def scene(num_agents: int, windows: int = 1) -> dict[str, np.ndarray]:
    """Empty arrays for ``windows`` scenes of ``num_agents`` slots: nothing scored yet."""
    return {
        "prediction": np.zeros((windows, num_agents, T, 2)),
        "future": np.zeros((windows, num_agents, T, 2)),
        "future_mask": np.zeros((windows, num_agents, T), bool),
        "future_category": np.zeros((windows, num_agents, T), np.int64),
        "considered": np.zeros((windows, num_agents), bool),
    }


def add_agent(
    arrays: dict[str, np.ndarray],
    slot: int,
    kind: int,
    errors: list[float],
    window: int = 0,
    present: list[bool] | None = None,
) -> None:
    """A considered agent of type ``kind`` whose prediction misses by ``errors[t]`` metres.

    The miss is a 3-4-5 triangle (so the norm is exact) around a moving ground truth.
    """
    present = [True] * T if present is None else present
    truth = np.stack([np.arange(T) * 1.5 + 10.0 * slot, np.full(T, -2.0)], axis=1)
    miss = np.array(errors)[:, None] * np.array([0.6, 0.8])
    arrays["future"][window, slot] = truth
    arrays["prediction"][window, slot] = truth + miss
    arrays["future_mask"][window, slot] = present
    arrays["future_category"][window, slot] = np.where(present, kind, 0)
    arrays["considered"][window, slot] = True


def test_one_agent_per_category_and_the_weights() -> None:
    arrays = scene(3)
    add_agent(arrays, 0, kind=1, errors=[5.0] * 6)
    add_agent(arrays, 1, kind=3, errors=[1.0, 2.0, 3.0, 4.0, 5.0, 6.0])
    add_agent(arrays, 2, kind=4, errors=[2.0] * 6)
    metrics = DisplacementMetrics()
    metrics.update(**arrays)
    result = metrics.result()
    assert list(result)[:8] == list(TABLE_COLUMNS)
    assert result["ADEv"] == pytest.approx(5.0)
    assert result["ADEp"] == pytest.approx(3.5)
    assert result["ADEb"] == pytest.approx(2.0)
    assert result["FDEv"] == pytest.approx(5.0)
    assert result["FDEp"] == pytest.approx(6.0)
    assert result["FDEb"] == pytest.approx(2.0)
    # 0.20 * 5 + 0.58 * 3.5 + 0.22 * 2 and 0.20 * 5 + 0.58 * 6 + 0.22 * 2.
    assert result["WSADE"] == pytest.approx(3.47)
    assert result["WSFDE"] == pytest.approx(4.92)
    assert (result["count_ADEv"], result["count_ADEp"], result["count_ADEb"]) == (6, 6, 6)
    assert (result["count_FDEv"], result["count_FDEp"], result["count_FDEb"]) == (1, 1, 1)
    assert result["windows"] == 1


def full_house(arrays: dict[str, np.ndarray], first_slot: int, window: int = 0) -> None:
    """A pedestrian and a cyclist predicted perfectly, so vehicle cases stand alone."""
    add_agent(arrays, first_slot, kind=3, errors=[0.0] * 6, window=window)
    add_agent(arrays, first_slot + 1, kind=4, errors=[0.0] * 6, window=window)


def test_big_and_small_vehicles_pool_into_one_category() -> None:
    arrays = scene(4)
    add_agent(arrays, 0, kind=1, errors=[1.0] * 6)
    add_agent(arrays, 1, kind=2, errors=[3.0] * 6)
    full_house(arrays, 2)
    metrics = DisplacementMetrics()
    metrics.update(**arrays)
    assert metrics.result()["ADEv"] == pytest.approx(2.0)
    assert metrics.result()["count_ADEv"] == 12


def test_pooled_mean_not_mean_of_means() -> None:
    arrays = scene(4)
    add_agent(arrays, 0, kind=1, errors=[1.0] * 6)
    # Seen at 2 future frames only (not the last): 2 pairs of 4 m.
    add_agent(arrays, 1, kind=1, errors=[4.0] * 6, present=[True, True] + [False] * 4)
    full_house(arrays, 2)
    metrics = DisplacementMetrics()
    metrics.update(**arrays)
    result = metrics.result()
    assert result["ADEv"] == pytest.approx((6 * 1.0 + 2 * 4.0) / 8)  # 1.75, not 2.5
    # FDE only at the 6th future frame: the second vehicle is not there.
    assert result["FDEv"] == pytest.approx(1.0)
    assert result["count_FDEv"] == 1


def test_fde_is_the_sixth_frame_only() -> None:
    arrays = scene(3)
    add_agent(arrays, 0, kind=1, errors=[0.0, 0.0, 0.0, 0.0, 0.0, 7.0])
    full_house(arrays, 1)
    metrics = DisplacementMetrics()
    metrics.update(**arrays)
    assert metrics.result()["FDEv"] == pytest.approx(7.0)
    assert metrics.result()["ADEv"] == pytest.approx(7.0 / 6)


def test_missing_prediction_costs_100_m_per_scored_pair() -> None:
    arrays = scene(4)
    add_agent(arrays, 0, kind=1, errors=[0.0] * 6)
    add_agent(arrays, 1, kind=1, errors=[0.5] * 6, present=[False, True, True, False, True, True])
    full_house(arrays, 2)
    predicted = np.array([[True, False, True, True]])
    metrics = DisplacementMetrics()
    metrics.update(**arrays, predicted=predicted)
    result = metrics.result()
    assert result["ADEv"] == pytest.approx(4 * 100.0 / 10)
    assert result["FDEv"] == pytest.approx(100.0 / 2)
    assert result["count_ADEv"] == 10


def test_type_5_is_never_scored() -> None:
    arrays = scene(4)
    add_agent(arrays, 0, kind=1, errors=[2.0] * 6)
    add_agent(arrays, 1, kind=5, errors=[1000.0] * 6)
    full_house(arrays, 2)
    with_others = DisplacementMetrics()
    with_others.update(**arrays, predicted=np.array([[True, False, True, True]]))
    result = with_others.result()
    assert result["ADEv"] == pytest.approx(2.0)
    assert result["count_ADEv"] + result["count_ADEp"] + result["count_ADEb"] == 18


def test_category_comes_from_the_ground_truth_type_at_each_frame() -> None:
    arrays = scene(3)
    # A track labelled vehicle for 3 frames, pedestrian for 2, "others" at the last.
    add_agent(arrays, 0, kind=1, errors=[1.0, 1.0, 1.0, 3.0, 3.0, 50.0])
    arrays["future_category"][0, 0] = [1, 1, 1, 3, 3, 5]
    add_agent(arrays, 1, kind=3, errors=[0.0] * 6)
    add_agent(arrays, 2, kind=4, errors=[0.0] * 6)
    metrics = DisplacementMetrics()
    metrics.update(**arrays)
    result = metrics.result()
    assert result["ADEv"] == pytest.approx(1.0) and result["count_ADEv"] == 3
    assert result["ADEp"] == pytest.approx(6.0 / 8) and result["count_ADEp"] == 8
    assert result["count_FDEv"] == 0 and math.isnan(result["FDEv"])
    assert result["FDEp"] == pytest.approx(0.0)


def test_objects_not_considered_are_not_scored() -> None:
    arrays = scene(4)
    add_agent(arrays, 0, kind=1, errors=[1.0] * 6)
    add_agent(arrays, 1, kind=1, errors=[9.0] * 6)
    arrays["considered"][0, 1] = False  # absent at the last history frame
    full_house(arrays, 2)
    metrics = DisplacementMetrics()
    metrics.update(**arrays)
    assert metrics.result()["ADEv"] == pytest.approx(1.0)


def test_missing_category_gives_nan_and_renormalised_weighted_error() -> None:
    arrays = scene(2)
    add_agent(arrays, 0, kind=1, errors=[1.0] * 6)
    add_agent(arrays, 1, kind=3, errors=[2.0] * 6)
    metrics = DisplacementMetrics()
    metrics.update(**arrays)
    result = metrics.result()
    assert math.isnan(result["ADEb"]) and math.isnan(result["WSADE"])
    assert metrics.weighted_error() == pytest.approx((0.2 * 1.0 + 0.58 * 2.0) / 0.78)
    assert DisplacementMetrics().weighted_error() == 0.0


def random_run(seed: int, windows: int, agents: int) -> dict[str, np.ndarray]:
    rng = np.random.default_rng(seed)
    return {
        "prediction": rng.normal(size=(windows, agents, T, 2)) * 3,
        "future": rng.normal(size=(windows, agents, T, 2)) * 3,
        "future_mask": rng.random((windows, agents, T)) < 0.8,
        "future_category": rng.integers(1, 6, size=(windows, agents, T)),
        "considered": rng.random((windows, agents)) < 0.7,
        "predicted": rng.random((windows, agents)) < 0.95,
    }


def test_batches_accumulate_to_the_same_result_as_one_batch() -> None:
    whole = random_run(0, windows=40, agents=9)
    one = DisplacementMetrics()
    one.update(**whole)
    parts = DisplacementMetrics()
    for start, stop, width in ((0, 7, 9), (7, 25, 12), (25, 40, 9)):
        # Batches padded to another width: padding slots are neither considered nor present.
        batch = {}
        for key, value in whole.items():
            padded = np.zeros((stop - start, width, *value.shape[2:]), value.dtype)
            padded[:, : value.shape[1]] = value[start:stop]
            batch[key] = padded
        parts.update(**batch)
    expected, got = one.result(), parts.result()
    assert expected.keys() == got.keys()
    for key in expected:
        assert got[key] == pytest.approx(expected[key], rel=1e-12), key
    assert got["windows"] == 40


def test_update_returns_the_batch_scores_only() -> None:
    metrics = DisplacementMetrics()
    first = scene(3)
    add_agent(first, 0, kind=1, errors=[4.0] * 6)
    full_house(first, 1)
    second = scene(3)
    add_agent(second, 0, kind=1, errors=[2.0] * 6)
    full_house(second, 1)
    assert metrics.update(**first)["ADEv"] == pytest.approx(4.0)
    assert metrics.update(**second)["ADEv"] == pytest.approx(2.0)
    assert metrics.result()["ADEv"] == pytest.approx(3.0)
    assert metrics.result()["windows"] == 2


def test_shape_mismatch_names_the_array() -> None:
    arrays = scene(3)
    arrays["future_mask"] = arrays["future_mask"][:, :2]
    with pytest.raises(ValueError, match=r"future_mask: expected shape \(1, 3, 6\)"):
        DisplacementMetrics().update(**arrays)


def test_non_finite_prediction_is_an_error_only_where_scored() -> None:
    arrays = scene(2)
    add_agent(arrays, 0, kind=1, errors=[1.0] * 6)
    arrays["prediction"][0, 1] = np.nan  # an unscored slot: fine
    DisplacementMetrics().update(**arrays)
    arrays["prediction"][0, 0, 3, 1] = np.inf
    message = r"holds \[ *\S+ +inf\] at the scored \(scene, agent, frame\) \(0, 0, 3\)"
    with pytest.raises(ValueError, match=message):
        DisplacementMetrics().update(**arrays)
    arrays["prediction"][0, 0, 3, 1] = 0.0
    arrays["future"][0, 0, 4, 0] = np.nan
    with pytest.raises(ValueError, match=r"future: .* ground truth holds \[nan"):
        DisplacementMetrics().update(**arrays)


def test_update_scenes_reads_a_scene_batch(data_dir):
    from s2t_gym.data import load_windows, select_files
    from s2t_gym.predictors import make_predictor

    windows = load_windows(select_files(data_dir, ["result_9048_1_frame.txt"]))
    prediction = make_predictor("cv").predict(windows.observation())
    direct, by_scene = DisplacementMetrics(), DisplacementMetrics()
    direct.update(
        prediction,
        windows.future,
        windows.future_mask,
        windows.future_category,
        windows.considered,
    )
    assert by_scene.update_scenes(prediction, windows) == direct.result()
    assert by_scene.result() == direct.result()


def test_shares_of_disjoint_parts_add_up_to_the_whole() -> None:
    arrays = scene(4)
    add_agent(arrays, 0, kind=1, errors=[5.0] * 6)
    add_agent(arrays, 1, kind=1, errors=[1.0] * 6)
    add_agent(arrays, 2, kind=3, errors=[2.0] * 6)
    add_agent(arrays, 3, kind=4, errors=[4.0] * 6)
    whole, first, rest = DisplacementMetrics(), DisplacementMetrics(), DisplacementMetrics()
    whole.update(**arrays)
    considered = arrays["considered"].copy()
    first.update(**{**arrays, "considered": considered & (np.arange(4) == 0)})
    rest.update(**{**arrays, "considered": considered & (np.arange(4) > 0)})
    # The first vehicle's 30 m over the 12 vehicle pairs, weighted 0.20: 0.5 of WSADE 2.04.
    assert first.share_of(whole)["WSADE"] == pytest.approx(0.20 * 30 / 12)
    assert first.share_of(whole)["WSFDE"] == pytest.approx(0.20 * 5 / 2)
    for kind in ("WSADE", "WSFDE"):
        total = first.share_of(whole)[kind] + rest.share_of(whole)[kind]
        assert total == pytest.approx(whole.result()[kind])
        assert whole.share_of(whole)[kind] == pytest.approx(whole.result()[kind])
