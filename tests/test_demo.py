"""The demo, and a field trained on the real APC scene (3 ground-truth views, the shelf as
background, all-mpnet-base-v2, CLIP off): every query's result is printed, the absent one is not
found, "tissue box" lands on the tissue box object, held-out views are segmented and scored on
every pixel with depth."""

from __future__ import annotations

import json

import numpy as np
import pytest

from clipfields.cli import main
from clipfields.errors import ClipFieldsError


def test_missing_sample_scene_says_where_it_looked(tmp_path, monkeypatch, capsys):
    from clipfields.demo import DemoConfig, run_demo

    monkeypatch.setenv("CLIPFIELDS_DATA", str(tmp_path / "nodata"))
    monkeypatch.setenv("CLIPFIELDS_CACHE", str(tmp_path / "cache"))
    import clipfields.paths as paths

    monkeypatch.setattr(paths, "REPO_ROOT", tmp_path / "repo")
    # No network in tests: the download goes to a local URL that does not exist.
    monkeypatch.setenv("CLIPFIELDS_SAMPLE_URL", (tmp_path / "offline").as_uri() + "/{rel}")
    with pytest.raises(ClipFieldsError, match="apc-shelf-scene-0000.*not found"):
        run_demo(DemoConfig(out_dir=tmp_path / "out", quick=True))
    assert main(["demo", "--quick", "-o", str(tmp_path / "out")]) == 2
    err = capsys.readouterr().err
    assert err.startswith("error: ") and "CLIPFIELDS_DATA" in err and "downloading" in err
    assert str(tmp_path / "shared" / "data") in err
    assert not (tmp_path / "cache" / "data" / "apc-shelf-scene-0000").exists()


@pytest.fixture(scope="module")
def demo_out(tmp_path_factory, apc_path):
    from clipfields.demo import DEMO_TRAIN, DemoConfig, run_demo

    out = tmp_path_factory.mktemp("demo") / "out"
    lines: list[str] = []
    summary = run_demo(DemoConfig(out_dir=out, quick=True, steps=DEMO_TRAIN["steps"]),
                       progress=False, log=lambda *a: lines.append(" ".join(map(str, a))))  # fmt: skip
    return out, summary, lines


@pytest.mark.slow
def test_demo_writes_its_report_and_prints_every_query(demo_out):
    from clipfields.demo import QUERIES

    out, s, lines = demo_out
    assert (out / "index.html").is_file() and (out / "summary.json").is_file()
    saved = json.loads((out / "summary.json").read_text())
    assert saved["heldout"]["miou"] == pytest.approx(s["heldout"]["miou"])
    assert "validation frames" in saved["settings"] and "calibration queries" in saved["settings"]
    kinds = {a["kind"] for a in s["queries"]}
    assert {"literal", "descriptive", "functional", "absent"} <= kinds
    assert [a["query"] for a in s["queries"]] == [q for _, q, _ in QUERIES]
    html = (out / "index.html").read_text()
    log = "\n".join(lines)
    for a in s["queries"]:
        assert (out / a["image"]).is_file()
        assert a["query"] in html
        # every result is printed, hit or miss, with found
        line = next(ln for ln in lines if f"{a['query']!r}" in ln)
        assert f"found={a['found']}" in line and ("HIT" in line or "MISS" in line)
        assert ("HIT" in line) == a["hit"]
    assert f"{s['query_hits']} of {len(s['queries'])} answers right" in log
    assert "mIoU" in html and "background included" in html


@pytest.mark.slow
def test_demo_scores_every_pixel_with_depth_and_paints_the_shelf_as_background(demo_out, apc_path):
    from clipfields.demo import HELDOUT_FRAMES
    from clipfields.io import open_capture

    _, s, _ = demo_out
    h = s["heldout"]
    cap = open_capture(apc_path, load_labels=True)
    depth_pixels = sum(int((cap.read(i).depth > 0).sum()) for i in HELDOUT_FRAMES)
    assert h["pixels"] + h["unscored"] == depth_pixels and h["unscored"] == 0
    assert set(h["per_class_iou"]) == {"background", "creativity_chenille_stems",
                                       "i_am_a_bunny_book", "kleenex_tissue_box",
                                       "laugh_out_loud_joke_book"}  # fmt: skip
    print("held-out", {k: round(v, 3) for k, v in h["per_class_iou"].items()}, h["miou"])
    assert h["per_class_iou"]["background"] > 0.9  # the shelf is background, not an object
    assert h["miou"] > 0.6 and h["pixel_accuracy"] > 0.9  # ~0.74 of these pixels are shelf


@pytest.mark.slow
def test_demo_queries_land_on_their_objects_and_the_absent_one_is_not_found(demo_out):
    _, s, _ = demo_out
    by = {a["query"]: a for a in s["queries"]}
    bike = by["a red bicycle"]
    assert bike["found"] is False and bike["hit"]
    tissue = by["tissue box"]
    assert tissue["found"] and tissue["object"] == "kleenex_tissue_box" and tissue["hit"]
    for q in ("a book with a bunny on the cover", "a book of jokes"):
        assert by[q]["hit"] and by[q]["object"] == by[q]["expect"], by[q]
    # each answer names its best object; a hit is found and on the ground truth it reports
    for a in s["queries"]:
        assert a["object"] is not None and a["objects"][0] == a["object"]
        if a["expect"] != "absent":
            assert a["hit"] == (a["found"] and a["located"])
            if a["located"]:
                assert a["ground_truth_at_best"] == a["expect"] and a["distance_m"] <= 0.02


def _mask_label(point, frame):
    """Ground-truth label of ``frame`` where ``point`` projects, or None when it projects
    outside the image or lies more than 2 cm behind the observed surface there (hidden)."""
    from clipfields.geometry import project

    uv, z = project(np.asarray(point, np.float32)[None], frame.K, frame.pose)
    u, v = np.rint(uv[0]).astype(int)
    if z[0] <= 0 or not (0 <= u < frame.width and 0 <= v < frame.height):
        return None
    d = frame.depth[v, u]
    if d > 0 and z[0] > d + 0.02:
        return None
    return int(frame.labels["semantic"][v, u])


@pytest.mark.slow
def test_apc_field_finds_the_tissue_box_and_segments_held_out_views(demo_out, apc_path):
    import clipfields
    from clipfields.demo import HELDOUT_FRAMES, LABEL_FRAMES
    from clipfields.eval.queries import gt_label_cloud
    from clipfields.io import open_capture

    out, _, _ = demo_out
    mem = clipfields.load(out / "run")
    assert mem.config["encoders"]["text"]["name"] == "all-mpnet-base-v2"
    assert not mem.has_visual and mem.background == ["background"]
    cap = open_capture(apc_path, load_labels=True)
    tissue = cap.label_names.index("kleenex_tissue_box")
    res = mem.query("tissue box", top_k=3)
    # 1) The answer projects inside the tissue-box mask of the held-out views that see it.
    seen = [_mask_label(res.best, cap.read(i)) for i in HELDOUT_FRAMES]
    seen = [s for s in seen if s is not None]
    print("tissue box answer", np.round(res.best, 3).tolist(), "held-out mask labels", seen)
    assert seen and all(s == tissue for s in seen)
    # 2) And lies within 2 cm of ground-truth tissue-box points, from the 12 frames whose masks
    #    training never saw (the held-out three alone have a depth hole there).
    unlabelled = [i for i in cap.frame_ids if i not in LABEL_FRAMES]
    gxyz, glab = gt_label_cloud(cap, unlabelled, stride=1)
    d = np.linalg.norm(gxyz[glab == tissue] - res.best, axis=1).min()
    print(f"distance to the nearest gt tissue-box point: {100 * d:.2f} cm")
    assert d < 0.02
    # 3) The object is the tissue box: its box holds most ground-truth tissue-box points of the
    #    unlabelled frames, and few of anything else.
    o = res.object
    inside = np.all((gxyz >= o.box_min - 0.01) & (gxyz <= o.box_max + 0.01), axis=1)
    assert inside[glab == tissue].mean() > 0.8
    assert (glab[inside] == tissue).mean() > 0.5
    # Held-out segmentation, scored here against the gt masks on every pixel with depth, the
    # shelf (gt id 0) as the run's background class.
    vocab_to_gt = np.array([0 if n == "background" else cap.label_names.index(n)
                            for n in mem.vocabulary])  # fmt: skip
    ious, accs = [], []
    for i in HELDOUT_FRAMES:
        assert i not in LABEL_FRAMES
        f = cap.read(i)
        seg = mem.segment(f.depth, f.pose, f.K)
        gt = f.labels["semantic"]
        valid = f.depth > 0
        pred = np.where(seg.labels >= 0, vocab_to_gt[np.maximum(seg.labels, 0)], -1)
        accs.append((pred == gt)[valid].mean())
        for g in vocab_to_gt:
            p, t = (pred == g) & valid, (gt == g) & valid
            if (p | t).any():
                ious.append((p & t).sum() / (p | t).sum())
    miou, acc = float(np.mean(ious)), float(np.mean(accs))
    print(f"APC held-out frames {HELDOUT_FRAMES}: mIoU {miou:.3f}, pixel accuracy {acc:.3f}")
    assert miou > 0.5 and acc > 0.8  # all-background would score 0.74 accuracy, mIoU 0.15


@pytest.mark.slow
def test_query_table_evaluation_runs_on_the_demo_run(demo_out, apc_path):
    """The query-table evaluation (python -m clipfields.eval.queries) on the demo's run: every
    method answers, literal queries land, the absent one is not found."""
    import clipfields
    from clipfields.eval.queries import apc_scene, evaluate, load_queries, summarise

    out, _, _ = demo_out
    mem = clipfields.load(out / "run", progress=False)
    scene = apc_scene()
    want = {"tissue box", "i am a bunny book", "a red bicycle", "a television"}
    qs = [q for q in load_queries(scene.queries, "test") if q.text in want]
    rows = evaluate(scene, mem, qs)
    by = {r["text"]: r for r in rows}
    for t in ("tissue box", "i am a bunny book"):
        assert by[t]["field"]["hit"] and by[t]["field"]["found"], by[t]["field"]
        assert by[t]["voxelmap"]["hit"]
        views = by[t]["reprojection"]["views"]
        assert views and all(v["frame"] in scene.test_frames for v in views)
        assert by[t]["reprojection"]["hits"] >= len(views) - 1
    assert by["a red bicycle"]["field"]["found"] is False and by["a red bicycle"]["field"]["hit"]
    assert "reprojection" not in by["a red bicycle"]  # no notion of "absent" in 2D transfer
    s = summarise(rows)
    assert s["found"]["field"]["false_positive_rate"] == 0.0
    assert s["kinds"]["literal"]["field"] == 1.0
