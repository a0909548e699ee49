"""The README's promises: its Python example runs, its commands exist."""

from __future__ import annotations

import re
from pathlib import Path

import pytest

REPO_ROOT = Path(__file__).resolve().parents[1]
README = (REPO_ROOT / "README.md").read_text()


def code_blocks(language: str) -> list[str]:
    return re.findall(rf"^```{language}\n(.*?)^```", README, flags=re.S | re.M)


def test_the_example_runs(
    data_dir: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    examples = [block for block in code_blocks("python") if block.startswith("import")]
    assert len(examples) == 1
    # The example finds the data as ../shared/data/apolloscape from the repository root.
    monkeypatch.chdir(REPO_ROOT)
    exec(compile(examples[0], "README.md", "exec"), {"__name__": "readme_example"})
    lines = capsys.readouterr().out.splitlines()
    assert "result_" in lines[0] and "reward" in lines[0]
    # The constant-velocity row of Table 1 on the held-out files (benchmarks/RESULTS.md).
    assert lines[1] == "cv {'WSADE': 1.2, 'ADEv': 2.075, 'ADEp': 0.646, 'ADEb': 1.864}"
    assert lines[2].startswith("still {'WSADE': ")


def test_the_two_set_up_commands_are_make_targets_and_ci_runs_the_tests() -> None:
    assert code_blocks("bash")[0].split() == ["make", "demo", "make", "test"]
    makefile = (REPO_ROOT / "Makefile").read_text()
    for target in ("demo", "test", "lint", "format", "bench"):
        assert re.search(rf"^{target}:", makefile, flags=re.M), target
    ci = (REPO_ROOT / ".ci" / "run").read_text()
    assert ci.startswith("#!/usr/bin/env bash\n") and "set -euo pipefail" in ci
    assert re.search(r"^make test$", ci, flags=re.M)
