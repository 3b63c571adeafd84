"""The benchmarks and the experiments live beside the package (issue 26): ``benchmarks/`` and
``experiments/`` at the repository root, run from a checkout (``python -m benchmarks.runner``,
``python -m experiments``), never installed with clipfields and never imported by it (that
part is an import-linter contract, ``make lint``)."""

from __future__ import annotations

import subprocess
import sys
import tomllib
from pathlib import Path

import pytest

from clipfields import cli

ROOT = Path(__file__).resolve().parents[1]
HARNESS = ("benchmarks", "experiments")


def test_the_wheel_holds_clipfields_alone():
    from setuptools import find_packages

    find = tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["setuptools"]["packages"]
    find = find["find"]
    found = []
    for where in find["where"]:
        found += find_packages(where=str(ROOT / where), include=find.get("include", ("*",)))
    assert "clipfields" in found
    assert all(p == "clipfields" or p.startswith("clipfields.") for p in found), found
    for name in HARNESS:
        assert (ROOT / name / "__init__.py").is_file()
    for gone in ("bench", "eval/experiments", "commands/bench.py", "commands/eval.py"):
        assert not (ROOT / "src" / "clipfields" / gone).exists(), gone


def test_the_cli_has_no_bench_or_eval_command(capsys):
    assert not {"bench", "eval"} & set(cli.COMMANDS)
    for name in ("bench", "eval"):
        with pytest.raises(SystemExit) as e:
            cli.build_parser().parse_args([name])
        assert e.value.code == 2
        assert "invalid choice" in capsys.readouterr().err


@pytest.mark.parametrize(
    "module, usage",
    [
        ("benchmarks.runner", "python -m benchmarks.runner"),
        ("experiments", "python -m experiments"),
    ],
)
def test_the_harness_runs_from_the_repository_root(module, usage):
    out = subprocess.run(
        [sys.executable, "-m", module, "--help"], cwd=ROOT, capture_output=True, text=True
    )
    assert out.returncode == 0, out.stderr[-2000:]
    assert out.stdout.startswith(f"usage: {usage}")
