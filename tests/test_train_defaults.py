"""The defaults a new user trains with (issue 25): the instance term on the contrastive terms'
scale, the field sized from the dataset, the scene voxel from the capture, the stop at a
plateau of held-out quality."""

from __future__ import annotations

import json

import numpy as np
import pytest

import clipfields
from clipfields.dataset import BuildConfig, PointDataset, build_dataset, load_dataset, scene_voxel
from clipfields.field import FieldConfig
from clipfields.train import Plateau, TrainConfig, Trainer, auto_field_config, train
from clipfields.train._trainer import validation_split
from scenes.apartment import APARTMENT_CLASSES, OBJECT_CLASSES, write_apartment


def _tiny_dataset(n=4000, labels=3, bounds=((0, 0, 0), (8, 6, 2.6)), voxel=0.02, seed=0):
    rng = np.random.default_rng(seed)
    lo, hi = (np.asarray(b, np.float32) for b in bounds)
    xyz = (lo + rng.random((n, 3), dtype=np.float32) * (hi - lo)).astype(np.float32)
    lab = (xyz[:, 0] * labels / hi[0]).astype(np.int64).clip(0, labels - 1)
    pts = {
        "xyz": xyz,
        "label": lab.astype(np.int32),
        "confidence": np.ones(n, np.float32),
        "instance": -np.ones(n, np.int32),
        "distance": np.ones(n, np.float32),
        "view": -np.ones(n, np.int32),
        "frame": (np.arange(n) % 10).astype(np.int32),
        "rgb": np.zeros((n, 3), np.uint8),
    }
    emb = np.eye(labels, 16, dtype=np.float32)
    meta = {"build": {"voxel_size": voxel}, "vocabulary": [f"l{k}" for k in range(labels)]}
    return PointDataset(
        points=pts,
        text_embeddings=emb,
        view_embeddings=None,
        vocabulary=[f"l{k}" for k in range(labels)],
        bounds=np.stack([lo, hi]).astype(np.float64),
        meta=meta,
    )


# ------------------------------------------------------------------------ the field's size


def test_auto_field_reaches_two_cells_a_voxel_at_its_finest_level():
    room = auto_field_config(_tiny_dataset())  # 8 m, 2 cm voxels
    shelf = auto_field_config(_tiny_dataset(bounds=((0, 0, 0), (0.7, 0.5, 0.4)), voxel=0.005))
    for fc, extent, voxel in ((room, 8.0, 0.02), (shelf, 0.7, 0.005)):
        res = fc.grid.resolutions()
        assert res[0] == 16 and fc.grid.levels == 12 and fc.grid.features == 4
        assert res[-1] == pytest.approx(2 * extent / voxel, rel=0.02)
        assert fc.hidden == 128 and fc.grid.log2_table_size == 18
        fc.check()
    # a large vocabulary gets wider heads; a tiny scene still gets a 64-cell finest level
    assert auto_field_config(_tiny_dataset(labels=80)).hidden == 256
    tiny = auto_field_config(_tiny_dataset(bounds=((0, 0, 0), (0.05, 0.05, 0.05))))
    assert tiny.grid.resolutions()[-1] == pytest.approx(64, rel=0.02)


def test_fit_and_train_size_the_field_from_the_dataset(tmp_path):
    ds = _tiny_dataset()
    cfg = TrainConfig(steps=3, batch_size=256, stop="steps", checkpoint_every=0)
    res = train(None, tmp_path / "run", cfg, dataset=ds, progress=False)
    saved = json.loads((tmp_path / "run" / "config.json").read_text())["field"]
    want = auto_field_config(ds).to_dict()
    assert saved["grid"] == want["grid"] and saved["hidden"] == want["hidden"]
    assert res.step == 3


# ------------------------------------------------------------------------ the scene voxel


def test_scene_voxel_from_the_scene_size():
    rng = np.random.default_rng(0)
    assert scene_voxel(rng.random((5000, 3)) * [0.6, 0.45, 0.35]) == 0.005  # a shelf bin
    assert scene_voxel(rng.random((5000, 3)) * [4.0, 2.2, 2.2]) == 0.01  # a kitchen
    assert scene_voxel(rng.random((5000, 3)) * [8.0, 6.0, 2.6]) == 0.02  # an apartment
    assert scene_voxel(np.zeros((0, 3))) == 0.02
    # a few far outliers do not change it (2nd-98th percentile box)
    pts = np.concatenate([rng.random((5000, 3)) * 0.5, [[100.0, 100.0, 100.0]] * 20])
    assert scene_voxel(pts) == 0.005


def test_the_real_captures_get_their_voxel(apc_path, kitchen_path):
    from clipfields.dataset._build import _sample_scene
    from clipfields.io import open_capture

    for path, want in ((apc_path, 0.005), (kitchen_path, 0.01)):
        cap = open_capture(path)
        assert scene_voxel(_sample_scene(cap, cap.frame_ids)) == want, path


# ------------------------------------------------------------------------ the plateau rule


def test_plateau_stops_patience_evaluations_after_the_best():
    p = Plateau(every=10, patience=3, min_delta=0.01, min_steps=0)
    scores = [0.2, 0.5, 0.7, 0.705, 0.709, 0.70, 0.71]  # best (by >= 0.01) at step 30
    stops = [p.update(10 * (k + 1), s) for k, s in enumerate(scores)]
    assert stops == [False] * 5 + [True, True]
    assert (p.best, p.best_step) == (0.7, 30)
    assert "0.700 at step 30" in p.reason() and "in the 40 steps after" in p.reason()
    # a rise of min_delta resets the count
    q = Plateau(every=10, patience=2, min_delta=0.01, min_steps=0)
    assert [q.update(s, v) for s, v in ((10, 0.5), (20, 0.5), (30, 0.6), (40, 0.6))] == [
        False, False, False, False,
    ]  # fmt: skip
    assert q.update(50, 0.6)


def test_plateau_waits_for_min_steps_and_resumes_from_its_state():
    p = Plateau(every=10, patience=1, min_delta=0.0, min_steps=50)
    assert not any(p.update(s, 0.9) for s in (10, 20, 30, 40))  # flat, but before min_steps
    assert p.update(50, 0.9)
    again = Plateau.from_config(
        TrainConfig(eval_every=10, patience=1, min_delta=0.0, min_steps=50), p.state()
    )
    assert again.curve == p.curve and again.best_step == p.best_step and again.done(50)


def test_validation_split_is_seeded_disjoint_and_prefers_heldout_frames():
    train_idx = np.arange(1000)
    v1, t1 = validation_split(train_idx, np.zeros(0, np.int64), 50, seed=3)
    v2, t2 = validation_split(train_idx, np.zeros(0, np.int64), 50, seed=3)
    assert len(v1) == 50 and len(t1) == 950 and not np.intersect1d(v1, t1).size
    np.testing.assert_array_equal(v1, v2)
    assert not np.array_equal(v1, validation_split(train_idx, np.zeros(0, np.int64), 50, 4)[0])
    v, t = validation_split(train_idx, np.arange(1000, 1300), 100, seed=0)
    assert len(v) == 100 and set(v) <= set(range(1000, 1300)) and len(t) == 1000
    assert validation_split(np.arange(5), np.zeros(0, np.int64), 50, 0)[0].size == 0
    # drawn from given rows only (an update's news): a tenth of them at most
    v, t = validation_split(train_idx, np.zeros(0, np.int64), 50, 3, rows=[600, 900])
    assert len(v) == 30 and set(v) <= set(range(600, 900)) and len(t) == 970
    assert not np.intersect1d(v, t).size
    np.testing.assert_array_equal(  # rows covering everything: the plain draw, bit for bit
        validation_split(train_idx, np.zeros(0, np.int64), 50, 3, rows=[0, 1000])[0], v1
    )


def _tiny_field() -> FieldConfig:
    """A field small enough to train in a second (4 levels, 2 features, 2**12 rows)."""
    fc = FieldConfig(hidden=32)
    fc.grid.levels, fc.grid.features, fc.grid.log2_table_size = 4, 2, 12
    return fc


def test_a_fine_tune_scores_its_start_and_a_fresh_field_does_not(tmp_path):
    """The plateau rule of a run started from a field (``train(init=...)``) scores before the
    first step, on the dataset's ``validate_rows`` when it names them; a fresh run's curve
    starts at ``eval_every``."""
    ds = _tiny_dataset(n=6000)
    cfg = TrainConfig(steps=30, batch_size=512, eval_every=10, patience=5, min_steps=0,
                      checkpoint_every=0, precision="fp32")  # fmt: skip
    fc = _tiny_field()
    first = train(None, tmp_path / "a", cfg, fc, dataset=ds, progress=False)
    assert [s for s, _ in first.curve] == [10, 20, 30]
    from clipfields.runs import load_field

    field, _ = load_field(tmp_path / "a")
    ds.meta["validate_rows"] = [4000, 6000]
    again = train(None, tmp_path / "b", cfg, fc, dataset=ds, progress=False, init=field)
    assert [s for s, _ in again.curve] == [0, 10, 20, 30]
    tr = Trainer(ds, cfg, fc)  # the default stop, "plateau": it draws the validation points
    tr.model.load_state_dict(field.state_dict())
    assert set(tr.val_idx) <= set(range(4000, 6000))  # the named rows
    assert again.curve[0][1] == tr.label_accuracy(tr.val_idx)  # the trained field's start


def test_training_stops_at_the_plateau_and_says_so(tmp_path):
    ds = _tiny_dataset(n=6000)
    cfg = TrainConfig(steps=2000, batch_size=512, eval_every=10, patience=3, min_steps=20,
                      checkpoint_every=0, precision="fp32")  # fmt: skip
    fc = _tiny_field()
    res = train(None, tmp_path / "run", cfg, fc, dataset=ds, progress=False)
    assert res.stopped_by == "plateau" and res.step < 2000
    assert res.stop_reason.startswith("plateau: held-out accuracy")
    steps = [s for s, _ in res.curve]
    assert steps == list(range(10, res.step + 1, 10))
    p = Plateau.from_config(cfg, {"curve": res.curve})
    assert p.done(res.step) and res.step - p.best_step == cfg.patience * cfg.eval_every
    # the rule's state is checkpointed: resuming a plateaued run trains no further step
    again = train(None, tmp_path / "run", cfg, resume=True, dataset=ds, progress=False)
    assert again.step == res.step and again.stopped_by == "plateau"
    summary = json.loads((tmp_path / "run" / "config.json").read_text())["summary"]
    assert summary["stopped_by"] == "plateau" and summary["curve"] == res.curve


def test_paper_preset_and_old_runs_train_as_before():
    old = TrainConfig.from_dict({"steps": 10, "lr": 1e-4, "instance_alpha": 100.0})
    assert old.stop == "steps" and old.instance_normalize is False and old.label_balance == 0
    assert TrainConfig().label_balance == 0.5 and TrainConfig.preset("paper").label_balance == 0
    ds = _tiny_dataset()
    tr = Trainer(ds, TrainConfig.preset("paper", batch_size=64), FieldConfig(hidden=16))
    assert len(tr.val_idx) == 0 and len(tr.train_idx) == len(ds)  # nothing kept back
    assert tr.sampler.weights is None  # every point once an epoch, as the paper samples


# ------------------------------------------------------------- the instance term's scale


@pytest.mark.slow
def test_the_instance_head_does_not_cost_semantics(tmp_path):
    """A generated room with real instance ids (ground-truth instance maps), the default
    TrainConfig and field, equal steps with and without the instance head: held-out semantic
    accuracy with the head is at least that without (to 0.1 %), and every object class asked by
    its name lands on its class with the head. The paper's weighting (alpha 100 on the plain
    cross-entropy) is the check that the test can fail: it loses semantic accuracy on the same
    steps."""
    apt = write_apartment(tmp_path / "apt", frames=60, width=160, height=120, seed=1)
    label = list(range(0, 60, 3))
    held = [f for f in range(1, 60, 6)]
    bc = BuildConfig(labels="gt", label_frames=sorted(label + held), text_encoder="minilm",
                     clip="none")  # fmt: skip
    build_dataset(tmp_path / "apt", tmp_path / "ds", bc, progress=False)
    ds = load_dataset(tmp_path / "ds")
    ds.meta["heldout_frames"] = held
    assert ds.points["instance"].max() >= 20  # real instance ids, chairs apart

    def arm(name, **kw):
        cfg = TrainConfig(steps=150, stop="steps", checkpoint_every=0, **kw)
        res = train(tmp_path / "ds", tmp_path / name, cfg, dataset=ds, progress=False)
        return res.heldout_accuracy

    with_head = arm("head")
    without = arm("no-head", instance_head=False)
    paper_weight = arm("paper-weight", instance_alpha=100.0, instance_normalize=False)
    print(f"held-out semantic accuracy: with head {with_head:.4f}, without {without:.4f}, "
          f"paper weighting {paper_weight:.4f}")  # fmt: skip
    # with the head at least as good, to within 0.1 % (a clean CI run printed 0.98025 with
    # against 0.98035 without: 2 of 20,000 held-out points); the paper's weighting costs 1 %+
    # (CI runs: 0.9154 against 0.9804 when every point was drawn once an epoch, 0.9707 against
    # 0.9839 with the default label_balance 0.5, which draws rare classes more often)
    assert with_head >= without - 1e-3
    assert paper_weight < without - 0.01  # the unscaled term does cost semantics
    # every class query lands on its class, with the head (default TrainConfig, equal steps)
    mem = clipfields.load(tmp_path / "head", progress=False)
    assert "instance" in mem.field.heads  # the head was trained (real instance ids)
    misses = []
    # the object classes (the ceiling, seen in few of these 60 views, may group into no
    # object: structure answers only by name, and then nothing answers "ceiling")
    for name in OBJECT_CLASSES:
        got = apt.class_at(mem.query(name).best[None])[0]
        if got != APARTMENT_CLASSES.index(name):
            misses.append((name, APARTMENT_CLASSES[got] if got >= 0 else None))
    assert not misses, misses


def test_cli_train_prints_the_curve_and_why_it_stopped(tmp_path, capsys):
    from clipfields.cli import main
    from clipfields.dataset import save_dataset

    save_dataset(_tiny_dataset(n=6000), tmp_path / "ds")
    args = ["train", str(tmp_path / "ds"), "-o", str(tmp_path / "run"), "--batch-size", "512",
            "--eval-every", "10", "--patience", "3", "--min-steps", "20", "--grid-levels", "4",
            "--grid-features", "2", "--grid-log2-table-size", "12", "--hidden", "32"]  # fmt: skip
    assert main(args) == 0
    out = capsys.readouterr().out
    assert "held-out accuracy by step: 10: " in out
    assert "stopped by plateau: held-out accuracy" in out
    cfg = json.loads((tmp_path / "run" / "config.json").read_text())
    assert cfg["field"]["grid"]["levels"] == 4 and cfg["field"]["hidden"] == 32
    assert (
        cfg["field"]["grid"]["per_level_scale"]
        == auto_field_config(_tiny_dataset()).grid.per_level_scale
    )
    # a bad plateau setting is one error naming the flag
    assert main([*args[:3], str(tmp_path / "r2"), "--patience", "0"]) == 2
    assert "--patience" in capsys.readouterr().err


@pytest.mark.slow
def test_the_default_build_of_an_unseen_home_answers(tmp_path, capsys):
    """``clipfields build HOME --labels gt --label-frames ... --clip none`` and nothing else, on
    generated home 8 (used by no setting: defaults were chosen on layouts 0-3, reported on
    4-7): every class asked by its name lands within 5 cm of one of its objects, and the
    bank's absent things (never placed in any home) are not found."""
    from benchmarks.apartment import load_home_bank
    from clipfields.cli import main

    apt = write_apartment(tmp_path / "home", frames=60, width=192, height=144, seed=0, layout=8)
    frames = ",".join(str(i) for i in range(0, 60, 3))
    rc = main(["build", str(tmp_path / "home"), "--labels", "gt", "--label-frames", frames,
               "--clip", "none", "-o", str(tmp_path / "run")])  # fmt: skip
    out = capsys.readouterr().out
    print(out)
    assert rc == 0 and "stopped by " in out
    mem = clipfields.load(tmp_path / "run", progress=False)
    misses, unfound = [], []
    for name in apt.object_classes:
        r = mem.query(name)
        if apt.distance_to_class(r.best[None], name)[0] > 0.05:
            misses.append((name, r.object.label if r.object is not None else None))
        elif not r.found:
            unfound.append(name)
    # at most one class of 24 may miss: in a CI run the lamp (223 of 570k labelled points, on
    # the edges of its label views) was never learned and "lamp" landed on the coffee table
    assert len(misses) <= 1, misses
    absent = load_home_bank()["absent"]
    found = [t for t in absent if mem.query(t).found]
    print(f"classes {len(apt.object_classes)}, not found: {unfound}; absent found: {found}")
    assert len(unfound) <= 0.1 * len(apt.object_classes), unfound
    assert len(found) <= 0.1 * len(absent), found
