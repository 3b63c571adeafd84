"""A memory that follows a changing home (issue 27, :mod:`clipfields.update`).

A generated room in two captures (:mod:`scenes.room`): between them the chair moves, the
potted plant is taken away and a lamp appears; the bookshelf stands where the second capture
never looks. After ``update_run`` with the second capture the memory must find the chair at its
new place, report the plant as seen gone (with its last place), find the lamp, and still land
the unchanged objects, the unseen bookshelf included. The slow tests share one first run
(:func:`first_run`) and each update a copy of it.
"""

from __future__ import annotations

import shutil

import numpy as np
import pytest

from clipfields.dataset import BuildConfig
from clipfields.geometry import observe_points
from clipfields.runs import Observations, RunFolder
from scenes.apartment import APARTMENT_CLASSES, make_K, render_view, write_apartment
from scenes.room import (
    AFTER,
    BEFORE,
    FIRST_YAWS,
    SECOND_YAWS,
    poses,
    room,
    two_captures,
)

BC = BuildConfig(labels="gt", clip="none")


@pytest.fixture(scope="module")
def first_run(room_first_run):
    """The room's two captures at 128x96 and a run of the first with ``clipfields build``'s
    settings: ``(root, layout before, layout after)``; ``root/run`` is never updated (the tests
    update copies of it, :func:`copy_run`). Shared with ``test_server_observe.py``
    (``conftest.room_first_run``)."""
    return room_first_run


def copy_run(run, out):
    """A copy of run folder ``run`` to update (its config still names the original's dataset,
    which an update only reads; no optimizer state or feature cache: an update needs neither)."""
    shutil.copytree(run, out, ignore=shutil.ignore_patterns("dataset", "cache", "optimizer.*"))
    return out


@pytest.fixture(scope="module")
def updated(first_run, tmp_path_factory):
    """A copy of the first run updated with the second capture: ``(run, UpdateResult)``."""
    from clipfields.update import update_run

    root, _, _ = first_run
    run = copy_run(root / "run", tmp_path_factory.mktemp("updated") / "run")
    res = update_run(run, root / "cap2", BC, progress=False)
    print(f"update: {res.seen} seen again, {res.carved} carved, {res.kept} kept, {res.added} "
          f"added, {res.relabelled} relabelled, {res.train.step} steps, {res.seconds:.0f} s")  # fmt: skip
    return run, res


def test_the_second_capture_never_sees_the_bookshelf(tmp_path):
    """The scene's own premise, checked: no second-capture view has a bookshelf pixel."""
    b = room(AFTER)
    K = make_K(128, 96)
    shelf = APARTMENT_CLASSES.index("bookshelf")
    assert all((render_view(b, K, T, 128, 96)[1] != shelf).all() for T in poses(SECOND_YAWS))
    assert any((render_view(b, K, T, 128, 96)[1] == shelf).any() for T in poses(FIRST_YAWS))


def test_observe_points_on_the_two_captures_carves_the_moved_and_the_gone_only(tmp_path):
    """The free-space test over every second-capture view, on the first capture's object
    surfaces: the plant and the chair's old place are carved; the sofa is seen again; the
    bookshelf, never in view, is neither."""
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
def test_update_follows_a_moved_a_gone_and_a_new_object(first_run, updated):
    """The issue's Must-show on the two captures, with the defaults (``clipfields build``'s
    settings for the first run, ``UpdateConfig()`` for the update)."""
    from clipfields.eval.queries import answer_field
    from clipfields.memory import load

    root, a, b = first_run
    run, res = updated
    before = load(root / "run", progress=False)
    assert before.observations is None
    chair0 = answer_field(before, "chair").point
    assert a.distance_to_class(chair0[None], "chair")[0] < 0.05

    assert res.update == 1 and res.carved > 0 and res.added > 0
    assert RunFolder(run).current().path == res.run_dir
    mem = load(run, progress=False)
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


@pytest.mark.slow
def test_a_reseen_object_whose_label_changed_answers_with_the_new_label(first_run, tmp_path):
    """The second capture's labels call the coffee table a desk (same box, seen again): the
    old points there are replayed as desk (the merged dataset's replayed rows, before its
    news, hold desk points there), hardly any as coffee table, and the memory answers "desk"
    there, an object
    labelled desk, where before the update the run had no desk (the text encoder may still
    place "desk" near the coffee table: the object there was the coffee table)."""
    from clipfields.dataset import load_dataset
    from clipfields.memory import load
    from clipfields.update import update_run

    root, a, _ = first_run
    after = {("desk" if k == "coffee table" else k): v for k, v in AFTER.items()}
    b = room(after)
    write_apartment(tmp_path / "cap2", width=128, height=96, apt=b, poses=poses(SECOND_YAWS))
    first = load(root / "run", progress=False)
    before = first.query("desk")
    assert "desk" not in first.vocabulary  # the premise: the run never had the label
    assert before.object is None or before.object.label != "desk"

    run = copy_run(root / "run", tmp_path / "run")
    res = update_run(run, tmp_path / "cap2", BC, progress=False)
    assert "desk" in res.new_labels and res.relabelled > 0
    up = RunFolder(run).update(1)
    merged = load_dataset(up.dataset.path)
    near = b.distance_to_class(merged.points["xyz"], "desk") < 0.01
    names = np.array(merged.vocabulary)[merged.points["label"]]
    old_rows = np.arange(len(merged)) < merged.meta["validate_rows"][0]  # replayed, not news
    old_near = near & old_rows
    assert old_near.sum() > 100 and (names[old_near] == "desk").mean() > 0.9
    # a seen face the new capture's sparse samples missed by more than a voxel (a grazing
    # one) keeps its old label: a few points, not the object (CI: 22 of 19460)
    assert (near & (names == "coffee table")).sum() <= 0.01 * near.sum()

    mem = load(run, progress=False)
    q = mem.query("desk")
    assert q.found and b.distance_to_class(q.best[None], "desk")[0] <= 0.05, (q.best, q.found)
    assert q.object.label == "desk" and q.object.last_seen == 1


@pytest.mark.slow
def test_an_update_that_changes_nothing_keeps_the_field(first_run, tmp_path):
    """The first capture again as the update: nothing carved, no label gained, and the field
    labels the news as they are labelled (``news_accuracy >= 1 - min_delta``): no fine-tuning
    step, the update's weights are the first run's, and the memory answers as it did, every
    point seen again in the update."""
    from safetensors.torch import load_file

    from clipfields.memory import load
    from clipfields.train import TrainConfig
    from clipfields.update import update_run

    root, a, _ = first_run
    run = copy_run(root / "run", tmp_path / "run")
    res = update_run(run, root / "cap1", BC, progress=False)
    assert res.carved == 0 and res.new_labels == [] and res.added == 0
    assert res.news_accuracy >= 1 - TrainConfig().min_delta and res.train.step == 0
    before = load_file(str(RunFolder(root / "run").model))
    after = load_file(str(RunFolder(run).current().model))
    assert before.keys() == after.keys() and all((before[k] == after[k]).all() for k in before)
    mem, first = load(run, progress=False), load(root / "run", progress=False)
    for name in ("sofa", "chair", "potted plant"):
        q = mem.query(name)
        assert q.found and a.distance_to_class(q.best[None], name)[0] <= 0.05, name
        np.testing.assert_allclose(q.best, first.query(name).best, atol=1e-6)
    assert (mem.observations.last_seen == 1).all()


@pytest.fixture(scope="module")
def exported(first_run, tmp_path_factory):
    """The first run exported (``clipfields export``): a memory that is not a run folder."""
    from clipfields.export import export_memory

    out = tmp_path_factory.mktemp("exported") / "mem"
    export_memory(first_run[0] / "run", out, progress=False)
    return out


@pytest.mark.slow
def test_memory_update_with_frames_folds_them_in_like_the_capture(first_run, updated, tmp_path):
    """``Memory.update`` with the second capture as a list of :class:`Frame` (read with
    ``open_capture``, their label ids named by the capture's ``label_names``): the same scene
    changes as the update of the capture folder (same counts), the memory returned answers
    from the update (two captures, ``last_update``), the memory it was called on is unchanged
    and answers from the first run still; the frames are kept with the update. A short
    fine-tuning (the counts do not depend on it)."""
    from clipfields.io import open_capture
    from clipfields.memory import load
    from clipfields.update import UpdateConfig

    root, _, _ = first_run
    _, ref = updated
    cap = open_capture(root / "cap2", load_labels=True)
    frames, names = list(cap), list(cap.label_names)
    run = copy_run(root / "run", tmp_path / "run")
    mem = load(run, progress=False)
    assert mem.can_update
    new = mem.update(frames, config=UpdateConfig(steps=5), label_names=names)
    res = new.last_update
    assert (res.seen, res.carved, res.kept, res.added) == (ref.seen, ref.carved, ref.kept,
                                                           ref.added)  # fmt: skip
    assert res.train.step == 5 and new.run_dir == res.run_dir != mem.run_dir
    assert len(new.observations.captures) == 2 and mem.observations is None
    assert new.num_points == ref.kept + ref.added != mem.num_points
    kept = RunFolder(run).update(1).frames
    assert len(list((kept / "color").iterdir())) == len(frames)


@pytest.mark.slow
def test_an_exported_memory_cannot_be_updated_and_nothing_is_written(exported, first_run):
    """An exported memory refuses ``update`` with one error saying why, before any frame is
    read or anything written."""
    from clipfields.errors import ClipFieldsError
    from clipfields.memory import load

    mem = load(exported, progress=False)
    before = sorted(p.relative_to(exported) for p in exported.rglob("*"))
    assert not mem.can_update
    with pytest.raises(ClipFieldsError, match="cannot be updated"):
        mem.update(first_run[0] / "cap2")
    assert sorted(p.relative_to(exported) for p in exported.rglob("*")) == before


def _small_run(root):
    """The two captures at 64x48 and a small first run trained 40 steps, checkpointing every
    10 (so its update, which trains with the run's settings, checkpoints too)."""
    from clipfields.dataset import build_dataset
    from clipfields.field import FieldConfig, HashGridConfig
    from clipfields.train import TrainConfig, train

    two_captures(root, 64, 48)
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


def test_the_runs_text_embeddings_stand_in_for_its_encoder():
    """The new capture's labelling asks the run's embeddings of the prompts the run has and
    loads the encoder only for one it lacks (a label the run never had)."""
    from clipfields.dataset import PointDataset
    from clipfields.update import _KnownText

    emb = np.eye(2, 384, dtype=np.float32)
    old = PointDataset(points={}, vocabulary=["sofa", "chair"], text_embeddings=emb,
                       bounds=np.zeros((2, 3)),
                       meta={"text_prompts": ["sofa", "chair"],
                             "text_encoder": {"name": "all-MiniLM-L6-v2", "dim": 384}})  # fmt: skip
    t = _KnownText("minilm", old)
    np.testing.assert_array_equal(t.encode(["chair", "sofa", "chair"]), emb[[1, 0, 1]])
    assert t.encoder is None and t.info() == {"name": "all-MiniLM-L6-v2", "dim": 384}
    got = t.encode(["sofa", "lamp"])
    assert t.encoder is not None  # loaded for the new label only
    np.testing.assert_array_equal(got[0], emb[0])
    np.testing.assert_allclose(got[1], t.encoder.encode(["lamp"])[0], atol=1e-6)
    assert t.encode([]).shape == (0, 384)
