"""The ``s2t-gym`` command line on real data slices."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import tempfile
import textwrap
from pathlib import Path

import numpy as np
import pytest

from s2t_gym.atomic import write_json_atomic
from s2t_gym.cli import COMMANDS, Command, main
from s2t_gym.data import load_windows, select_files
from s2t_gym.metrics import TABLE_COLUMNS, DisplacementMetrics
from s2t_gym.predictors import ConstantVelocity, Predictor

SLICE = "result_9048_1_frame.txt"


def evaluate_args(data_dir: Path, *extra: str) -> list[str]:
    return [
        "evaluate", "--predictor", "cv", "--data-dir", str(data_dir), "--files", SLICE,
        "--max-windows", "25", "--quiet", *extra,
    ]  # fmt: skip


def direct_result(
    data_dir: Path, predictor: Predictor, files: list[str], stride: int = 1, limit: int = 0
) -> dict[str, float]:
    """The metric over the first ``limit`` windows (0: all) of ``files``, scored directly."""
    scenes = load_windows(select_files(data_dir, files), stride)
    if limit:
        scenes = scenes[np.arange(limit)]
    metrics = DisplacementMetrics()
    metrics.update_scenes(predictor.predict(scenes.observation()), scenes)
    return metrics.result()


def assert_same_scores(cli: dict[str, float], direct: dict[str, float]) -> None:
    for key, value in direct.items():
        assert cli[key] == pytest.approx(value, rel=1e-9), key


def test_evaluate_prints_table_1_and_writes_json(
    data_dir: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "cv.json"
    assert main(evaluate_args(data_dir, "--json", str(out))) == 0
    printed = capsys.readouterr().out.splitlines()
    assert printed[0].split() == ["predictor", "windows", *TABLE_COLUMNS]
    assert printed[1].split()[:2] == ["cv", "25"]
    result = json.loads(out.read_text())
    counts = [f"count_{k}{c}" for k in ("ADE", "FDE") for c in "vpb"]
    assert set(result) == {"predictor", "windows", *TABLE_COLUMNS, *counts}
    assert result["windows"] == 25 and result["predictor"] == "cv"
    # The same numbers as scoring the first 25 windows of the file directly.
    assert_same_scores(result, direct_result(data_dir, ConstantVelocity(), [SLICE], limit=25))
    printed_wsade = float(printed[1].split()[2])
    assert printed_wsade == pytest.approx(result["WSADE"], abs=5e-5)
    assert [p.name for p in tmp_path.iterdir()] == ["cv.json"]  # no temporary file left


def test_fail_above_sets_the_exit_code(
    data_dir: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "score.json"
    assert main(evaluate_args(data_dir, "--json", str(out))) == 0
    wsade = json.loads(out.read_text())["WSADE"]
    assert main(evaluate_args(data_dir, "--fail-above", str(wsade + 0.01))) == 0
    assert main(evaluate_args(data_dir, "--fail-above", repr(wsade))) == 0  # at it: not above
    capsys.readouterr()
    assert main(evaluate_args(data_dir, "--fail-above", str(wsade - 0.01))) == 1
    assert "is above --fail-above" in capsys.readouterr().err
    just_below = f"{wsade:.4f}" if round(wsade, 4) < wsade else f"{wsade - 5e-5:.4f}"
    assert main(evaluate_args(data_dir, "--fail-above", just_below)) == 1
    assert f"WSADE {wsade!r} is above --fail-above {float(just_below)}" in capsys.readouterr().err


def test_user_predictor_by_module_and_class(
    data_dir: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    (tmp_path / "cli_user_predictor.py").write_text(
        textwrap.dedent(
            """
            import numpy as np
            from s2t_gym.predictors import Predictor

            class StandStill(Predictor):
                def predict_batch(self, history, history_mask, category):
                    return np.repeat(history[:, :, -1:, :2], 6, axis=2)
            """
        )
    )
    monkeypatch.syspath_prepend(str(tmp_path))
    out = tmp_path / "still.json"
    args = evaluate_args(data_dir, "--json", str(out))
    args[args.index("cv")] = "cli_user_predictor:StandStill"
    assert main(args) == 0
    result = json.loads(out.read_text())
    assert result["predictor"] == "cli_user_predictor:StandStill" and result["windows"] == 25
    from cli_user_predictor import StandStill

    assert_same_scores(result, direct_result(data_dir, StandStill(), [SLICE], limit=25))
    assert (
        result["WSADE"] != direct_result(data_dir, ConstantVelocity(), [SLICE], limit=25)["WSADE"]
    )


def test_split_stride_and_checkpoint_choose_what_is_scored(data_dir: Path, tmp_path: Path) -> None:
    from s2t_gym.data.splits import VALIDATION_FILES
    from s2t_gym.predictors import make_predictor

    out = tmp_path / "scores.json"
    common = ["evaluate", "--data-dir", str(data_dir), "--quiet", "--json", str(out)]
    assert main([*common, "--predictor", "cv", "--split", "validation"]) == 0
    result = json.loads(out.read_text())
    assert result["windows"] == 722
    assert_same_scores(result, direct_result(data_dir, ConstantVelocity(), list(VALIDATION_FILES)))
    assert main([*common, "--predictor", "cv", "--files", SLICE, "--stride", "3"]) == 0
    result = json.loads(out.read_text())
    assert_same_scores(result, direct_result(data_dir, ConstantVelocity(), [SLICE], stride=3))
    assert result["windows"] == len(load_windows(select_files(data_dir, [SLICE]), 3).history)
    window = ["--predictor", "s2tnet", "--files", SLICE, "--max-windows", "4"]
    assert main([*common, *window, "--checkpoint", "heldout"]) == 0
    heldout = json.loads(out.read_text())
    assert_same_scores(
        heldout, direct_result(data_dir, make_predictor("s2tnet", "heldout"), [SLICE], limit=4)
    )
    assert main([*common, *window]) == 0
    assert json.loads(out.read_text())["WSADE"] != heldout["WSADE"]  # the shipped default


BAD_ARGUMENTS = {
    "unknown predictor": (["--predictor", "cvv"], "unknown predictor 'cvv'"),
    "abstract predictor": (
        ["--predictor", "s2t_gym.predictors.base:Predictor"],
        "Predictor does not define predict_batch",
    ),
    "missing file": (["--files", "result_0000_0_frame.txt"], "no such training sequence"),
    "bad stride": (["--stride", "0"], "--stride: expected a positive integer"),
    "bad max windows": (["--max-windows", "many"], "--max-windows: expected a positive integer"),
    "nan gate": (["--fail-above", "nan"], "--fail-above: expected a finite number"),
    "unknown source": (["--source", "apolloscap"], "Did you mean 'apolloscape'?"),
    "bad data dir": (["--data-dir", "/nonexistent/apolloscape"], "not an ApolloScape folder"),
    "json folder missing": (
        ["--json", "/nonexistent/scores.json"],
        "--json: the folder /nonexistent of /nonexistent/scores.json does not exist",
    ),
    "negative seed": (["--seed", "-1"], "--seed: expected an integer >= 0, got -1"),
    "json a folder": (["--json", "/tmp"], "--json: /tmp is a folder; name the file to write in it"),
    "split and files": (["--split", "train"], "--split and --files both choose the files"),
    "too few agent slots": (["--max-agents", "5"], "or more (s2t-gym: --max-agents)"),
    "too tight a bound": (["--position-limit", "1"], "(raise position_limit; s2t-gym: --posi"),
}


@pytest.mark.parametrize("case", sorted(BAD_ARGUMENTS))
def test_bad_arguments_give_one_line_and_exit_2(
    data_dir: Path, case: str, capsys: pytest.CaptureFixture[str]
) -> None:
    extra, message = BAD_ARGUMENTS[case]
    args = evaluate_args(data_dir)
    for flag, value in zip(extra[::2], extra[1::2], strict=True):
        if flag in args:
            args[args.index(flag) + 1] = value
        else:
            args += [flag, value]
    try:
        code = main(args)
    except SystemExit as error:  # argparse's own usage errors
        code = error.code
    assert code == 2
    captured = capsys.readouterr()
    assert captured.out == ""
    lines = captured.err.strip().splitlines()
    assert len(lines) == 1 and message in lines[0], captured.err


def test_bad_data_file_is_one_line_from_the_console_script(tmp_path: Path) -> None:
    broken = tmp_path / "prediction_test.txt"
    broken.write_text("200 1 1 1.0 2.0 0 4 2 1.5 0.1\n201 1 9 1.0 2.0 0 4 2 1.5 0.1\n")
    command = [sys.executable, "-m", "s2t_gym.cli", "export", "--predictor", "cv",
               "--test-file", str(broken), "--out", str(tmp_path / "out.txt")]  # fmt: skip
    done = subprocess.run(command, capture_output=True, text=True, timeout=120)
    assert done.returncode == 2
    assert "Traceback" not in done.stderr
    assert done.stderr.strip() == (
        f"s2t-gym export: error: {broken}, line 2: field object_type: unknown type 9, "
        "expected one of 1, 2, 3, 4, 5"
    )
    assert not (tmp_path / "out.txt").exists()


def test_help_lists_the_commands(capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as error:
        main(["--help"])
    assert error.value.code == 0
    out = capsys.readouterr().out
    assert "evaluate" in out and "export" in out


def constant_velocity_in_global_coordinates(raw: np.ndarray, history: np.ndarray) -> dict:
    """(frame, object) -> (type, x, y): CV written out plainly on the raw test rows."""
    expected = {}
    for frames in history:
        rows = raw[np.isin(raw[:, 0], frames)]
        for obj in np.unique(rows[rows[:, 0] == frames[-1], 1]):
            track = rows[rows[:, 1] == obj]
            track = track[np.argsort(track[:, 0])]
            first, last = track[0], track[-1]
            span = last[0] - first[0]
            velocity = (last[3:5] - first[3:5]) / span if span else np.zeros(2)
            for k in range(1, 7):
                xy = last[3:5] + velocity * k
                expected[(int(frames[-1]) + k, int(obj))] = (int(last[2]), *xy)
    return expected


def test_export_writes_the_leaderboard_format(data_dir: Path, tmp_path: Path) -> None:
    test_path = data_dir / "prediction_test" / "prediction_test.txt"
    out = tmp_path / "prediction_result.txt"
    assert (
        main(["export", "--predictor", "cv", "--data-dir", str(data_dir), "--out", str(out)]) == 0
    )
    lines = out.read_text().splitlines()
    fields = [line.split() for line in lines]
    assert {len(f) for f in fields} == {5}
    rows = np.array(fields, np.float64)
    assert (rows[:, :3] == np.round(rows[:, :3])).all()
    assert all("." not in f[0] + f[1] + f[2] for f in fields[:100])
    # Frames ascending, so every frame's rows form one block.
    assert (np.diff(rows[:, 0]) >= 0).all()

    raw = np.loadtxt(test_path, ndmin=2)
    history = np.unique(raw[:, 0]).reshape(-1, 6)
    assert len(history) == 415
    expected_frames = (history[:, -1:] + np.arange(1, 7)).ravel()
    np.testing.assert_array_equal(np.unique(rows[:, 0]), expected_frames)
    expected = constant_velocity_in_global_coordinates(raw, history)
    got = {(int(r[0]), int(r[1])): (int(r[2]), r[3], r[4]) for r in rows}
    assert len(got) == len(rows) == len(expected)
    assert got.keys() == expected.keys()
    assert any(t == 5 for t, _, _ in got.values())  # type 5 objects are submitted too
    for key, (kind, x, y) in expected.items():
        assert got[key][0] == kind, key
        # Millimetre output plus float32 centred coordinates.
        assert abs(got[key][1] - x) < 2e-3 and abs(got[key][2] - y) < 2e-3, key
    assert sorted(os.listdir(tmp_path)) == ["prediction_result.txt"]


def test_results_are_written_atomically_with_the_usual_mode(tmp_path: Path) -> None:
    out = tmp_path / "scores.json"
    out.write_text("old")
    previous = os.umask(0o022)
    try:
        write_json_atomic(out, {"WSADE": float("nan"), "nested": {"ADEv": 1.5}})
    finally:
        os.umask(previous)
    assert json.loads(out.read_text()) == {"WSADE": None, "nested": {"ADEv": 1.5}}
    assert out.stat().st_mode & 0o777 == 0o644
    assert [p.name for p in tmp_path.iterdir()] == ["scores.json"]
    with pytest.raises(FileNotFoundError, match="does not exist"):
        write_json_atomic(tmp_path / "missing" / "scores.json", {})


def test_fail_above_on_a_source_without_pedestrians_or_cyclists(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "highway.json"
    args = ["evaluate", "--predictor", "cv", "--source", "highway", "--episodes", "1",
            "--max-frames", "20", "--quiet", "--json", str(out)]  # fmt: skip
    assert main([*args, "--fail-above", "1000"]) == 0
    result = json.loads(out.read_text())
    assert result["WSADE"] is None and result["count_ADEp"] == 0 and result["count_ADEv"] > 0
    capsys.readouterr()
    # Judged on the vehicles alone: WSADE renormalised over the categories present is ADEv.
    assert main([*args, "--fail-above", str(result["ADEv"] - 1e-6)]) == 1
    printed = capsys.readouterr().err.split("WSADE over v ")[1].split(" is above")[0]
    assert float(printed) == pytest.approx(result["ADEv"], rel=1e-12)


def test_apolloscape_options_are_rejected_by_another_source(
    capsys: pytest.CaptureFixture[str],
) -> None:
    args = ["evaluate", "--predictor", "cv", "--source", "highway", "--episodes", "1",
            "--data-dir", "/somewhere"]  # fmt: skip
    assert main(args) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "unknown option 'data_dir'" in err[0]


def test_a_subcommand_whose_module_is_missing_is_one_line(
    monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    broken = Command("s2t_gym.no_such_module", "a missing module")
    monkeypatch.setitem(COMMANDS, "broken", broken)
    assert main(["broken"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err == [
        "s2t-gym broken: error: not available here (No module named 's2t_gym.no_such_module')"
    ]
    # The other commands are unaffected.
    assert main(["export", "--predictor", "cvv", "--out", "unused.txt"]) == 2
    assert "unknown predictor 'cvv'" in capsys.readouterr().err


def test_compile_asks_for_a_learned_predictor(
    data_dir: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    assert main([*evaluate_args(data_dir), "--compile"]) == 2
    assert "--compile: predictor 'cv' has no torch model" in capsys.readouterr().err


def test_compile_runs_a_learned_predictor_through_torch_compile(
    data_dir: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """``--compile`` reaches ``torch.compile``; the stand-in returns the model (no minutes of
    inductor), so the scores are the eager ones."""
    import torch

    compiled = []
    monkeypatch.setattr(
        torch, "compile", lambda model, **options: compiled.append(options) or model
    )
    args = ["evaluate", "--predictor", "s2tnet", "--data-dir", str(data_dir), "--files", SLICE,
            "--max-windows", "2", "--quiet"]  # fmt: skip
    assert main([*args, "--compile"]) == 0
    assert compiled == [{"dynamic": True}]


def test_test_rotations_set_the_learned_predictors_averaging(
    data_dir: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    from s2t_gym.evaluation import evaluate
    from s2t_gym.predictors import make_predictor

    args = ["evaluate", "--predictor", "s2tnet", "--data-dir", str(data_dir), "--files", SLICE,
            "--max-windows", "3", "--quiet"]  # fmt: skip
    scores = {}
    for rotations in (1, 3):
        out = tmp_path / f"r{rotations}.json"
        assert main([*args, "--test-rotations", str(rotations), "--json", str(out)]) == 0
        scores[rotations] = json.loads(out.read_text())["WSADE"]
    predictor = make_predictor("s2tnet")
    predictor.test_rotations = 3
    expected = evaluate(predictor, data_dir=data_dir, files=[SLICE], max_windows=3, progress=False)
    assert scores[3] == pytest.approx(expected.result()["WSADE"], rel=1e-6)
    assert scores[1] != scores[3]
    assert main(evaluate_args(data_dir, "--test-rotations", "2")) == 2
    assert "--test-rotations: predictor 'cv' has no learned model" in capsys.readouterr().err
    with pytest.raises(SystemExit) as error:
        main(evaluate_args(data_dir, "--test-rotations", "0"))
    assert error.value.code == 2
    assert "--test-rotations: expected a positive integer, got 0" in capsys.readouterr().err


def test_forecasts_that_are_not_finite_are_one_line_and_write_nothing(
    data_dir: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys
) -> None:
    (tmp_path / "bad_forecasts.py").write_text(
        textwrap.dedent(
            """
            import numpy as np
            from s2t_gym.predictors import ConstantVelocity

            class FirstSlotNan(ConstantVelocity):
                def predict_batch(self, history, history_mask, category):
                    out = super().predict_batch(history, history_mask, category)
                    out[:, 0] = np.nan
                    return out
            """
        )
    )
    monkeypatch.syspath_prepend(str(tmp_path))
    out = tmp_path / "prediction_result.txt"
    bad = ["--predictor", "bad_forecasts:FirstSlotNan"]
    assert main(["export", *bad, "--data-dir", str(data_dir), "--out", str(out)]) == 2
    assert not out.exists()
    lines = capsys.readouterr().err.strip().splitlines()
    assert len(lines) == 1 and "prediction_test.txt, its blocks as scenes in file order" in lines[0]
    assert "FirstSlotNan.predict_batch returned nan at index (0, 0, 0, 0)" in lines[0]
    args = evaluate_args(data_dir)
    args[args.index("cv")] = bad[1]
    assert main(args) == 2
    lines = capsys.readouterr().err.strip().splitlines()
    assert len(lines) == 1 and f"episode '{SLICE}', windows 0 to 24: FirstSlot" in lines[0]


def test_an_output_that_cannot_be_written_is_refused_before_any_work(
    data_dir: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys
) -> None:
    # As for a read-only folder (permission bits alone do not stop root, who may run this).
    writable = os.access
    monkeypatch.setattr(
        os, "access", lambda path, mode: Path(path) != tmp_path and writable(path, mode)
    )
    with pytest.raises(SystemExit) as error:
        main(evaluate_args(data_dir) + ["--json", str(tmp_path / "scores.json")])
    assert error.value.code == 2
    assert (
        f"--json: {tmp_path / 'scores.json'}: cannot write in {tmp_path}" in capsys.readouterr().err
    )
    assert main(["record", "--episodes", "1", "--max-frames", "12", "--out", str(tmp_path)]) == 2
    assert f"--out {tmp_path}: cannot write in it" in capsys.readouterr().err
    monkeypatch.undo()

    def refused(*args, **kwargs):
        raise PermissionError(13, "Permission denied")

    monkeypatch.setattr(tempfile, "mkstemp", refused)  # the folder turned read-only later
    with pytest.raises(
        PermissionError, match=rf"{tmp_path / 'x.json'}: cannot write in {tmp_path} \(Perm"
    ):
        write_json_atomic(tmp_path / "x.json", {})


def test_a_recording_too_short_for_a_window_is_refused(tmp_path: Path, capsys) -> None:
    with pytest.raises(SystemExit) as error:
        main(["record", "--episodes", "1", "--max-frames", "5", "--out", str(tmp_path)])
    assert error.value.code == 2
    assert "--max-frames: expected an integer >= 12 (one window), got 5" in capsys.readouterr().err


def test_a_crash_in_a_users_predictor_exits_3_with_its_traceback(
    data_dir: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys
) -> None:
    (tmp_path / "cli_broken_predictor.py").write_text(
        textwrap.dedent(
            """
            from s2t_gym.predictors import Predictor

            class Broken(Predictor):
                def predict_batch(self, history, history_mask, category):
                    return [][1]
            """
        )
    )
    args = evaluate_args(data_dir, "--fail-above", "9")
    args[args.index("cv")] = "cli_broken_predictor:Broken"
    monkeypatch.chdir(tmp_path)  # beside the module, which is not on Python's path yet
    assert main(args) == 2
    assert "cli_broken_predictor is in the current folder, which is not on Python's path: run " \
        "with PYTHONPATH=." in capsys.readouterr().err  # fmt: skip
    monkeypatch.syspath_prepend(str(tmp_path))
    assert main(args) == 3  # not 1, a failed gate
    err = capsys.readouterr().err
    assert "Traceback" in err and "return [][1]" in err
    assert err.strip().splitlines()[-1] == "s2t-gym evaluate: unexpected IndexError"


def test_an_interrupted_command_says_so(monkeypatch, capsys) -> None:
    import s2t_gym.cli.export

    def interrupted(args):
        raise KeyboardInterrupt  # Ctrl-C: no message of its own

    monkeypatch.setattr(s2t_gym.cli.export, "run", interrupted)
    assert main(["export", "--predictor", "cv", "--out", "sub.txt"]) == 130
    assert capsys.readouterr().err == "s2t-gym export: interrupted\n"
