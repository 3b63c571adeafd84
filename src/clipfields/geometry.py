"""Pure geometry functions: camera models, pose conventions, free-space tests, bounds.

Conventions used throughout clipfields:
- poses are ``[4,4] float64`` camera-to-world transforms, metres;
- camera axes are OpenCV's: x right, y down, z forward (OpenGL/ARKit cameras look down -z with
  y up; :func:`opengl_to_opencv` converts);
- intrinsics ``K`` are ``[3,3]`` pinhole matrices in pixels, pixel centres at integer
  coordinates (the pixel in row v, column u is at ``(u, v)``).
"""

from __future__ import annotations

import numpy as np

# Flips the camera's y and z axes: OpenGL (x right, y up, z back) <-> OpenCV (x right, y down,
# z forward). Its own inverse.
_GL_CV = np.diag([1.0, -1.0, -1.0, 1.0])


def invert_pose(T: np.ndarray) -> np.ndarray:
    """Inverse of a rigid transform ``[4,4]`` (world-to-camera <-> camera-to-world)."""
    T = np.asarray(T, dtype=np.float64)
    R, t = T[:3, :3], T[:3, 3]
    out = np.eye(4)
    out[:3, :3] = R.T
    out[:3, 3] = -R.T @ t
    return out


def opengl_to_opencv(pose: np.ndarray) -> np.ndarray:
    """Camera-to-world pose of an OpenGL-axes camera -> the same camera in OpenCV axes."""
    return np.asarray(pose, dtype=np.float64) @ _GL_CV


def opencv_to_opengl(pose: np.ndarray) -> np.ndarray:
    """Camera-to-world pose of an OpenCV-axes camera -> the same camera in OpenGL axes."""
    return np.asarray(pose, dtype=np.float64) @ _GL_CV


def pose_from_quaternion(q_xyzw, t) -> np.ndarray:
    """``[4,4]`` pose from a unit quaternion ``(qx, qy, qz, qw)`` and a translation ``[3]``."""
    from scipy.spatial.transform import Rotation  # lazy: ~90 ms of imports, poses only

    T = np.eye(4)
    T[:3, :3] = Rotation.from_quat(np.asarray(q_xyzw, dtype=np.float64)).as_matrix()
    T[:3, 3] = np.asarray(t, dtype=np.float64)
    return T


def rigid_problem(T: np.ndarray, tol: float = 1e-3) -> str | None:
    """Why ``T`` is not a valid rigid ``[4,4]`` transform, or None if it is.

    Checks: shape, finite entries, last row ``[0,0,0,1]``, ``R^T R = I`` and ``det R = +1``
    within ``tol``.
    """
    T = np.asarray(T)
    if T.shape != (4, 4):
        return f"pose has shape {T.shape}, expected (4, 4)"
    if not np.all(np.isfinite(T)):
        return "pose has NaN or infinite entries"
    if np.abs(T[3] - np.array([0.0, 0.0, 0.0, 1.0])).max() > tol:
        return f"pose last row is {T[3].tolist()}, expected [0, 0, 0, 1]"
    R = T[:3, :3].astype(np.float64)
    err = float(np.abs(R.T @ R - np.eye(3)).max())
    if err > tol:
        return f"pose is not rigid: rotation is not orthonormal (max |R^T R - I| = {err:.3g})"
    det = float(np.linalg.det(R))
    if abs(det - 1.0) > tol:
        return f"pose is not rigid: rotation determinant is {det:.4g}, expected +1"
    return None


def intrinsics_problem(K: np.ndarray, width: int | None = None, height: int | None = None):
    """Why ``K`` is not a plausible pinhole matrix for a ``width x height`` image, or None."""
    K = np.asarray(K)
    if K.shape != (3, 3):
        return f"intrinsics have shape {K.shape}, expected (3, 3)"
    if not np.all(np.isfinite(K)):
        return "intrinsics have NaN or infinite entries"
    if K[0, 0] <= 0 or K[1, 1] <= 0:
        return f"focal lengths must be positive (fx={K[0, 0]:g}, fy={K[1, 1]:g})"
    if np.abs(K[2] - np.array([0.0, 0.0, 1.0])).max() > 1e-6 or K[1, 0] != 0:
        return f"intrinsics are not a pinhole matrix: {K.tolist()}"
    if width is not None and height is not None:
        if not (0 < K[0, 2] < width and 0 < K[1, 2] < height):
            return (
                f"principal point ({K[0, 2]:g}, {K[1, 2]:g}) lies outside the "
                f"{width}x{height} image"
            )
    return None


def scale_intrinsics(K: np.ndarray, sx: float, sy: float) -> np.ndarray:
    """Intrinsics of an image resized by ``(sx, sy)`` (new size = old size * s).

    Uses the pixel-centre convention: ``c' = (c + 0.5) * s - 0.5``.
    """
    K2 = np.asarray(K, dtype=np.float64).copy()
    K2[0, 0] *= sx
    K2[1, 1] *= sy
    K2[0, 1] *= sx
    K2[0, 2] = (K2[0, 2] + 0.5) * sx - 0.5
    K2[1, 2] = (K2[1, 2] + 0.5) * sy - 0.5
    return K2


def unproject(
    depth: np.ndarray,
    K: np.ndarray,
    pose: np.ndarray | None = None,
    mask: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Back-project valid depth pixels to 3D.

    Args:
        depth: ``[H,W] float32`` metres, 0 = invalid.
        K: ``[3,3]`` intrinsics.
        pose: ``[4,4]`` camera-to-world; None returns camera-frame points.
        mask: optional ``[H,W] bool``; only pixels that are True (and have depth) are kept.

    Returns:
        ``(points, flat_idx)``: ``[N,3] float32`` metres (world frame if ``pose`` is given) and
        ``[N] int64`` indices of the kept pixels into ``depth.ravel()``.
    """
    depth = np.asarray(depth, dtype=np.float32)
    valid = depth > 0
    if mask is not None:
        valid &= mask
    flat_idx = np.flatnonzero(valid)
    h, w = depth.shape
    z = depth.ravel()[flat_idx]
    u = (flat_idx % w).astype(np.float32)
    v = (flat_idx // w).astype(np.float32)
    fx, fy, cx, cy, s = K[0, 0], K[1, 1], K[0, 2], K[1, 2], K[0, 1]
    y = (v - cy) / fy * z
    x = ((u - cx) - s * (v - cy) / fy) / fx * z
    pts = np.stack([x, y, z], axis=1).astype(np.float32)
    if pose is not None:
        pts = transform_points(pose, pts)
    return pts, flat_idx


def transform_points(T: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Apply a ``[4,4]`` transform to ``[N,3]`` points; returns float32 ``[N,3]``."""
    T = np.asarray(T, dtype=np.float32)
    return (points @ T[:3, :3].T + T[:3, 3]).astype(np.float32)


def project(
    points: np.ndarray, K: np.ndarray, pose: np.ndarray | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """Project ``[N,3]`` points into a camera.

    Args:
        points: ``[N,3]`` metres, world frame if ``pose`` is given, else camera frame.
        K: ``[3,3]`` intrinsics.
        pose: ``[4,4]`` camera-to-world pose of the camera.

    Returns:
        ``(uv, z)``: ``[N,2] float32`` pixel coordinates and ``[N] float32`` depths (metres,
        along the optical axis; <= 0 means behind the camera, where ``uv`` is meaningless).
    """
    pts = np.asarray(points, dtype=np.float32)
    if pose is not None:
        pts = transform_points(invert_pose(pose), pts)
    z = pts[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        zs = np.where(np.abs(z) > 1e-12, z, 1e-12)
        uvw = pts @ np.asarray(K, dtype=np.float32).T
        uv = uvw[:, :2] / zs[:, None]
    return uv.astype(np.float32), z.astype(np.float32)


def observe_points(
    points: np.ndarray,
    depth: np.ndarray,
    K: np.ndarray,
    pose: np.ndarray,
    *,
    tolerance: float = 0.03,
    relative: float = 0.02,
) -> tuple[np.ndarray, np.ndarray]:
    """What one posed depth frame says about known points: seen again, or seen through.

    A point in view whose pixel's depth agrees with its own (within ``tolerance + relative *
    z`` metres) is *seen*. A point whose ray the frame measured ending farther than that behind
    it at its pixel *and* its 8 neighbours (the free-space carving test; the neighbours keep the
    edge of a nearer surface, where one pixel may see past it, from carving) is *carved*: the
    space where it was is empty now. Points out of view, behind something nearer, or at pixels
    without depth are neither.

    Args:
        points: ``[N,3]`` metres, world frame.
        depth: ``[H,W]`` metres along the optical axis (0: no depth).
        K: ``[3,3]`` intrinsics of the depth image.
        pose: ``[4,4]`` camera-to-world pose.
        tolerance, relative: the depth agreement, ``tolerance + relative * z`` metres (the
            sensor's noise grows with distance).

    Returns:
        ``(seen, carved)``: ``[N] bool`` each, never both true.
    """
    import cv2  # lazy: the rest of this module needs numpy only

    # the projection of :func:`project`, fused: one [2,4] and one [4] world-to-pixel map (a
    # second of a 1,000-frame update went into the intermediate arrays per ten frames)
    T = invert_pose(pose)
    A = (np.asarray(K, np.float64)[:2] @ T[:3]).astype(np.float32)
    pts = np.asarray(points, dtype=np.float32)
    z = pts @ T[2, :3].astype(np.float32) + np.float32(T[2, 3])
    with np.errstate(divide="ignore", invalid="ignore"):
        uv = (pts @ A[:, :3].T + A[:, 3]) / np.where(np.abs(z) > 1e-12, z, 1e-12)[:, None]
    h, w = depth.shape
    d = np.asarray(depth, np.float32)
    with np.errstate(invalid="ignore"):
        u = np.rint(uv[:, 0])
        v = np.rint(uv[:, 1])
        inside = (z > 1e-6) & (u >= 0) & (u < w) & (v >= 0) & (v < h)
    iu = np.where(inside, u, 0).astype(np.int64)
    iv = np.where(inside, v, 0).astype(np.int64)
    here = d[iv, iu]
    nearest = cv2.erode(d, np.ones((3, 3), np.uint8), borderType=cv2.BORDER_REPLICATE)[iv, iu]
    tol = tolerance + relative * np.maximum(z, 0)
    seen = inside & (here > 0) & (np.abs(here - z) <= tol)
    carved = inside & (nearest > 0) & (nearest > z + tol)
    return seen, carved


def observe_frames(
    points: np.ndarray,
    frames,
    *,
    tolerance: float = 0.03,
    relative: float = 0.02,
    cell: float = 0.5,
) -> tuple[np.ndarray, np.ndarray]:
    """What a sequence of posed depth frames says about known points: seen again by a frame,
    or seen through by one and seen by none (:func:`observe_points` of every frame, combined).

    The same answer as testing every point in every frame, for a few of the points' cost:
    each frame tests only the points not yet seen (a seen point stays seen and is never
    carved) of the ``cell``-metre blocks its view can reach (:func:`blocks_in_view`: in front
    of the camera, inside the image, no farther than its deepest measurement allows).

    Args:
        points: ``[N,3]`` metres, world frame.
        frames: an iterable of ``(depth [H,W] metres, K [3,3], pose [4,4] camera-to-world)``.
        tolerance, relative: as :func:`observe_points`.
        cell: the blocks' edge, metres.

    Returns:
        ``(seen, carved)``: ``[N] bool`` each, never both true: seen by some frame; seen
        through by some frame and seen by none.
    """
    pts = np.asarray(points, dtype=np.float32)
    seen = np.zeros(len(pts), bool)
    carved = np.zeros(len(pts), bool)
    if not len(pts):
        for _ in frames:
            pass
        return seen, carved
    block = np.floor(pts / np.float32(cell)).astype(np.int64)
    block -= block.min(axis=0)
    key = np.ravel_multi_index(block.T, tuple(block.max(axis=0) + 1))
    order = np.argsort(key, kind="stable")
    P, key = pts[order], key[order]
    starts = np.r_[0, np.nonzero(key[1:] != key[:-1])[0] + 1, len(P)]
    block_of = np.repeat(np.arange(len(starts) - 1), np.diff(starts))
    lo = np.minimum.reduceat(P, starts[:-1], axis=0)
    hi = np.maximum.reduceat(P, starts[:-1], axis=0)
    unseen = np.diff(starts)  # points of each block no frame has seen yet
    s_sorted = np.zeros(len(P), bool)
    c_sorted = np.zeros(len(P), bool)
    for depth, K, pose in frames:
        d = np.asarray(depth, np.float32)
        dmax = float(d.max(initial=0.0))
        # beyond this no point can be seen (|depth - z| <= tol) nor carved (depth > z + tol)
        far = (dmax + tolerance) / (1.0 - relative) if relative < 1 else np.inf
        vis = np.nonzero((unseen > 0) & blocks_in_view(lo, hi, K, pose, d.shape, far))[0]
        if not len(vis):
            continue
        a, n = starts[vis], starts[vis + 1] - starts[vis]
        idx = np.repeat(a - np.cumsum(np.r_[0, n[:-1]]), n) + np.arange(n.sum())
        idx = idx[~s_sorted[idx]]
        sn, cv = observe_points(P[idx], d, K, pose, tolerance=tolerance, relative=relative)
        s_sorted[idx[sn]] = True
        c_sorted[idx[cv]] = True
        unseen -= np.bincount(block_of[idx[sn]], minlength=len(unseen))
    seen[order] = s_sorted
    carved[order] = c_sorted & ~s_sorted
    return seen, carved


def blocks_in_view(lo: np.ndarray, hi: np.ndarray, K: np.ndarray, pose: np.ndarray,
                   shape: tuple[int, int], far: float = np.inf) -> np.ndarray:  # fmt: skip
    """``[B] bool``: which axis-aligned boxes (``lo, hi [B,3]``, metres, world frame) a camera
    (``K [3,3]``, ``pose [4,4]`` camera-to-world, image ``shape (H, W)``) may see a point of
    within depth ``far`` (metres): conservative, a box it cannot see is False, one it may is
    True (one reaching from behind the camera to before it always is)."""
    lo, hi = np.asarray(lo, np.float64), np.asarray(hi, np.float64)
    corners = np.stack([np.where(np.array(m)[None, :] > 0, hi, lo)
                        for m in np.ndindex(2, 2, 2)], axis=1)  # [B,8,3]  # fmt: skip
    T = invert_pose(pose)
    c = corners @ T[:3, :3].T + T[:3, 3]
    z = c[..., 2]
    front = z > 1e-6
    with np.errstate(divide="ignore", invalid="ignore"):
        uvw = c @ np.asarray(K, np.float64).T
        u = uvw[..., 0] / z
        v = uvw[..., 1] / z
    h, w = shape
    # pixel centres at integers: [-0.5, w - 0.5) is inside; a pixel's margin more for rounding
    overlap = ((u.max(axis=1) >= -1.5) & (u.min(axis=1) < w + 0.5)
               & (v.max(axis=1) >= -1.5) & (v.min(axis=1) < h + 0.5))  # fmt: skip
    straddles = front.any(axis=1) & ~front.all(axis=1)  # its projection is unbounded
    return front.any(axis=1) & (z.min(axis=1) <= far * 1.001 + 1e-3) & (straddles | overlap)


def bounds(points: np.ndarray, padding: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """Axis-aligned bounds ``(min [3], max [3])`` of ``[N,3]`` points, grown by ``padding`` m."""
    pts = np.asarray(points)
    if pts.size == 0:
        raise ValueError("bounds of an empty point set")
    lo = pts.min(axis=0).astype(np.float64) - padding
    hi = pts.max(axis=0).astype(np.float64) + padding
    return lo, hi
