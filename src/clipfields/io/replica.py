"""Replica scenes as rendered for NICE-SLAM / iMAP (e.g. ``Replica/room0``).

Files: ``results/frameNNNNNN.jpg`` (1200x680 colour), ``results/depthNNNNNN.png`` (uint16,
metres = value / 6553.5, 0 = no depth) and ``traj.txt`` (one camera-to-world 4x4 per line,
16 numbers row-major, metres, OpenCV camera axes: NICE-SLAM flips y and z when loading
because *it* renders with OpenGL axes).

Intrinsics default to the NICE-SLAM config (fx = fy = 600, cx = 599.5, cy = 339.5 for
1200x680). A ``cam_params.json`` in the scene folder or its parent (the Co-SLAM / Replica-SLAM
convention: ``{"camera": {"w", "h", "fx", "fy", "cx", "cy", "scale"}}``, or the same keys at
top level) overrides them and the depth scale; so do the format options ``fx``, ``fy``,
``cx``, ``cy`` and ``depth_scale``.
"""

from __future__ import annotations

import json
import re
from pathlib import Path

import numpy as np

from clipfields.errors import CaptureError
from clipfields.frame import Frame
from clipfields.geometry import rigid_problem
from clipfields.io import FormatSpec, register
from clipfields.io.base import (
    Capture,
    index_frame_files,
    read_image,
    read_png16,
    take_format_options,
)

_FRAME_RE = re.compile(r"^frame(\d+)\.(jpg|png)$")
_DEPTH_RE = re.compile(r"^depth(\d+)\.png$")

REPLICA_DEFAULTS = {"fx": 600.0, "fy": 600.0, "cx": 599.5, "cy": 339.5, "scale": 6553.5}


def read_trajectory16(path: Path) -> np.ndarray:
    """``[N,4,4]`` from a text file with 16 numbers (a row-major 4x4) per line."""
    if not path.is_file():
        raise CaptureError("trajectory file is missing", path)
    rows = []
    for lineno, line in enumerate(path.read_text().splitlines(), 1):
        s = line.strip()
        if not s or s.startswith("#"):
            continue
        parts = s.replace(",", " ").split()
        if len(parts) != 16:
            raise CaptureError(
                f"line {lineno} has {len(parts)} numbers, expected 16 (a flattened 4x4)", path
            )
        try:
            rows.append([float(x) for x in parts])
        except ValueError:
            raise CaptureError(f"line {lineno}: not all numbers", path) from None
    return np.array(rows, dtype=np.float64).reshape(-1, 4, 4)


def _frame_id(regex):
    """``path -> frame id`` for the files whose name matches ``regex`` (group 1: the id)."""

    def frame_id(p: Path) -> int | None:
        m = regex.match(p.name)
        return int(m.group(1)) if m else None

    return frame_id


class ReplicaCapture(Capture):
    """Reader for NICE-SLAM-style Replica scenes (see module docstring)."""

    def __init__(self, path, options=None):
        super().__init__(path, options)
        root = self.path
        if not root.is_dir():
            raise CaptureError("a Replica scene must be a folder", root)
        o = take_format_options(
            self.options,
            "replica",
            {k: (float, None) for k in ("fx", "fy", "cx", "cy", "depth_scale")},
        )
        cam = dict(REPLICA_DEFAULTS)
        for c in (root / "cam_params.json", root.parent / "cam_params.json"):
            if c.is_file():
                try:
                    j = json.loads(c.read_text())
                except json.JSONDecodeError as e:
                    raise CaptureError(f"not valid JSON ({e})", c) from None
                j = j.get("camera", j) if isinstance(j, dict) else {}
                for k in ("fx", "fy", "cx", "cy", "scale"):
                    if k in j:
                        try:
                            cam[k] = float(j[k])
                        except (TypeError, ValueError):
                            raise CaptureError(f"{k} is not a number", c) from None
                break
        for k in ("fx", "fy", "cx", "cy"):
            if o[k] is not None:
                cam[k] = o[k]
        if o["depth_scale"] is not None:
            cam["scale"] = o["depth_scale"]
        if not cam["scale"] > 0:
            raise CaptureError(f"depth scale must be > 0, got {cam['scale']}", root)
        self.depth_scale = cam["scale"]
        self.K = np.array(
            [[cam["fx"], 0, cam["cx"]], [0, cam["fy"], cam["cy"]], [0, 0, 1]], dtype=np.float64
        )
        res = root / "results"
        if not res.is_dir():
            raise CaptureError("results/ folder is missing", root)
        self._rgb = index_frame_files(res, _frame_id(_FRAME_RE))
        self._depth = index_frame_files(res, _frame_id(_DEPTH_RE))
        self._poses = read_trajectory16(root / "traj.txt")
        if not self._rgb:
            raise CaptureError("no results/frameNNNNNN.jpg frames", res)
        self._ids = sorted(self._rgb)
        if not self.options.skip_bad_frames:
            missing = [i for i in self._ids if i not in self._depth]
            if missing or len(self._depth) != len(self._rgb):
                raise CaptureError(
                    f"{len(self._rgb)} colour images but {len(self._depth)} depth images"
                    + (f"; first missing: depth{missing[0]:06d}.png" if missing else ""),
                    res,
                )
            if len(self._poses) != len(self._ids):
                raise CaptureError(
                    f"traj.txt has {len(self._poses)} poses but results/ has "
                    f"{len(self._ids)} frames",
                    root / "traj.txt",
                )

    def _num_frames(self) -> int:
        return len(self._ids)

    def _read(self, i: int) -> Frame:
        fid = self._ids[i]
        tpath = self.path / "traj.txt"
        if fid >= len(self._poses):
            raise CaptureError(
                f"no pose for frame id {fid} (traj.txt has {len(self._poses)} lines)", tpath, i
            )
        pose = self._poses[fid].copy()
        p = rigid_problem(pose)
        if p:
            raise CaptureError(f"line {fid + 1}: {p}", tpath, i)
        rgb = read_image(self._rgb[fid], i)
        dpath = self._depth.get(fid, self.path / "results" / f"depth{fid:06d}.png")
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
        return Frame(index=i, rgb=rgb, depth=depth, K=self.K.copy(), pose=pose, source=str(dpath))


def _detect(path: Path) -> bool:
    return path.is_dir() and (path / "traj.txt").is_file() and (path / "results").is_dir()


register(
    FormatSpec(
        name="replica",
        reader=ReplicaCapture,
        detect=_detect,
        description="Replica (NICE-SLAM/iMAP): results/frame*.jpg, depth*.png / 6553.5, traj.txt",
    )
)
