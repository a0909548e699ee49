"""The benchmark scripts run as files and as modules, and print what they write."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

import s2t_gym

ROOT = Path(__file__).resolve().parents[1]
SCRIPTS = sorted(p.stem for p in (ROOT / "benchmarks").glob("*.py") if p.stem != "machine")


def run(*args: str, data_dir: Path | None = None) -> str:
    env = {**os.environ, "S2T_APOLLOSCAPE_DIR": str(data_dir or "")}
    done = subprocess.run(
        [sys.executable, *args], cwd=ROOT, env=env, capture_output=True, text=True, timeout=300
    )
    assert done.returncode == 0, done.stderr
    return done.stdout


def test_every_benchmark_starts_both_ways():
    # One interpreter for all of them: each import is the cost of torch once.
    code = "\n".join(
        [
            "import runpy, sys",
            "for name in sys.argv[1:]:",
            "    for how in ('file', 'module'):",
            "        sys.argv = [name, '--help']",
            "        try:",
            "            if how == 'file':",
            "                runpy.run_path(f'benchmarks/{name}.py', run_name='__main__')",
            "            else:",
            "                runpy.run_module(f'benchmarks.{name}', run_name='__main__')",
            "        except SystemExit as stop:",
            "            assert stop.code == 0, (name, how, stop.code)",
            "        print(name, how)",
        ]
    )
    printed = run("-c", code, *SCRIPTS).split("\n")
    assert len(SCRIPTS) >= 9
    assert all(f"{name} {how}" in printed for name in SCRIPTS for how in ("file", "module"))


def test_table_1_benchmark_prints_and_writes_the_library_s_scores(tmp_path, data_dir):
    out = tmp_path / "accuracy.json"
    args = ["--predictors", "cv", "--stride", "6", "--json", str(out)]
    printed = run("benchmarks/accuracy.py", *args, data_dir=data_dir)
    written = json.loads(out.read_text())["results"]["cv"]
    expected = s2t_gym.evaluate("cv", data_dir=data_dir, split="validation", stride=6)
    assert written["WSADE"] == pytest.approx(expected.result()["WSADE"], rel=1e-12)
    row = next(line.split() for line in printed.splitlines() if line.startswith("cv "))
    assert (float(row[2]), float(row[6])) == (
        round(written["WSADE"], 4),
        round(written["WSFDE"], 4),
    )
