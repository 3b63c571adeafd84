"""A full disk during training and labelling (issue 17), and run folders left by a start that
stopped before its first checkpoint.

In-process, the writer is made to fail with ENOSPC (``save_file`` / ``atomic_write_bytes``);
through real processes, the output lives on a small tmpfs (mounted here when the tests run as
root with the right to mount, as in this project's CI container; skipped, with the reason,
elsewhere). Every case checks the message, that no temp file is left, and that the work is
not lost: the final weights are kept (retried, else rescued whole elsewhere) and equal an
uninterrupted run's.
"""

from __future__ import annotations

import errno
import json
import os
import shlex
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from relhelp import labelme_folder
from safetensors.torch import load_file

import clipfields.train as T
import clipfields.train._checkpoint as checkpoint  # where save_file/SAVE_RETRY_WAITS are looked up
from clipfields.dataset import save_dataset
from clipfields.errors import RunError
from clipfields.files import atomic_write_json
from conftest import count

ENV = {**os.environ, "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}
SMALL = ["--steps", "12", "--seed", "3", "--grid-levels", "4", "--grid-log2-table-size", "12",
         "--hidden", "32", "--batch-size", "256", "--backend", "torch", "--precision", "fp32"]  # fmt: skip


def temps(folder: Path) -> list[Path]:
    return [p for p in Path(folder).rglob("*") if p.name.endswith(".tmp")
            or p.name.startswith(".tmp")]  # fmt: skip


def same_weights(a: Path, b: Path) -> None:
    for name in ("model.safetensors", "optimizer.safetensors"):
        ta, tb = load_file(str(a / name)), load_file(str(b / name))
        assert ta.keys() == tb.keys() and all(ta[k].equal(tb[k]) for k in ta), name


@pytest.fixture(scope="module")
def ds(tmp_path_factory):
    from test_train import synthetic_dataset

    root = tmp_path_factory.mktemp("disk")
    save_dataset(synthetic_dataset(n=2000), root / "ds")
    return root / "ds"


def _cfgs(steps=12, every=5):
    from test_train import SMALL_FIELD, _cfg

    return _cfg(steps=steps, checkpoint_every=every), SMALL_FIELD


@pytest.fixture(scope="module")
def reference(ds, tmp_path_factory):
    run = tmp_path_factory.mktemp("ref") / "run"
    T.train(ds, run, *_cfgs(), progress=False)
    return run


class FullDisk:
    """Makes ``save_file`` (as :mod:`clipfields.train._checkpoint` calls it) raise ENOSPC on chosen calls (after writing part
    of the file, as a real full disk does), counting calls."""

    def __init__(self, monkeypatch, fail_calls):
        self.calls, self.fail = 0, set(fail_calls)
        real = checkpoint.save_file

        def save_file(tensors, path, metadata=None):
            self.calls += 1
            if self.calls in self.fail:
                Path(path).write_bytes(b"\0" * 1000)  # a partial temp file
                raise OSError(errno.ENOSPC, "No space left on device", str(path))
            return real(tensors, path, metadata=metadata)

        monkeypatch.setattr(checkpoint, "save_file", save_file)


def test_final_save_on_a_full_disk_is_retried(ds, reference, tmp_path, monkeypatch, capsys):
    monkeypatch.setattr(checkpoint, "SAVE_RETRY_WAITS", (0.0, 0.0))
    # 12 steps, checkpoints at 5 and 10: calls 1-4; the final save's first try is call 5
    disk = FullDisk(monkeypatch, {5})
    res = T.train(ds, tmp_path / "run", *_cfgs(), progress=False)
    assert res.step == 12 and disk.calls == 7  # the retry wrote model + optimizer
    assert "retrying in 0 s" in capsys.readouterr().err
    assert not temps(tmp_path / "run")
    same_weights(reference, tmp_path / "run")
    count("disk full: cases")


def test_a_full_disk_does_not_throw_the_training_away(ds, reference, tmp_path, monkeypatch,
                                                      capsys):  # fmt: skip
    monkeypatch.setattr(checkpoint, "SAVE_RETRY_WAITS", (0.0,))
    monkeypatch.setenv(T.RESCUE_ENV, str(tmp_path / "rescue"))
    run = tmp_path / "run"
    # the periodic checkpoint of step 10 fails (training goes on), then both tries of the final
    disk = FullDisk(monkeypatch, {3, 5, 6})
    with pytest.raises(RunError) as e:
        T.train(ds, run, *_cfgs(), progress=False)
    msg = str(e.value)
    err = capsys.readouterr().err
    assert "the checkpoint of step 10 was not written (it still holds step 5)" in err
    assert "still holds the checkpoint of step 5" in msg and "\n" not in msg
    rescue = Path(msg.split("saved whole to ")[1].split(" instead")[0])
    assert rescue.parent == tmp_path / "rescue"
    advice = msg.split("`")[-2]  # the last `...` in the message: how to move it back
    assert advice == f"mv -f {rescue}/* {run}/ && rmdir {rescue}", msg
    assert disk.calls == 8  # the rescue's model + optimizer
    assert not temps(run) and not temps(rescue)
    # the rescued folder is a complete, finished run: the same weights as an uninterrupted run
    same_weights(reference, rescue)
    cfg = json.loads((rescue / "config.json").read_text())
    assert cfg["finished"] and cfg["step"] == 12 and cfg["rescued_from"] == str(run.resolve())
    field, _ = T.load_field(rescue)
    assert (rescue / "scene.safetensors").is_file()
    # and the run folder itself still resumes from its last checkpoint, to the same weights
    monkeypatch.undo()
    T.train(None, run, *_cfgs(), resume=True, progress=False)
    same_weights(reference, run)
    # the advice, followed: the rescued run takes the run folder's place and what else the
    # folder held (a build's dataset, which its config names) stays
    (run / "dataset").mkdir()
    (run / "dataset" / "kept.txt").write_text("the dataset")
    subprocess.run(["bash", "-c", advice], check=True)
    assert (run / "dataset" / "kept.txt").read_text() == "the dataset" and not rescue.exists()
    same_weights(reference, run)
    assert json.loads((run / "config.json").read_text())["rescued_from"] == str(run.resolve())
    count("disk full: cases")


def test_an_interrupted_start_resumes_or_restarts_without_cleanup(ds, reference, tmp_path):
    """What a start stopped before its first checkpoint leaves (config.json at step 0, the
    scene, a temp file): ``--resume`` starts it afresh, so does the same command without it,
    and a query says what happened instead of "model.safetensors: missing"."""
    for resume in (True, False):
        run = tmp_path / f"run-{resume}"
        run.mkdir()
        cfg, fc = _cfgs()
        atomic_write_json(run / "config.json", {"run_version": 1, "step": 0, "finished": False,
                                                  "train": cfg.to_dict(), "field": fc.to_dict(),
                                                  "dataset": str(ds)})  # fmt: skip
        (run / "scene.safetensors").write_bytes(b"partial")
        (run / ".model.safetensors.abc.tmp").write_bytes(b"\0" * 100)
        with pytest.raises(RunError, match=r"stopped before its first checkpoint.*resume=True"):
            T.load_field(run)
        if resume:
            T.train(None, run, None, None, resume=True, progress=False)
        else:
            T.train(ds, run, cfg, fc, progress=False)
        assert not temps(run)
        same_weights(reference, run)
        count("interrupted starts resumed")


def _can_mount() -> str | None:
    if os.geteuid() != 0:
        return "not root: cannot mount a small tmpfs to fill"
    probe = Path("/tmp/clipfields-mount-probe")
    probe.mkdir(exist_ok=True)
    p = subprocess.run(["mount", "-t", "tmpfs", "-o", "size=1m", "tmpfs", str(probe)],
                       capture_output=True, text=True)  # fmt: skip
    if p.returncode != 0:
        return f"cannot mount a tmpfs here: {p.stderr.strip()}"
    subprocess.run(["umount", str(probe)], check=True)
    return None


@pytest.fixture
def small_disk(tmp_path):
    """A tmpfs of 1.2 MiB at ``tmp_path / "disk"``, unmounted after the test."""
    why = _can_mount()
    if why:
        pytest.skip(why)
    mnt = tmp_path / "disk"
    mnt.mkdir()
    subprocess.run(["mount", "-t", "tmpfs", "-o", "size=1200k", "tmpfs", str(mnt)], check=True)
    yield mnt
    subprocess.run(["umount", "-l", str(mnt)], check=False)


def _cli(*args):
    return subprocess.run([sys.executable, "-m", "clipfields", *map(str, args)], env=ENV,
                          capture_output=True, text=True, timeout=600)  # fmt: skip


def one_line(p, prefix="error:") -> str:
    assert p.returncode == 2 and "Traceback" not in p.stderr, p.stderr[-3000:]
    last = p.stderr.rstrip().splitlines()[-1]
    assert last.startswith(prefix) and sum(
        ln.startswith(prefix) for ln in p.stderr.splitlines()) == 1, p.stderr[-3000:]  # fmt: skip
    return last


@pytest.mark.slow
def test_train_on_a_real_full_disk(ds, small_disk, tmp_path):
    """``clipfields train`` with its run folder on a 1.2 MiB tmpfs (the optimizer file alone is
    ~1 MiB): one error line, the run rescued whole to $CLIPFIELDS_RESCUE_DIR, nothing left
    half-written on the small disk, and the rescued weights equal a run with room."""
    ref = tmp_path / "ref"
    assert _cli("train", ds, "-o", ref, *SMALL, "--checkpoint-every", "4").returncode == 0
    env_rescue = tmp_path / "rescue"
    ENV[T.RESCUE_ENV], ENV[T.RETRY_ENV] = str(env_rescue), "0"
    try:
        p = _cli("train", ds, "-o", small_disk / "run", *SMALL, "--checkpoint-every", "4")
    finally:
        del ENV[T.RESCUE_ENV], ENV[T.RETRY_ENV]
    line = one_line(p)
    print("\n" + line)
    assert "no space left on device" in line and "saved whole to" in line, line
    assert "warning:" in p.stderr and "training goes on" in p.stderr
    assert not temps(small_disk)
    (rescue,) = list(env_rescue.iterdir())
    same_weights(ref, rescue)
    count("disk full: cases (real tmpfs)")


@pytest.mark.slow
def test_label_on_a_real_full_disk_then_resume(small_disk, tmp_path):
    """``clipfields label`` onto a tmpfs that fills mid-build: one error line saying what is
    saved and the command that resumes; after the disk is enlarged that command finishes the
    same dataset as a build with room."""
    from labels.synth import write_capture

    cap = write_capture(tmp_path / "cap", n=48)
    lm = labelme_folder(tmp_path / "lm", frames=tuple(range(48)))
    # 2 cm voxels (the automatic voxel of this small capture is 5 mm): the 400k disk then
    # holds the first chunks and fills on a later one
    args = ["--labels", f"labelme:{lm}", "--text-encoder", "minilm", "--clip", "none",
            "--frames-per-shard", "4", "--voxel-size", "0.02"]  # fmt: skip
    assert _cli("label", cap, "-o", tmp_path / "ref", *args).returncode == 0
    subprocess.run(["mount", "-o", "remount,size=400k", str(small_disk)], check=True)
    p = _cli("label", cap, "-o", small_disk / "ds", *args)
    line = one_line(p)
    print("\n" + line)
    assert line.startswith("error: no space left on device") and "resume with: " in line, line
    assert "chunk(s) of frames of the dataset" in line, line
    assert not temps(small_disk)
    subprocess.run(["mount", "-o", "remount,size=64m", str(small_disk)], check=True)
    resume = shlex.split(line.split("resume with: ", 1)[1])
    p = subprocess.run([sys.executable, "-m", *resume], env=ENV, capture_output=True, text=True,
                       timeout=600)  # fmt: skip
    assert p.returncode == 0, p.stderr[-2000:]
    assert "resumed at frame" in p.stdout
    from test_rel_signals import same_dataset

    same_dataset(tmp_path / "ref", small_disk / "ds")
    count("disk full: cases (real tmpfs)")


def _fill_to(disk: Path, spare: int) -> None:
    """Remount tmpfs ``disk`` so that only about ``spare`` bytes stay free."""
    st = os.statvfs(disk)
    used = (st.f_blocks - st.f_bfree) * st.f_frsize
    size_k = max(4, (used + spare) // 1024)
    subprocess.run(["mount", "-o", f"remount,size={size_k}k", str(disk)], check=True)


@pytest.fixture(scope="module")
def small_run(ds, tmp_path_factory):
    """A finished small run (``clipfields train`` of :func:`ds`) with its feature cache."""
    from clipfields.runs import run_store

    run = tmp_path_factory.mktemp("small-run") / "run"
    assert _cli("train", ds, "-o", run, *SMALL).returncode == 0
    run_store(run, progress=False)
    return run


@pytest.mark.slow
def test_export_on_a_real_full_disk(small_run, small_disk, tmp_path):
    """``clipfields export`` into a tmpfs too small for the memory: one error line (no SIGBUS:
    the space of every streamed file is reserved before it is mapped), no temp file and no
    memory folder left on the disk, the run untouched; with room, the same export works."""
    from conftest import tree_hash

    before = tree_hash(small_run)
    _fill_to(small_disk, 64 * 1024)  # the float16 weights alone are larger
    p = _cli("export", small_run, "-o", small_disk / "mem")
    line = one_line(p)
    print("\n" + line)
    assert "no space left on device" in line, line
    assert not temps(small_disk) and not (small_disk / "mem").exists()
    assert tree_hash(small_run) == before
    subprocess.run(["mount", "-o", "remount,size=64m", str(small_disk)], check=True)
    assert _cli("export", small_run, "-o", small_disk / "mem").returncode == 0
    assert (small_disk / "mem" / "memory.json").is_file()
    count("disk full: cases (real tmpfs)")


@pytest.mark.slow
def test_a_query_cache_on_a_real_full_disk_is_kept_in_memory(small_run, small_disk):
    """A run on a full tmpfs whose feature cache must be written (a copy without ``cache/``):
    the store is computed in RAM with one warning, no SIGBUS and no temp file, and it equals
    the cached store of the run with room."""
    from clipfields.runs import run_store

    run = small_disk / "run"
    shutil.copytree(small_run, run, ignore=shutil.ignore_patterns("cache", "optimizer.*"))
    _fill_to(small_disk, 0)
    with pytest.warns(UserWarning, match="no space left on device.*kept in memory"):
        store, _ = run_store(run, progress=False)
    assert not temps(small_disk) and not list((run / "cache").glob("points-*"))
    ref, _ = run_store(small_run, progress=False)
    assert store.num_points == ref.num_points
    for h in ref.heads:
        q = np.ones((1, ref.heads[h].dim), np.float32)
        assert np.array_equal(store.heads[h].scores(q), ref.heads[h].scores(q)), h
    count("disk full: cases (real tmpfs)")


@pytest.mark.slow
def test_a_query_whose_cache_cannot_be_written_is_one_error(demo_run_dir, small_disk):
    """``clipfields query`` of a copy of the demo run (without ``cache/``) on a full tmpfs: one
    error line naming the full disk (a one-shot command would compute the store again on every
    call; the library, above, and the server answer from RAM), no temp file, no cache left
    half-written; with room, the same command answers and caches."""
    subprocess.run(["mount", "-o", "remount,size=512m", str(small_disk)], check=True)
    run = small_disk / "run"
    shutil.copytree(demo_run_dir, run, ignore=shutil.ignore_patterns("cache", "optimizer.*"))
    _fill_to(small_disk, 0)
    line = one_line(_cli("query", run, "tissue box"))
    print("\n" + line)
    assert "no space left on device" in line and "feature cache could not be written" in line
    assert not temps(small_disk) and not list((run / "cache").glob("points-*"))
    subprocess.run(["mount", "-o", "remount,size=512m", str(small_disk)], check=True)
    p = _cli("query", run, "tissue box")
    assert p.returncode == 0 and "Traceback" not in p.stderr, p.stderr[-3000:]
    assert list((run / "cache").glob("points-*.safetensors"))
    count("disk full: cases (real tmpfs)")
