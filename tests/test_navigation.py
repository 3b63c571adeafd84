"""look_at geometry: up and floor estimation, occupancy, line of sight and the standing pose, on
synthetic rooms with known answers and on the real 7-Scenes kitchen (not gravity-aligned)."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from clipfields.errors import ClipFieldsError
from clipfields.navigation import (
    build_occupancy,
    estimate_floor,
    estimate_up,
    plan_look_at,
)


def room(wall=True, spacing=0.03):
    """Floor 4x3 m at z=0 (up +z), a table (top 0.75 m, x 0.9-1.3, y 1.3-1.7) with sides, a
    full-height wall at x=2 (optional) and a back wall at y=3."""
    g = np.arange(0.0, 4.0, spacing)
    h = np.arange(0.0, 3.0, spacing)
    fx, fy = np.meshgrid(g, h)
    parts = [np.stack([fx.ravel(), fy.ravel(), np.zeros(fx.size)], 1)]
    tx, ty = np.meshgrid(np.arange(0.9, 1.3, 0.02), np.arange(1.3, 1.7, 0.02))
    parts.append(np.stack([tx.ravel(), ty.ravel(), np.full(tx.size, 0.75)], 1))
    for z in np.arange(0.06, 0.75, 0.04):
        t = np.linspace(0, 1, 20)
        for x0, x1, y0, y1 in [(0.9, 1.3, 1.3, 1.3), (0.9, 1.3, 1.7, 1.7),
                               (0.9, 0.9, 1.3, 1.7), (1.3, 1.3, 1.3, 1.7)]:  # fmt: skip
            parts.append(np.stack([x0 + t * (x1 - x0), y0 + t * (y1 - y0), np.full(20, z)], 1))
    bx, bz = np.meshgrid(g, np.arange(0.0, 2.5, spacing))
    parts.append(np.stack([bx.ravel(), np.full(bx.size, 3.0), bz.ravel()], 1))
    if wall:
        wy, wz = np.meshgrid(h, np.arange(0.0, 2.5, spacing))
        parts.append(np.stack([np.full(wy.size, 2.0), wy.ravel(), wz.ravel()], 1))
    return np.concatenate(parts)


TARGET = np.array([1.1, 1.5, 0.75])  # centre of the table top


def segment_distance(points, a, b):
    """Exact distance from each point ``[N,3]`` to the segment a-b."""
    ab = b - a
    t = np.clip(((points - a) @ ab) / (ab @ ab), 0.0, 1.0)
    return np.linalg.norm(points - (a + t[:, None] * ab), axis=1)


def occluded(points, camera, target, clearance=0.1, radius=0.02):
    """Independent check: some point lies within ``radius`` of the camera->target segment,
    ignoring points within ``clearance`` of the target."""
    keep = np.linalg.norm(points - target, axis=1) > clearance
    return bool((segment_distance(points[keep], camera, target) < radius).any())


def test_synthetic_room_goal_is_on_the_visible_side():
    xyz = room()
    goal = plan_look_at(xyz, TARGET, up=[0, 0, 1])
    json.dumps(goal)  # plain data
    pos, cam = np.array(goal["position"]), np.array(goal["camera_position"])
    assert abs(pos[2]) < 0.02 and abs(cam[2] - 1.3) < 0.02
    d = np.linalg.norm(pos[:2] - TARGET[:2])
    assert 0.5 <= d <= 1.5 and goal["distance"] == pytest.approx(d, abs=1e-6)
    assert pos[0] < 2.0 - 0.2  # not behind the wall, clear of it by the robot radius
    # Not inside the table's footprint (grown by the radius) either.
    assert not (0.7 < pos[0] < 1.5 and 1.1 < pos[1] < 1.9)
    assert not occluded(xyz, cam, TARGET)
    # Heading and pitch point the camera at the target.
    to = TARGET - cam
    assert goal["yaw"] == pytest.approx(math.atan2(to[1], to[0]), abs=1e-6)  # e1=x, e2=y here
    assert goal["pitch"] == pytest.approx(math.atan2(to[2], np.linalg.norm(to[:2])), abs=1e-6)
    pose = np.array(goal["camera_pose"])
    assert np.allclose(pose[:3, 2], to / np.linalg.norm(to))  # optical axis at the target
    assert abs(pose[:3, 0] @ [0, 0, 1]) < 1e-9  # no roll


def corridor(wall: bool):
    """A 4 x 1 m corridor (floor z=0, x 0-4, y 1-2) closed by walls at x=0 and x=4, a small
    table (top 0.75 m) at x 1.5-1.7, and optionally a full-height wall across it at x=2."""
    s = 0.03
    fx, fy = np.meshgrid(np.arange(0.0, 4.0, s), np.arange(1.0, 2.0, s))
    parts = [np.stack([fx.ravel(), fy.ravel(), np.zeros(fx.size)], 1)]
    wy, wz = np.meshgrid(np.arange(1.0, 2.0, s), np.arange(0.0, 2.5, s))
    for x in [0.0, 4.0] + ([2.0] if wall else []):
        parts.append(np.stack([np.full(wy.size, x), wy.ravel(), wz.ravel()], 1))
    tx, ty, tz = np.meshgrid(np.arange(1.5, 1.71, 0.02), np.arange(1.4, 1.61, 0.02),
                             np.arange(0.07, 0.76, 0.04))  # fmt: skip
    box = np.stack([tx.ravel(), ty.ravel(), tz.ravel()], 1)
    parts.append(box[np.isclose(box[:, 2], box[:, 2].max()) | (box[:, 0] < 1.51)
                     | (box[:, 0] > 1.69) | (box[:, 1] < 1.41) | (box[:, 1] > 1.59)])  # fmt: skip
    return np.concatenate(parts)


def test_wall_between_target_and_the_preferred_spot():
    """Without the wall the roomier right side wins (more clearance); with a wall between, the
    planner must pick the visible left side: line of sight decides."""
    target = np.array([1.6, 1.5, 0.75])
    open_goal = plan_look_at(corridor(False), target, up=[0, 0, 1])
    assert open_goal["position"][0] > 2.0
    xyz = corridor(True)
    behind = np.array(open_goal["camera_position"])
    assert occluded(xyz, behind, target)  # the checker sees the wall (the test can fail)
    goal = plan_look_at(xyz, target, up=[0, 0, 1])
    pos, cam = np.array(goal["position"]), np.array(goal["camera_position"])
    assert pos[0] < 1.5 - 0.2 and 0.5 <= goal["distance"] <= 1.5
    assert not occluded(xyz, cam, target)
    # Floor this side of the wall never seen: only spots behind it remain, none sees the target.
    unseen = (xyz[:, 2] < 0.01) & (xyz[:, 0] < 2.0)
    with pytest.raises(ClipFieldsError, match="line of sight"):
        plan_look_at(xyz[~unseen], target, up=[0, 0, 1])


def test_estimated_up_and_floor_on_a_rotated_room():
    rot = Rotation.from_euler("xyz", [35, -20, 70], degrees=True)
    xyz = rot.apply(room()) + [0.3, -1.0, 2.0]
    up_true = rot.apply([0, 0, 1])
    up = estimate_up(xyz)
    assert math.degrees(math.acos(np.clip(up @ up_true, -1, 1))) < 2.0
    fl = estimate_floor(xyz)
    assert fl.visible and abs(fl.height - (np.array([0.3, -1.0, 2.0]) @ fl.up)) < 0.01
    target = rot.apply(TARGET) + [0.3, -1.0, 2.0]
    goal = plan_look_at(xyz, target)
    pos = rot.inv().apply(np.array(goal["position"]) - [0.3, -1.0, 2.0])
    assert abs(pos[2]) < 0.03 and pos[0] < 1.8
    assert 0.5 <= np.linalg.norm(pos[:2] - TARGET[:2]) <= 1.5


def test_occupancy_marks_obstacles_and_floor():
    fl = estimate_floor(room(), up=[0, 0, 1])
    occ = build_occupancy(room(), fl, robot_radius=0.2)
    free = lambda x, y: bool(occ.is_free(np.array([[x, y]]))[0])  # noqa: E731
    assert free(0.5, 0.5) and free(3.0, 1.0)
    assert not free(1.1, 1.5)  # under the table
    assert not free(2.0, 1.0) and not free(2.15, 1.0)  # the wall and its margin
    assert not free(5.0, 5.0)  # never observed


def test_bad_targets_and_unreachable_ones():
    xyz = room()
    with pytest.raises(ClipFieldsError, match="3D point"):
        plan_look_at(xyz, [1.0, 2.0], up=[0, 0, 1])
    with pytest.raises(ClipFieldsError, match="free floor"):
        plan_look_at(xyz, [20.0, 20.0, 0.5], up=[0, 0, 1])
    with pytest.raises(ClipFieldsError, match="up"):
        plan_look_at(xyz, TARGET, up=[0, 0, 0])


# ------------------------------------------------------------------------------- kitchen


@pytest.fixture(scope="module")
def kitchen(kitchen_path):
    """Every 20th frame at half resolution fused into a 2.5 cm voxel grid, plus a raw point
    sample (every 8th pixel) for the independent checks."""
    from clipfields.fusion import VoxelGrid
    from clipfields.geometry import scale_intrinsics, unproject
    from clipfields.io import open_capture

    cap = open_capture(kitchen_path, stride=20)
    vg = VoxelGrid(0.025)
    raw = []
    frames = {}
    for f in cap:
        K2 = scale_intrinsics(f.K, 0.5, 0.5)
        pts, _ = unproject(f.depth[::2, ::2], K2, f.pose)
        vg.add(pts)
        raw.append(pts[::16])
        if f.index == 500:
            frames[500] = f
    xyz, _ = vg.points()
    g = np.loadtxt(kitchen_path / "gravity-direction.txt")
    return xyz, np.concatenate(raw), frames[500], g / np.linalg.norm(g)


def test_kitchen_up_matches_the_published_gravity(kitchen):
    xyz, _, _, g = kitchen
    fl = estimate_floor(xyz)
    angle = math.degrees(math.acos(np.clip(fl.up @ -g, -1, 1)))
    print(f"kitchen: up {np.round(fl.up, 4).tolist()}, {angle:.2f} deg from -gravity")
    assert angle < 3.0 and fl.visible


def test_kitchen_look_at_goal_is_free_in_band_and_sees_the_target(kitchen):
    xyz, raw, f500, g = kitchen
    # The target: what the centre pixel of frame 500 sees (a kitchen counter).
    z = f500.depth[240, 320]
    assert z > 0
    target = f500.pose[:3, :3] @ (np.linalg.inv(f500.K) @ [320, 240, 1.0] * z) + f500.pose[:3, 3]
    goal = plan_look_at(xyz, target)
    print("kitchen goal:", {k: goal[k] for k in ("position", "distance", "yaw_deg", "pitch_deg")})
    pos, cam = np.array(goal["position"]), np.array(goal["camera_position"])
    # Independent frame: the published gravity, floor from the raw points' height histogram.
    up = -g
    h = raw @ up
    hist, edges = np.histogram(h, bins=np.arange(h.min(), h.min() + 0.5, 0.02))
    floor_h = edges[np.argmax(hist)] + 0.01
    horiz = lambda p: p - (p @ up)[..., None] * up  # noqa: E731
    d = np.linalg.norm(horiz(pos) - horiz(target))
    assert 0.48 <= d <= 1.52  # the band, up to the 1-2 degree difference between up vectors
    assert abs(pos @ up - floor_h) < 0.06  # on the floor
    # Free: floor seen around the spot, nothing between 10 cm and the robot height nearby.
    rh = h - floor_h
    dh = np.linalg.norm(horiz(raw) - horiz(pos), axis=1)
    assert ((dh < 0.15) & (np.abs(rh) < 0.05)).sum() >= 3
    assert not ((dh < 0.15) & (rh > 0.1) & (rh < 1.3)).any()
    # The camera sees the target: no raw point within 2 cm of the sight line.
    assert not occluded(raw, cam, target)
    assert 1.2 < cam @ up - floor_h < 1.4
