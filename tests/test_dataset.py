import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from clipfields.dataset import (
    BuildConfig,
    PointDataset,
    build_dataset,
    load_dataset,
    save_dataset,
)
from clipfields.encoders import TextEncoder
from clipfields.errors import DatasetError
from labels.boxsource import BoxSource
from labels.synth import K, write_capture

TESTS = Path(__file__).parent


@pytest.fixture(scope="module")
def minilm():
    return TextEncoder("minilm")


@pytest.fixture
def cap(tmp_path):
    return write_capture(tmp_path / "cap", n=7)


def _cfg(**kw):
    base = dict(text_encoder="minilm", clip="none", frames_per_shard=2, max_points_per_frame=500,
                subsample=0.8, seed=3)  # fmt: skip
    base.update(kw)
    return BuildConfig(**base)


def _same(a, b):
    assert a.vocabulary == b.vocabulary
    for k in a.points:
        np.testing.assert_array_equal(a.points[k], b.points[k], err_msg=k)
    np.testing.assert_array_equal(a.text_embeddings, b.text_embeddings)
    np.testing.assert_array_equal(a.scene_xyz, b.scene_xyz)
    np.testing.assert_array_equal(a.scene_rgb, b.scene_rgb)
    np.testing.assert_array_equal(a.bounds, b.bounds)


def test_build_fields_and_geometry(cap, tmp_path, minilm):
    res = build_dataset(cap, tmp_path / "ds", _cfg(), source=BoxSource(), text_encoder=minilm,
                        progress=False)  # fmt: skip
    ds = load_dataset(res.path)
    p = ds.points
    assert ds.vocabulary == ["box", "wall"]
    assert ds.text_embeddings.shape == (2, 384)
    assert (
        ds.meta["clip"] is None and "BuildConfig.clip='none'" in ds.meta["visual_disabled_reason"]
    )
    assert ds.view_embeddings is None and (p["view"] == -1).all()
    assert ds.meta["complete"] and not (res.path / "parts").exists()
    # per-frame cap, all frames labelled
    assert np.bincount(p["frame"]).max() <= 500 and set(p["frame"].tolist()) == set(range(7))
    box = p["label"] == 0
    np.testing.assert_allclose(p["confidence"][box], 0.75)
    np.testing.assert_allclose(p["confidence"][~box], 0.5)
    assert (p["instance"][box] == 1).all() and (p["instance"][~box] == -1).all()
    # geometry: pose is a translation 0.05*i in x; camera-frame z is the synthetic depth
    z = p["xyz"][:, 2]
    np.testing.assert_allclose(z[~box], 2.0, atol=1e-5)
    cam = p["xyz"] - np.stack([0.05 * p["frame"], 0 * z, 0 * z], 1)
    np.testing.assert_allclose(p["distance"], np.linalg.norm(cam, axis=1), rtol=1e-5)
    u = cam[:, 0] / cam[:, 2] * K[0, 0] + K[0, 2]
    assert np.allclose(u, np.round(u), atol=1e-3)  # lands on pixel centres
    assert res.summary["labels"] == {
        "wall": int((~box).sum()),
        "box": int(box.sum()),
    } or res.summary["labels"] == {"box": int(box.sum()), "wall": int((~box).sum())}
    assert ds.scene_xyz.shape[0] > 0 and np.all(ds.bounds[0] <= ds.scene_xyz.min(0) + 1e-6)


def test_scene_cloud_is_the_ingest_fusion_of_the_capture(cap, tmp_path, minilm):
    """One fusion implementation: the dataset's scene cloud (fused chunk by chunk, 2 frames a
    chunk, merged from the chunks' sums) is what ``ingest`` gives for the same capture,
    resolution and pixel stride."""
    from clipfields.ingest import ingest
    from clipfields.io import open_capture

    for vs, stride in ((0.02, None), (0.01, 2)):
        res = build_dataset(cap, tmp_path / f"ds{vs}", _cfg(voxel_size=vs, scene_pixel_stride=stride),
                            source=BoxSource(), text_encoder=minilm, progress=False)  # fmt: skip
        ds = load_dataset(res.path)
        used = res.summary["scene_pixel_stride"]
        assert used == (stride or 1)  # auto: 0.02 m * 60 px / ~2 m < 1 -> every pixel
        ref = ingest(open_capture(cap), voxel_size=vs, pixel_stride=used)
        assert len(ds.scene_xyz) == len(ref.xyz) == res.summary["scene_points"]
        np.testing.assert_allclose(ds.scene_xyz, ref.xyz, rtol=0, atol=1e-6)
        np.testing.assert_array_equal(ds.scene_rgb, ref.rgb)


def test_label_frame_choice(cap, tmp_path, minilm):
    res = build_dataset(cap, tmp_path / "a", _cfg(label_frames=[1, 5]), source=BoxSource(),
                        text_encoder=minilm, progress=False)  # fmt: skip
    assert set(load_dataset(res.path).points["frame"].tolist()) == {1, 5}
    r1 = build_dataset(cap, tmp_path / "b", _cfg(num_labelled=3, seed=9), source=BoxSource(),
                       text_encoder=minilm, progress=False)  # fmt: skip
    fr = load_dataset(r1.path).meta["label_frames"]
    assert len(fr) == 3 and r1.summary["labelled_frames"] == 3
    with pytest.raises(DatasetError, match=r"BuildConfig\.label_frames \[40\] are not frames"):
        build_dataset(cap, tmp_path / "c", _cfg(label_frames=[40]), source=BoxSource(),
                      text_encoder=minilm, progress=False)  # fmt: skip
    with pytest.raises(DatasetError, match="only 7 frames can be labelled"):
        build_dataset(cap, tmp_path / "c", _cfg(num_labelled=8), source=BoxSource(),
                      text_encoder=minilm, progress=False)  # fmt: skip


def test_depth_range_and_user_vocabulary(cap, tmp_path, minilm):
    res = build_dataset(cap, tmp_path / "d", _cfg(depth_max=1.5, vocabulary=["chair", "box"]),
                        source=BoxSource(), text_encoder=minilm, progress=False)  # fmt: skip
    ds = load_dataset(res.path)
    assert ds.vocabulary == ["chair", "box"]  # user's vocabulary first; the wall is cut off
    assert (ds.points["label"] == 1).all() and ds.points["xyz"][:, 2].max() < 1.5
    with pytest.raises(DatasetError, match="no labelled points"):
        build_dataset(cap, tmp_path / "e", _cfg(depth_min=3.0, depth_max=4.0),
                      source=BoxSource(), text_encoder=minilm, progress=False)  # fmt: skip


def test_resume_after_exception_equals_uninterrupted(cap, tmp_path, minilm):
    ref = load_dataset(build_dataset(cap, tmp_path / "ref", _cfg(), source=BoxSource(),
                                     text_encoder=minilm, progress=False).path)  # fmt: skip
    out = tmp_path / "int"
    with pytest.raises(RuntimeError, match="simulated crash"):
        build_dataset(cap, out, _cfg(), source=BoxSource(fail_at=5), text_encoder=minilm,
                      progress=False)  # fmt: skip
    prog = json.loads((out / "progress.json").read_text())
    assert [c["chunk"] for c in prog["chunks"]] == [0, 1]  # frames 0-3 finished
    assert not (out / "meta.json").exists()
    with pytest.raises(DatasetError, match="did not finish"):
        load_dataset(out)
    res = build_dataset(cap, out, _cfg(), source=BoxSource(), text_encoder=minilm, progress=False)
    assert res.summary["resumed_from_frame"] == 4
    _same(ref, load_dataset(out))
    # a corrupted finished shard is redone, not trusted
    out2 = tmp_path / "int2"
    with pytest.raises(RuntimeError):
        build_dataset(cap, out2, _cfg(), source=BoxSource(fail_at=5), text_encoder=minilm,
                      progress=False)  # fmt: skip
    shard = out2 / "points" / "shard-00001.safetensors"
    shard.write_bytes(shard.read_bytes()[:100])
    res = build_dataset(cap, out2, _cfg(), source=BoxSource(), text_encoder=minilm, progress=False)
    assert res.summary["resumed_from_frame"] == 2
    _same(ref, load_dataset(out2))


def test_resume_after_sigkill_equals_uninterrupted(cap, tmp_path, minilm):
    ref = load_dataset(build_dataset(cap, tmp_path / "ref", _cfg(), source=BoxSource(),
                                     text_encoder=minilm, progress=False).path)  # fmt: skip
    out = tmp_path / "killed"
    code = (
        "import sys; sys.path.insert(0, sys.argv[1]);"
        "from labels.boxsource import BoxSource;"
        "from test_dataset import _cfg;"
        "from clipfields.dataset import build_dataset;"
        "build_dataset(sys.argv[2], sys.argv[3], _cfg(), source=BoxSource(kill_at=3),"
        " progress=False)"
    )
    p = subprocess.run([sys.executable, "-c", code, str(TESTS), str(cap), str(out)],
                       capture_output=True, text=True, timeout=300)  # fmt: skip
    assert p.returncode == -9, p.stderr[-2000:]
    assert not (out / "meta.json").exists()
    done = json.loads((out / "progress.json").read_text())["chunks"]
    assert [c["chunk"] for c in done] == [0]
    res = build_dataset(cap, out, _cfg(), source=BoxSource(), text_encoder=minilm, progress=False)
    assert res.summary["resumed_from_frame"] == 2
    _same(ref, load_dataset(out))
    # finished: a rerun returns it untouched; other settings are refused
    again = build_dataset(cap, out, _cfg(), source=BoxSource(), text_encoder=minilm)
    assert again.summary == json.loads((out / "meta.json").read_text())["summary"]
    with pytest.raises(DatasetError, match="other settings"):
        build_dataset(cap, out, _cfg(seed=4), source=BoxSource(), text_encoder=minilm)


def test_save_load_roundtrip_unchanged(tmp_path):
    n = 5
    pts = {
        "xyz": np.random.default_rng(0).random((n, 3), np.float32),
        "label": np.arange(n, dtype=np.int32) % 2,
        "confidence": np.ones(n, np.float32),
        "instance": np.full(n, -1, np.int32),
        "frame": np.zeros(n, np.int32),
        "distance": np.ones(n, np.float32),
        "view": np.full(n, -1, np.int32),
        "rgb": np.zeros((n, 3), np.uint8),
    }
    ds = PointDataset(
        pts, ["a", "b"], np.eye(2, 4, dtype=np.float32), np.array([[0.0] * 3, [1.0] * 3])
    )
    save_dataset(ds, tmp_path / "x", shard_size=2)
    back = load_dataset(tmp_path / "x")
    assert back.vocabulary == ["a", "b"] and len(back) == n
    np.testing.assert_array_equal(back.points["xyz"], pts["xyz"])


def test_mapped_points_take_rows_across_shards_as_loaded(tmp_path):
    """:class:`MappedPoints` of a dataset's shards gives the rows ``load_dataset`` loads, for
    any sorted rows over several shards; ``load_dataset(points=False)`` leaves them on disk;
    a truncated shard is refused naming the file."""
    from clipfields.dataset import MappedPoints

    n = 23
    rng = np.random.default_rng(1)
    pts = {
        "xyz": rng.random((n, 3), np.float32),
        "label": (np.arange(n) % 3).astype(np.int32),
        "confidence": rng.random(n, np.float32),
        "instance": np.arange(n, dtype=np.int32) - 1,
        "frame": np.arange(n, dtype=np.int32) // 4,
        "distance": rng.random(n, np.float32),
        "view": np.full(n, -1, np.int32),
        "rgb": rng.integers(0, 255, (n, 3), dtype=np.uint8),
    }
    ds = PointDataset(pts, ["a", "b", "c"], np.eye(3, 4, dtype=np.float32),
                      np.array([[0.0] * 3, [1.0] * 3]))  # fmt: skip
    save_dataset(ds, tmp_path / "x", shard_size=5)
    lazy = load_dataset(tmp_path / "x", points=False)
    assert len(lazy) == 0 and lazy.meta["num_points"] == n and lazy.vocabulary == ds.vocabulary
    mp = MappedPoints(tmp_path / "x", lazy.meta["shards"])
    assert len(mp) == n and len(lazy.meta["shards"]) == 5
    for rows in (np.arange(n), np.array([0, 4, 5, 9, 10, 22]), np.array([7]), np.zeros(0, int)):
        got = mp.take(rows)
        for name, a in pts.items():
            np.testing.assert_array_equal(got[name], a[rows], err_msg=name)
    assert set(mp.take([3], ["xyz", "label"])) == {"xyz", "label"}
    shard = tmp_path / "x" / lazy.meta["shards"][2]["file"]
    shard.write_bytes(shard.read_bytes()[:-7])
    with pytest.raises(DatasetError, match=shard.name):
        MappedPoints(tmp_path / "x", lazy.meta["shards"])


def test_labelme_build_labels_annotated_frames(cap, tmp_path, minilm):
    d = tmp_path / "lm"
    d.mkdir()
    poly = [[23, 15], [39, 15], [39, 32], [23, 32]]  # inside the box in frames 2 and 4
    for i in (2, 4):
        (d / f"frame-{i:06d}.json").write_text(json.dumps({
            "imageWidth": 64, "imageHeight": 48,
            "shapes": [{"label": "box", "points": poly, "shape_type": "polygon"}],
        }))  # fmt: skip
    res = build_dataset(cap, tmp_path / "ds", _cfg(labels=f"labelme:{d}"), text_encoder=minilm,
                        progress=False)  # fmt: skip
    ds = load_dataset(res.path)
    assert ds.meta["label_frames"] == [2, 4] and ds.vocabulary == ["box"]
    assert set(ds.points["frame"].tolist()) == {2, 4}
    assert ds.points["xyz"][:, 2].max() < 1.5  # the polygon covers the box, not the wall


def test_two_objects_of_one_class_are_two_instances(tmp_path, minilm):
    """Instance ids come from the capture's instance masks, not from the class: two chairs
    (one ScanNet class, instance images 1 and 2) stay two instance ids, each on its own pixels."""
    sys.path.insert(0, str(TESTS / "io"))
    from iosynth import write_scannet

    from clipfields.geometry import invert_pose

    root = tmp_path / "scans" / "scene0000_00"
    Kc, Kd, poses = write_scannet(root, n=3, instances=True)
    (tmp_path / "scans" / "scannetv2-labels.combined.tsv").write_text(
        "id\traw_category\tcategory\tcount\tnyu40id\n5\tchair\tchair\t4474\t5\n"
    )
    cfg = BuildConfig(labels="gt", text_encoder="minilm", clip="none", seed=0)
    ds = load_dataset(build_dataset(root, tmp_path / "ds", cfg, text_encoder=minilm,
                                    progress=False).path)  # fmt: skip
    p = ds.points
    chair = p["label"] == ds.vocabulary.index("chair")
    assert chair.sum() > 100
    assert set(np.unique(p["instance"][chair]).tolist()) == {1, 2}
    # each chair point carries the id of the instance image at its pixel: instance 1 on the top
    # half of the depth image (rows < 30), 2 below; points back-projected into the depth camera
    for f in range(3):
        sel = chair & (p["frame"] == f)
        assert set(np.unique(p["instance"][sel]).tolist()) == {1, 2}
        T = invert_pose(poses[f])
        cam = p["xyz"][sel] @ T[:3, :3].T + T[:3, 3]
        row = np.rint(Kd[1, 1] * cam[:, 1] / cam[:, 2] + Kd[1, 2])
        np.testing.assert_array_equal(p["instance"][sel], np.where(row < 30, 1, 2))
