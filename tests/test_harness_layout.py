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


@pytest.mark.slow
@pytest.mark.parametrize("sig", ["SIGTERM", "SIGINT"])
def test_a_signal_ends_the_bench_with_one_line_and_no_files(tmp_path, sig):
    """``python -m benchmarks.runner`` stopped by SIGTERM or Ctrl-C while a part runs (in its
    child): one ``interrupted:`` line, exit 128 + the signal, no traceback, no bench.json, and
    the part's child process gone with it (issue 28)."""
    import os
    import signal
    import time

    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    out = tmp_path / "out"
    p = subprocess.Popen([sys.executable, "-m", "benchmarks.runner", "--quick", "--only",
                          "hashgrid", "-o", str(out)], cwd=ROOT, env=env,
                         stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)  # fmt: skip
    deadline = time.monotonic() + 120
    children: list[int] = []
    while not children and time.monotonic() < deadline:  # a part's child is running
        time.sleep(0.2)
        kids = Path(f"/proc/{p.pid}/task/{p.pid}/children")
        children = [int(c) for c in kids.read_text().split()] if kids.exists() else []
    assert children, "the bench started no child"
    time.sleep(1.0)
    p.send_signal(getattr(signal, sig))
    _, err = p.communicate(timeout=120)
    num = getattr(signal, sig).value
    assert p.returncode == 128 + num and "Traceback" not in err, err[-2000:]
    assert err.strip().splitlines()[-1] == f"interrupted: {sig}", err[-2000:]
    assert not (out / "bench.json").exists()
    time.sleep(0.5)
    assert all(not Path(f"/proc/{c}").exists() or "zombie" in Path(f"/proc/{c}/status")
               .read_text().lower() for c in children), children  # fmt: skip
