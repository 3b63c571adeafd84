"""TUM RGB-D benchmark sequences (``rgbd_dataset_freiburgN_*``).

Files: ``rgb.txt`` and ``depth.txt`` (``timestamp filename`` per line, ``#`` comments),
``rgb/*.png`` (640x480), ``depth/*.png`` (uint16, metres = value / 5000, 0 = no depth) and
``groundtruth.txt`` (``timestamp tx ty tz qx qy qz qw``: camera-to-world of the colour
camera's optical centre, metres, OpenCV camera axes).

Association, as in TUM's ``associate.py``: every (rgb, depth) pair with timestamps closer than
``max_difference`` (0.02 s) is a candidate; candidates are taken greedily, closest first, each
image used at most once; frames are the matched pairs in rgb-time order. The pose of a frame
is interpolated at the rgb timestamp (linear for the position, spherical-linear for the
rotation) between the two ground-truth samples around it, provided both are within
``pose_tolerance`` (0.02 s) of it; otherwise the nearest sample within the tolerance is used;
frames with no ground truth that close are dropped (counted in :meth:`describe`), as when the
motion-capture system did not see the camera.

Intrinsics: the calibrated pinhole values of the freiburg1/2/3 colour cameras (distortion is
ignored), chosen from ``freiburg1``/``freiburg2``/``freiburg3`` in the folder name, else
TUM's ROS default (525, 525, 319.5, 239.5). Format options override: ``camera``
(``freiburg1|freiburg2|freiburg3|default``) or ``fx``, ``fy``, ``cx``, ``cy``; also
``max_difference``, ``pose_tolerance`` (seconds) and ``depth_scale`` (units per metre).
"""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation, Slerp

from clipfields.errors import CaptureError
from clipfields.frame import Frame
from clipfields.geometry import rigid_problem
from clipfields.io import FormatSpec, register
from clipfields.io.base import Capture, data_lines, read_image, read_png16, take_format_options

#: fx, fy, cx, cy of the TUM colour cameras (from the dataset's calibration page).
TUM_CAMERAS = {
    "freiburg1": (517.3, 516.5, 318.6, 255.3),
    "freiburg2": (520.9, 521.0, 325.1, 249.7),
    "freiburg3": (535.4, 539.2, 320.1, 247.6),
    "default": (525.0, 525.0, 319.5, 239.5),
}


def read_list(path: Path) -> list[tuple[float, list[str]]]:
    """Parse a TUM list file into ``[(timestamp, [fields...])]`` (comments skipped)."""
    out = []
    for lineno, parts in data_lines(path):
        try:
            t = float(parts[0])
        except ValueError:
            raise CaptureError(f"line {lineno}: {parts[0]!r} is not a timestamp", path) from None
        out.append((t, parts[1:]))
    return out


def associate(a: np.ndarray, b: np.ndarray, max_difference: float) -> list[tuple[int, int]]:
    """Greedy one-to-one association of timestamp arrays (TUM ``associate.py``).

    Returns:
        ``[(ia, ib)]`` index pairs with ``|a[ia] - b[ib]| < max_difference``, closest pairs
        first, sorted by ``ia``.
    """
    order_b = np.argsort(b)
    bs = b[order_b]
    cand = []
    for ia, t in enumerate(a):
        lo = np.searchsorted(bs, t - max_difference, side="left")
        hi = np.searchsorted(bs, t + max_difference, side="right")
        for j in range(lo, hi):
            d = abs(t - bs[j])
            if d < max_difference:
                cand.append((d, ia, int(order_b[j])))
    cand.sort()
    used_a, used_b, out = set(), set(), []
    for _, ia, ib in cand:
        if ia not in used_a and ib not in used_b:
            used_a.add(ia)
            used_b.add(ib)
            out.append((ia, ib))
    out.sort()
    return out


class TUMCapture(Capture):
    """Reader for TUM RGB-D sequences (see module docstring)."""

    def __init__(self, path, options=None):
        super().__init__(path, options)
        root = self.path
        if not root.is_dir():
            raise CaptureError("a TUM RGB-D sequence must be a folder", root)
        o = take_format_options(
            self.options,
            "tum",
            {
                "camera": (str, None),
                "fx": (float, None),
                "fy": (float, None),
                "cx": (float, None),
                "cy": (float, None),
                "max_difference": (float, 0.02),
                "pose_tolerance": (float, 0.02),
                "depth_scale": (float, 5000.0),
            },
        )
        cam = o["camera"]
        if cam is None:
            m = re.search(r"freiburg([123])", root.resolve().name)
            cam = f"freiburg{m.group(1)}" if m else "default"
        if cam not in TUM_CAMERAS:
            raise CaptureError(
                f"tum format option camera must be one of {', '.join(TUM_CAMERAS)}, got {cam!r}"
            )
        self.camera = cam
        fx, fy, cx, cy = TUM_CAMERAS[cam]
        fx = o["fx"] or fx
        fy = o["fy"] or fy
        cx = cx if o["cx"] is None else o["cx"]
        cy = cy if o["cy"] is None else o["cy"]
        self.K = np.array([[fx, 0, cx], [0, fy, cy], [0, 0, 1]], dtype=np.float64)
        if not o["depth_scale"] > 0:
            raise CaptureError(f"tum format option depth_scale must be > 0, got {o['depth_scale']}")
        self.depth_scale = o["depth_scale"]
        rgb = read_list(root / "rgb.txt")
        depth = read_list(root / "depth.txt")
        gt = read_list(root / "groundtruth.txt")
        for name, lst, k in (
            ("rgb.txt", rgb, 1),
            ("depth.txt", depth, 1),
            ("groundtruth.txt", gt, 7),
        ):
            for t, f in lst:
                if len(f) != k:
                    raise CaptureError(
                        f"line for timestamp {t:.6f} has {len(f)} fields after the timestamp, "
                        f"expected {k}",
                        root / name,
                    )
        if not rgb:
            raise CaptureError("no frames listed", root / "rgb.txt")
        if not depth:
            raise CaptureError("no frames listed", root / "depth.txt")
        if not gt:
            raise CaptureError("no poses listed", root / "groundtruth.txt")
        for name, lst in (("rgb.txt", rgb), ("depth.txt", depth)):
            ts = [t for t, _ in lst]
            if len(set(ts)) != len(ts):
                dup = next(t for t in ts if ts.count(t) > 1)
                raise CaptureError(f"duplicate timestamp {dup:.6f}", root / name)
        try:
            g = np.array([[t, *map(float, f)] for t, f in gt], dtype=np.float64)
        except ValueError:
            raise CaptureError("pose values must be numbers", root / "groundtruth.txt") from None
        g = g[np.argsort(g[:, 0], kind="stable")]
        self._gt = g
        pairs = associate(
            np.array([t for t, _ in rgb]), np.array([t for t, _ in depth]), o["max_difference"]
        )
        tol = o["pose_tolerance"]
        self._frames = []  # (timestamp, rgb file, depth file, gt row lo, gt row hi, weight)
        self.dropped_no_pose = 0
        for ia, ib in pairs:
            t = rgb[ia][0]
            sel = self._pose_at(t, tol)
            if sel is None:
                self.dropped_no_pose += 1
                continue
            self._frames.append((t, rgb[ia][1][0], depth[ib][1][0], sel))
        self.unmatched_rgb = len(rgb) - len(pairs)
        if not self._frames:
            raise CaptureError(
                f"no frame has both a depth image within {o['max_difference']} s and a "
                f"ground-truth pose within {tol} s",
                root,
            )

    def _pose_at(self, t: float, tol: float):
        ts = self._gt[:, 0]
        j = int(np.searchsorted(ts, t))
        before = j - 1 if j > 0 else None
        after = j if j < len(ts) else None
        if before is not None and after is not None:
            if ts[after] == t:
                return (after, after, 0.0)
            if t - ts[before] <= tol and ts[after] - t <= tol:
                w = (t - ts[before]) / (ts[after] - ts[before])
                return (before, after, float(w))
        best = None
        for k in (before, after):
            if k is not None and abs(ts[k] - t) <= tol:
                if best is None or abs(ts[k] - t) < abs(ts[best] - t):
                    best = k
        return None if best is None else (best, best, 0.0)

    def _pose(self, sel, i) -> np.ndarray:
        a, b, w = sel
        ra, rb = self._gt[a], self._gt[b]
        where = self.path / "groundtruth.txt"
        for r in (ra, rb):
            if not np.all(np.isfinite(r)):
                raise CaptureError(
                    f"pose at timestamp {r[0]:.6f} has NaN or infinite entries", where, i
                )
            n = float(np.linalg.norm(r[4:8]))
            if abs(n - 1.0) > 1e-2:
                raise CaptureError(
                    f"pose at timestamp {r[0]:.6f}: quaternion norm {n:.4g}, expected 1",
                    where,
                    i,
                )
        T = np.eye(4)
        if a == b or w == 0.0:
            T[:3, :3] = Rotation.from_quat(ra[4:8]).as_matrix()
            T[:3, 3] = ra[1:4]
        else:
            rots = Rotation.from_quat(np.stack([ra[4:8], rb[4:8]]))
            T[:3, :3] = Slerp([0.0, 1.0], rots)([w]).as_matrix()[0]
            T[:3, 3] = (1 - w) * ra[1:4] + w * rb[1:4]
        return T

    def _num_frames(self) -> int:
        return len(self._frames)

    def _read(self, i: int) -> Frame:
        t, rname, dname, sel = self._frames[i]
        pose = self._pose(sel, i)
        p = rigid_problem(pose)
        if p:
            raise CaptureError(p, self.path / "groundtruth.txt", i)
        rgb = read_image(self.path / rname, i)
        dpath = self.path / dname
        raw = read_png16(dpath, i)
        if raw.dtype != np.uint16:
            raise CaptureError(f"depth must be 16-bit, got {raw.dtype}", dpath, i)
        if raw.shape != rgb.shape[:2]:
            raise CaptureError(
                f"depth size {raw.shape[::-1]} differs from colour size {rgb.shape[1::-1]}",
                dpath,
                i,
            )
        depth = raw.astype(np.float32) * np.float32(1.0 / self.depth_scale)
        return Frame(
            index=i,
            rgb=rgb,
            depth=depth,
            K=self.K.copy(),
            pose=pose,
            timestamp=t,
            source=str(dpath),
        )

    def describe(self) -> str:
        extra = []
        if self.dropped_no_pose:
            extra.append(f"{self.dropped_no_pose} rgb-depth pairs without ground truth dropped")
        if self.unmatched_rgb:
            extra.append(f"{self.unmatched_rgb} rgb images without a depth match")
        s = super().describe() + f" [{self.camera} intrinsics]"
        return s + ("; " + "; ".join(extra) if extra else "")


def _detect(path: Path) -> bool:
    return (
        path.is_dir()
        and (path / "rgb.txt").is_file()
        and (path / "depth.txt").is_file()
        and (path / "groundtruth.txt").is_file()
    )


register(
    FormatSpec(
        name="tum",
        reader=TUMCapture,
        detect=_detect,
        description="TUM RGB-D sequence (rgb.txt, depth.txt, groundtruth.txt; depth / 5000)",
    )
)
