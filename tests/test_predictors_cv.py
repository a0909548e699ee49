"""Constant velocity on known answers, and the predictor registry."""

from __future__ import annotations

import textwrap
from pathlib import Path

import numpy as np
import pytest

from s2t_gym.data import load_windows, select_files
from s2t_gym.data.scenes import NUM_FEATURES
from s2t_gym.predictors import (
    ConstantVelocity,
    Predictor,
    make_predictor,
    predictor_class,
    register_predictor,
    registered_predictors,
)

STEPS = np.arange(6)
AHEAD = np.arange(1, 7)


def observation(tracks: list[tuple[np.ndarray, np.ndarray]], slots: int | None = None) -> dict:
    """An unbatched observation from (xy (6, 2), seen (6,)) per agent."""
    n = slots or len(tracks)
    history = np.zeros((n, 6, NUM_FEATURES), np.float32)
    mask = np.zeros((n, 6), bool)
    for i, (xy, seen) in enumerate(tracks):
        history[i, :, :2] = np.where(seen[:, None], xy, 0.0)
        history[i, :, 2:5] = (4.0, 2.0, 0.3)
        history[i, :, 5] = np.where(seen, 1, 0)
        mask[i] = seen
    category = np.where(mask.any(axis=1), 1, 0).astype(np.int64)
    return {"history": history, "history_mask": mask, "category": category}


def line(start: tuple[float, float], velocity: tuple[float, float]) -> np.ndarray:
    return np.asarray(start) + np.outer(STEPS, velocity)


def test_straight_line_is_continued() -> None:
    obs = observation([(line((1.0, 2.0), (2.0, -1.0)), np.ones(6, bool))])
    got = ConstantVelocity().predict(obs)
    expected = np.stack([11.0 + 2.0 * AHEAD, -3.0 - AHEAD], axis=1)
    assert got.shape == (1, 6, 2) and got.dtype == np.float32
    np.testing.assert_allclose(got[0], expected, rtol=1e-6)


def test_average_velocity_not_last_step() -> None:
    xy = np.stack([[0.0, 1.0, 2.0, 3.0, 4.0, 10.0], np.zeros(6)], axis=1)
    got = ConstantVelocity().predict(observation([(xy, np.ones(6, bool))]))
    # (10 - 0) / 5 frames = 2 m per frame, from the last position.
    np.testing.assert_allclose(got[0, :, 0], 10.0 + 2.0 * AHEAD)
    np.testing.assert_allclose(got[0, :, 1], 0.0)


def test_gaps_are_bridged() -> None:
    xy = line((5.0, 0.0), (3.0, 0.5))
    seen = np.array([True, False, True, False, False, True])
    got = ConstantVelocity().predict(observation([(xy, seen)]))
    np.testing.assert_allclose(got[0], xy[5] + np.outer(AHEAD, (3.0, 0.5)), rtol=1e-6)


def test_agent_last_seen_before_the_last_frame_is_extrapolated_from_then() -> None:
    xy = line((0.0, 0.0), (1.0, 2.0))
    seen = np.array([False, True, False, True, False, False])
    got = ConstantVelocity().predict(observation([(xy, seen)]))
    # Last seen at frame 3: future frame k is 2 + k frames later.
    np.testing.assert_allclose(got[0], xy[3] + np.outer(2 + AHEAD, (1.0, 2.0)), rtol=1e-6)


def test_single_observed_frame_stands_still_and_padding_is_zero() -> None:
    seen = np.array([False, False, False, False, True, False])
    obs = observation([(np.full((6, 2), 7.5), seen)], slots=3)
    got = ConstantVelocity().predict(obs)
    np.testing.assert_array_equal(got[0], np.full((6, 2), 7.5))
    np.testing.assert_array_equal(got[1:], 0.0)


def test_batched_equals_unbatched(data_dir: Path) -> None:
    scenes = load_windows(select_files(data_dir, ["result_9048_1_frame.txt"]), stride=5)
    cv = ConstantVelocity()
    batched = cv.predict(scenes.observation())
    assert batched.shape == (scenes.batch_size, scenes.num_agents, 6, 2)
    for i in range(scenes.batch_size):
        single = {k: v[i] for k, v in scenes.observation().items()}
        np.testing.assert_array_equal(cv.predict(single), batched[i])
    assert np.isfinite(batched).all()
    # Padded slots stay at zero; considered agents start near their last position.
    np.testing.assert_array_equal(batched[~scenes.agent_mask], 0.0)


def test_bad_observations_are_clear_errors() -> None:
    obs = observation([(line((0.0, 0.0), (1.0, 0.0)), np.ones(6, bool))])
    with pytest.raises(KeyError, match="history_mask"):
        ConstantVelocity().predict({"history": obs["history"], "category": obs["category"]})
    with pytest.raises(ValueError, match=r"observation\['history'\]"):
        ConstantVelocity().predict({**obs, "history": obs["history"][:, :5]})
    with pytest.raises(ValueError, match="history_mask"):
        ConstantVelocity().predict({**obs, "history_mask": obs["history_mask"][:, :4]})
    four = observation([(line((0.0, 0.0), (1.0, 0.0)), np.ones(6, bool))] * 4)
    with pytest.raises(ValueError, match=r"expected shapes \(4, 6\) and \(4,\).*got \(6, 4\)"):
        ConstantVelocity().predict({**four, "history_mask": four["history_mask"].T})  # 24 values
    broken = obs["history"].copy()
    broken[0, 2, 1] = np.nan
    with pytest.raises(ValueError, match=r"the value nan at observed index \(0, 2, 1\) is not"):
        ConstantVelocity().predict({**obs, "history": broken})


@pytest.mark.parametrize("name", ["cv", "grip", "s2tnet"])
def test_categories_and_masks_outside_their_values_are_clear_errors(name: str) -> None:
    obs = observation([(line((0.0, 0.0), (1.0, 0.0)), np.ones(6, bool))] * 2)
    predictor = make_predictor(name, "highway" if name != "cv" else None)
    # Each would index past an embedding, or be truncated to another category, silently.
    for key, value, shown in (
        ("category", np.array([1, 9]), r"'category'\]: the value 9 at index \(1,\)"),
        ("category", np.array([1.7, 1.0]), r"'category'\]: the value 1.7 at index \(0,\)"),
        ("history_mask", obs["history_mask"] * 0.5, r"the value 0.5 at index \(0, 0\) is not"),
    ):
        with pytest.raises(ValueError, match=shown):
            predictor.predict({**obs, key: value})
    history = obs["history"].copy()
    history[1, 4, 5] = -1
    with pytest.raises(ValueError, match=r"category feature.*the value -1.0 at index \(1, 4\)"):
        predictor.predict({**obs, "history": history})
    # No agent slot at all: nothing to predict, batched or not.
    empty = {key: value[:0] for key, value in obs.items()}
    assert predictor.predict(empty).shape == (0, 6, 2)
    batch = {key: value[None, :0] for key, value in obs.items()}
    assert predictor.predict(batch).shape == (1, 0, 6, 2)


class Scripted(Predictor):
    """Constant velocity with ``value`` written at ``index`` of its (B, N, 6, 2) output."""

    def __init__(self, index: tuple, value: float, shape: tuple | None = None) -> None:
        self.index, self.value, self.shape = index, value, shape

    def predict_batch(self, history, history_mask, category):
        out = ConstantVelocity().predict_batch(history, history_mask, category).astype(float)
        out[self.index] = self.value
        return out if self.shape is None else np.zeros(self.shape)


def test_bad_forecasts_are_clear_errors_where_they_count() -> None:
    seen = np.ones(6, bool)
    gone = np.array([True] * 5 + [False])  # not at the last history frame: never scored
    obs = observation([(line((0.0, 0.0), (1.0, 0.0)), seen), (line((5.0, 0.0), (1.0, 0.0)), gone)])
    with pytest.raises(ValueError, match=r"returned shape \(1, 2, 6, 3\), expected \(1, 2, 6, 2\)"):
        Scripted((0,), 0.0, shape=(1, 2, 6, 3)).predict(obs)
    for value, shown in ((np.nan, "nan"), (1e300, "inf")):  # 1e300 overflows float32
        with pytest.raises(ValueError, match=rf"returned {shown} at index \(0, 3, 1\) \(agent,"):
            Scripted((0, 0, 3, 1), value).predict(obs)
    expected = ConstantVelocity().predict(obs)
    forecast = Scripted((0, 1, 2, 0), np.nan).predict(obs)
    assert forecast[1, 2, 0] == 0.0  # read as 0, as the slot is never scored
    np.testing.assert_array_equal(forecast[0], expected[0])


@pytest.mark.parametrize("name", ["cv", "grip", "s2tnet"])
def test_anything_in_unobserved_entries_leaves_the_forecasts_alone(name: str) -> None:
    seen = np.array([False, True, True, False, True, True])
    obs = observation([(line((0.0, 0.0), (1.0, 0.5)), seen), (line((3.0, 1.0), (0.5, 0.0)), seen)])
    filled = obs["history"].copy()
    filled[:, ~seen] = np.nan
    predictor = make_predictor(name, "highway" if name != "cv" else None)
    expected = predictor.predict(obs)
    np.testing.assert_array_equal(predictor.predict({**obs, "history": filled}), expected)


def test_unknown_name_lists_the_registered_names_and_suggests() -> None:
    with pytest.raises(ValueError) as error:
        make_predictor("cvv")
    message = str(error.value)
    assert "'cvv'" in message and "Did you mean 'cv'?" in message
    for name in registered_predictors():
        assert name in message


def test_cv_takes_no_checkpoint() -> None:
    assert isinstance(make_predictor("cv"), ConstantVelocity)
    with pytest.raises(ValueError, match="takes no checkpoint"):
        make_predictor("cv", "weights.pt")


class Stationary(Predictor):
    """Everyone stays at their last history position (padding included)."""

    name = "stationary"

    def predict_batch(self, history, history_mask, category):
        return np.repeat(history[:, :, -1:, :2], 6, axis=2)


def test_user_class_via_register_predictor() -> None:
    register_predictor("test-stationary", Stationary)
    assert "test-stationary" in registered_predictors()
    predictor = make_predictor("test-stationary")
    obs = observation([(line((1.0, 1.0), (1.0, 0.0)), np.ones(6, bool))])
    np.testing.assert_allclose(predictor.predict(obs)[0], np.tile([6.0, 1.0], (6, 1)))
    with pytest.raises(TypeError, match="Predictor subclass"):
        register_predictor("not-a-predictor", dict)
    with pytest.raises(TypeError, match="Predictor does not define predict_batch"):
        register_predictor("abstract", Predictor)
    with pytest.raises(ValueError, match="'cv' is s2t_gym's ConstantVelocity; register Stat"):
        register_predictor("cv", Stationary)
    assert make_predictor("cv").__class__ is ConstantVelocity
    register_predictor("test-stationary", Scripted)  # a user's own name may be taken again
    assert predictor_class("test-stationary") is Scripted


def test_user_class_via_module_and_class_name(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    (tmp_path / "my_predictors.py").write_text(
        textwrap.dedent(
            """
            import numpy as np
            from s2t_gym.predictors import Predictor

            class Zero(Predictor):
                def predict_batch(self, history, history_mask, category):
                    return np.zeros(history.shape[:2] + (6, 2), np.float32)
            """
        )
    )
    monkeypatch.syspath_prepend(str(tmp_path))
    predictor = make_predictor("my_predictors:Zero")
    assert type(predictor).__name__ == "Zero"
    assert predictor_class("my_predictors:Zero") is type(predictor)
    with pytest.raises(ValueError, match="cannot import predictor"):
        make_predictor("my_predictors:Missing")
    with pytest.raises(ValueError, match="cannot import predictor"):
        make_predictor("no_such_module_here:Zero")
    with pytest.raises(ValueError, match="not a Predictor subclass"):
        make_predictor("my_predictors:np")
