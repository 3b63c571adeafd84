"""SIGINT and SIGTERM at seeded random instants of ``clipfields label``, ``train`` and
``build`` (issue 17): each interrupted command prints exactly one ``interrupted:`` line (no
traceback) naming what was saved and the command that resumes, exits 128 + the signal, leaves
no temp file behind; running the command it printed (for training: interrupted again, up to
twice in all) ends with the same result as an uninterrupted run: the same dataset arrays, the
same weights and optimizer state bit for bit.

10 trials (4 train, 4 label, 2 build), slow (~2.5 min of one worker in ``make test`` on
this project's 2-core machine). The counts of interruptions, and where they
landed, are in the reliability summary.
"""

from __future__ import annotations

import json
import os
import random
import re
import shlex
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from relhelp import labelme_folder
from safetensors.torch import load_file

from clipfields.dataset import load_dataset, save_dataset
from conftest import count

pytestmark = pytest.mark.slow

STEPS = 80
TRAIN_ARGS = ["--steps", str(STEPS), "--seed", "7", "--grid-levels", "4",
              "--grid-log2-table-size", "12", "--hidden", "32", "--batch-size", "512",
              "--backend", "torch", "--precision", "fp32"]  # fmt: skip
LABEL_ARGS = ["--text-encoder", "minilm", "--clip", "none", "--frames-per-shard", "8"]
ENV = {**os.environ, "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}
SIGNALS = {"INT": signal.SIGINT, "TERM": signal.SIGTERM}


def _cli(*args) -> list[str]:
    return [sys.executable, "-m", "clipfields", *map(str, args)]


def _run(cmd, timeout=600) -> subprocess.CompletedProcess:
    p = subprocess.run(cmd, env=ENV, capture_output=True, text=True, timeout=timeout)
    assert p.returncode == 0, (cmd, p.stderr[-3000:])
    return p


@pytest.fixture(scope="module")
def setup(tmp_path_factory):
    from labels.synth import write_capture
    from test_train import synthetic_dataset

    root = tmp_path_factory.mktemp("signals")
    save_dataset(synthetic_dataset(n=4000), root / "ds")
    cap = write_capture(root / "cap", n=160)
    lm = labelme_folder(root / "lm", frames=tuple(range(0, 160, 2)))
    p = _run(_cli("train", root / "ds", "-o", root / "ref-run", *TRAIN_ARGS,
                  "--checkpoint-every", "25"))  # fmt: skip
    train_s = float(re.search(r"in ([0-9.]+) s", p.stdout).group(1))
    p = _run(_cli("label", cap, "--labels", f"labelme:{lm}", "-o", root / "ref-ds", *LABEL_ARGS))
    # the labelling itself: the build's total less loading the text model (which comes
    # before progress.json, the marker the signals are timed from)
    label_s = float(re.search(r"total ([0-9.]+)", p.stdout).group(1)) - float(
        re.search(r"model/load ([0-9.]+)", p.stdout).group(1)
    )
    _run(_cli("build", cap, "--labels", f"labelme:{lm}", "-o", root / "ref-build",
              *LABEL_ARGS, *TRAIN_ARGS, "--checkpoint-every", "25"))  # fmt: skip
    print(f"\nsignal trials: uninterrupted training {train_s:.2f} s, labelling {label_s:.2f} s")
    return {"root": root, "cap": cap, "lm": lm, "train_s": max(train_s, 0.2),
            "label_s": max(label_s, 0.1)}  # fmt: skip


def _mtime(p: Path):
    try:
        return p.stat().st_mtime_ns
    except FileNotFoundError:
        return None


def interrupt(cmd, marker: Path, delay: float, sig: int) -> subprocess.CompletedProcess:
    """Start ``cmd``; once it has (re)written ``marker`` (its work starts right after), wait
    ``delay`` s and send ``sig``. Returns the finished process (returncode 0: it finished
    before the signal)."""
    before = _mtime(marker)
    proc = subprocess.Popen(cmd, env=ENV, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True)  # fmt: skip
    t_end = time.monotonic() + 300
    while proc.poll() is None and time.monotonic() < t_end and _mtime(marker) == before:
        time.sleep(0.005)
    try:
        out, err = proc.communicate(timeout=delay)
    except subprocess.TimeoutExpired:
        proc.send_signal(sig)
        out, err = proc.communicate(timeout=300)
    return subprocess.CompletedProcess(cmd, proc.returncode, out, err)


def finished_first(p: subprocess.CompletedProcess, sig: int, done: bool) -> bool:
    """Whether the command finished before the signal: exit 0, or killed by the signal (its
    default action, restored once the work returned) after printing its result with the
    output complete (``done``)."""
    if p.returncode == -sig:
        assert done, ("killed before its work was done", p.stderr[-2000:])
        count("signal trials: landed after the work was done (during exit)")
        return True
    return p.returncode == 0


def _finished_run(run: Path) -> bool:
    try:
        return bool(json.loads((run / "config.json").read_text()).get("finished"))
    except (OSError, ValueError):
        return False


def check_interrupted(p: subprocess.CompletedProcess, sig: int, folders) -> list[str]:
    """One ``interrupted:`` line (the last), no traceback, exit 128 + sig, no temp files;
    returns the command it says resumes."""
    assert p.returncode == 128 + sig, (p.returncode, p.stderr[-3000:])
    assert "Traceback" not in p.stderr, p.stderr[-3000:]
    lines = [ln for ln in p.stderr.splitlines() if ln.startswith("interrupted:")]
    assert len(lines) == 1 and p.stderr.rstrip().splitlines()[-1] == lines[0], p.stderr[-3000:]
    assert lines[0].startswith(f"interrupted: {signal.Signals(sig).name}; "), lines[0]
    for folder in folders:
        temps = [q for q in Path(folder).rglob("*") if q.name.endswith(".tmp")
                 or q.name.startswith(".tmp")] if Path(folder).exists() else []  # fmt: skip
        assert not temps, temps
    resume = shlex.split(lines[0].split("resume with: ", 1)[1])
    assert resume[0] == "clipfields"
    return _cli(*resume[1:])


def same_weights(a: Path, b: Path) -> None:
    for name in ("model.safetensors", "optimizer.safetensors"):
        ta, tb = load_file(str(a / name)), load_file(str(b / name))
        assert ta.keys() == tb.keys(), name
        for k in ta:
            assert ta[k].dtype == tb[k].dtype and ta[k].equal(tb[k]), f"{name}:{k}"
    ca, cb = (json.loads((r / "config.json").read_text()) for r in (a, b))
    assert ca["step"] == cb["step"] == STEPS and ca["finished"] and cb["finished"]


def same_dataset(a: Path, b: Path) -> None:
    da, db = load_dataset(a), load_dataset(b)
    assert da.vocabulary == db.vocabulary
    for k in da.points:
        np.testing.assert_array_equal(da.points[k], db.points[k], err_msg=k)
    np.testing.assert_array_equal(da.text_embeddings, db.text_embeddings)
    np.testing.assert_array_equal(da.scene_xyz, db.scene_xyz)
    np.testing.assert_array_equal(da.scene_rgb, db.scene_rgb)


def landed(line: str) -> str:
    """Where an interruption landed, from its ``interrupted:`` line (for the summary)."""
    m = re.search(r"stopped at step (\d+)", line)
    if m:
        return "before the first step" if m.group(1) == "0" else "mid-training"
    if "is complete" in line:
        return "after labelling, before training"
    return (
        "before the first chunk was saved"
        if "no chunk" in line or "nothing" in line
        else ("mid-labelling")
    )


# Each signal with each checkpoint interval, at random moments, each trial interrupting up to
# twice (12 trials, then 8, before the CI time budget of issue 26: ~15 s each under load; the
# label and build trials below cover the other commands).
TRAIN_TRIALS = [(s, seed, every) for seed, (s, every) in enumerate(
    [("INT", 25), ("TERM", 25), ("INT", 1000), ("TERM", 1000)])]  # fmt: skip


@pytest.mark.parametrize("sig_name, seed, every", TRAIN_TRIALS)
def test_train_signals_resume_to_the_same_weights(setup, tmp_path, sig_name, seed, every):
    """``--checkpoint-every 1000`` (more than the steps): the stop's own checkpoint is the
    run's first, the folder of an interrupted start must resume."""
    sig, rng = SIGNALS[sig_name], random.Random(2000 + seed)
    run = tmp_path / "run"
    cmd = _cli("train", setup["root"] / "ds", "-o", run, *TRAIN_ARGS, "--checkpoint-every",
               every)  # fmt: skip
    finished = False
    for _ in range(2):
        st = run / "state.json"
        left = STEPS - (json.loads(st.read_text())["step"] if st.exists() else 0)
        delay = rng.uniform(0.0, 0.9) * setup["train_s"] * left / STEPS
        p = interrupt(cmd, run / "config.json", delay, sig)
        if finished_first(p, sig, _finished_run(run)):
            finished = True  # (a loaded machine can make the training outrun the delay)
            break
        cmd = check_interrupted(p, sig, [run])
        assert "--resume" in cmd, cmd
        count(f"signal trials: landed {landed(p.stderr.splitlines()[-1])}")
        count(f"signal trials: SIG{sig_name} during training (interruptions)")
    if not finished:
        _run(cmd)
    same_weights(setup["root"] / "ref-run", run)
    count("signal trials (train)")


@pytest.mark.parametrize("sig_name, seed", [("INT", 0), ("TERM", 1), ("INT", 2), ("TERM", 3)])
def test_label_signals_resume_to_the_same_dataset(setup, tmp_path, sig_name, seed):
    sig, rng = SIGNALS[sig_name], random.Random(3000 + seed)
    out = tmp_path / "ds"
    cmd = _cli("label", setup["cap"], "--labels", f"labelme:{setup['lm']}", "-o", out,
               *LABEL_ARGS)  # fmt: skip
    p = interrupt(cmd, out / "progress.json", rng.uniform(0.0, 0.9) * setup["label_s"], sig)
    if not finished_first(p, sig, (out / "meta.json").is_file()):
        cmd2 = check_interrupted(p, sig, [out])
        assert cmd2 == cmd  # the same command resumes
        count(f"signal trials: landed {landed(p.stderr.splitlines()[-1])}")
        count(f"signal trials: SIG{sig_name} during labelling (interruptions)")
        _run(cmd2)
    same_dataset(setup["root"] / "ref-ds", out)
    count("signal trials (label)")


@pytest.mark.parametrize("sig_name, seed", [("INT", 0), ("TERM", 1)])
def test_build_signals_resume_to_the_same_run(setup, tmp_path, sig_name, seed):
    sig, rng = SIGNALS[sig_name], random.Random(4000 + seed)
    run = tmp_path / "run"
    cmd = _cli("build", setup["cap"], "--labels", f"labelme:{setup['lm']}", "-o", run,
               *LABEL_ARGS, *TRAIN_ARGS, "--checkpoint-every", "25")  # fmt: skip
    delay = rng.uniform(0.0, 0.9) * (setup["label_s"] + setup["train_s"])
    p = interrupt(cmd, run / "dataset" / "progress.json", delay, sig)
    if not finished_first(p, sig, _finished_run(run)):
        cmd2 = check_interrupted(p, sig, [run])
        assert cmd2 == cmd
        count(f"signal trials: landed {landed(p.stderr.splitlines()[-1])}")
        count(f"signal trials: SIG{sig_name} during build (interruptions)")
        _run(cmd2)
    same_dataset(setup["root"] / "ref-build" / "dataset", run / "dataset")
    same_weights(setup["root"] / "ref-build", run)
    count("signal trials (build)")
