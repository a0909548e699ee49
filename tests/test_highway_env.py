"""s2t_gym/HighwayPrediction-v0 and ``s2t-gym record``: real highway-env traffic."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import warnings

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env as gymnasium_check_env
from stable_baselines3.common.env_checker import check_env as sb3_check_env

import s2t_gym
from s2t_gym.cli import main
from s2t_gym.data.apolloscape import load_windows, read_sequence
from s2t_gym.evaluation import evaluate

ENV_ID = "s2t_gym/HighwayPrediction-v0"
SMALL = {"max_frames": 16, "max_agents": 32}

# SB3 reads the 3-D history Box as an image, and actions are positions in metres.
SB3_ALLOWED = ("is an image", "image space", "resolution for an image", "normalized Box action")


def test_checkers_pass() -> None:
    env = gym.make(ENV_ID, **SMALL)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        gymnasium_check_env(env.unwrapped)
        sb3_check_env(env.unwrapped)
    unexpected = [
        str(w.message)
        for w in caught
        if "out of date" not in str(w.message)
        and not any(text in str(w.message) for text in SB3_ALLOWED)
    ]
    assert unexpected == []


def test_only_vehicles_are_scored_and_the_reward_is_minus_adev() -> None:
    env = gym.make(ENV_ID, scenario="highway-fast-v0", **SMALL)
    cv = s2t_gym.make_predictor("cv")
    observation, info = env.reset(seed=3)
    assert info["source"] == "highway" and info["sequence"].startswith("highway-fast-v0_seed")
    assert set(np.unique(observation["category"])) <= {0, 1}
    terminated = False
    while not terminated:
        observation, reward, terminated, truncated, info = env.step(cv.predict(observation))
        assert info["ADEp"] is None and info["ADEb"] is None
        assert info["count_ADEv"] > 0
        assert reward == pytest.approx(-info["ADEv"])
        assert not truncated
    assert info["num_windows"] == SMALL["max_frames"] - 11


def test_same_seed_same_traffic_other_seed_other_traffic() -> None:
    env = gym.make(ENV_ID, scenario="roundabout-v0", **SMALL)
    first, info = env.reset(seed=11)
    again, info_again = env.reset(seed=11)
    other, info_other = env.reset(seed=12)
    assert info["sequence"] == info_again["sequence"] != info_other["sequence"]
    assert np.array_equal(first["history"], again["history"])
    assert not np.array_equal(first["history"], other["history"])


def test_deterministic_across_processes() -> None:
    code = (
        "import gymnasium as gym, numpy as np, s2t_gym, hashlib\n"
        f"env = gym.make({ENV_ID!r}, scenario='merge-v0', max_frames=14)\n"
        "obs, info = env.reset(seed=5)\n"
        "print(info['sequence'], hashlib.sha256(obs['history'].tobytes()).hexdigest())\n"
    )
    outputs = [
        subprocess.run(
            [sys.executable, "-c", code],
            capture_output=True,
            text=True,
            check=True,
            env={**os.environ, "PYTHONHASHSEED": str(hash_seed)},
        ).stdout
        for hash_seed in (1, 2)
    ]
    assert outputs[0] == outputs[1] and outputs[0].startswith("merge-v0_seed")


def test_unknown_options_and_bad_values_are_clear_errors() -> None:
    with pytest.raises(ValueError, match="did you mean 'scenario'"):
        gym.make(ENV_ID, scenari="merge-v0")
    with pytest.raises(ValueError, match="Did you mean 'merge-v"):
        gym.make(ENV_ID, scenario="merge-v9")
    with pytest.raises(ValueError, match="max_frames: expected an int >= 12"):
        gym.make(ENV_ID, max_frames=5)
    # The recorded ego chooses highway-env's meta-actions; racetrack's ego steers.
    with pytest.raises(ValueError, match="'racetrack-v0': its ego takes ContinuousAction"):
        gym.make(ENV_ID, scenario="racetrack-v0")
    with pytest.raises(ValueError, match="ego_policy"):
        gym.make(ENV_ID, ego_policy="fast")
    env = gym.make(ENV_ID, **SMALL)
    with pytest.raises(ValueError, match="no named ones"):
        env.reset(options={"episode": "highway-fast-v0_seed1"})
    with pytest.raises(ValueError, match="no option 'vehicle_count' .did you mean 'vehicles_co"):
        gym.make(ENV_ID, highway_env_config={"vehicle_count": 10})  # highway-env would ignore it
    with pytest.raises(ValueError, match=r"config\['simulation_frequency'\]: frames are 0.5 s"):
        gym.make(ENV_ID, highway_env_config={"simulation_frequency": 15})
    with pytest.raises(TypeError, match="highway_env_config: expected a dict"):
        gym.make(ENV_ID, highway_env_config=[("vehicles_count", 10)])


def test_highway_env_options_reach_the_simulated_traffic() -> None:
    def agents_at_the_first_window(**options) -> int:
        observation, _ = gym.make(ENV_ID, **SMALL, **options).reset(seed=0)
        return int(observation["history_mask"][:, -1].sum())

    fewer = agents_at_the_first_window(highway_env_config={"vehicles_count": 10})
    assert fewer == 11 < agents_at_the_first_window()  # 10 others and the ego


def test_rgb_array_frame_is_not_blank() -> None:
    env = gym.make(ENV_ID, render_mode="rgb_array", **SMALL)
    observation, _ = env.reset(seed=0)
    env.step(s2t_gym.make_predictor("cv").predict(observation))
    frame = env.render()
    assert frame.ndim == 3 and frame.shape[2] == 3 and frame.dtype == np.uint8
    assert frame.std() > 5 and len(np.unique(frame.reshape(-1, 3), axis=0)) > 10


def test_evaluate_on_highway_reports_vehicles_only(caplog) -> None:
    with caplog.at_level("WARNING", logger="s2t_gym.evaluation"):
        result = evaluate(
            "cv", source="highway", episodes=2, seed=0, progress=False, max_frames=16
        ).result()
    # Simulated traffic has no pedestrian or cyclist to miss, so no warning about them.
    assert "no scored pairs" not in caplog.text
    assert result["count_ADEv"] > 0 and result["count_ADEp"] == 0
    assert np.isfinite(result["ADEv"]) and np.isnan(result["ADEp"])
    assert result["windows"] == 2 * 5


def test_record_command_writes_identical_files_that_load_back(
    tmp_path, capsys, monkeypatch
) -> None:
    args = ["record", "--scenario", "merge-v0", "--episodes", "2", "--seed", "3"]
    args += ["--max-frames", "14", "--quiet"]
    assert main([*args, "--out", str(tmp_path / "a")]) == 0
    assert main([*args, "--out", str(tmp_path / "b")]) == 0
    assert "wrote 2 episodes of merge-v0" in capsys.readouterr().out
    names = sorted(p.name for p in (tmp_path / "a").iterdir())
    assert names == ["merge-v0_seed3.txt", "merge-v0_seed4.txt"]
    for name in names:
        assert (tmp_path / "a" / name).read_bytes() == (tmp_path / "b" / name).read_bytes()
        sequence = read_sequence(tmp_path / "a" / name)
        assert sequence.frame_id.max() == 13
    first = (tmp_path / "a" / names[0]).read_bytes()
    assert main([*args, "--out", str(tmp_path / "a")]) == 0  # the same recordings again
    longer = [a if a != "14" else "16" for a in args]
    assert main([*longer, "--out", str(tmp_path / "a")]) == 2
    assert "another recording of this scenario and seed is there" in capsys.readouterr().err
    assert (tmp_path / "a" / names[0]).read_bytes() == first
    windows = load_windows(sorted((tmp_path / "a").iterdir()))
    assert windows.batch_size == 2 * 3
    # Files of one's own need no ApolloScape folder; two of one name are two episodes.
    monkeypatch.delenv("S2T_APOLLOSCAPE_DIR", raising=False)
    same_name = [str(tmp_path / folder / names[0]) for folder in ("a", "b")]
    assert main(["evaluate", "--predictor", "cv", "--files", *same_name, "--quiet"]) == 0
    assert capsys.readouterr().out.splitlines()[1].split()[:2] == ["cv", "6"]


def test_recordings_are_scored_and_trained_on_with_what_fits_them(tmp_path, capsys, caplog):
    # merge-v0 with an idle ego: seed 0 ends in a crash before 12 frames, seed 1 does not.
    args = ["record", "--scenario", "merge-v0", "--ego-policy", "idle", "--episodes", "2"]
    args += ["--seed", "0", "--max-frames", "12", "--quiet", "--out", str(tmp_path)]
    assert main(args) == 0
    out = capsys.readouterr().out
    assert "1 of them highway-env ended" in out and "learn: merge-v0_seed0.txt" in out
    short, full = (str(tmp_path / f"merge-v0_seed{seed}.txt") for seed in (0, 1))
    with pytest.warns(UserWarning, match="trained on other traffic .* not merge-v0's"):
        assert main(["evaluate", "--predictor", "s2tnet", "--files", full, "--quiet"]) == 0
    assert "no scored pairs" not in caplog.text  # recordings hold no pedestrian to miss
    assert gym.make("s2t_gym/ApolloScape-v0", files=[full]).unwrapped.source.categories == (1, 2)

    train = ["train", "--predictor", "s2tnet", "--steps", "1", "--threads", "1"]
    train += ["--out", str(tmp_path / "m.pt")]
    recipe = ["--recipe", "highway", "--decay-steps", "0"]  # the shipped weights' recordings
    refused = [
        (["--train-files", full], "(merge-v0_seed1.txt, ...) are highway-env recordings"),
        (recipe, "(highway-fast-v0_seed0.txt, ...) are highway-env recordings"),
        (["--train-files", full, "--val-files", short], "merge-v0_seed0.txt ...: no window"),
    ]
    for options, message in refused:
        assert main([*train, *options]) == 2
        assert message in capsys.readouterr().err
    (tmp_path / "prediction_train").mkdir()
    os.replace(full, tmp_path / "prediction_train" / "merge-v0_seed1.txt")
    assert main([*train, "--data-dir", str(tmp_path)]) == 2  # a folder of recordings
    assert "(merge-v0_seed1.txt, ...) are highway-env recordings" in capsys.readouterr().err
    assert not (tmp_path / "m.pt").exists()
    for split in ("validation", "train"):  # ApolloScape's split, not the folder's
        assert (
            main(["evaluate", "--predictor", "cv", "--data-dir", str(tmp_path), "--split", split])
            == 2
        )
        assert "lacks 8 of the 8 it holds out" in capsys.readouterr().err


def test_record_command_rejects_bad_options(tmp_path, capsys) -> None:
    assert main(["record", "--scenario", "highway-fats-v0", "--out", str(tmp_path)]) == 2
    assert "Did you mean 'highway-fast-v0'" in capsys.readouterr().err
    assert main(["record", "--scenario", "racetrack-v0", "--out", str(tmp_path)]) == 2
    assert "its ego takes ContinuousAction" in capsys.readouterr().err
    code = main(["record", "--simulation-frequency", "5", "--out", str(tmp_path)])
    assert code == 2 and "positive multiple of 2" in capsys.readouterr().err
    (tmp_path / "file").write_text("")
    assert main(["record", "--out", str(tmp_path / "file"), "--episodes", "1"]) == 2
    assert "not a folder" in capsys.readouterr().err
    with pytest.raises(SystemExit) as error:
        main(["record", "--seed", "-1", "--out", str(tmp_path / "never")])
    assert error.value.code == 2 and "--seed: expected an integer >= 0" in capsys.readouterr().err
    assert json.dumps(os.listdir(tmp_path)) == '["file"]'
    assert main(["record", "--out", ""]) == 2
    assert "--out: name the folder" in capsys.readouterr().err


def test_evaluate_command_on_highway_writes_the_library_numbers(tmp_path, capsys) -> None:
    out = tmp_path / "highway.json"
    args = ["evaluate", "--source", "highway", "--scenario", "merge-v0", "--episodes", "2"]
    assert main([*args, "--seed", "100", "--predictor", "cv", "--quiet", "--json", str(out)]) == 0
    assert "ADEv" in capsys.readouterr().out
    written = json.loads(out.read_text())
    expected = evaluate(
        "cv", source="highway", scenario="merge-v0", episodes=2, seed=100, progress=False
    ).result()
    assert written["ADEv"] == pytest.approx(expected["ADEv"]) and written["ADEp"] is None
    assert written["windows"] == expected["windows"] > 0


def test_docstring_example_runs() -> None:
    import doctest

    import s2t_gym.envs.highway

    assert doctest.testmod(s2t_gym.envs.highway, raise_on_error=True).attempted > 0
