"""Bad input: each problem gives one CaptureError naming the file, the frame and what is
wrong; ``skip_bad_frames`` skips such frames and records why."""

from __future__ import annotations

import json
import zipfile

import numpy as np
import pytest
from iosynth import write_frames_folder, write_png, write_r3d, write_replica, write_scannet

from clipfields.errors import CaptureError
from clipfields.io import detect_format, open_capture


def frames_manifest(tmp_path, **over):
    K, poses = write_frames_folder(tmp_path, n=3, depth_encoding=over.pop("enc", "png16"))
    m = {
        "rgb": "img/*.png",
        "depth": "dep/*.png",
        "depth_scale": 4000,
        "poses": "cam/*.txt",
        "intrinsics": "K.txt",
    }
    m.update(over)
    (tmp_path / "clipfields.json").write_text(json.dumps(m))
    return K, poses


def error_of(fn) -> str:
    with pytest.raises(CaptureError) as e:
        fn()
    msg = str(e.value)
    assert "\n" not in msg
    return msg


# --- poses -----------------------------------------------------------------------------------


def test_scannet_inf_pose_is_a_bad_frame(tmp_path):
    root = tmp_path / "scene"
    write_scannet(root, n=3, labels=False)
    bad = np.full((4, 4), -np.inf)
    np.savetxt(root / "pose" / "1.txt", bad)
    cap = open_capture(root)
    msg = error_of(lambda: list(cap))
    assert str(root / "pose" / "1.txt") in msg and "frame 1" in msg and "infinite" in msg
    cap = open_capture(root, skip_bad_frames=True)
    assert [f.index for f in cap] == [0, 2]
    assert len(cap.skipped) == 1 and cap.skipped[0].index == 1
    assert "infinite" in cap.skipped[0].reason


def test_pose_not_rigid_and_reflection(tmp_path):
    frames_manifest(tmp_path)
    p = tmp_path / "cam" / "pose1.txt"
    T = np.loadtxt(p)
    np.savetxt(p, T @ np.diag([1.3, 1, 1, 1]))
    msg = error_of(lambda: open_capture(tmp_path).read(1))
    assert str(p) in msg and "frame 1" in msg and "not orthonormal" in msg
    np.savetxt(p, T @ np.diag([-1.0, 1, 1, 1]))
    msg = error_of(lambda: open_capture(tmp_path).read(1))
    assert str(p) in msg and "determinant is -1" in msg


def test_tum_style_trajectory_bad_quaternion_names_line(tmp_path):
    write_frames_folder(tmp_path, n=3, pose_mode="tum")
    traj = tmp_path / "trajectory.txt"
    lines = traj.read_text().splitlines()
    lines[2] = "0.1 0 0 0 0 0 0 0"  # zero quaternion
    traj.write_text("\n".join(lines) + "\n")
    (tmp_path / "clipfields.json").write_text(
        json.dumps(
            {
                "rgb": "img/*.png",
                "depth": "dep/*.png",
                "depth_scale": 4000,
                "poses": "trajectory.txt",
                "pose_format": "tum",
                "intrinsics": "K.txt",
            }
        )
    )
    msg = error_of(lambda: open_capture(tmp_path).read(1))
    assert str(traj) in msg and "frame 1" in msg and "unit quaternion" in msg


# --- intrinsics ---------------------------------------------------------------------------------


def test_bad_intrinsics(tmp_path):
    frames_manifest(tmp_path, intrinsics={"fx": -5, "fy": 50, "cx": 40, "cy": 30})
    msg = error_of(lambda: open_capture(tmp_path))
    assert "clipfields.json" in msg and "focal lengths must be positive" in msg
    frames_manifest(tmp_path, intrinsics={"fx": 50, "fy": 50, "cx": 400, "cy": 30})
    msg = error_of(lambda: open_capture(tmp_path).read(0))
    assert "frame 0" in msg and "principal point" in msg and "outside" in msg


def test_record3d_bad_metadata(tmp_path):
    p = tmp_path / "a.r3d"
    write_r3d(p, n=1, meta_overrides={"K": [1, 2, 3]})
    msg = error_of(lambda: open_capture(p))
    assert f"{p}:metadata" in msg and "K has 3 numbers" in msg
    write_r3d(p, n=2, meta_overrides={"poses": [[0, 0, 0, 1, 0, 0, 0]]})
    msg = error_of(lambda: open_capture(p))
    assert "1 poses but the archive has 2 frames" in msg
    # depth size in the metadata disagrees with the stored depth
    write_r3d(p, n=1, meta_overrides={"dw": 25})
    msg = error_of(lambda: open_capture(p).read(0))
    assert f"{p}:rgbd/0.depth" in msg and "frame 0" in msg and "needs" in msg


def test_record3d_not_a_zip(tmp_path):
    p = tmp_path / "broken.r3d"
    p.write_bytes(b"not a zip at all")
    msg = error_of(lambda: open_capture(p))
    assert str(p) in msg and "zip" in msg


# --- sizes and dtypes -----------------------------------------------------------------------------


def test_image_depth_size_mismatch(tmp_path):
    root = tmp_path / "room"
    write_replica(root, n=2)
    write_png(root / "results" / "depth000001.png", np.ones((10, 10), np.uint16))
    msg = error_of(lambda: open_capture(root).read(1))
    assert "depth000001.png" in msg and "frame 1" in msg and "differs from colour size" in msg


def test_wrong_depth_dtype(tmp_path):
    root = tmp_path / "room"
    write_replica(root, n=2)
    write_png(root / "results" / "depth000000.png", np.ones((68, 120), np.uint8))
    msg = error_of(lambda: open_capture(root).read(0))
    assert "depth000000.png" in msg and "frame 0" in msg and "16-bit" in msg


def test_nan_depth_npy(tmp_path):
    write_frames_folder(tmp_path, n=2, depth_encoding="npy")
    d = np.load(tmp_path / "dep" / "d001.npy")
    d[3, 4] = np.nan
    np.save(tmp_path / "dep" / "d001.npy", d)
    m = {
        "rgb": "img/*.png",
        "depth": "dep/*.npy",
        "depth_encoding": "npy",
        "poses": "cam/*.txt",
        "intrinsics": "K.txt",
    }
    (tmp_path / "clipfields.json").write_text(json.dumps(m))
    msg = error_of(lambda: open_capture(tmp_path).read(1))
    assert "d001.npy" in msg and "frame 1" in msg and "1 NaN or infinite pixels" in msg
    m["depth_nan_invalid"] = True
    (tmp_path / "clipfields.json").write_text(json.dumps(m))
    f = open_capture(tmp_path).read(1)
    assert f.depth[3, 4] == 0 and f.depth[3, 5] > 0


# --- missing files and counts -------------------------------------------------------------------


def test_count_mismatch_scannet(tmp_path):
    root = tmp_path / "scene"
    write_scannet(root, n=3, labels=False)
    (root / "pose" / "2.txt").unlink()
    msg = error_of(lambda: open_capture(root))
    assert str(root) in msg and "3 colour images but 2 poses" in msg and "pose/2" in msg
    cap = open_capture(root, skip_bad_frames=True)
    assert [f.index for f in cap] == [0, 1]
    assert "pose" in cap.skipped[0].reason and "missing" in cap.skipped[0].reason


def test_count_mismatch_replica_trajectory(tmp_path):
    root = tmp_path / "room"
    write_replica(root, n=3)
    lines = (root / "traj.txt").read_text().splitlines()
    (root / "traj.txt").write_text("\n".join(lines[:2]) + "\n")
    msg = error_of(lambda: open_capture(root))
    assert "traj.txt" in msg and "2 poses but results/ has 3 frames" in msg


def test_count_mismatch_manifest(tmp_path):
    frames_manifest(tmp_path)
    (tmp_path / "dep" / "d002.png").unlink()
    msg = error_of(lambda: open_capture(tmp_path))
    assert "clipfields.json" in msg and "3 rgb files but 2 depth files" in msg
    assert "shot_2.png" in msg


def test_missing_colour_file_when_reading(tmp_path):
    root = tmp_path / "scene"
    write_scannet(root, n=2, labels=False)
    cap = open_capture(root)
    (root / "color" / "1.jpg").write_bytes(b"")
    msg = error_of(lambda: cap.read(1))
    assert "1.jpg" in msg and "frame 1" in msg and "cannot be decoded" in msg


def test_truncated_jpeg_and_png(tmp_path):
    root = tmp_path / "scene"
    write_scannet(root, n=3, labels=False)
    j = root / "color" / "1.jpg"
    j.write_bytes(j.read_bytes()[:-200])
    msg = error_of(lambda: open_capture(root).read(1))
    assert str(j) in msg and "frame 1" in msg and "truncated" in msg
    p = root / "depth" / "2.png"
    p.write_bytes(p.read_bytes()[:-40])
    msg = error_of(lambda: open_capture(root).read(2))
    assert str(p) in msg and "frame 2" in msg and "cannot be decoded" in msg
    cap = open_capture(root, skip_bad_frames=True)
    assert [f.index for f in cap] == [0]
    assert [s.index for s in cap.skipped] == [1, 2]


def test_corrupt_record3d_members(tmp_path):
    p = tmp_path / "a.r3d"
    write_r3d(p, n=2)
    q = tmp_path / "b.r3d"
    with zipfile.ZipFile(p) as src, zipfile.ZipFile(q, "w") as dst:
        for n in src.namelist():
            data = src.read(n)
            if n == "rgbd/1.depth":
                data = data[: len(data) // 2]
            dst.writestr(n, data)
    msg = error_of(lambda: open_capture(q).read(1))
    assert f"{q}:rgbd/1.depth" in msg and "frame 1" in msg


def test_duplicate_frame_ids(tmp_path):
    root = tmp_path / "scene"
    write_scannet(root, n=2, labels=False)
    (root / "color" / "01.jpg").write_bytes((root / "color" / "1.jpg").read_bytes())
    msg = error_of(lambda: open_capture(root))
    assert "duplicate frame id 1" in msg and "01.jpg" in msg
    m = tmp_path / "m"
    frames_manifest(m)
    (m / "img" / "shot_01.png").write_bytes((m / "img" / "shot_1.png").read_bytes())
    msg = error_of(lambda: open_capture(m))
    assert "duplicate frame id 1" in msg and "shot_01.png" in msg


def test_missing_path_and_unrecognised_layout(tmp_path):
    msg = error_of(lambda: open_capture(tmp_path / "nope"))
    assert str(tmp_path / "nope") in msg and "not found" in msg
    (tmp_path / "junk").mkdir()
    (tmp_path / "junk" / "readme.txt").write_text("hello")
    msg = error_of(lambda: detect_format(tmp_path / "junk"))
    assert "unrecognised capture layout" in msg and "open_capture(format=...)" in msg


def test_a_layout_that_several_formats_match_is_refused_naming_them(tmp_path):
    root = tmp_path / "both"
    write_replica(root, n=2)
    assert detect_format(root) == "replica"
    for name in ("rgb.txt", "depth.txt", "groundtruth.txt"):  # and TUM's three lists
        (root / name).write_text("# empty\n")
    msg = error_of(lambda: detect_format(root))
    assert msg.startswith(str(root)) and "several formats match (replica, tum)" in msg, msg
    msg = error_of(lambda: open_capture(root))
    assert "several formats match" in msg
    assert len(open_capture(root, format="replica")) == 2  # naming one opens it


def test_manifest_errors(tmp_path):
    frames_manifest(tmp_path, depht="x")
    assert "unknown manifest keys ['depht']" in error_of(lambda: open_capture(tmp_path))
    frames_manifest(tmp_path, rgb="nothing/*.png")
    assert "rgb: no files match" in error_of(lambda: open_capture(tmp_path))
    frames_manifest(tmp_path, pose_axes="blender")
    assert "pose_axes must be one of" in error_of(lambda: open_capture(tmp_path))
    (tmp_path / "clipfields.json").write_text("{not json")
    assert "manifest cannot be parsed" in error_of(lambda: open_capture(tmp_path))


def test_unknown_format_option(tmp_path):
    root = tmp_path / "scene"
    write_scannet(root, n=1, labels=False)
    msg = error_of(lambda: open_capture(root, format_options={"resolutoin": "depth"}))
    assert "unknown scannet format option" in msg and "resolution" in msg


# --- image headers: sizes refused before any pixel is decoded -----------------------------------


def _claim_png(path, width: int, height: int) -> None:
    """Make the PNG at ``path`` claim ``width`` x ``height`` pixels in its header (its CRC
    fixed, so the header reads as valid; the pixel data stays the small image's)."""
    import struct
    import zlib

    data = bytearray(path.read_bytes())
    at = data.index(b"IHDR")
    data[at + 4 : at + 12] = struct.pack(">II", width, height)
    data[at + 17 : at + 21] = struct.pack(">I", zlib.crc32(bytes(data[at : at + 17])))
    path.write_bytes(bytes(data))


def _claim_jpeg(path, width: int, height: int) -> None:
    import struct

    data = bytearray(path.read_bytes())
    at = data.index(b"\xff\xc0")  # SOF0: length (2), precision (1), height (2), width (2)
    data[at + 5 : at + 9] = struct.pack(">HH", height, width)
    path.write_bytes(bytes(data))


def test_a_depth_png_claiming_60000x60000_is_refused_from_its_header(tmp_path):
    root = tmp_path / "room"
    write_replica(root, n=2)
    p = root / "results" / "depth000001.png"
    _claim_png(p, 60000, 60000)
    msg = error_of(lambda: open_capture(root).read(1))
    assert str(p) in msg and "frame 1" in msg and "60000x60000" in msg and "pixels" in msg
    assert [f.index for f in open_capture(root, skip_bad_frames=True)] == [0]


def test_huge_colour_images_are_refused_before_decoding(tmp_path, monkeypatch):
    """A 20000 x 20000 colour PNG (a 1 MB file can claim it; 1.2 GB decoded) or JPEG is
    refused from its header: the decoder is never called for it."""
    import cv2

    import clipfields.io.base as base

    frames_manifest(tmp_path)
    png = sorted((tmp_path / "img").glob("*.png"))[1]
    _claim_png(png, 20000, 20000)
    decoded = []
    real = cv2.imdecode
    monkeypatch.setattr(base.cv2, "imdecode", lambda d, f: decoded.append(len(d)) or real(d, f))
    msg = error_of(lambda: open_capture(tmp_path).read(1))
    assert str(png) in msg and "frame 1" in msg and "20000x20000" in msg
    assert decoded == [] or all(n != png.stat().st_size for n in decoded)
    # Pillow's own bomb limit (179 MP) is past ours; either way one error, no warning
    _claim_png(png, 30000, 30000)
    msg = error_of(lambda: open_capture(tmp_path).read(1))
    assert str(png) in msg and "pixels" in msg
    root = tmp_path / "room"
    write_replica(root, n=2)
    jpg = root / "results" / "frame000000.jpg"
    _claim_jpeg(jpg, 20000, 20000)
    msg = error_of(lambda: open_capture(root).read(0))
    assert str(jpg) in msg and "frame 0" in msg and "20000x20000" in msg


def test_an_image_of_another_size_than_the_caller_expects_is_refused(tmp_path):
    from iosynth import write_png as wp

    from clipfields.io.base import MAX_IMAGE_PIXELS, read_image, read_png16

    p = tmp_path / "d.png"
    wp(p, np.ones((48, 64), np.uint16))
    assert read_png16(p, 3, size=(64, 48)).shape == (48, 64)
    msg = error_of(lambda: read_png16(p, 3, size=(640, 480)))
    assert str(p) in msg and "frame 3" in msg and "64x48" in msg and "640x480" in msg
    c = tmp_path / "c.png"
    wp(c, np.zeros((48, 64, 3), np.uint8))
    msg = error_of(lambda: read_image(c, 2, size=(32, 24)))
    assert str(c) in msg and "frame 2" in msg and "64x48" in msg
    assert MAX_IMAGE_PIXELS >= 4096 * 3072  # a 12 MP camera's frames pass
