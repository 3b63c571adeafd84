import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from clipfields import geometry as g

K = np.array([[500.0, 0, 320], [0, 510.0, 240], [0, 0, 1]])


def _pose(seed):
    rng = np.random.default_rng(seed)
    T = np.eye(4)
    T[:3, :3] = Rotation.random(random_state=seed).as_matrix()
    T[:3, 3] = rng.normal(size=3)
    return T


@settings(max_examples=30, deadline=None)
@given(st.integers(0, 10_000))
def test_unproject_project_roundtrip(seed):
    rng = np.random.default_rng(seed)
    depth = rng.uniform(0.3, 5.0, size=(48, 64)).astype(np.float32)
    depth[rng.random(depth.shape) < 0.2] = 0
    K2 = g.scale_intrinsics(K, 0.1, 0.2)
    pose = _pose(seed)
    pts, idx = g.unproject(depth, K2, pose)
    assert len(pts) == (depth > 0).sum()
    uv, z = g.project(pts, K2, pose)
    np.testing.assert_allclose(uv[:, 0], idx % 64, atol=2e-3)
    np.testing.assert_allclose(uv[:, 1], idx // 64, atol=2e-3)
    np.testing.assert_allclose(z, depth.ravel()[idx], rtol=1e-4)


def test_invert_pose_and_axes():
    T = _pose(3)
    np.testing.assert_allclose(g.invert_pose(T) @ T, np.eye(4), atol=1e-12)
    gl = g.opencv_to_opengl(T)
    np.testing.assert_allclose(g.opengl_to_opencv(gl), T)
    # An OpenGL camera looks down its -z axis: the OpenCV forward axis is the GL camera's -z.
    np.testing.assert_allclose(T[:3, 2], -gl[:3, 2])
    np.testing.assert_allclose(T[:3, 1], -gl[:3, 1])


def test_quaternion_pose():
    T = g.pose_from_quaternion([0, 0, np.sin(np.pi / 4), np.cos(np.pi / 4)], [1, 2, 3])
    np.testing.assert_allclose(T[:3, :3] @ [1, 0, 0], [0, 1, 0], atol=1e-12)
    np.testing.assert_allclose(T[:3, 3], [1, 2, 3])


@pytest.mark.parametrize(
    "mutate, words",
    [
        (lambda T: T.__setitem__((0, 0), np.nan), "NaN"),
        (lambda T: T.__setitem__((slice(0, 3), slice(0, 3)), T[:3, :3] * 1.5), "not orthonormal"),
        (lambda T: T.__setitem__((slice(0, 3), 0), -T[:3, 0]), "determinant"),
        (lambda T: T.__setitem__((3, 0), 1.0), "last row"),
    ],
)
def test_rigid_problem(mutate, words):
    T = _pose(1)
    assert g.rigid_problem(T) is None
    mutate(T)
    assert words in g.rigid_problem(T)


def test_intrinsics_problem():
    assert g.intrinsics_problem(K, 640, 480) is None
    assert "outside" in g.intrinsics_problem(K, 320, 240)
    bad = K.copy()
    bad[0, 0] = -1
    assert "positive" in g.intrinsics_problem(bad)


def test_scale_intrinsics_pixel_centres():
    # Halving an image: pixel centre 0.5 of the new image is the old pixel boundary 1.5.
    K2 = g.scale_intrinsics(K, 0.5, 0.5)
    assert K2[0, 0] == 250 and K2[0, 2] == pytest.approx((320 + 0.5) * 0.5 - 0.5)


def test_bounds():
    lo, hi = g.bounds(np.array([[0, 1, 2], [3, -1, 5]], np.float32), padding=0.5)
    np.testing.assert_allclose(lo, [-0.5, -1.5, 1.5])
    np.testing.assert_allclose(hi, [3.5, 1.5, 5.5])
    with pytest.raises(ValueError):
        g.bounds(np.zeros((0, 3)))


def test_observe_points_seen_carved_occluded_and_out_of_view():
    """A camera at the origin looking down +z at points 2 m away: a frame that sees a wall at
    2 m sees them; one that sees 3 m carves them; a nearer occluder (1.5 m), no depth, or
    being out of view leaves them alone; a pixel that sees past the edge of a nearer surface
    does not carve (its neighbours do not agree)."""
    K = np.array([[50.0, 0, 31.5], [0, 50.0, 23.5], [0, 0, 1]])
    pose = np.eye(4)
    pts = np.array([[0.0, 0.0, 2.0], [0.4, 0.2, 2.0], [10.0, 0.0, 2.0], [0, 0, -2.0]])
    wall = lambda z: np.full((48, 64), z, np.float32)  # noqa: E731
    seen, carved = g.observe_points(pts, wall(2.01), K, pose)
    assert seen.tolist() == [True, True, False, False] and not carved.any()
    seen, carved = g.observe_points(pts, wall(3.0), K, pose)
    assert carved.tolist() == [True, True, False, False] and not seen.any()
    for d in (wall(1.5), wall(0.0)):
        seen, carved = g.observe_points(pts, d, K, pose)
        assert not seen.any() and not carved.any()
    edge = wall(3.0)
    u, v = g.project(pts[:1], K)[0][0]
    edge[int(round(v)), int(round(u)) + 1] = 2.0  # the nearer surface starts next to it
    seen, carved = g.observe_points(pts[:1], edge, K, pose)
    assert not carved[0] and not seen[0]
    # the tolerance grows with distance: 2 cm at 2 m plus 3 cm
    seen, carved = g.observe_points(pts[:1], wall(2.06), K, pose)
    assert seen[0] and not carved[0]
    seen, carved = g.observe_points(pts[:1], wall(2.08), K, pose)
    assert carved[0] and not seen[0]


def test_observe_points_projects_as_project_does():
    """The fused projection of ``observe_points`` decides as :func:`project` would: seen and
    carved recomputed from ``project``'s pixels and depths agree (a fixed random scene seen
    from a random pose; float32 rounding may flip a point lying on a threshold, none here)."""
    import cv2

    from clipfields.geometry import observe_points, project

    rng = np.random.default_rng(5)
    pts = rng.uniform([-2, -2, 0.5], [2, 2, 4], (20000, 3)).astype(np.float32)
    a = rng.uniform(-0.3, 0.3, 3)
    R = cv2.Rodrigues(a)[0]
    pose = np.eye(4)
    pose[:3, :3], pose[:3, 3] = R, rng.uniform(-0.2, 0.2, 3)
    K = np.array([[120.0, 0, 80], [0, 118.0, 60], [0, 0, 1]])
    depth = rng.uniform(0.5, 5.0, (120, 160)).astype(np.float32)
    depth[rng.random(depth.shape) < 0.1] = 0
    seen, carved = observe_points(pts, depth, K, pose)
    uv, z = project(pts, K, pose)
    u, v = np.rint(uv[:, 0]), np.rint(uv[:, 1])
    inside = (z > 1e-6) & (u >= 0) & (u < 160) & (v >= 0) & (v < 120)
    iu, iv = np.where(inside, u, 0).astype(int), np.where(inside, v, 0).astype(int)
    here = depth[iv, iu]
    nearest = cv2.erode(depth, np.ones((3, 3), np.uint8), borderType=cv2.BORDER_REPLICATE)[iv, iu]
    tol = 0.03 + 0.02 * np.maximum(z, 0)
    assert inside.sum() > 5000 and seen.any() and carved.any()
    assert np.array_equal(seen, inside & (here > 0) & (np.abs(here - z) <= tol))
    assert np.array_equal(carved, inside & (nearest > 0) & (nearest > z + tol))


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_observe_frames_answers_as_every_frame_on_every_point(seed):
    """:func:`observe_frames` (blocks culled, seen points skipped) gives what testing every
    point in every frame with :func:`observe_points` gives: seen by some frame; carved by
    some frame and seen by none. The scene: random points plus each frame's own surface
    (seen by it), frames looking every way from near the origin at walls of random depth
    (some nearer than the points: carving; some with holes), blocks of several sizes."""
    from clipfields.geometry import observe_frames, observe_points, unproject

    rng = np.random.default_rng(seed)
    K = np.array([[50.0, 0, 31.5], [0, 52.0, 23.5], [0, 0, 1]])
    frames, cloud = [], [rng.uniform(-4, 4, (20000, 3))]
    for i in range(12):
        pose = _pose(seed * 100 + i)
        pose[:3, 3] *= 0.3
        depth = rng.uniform(0.5, 4.0) + rng.uniform(-0.2, 0.2, (48, 64))
        depth[rng.random(depth.shape) < 0.05] = 0
        frames.append((depth.astype(np.float32), K, pose))
        if i % 2 == 0:  # surfaces a frame saw: seen by it, carved by farther views
            pts, _ = unproject(depth.astype(np.float32) * 0.9, K, pose)
            cloud.append(pts[::7])
    pts = np.concatenate(cloud).astype(np.float32)
    seen_any = np.zeros(len(pts), bool)
    through = np.zeros(len(pts), bool)
    for depth, K_, pose in frames:
        s, c = observe_points(pts, depth, K_, pose)
        seen_any |= s
        through |= c
    carved_ref = through & ~seen_any
    assert seen_any.sum() > 100 and carved_ref.sum() > 100  # the scene tests both
    for cell in (0.3, 1.0, 5.0):
        seen, carved = observe_frames(pts, iter(frames), cell=cell)
        np.testing.assert_array_equal(seen, seen_any)
        np.testing.assert_array_equal(carved, carved_ref)
    seen, carved = observe_frames(np.zeros((0, 3)), iter(frames))
    assert seen.shape == carved.shape == (0,)


def test_blocks_in_view_keeps_what_a_camera_may_see_and_drops_the_rest():
    """A camera at the origin looking down +z (64x48): a box ahead in the image is kept; boxes
    behind, beside the image, or beyond ``far`` are dropped; one reaching from behind the
    camera to before it is kept (its projection is unbounded)."""
    from clipfields.geometry import blocks_in_view

    K = np.array([[50.0, 0, 31.5], [0, 50.0, 23.5], [0, 0, 1]])
    boxes = {
        "ahead": ([-0.1, -0.1, 2.0], [0.1, 0.1, 2.2]),
        "behind": ([-0.1, -0.1, -2.2], [0.1, 0.1, -2.0]),
        "beside": ([5.0, -0.1, 2.0], [5.2, 0.1, 2.2]),
        "far": ([-0.1, -0.1, 9.0], [0.1, 0.1, 9.2]),
        "around the camera": ([-0.5, -0.5, -0.5], [0.5, 0.5, 0.5]),
    }
    lo = np.array([b[0] for b in boxes.values()])
    hi = np.array([b[1] for b in boxes.values()])
    got = dict(zip(boxes, blocks_in_view(lo, hi, K, np.eye(4), (48, 64), far=5.0), strict=True))
    assert got == {"ahead": True, "behind": False, "beside": False, "far": False,
                   "around the camera": True}  # fmt: skip
