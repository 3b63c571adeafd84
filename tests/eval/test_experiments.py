"""The harness: held-out rule, label sources, noise, reports, CLI; and the real APC scene."""

from __future__ import annotations

import json

import numpy as np
import pytest

import experiments as E
from clipfields.errors import ClipFieldsError
from clipfields.geometry import unproject
from experiments import report as R
from experiments.__main__ import main

H, W = 30, 40
K = np.array([[40.0, 0, 19.5], [0, 40.0, 14.5], [0, 0, 1]])


def _pose(tx):
    T = np.eye(4)
    T[0, 3] = tx
    return T


def _scene(n=4):
    """A plane at z=1 seen by n cameras shifted along x; classes: bg (|x|>0.3), a (x<0), b.
    Instance masks: two objects of class a (instance 1 at x < -0.15, instance 2 up to x = 0),
    one of class b (instance 3); the same ids in every view."""
    views = []
    for i in range(n):
        pose = _pose(0.02 * i)
        depth = np.full((H, W), 1.0, np.float32)
        depth[0, 0] = 0  # one pixel without depth
        xyz, idx = unproject(depth, K, pose)
        gt = np.full(H * W, -1, np.int32)
        ins = np.zeros(H * W, np.int32)
        x = xyz[:, 0]
        gt[idx] = np.where(np.abs(x) > 0.3, 0, np.where(x < 0, 1, 2))
        ins[idx] = np.where(np.abs(x) > 0.3, 0, np.where(x < -0.15, 1, np.where(x < 0, 2, 3)))
        views.append(E.View(i, depth, K, pose, gt.reshape(H, W), instances=ins.reshape(H, W)))
    return E.Scene("synthetic", ["background", "a", "b"], views)


def test_heldout_views_are_refused():
    sc = _scene()
    spec = E.LabelSpec((0, 1), "gt")
    f = E.fit_voxelmap(sc, spec, E.MethodOptions())
    with pytest.raises(E.HeldOutError):
        E.evaluate(f, sc, [1, 2])
    r = E.evaluate(f, sc, [2, 3])
    assert r["miou"] > 0.9 and r["views"] == [2, 3]
    # FCN labels use no ground truth: every view may be scored
    assert E.LabelSpec((0, 1), "fcn").gt_views == frozenset()


def test_runner_scores_only_other_views():
    sc = _scene()
    cfg = E.Config(seeds=1, ks=(1,), methods=("voxelmap", "reprojection"))
    rows = E.run_fewshot(E.Runner(sc, cfg, log=lambda m: None))
    assert len(rows) == 2
    for r in rows:
        assert set(r["label_views"]).isdisjoint(r["views"])
        assert len(r["views"]) == 3
        assert r["instance_ap"] is not None


def test_ground_truth_instances_come_from_the_instance_masks():
    v = _scene().view(0)
    gts = E.ground_truth_instances(v, 0)
    assert sorted(g.category for g in gts) == [1, 1, 2]  # two objects of class a, one of b
    a = [g for g in gts if g.category == 1]
    assert not (a[0].mask & a[1].mask).any() and (a[0].mask | a[1].mask).sum() == (v.gt == 1).sum()
    # without instance masks: one instance per class present
    v.instances = None
    assert sorted(g.category for g in E.ground_truth_instances(v, 0)) == [1, 2]


def test_field_dataset_takes_instance_ids_from_the_masks_not_the_class():
    from clipfields.eval.field_method import build_point_dataset

    sc = _scene()
    ds = build_point_dataset(sc, E.make_labels(sc, E.LabelSpec((0, 1), "gt")), "minilm")
    p = ds.points
    assert set(np.unique(p["instance"][p["label"] == 1]).tolist()) == {1, 2}
    assert set(np.unique(p["instance"][p["label"] == 2]).tolist()) == {3}
    assert (p["instance"][p["label"] == 0] == -1).all()
    # labels without instance masks (e.g. the FCN's maps) give no instance ids at all
    vls = E.make_labels(sc, E.LabelSpec((0, 1), "gt"))
    for vl in vls:
        vl.instances = None
    assert (build_point_dataset(sc, vls, "minilm").points["instance"] == -1).all()


def test_baseline_masks_are_scored_both_ways():
    sc = _scene()
    spec = E.LabelSpec((0, 1), "gt")
    for fit in (E.fit_voxelmap, E.fit_reprojection):
        f = fit(sc, spec, E.MethodOptions())
        v = sc.view(2)
        p = f.predict(v)
        assert p.confidence is not None and p.confidence.shape == v.gt.shape
        ranked = E.instance_detections(p, v, 2)
        top = E.instance_detections(p, v, 2, score="top_score")
        assert [d.category for d in ranked] == [d.category for d in top]
        for d, t in zip(ranked, top, strict=True):
            assert d.score == pytest.approx(float(p.confidence[d.mask].mean()))
            assert t.score == pytest.approx(float(p.scores.max(0)[t.mask].mean()))
        r = E.evaluate(f, sc, [2, 3])
        for k in ("instance_ap", "instance_ap_top_score", "instance_ap50_top_score"):
            assert r[k] is not None and 0.0 <= r[k] <= 1.0
    with pytest.raises(ValueError, match="score"):
        E.instance_detections(p, v, 2, score="nope")


def test_flip_labels():
    rng = np.random.default_rng(0)
    gt = np.array([[0, 1, 1], [2, 2, -1]])
    same, n = E.flip_labels(gt, 3, 0.0, rng)
    assert n == 0 and (same == gt).all()
    for _ in range(20):
        out, n = E.flip_labels(gt, 3, 1.0, rng)
        assert n == 2
        assert (out[gt == 0] == 0).all() and out[1, 2] == -1  # background, ignore untouched
        assert out[0, 1] != 1 and out[0, 1] == out[0, 2]  # whole object, another label
        assert out[1, 0] != 2 and out[1, 0] == out[1, 1]


def test_noise_rate_is_p():
    sc = _scene(6)
    flipped = total = 0
    for s in range(200):
        for vl in E.make_labels(sc, E.LabelSpec((0, 1, 2), "gt", 0.3, s)):
            for c in (1, 2):
                m = vl.view.gt == c
                total += 1
                flipped += int((vl.labels[m] != c).all())
    assert 0.25 < flipped / total < 0.35


def test_fcn_prediction():
    s = np.array([[[0.9, 0.2, 0.5]], [[0.6, 0.1, 0.55]]], np.float32)  # [2 objects, 1, 3]
    lab, conf, full = E.fcn_prediction(s, np.array([0.5, 0.5]))
    assert lab.tolist() == [[1, 0, 2]]  # argmax among those above threshold; none -> bg
    np.testing.assert_allclose(conf, [[0.9, 0.8, 0.55]], atol=1e-6)
    np.testing.assert_allclose(full[0], [[0.1, 0.8, 0.45]], atol=1e-6)


def test_fcn_labels_and_method():
    sc = _scene()
    for v in sc.views:
        obj = np.stack([(v.gt == 1) * 0.9, (v.gt == 2) * 0.8]).astype(np.float32)
        v.fcn_label, _, v.fcn_scores = E.fcn_prediction(obj, np.array([0.5, 0.5]))
    spec = E.LabelSpec(tuple(sc.indices), "fcn")
    labs = E.make_labels(sc, spec)
    assert labs[0].labels[0, 0] == -1  # no depth: no label
    f = E.fit_fcn(sc, spec, E.MethodOptions())
    r = E.evaluate(f, sc, sc.indices)
    assert r["miou"] == pytest.approx(1.0)
    with pytest.raises(ClipFieldsError, match="fcn"):
        E.fit_fcn(sc, E.LabelSpec((0,), "gt"), E.MethodOptions())


def test_subsample_intrinsics_are_exact():
    depth = np.random.default_rng(0).uniform(0.5, 1.5, (H, W)).astype(np.float32)
    d2, K2 = E.subsample_view_arrays(depth, K, 2)
    a, _ = unproject(d2, K2)
    b, _ = unproject(depth[::2, ::2].copy(), K)  # wrong K: would differ
    full, idx = unproject(depth, K)
    keep = ((idx // W) % 2 == 0) & ((idx % W) % 2 == 0)
    np.testing.assert_allclose(a, full[keep], atol=1e-6)
    assert not np.allclose(a, b)


def test_choose_views():
    a = E.choose_views(list(range(15)), 3, 0)
    assert a == E.choose_views(list(range(15)), 3, 0) and len(set(a)) == 3
    assert a != E.choose_views(list(range(15)), 3, 1)
    with pytest.raises(ClipFieldsError, match="cannot pick"):
        E.choose_views(list(range(3)), 3, 0)


def test_report_tables_and_plots(tmp_path):
    sc = _scene()
    cfg = E.Config(seeds=2, ks=(1, 2), noise_levels=(0.0, 0.5), noise_ks=(1,))
    cfg.methods = ("voxelmap", "reprojection")
    runner = E.Runner(sc, cfg, log=lambda m: None)
    for name in ("fewshot", "instance", "noise"):
        res = E.run_experiment(name, sc, cfg, runner, log=lambda m: None)
        paths = R.write_report(res, tmp_path)
        assert all(p.is_file() and p.stat().st_size > 0 for p in paths)
        assert any(p.suffix == ".png" for p in paths)
    data = json.loads((tmp_path / "fewshot.json").read_text())
    vals = [r["miou"] for r in data["rows"] if r["k"] == 1 and r["method"] == "voxelmap"]
    s = data["summary"]["miou"]["1 voxelmap"]
    assert s["mean"] == pytest.approx(np.mean(vals)) and s["n"] == 2
    assert s["std"] == pytest.approx(np.std(vals, ddof=1))
    md = (tmp_path / "fewshot.md").read_text()
    assert "mIoU voxelmap" in md and f"{np.mean(vals):.3f}" in md
    noise = json.loads((tmp_path / "noise.json").read_text())
    assert {r["noise"] for r in noise["rows"]} == {0.0, 0.5}


def test_eval_command_rejects_unknown_method(capsys):
    import argparse

    from experiments import __main__ as cmd

    p = argparse.ArgumentParser()
    cmd.add_arguments(p)
    with pytest.raises(ClipFieldsError, match="unknown method"):
        cmd.run(p.parse_args(["fewshot", "--methods", "nope"]))
    with pytest.raises(ClipFieldsError, match="bad number list"):
        cmd.run(p.parse_args(["fewshot", "--ks", "1,x"]))
    with pytest.raises(ClipFieldsError, match="noise levels"):
        cmd.run(p.parse_args(["noise", "--noise-levels", "0,1.5"]))
    # `python -m experiments`: one error line and exit code 2, no traceback
    assert main(["fewshot", "--methods", "nope"]) == 2
    err = capsys.readouterr().err
    assert err.startswith("error: unknown method") and err.count("\n") == 1


def test_apc_scene_loads(apc_path):
    sc = E.load_scene(apc_path, stride=4)
    assert sc.class_names[0] == "background" and sc.num_classes == 5
    assert len(sc.views) == 15
    v = sc.view(0)
    assert v.depth.shape == (120, 160) and v.gt.shape == (120, 160)
    assert set(np.unique(v.gt).tolist()) == {-1, 0, 1, 2, 3, 4}
    assert ((v.gt == -1) == (v.depth == 0)).all()
    assert v.fcn_scores.shape == (5, 120, 160)
    # the APC ground truth's instance masks: each object's own id, one object per class
    assert v.instances.shape == v.gt.shape and ((v.instances > 0) == (v.gt > 0)).all()
    for c in range(1, 5):
        assert len(np.unique(v.instances[v.gt == c])) == 1


def test_apc_baselines_beat_chance_and_fcn_is_imperfect(apc_path):
    """Real-data sanity: three labelled views carry labels to the others well; the FCN alone
    is worse than ground-truth-labelled baselines (a known property of this scene)."""
    sc = E.load_scene(apc_path, stride=4)
    spec = E.LabelSpec((0, 7, 14), "gt")
    test = [i for i in sc.indices if i not in spec.views]
    vm = E.evaluate(E.fit_voxelmap(sc, spec, E.MethodOptions()), sc, test, instances=False)
    rp = E.evaluate(E.fit_reprojection(sc, spec, E.MethodOptions()), sc, test, instances=False)
    fcn_spec = E.LabelSpec(tuple(sc.indices), "fcn")
    fcn = E.evaluate(E.fit_fcn(sc, fcn_spec, E.MethodOptions()), sc, test, instances=False)
    assert vm["miou"] > 0.8 and rp["miou"] > 0.8
    assert fcn["miou"] < min(vm["miou"], rp["miou"])


@pytest.mark.slow
def test_cli_quick_baselines_on_apc(apc_path, tmp_path, capsys):
    out = tmp_path / "rep"
    rc = main(
        ["fewshot", "--quick", "--methods", "voxelmap,reprojection", "-o", str(out)]
        + ["--scene", str(apc_path)]
    )
    assert rc == 0
    assert (out / "fewshot.json").is_file() and (out / "fewshot-miou.png").is_file()
    assert "| k |" in capsys.readouterr().out


@pytest.mark.slow
def test_field_method_end_to_end_on_synthetic_scene():
    """The field is fitted in memory (clipfields.train.fit, no run folder) and segments
    held-out views of the synthetic plane."""
    sc = _scene()
    opt = E.MethodOptions(field_steps=60, field_batch=512, extra={"text_encoder": "minilm"})
    spec = E.LabelSpec((0, 1), "gt", 0.0, 0)
    f = E.fit_field(sc, spec, opt)
    assert f.has_instances and not f.model.training
    r = E.evaluate(f, sc, [2, 3])
    assert r["miou"] > 0.8 and r["instance_ap50"] is not None
    # the two objects of class a come back as two instances (class k of the head = id k - 1)
    v = sc.view(2)
    pred = f.predict(v).instances
    for obj in (1, 2):
        ids, n = np.unique(pred[v.instances == obj], return_counts=True)
        assert ids[n.argmax()] == obj + 1 and n.max() > 0.9 * n.sum(), (obj, ids, n)
    with pytest.raises(E.HeldOutError):
        E.evaluate(f, sc, [0])


@pytest.mark.slow
def test_cli_all_quick_with_the_field_on_apc(apc_path, tmp_path):
    """The CI variant of the full suite: every experiment, the field and both baselines."""
    out = tmp_path / "rep"
    assert main(["all", "--quick", "--scene", str(apc_path), "-o", str(out)]) == 0
    for exp in ("fewshot", "instance", "fcn", "noise"):
        rep = json.loads((out / f"{exp}.json").read_text())
        methods = {r["method"] for r in rep["rows"]}
        assert {"field", "voxelmap", "reprojection"} <= methods, (exp, methods)
        assert all(0.0 <= r["miou"] <= 1.0 for r in rep["rows"])
        assert (out / f"{exp}.md").is_file()
    fcn = json.loads((out / "fcn.json").read_text())
    assert "fcn" in {r["method"] for r in fcn["rows"]}
    # Few-shot with ground truth is far above chance (5 classes) for every method.
    few = json.loads((out / "fewshot.json").read_text())
    assert min(r["miou"] for r in few["rows"]) > 0.5


# ---------------------------------------------------------------- experiments.dense_plateau


def test_dense_plateau_replays_the_shipped_stop_and_samples_every_label():
    from clipfields.train import TrainConfig
    from experiments.dense_plateau import shipped_stop, stratified_sample

    cfg = TrainConfig()  # every 25 steps, patience 6, min_delta 0.003, min_steps 100
    rising = [[s, 0.5 + s / 1e4] for s in range(25, 1001, 25)]  # +0.0025 an evaluation
    flat_after_100 = [[s, 0.9 if s >= 100 else 0.5] for s in range(25, 1001, 25)]
    assert shipped_stop(flat_after_100, cfg) == 100 + cfg.patience * cfg.eval_every
    # gains under min_delta an evaluation, 0.005 over two: the best moves every second one
    assert shipped_stop(rising, cfg) is None
    labels = np.array([0] * 1000 + [1] * 5 + [2] * 300)
    rows = stratified_sample(labels, 100, seed=1)
    assert np.bincount(labels[rows]).tolist() == [100, 5, 100]
    assert np.array_equal(rows, np.unique(rows))


def test_dense_plateau_refuses_a_test_layout(capsys):
    from clipfields.cli import run_script
    from experiments.dense_plateau import main as dense_main

    assert run_script(lambda: dense_main(["--layouts", "4"])) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("error: --layouts: [4] are not calibration"), err


# ---------------------------------------------------------------- experiments.grouping_cell


def test_grouping_cell_compares_the_rule_before_with_each_factor():
    from experiments.grouping_cell import _cells, nearest_spacing

    xyz = np.stack(np.meshgrid(np.arange(0, 1, 0.02), np.arange(0, 1, 0.02), [0.0]), -1)
    xyz = xyz.reshape(-1, 3).astype(np.float32)
    twins = np.concatenate([xyz, xyz + np.float32([0, 0, 0.001])])
    assert nearest_spacing(xyz) == pytest.approx(0.02, rel=1e-4)
    assert nearest_spacing(twins) == pytest.approx(0.001, rel=1e-3)  # what the rule saw
    cells = _cells({"nearest_mm": 1.0, "spacing_mm": 20.0}, (1.5, 2.5))
    assert cells == [("2.5 x nearest (before)", pytest.approx(0.0025)),
                     ("1.5 x spacing", pytest.approx(0.03)),
                     ("2.5 x spacing", pytest.approx(0.05))]  # fmt: skip


def test_grouping_cell_refuses_a_test_layout(capsys):
    from clipfields.cli import run_script
    from experiments.grouping_cell import main as cell_main

    assert run_script(lambda: cell_main(["--layouts", "1", "5"])) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("error: --layouts: [5] are not calibration"), err
