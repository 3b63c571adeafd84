"""Record3D ``.r3d`` exports (iPhone / iPad LiDAR or TrueDepth captures).

An ``.r3d`` file is a zip archive holding:

- ``metadata``: JSON with ``K`` (the 3x3 intrinsics of the RGB image, flattened
  *column-major*, i.e. ``[fx, 0, 0, 0, fy, 0, cx, cy, 1]``), ``w``, ``h`` (RGB size), ``dw``,
  ``dh`` (depth size), ``fps`` and ``poses``: one ``[qx, qy, qz, qw, px, py, pz]`` per frame,
  the ARKit camera-to-world pose in metres with OpenGL camera axes (x right, y up, z back);
- ``rgbd/N.jpg``: the colour image of frame N (``w x h``);
- ``rgbd/N.depth``: LZFSE-compressed ``float32 [dh, dw]`` depth in metres;
- ``rgbd/N.conf``: optional LZFSE-compressed ``uint8 [dh, dw]`` confidence, 0 low, 1 medium,
  2 high.

All sizes come from the metadata (newer devices have other depth sizes than 256x192). The
reader keeps the archive open and decompresses one member at a time (nothing is extracted).
Depth and confidence are resampled to the RGB size by nearest neighbour with pixel centres
aligned (:func:`clipfields.io.base.resample_nearest`); each RGB pixel gets the depth *and the
confidence of the same depth sample*, so ``confidence_min`` filters exactly the depth values
it describes. Poses are converted to OpenCV axes with
:func:`clipfields.geometry.opengl_to_opencv`.
"""

from __future__ import annotations

import json
import re
import zipfile
from pathlib import Path

import numpy as np

from clipfields.errors import CaptureError
from clipfields.frame import Frame
from clipfields.geometry import (
    intrinsics_problem,
    opengl_to_opencv,
    rigid_problem,
)
from clipfields.io import FormatSpec, register
from clipfields.io.base import Capture, decode_image, quaternion_pose, resample_nearest

_RGB_RE = re.compile(r"^rgbd/(\d+)\.jpg$")


def _lzfse():
    try:
        import liblzfse
    except ImportError:  # pragma: no cover - a declared dependency
        raise CaptureError(
            "reading .r3d files needs the LZFSE decoder: pip install pyliblzfse"
        ) from None
    return liblzfse


class Record3DCapture(Capture):
    """Reader for Record3D ``.r3d`` archives (see module docstring)."""

    def __init__(self, path, options=None):
        super().__init__(path, options)
        if not self.path.is_file():
            raise CaptureError("a Record3D capture must be an .r3d file", self.path)
        try:
            self._zip = zipfile.ZipFile(self.path)
        except (zipfile.BadZipFile, OSError) as e:
            raise CaptureError(f"not a readable .r3d (zip) archive ({e})", self.path) from None
        names = set(self._zip.namelist())
        self._names = names
        meta_where = f"{self.path}:metadata"
        if "metadata" not in names:
            raise CaptureError("archive has no 'metadata' member", self.path)
        try:
            meta = json.loads(self._zip.read("metadata"))
        except (json.JSONDecodeError, UnicodeDecodeError, zipfile.BadZipFile) as e:
            raise CaptureError(f"metadata is not valid JSON ({e})", meta_where) from None
        if not isinstance(meta, dict):
            raise CaptureError("metadata is not a JSON object", meta_where)
        self.metadata = meta
        for key in ("K", "w", "h", "dw", "dh", "poses"):
            if key not in meta:
                raise CaptureError(f"metadata has no {key!r} entry", meta_where)
        try:
            self.width, self.height = int(meta["w"]), int(meta["h"])
            self.depth_width, self.depth_height = int(meta["dw"]), int(meta["dh"])
        except (TypeError, ValueError):
            raise CaptureError("metadata sizes w, h, dw, dh must be integers", meta_where) from None
        if min(self.width, self.height, self.depth_width, self.depth_height) <= 0:
            raise CaptureError(
                f"metadata sizes must be positive (w={self.width}, h={self.height}, "
                f"dw={self.depth_width}, dh={self.depth_height})",
                meta_where,
            )
        try:
            k = np.asarray(meta["K"], dtype=np.float64)
        except (TypeError, ValueError):
            raise CaptureError("metadata K is not a list of numbers", meta_where) from None
        if k.size != 9:
            raise CaptureError(f"metadata K has {k.size} numbers, expected 9", meta_where)
        self.K = k.reshape(3, 3).T  # column-major
        p = intrinsics_problem(self.K, self.width, self.height)
        if p:
            raise CaptureError(f"metadata K: {p}", meta_where)
        self.fps = float(meta.get("fps") or 0.0)
        poses = meta["poses"]
        try:
            self._poses = np.asarray(poses, dtype=np.float64).reshape(len(poses), -1)
        except (TypeError, ValueError):
            raise CaptureError("metadata poses must be lists of 7 numbers", meta_where) from None
        if len(poses) and self._poses.shape[1] != 7:
            raise CaptureError(
                f"metadata poses have {self._poses.shape[1]} numbers each, expected 7 "
                "(qx, qy, qz, qw, px, py, pz)",
                meta_where,
            )
        ids = sorted(int(m.group(1)) for n in names if (m := _RGB_RE.match(n)))
        if not ids:
            raise CaptureError("archive has no rgbd/N.jpg frames", self.path)
        if len(set(ids)) != len(ids):
            dup = next(i for i in ids if ids.count(i) > 1)
            raise CaptureError(f"duplicate frame id {dup} (e.g. rgbd/{dup}.jpg twice)", self.path)
        self._ids = ids
        if not self.options.skip_bad_frames:
            no_depth = [i for i in ids if f"rgbd/{i}.depth" not in names]
            if no_depth:
                raise CaptureError(
                    f"{len(ids)} colour images but {len(ids) - len(no_depth)} depth maps; "
                    f"first missing: rgbd/{no_depth[0]}.depth",
                    self.path,
                )
            if len(self._poses) != len(ids):
                raise CaptureError(
                    f"metadata has {len(self._poses)} poses but the archive has {len(ids)} frames",
                    self.path,
                )
        self._lz = _lzfse()

    def _num_frames(self) -> int:
        return len(self._ids)

    def _member(self, name: str, i: int, what: str) -> bytes:
        if name not in self._names:
            raise CaptureError(f"{what} is missing", f"{self.path}:{name}", i)
        try:
            return self._zip.read(name)
        except (zipfile.BadZipFile, OSError, EOFError) as e:
            raise CaptureError(f"{what} cannot be read ({e})", f"{self.path}:{name}", i) from None

    def _decompress(self, name: str, i: int, what: str, dtype, count: int) -> np.ndarray:
        where = f"{self.path}:{name}"
        try:
            raw = self._lz.decompress(self._member(name, i, what))
        except CaptureError:
            raise
        except Exception as e:  # liblzfse raises a bare error on corrupt input
            raise CaptureError(f"{what} is not valid LZFSE data ({e})", where, i) from None
        itemsize = np.dtype(dtype).itemsize
        if len(raw) != count * itemsize:
            raise CaptureError(
                f"{what} holds {len(raw) // itemsize} values, metadata size "
                f"{self.depth_width}x{self.depth_height} needs {count}",
                where,
                i,
            )
        return np.frombuffer(raw, dtype=dtype).reshape(self.depth_height, self.depth_width)

    def _read(self, i: int) -> Frame:
        fid = self._ids[i]
        jpg = f"rgbd/{fid}.jpg"
        data = self._member(jpg, i, "colour image")
        rgb = decode_image(np.frombuffer(data, np.uint8), f"{self.path}:{jpg}", i)
        if rgb.shape[:2] != (self.height, self.width):
            raise CaptureError(
                f"colour image is {rgb.shape[1]}x{rgb.shape[0]}, metadata says "
                f"{self.width}x{self.height}",
                f"{self.path}:{jpg}",
                i,
            )
        n = self.depth_width * self.depth_height
        dname = f"rgbd/{fid}.depth"
        depth = self._decompress(dname, i, "depth map", np.float32, n)
        conf = None
        cname = f"rgbd/{fid}.conf"
        if cname in self._names:
            conf = self._decompress(cname, i, "confidence map", np.uint8, n)
            if conf.max(initial=0) > 2:
                raise CaptureError(
                    f"confidence values must be 0..2, found {int(conf.max())}",
                    f"{self.path}:{cname}",
                    i,
                )
            conf = resample_nearest(conf, self.width, self.height)
        depth = np.ascontiguousarray(resample_nearest(depth, self.width, self.height))
        if fid >= len(self._poses):
            raise CaptureError(
                f"no pose for frame id {fid} (metadata has {len(self._poses)} poses)",
                f"{self.path}:metadata",
                i,
            )
        q = self._poses[fid]
        pose = opengl_to_opencv(quaternion_pose(q[:4], q[4:], f"{self.path}:metadata", i))
        p = rigid_problem(pose)
        if p:
            raise CaptureError(p, f"{self.path}:metadata", i)
        return Frame(
            index=i,
            rgb=rgb,
            depth=depth,
            K=self.K.copy(),
            pose=pose,
            timestamp=fid / self.fps if self.fps > 0 else None,
            confidence=conf,
            source=f"{self.path}:{dname}",
        )

    def close(self) -> None:
        """Close the archive."""
        self._zip.close()


def _detect(path: Path) -> bool:
    if not path.is_file():
        return False
    if path.suffix.lower() == ".r3d":
        return True
    if not zipfile.is_zipfile(path):
        return False
    try:
        with zipfile.ZipFile(path) as z:
            names = z.namelist()
    except (zipfile.BadZipFile, OSError):
        return False
    return "metadata" in names and any(_RGB_RE.match(n) for n in names)


register(
    FormatSpec(
        name="record3d",
        reader=Record3DCapture,
        detect=_detect,
        description="Record3D .r3d export (zip: metadata JSON, rgbd/N.jpg|.depth|.conf)",
        extensions=(".r3d",),
    )
)
