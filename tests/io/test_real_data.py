"""The 7-Scenes and APC readers on the real sample data, and a manifest that points at the
kitchen's frames in place (nothing is copied)."""

from __future__ import annotations

import json

import numpy as np

from clipfields.geometry import rigid_problem, unproject
from clipfields.io import detect_format, open_capture


def test_sevenscenes_kitchen(kitchen_path):
    assert detect_format(kitchen_path) == "7scenes"
    cap = open_capture(kitchen_path, stride=100)
    assert len(cap) == 10 and cap._num_frames() == 1000
    np.testing.assert_allclose(cap.K, [[585, 0, 320], [0, 585, 240], [0, 0, 1]])
    for f in cap:
        assert f.rgb.shape == (480, 640, 3) and f.rgb.dtype == np.uint8
        assert f.depth.shape == (480, 640) and f.depth.dtype == np.float32
        assert rigid_problem(f.pose) is None
    f0 = cap.read(0)
    valid = (f0.depth > 0).mean()
    assert 0.85 < valid < 0.93  # README: ~89% valid in frame 0
    assert 0.5 < np.median(f0.depth[f0.depth > 0]) < 4.0


def test_sevenscenes_depth_range_filter(kitchen_path):
    f = open_capture(kitchen_path, depth_min=1.0, depth_max=2.0).read(0)
    d = f.depth[f.depth > 0]
    assert d.min() >= 1.0 and d.max() <= 2.0


def test_apc_scene(apc_path):
    assert detect_format(apc_path) == "apc"
    cap = open_capture(apc_path, load_labels=True)
    assert len(cap) == 15
    f = cap.read(0)
    assert 0.2 < (f.depth > 0).mean() < 0.32  # README: ~26%
    assert 0.45 < np.median(f.depth[f.depth > 0]) < 0.65  # README: median 0.55 m
    ids = sorted(set(np.unique(f.labels["semantic"]).tolist()) - {0})
    assert ids == [8, 19, 22, 24]
    assert [cap.label_names[i] for i in ids] == sorted(cap.score_names)
    assert f.labels["scores"].shape == (4, 480, 640)


def test_manifest_pointing_at_the_kitchen_in_place(tmp_path, kitchen_path):
    m = {
        "rgb": str(kitchen_path / "frame-*.color.jpg"),
        "depth": str(kitchen_path / "frame-*.depth.png"),
        "depth_scale": 1000,
        "depth_invalid": [65535],
        "poses": str(kitchen_path / "frame-*.pose.txt"),
        "intrinsics": str(kitchen_path / "camera-intrinsics.txt"),
    }
    (tmp_path / "clipfields.json").write_text(json.dumps(m))
    assert list(tmp_path.iterdir()) == [tmp_path / "clipfields.json"]  # nothing copied
    man = open_capture(tmp_path, stride=250)
    ref = open_capture(kitchen_path, stride=250)
    assert man.format == "manifest" and len(man) == len(ref) == 4
    for a, b in zip(man, ref, strict=True):
        assert a.index == b.index
        np.testing.assert_array_equal(a.depth, b.depth)
        np.testing.assert_array_equal(a.rgb, b.rgb)
        np.testing.assert_allclose(a.pose, b.pose)
        np.testing.assert_allclose(a.K, b.K)
        pa, _ = unproject(a.depth, a.K, a.pose)
        pb, _ = unproject(b.depth, b.K, b.pose)
        np.testing.assert_allclose(pa, pb)
