"""Geometry for "go and look at X": gravity, floor, occupancy, a standing pose, line of sight.

Everything works on the scene point cloud ``xyz [M,3]`` (metres, world frame). The world frame
need not be gravity-aligned (7-Scenes poses are not), so the first step is the *floor frame*:

- **up**: given by the user (``up=[0, 0, 1]``), or estimated from the cloud
  (:func:`estimate_up`): local surface normals (PCA of the 16 nearest neighbours of a sample of
  points) are clustered as axes; the most populated normal direction is taken as vertical
  (indoors, floors, table and counter tops outnumber any single wall), and its sign is chosen so
  that the larger flat layer at an extreme of the height range (the floor) lies at the bottom.
- **floor** (:func:`estimate_floor`): the lowest well-populated peak of the height histogram
  (heights measured along up); up is then refined as the normal of a plane fitted to the floor
  points. Scenes with no visible floor (a shelf bin) fall back to the lowest points.
- **occupancy** (:class:`Occupancy`): a 2D grid (``cell`` m) over the floor plane. A cell is
  *floor* when floor points fall in it, *occupied* when points lie between
  ``floor + step_height`` and ``floor + robot_height``; *free* cells are floor cells with no
  occupied cell within ``robot_radius``.
- **line of sight** (:func:`segment_clear`): the segment from the goal camera to the target is
  sampled every ``margin * 2/3`` m and each sample is tested against a KD-tree of the cloud; the
  segment is clear when no cloud point lies within ``margin`` of a sample, except points within
  ``target_clearance`` of the target itself (the surface the target lies on). When the target
  is an object (a centroid and an axis-aligned box), each segment ends where it enters the box
  (:func:`box_entry`): the object's own points never block the view of its centroid.

:func:`plan_look_at` combines them: among free cells whose horizontal distance to the target is
in ``[min_distance, max_distance]``, it takes the one closest to ``preferred_distance`` (ties:
farther from obstacles) whose camera, ``camera_height`` above the floor, sees the target.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from clipfields.errors import ClipFieldsError

if TYPE_CHECKING:  # annotations only; scipy.spatial and ndimage load where a plan needs them
    from scipy.spatial import cKDTree


@dataclass
class LookAtConfig:
    """How :func:`plan_look_at` chooses where a robot stands to look at a target (lengths in
    metres): the one source of the defaults of :func:`plan_look_at`, :func:`check_plan_options`,
    :func:`build_occupancy` and :func:`segment_clear`
    (``plan_look_at(xyz, target, **dataclasses.asdict(config))``).

    Attributes:
        min_distance: the nearest a standing position may be to the target, horizontally, m.
        max_distance: the farthest a standing position may be from the target, horizontally, m.
        preferred_distance: the distance preferred within ``[min_distance, max_distance]``, m.
        camera_height: the camera's height above the floor, m.
        robot_height: occupancy is built from points up to this height above the floor, m.
        robot_radius: free cells keep this distance from occupied cells, m.
        cell: occupancy grid cell size, m.
        margin: a cloud point this close to the line of sight blocks it, m.
        target_clearance: points this close to the target (the surface it lies on) do not
            block the view of it, m.
    """

    min_distance: float = 0.5
    max_distance: float = 1.5
    preferred_distance: float = 1.0
    camera_height: float = 1.3
    robot_height: float = 1.4
    robot_radius: float = 0.2
    cell: float = 0.05
    margin: float = 0.03
    target_clearance: float = 0.1

    def check(self) -> None:
        """:func:`check_plan_options` of these options."""
        check_plan_options(**dataclasses.asdict(self))


_LOOK = LookAtConfig


def _unit(v) -> np.ndarray:
    v = np.asarray(v, dtype=np.float64).reshape(-1)
    n = np.linalg.norm(v)
    if v.shape != (3,) or not np.isfinite(n) or n < 1e-9:
        raise ClipFieldsError(f"up must be a non-zero 3-vector, got {np.asarray(v).tolist()}")
    return v / n


def horizontal_basis(up: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Two unit vectors ``(e1, e2)`` spanning the plane orthogonal to ``up``, with
    ``e1 x e2 = up`` (right-handed). ``e1`` is the world axis most orthogonal to up, projected."""
    up = _unit(up)
    axis = np.eye(3)[int(np.argmin(np.abs(up)))]
    e1 = axis - (axis @ up) * up
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(up, e1)
    return e1, e2


def point_normals(
    xyz: np.ndarray, sample: int = 30000, k: int = 16, seed: int = 0
) -> tuple[np.ndarray, np.ndarray]:
    """Unoriented unit normals of a random sample of points.

    Returns:
        ``(idx [S] int64, normals [S,3] float64)`` for the sampled points whose neighbourhood is
        planar (smallest PCA eigenvalue < 0.2 x the middle one).
    """
    xyz = np.asarray(xyz, dtype=np.float64)
    rng = np.random.default_rng(seed)
    idx = rng.choice(len(xyz), min(sample, len(xyz)), replace=False)
    from scipy.spatial import cKDTree  # lazy: a query that plans nothing never loads it

    tree = cKDTree(xyz)
    _, nn = tree.query(xyz[idx], k=min(k, len(xyz)))
    nb = xyz[nn] - xyz[nn].mean(axis=1, keepdims=True)
    cov = np.einsum("nki,nkj->nij", nb, nb)
    w, v = np.linalg.eigh(cov)
    planar = w[:, 0] < 0.2 * np.maximum(w[:, 1], 1e-12)
    return idx[planar], v[planar, :, 0]


def _dominant_axis(normals: np.ndarray, seed: int = 0, cos_tol: float = math.cos(0.17)):
    rng = np.random.default_rng(seed)
    cand = normals[rng.choice(len(normals), min(400, len(normals)), replace=False)]
    voters = normals[rng.choice(len(normals), min(5000, len(normals)), replace=False)]
    counts = (np.abs(voters.astype(np.float32) @ cand.T.astype(np.float32)) > cos_tol).sum(0)
    a = cand[int(np.argmax(counts))]
    inl = normals[np.abs(normals @ a) > cos_tol]
    w, v = np.linalg.eigh(inl.T @ inl)
    return v[:, -1], inl


def estimate_up(xyz: np.ndarray, seed: int = 0) -> np.ndarray:
    """Estimate the up direction ``[3]`` (unit, world frame) of a scene cloud ``[M,3]``.

    The most populated surface-normal direction is vertical; its sign puts the larger flat layer
    found at an extreme of the height range at the bottom. See the module docstring.
    """
    xyz = np.asarray(xyz, dtype=np.float64)
    if len(xyz) < 100:
        raise ClipFieldsError(f"cannot estimate up from {len(xyz)} points; pass up=[x, y, z]")
    idx, normals = point_normals(xyz, seed=seed)
    if len(normals) < 50:
        raise ClipFieldsError("the cloud has too few planar surfaces to estimate up; pass up")
    a, _ = _dominant_axis(normals, seed=seed)
    # Sign: count points of horizontal surfaces within 5 cm of each extreme of the height range.
    horiz = np.abs(normals @ a) > math.cos(0.17)
    h = xyz[idx[horiz]] @ a
    lo, hi = np.percentile(xyz @ a, [0.5, 99.5])
    n_lo = int(np.count_nonzero(h < lo + 0.05))
    n_hi = int(np.count_nonzero(h > hi - 0.05))
    return a if n_lo >= n_hi else -a


@dataclass
class FloorFrame:
    """The floor plane and a horizontal basis.

    Attributes:
        up: ``[3]`` unit up vector (world frame).
        height: floor offset along up, metres: floor points satisfy ``p . up = height``.
        e1, e2: ``[3]`` unit horizontal axes, ``e1 x e2 = up``; yaw is measured from e1 to e2.
        visible: whether a floor was found in the cloud (False: the lowest points are used).
        up_source: ``"given"`` or ``"estimated"``.
    """

    up: np.ndarray
    height: float
    e1: np.ndarray
    e2: np.ndarray
    visible: bool = True
    up_source: str = "estimated"

    def heights(self, xyz: np.ndarray) -> np.ndarray:
        """Height of ``[N,3]`` points above the floor, metres ``[N]``."""
        return np.asarray(xyz, dtype=np.float64) @ self.up - self.height

    def plane_coords(self, xyz: np.ndarray) -> np.ndarray:
        """Horizontal coordinates ``[N,2]`` (along e1, e2) of ``[N,3]`` points, metres."""
        p = np.asarray(xyz, dtype=np.float64)
        return np.stack([p @ self.e1, p @ self.e2], axis=-1)

    def to_world(self, uv: np.ndarray, h: np.ndarray | float = 0.0) -> np.ndarray:
        """World points ``[N,3]`` at plane coords ``uv [N,2]`` and height ``h`` above the floor."""
        uv = np.atleast_2d(np.asarray(uv, dtype=np.float64))
        h = np.broadcast_to(np.asarray(h, dtype=np.float64), (len(uv),))
        return uv[:, :1] * self.e1 + uv[:, 1:2] * self.e2 + (self.height + h)[:, None] * self.up

    def to_json(self) -> dict:
        return {
            "up": self.up.tolist(),
            "floor_height": float(self.height),
            "x_axis": self.e1.tolist(),
            "y_axis": self.e2.tolist(),
            "floor_visible": bool(self.visible),
            "up_source": self.up_source,
        }


def estimate_floor(
    xyz: np.ndarray, up=None, bin_size: float = 0.01, refine: bool = True
) -> FloorFrame:
    """Floor plane of a cloud ``[M,3]``; ``up`` given or estimated (see module docstring).

    The floor is the lowest peak of the height histogram holding at least 25% of the highest
    peak's count (heights in ``bin_size`` bins, smoothed over 3 bins) and at least 0.2% of all
    points, in the lower half of the height range; when ``refine``, up becomes the normal of a least-squares plane through the points
    within 4 cm of that height (if it tilts less than 10 degrees from the first estimate).
    """
    xyz = np.asarray(xyz, dtype=np.float64)
    if len(xyz) == 0:
        raise ClipFieldsError("the scene cloud is empty")
    source = "given" if up is not None else "estimated"
    up = _unit(up) if up is not None else estimate_up(xyz)
    for _ in range(2 if refine else 1):
        h = xyz @ up
        lo = np.percentile(h, 0.1)
        hi = np.percentile(h, 99.9)
        edges = np.arange(lo - bin_size, hi + 2 * bin_size, bin_size)
        cnt, _ = np.histogram(h, bins=edges)
        sm = np.convolve(cnt, np.ones(3) / 3, mode="same")
        thresh = max(0.25 * sm.max(), 0.002 * len(h))
        peak = None
        for i in range(1, len(sm) - 1):
            if sm[i] >= thresh and sm[i] >= sm[i - 1] and sm[i] >= sm[i + 1]:
                peak = i
                break
        visible = peak is not None and (edges[peak] - lo) < 0.5 * max(hi - lo, 1e-6)
        floor_h = float(edges[peak] + bin_size / 2) if visible else float(lo)
        near = np.abs(h - floor_h) < 0.04
        if visible and near.sum() >= 50:
            floor_h = float(np.median(h[near]))
        if not (refine and visible and near.sum() >= 50 and source == "estimated"):
            break
        pts = xyz[near]
        c = pts.mean(axis=0)
        w, v = np.linalg.eigh((pts - c).T @ (pts - c))
        n = v[:, 0] * np.sign(v[:, 0] @ up)
        if n @ up < math.cos(math.radians(10)):
            break
        up = n / np.linalg.norm(n)
    e1, e2 = horizontal_basis(up)
    return FloorFrame(up=up, height=floor_h, e1=e1, e2=e2, visible=bool(visible), up_source=source)


@dataclass
class Occupancy:
    """A 2D occupancy grid over the floor plane.

    Attributes:
        frame: the :class:`FloorFrame`.
        origin: ``[2]`` plane coords (m) of the corner of cell ``(0, 0)``.
        cell: cell size, metres.
        floor: ``[nx,ny] bool``, floor points were seen in the cell.
        occupied: ``[nx,ny] bool``, points between ``step_height`` and ``robot_height``.
        free: ``[nx,ny] bool``, floor cells with no occupied cell within ``robot_radius``.
        clearance: ``[nx,ny] float``, distance (m) from each cell centre to the nearest occupied
            cell centre.
    """

    frame: FloorFrame
    origin: np.ndarray
    cell: float
    floor: np.ndarray
    occupied: np.ndarray
    free: np.ndarray
    clearance: np.ndarray

    def cell_of(self, uv: np.ndarray) -> np.ndarray:
        """``[N,2] int`` cell indices of plane coords ``[N,2]`` (may be out of range)."""
        return np.floor((np.atleast_2d(uv) - self.origin) / self.cell).astype(np.int64)

    def centres(self, ij: np.ndarray) -> np.ndarray:
        """Plane coords ``[N,2]`` of the centres of cells ``ij [N,2]``."""
        return self.origin + (np.atleast_2d(ij) + 0.5) * self.cell

    def is_free(self, uv: np.ndarray) -> np.ndarray:
        """``[N] bool``: plane coords ``[N,2]`` fall in a free cell."""
        ij = self.cell_of(uv)
        ok = (ij >= 0).all(1) & (ij[:, 0] < self.free.shape[0]) & (ij[:, 1] < self.free.shape[1])
        out = np.zeros(len(ij), bool)
        out[ok] = self.free[ij[ok, 0], ij[ok, 1]]
        return out


def build_occupancy(
    xyz: np.ndarray,
    frame: FloorFrame,
    cell: float = _LOOK.cell,
    robot_height: float = _LOOK.robot_height,
    robot_radius: float = _LOOK.robot_radius,
    step_height: float = 0.06,
    floor_tolerance: float = 0.04,
) -> Occupancy:
    """Rasterise the cloud ``[M,3]`` into an :class:`Occupancy` (sizes in metres)."""
    xyz = np.asarray(xyz, dtype=np.float64)
    h = frame.heights(xyz)
    uv = frame.plane_coords(xyz)
    origin = uv.min(axis=0) - 2 * cell
    shape = np.ceil((uv.max(axis=0) + 2 * cell - origin) / cell).astype(np.int64) + 1
    if shape.prod() > 50_000_000:
        raise ClipFieldsError(
            f"occupancy grid of {shape[0]}x{shape[1]} cells at {cell} m is too large"
        )
    ij = np.floor((uv - origin) / cell).astype(np.int64)
    floor = np.zeros(shape, bool)
    occ = np.zeros(shape, bool)
    fl = np.abs(h) <= floor_tolerance
    floor[ij[fl, 0], ij[fl, 1]] = True
    from scipy import ndimage  # lazy: ~170 ms of imports, occupancy grids only

    # Fill one-cell gaps between floor samples (sparse voxels, sensor speckle).
    floor = ndimage.binary_closing(floor, structure=np.ones((3, 3), bool)) | floor
    ob = (h > step_height) & (h < robot_height)
    occ[ij[ob, 0], ij[ob, 1]] = True
    if occ.any():
        clearance = ndimage.distance_transform_edt(~occ) * cell
    else:
        clearance = np.full(shape, np.inf)
    free = floor & (clearance > robot_radius)
    return Occupancy(frame, origin, float(cell), floor, occ, free, clearance)


def segment_clear(
    tree: cKDTree,
    starts: np.ndarray,
    target: np.ndarray,
    margin: float = _LOOK.margin,
    target_clearance: float = _LOOK.target_clearance,
    chunk: int = 200_000,
) -> np.ndarray:
    """Which segments ``starts[i] -> target`` pass no cloud point.

    Args:
        tree: KD-tree over the cloud ``[M,3]`` (metres).
        starts: ``[N,3]`` segment starts (camera centres).
        target: ``[3]`` segment end, or ``[N,3]`` one end per start.
        margin: a point within this distance (m) of a sample of the segment blocks it; samples
            are spaced ``2/3 * margin`` apart, so any point closer than ``0.94 * margin`` to the
            segment is caught.
        target_clearance: samples within this distance (m) of the target are not tested.

    Returns:
        ``[N] bool``, True where the segment is clear.
    """
    starts = np.atleast_2d(np.asarray(starts, dtype=np.float64))
    target = np.broadcast_to(np.asarray(target, dtype=np.float64), starts.shape)
    step = margin * 2.0 / 3.0
    clear = np.ones(len(starts), bool)
    lengths = np.linalg.norm(target - starts, axis=1)
    n_s = int(np.ceil(max(lengths.max(initial=0.0), step) / step)) + 1
    t = np.linspace(0.0, 1.0, n_s)
    per = max(1, chunk // n_s)
    for s in range(0, len(starts), per):
        st = starts[s : s + per]
        L = lengths[s : s + per]
        pts = st[:, None, :] + t[None, :, None] * (target[s : s + per] - st)[:, None, :]
        keep = (1.0 - t)[None, :] * L[:, None] > target_clearance  # distance to target
        d, _ = tree.query(pts[keep], k=1, distance_upper_bound=margin)
        hit = np.zeros(keep.shape, bool)
        hit[keep] = np.isfinite(d)
        clear[s : s + per] = ~hit.any(axis=1)
    return clear


def box_entry(starts: np.ndarray, target: np.ndarray, box_min, box_max) -> np.ndarray:
    """Where each segment ``starts[i] -> target`` enters the axis-aligned box (slab method).

    Args:
        starts: ``[N,3]`` segment starts (metres); target: ``[3]``, inside the box;
        box_min, box_max: ``[3]`` the box's corners (metres, world frame).

    Returns:
        ``[N,3]`` entry points; a start inside the box gives the start itself.
    """
    starts = np.atleast_2d(np.asarray(starts, dtype=np.float64))
    target = np.asarray(target, dtype=np.float64).reshape(3)
    lo, hi = np.asarray(box_min, np.float64), np.asarray(box_max, np.float64)
    d = target - starts  # segment: p(t) = start + t d, t in [0, 1]
    with np.errstate(divide="ignore", invalid="ignore"):
        t1 = (lo - starts) / d
        t2 = (hi - starts) / d
    tmin = np.where(np.abs(d) < 1e-12, -np.inf, np.minimum(t1, t2))
    t_enter = np.clip(np.max(tmin, axis=1), 0.0, 1.0)
    return starts + t_enter[:, None] * d


def look_at_pose(camera: np.ndarray, target: np.ndarray, up: np.ndarray) -> np.ndarray:
    """``[4,4]`` camera-to-world pose (OpenCV axes) at ``camera [3]`` looking at ``target [3]``
    with no roll (camera x horizontal). Looking straight up or down is not supported."""
    z = np.asarray(target, np.float64) - np.asarray(camera, np.float64)
    z /= np.linalg.norm(z)
    x = np.cross(z, up)
    if np.linalg.norm(x) < 1e-6:
        raise ClipFieldsError("the camera would look straight up or down at the target")
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    T = np.eye(4)
    T[:3, 0], T[:3, 1], T[:3, 2], T[:3, 3] = x, y, z, camera
    return T


def check_plan_options(
    min_distance: float = _LOOK.min_distance,
    max_distance: float = _LOOK.max_distance,
    preferred_distance: float = _LOOK.preferred_distance,
    robot_height: float = _LOOK.robot_height,
    robot_radius: float = _LOOK.robot_radius,
    camera_height: float = _LOOK.camera_height,
    cell: float = _LOOK.cell,
    margin: float = _LOOK.margin,
    target_clearance: float = _LOOK.target_clearance,
    **unknown,
) -> None:
    """Raise :class:`ClipFieldsError` for :func:`plan_look_at` options that cannot work (before
    any work is done, e.g. before a query is answered)."""
    if unknown:
        raise ClipFieldsError(f"unknown look-at option(s) {sorted(unknown)}")
    opts = {"min_distance": min_distance, "max_distance": max_distance,
            "preferred_distance": preferred_distance, "robot_height": robot_height,
            "robot_radius": robot_radius, "camera_height": camera_height, "cell": cell,
            "margin": margin, "target_clearance": target_clearance}  # fmt: skip
    for name, v in opts.items():
        if not np.isfinite(v):
            raise ClipFieldsError(f"LookAtConfig.{name} must be finite, got {v}")
    if not 0 <= min_distance < max_distance:
        raise ClipFieldsError(
            f"bad distance band [{min_distance}, {max_distance}]: LookAtConfig.min_distance "
            "must be >= 0 and below LookAtConfig.max_distance"
        )
    for name in ("camera_height", "robot_height", "cell"):
        if opts[name] <= 0:
            raise ClipFieldsError(f"LookAtConfig.{name} must be > 0 m, got {opts[name]}")
    for name in ("robot_radius", "margin", "target_clearance"):
        if opts[name] < 0:
            raise ClipFieldsError(f"LookAtConfig.{name} must be >= 0 m, got {opts[name]}")


def plan_look_at(
    xyz: np.ndarray,
    target,
    up=None,
    frame: FloorFrame | None = None,
    min_distance: float = _LOOK.min_distance,
    max_distance: float = _LOOK.max_distance,
    preferred_distance: float = _LOOK.preferred_distance,
    robot_height: float = _LOOK.robot_height,
    robot_radius: float = _LOOK.robot_radius,
    camera_height: float = _LOOK.camera_height,
    cell: float = _LOOK.cell,
    margin: float = _LOOK.margin,
    target_clearance: float = _LOOK.target_clearance,
    tree: cKDTree | None = None,
    box=None,
) -> dict:
    """A standing pose for a mobile robot to look at ``target``.

    Args:
        xyz: ``[M,3]`` scene cloud, metres, world frame.
        target: ``[3]`` point to look at.
        up: ``[3]`` up vector (world frame), or None to estimate it (ignored if ``frame``).
        frame: a precomputed :class:`FloorFrame` (see :func:`estimate_floor`).
        min_distance, max_distance, preferred_distance: the band (m) of horizontal distance
            from the standing position to the target, and the distance preferred within it.
        robot_height: occupancy is built from points up to this height above the floor (m).
        robot_radius: free cells keep this distance (m) from occupied cells.
        camera_height: camera height above the floor (m).
        cell: occupancy cell size (m).
        margin, target_clearance: line-of-sight test (see :func:`segment_clear`).
        tree: a KD-tree over ``xyz`` to reuse.
        box: ``(box_min [3], box_max [3])`` of the object whose centroid ``target`` is (line
            of sight is then tested up to where each view ray enters the box,
            :func:`box_entry`, and ``target_clearance`` is measured back from that entry
            point), or None (a plain point target).

    Returns:
        Plain JSON-serialisable dict: ``target``, ``position`` (on the floor), ``camera_position``,
        ``distance`` (horizontal, m), ``camera_distance`` (3D, m), ``yaw`` / ``yaw_deg`` (heading
        in the floor frame, from x_axis towards y_axis), ``pitch`` / ``pitch_deg`` (camera
        elevation; negative looks down), ``heading`` (unit horizontal world vector),
        ``camera_pose`` (``[4,4]`` camera-to-world, OpenCV axes), ``clearance`` (m to the
        nearest obstacle cell), ``line_of_sight`` (True), ``floor`` (:meth:`FloorFrame.to_json`),
        ``candidates`` (free cells in the band), ``checked`` (candidates tried, in order of
        preference, up to and including the chosen one).

    Raises:
        ClipFieldsError: no free floor in the band, or none with a clear line of sight.
    """
    xyz = np.asarray(xyz, dtype=np.float64)
    target = np.asarray(target, dtype=np.float64).reshape(-1)
    if target.shape != (3,) or not np.all(np.isfinite(target)):
        raise ClipFieldsError(f"target must be a finite 3D point, got {target.tolist()}")
    check_plan_options(min_distance=min_distance, max_distance=max_distance,
                       preferred_distance=preferred_distance, robot_height=robot_height,
                       robot_radius=robot_radius, camera_height=camera_height, cell=cell,
                       margin=margin, target_clearance=target_clearance)  # fmt: skip
    if frame is None:
        frame = estimate_floor(xyz, up=up)
    occ = build_occupancy(
        xyz, frame, cell=cell, robot_height=robot_height, robot_radius=robot_radius
    )
    t_uv = frame.plane_coords(target[None])[0]
    ij = np.argwhere(occ.free)
    centres = occ.centres(ij)
    dist = np.linalg.norm(centres - t_uv, axis=1)
    band = (dist >= min_distance) & (dist <= max_distance)
    ij, centres, dist = ij[band], centres[band], dist[band]
    if len(ij) == 0:
        raise ClipFieldsError(
            f"no free floor {min_distance:g}-{max_distance:g} m from the target "
            f"{np.round(target, 3).tolist()} (floor {'found' if frame.visible else 'not visible'}"
            f" at height {frame.height:.2f} m along up {np.round(frame.up, 3).tolist()}; "
            "pass up=... if the scene's up direction was misjudged)"
        )
    clr = occ.clearance[ij[:, 0], ij[:, 1]]
    order = np.lexsort((-np.minimum(clr, 1.0), np.round(np.abs(dist - preferred_distance), 2)))
    if tree is None:
        from scipy.spatial import cKDTree  # lazy: (as above)

        tree = cKDTree(xyz)
    cams = frame.to_world(centres, camera_height)
    checked = 0
    best = None
    for s in range(0, len(order), 256):
        idx = order[s : s + 256]
        ends = target if box is None else box_entry(cams[idx], target, box[0], box[1])
        ok = segment_clear(tree, cams[idx], ends, margin, target_clearance)
        if ok.any():
            best = int(idx[int(np.argmax(ok))])
            checked += int(np.argmax(ok)) + 1
            break
        checked += len(idx)
    if best is None:
        raise ClipFieldsError(
            f"none of the {len(ij)} free floor cells {min_distance:g}-{max_distance:g} m from "
            f"the target has a clear line of sight at camera height {camera_height:g} m"
        )
    cam = cams[best]
    pos = frame.to_world(centres[best : best + 1], 0.0)[0]
    d_uv = t_uv - centres[best]
    yaw = math.atan2(d_uv[1], d_uv[0])
    dh = float(target @ frame.up - cam @ frame.up)
    pitch = math.atan2(dh, float(np.linalg.norm(d_uv)))
    heading = math.cos(yaw) * frame.e1 + math.sin(yaw) * frame.e2
    pose = look_at_pose(cam, target, frame.up)
    return {
        "target": target.tolist(),
        "position": pos.tolist(),
        "camera_position": cam.tolist(),
        "distance": float(dist[best]),
        "camera_distance": float(np.linalg.norm(target - cam)),
        "yaw": yaw,
        "yaw_deg": math.degrees(yaw),
        "pitch": pitch,
        "pitch_deg": math.degrees(pitch),
        "heading": heading.tolist(),
        "camera_pose": pose.tolist(),
        "clearance": float(min(clr[best], 1e6)),
        "line_of_sight": True,
        "floor": frame.to_json(),
        "robot": {
            "robot_height": robot_height,
            "robot_radius": robot_radius,
            "camera_height": camera_height,
            "distance_band": [min_distance, max_distance],
        },
        "candidates": int(len(ij)),
        "checked": int(checked),
        "box": None if box is None else {"min": np.asarray(box[0], float).tolist(),
                                         "max": np.asarray(box[1], float).tolist()},
    }  # fmt: skip
