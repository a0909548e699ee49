"""evaluate(): pooled over every window through the env, equal to the metric computed directly."""

from __future__ import annotations

import itertools
import warnings
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest

import s2t_gym
from s2t_gym.data import load_windows, select_files
from s2t_gym.evaluation import evaluate
from s2t_gym.metrics import DisplacementMetrics
from s2t_gym.predictors import ConstantVelocity

FILES = ["result_9048_1_frame.txt", "result_9049_4_frame.txt", "result_9050_2_frame.txt"]


def direct_metrics(data_dir, files, stride=1, limit=None) -> DisplacementMetrics:
    windows = load_windows(select_files(data_dir, files), stride)
    if limit is not None:
        windows = windows[np.arange(limit)]
    metrics = DisplacementMetrics()
    prediction = s2t_gym.make_predictor("cv").predict(windows.observation())
    metrics.update(
        prediction,
        windows.future,
        windows.future_mask,
        windows.future_category,
        windows.considered,
    )
    return metrics


@pytest.mark.parametrize("batched", [False, True])
def test_cv_through_the_env_equals_the_metric_on_load_windows(data_dir, batched):
    metrics = evaluate(
        "cv", data_dir=data_dir, files=FILES, stride=2, progress=False, batched=batched
    )
    expected = direct_metrics(data_dir, FILES, stride=2).result()
    result = metrics.result()
    assert result["windows"] == expected["windows"] == 13 + 31 + 41
    assert result.keys() == expected.keys()
    for key, value in expected.items():
        assert result[key] == pytest.approx(value, rel=1e-12), key
    assert np.isfinite(result["WSADE"]) and result["count_ADEp"] > 0


def test_window_by_window_the_numbers_are_identical_to_the_direct_metric(data_dir):
    windows = load_windows(select_files(data_dir, FILES))
    prediction = s2t_gym.make_predictor("cv").predict(windows.observation())
    direct = DisplacementMetrics()
    for i in range(windows.batch_size):
        one = windows[i]
        direct.update(
            prediction[i : i + 1], one.future, one.future_mask, one.future_category, one.considered
        )
    assert evaluate("cv", data_dir=data_dir, files=FILES, progress=False).result() == (
        direct.result()
    )


def test_the_batched_path_gives_identical_numbers(data_dir):
    stepped = evaluate("cv", data_dir=data_dir, files=FILES, progress=False)
    batched = evaluate(
        "cv", data_dir=data_dir, files=FILES, progress=False, batched=True, batch_size=7
    )
    assert stepped.result() == batched.result()
    assert stepped.ade_sum == batched.ade_sum and stepped.fde_sum == batched.fde_sum


def test_a_given_accumulator_scores_the_run_and_is_returned(data_dir):
    first = evaluate("cv", data_dir=data_dir, files=FILES[:1], progress=False)
    both = evaluate("cv", data_dir=data_dir, files=FILES[1:], progress=False, metrics=first)
    assert both is first
    expected = evaluate("cv", data_dir=data_dir, files=FILES, progress=False).result()
    for key, value in expected.items():
        assert both.result()[key] == pytest.approx(value, rel=1e-12), key
    with pytest.raises(TypeError, match="metrics must be a DisplacementMetrics"):
        evaluate("cv", data_dir=data_dir, files=FILES, progress=False, metrics={})


@pytest.mark.parametrize("batched", [False, True])
def test_max_windows_scores_the_first_windows_in_file_order(data_dir, batched):
    calls = []
    metrics = evaluate(
        "cv",
        data_dir=data_dir,
        files=FILES,
        max_windows=30,
        batched=batched,
        progress=lambda done, total: calls.append((done, total)),
    )
    assert calls == [(i, 30) for i in range(1, 31)]
    expected = direct_metrics(data_dir, FILES, limit=30).result()
    assert metrics.result() == pytest.approx(expected, rel=1e-12)


def test_an_env_can_be_given_and_is_left_open(data_dir):
    env = gym.make("s2t_gym/ApolloScape-v0", data_dir=data_dir, files=FILES[1:], stride=4)
    metrics = evaluate(s2t_gym.make_predictor("cv"), env, progress=False)
    assert metrics.result() == pytest.approx(
        direct_metrics(data_dir, FILES[1:], stride=4).result(), rel=1e-12
    )
    env.reset(seed=0)
    with pytest.raises(ValueError, match=r"options \['stride'\] cannot change an existing env"):
        evaluate("cv", env, stride=2)


def test_a_number_of_file_episodes_draws_files_without_repeats(data_dir):
    env = s2t_gym.PredictionEnv(data_dir=data_dir, files=FILES, stride=3)
    lengths = {name: env.reset(options={"episode": name})[1]["num_windows"] for name in FILES}
    for seed in range(4):
        metrics = evaluate("cv", env, episodes=2, seed=seed, progress=False)
        assert metrics.windows in {a + b for a, b in itertools.combinations(lengths.values(), 2)}
    everything = evaluate("cv", env, episodes=len(FILES), seed=0, progress=False)
    in_order = evaluate("cv", env, progress=False).result()  # the same files, other sum order
    assert everything.result() == pytest.approx(in_order, rel=1e-12)
    with pytest.raises(ValueError, match=f"has {len(FILES)} episodes; each is played once"):
        evaluate("cv", env, episodes=len(FILES) + 1, progress=False)


def test_bad_arguments_raise(data_dir):
    with pytest.raises(ValueError, match="max_windows: expected an int >= 1, got 0"):
        evaluate("cv", data_dir=data_dir, max_windows=0)
    with pytest.raises(ValueError, match="unknown predictor 'cvv'"):
        evaluate("cvv", data_dir=data_dir)
    with pytest.raises(TypeError, match="got <class .*ConstantVelocity'>; pass an instance of it"):
        evaluate(ConstantVelocity, data_dir=data_dir)
    with pytest.raises(ValueError, match="did you mean 'stride'"):
        evaluate("cv", data_dir=data_dir, strides=2)
    with pytest.raises(TypeError, match="episodes must be a list of names"):
        evaluate("cv", data_dir=data_dir, episodes=FILES[0])
    with pytest.raises(ValueError, match="episodes is empty; pass None to play every episode"):
        evaluate("cv", data_dir=data_dir, episodes=[])
    with pytest.raises(ValueError, match=rf"episodes \['{FILES[0]}'\] are named more than once"):
        evaluate("cv", data_dir=data_dir, episodes=[FILES[0], FILES[1], FILES[0]])
    stem = Path(FILES[0]).stem  # the same file by its stem
    with pytest.raises(ValueError, match=rf"episodes '{FILES[0]}' and '{stem}' are the same one"):
        evaluate("cv", data_dir=data_dir, episodes=[FILES[0], stem])


def test_a_source_that_loads_afresh_each_time_plays_every_episode(data_dir, monkeypatch):
    env = s2t_gym.PredictionEnv(data_dir=data_dir, files=FILES, stride=6)
    source = env.unwrapped.source
    cached = source.sample_episode

    def afresh(rng, episode=None):  # a copy per call: the copies may share an address
        windows = cached(rng, episode)
        return windows[np.arange(windows.batch_size)]

    monkeypatch.setattr(source, "sample_episode", afresh)
    metrics = evaluate("cv", env, progress=False)
    assert metrics.windows == sum(cached(None, name).batch_size for name in FILES)


def test_a_run_missing_a_category_warns_that_wsade_is_nan(data_dir, caplog):
    with caplog.at_level("WARNING", logger="s2t_gym.evaluation"):
        metrics = evaluate("cv", data_dir=data_dir, files=FILES[1:2], max_windows=1, progress=False)
    assert np.isnan(metrics.result()["WSADE"]) and metrics.ade_count["b"] == 0
    assert "no scored pairs of categories b in 1 windows" in caplog.text


def test_episodes_shorter_than_a_window_are_skipped_with_a_warning(data_dir, tmp_path, caplog):
    """A recorded drive that ended early has no window: skipped and named, not fatal."""
    (real,) = select_files(data_dir, FILES[:1])
    lines = real.read_text().splitlines()
    first_frames = sorted({int(line.split()[0]) for line in lines})[:6]
    short = tmp_path / "short_drive.txt"
    short.write_text("\n".join(x for x in lines if int(x.split()[0]) in first_frames) + "\n")
    with caplog.at_level("WARNING", logger="s2t_gym.evaluation"):
        metrics = evaluate("cv", data_dir=data_dir, files=[str(short), str(real)], progress=False)
    assert "skipped 1 of 2 episodes, each shorter than one window: short_drive.txt" in caplog.text
    alone = evaluate("cv", data_dir=data_dir, files=[str(real)], progress=False)
    assert metrics.result() == alone.result()
    with pytest.raises(s2t_gym.EpisodeTooShort, match="short_drive.txt: spans 6 frames"):
        evaluate("cv", data_dir=data_dir, files=[str(short)], progress=False)


def test_weights_recorded_on_another_scenario_are_flagged():
    s2tnet = s2t_gym.make_predictor("s2tnet", traffic="highway")
    with pytest.warns(UserWarning, match="trained on highway-fast-v0 traffic, not merge-v0"):
        evaluate(s2tnet, source="highway", scenario="merge-v0", episodes=1, max_windows=1,
                 max_frames=12, progress=False)  # fmt: skip
    apolloscape = s2t_gym.make_predictor("grip", "apolloscape")
    message = r"trained on other traffic \(result_\d+_\d+_frame.txt, ...\), not highway-fast-v0's"
    with pytest.warns(UserWarning, match=message):
        evaluate(apolloscape, source="highway", episodes=1, max_windows=1, max_frames=12,
                 progress=False)  # fmt: skip


def test_a_learned_predictor_named_for_a_highway_env_gets_the_highway_weights():
    env = gym.make("s2t_gym/HighwayPrediction-v0", max_frames=13)
    by_name = evaluate("s2tnet", env, episodes=1, progress=False).result()
    highway = evaluate(s2t_gym.make_predictor("s2tnet", "highway"), env, episodes=1, progress=False)
    with pytest.warns(UserWarning, match="trained on other traffic"):
        apolloscape = evaluate(
            s2t_gym.make_predictor("s2tnet", "apolloscape"), env, episodes=1, progress=False
        )
    for key in ("ADEv", "FDEv"):  # highway traffic holds vehicles only
        assert by_name[key] == highway.result()[key] != apolloscape.result()[key]


def test_scoring_sequences_the_weights_learned_is_flagged(data_dir):
    from s2t_gym.data.splits import VALIDATION_FILES

    options = {"data_dir": data_dir, "files": VALIDATION_FILES[:2], "max_windows": 1}
    learned = s2t_gym.make_predictor("grip", "apolloscape")
    with pytest.warns(UserWarning, match=r"trained on 2 of the 2 sequences scored .* not held-out"):
        evaluate(learned, progress=False, **options)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        evaluate(s2t_gym.make_predictor("grip", "heldout"), progress=False, **options)
