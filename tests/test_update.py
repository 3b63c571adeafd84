"""A memory that follows a changing home (issue 27, :mod:`clipfields.update`).

A generated room in two captures (:func:`two_captures`): between them the chair moves, the
potted plant is taken away and a lamp appears; the bookshelf stands where the second capture
never looks. After ``update_run`` with the second capture the memory must find the chair at its
new place, report the plant as seen gone (with its last place), find the lamp, and still land
the unchanged objects, the unseen bookshelf included.
"""

from __future__ import annotations

import numpy as np
import pytest

from benchmarks.apartment import APARTMENT_CLASSES, Apartment, look_pose, write_apartment
from clipfields.dataset import BuildConfig
from clipfields.geometry import observe_points
from clipfields.runs import Observations, RunFolder

W, D, H = 5.0, 4.0, 2.5  # the room, metres
WALL = 0.1


def room(objects: dict[str, list]) -> Apartment:
    """One ``W x D x H`` room (floor, ceiling, four walls) with ``objects``: ``{class:
    [lo, hi]}`` boxes, one instance each."""
    boxes = [([-WALL, -WALL, -WALL], [W + WALL, D + WALL, 0.0], "floor", 0),
             ([-WALL, -WALL, H], [W + WALL, D + WALL, H + WALL], "ceiling", 0),
             ([-WALL, -WALL, 0], [0, D + WALL, H], "wall", 0),
             ([W, -WALL, 0], [W + WALL, D + WALL, H], "wall", 0),
             ([0, -WALL, 0], [W, 0, H], "wall", 0),
             ([0, D, 0], [W, D + WALL, H], "wall", 0)]  # fmt: skip
    objs = []
    for i, (name, (lo, hi)) in enumerate(objects.items(), 1):
        boxes.append((lo, hi, name, i))
        objs.append({"class": name, "instance": i, "boxes": [[lo, hi]]})
    cls = APARTMENT_CLASSES
    return Apartment(
        lo=np.array([b[0] for b in boxes], np.float64),
        hi=np.array([b[1] for b in boxes], np.float64),
        cls=np.array([cls.index(b[2]) for b in boxes], np.int32),
        inst=np.array([b[3] for b in boxes], np.int32),
        objects=objs,
        rooms=[("living room", [0.0, 0.0, 0.0], [W, D, H])],
        size=(W, D, H),
    )


BEFORE = {
    "sofa": ([0.3, 2.8, 0], [2.3, 3.7, 0.8]),
    "coffee table": ([1.0, 2.2, 0], [1.8, 2.6, 0.45]),
    "chair": ([3.8, 0.4, 0], [4.3, 0.9, 0.9]),
    "potted plant": ([0.4, 0.4, 0], [0.8, 0.8, 1.0]),
    "bookshelf": ([4.55, 2.6, 0], [4.95, 3.8, 1.8]),
}
AFTER = {
    **{k: v for k, v in BEFORE.items() if k not in ("chair", "potted plant")},
    "chair": ([2.4, 3.1, 0], [2.9, 3.6, 0.9]),  # moved across the room
    "lamp": ([0.4, 1.8, 0], [0.7, 2.1, 1.5]),  # new
}


def poses(yaws_deg) -> list[np.ndarray]:
    """From the room's centre at two heights, looking outwards at each yaw, pitched down."""
    out = []
    for z, pitch in ((1.5, -30), (1.1, -15)):
        for y in yaws_deg:
            out.append(look_pose([W / 2, D / 2, z], np.deg2rad(y), np.deg2rad(pitch)))
    return out


# the second capture never turns towards the bookshelf (in view at yaws 340-80 degrees)
FIRST_YAWS = range(0, 360, 20)
SECOND_YAWS = range(90, 330, 20)


def two_captures(root):
    a, b = room(BEFORE), room(AFTER)
    write_apartment(root / "cap1", width=128, height=96, apt=a, poses=poses(FIRST_YAWS))
    write_apartment(root / "cap2", width=128, height=96, apt=b, poses=poses(SECOND_YAWS))
    return a, b


def test_the_second_capture_never_sees_the_bookshelf(tmp_path):
    """The scene's own premise, checked: no second-capture view has a bookshelf pixel."""
    from benchmarks.apartment import make_K, render_view

    b = room(AFTER)
    K = make_K(128, 96)
    shelf = APARTMENT_CLASSES.index("bookshelf")
    assert all((render_view(b, K, T, 128, 96)[1] != shelf).all() for T in poses(SECOND_YAWS))
    assert any((render_view(b, K, T, 128, 96)[1] == shelf).any() for T in poses(FIRST_YAWS))


def test_observe_points_on_the_two_captures_carves_the_moved_and_the_gone_only(tmp_path):
    """The free-space test over every second-capture view, on the first capture's object
    surfaces: the plant and the chair's old place are carved; the sofa is seen again; the
    bookshelf, never in view, is neither."""
    from benchmarks.apartment import make_K, render_view

    b = room(AFTER)
    K = make_K(128, 96)
    pts = {}
    for name, (lo, hi) in BEFORE.items():
        g = np.stack(np.meshgrid(*[np.linspace(l_, h_, 6) for l_, h_ in zip(lo, hi, strict=True)]),
                     -1).reshape(-1, 3)  # fmt: skip
        on = np.isclose(g, lo).any(1) | np.isclose(g, hi).any(1)
        pts[name] = g[on & (g[:, 2] > 0.02)].astype(np.float32)
    xyz = np.concatenate(list(pts.values()))
    seen = np.zeros(len(xyz), bool)
    carved = np.zeros(len(xyz), bool)
    for T in poses(SECOND_YAWS):
        depth = render_view(b, K, T, 128, 96)[0]
        s, c = observe_points(xyz, depth, K, T)
        seen |= s
        carved |= c
    gone = carved & ~seen
    start = 0
    frac = {}
    for name, p in pts.items():
        frac[name] = float(gone[start : start + len(p)].mean())
        start += len(p)
    assert frac["potted plant"] > 0.5 and frac["chair"] > 0.5, frac
    assert frac["sofa"] < 0.05 and frac["coffee table"] < 0.05, frac
    assert frac["bookshelf"] == 0.0, frac


@pytest.mark.slow
def test_update_follows_a_moved_a_gone_and_a_new_object(tmp_path):
    """The issue's Must-show on the two captures, with the defaults (``clipfields build``'s
    settings for the first run, ``UpdateConfig()`` for the update)."""
    from clipfields.dataset import build_dataset
    from clipfields.eval.queries import answer_field
    from clipfields.memory import load
    from clipfields.train import TrainConfig, train
    from clipfields.update import update_run

    a, b = two_captures(tmp_path)
    bc = BuildConfig(labels="gt", clip="none")
    ds = build_dataset(tmp_path / "cap1", tmp_path / "run" / "dataset", bc, progress=False)
    train(ds.path, tmp_path / "run", TrainConfig(), None, progress=False)
    before = load(tmp_path / "run", progress=False)
    assert before.observations is None
    chair0 = answer_field(before, "chair").point
    assert a.distance_to_class(chair0[None], "chair")[0] < 0.05

    res = update_run(tmp_path / "run", tmp_path / "cap2", bc, progress=False)
    print(f"update: {res.seen} seen again, {res.carved} carved, {res.kept} kept, {res.added} "
          f"added, {res.train.step} steps ({res.train.stop_reason}), {res.seconds:.0f} s")  # fmt: skip
    assert res.update == 1 and res.carved > 0 and res.added > 0
    assert RunFolder(tmp_path / "run").current().path == res.run_dir
    mem = load(tmp_path / "run", progress=False)
    assert isinstance(mem.observations, Observations) and len(mem.observations.captures) == 2

    def lands(name, apt):
        q = mem.query(name)
        return q, float(apt.distance_to_class(q.best[None], name)[0])

    q, d = lands("chair", b)  # moved: at its new place, not the old
    assert d <= 0.05 and q.found, (q.best, d)
    assert float(a.distance_to_class(q.best[None], "chair")[0]) > 0.5
    assert q.object.last_seen == 1
    q = mem.query("potted plant")  # gone: not found, seen gone at its last place
    assert q.found is False and q.seen_gone is not None, q.found_rule
    assert q.seen_gone["label"] == "potted plant" and q.seen_gone["gone_in"] == 1
    assert q.seen_gone["last_seen"] == 0
    assert float(a.distance_to_class(np.array([q.seen_gone["xyz"]]), "potted plant")[0]) < 0.3
    q, d = lands("lamp", b)  # new
    assert d <= 0.05 and q.found, (q.best, d)
    for name in ("sofa", "coffee table", "bookshelf"):  # unchanged; the bookshelf out of view
        q, d = lands(name, b)
        assert d <= 0.05 and q.found, (name, q.best, d)
    shelf = mem.query("bookshelf").object
    assert shelf.last_seen == 0  # kept as it was: the second capture never looked
    js = mem.query("potted plant").to_json()
    assert js["seen_gone"]["label"] == "potted plant"


def _small_run(root):
    """The two captures at 64x48 and a small first run trained 40 steps, checkpointing every
    10 (so its update, which trains with the run's settings, checkpoints too)."""
    from clipfields.dataset import build_dataset
    from clipfields.field import FieldConfig, HashGridConfig
    from clipfields.train import TrainConfig, train

    a, b = room(BEFORE), room(AFTER)
    write_apartment(root / "cap1", width=64, height=48, apt=a, poses=poses(FIRST_YAWS))
    write_apartment(root / "cap2", width=64, height=48, apt=b, poses=poses(SECOND_YAWS))
    bc = BuildConfig(labels="gt", clip="none", text_encoder="minilm")
    ds = build_dataset(root / "cap1", root / "run" / "dataset", bc, progress=False)
    fc = FieldConfig(grid=HashGridConfig(levels=4, log2_table_size=12), hidden=32,
                     backend="torch")  # fmt: skip
    tc = TrainConfig(steps=40, checkpoint_every=10, stop="steps", batch_size=1024,
                     precision="fp32")  # fmt: skip
    train(ds.path, root / "run", tc, fc, progress=False)
    return root / "run"


@pytest.mark.slow
def test_an_update_killed_mid_way_keeps_the_old_memory_and_resumes_to_the_same_weights(tmp_path):
    """``clipfields update`` SIGKILLed after its fine-tuning's first checkpoint: the memory is
    still the run's own (the update unfinished), and the same command finishes it with the
    weights of an update that was never stopped, bit for bit."""
    import os
    import shutil
    import signal
    import subprocess
    import sys
    import time

    from safetensors.torch import load_file

    run = _small_run(tmp_path)
    shutil.copytree(run, tmp_path / "ref")
    env = {**os.environ, "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}

    def cli(r):
        return [sys.executable, "-m", "clipfields", "update", str(r), str(tmp_path / "cap2"),
                "--labels", "gt", "--steps", "40"]  # fmt: skip

    ref = subprocess.run(cli(tmp_path / "ref"), env=env, capture_output=True, text=True,
                         timeout=600)  # fmt: skip
    assert ref.returncode == 0, ref.stderr[-3000:]
    assert "update 1:" in ref.stdout and "carved" in ref.stdout
    proc = subprocess.Popen(cli(run), env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    state = RunFolder(run).update_run(1).state
    t_end = time.monotonic() + 300
    while proc.poll() is None and not state.exists() and time.monotonic() < t_end:
        time.sleep(0.05)
    assert proc.poll() is None, "the update ended before its first checkpoint"
    proc.send_signal(signal.SIGKILL)
    proc.wait(60)
    assert RunFolder(run).current().path == run  # the unfinished update is not what loads
    from clipfields.memory import load

    assert load(run, progress=False).observations is None
    again = subprocess.run(cli(run), env=env, capture_output=True, text=True, timeout=600)
    assert again.returncode == 0, again.stderr[-3000:]
    done = RunFolder(run).current()
    assert done.path == RunFolder(run).update_run(1).path
    a = load_file(str(done.model))
    b = load_file(str(RunFolder(tmp_path / "ref").update_run(1).model))
    assert a.keys() == b.keys()
    for k in a:
        assert (a[k] == b[k]).all(), k
