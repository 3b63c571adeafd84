"""Heatmap colours, PLY export, z-buffered splat rendering and the bird's-eye camera."""

from __future__ import annotations

import numpy as np
import pytest
from PIL import Image

from clipfields.errors import ClipFieldsError
from clipfields.fusion import read_ply
from clipfields.geometry import project
from clipfields.render import (
    birds_eye_camera,
    heat_colors,
    heatmap_ply,
    render_points,
    save_png,
    segmentation_image,
)

K = np.array([[100.0, 0, 49.5], [0, 100.0, 39.5], [0, 0, 1]])


def test_splats_land_where_points_project():
    pts = np.array([[0, 0, 2.0], [0.5, 0.2, 2.0], [-0.4, -0.3, 3.0]], np.float32)
    cols = np.array([[255, 0, 0], [0, 255, 0], [0, 0, 255]], np.uint8)
    img, depth = render_points(pts, cols, np.eye(4), K, 100, 80, radius_px=0)
    uv, _ = project(pts, K)
    for (u, v), c, z in zip(np.rint(uv).astype(int), cols, pts[:, 2], strict=True):
        assert (img[v, u] == c).all() and depth[v, u] == pytest.approx(z)
    assert (img[0, 0] == 255).all() and np.isinf(depth[0, 0])  # background
    assert np.isfinite(depth).sum() == 3


def test_z_buffer_keeps_the_nearest_whatever_the_order():
    far = [0, 0, 4.0]
    near = [0, 0, 2.0]
    cols = np.array([[255, 0, 0], [0, 0, 255]], np.uint8)
    for order in ([far, near], [near, far]):
        c = cols if order[0] is far else cols[::-1]
        img, depth = render_points(np.array(order, np.float32), c, np.eye(4), K, 100, 80,
                                   radius_px=2)  # fmt: skip
        # The centre (both splats) shows the near (blue) point.
        assert (img[40, 50] == [0, 0, 255]).all() and depth[40, 50] == pytest.approx(2.0)


def test_splat_size_follows_depth():
    cols = np.array([[0, 0, 0]], np.uint8)
    a, _ = render_points(np.array([[0, 0, 1.0]], np.float32), cols, np.eye(4), K, 100, 80,
                         point_size=0.05)  # fmt: skip
    b, _ = render_points(np.array([[0, 0, 4.0]], np.float32), cols, np.eye(4), K, 100, 80,
                         point_size=0.05)  # fmt: skip
    assert (a[..., 0] == 0).sum() > (b[..., 0] == 0).sum() >= 1


def test_points_behind_the_camera_are_dropped():
    img, depth = render_points(np.array([[0, 0, -2.0]], np.float32), np.zeros((1, 3), np.uint8),
                               np.eye(4), K, 100, 80)  # fmt: skip
    assert np.isinf(depth).all()


def test_birds_eye_camera_frames_the_cloud_from_above():
    rng = np.random.default_rng(0)
    xyz = rng.uniform([0, 0, 0], [4, 2, 1], (2000, 3))
    pose, Kb = birds_eye_camera(xyz, [0, 0, 1], 200, 150)
    assert np.allclose(pose[:3, 2], [0, 0, -1])  # looks down
    uv, z = project(xyz, Kb, pose)
    assert (z > 0).all()
    assert (uv[:, 0] >= 0).all() and (uv[:, 0] < 200).all()
    assert (uv[:, 1] >= 0).all() and (uv[:, 1] < 150).all()
    assert np.ptp(uv[:, 0]) > 0.8 * 200 * 0.9  # fills the width (the long axis)


def test_heat_colors_and_ply(tmp_path):
    s = np.linspace(0, 1, 101).astype(np.float32)
    c = heat_colors(s)
    assert c.shape == (101, 3) and c.dtype == np.uint8
    assert not (c[-1] == c[50]).all()
    grey = np.full((101, 3), 100, np.uint8)
    cb = heat_colors(s, grey)
    assert (cb[:50] == cb[0]).all()  # below the median: the dimmed scene colour
    xyz = np.random.default_rng(1).normal(size=(101, 3)).astype(np.float32)
    heatmap_ply(tmp_path / "h.ply", xyz, s)
    ply = read_ply(tmp_path / "h.ply")
    assert np.allclose(ply["score"], s) and (ply["red"] == c[:, 0]).all()
    with pytest.raises(ClipFieldsError, match="scores"):
        heatmap_ply(tmp_path / "bad.ply", xyz, s[:10])
    with pytest.raises(ClipFieldsError, match="finite"):
        heat_colors(np.full(3, np.nan))


def test_segmentation_image_and_png(tmp_path):
    labels = np.array([[0, 1], [-1, 2]], np.int32).repeat(40, 0).repeat(40, 1)
    img = segmentation_image(labels, ["a", "b", "c"])
    assert img.shape[0] == 80 and img.shape[1] > 80  # legend to the right
    assert (img[50, 10] == 0).all()  # no depth: black
    assert len({tuple(img[10, 10]), tuple(img[10, 50]), tuple(img[50, 50])}) == 3
    save_png(tmp_path / "s.png", img)
    assert np.array_equal(np.asarray(Image.open(tmp_path / "s.png")), img)
