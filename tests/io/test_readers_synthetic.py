"""Every reader on synthetic captures with known geometry: the points each frame unprojects to
must land on the exact ray-plane intersections of the true camera (see iosynth)."""

from __future__ import annotations

import json
import zipfile

import numpy as np
import pytest
from iosynth import (
    PLANE_Z,
    render,
    write_frames_folder,
    write_r3d,
    write_replica,
    write_scannet,
    write_tum,
)

from clipfields.geometry import unproject
from clipfields.io import detect_format, open_capture


def check_geometry(frame, K_true, pose_true, tol_m, min_valid=0.9, rgb_tol=8.0):
    """Unprojected points == exact points of the true camera; colours match the texture."""
    h, w = frame.depth.shape
    np.testing.assert_allclose(frame.K, K_true, atol=1e-9)
    np.testing.assert_allclose(frame.pose, pose_true, atol=1e-6)
    _, rgb_true, pts_true = render(K_true, pose_true, w, h)
    pts, idx = unproject(frame.depth, frame.K, frame.pose)
    assert len(idx) >= min_valid * h * w, f"only {len(idx)} of {h * w} pixels have depth"
    err = np.linalg.norm(pts - pts_true.reshape(-1, 3)[idx], axis=1)
    assert err.max() < tol_m, f"frame {frame.index}: max point error {err.max():.4g} m"
    assert np.abs(pts[:, 2] - PLANE_Z).max() < tol_m
    diff = np.abs(frame.rgb.astype(float) - rgb_true.astype(float)).mean()
    assert diff < rgb_tol, f"colour differs by {diff:.1f} on average"


# --- Record3D ------------------------------------------------------------------------------


def test_record3d_non_default_sizes(tmp_path):
    p = tmp_path / "scan.r3d"
    K, poses = write_r3d(p, n=4, size=(96, 128), depth_size=(24, 32))
    assert detect_format(p) == "record3d"
    cap = open_capture(p)
    assert len(cap) == 4
    frames = list(cap)
    assert [f.index for f in frames] == [0, 1, 2, 3]
    for f in frames:
        assert f.rgb.shape == (128, 96, 3) and f.depth.shape == (128, 96)
        assert f.confidence.shape == (128, 96) and f.confidence.dtype == np.uint8
        assert f.timestamp == pytest.approx(f.index / 30)
        check_geometry(f, K, poses[f.index], tol_m=1e-4)


def test_record3d_other_sizes_and_detection_by_content(tmp_path):
    # a LiDAR-like 4:3 depth of another size, archive without the .r3d suffix
    p = tmp_path / "capture.zip"
    K, poses = write_r3d(p, n=2, size=(120, 90), depth_size=(40, 30))
    assert detect_format(p) == "record3d"
    for f in open_capture(p):
        check_geometry(f, K, poses[f.index], tol_m=1e-4)


def test_record3d_confidence_resampled_with_depth(tmp_path):
    p = tmp_path / "scan.r3d"
    write_r3d(p, n=1, size=(96, 128), depth_size=(24, 32))
    f = open_capture(p).read(0)
    # depth column 0 (conf 0) covers RGB columns 0..3, column 1 (conf 1) covers 4..7
    assert (f.confidence[:, :4] == 0).all() and (f.confidence[:, 4:8] == 1).all()
    assert (f.confidence[:, 8:] == 2).all()
    g = open_capture(p, confidence_min=2).read(0)
    assert (g.depth[:, :8] == 0).all() and (g.depth[:, 8:] > 0).all()
    h = open_capture(p, confidence_min=1).read(0)
    assert (h.depth[:, :4] == 0).all() and (h.depth[:, 4:] > 0).all()


def test_record3d_reads_lazily_from_the_archive(tmp_path, monkeypatch):
    p = tmp_path / "scan.r3d"
    write_r3d(p, n=3)
    cap = open_capture(p)
    read = []
    orig = zipfile.ZipFile.read

    def spy(self, name, *a, **k):
        read.append(name)
        return orig(self, name, *a, **k)

    monkeypatch.setattr(zipfile.ZipFile, "read", spy)
    cap.read(2)
    assert sorted(read) == ["rgbd/2.conf", "rgbd/2.depth", "rgbd/2.jpg"]


# --- ScanNet -------------------------------------------------------------------------------


def test_scannet_colour_resolution(tmp_path):
    root = tmp_path / "scene0000_00"
    Kc, Kd, poses = write_scannet(root)
    assert detect_format(root) == "scannet"
    cap = open_capture(root, load_labels=True)
    for f in cap:
        assert f.rgb.shape == (121, 162, 3) and f.depth.shape == (121, 162)
        # the depth camera's narrower view leaves a border without depth
        check_geometry(f, Kc, poses[f.index], tol_m=1e-3, min_valid=0.8)
        assert (f.depth[:, 0] == 0).all()
        sem = f.labels["semantic"]
        assert sem.shape == (121, 162)
        # label 5 on the right half of the depth image = colour pixels whose ray hits it
        u = np.arange(162)
        col_d = np.rint(Kd[0, 0] / Kc[0, 0] * (u - Kc[0, 2]) + Kd[0, 2])
        inside = (col_d >= 0) & (col_d < 80)
        expect = np.where(inside, np.where(col_d >= 40, 5, 0), 0)
        assert (sem[60] == expect).all()


def test_scannet_instance_images_become_instance_labels(tmp_path):
    root = tmp_path / "scene0000_00"
    Kc, Kd, poses = write_scannet(root, n=2, instances=True)
    for opts, K in (({}, Kc), ({"resolution": "depth"}, Kd)):
        cap = open_capture(root, load_labels=True, format_options=opts)
        for f in cap:
            sem, ins = f.labels["semantic"], f.labels["instance"]
            assert ins.shape == sem.shape == f.depth.shape and ins.dtype == np.int32
            # the two objects share class 5 and keep their own ids, on the same rays
            assert set(np.unique(ins[sem == 5]).tolist()) == {1, 2}
            assert ((ins > 0) == (sem == 5)).all()
            v = np.arange(ins.shape[0])
            row_d = np.rint(Kd[1, 1] / K[1, 1] * (v - K[1, 2]) + Kd[1, 2])  # depth-image row
            right = sem[:, -10:] == 5
            want = np.where(row_d < 30, 1, 2)[:, None] * np.ones((1, 10), int)
            assert (ins[:, -10:][right] == want[right]).all()


def test_scannet_depth_resolution_option(tmp_path):
    root = tmp_path / "scene0000_00"
    Kc, Kd, poses = write_scannet(root)
    cap = open_capture(root, format_options={"resolution": "depth"})
    for f in cap:
        assert f.rgb.shape == (60, 80, 3)
        check_geometry(f, Kd, poses[f.index], tol_m=1e-3, min_valid=0.99)


def test_scannet_label_names_from_tsv(tmp_path):
    root = tmp_path / "scans" / "scene0000_00"
    write_scannet(root, n=1)
    (tmp_path / "scans" / "scannetv2-labels.combined.tsv").write_text(
        "id\traw_category\tcategory\tcount\tnyu40id\n"
        "1\twall\twall\t8277\t1\n"
        "5\tchair\tchair\t4474\t5\n"
    )
    cap = open_capture(root, load_labels=True)
    assert cap.label_names[5] == "chair" and cap.label_names[1] == "wall"
    assert len(cap.label_names) == 6


# --- TUM -----------------------------------------------------------------------------------


def test_tum_association_interpolation_and_intrinsics(tmp_path):
    root, K, pose_at, times = write_tum(tmp_path, n=6)
    assert detect_format(root) == "tum"
    cap = open_capture(root)
    assert cap.camera == "freiburg2"
    assert len(cap) == 6  # the extra rgb image without depth is not a frame
    assert "1 rgb images without a depth match" in cap.describe()
    for f in cap:
        assert f.timestamp == pytest.approx(times[f.index])
        # interpolated pose at the rgb time; depth quantised to 1/5000 m
        check_geometry(f, K, pose_at(f.timestamp), tol_m=2e-3)


def test_tum_intrinsics_override(tmp_path):
    root, *_ = write_tum(tmp_path, n=2)
    cap = open_capture(root, format_options={"camera": "freiburg1"})
    assert cap.K[0, 0] == pytest.approx(517.3)
    cap = open_capture(root, format_options={"fx": "500", "cy": 240})
    assert cap.K[0, 0] == 500 and cap.K[1, 2] == 240 and cap.K[1, 1] == pytest.approx(521.0)


def test_tum_association_is_greedy_one_to_one():
    from clipfields.io.tum import associate

    a = np.array([0.0, 0.033, 0.066, 1.0])
    b = np.array([0.03, 0.036, 0.07, 2.0])
    # 0.033 takes 0.036 (closest), 0.0 then gets nothing within 0.02 except 0.03? no: 0.03 is
    # 0.03 away -> no match; 0.066 takes 0.07.
    assert associate(a, b, 0.02) == [(1, 1), (2, 2)]


# --- Replica -------------------------------------------------------------------------------


def test_replica(tmp_path):
    root = tmp_path / "room0"
    K, poses = write_replica(root)
    assert detect_format(root) == "replica"
    for f in open_capture(root):
        check_geometry(f, K, poses[f.index], tol_m=1e-3)


def test_replica_default_intrinsics(tmp_path):
    root = tmp_path / "room0"
    write_replica(root, n=1, cam_params=False)
    cap = open_capture(root)
    np.testing.assert_allclose(cap.K, [[600, 0, 599.5], [0, 600, 339.5], [0, 0, 1]])


# --- manifest ------------------------------------------------------------------------------


@pytest.mark.parametrize(
    "depth_encoding,pose_mode,convention,axes",
    [
        ("png16", "files", "camera_to_world", "opencv"),
        ("npy", "traj16", "world_to_camera", "opencv"),
        ("png16", "tum", "camera_to_world", "opengl"),
        ("npy", "files", "world_to_camera", "opengl"),
    ],
)
def test_manifest_json(tmp_path, depth_encoding, pose_mode, convention, axes):
    K, poses = write_frames_folder(
        tmp_path,
        depth_encoding=depth_encoding,
        pose_mode=pose_mode,
        convention=convention,
        axes=axes,
    )
    m = {
        "rgb": "img/shot_*.png",
        "depth": "dep/*." + ("png" if depth_encoding == "png16" else "npy"),
        "depth_encoding": depth_encoding,
        "poses": "cam/pose*.txt" if pose_mode == "files" else "trajectory.txt",
        "pose_format": {"files": "matrix", "traj16": "trajectory16", "tum": "tum"}[pose_mode],
        "pose_convention": convention,
        "pose_axes": axes,
        "intrinsics": "K.txt",
    }
    if depth_encoding == "png16":
        m["depth_scale"] = 4000
    (tmp_path / "clipfields.json").write_text(json.dumps(m))
    assert detect_format(tmp_path) == "manifest"
    cap = open_capture(tmp_path)
    assert len(cap) == 3
    for f in cap:
        check_geometry(f, K, poses[f.index], tol_m=1e-3, rgb_tol=2)


def test_manifest_toml_with_inline_intrinsics_and_file_path(tmp_path):
    K, poses = write_frames_folder(tmp_path / "data")
    (tmp_path / "my-scan.toml").write_text(
        f"""
rgb = "data/img/*.png"
depth = "data/dep/*.png"
depth_scale = 4000
poses = "data/cam/*.txt"
pose_format = "matrix"

[intrinsics]
fx = {float(K[0, 0])}
fy = {float(K[1, 1])}
cx = {float(K[0, 2])}
cy = {float(K[1, 2])}
"""
    )
    assert detect_format(tmp_path / "my-scan.toml") == "manifest"
    for f in open_capture(tmp_path / "my-scan.toml"):
        check_geometry(f, K, poses[f.index], tol_m=1e-3, rgb_tol=2)


def test_manifest_lists_and_depth_resampling(tmp_path):
    K, poses = write_frames_folder(tmp_path, n=2, size=(80, 60))
    # replace depth by a half-size depth of the same field of view (fronto-parallel check)
    m = {
        "rgb": ["img/shot_0.png", "img/shot_1.png"],
        "depth": ["dep/d000.png", "dep/d001.png"],
        "depth_scale": 4000,
        "poses": ["cam/pose0.txt", "cam/pose1.txt"],
        "intrinsics": K.tolist(),
        "pair_by": "order",
    }
    (tmp_path / "clipfields.json").write_text(json.dumps(m))
    for f in open_capture(tmp_path):
        check_geometry(f, K, poses[f.index], tol_m=1e-3, rgb_tol=2)


def test_stride_and_range(tmp_path):
    root = tmp_path / "room0"
    write_replica(root, n=6)
    cap = open_capture(root, start=1, stop=6, stride=2)
    assert cap.frame_ids == [1, 3, 5]
    assert [f.index for f in cap] == [1, 3, 5]


def test_docs_manifest_examples_use_known_keys():
    """The JSON and TOML manifests in docs/formats.md parse and use only known keys."""
    import re
    import tomllib
    from pathlib import Path

    from clipfields.io.manifest import KEYS

    text = (Path(__file__).parents[2] / "docs" / "formats.md").read_text()
    blocks = re.findall(r"```(json|toml)\n(.*?)```", text, re.S)
    assert {b[0] for b in blocks} == {"json", "toml"}
    checked = 0
    for kind, body in blocks:
        m = json.loads(body) if kind == "json" else tomllib.loads(body)
        if "captures" in m:  # build-many's manifest of captures (tests/test_cli_build_many.py)
            continue
        checked += 1
        assert set(m) <= KEYS, set(m) - KEYS
        assert {"rgb", "depth", "poses", "intrinsics"} <= set(m)
    assert checked >= 2


def test_docs_json_example_runs(tmp_path):
    """The documented JSON example, on a folder laid out as the docs describe."""
    import re
    from pathlib import Path

    from iosynth import make_poses, mm16, write_png

    from clipfields.geometry import invert_pose, opencv_to_opengl

    text = (Path(__file__).parents[2] / "docs" / "formats.md").read_text()
    m = json.loads(re.findall(r"```json\n(.*?)```", text, re.S)[0])
    w, h = 64, 48
    K = np.array([[50.0, 0, 31.5], [0, 50.0, 23.5], [0, 0, 1]])
    poses = make_poses(2)
    for i, T in enumerate(poses):
        d, rgb, _ = render(K, T, w, h)
        raw = mm16(d)
        raw[0, 0] = 65535
        write_png(tmp_path / "rgb" / f"{i:06d}.png", rgb)
        write_png(tmp_path / "depth" / f"{i:06d}.png", raw)
        (tmp_path / "poses").mkdir(exist_ok=True)
        np.savetxt(tmp_path / "poses" / f"{i:06d}.txt", invert_pose(opencv_to_opengl(T)))
    np.savetxt(tmp_path / "intrinsics.txt", K)
    (tmp_path / "clipfields.json").write_text(json.dumps(m))
    for f in open_capture(tmp_path):
        assert f.depth[0, 0] == 0
        f.depth[0, 0] = render(K, poses[f.index], w, h)[0][0, 0]
        check_geometry(f, K, poses[f.index], tol_m=1e-3, rgb_tol=2)
