"""One writer per folder (:func:`clipfields.runs.writer_lock`, issue 28): a second process
writing a run or dataset folder is refused with one error naming the holder; the lock is
re-entrant within a process, leaves no file behind and dies with its holder (even by SIGKILL).
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import pytest

from clipfields.runs import LOCK_FILE, FolderBusyError, writer_lock

ENV = {**os.environ, "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}


def _holder(folder: Path) -> subprocess.Popen:
    """A child process that takes ``folder``'s lock, says so on stdout, and sleeps."""
    code = textwrap.dedent(f"""
        import sys, time
        from clipfields.runs import writer_lock
        with writer_lock({str(folder)!r}, "training into it"):
            print("held", flush=True)
            time.sleep(600)
    """)
    p = subprocess.Popen([sys.executable, "-c", code], env=ENV, stdout=subprocess.PIPE, text=True)
    assert p.stdout.readline().strip() == "held"
    return p


def test_the_lock_is_reentrant_in_a_process_and_leaves_nothing(tmp_path):
    run = tmp_path / "run"
    with writer_lock(run) as folder:
        assert folder == run and (run / LOCK_FILE).read_text() == f"{os.getpid()}\nwriting it\n"
        with writer_lock(run):  # an update holds its run while the training it runs takes it
            assert (run / LOCK_FILE).is_file()
        assert (run / LOCK_FILE).is_file()  # still held by the outer holder
        (run / "config.json").write_text("{}")
    assert not (run / LOCK_FILE).exists() and (run / "config.json").is_file()
    with writer_lock(tmp_path / "unused"):  # a folder made for the lock, left empty: gone
        pass
    assert not (tmp_path / "unused").exists()


def test_a_second_process_is_refused_until_the_holder_dies(tmp_path):
    run = tmp_path / "run"
    p = _holder(run)
    try:
        with pytest.raises(FolderBusyError) as e, writer_lock(run, "building a dataset into it"):
            pass
        msg = str(e.value)
        assert msg == (f"{run}: process {p.pid} is already training into it; wait for it to "
                       "finish or choose another folder")  # fmt: skip
    finally:
        p.send_signal(signal.SIGKILL)
        p.wait()
    # the kernel released the dead holder's lock: its stale file blocks no one
    assert (run / LOCK_FILE).exists()
    with writer_lock(run):
        pass
    assert not (run / LOCK_FILE).exists()


@pytest.mark.slow
def test_two_trainings_into_one_run_folder(tmp_path):
    """``clipfields train --resume`` of a run another ``clipfields train`` is writing: one error
    line, exit 2, while the first trains on; stopped, the run resumes as usual."""
    from clipfields.dataset import save_dataset
    from test_train import synthetic_dataset

    save_dataset(synthetic_dataset(n=2000), tmp_path / "ds")
    small = ["--seed", "3", "--grid-levels", "4", "--grid-log2-table-size", "12", "--hidden",
             "32", "--batch-size", "256", "--backend", "torch", "--precision", "fp32"]  # fmt: skip
    cmd = [sys.executable, "-m", "clipfields", "train", str(tmp_path / "ds"), "-o",
           str(tmp_path / "run"), *small]  # fmt: skip
    first = subprocess.Popen([*cmd, "--steps", "100000", "--stop", "steps", "--checkpoint-every", "20"], env=ENV,
                             stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)  # fmt: skip
    try:
        deadline = time.monotonic() + 120
        while not (tmp_path / "run" / "state.json").exists():  # training, its lock held
            assert first.poll() is None and time.monotonic() < deadline, first.stderr.read()
            time.sleep(0.2)
        # a second writer of the same run (a new training would be refused anyway: the
        # folder holds a run by now)
        second = subprocess.run([sys.executable, "-m", "clipfields", "train", "--resume", "-o",
                                 str(tmp_path / "run"), "--steps", "10"], env=ENV,
                                capture_output=True, text=True, timeout=300)  # fmt: skip
        lines = [ln for ln in second.stderr.splitlines() if ln.strip()]
        assert second.returncode == 2 and "Traceback" not in second.stderr, second.stderr
        assert lines[-1] == (f"error: {tmp_path / 'run'}: process {first.pid} is already "
                             "training into it; wait for it to finish or choose another "
                             "folder"), second.stderr  # fmt: skip
        assert first.poll() is None  # the first one was not disturbed
    finally:
        first.send_signal(signal.SIGINT)
        first.wait(timeout=120)
    resume = subprocess.run([sys.executable, "-m", "clipfields", "train", "--resume", "-o",
                             str(tmp_path / "run"), "--steps", "1"], env=ENV,
                            capture_output=True, text=True, timeout=300)  # fmt: skip
    assert resume.returncode == 0, resume.stderr
    assert not (tmp_path / "run" / LOCK_FILE).exists()
