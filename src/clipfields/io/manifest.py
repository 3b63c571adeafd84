"""Any folder of posed RGB-D frames, described by a manifest (``clipfields.json`` or
``clipfields.toml``), so a capture with an unknown layout needs no code.

Point ``open_capture`` / ``clipfields ingest`` at the folder holding the manifest, or at the
manifest file itself. Paths and globs are relative to the manifest's folder. Keys (see
docs/formats.md for a complete example):

``rgb`` (required)
    a glob (``"color/*.jpg"``) or a list of files; sorted naturally (``frame2`` before
    ``frame10``).
``depth`` (required)
    glob or list, one per RGB image.
``depth_encoding``
    ``"png16"`` (default; 16-bit PNG), ``"npy"`` (a 2-D float or integer array) or ``"exr"``
    (single-channel OpenEXR, read with OpenCV).
``depth_scale``
    stored units per metre: metres = stored value / ``depth_scale``. Default 1000 for png16
    (millimetres), 1 for npy and exr (metres).
``depth_invalid``
    list of stored values meaning "no depth" besides 0, e.g. ``[65535]``.
``depth_nan_invalid``
    true: NaN / inf depth means "no depth" (default false: NaN depth is an error).
``poses`` (required)
    a glob or list of per-frame files (``pose_format`` ``"matrix"``: a 4x4 text matrix, or 12
    numbers = the top 3x4), or a single trajectory file with one frame per line
    (``pose_format`` ``"trajectory16"``: 16 numbers, a row-major 4x4; ``"tum"``: ``tx ty tz qx
    qy qz qw``, optionally preceded by a timestamp).
``pose_format``
    as above; default ``"matrix"`` for a glob/list, ``"trajectory16"`` for a single file.
``pose_convention``
    ``"camera_to_world"`` (default) or ``"world_to_camera"`` (inverted on load).
``pose_axes``
    ``"opencv"`` (default: x right, y down, z forward) or ``"opengl"`` (x right, y up, z back;
    ARKit, Blender, NeRF ``transforms.json``).
``intrinsics`` (required)
    for the RGB image: ``{"fx", "fy", "cx", "cy"}``, a 3x3 nested list, or a path to a text
    file holding a 3x3 or 4x4 matrix.
``pair_by``
    ``"number"`` (default): RGB, depth and per-frame pose files are paired by the last number
    in their names before the first ``.`` (so a missing file is reported by name); ``"order"``: by sorted position.

Depth whose size differs from the RGB image is resampled to the RGB size by nearest neighbour
(pixel centres aligned), which assumes both images cover the same field of view.
"""

from __future__ import annotations

import glob as globlib
import json
import os
import re
import tomllib
from pathlib import Path

import numpy as np

from clipfields.errors import CaptureError
from clipfields.frame import Frame
from clipfields.geometry import intrinsics_problem, invert_pose, opengl_to_opencv, rigid_problem
from clipfields.io import FormatSpec, register
from clipfields.io.base import (
    Capture,
    data_lines,
    quaternion_pose,
    read_image,
    read_png16,
    resample_nearest,
)

MANIFEST_NAMES = ("clipfields.json", "clipfields.toml")
KEYS = {
    "format_version",
    "rgb",
    "depth",
    "depth_encoding",
    "depth_scale",
    "depth_invalid",
    "depth_nan_invalid",
    "poses",
    "pose_format",
    "pose_convention",
    "pose_axes",
    "intrinsics",
    "pair_by",
    "description",
}
_NUMS = re.compile(r"\d+")


def natural_key(p: Path):
    """Sort key comparing digit runs numerically (``frame2`` < ``frame10``)."""
    return [int(t) if t.isdigit() else t for t in re.split(r"(\d+)", p.name)]


def frame_number(p: Path) -> int | None:
    """The last integer in a file's name before its first ``.`` (``frame-000012.color.jpg``
    -> 12, ``shot_7.png`` -> 7), else in its stem, or None."""
    nums = _NUMS.findall(p.name.split(".")[0]) or _NUMS.findall(p.stem)
    return int(nums[-1]) if nums else None


def find_manifest(path: Path) -> Path | None:
    """The manifest file for ``path`` (the file itself or one in the folder), or None."""
    if path.is_file() and path.suffix.lower() in (".json", ".toml"):
        return path
    if path.is_dir():
        for n in MANIFEST_NAMES:
            if (path / n).is_file():
                return path / n
    return None


def load_manifest(path: Path) -> dict:
    """Parse a JSON or TOML manifest into a dict (CaptureError naming the file if invalid)."""
    try:
        text = path.read_bytes()
        if path.suffix.lower() == ".toml":
            m = tomllib.loads(text.decode())
        else:
            m = json.loads(text)
    except (json.JSONDecodeError, tomllib.TOMLDecodeError, UnicodeDecodeError) as e:
        raise CaptureError(f"manifest cannot be parsed ({e})", path) from None
    if not isinstance(m, dict):
        raise CaptureError("manifest must be an object / table", path)
    return m


class ManifestCapture(Capture):
    """Reader for manifest-described folders (see module docstring)."""

    def __init__(self, path, options=None):
        super().__init__(path, options)
        mpath = find_manifest(self.path)
        if mpath is None:
            raise CaptureError(
                f"no manifest: expected {' or '.join(MANIFEST_NAMES)} in the folder, or the "
                "path of a .json/.toml manifest",
                self.path,
            )
        self.manifest_path = mpath
        self.root = mpath.parent
        m = load_manifest(mpath)
        self.manifest = m
        unknown = sorted(set(m) - KEYS)
        if unknown:
            raise CaptureError(f"unknown manifest keys {unknown}; known: {sorted(KEYS)}", mpath)
        for k in ("rgb", "depth", "poses", "intrinsics"):
            if k not in m:
                raise CaptureError(f"manifest has no {k!r} entry", mpath)

        def choice(key, allowed, default):
            v = m.get(key, default)
            if v not in allowed:
                raise CaptureError(f"{key} must be one of {list(allowed)}, got {v!r}", mpath)
            return v

        self.depth_encoding = choice("depth_encoding", ("png16", "npy", "exr"), "png16")
        default_scale = 1000.0 if self.depth_encoding == "png16" else 1.0
        try:
            self.depth_scale = float(m.get("depth_scale", default_scale))
            self.depth_invalid = [float(v) for v in m.get("depth_invalid", [])]
        except (TypeError, ValueError):
            raise CaptureError(
                "depth_scale must be a number and depth_invalid a list of numbers", mpath
            ) from None
        if not self.depth_scale > 0:
            raise CaptureError(f"depth_scale must be > 0, got {self.depth_scale}", mpath)
        self.depth_nan_invalid = bool(m.get("depth_nan_invalid", False))
        self.pose_convention = choice(
            "pose_convention", ("camera_to_world", "world_to_camera"), "camera_to_world"
        )
        self.pose_axes = choice("pose_axes", ("opencv", "opengl"), "opencv")
        pair_by = choice("pair_by", ("number", "order"), "number")

        rgb = self._files(m["rgb"], "rgb")
        depth = self._files(m["depth"], "depth")
        if isinstance(m["poses"], str) and not any(c in m["poses"] for c in "*?["):
            self.trajectory = self._resolve(m["poses"])
            pose_files = None
            default_fmt = "trajectory16"
        else:
            self.trajectory = None
            pose_files = self._files(m["poses"], "poses")
            default_fmt = "matrix"
        self.pose_format = choice("pose_format", ("matrix", "trajectory16", "tum"), default_fmt)
        if (pose_files is None) == (self.pose_format == "matrix"):
            raise CaptureError(
                f"pose_format {self.pose_format!r} needs "
                + (
                    "one file per frame (a glob or list)"
                    if pose_files is None
                    else "a single trajectory file"
                ),
                mpath,
            )
        self.K = self._intrinsics(m["intrinsics"])

        # Pair rgb / depth / pose files into frames.
        lists = {"rgb": rgb, "depth": depth}
        if pose_files is not None:
            lists["poses"] = pose_files
        if pair_by == "number":
            numbered = {}
            for k, files in lists.items():
                d: dict[int, Path] = {}
                for f in files:
                    n = frame_number(f)
                    if n is None:
                        raise CaptureError(
                            f'{k} file {f.name} has no frame number; set "pair_by": "order"',
                            mpath,
                        )
                    if n in d:
                        raise CaptureError(
                            f"duplicate frame id {n} among {k} files: {d[n].name} and {f.name} "
                            '(files are paired by the last number in their names; set "pair_by": '
                            '"order" to pair them by sorted position)',
                            mpath,
                        )
                    d[n] = f
                numbered[k] = d
            ids = sorted(numbered["rgb"])
            for k in lists:
                if k == "rgb":
                    continue
                have = numbered[k]
                missing = [i for i in ids if i not in have]
                extra = sorted(set(have) - set(numbered["rgb"]))
                if (missing or extra) and not self.options.skip_bad_frames:
                    detail = (
                        f"first frame without {k}: {numbered['rgb'][missing[0]].name}"
                        if missing
                        else f"first {k} file without rgb: {have[extra[0]].name}"
                    )
                    raise CaptureError(
                        f"{len(rgb)} rgb files but {len(lists[k])} {k} files; {detail} (paired "
                        'by the last number in the names; "pair_by": "order" pairs by position)',
                        mpath,
                    )
            self._frames = [{k: numbered[k].get(i) for k in lists} | {"id": i} for i in ids]
        else:
            counts = {k: len(v) for k, v in lists.items()}
            if len(set(counts.values())) != 1:
                raise CaptureError(f"file counts differ: {counts}", mpath)
            self._frames = [{k: lists[k][j] for k in lists} | {"id": j} for j in range(len(rgb))]
        self._traj = None
        if self.trajectory is not None:
            self._traj = self._read_trajectory(self.trajectory)
            if len(self._traj) != len(self._frames) and not self.options.skip_bad_frames:
                raise CaptureError(
                    f"trajectory has {len(self._traj)} poses but there are "
                    f"{len(self._frames)} frames",
                    self.trajectory,
                )
        if self.depth_encoding == "exr":
            os.environ.setdefault("OPENCV_IO_ENABLE_OPENEXR", "1")

    # --- parsing helpers -------------------------------------------------------------------
    def _resolve(self, p: str) -> Path:
        q = Path(p).expanduser()
        return q if q.is_absolute() else self.root / q

    def _files(self, spec, what: str) -> list[Path]:
        if isinstance(spec, str):
            pattern = str(self._resolve(spec))
            files = sorted((Path(f) for f in globlib.glob(pattern)), key=natural_key)
            if not files:
                raise CaptureError(f"{what}: no files match {spec!r}", self.manifest_path)
            return files
        if isinstance(spec, list) and all(isinstance(s, str) for s in spec):
            if not spec:
                raise CaptureError(f"{what}: the list of files is empty", self.manifest_path)
            return [self._resolve(s) for s in spec]
        raise CaptureError(f"{what} must be a glob string or a list of paths", self.manifest_path)

    def _intrinsics(self, spec) -> np.ndarray:
        mp = self.manifest_path
        if isinstance(spec, dict):
            try:
                fx, fy, cx, cy = (float(spec[k]) for k in ("fx", "fy", "cx", "cy"))
            except KeyError as e:
                raise CaptureError(f"intrinsics need fx, fy, cx, cy; missing {e}", mp) from None
            except (TypeError, ValueError):
                raise CaptureError("intrinsics fx, fy, cx, cy must be numbers", mp) from None
            K = np.array([[fx, 0, cx], [0, fy, cy], [0, 0, 1]], dtype=np.float64)
        elif isinstance(spec, list):
            try:
                K = np.array(spec, dtype=np.float64)
            except (TypeError, ValueError):
                raise CaptureError("intrinsics matrix must be numbers", mp) from None
            if K.shape != (3, 3):
                raise CaptureError(f"intrinsics matrix has shape {K.shape}, expected 3x3", mp)
        elif isinstance(spec, str):
            f = self._resolve(spec)
            if not f.is_file():
                raise CaptureError("intrinsics file is missing", f)
            try:
                K = np.loadtxt(f, dtype=np.float64, ndmin=2)
            except ValueError as e:
                raise CaptureError(f"not a numeric matrix ({e})", f) from None
            if K.shape not in ((3, 3), (4, 4)):
                raise CaptureError(f"expected a 3x3 or 4x4 matrix, got {K.shape}", f)
            K = K[:3, :3]
        else:
            raise CaptureError("intrinsics must be {fx, fy, cx, cy}, a 3x3 list or a file", mp)
        p = intrinsics_problem(K)
        if p:
            raise CaptureError(f"intrinsics: {p}", mp)
        return K

    def _read_trajectory(self, path: Path) -> list:
        out = []
        for lineno, parts in data_lines(path, "trajectory file"):
            try:
                v = [float(x) for x in parts]
            except ValueError:
                raise CaptureError(f"line {lineno}: not all numbers", path) from None
            if self.pose_format == "trajectory16":
                if len(v) != 16:
                    raise CaptureError(
                        f"line {lineno} has {len(v)} numbers, expected 16 (a flattened 4x4)",
                        path,
                    )
                out.append((lineno, np.array(v).reshape(4, 4)))
            else:
                if len(v) not in (7, 8):
                    raise CaptureError(
                        f"line {lineno} has {len(v)} numbers, expected 7 (tx ty tz qx qy qz qw) "
                        "or 8 (with a leading timestamp)",
                        path,
                    )
                out.append((lineno, np.array(v[-7:])))
        return out

    # --- reading ---------------------------------------------------------------------------
    def _num_frames(self) -> int:
        return len(self._frames)

    def _pose(self, i: int) -> np.ndarray:
        f = self._frames[i]
        if self._traj is not None:
            where = self.trajectory
            if i >= len(self._traj):
                raise CaptureError(
                    f"no pose for frame {i} (trajectory has {len(self._traj)} lines)", where, i
                )
            lineno, v = self._traj[i]
            if self.pose_format == "tum":
                T = quaternion_pose(v[3:], v[:3], where, i)
            else:
                T = v
            prefix = f"line {lineno}: "
        else:
            where = f.get("poses")
            if where is None:
                raise CaptureError("pose file is missing", self.manifest_path, i)
            if not where.is_file():
                raise CaptureError("pose file is missing", where, i)
            try:
                v = np.loadtxt(where, dtype=np.float64, ndmin=2)
            except ValueError as e:
                raise CaptureError(f"not a numeric matrix ({e})", where, i) from None
            if v.size == 12:
                T = np.vstack([v.reshape(3, 4), [0, 0, 0, 1]])
            elif v.size == 16:
                T = v.reshape(4, 4)
            else:
                raise CaptureError(
                    f"pose file has {v.size} numbers, expected 16 (4x4) or 12 (3x4)", where, i
                )
            prefix = ""
        p = rigid_problem(T)
        if p:
            raise CaptureError(prefix + p, where, i)
        if self.pose_convention == "world_to_camera":
            T = invert_pose(T)
        if self.pose_axes == "opengl":
            T = opengl_to_opencv(T)
        return T

    def _depth(self, path: Path, i: int) -> np.ndarray:
        enc = self.depth_encoding
        if enc == "png16":
            raw = read_png16(path, i)
            if raw.dtype != np.uint16:
                raise CaptureError(
                    f"depth_encoding png16 needs a 16-bit PNG, got {raw.dtype}", path, i
                )
        elif enc == "npy":
            if not path.is_file():
                raise CaptureError("depth image is missing", path, i)
            try:
                raw = np.load(path, allow_pickle=False)
            except (ValueError, OSError, EOFError) as e:
                raise CaptureError(f"not a readable .npy array ({e})", path, i) from None
            if raw.ndim == 3 and raw.shape[2] == 1:
                raw = raw[:, :, 0]
            if raw.ndim != 2 or raw.dtype.kind not in "fiu":
                raise CaptureError(
                    f"depth array must be 2-D numbers, got {raw.dtype} {list(raw.shape)}", path, i
                )
        else:
            import cv2

            if not path.is_file():
                raise CaptureError("depth image is missing", path, i)
            raw = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
            if raw is None:
                raise CaptureError(
                    "EXR depth cannot be decoded (corrupt, or OpenCV built without OpenEXR: "
                    "set OPENCV_IO_ENABLE_OPENEXR=1)",
                    path,
                    i,
                )
            if raw.ndim == 3:
                raw = raw[:, :, 0] if raw.shape[2] in (1, 3, 4) else raw
            if raw.ndim != 2:
                raise CaptureError(f"EXR depth must have one channel, got {raw.shape}", path, i)
        depth = raw.astype(np.float32)
        bad = np.zeros(depth.shape, bool)
        for v in self.depth_invalid:
            bad |= raw == v
        if self.depth_nan_invalid:
            bad |= ~np.isfinite(depth)
        if depth.dtype.kind == "f" and not self.depth_nan_invalid:
            n_bad = int((~np.isfinite(depth)).sum())
            if n_bad:
                raise CaptureError(
                    f'depth has {n_bad} NaN or infinite pixels (set "depth_nan_invalid": true '
                    "if they mean no depth)",
                    path,
                    i,
                )
        depth *= np.float32(1.0 / self.depth_scale)
        depth[bad] = 0.0
        return depth

    def _read(self, i: int) -> Frame:
        f = self._frames[i]
        pose = self._pose(i)
        if f.get("rgb") is None:
            raise CaptureError("colour image is missing", self.manifest_path, i)
        rgb = read_image(f["rgb"], i)
        dpath = f.get("depth")
        if dpath is None:
            raise CaptureError("depth image is missing", self.manifest_path, i)
        depth = self._depth(dpath, i)
        if (depth < 0).any():
            raise CaptureError("depth has negative values", dpath, i)
        if depth.shape != rgb.shape[:2]:
            depth = np.ascontiguousarray(resample_nearest(depth, rgb.shape[1], rgb.shape[0]))
        return Frame(index=i, rgb=rgb, depth=depth, K=self.K.copy(), pose=pose, source=str(dpath))


def _detect(path: Path) -> bool:
    mp = find_manifest(path)
    if mp is None:
        return False
    if path.is_dir():
        return True
    try:
        m = load_manifest(mp)
    except CaptureError:
        return False
    return "rgb" in m and "depth" in m


register(
    FormatSpec(
        name="manifest",
        reader=ManifestCapture,
        detect=_detect,
        description="any folder described by clipfields.json / clipfields.toml (see docs)",
        extensions=(".json", ".toml"),
    )
)
