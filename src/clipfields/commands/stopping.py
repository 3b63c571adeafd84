"""How the long commands (``label``, ``train``, ``build``) end on SIGINT, SIGTERM and a full
disk: one ``interrupted:`` or ``error:`` line saying what was saved and the exact command that
resumes, exit code 128 + the signal's number (130 for SIGINT, 143 for SIGTERM) or 2.

Python ends a process on SIGTERM at once, skipping ``finally`` blocks; :func:`sigterm_raises`
makes it an exception (:class:`~clipfields.train.Terminated`, a ``KeyboardInterrupt``) instead,
so temp files of interrupted writes are removed on the way out as for Ctrl-C. Training itself
defers both signals to the end of the current step and checkpoints there
(:class:`~clipfields.train.StopRequest`).
"""

from __future__ import annotations

import shlex
import signal
import sys
import threading
from contextlib import contextmanager
from pathlib import Path

from clipfields.errors import ClipFieldsError
from clipfields.runs import DatasetFolder, RunFolder
from clipfields.train import Terminated, TrainingStopped, is_disk_full


def command_line(args, resume: bool = False, drop=()) -> str:
    """The command being run, as a shell line (``--resume`` added with ``resume``; flags in
    ``drop`` left out)."""
    argv = [a for a in (getattr(args, "_argv", None) or sys.argv[1:]) if a not in drop]
    if resume and "--resume" not in argv:
        argv.append("--resume")
    return "clipfields " + shlex.join(argv)


@contextmanager
def sigterm_raises():
    """In the main thread, SIGTERM raises :class:`~clipfields.train.Terminated` while the
    block runs (the previous handler is restored after)."""

    if threading.current_thread() is not threading.main_thread():
        yield
        return

    def handler(signum, frame):
        raise Terminated(signum)

    old = signal.signal(signal.SIGTERM, handler)
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, old)


def interrupted(e: BaseException, saved: str, resume: str) -> int:
    """Print the ``interrupted:`` line for ``e`` (a KeyboardInterrupt); returns the exit code."""
    signum = getattr(e, "signum", None) or signal.SIGINT
    name = signal.Signals(signum).name
    print(f"interrupted: {name}; {saved}; resume with: {resume}", file=sys.stderr)
    return 128 + int(signum)


def disk_full(e: BaseException, saved: str, resume: str) -> int:
    """Print the ``error:`` line of a full disk; returns the exit code (2)."""
    where = getattr(e, "filename", None)
    detail = f"writing {where}" if where else " ".join(str(e).split())[:200]
    print(
        f"error: no space left on device ({detail}); {saved}; free some space, then resume "
        f"with: {resume}",
        file=sys.stderr,
    )
    return 2


def dataset_saved(out: Path) -> str:
    """What a dataset folder holds after an interrupted build, in words."""
    out = Path(out)
    if DatasetFolder(out).meta.is_file():
        return f"the dataset {out} is complete"
    chunks = DatasetFolder(out).saved_chunks()
    if chunks is None:
        return f"nothing of the dataset {out} was saved yet"
    if not chunks:
        return f"no chunk of frames of the dataset {out} was finished yet"
    last = chunks[-1].get("frames", [None, None])[-1]
    return f"{len(chunks)} chunk(s) of frames of the dataset {out} are saved (up to frame {last})"


def run_saved(run_dir: Path) -> str:
    """What a run folder holds, in words (its last checkpoint's step)."""
    run_dir = Path(run_dir)
    step = RunFolder(run_dir).checkpoint_step()
    if step is None:
        return f"the run {run_dir} holds no checkpoint yet"
    return f"the run {run_dir} holds the checkpoint of step {step}"


def stopped_training(e, resume: str) -> int:
    """The ``interrupted:`` line of a :class:`~clipfields.train.TrainingStopped`."""
    of = f" of {e.target}" if e.target else ""
    if e.saved_step == e.step:
        saved = f"training stopped at step {e.step}{of}, checkpoint saved in {e.run_dir}"
    else:
        saved = (f"training stopped at step {e.step}{of}, but its checkpoint could not be "
                 f"written (disk full); {run_saved(e.run_dir)}")  # fmt: skip
    return interrupted(e, saved, resume)


def guarded(body, saved, resume) -> int:
    """Run ``body()`` (a command's work) with SIGTERM raising; a signal or a full disk ends it
    with one line: ``saved()`` says what the output folder holds and ``resume()`` is the command
    that goes on. Other errors propagate (the CLI prints user errors as ``error:`` lines)."""

    try:
        with sigterm_raises():
            return body()
    except TrainingStopped as e:
        return stopped_training(e, resume())
    except KeyboardInterrupt as e:
        return interrupted(e, saved(), resume())
    except Exception as e:
        if isinstance(e, ClipFieldsError) or not is_disk_full(e):
            raise
        return disk_full(e, saved(), resume())
