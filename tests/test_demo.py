"""The demo, and a field trained on the real APC scene (3 ground-truth views, all-mpnet-base-v2,
CLIP off): "tissue box" lands on the tissue box, held-out views are segmented."""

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
    from clipfields.demo import DemoConfig, run_demo

    out = tmp_path_factory.mktemp("demo") / "out"
    summary = run_demo(DemoConfig(out_dir=out, quick=True, steps=150), progress=False,
                       log=lambda *a: None)  # fmt: skip
    return out, summary


@pytest.mark.slow
def test_demo_writes_its_report(demo_out):
    out, s = demo_out
    assert (out / "index.html").is_file() and (out / "summary.json").is_file()
    saved = json.loads((out / "summary.json").read_text())
    assert saved["heldout"]["miou"] == pytest.approx(s["heldout"]["miou"])
    kinds = {a["kind"] for a in s["queries"]}
    assert {"literal", "descriptive", "functional"} <= kinds
    for a in s["queries"]:
        assert (out / a["image"]).is_file()
    html = (out / "index.html").read_text()
    assert "tissue box" in html and "mIoU" in html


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
    from clipfields.demo import HELDOUT_FRAMES, LABEL_FRAMES, gt_label_cloud
    from clipfields.io import open_capture

    out, _ = demo_out
    mem = clipfields.load(out / "run")
    assert mem.config["encoders"]["text"]["name"] == "all-mpnet-base-v2"
    assert not mem.has_visual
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
    # Held-out segmentation, scored here against the gt masks on object pixels with depth.
    vocab_to_gt = np.array([cap.label_names.index(n) for n in mem.vocabulary])
    ious, accs = [], []
    for i in HELDOUT_FRAMES:
        assert i not in LABEL_FRAMES
        f = cap.read(i)
        seg = mem.segment(f.depth, f.pose, f.K)
        gt = f.labels["semantic"]
        valid = (gt > 0) & (seg.labels >= 0)
        pred = vocab_to_gt[np.maximum(seg.labels, 0)]
        accs.append((pred == gt)[valid].mean())
        for g in vocab_to_gt:
            p, t = (pred == g) & valid, (gt == g) & valid
            if (p | t).any():
                ious.append((p & t).sum() / (p | t).sum())
    miou, acc = float(np.mean(ious)), float(np.mean(accs))
    print(f"APC held-out frames {HELDOUT_FRAMES}: mIoU {miou:.3f}, pixel accuracy {acc:.3f}")
    assert miou > 0.5 and acc > 0.7  # chance: ~0.25 accuracy over 4 objects
