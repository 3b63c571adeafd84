"""SIGKILL during training (issue 9): ``clipfields train`` is killed at seeded random moments,
resumed (``--resume``, or started again when it died before its first checkpoint), and the
finished run's weights and optimizer state must equal an uninterrupted run's bit for bit. After
every kill, each file with a final name must be complete (parses, and the checksums state.json
records match), so a partial file is never taken for a complete one.
"""

from __future__ import annotations

import json
import os
import random
import re
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from safetensors import safe_open
from safetensors.torch import load_file

from clipfields.dataset import save_dataset
from clipfields.files import sha256_file
from clipfields.runs import LOCK_FILE
from conftest import count

STEPS = 120
TRAIN_ARGS = ["--steps", str(STEPS), "--seed", "7", "--grid-levels", "4",
              "--grid-log2-table-size", "12", "--hidden", "32", "--batch-size", "512",
              "--checkpoint-every", "3", "--backend", "torch", "--precision", "fp32"]  # fmt: skip
ENV = {**os.environ, "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}
COMPLETE_NAMES = ("config.json", "state.json", "model.safetensors", "optimizer.safetensors",
                  "scene.safetensors")  # fmt: skip


KILLED_AT: list = []  # the checkpointed step found after each kill (None: before the first)


def _cli(*args) -> list[str]:
    return [sys.executable, "-m", "clipfields", *map(str, args)]


@pytest.fixture(scope="module")
def setup(tmp_path_factory):
    from test_train import synthetic_dataset

    root = tmp_path_factory.mktemp("kill")
    save_dataset(synthetic_dataset(n=4000), root / "ds")
    p = subprocess.run(_cli("train", root / "ds", "-o", root / "ref", *TRAIN_ARGS), env=ENV,
                       capture_output=True, text=True, timeout=300)  # fmt: skip
    assert p.returncode == 0, p.stderr[-3000:]
    train_seconds = float(re.search(r"in ([0-9.]+) s", p.stdout).group(1))
    return root, max(train_seconds, 0.2)


def check_no_partial_file_is_final(run: Path) -> bool:
    """Every file under its final name is whole (parses; temp files are the only partial ones)
    and matches the checksums state.json records. Returns False (instead of failing) in one
    case: the kill landed between a checkpoint's commit point (the optimizer's rename) and
    state.json, so whole files are one checkpoint newer than state.json; resume rolls them
    forward (``train.recover_checkpoint``, ``test_kill_between_checkpoint_renames``)."""
    if not run.exists():
        return True
    metas = {}
    for name in COMPLETE_NAMES:
        p = run / name
        if not p.exists():
            continue
        if p.suffix == ".json":
            json.loads(p.read_text())
        else:
            load_file(str(p))
            with safe_open(str(p), framework="pt") as f:
                metas[name] = f.metadata() or {}
    for p in run.iterdir():
        # temp files (ours end in .tmp; safetensors' own start with .tmp) may be partial; a
        # killed writer's lock file stays (the kernel released its lock: it blocks no one)
        assert (
            p.name in COMPLETE_NAMES
            or p.name in ("cache", LOCK_FILE)
            or p.name.endswith(".tmp")
            or p.name.startswith(".tmp")
        ), p
    state = run / "state.json"
    if not state.exists():
        return True
    st = json.loads(state.read_text())
    stale = [n for n, d in st["sha256"].items() if sha256_file(run / n) != d]
    for n in stale:  # only ever a whole, newer checkpoint file: never a partial one
        assert int(metas[n]["step"]) > st["step"], (n, metas[n], st["step"])
    return not stale


def _same_run(a: Path, b: Path) -> None:
    for name in ("model.safetensors", "optimizer.safetensors"):
        ta, tb = load_file(str(a / name)), load_file(str(b / name))
        assert ta.keys() == tb.keys(), name
        for k in ta:
            assert ta[k].dtype == tb[k].dtype and ta[k].equal(tb[k]), f"{name}:{k}"
    ca, cb = (json.loads((r / "config.json").read_text()) for r in (a, b))
    assert ca["step"] == cb["step"] == STEPS and ca["finished"] and cb["finished"]


def _train_cmd(root: Path, run: Path) -> list[str]:
    """Resume when there is a checkpoint; otherwise (re)start the run."""
    if (run / "state.json").exists() or (run / "optimizer.safetensors").exists():
        return _cli("train", "-o", run, "--resume", *TRAIN_ARGS)
    return _cli("train", root / "ds", "-o", run, *TRAIN_ARGS)


def _kill_after(cmd, run: Path, delay: float) -> int:
    """Start ``cmd``; once it has (re)written ``run/config.json`` (training starts right after),
    wait ``delay`` s and SIGKILL it. Returns the exit status (0 if it finished first)."""
    cfg = run / "config.json"
    before = cfg.stat().st_mtime_ns if cfg.exists() else None
    proc = subprocess.Popen(cmd, env=ENV, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    t_end = time.monotonic() + 120
    while proc.poll() is None and time.monotonic() < t_end:
        try:
            if cfg.stat().st_mtime_ns != before:
                break
        except FileNotFoundError:
            pass
        time.sleep(0.005)
    try:
        proc.wait(timeout=delay)
    except subprocess.TimeoutExpired:
        proc.send_signal(signal.SIGKILL)
        proc.wait(timeout=60)
    return proc.returncode


@pytest.mark.parametrize(
    "trial", [0, pytest.param(1, marks=pytest.mark.slow), pytest.param(2, marks=pytest.mark.slow)]
)
def test_sigkill_training_resumes_to_the_same_weights(setup, tmp_path, trial):
    root, train_seconds = setup
    rng = random.Random(1000 + trial)
    run = tmp_path / "run"
    kills = 0
    for _ in range(3):  # up to three kills at random moments, then let it finish
        st = run / "state.json"
        left = STEPS - (json.loads(st.read_text())["step"] if st.exists() else 0)
        # a moment inside this invocation's training loop
        rc = _kill_after(
            _train_cmd(root, run), run, rng.uniform(0.0, 0.9) * train_seconds * left / STEPS
        )
        if rc == 0:
            break  # finished before the kill
        assert rc == -signal.SIGKILL, rc
        kills += 1
        KILLED_AT.append(json.loads(st.read_text())["step"] if st.exists() else None)
        if not check_no_partial_file_is_final(run):
            # between a checkpoint's commit point and state.json: resume rolls it forward
            count("kills inside a checkpoint's rename window (rolled forward on resume)")
            KILLED_AT[-1] = "window"
    p = subprocess.run(_train_cmd(root, run), env=ENV, capture_output=True, text=True, timeout=300)
    assert p.returncode == 0, p.stderr[-3000:]
    assert check_no_partial_file_is_final(run)
    _same_run(root / "ref", run)
    count("kill/resume trials (training)")
    count("SIGKILLs during training", kills)
    print(f"trial {trial}: checkpointed step after each kill so far: {KILLED_AT}")


@pytest.mark.slow
def test_kill_between_checkpoint_renames(setup, tmp_path):
    """A kill after ``model.safetensors`` was renamed into place but before ``state.json`` was
    (``save_checkpoint`` renames optimizer, model, then writes state.json) leaves files newer than
    the state; resuming must still work (from either checkpoint), not refuse the run."""

    root = setup[0]
    run, later = tmp_path / "run", tmp_path / "later"
    args = [a if a != str(STEPS) else "6" for a in TRAIN_ARGS]  # --steps 6
    p = subprocess.run(_cli("train", root / "ds", "-o", run, *args), env=ENV,
                       capture_output=True, text=True, timeout=300)  # fmt: skip
    assert p.returncode == 0, p.stderr[-2000:]
    shutil.copytree(run, later)
    args9 = [a if a != str(STEPS) else "9" for a in TRAIN_ARGS]
    p = subprocess.run(_cli("train", "-o", later, "--resume", *args9), env=ENV,
                       capture_output=True, text=True, timeout=300)  # fmt: skip
    assert p.returncode == 0, p.stderr[-2000:]
    # the state of step 6 beside the optimizer and model of step 9: the kill window
    shutil.copyfile(later / "optimizer.safetensors", run / "optimizer.safetensors")
    shutil.copyfile(later / "model.safetensors", run / "model.safetensors")
    p = subprocess.run(_cli("train", "-o", run, "--resume", *args9), env=ENV,
                       capture_output=True, text=True, timeout=300)  # fmt: skip
    assert p.returncode == 0, p.stderr[-500:]
    _same_files(later, run)


def _same_files(a: Path, b: Path) -> None:
    for name in ("model.safetensors", "optimizer.safetensors"):
        ta, tb = load_file(str(a / name)), load_file(str(b / name))
        assert ta.keys() == tb.keys() and all(ta[k].equal(tb[k]) for k in ta), name
