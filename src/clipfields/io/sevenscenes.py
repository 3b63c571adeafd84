"""7-Scenes / 3DMatch frame folders.

Layout: ``camera-intrinsics.txt`` (3x3), ``frame-NNNNNN.color.jpg|png`` (RGB),
``frame-NNNNNN.depth.png`` (uint16 millimetres; 0 and 65535 invalid), ``frame-NNNNNN.pose.txt``
(4x4 camera-to-world, metres, OpenCV axes). Some 3DMatch scenes keep frames in ``seq-XX/``
subfolders; point the reader at one of them.
"""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np

from clipfields.errors import CaptureError
from clipfields.frame import Frame
from clipfields.geometry import intrinsics_problem, rigid_problem
from clipfields.io import FormatSpec, register
from clipfields.io.base import Capture, read_image, read_matrix, read_png16

_FRAME_RE = re.compile(r"^frame-(\d{6})\.depth\.png$")


class SevenScenesCapture(Capture):
    """Reader for 7-Scenes / 3DMatch frame folders (see module docstring)."""

    def __init__(self, path, options=None):
        super().__init__(path, options)
        root = self.path
        if not root.is_dir():
            raise CaptureError("7-Scenes capture must be a folder", root)
        kfile = root / "camera-intrinsics.txt"
        self.K = read_matrix(kfile, (3, 3))
        names = sorted(p.name for p in root.iterdir() if _FRAME_RE.match(p.name))
        if not names:
            raise CaptureError("no frame-NNNNNN.depth.png files", root)
        self._stems = [n[: -len(".depth.png")] for n in names]
        ids = [int(s[6:]) for s in self._stems]
        if len(set(ids)) != len(ids):
            raise CaptureError("duplicate frame ids", root)
        # Count check: every depth frame needs a colour image and a pose.
        colours = {p.name.split(".")[0] for p in root.glob("frame-*.color.*")}
        poses = {p.name.split(".")[0] for p in root.glob("frame-*.pose.txt")}
        for what, have in (("colour images", colours), ("poses", poses)):
            missing = [s for s in self._stems if s not in have]
            if missing and not self.options.skip_bad_frames:
                raise CaptureError(
                    f"{len(self._stems)} depth images but {len(self._stems) - len(missing)} "
                    f"{what}; first missing: {missing[0]}",
                    root,
                )

    def _num_frames(self) -> int:
        return len(self._stems)

    def _colour_path(self, stem: str) -> Path:
        for ext in (".color.jpg", ".color.png"):
            p = self.path / (stem + ext)
            if p.is_file():
                return p
        return self.path / (stem + ".color.jpg")

    def _read(self, i: int) -> Frame:
        stem = self._stems[i]
        rgb = read_image(self._colour_path(stem), i)
        dpath = self.path / f"{stem}.depth.png"
        raw = read_png16(dpath, i)
        if raw.dtype != np.uint16:
            raise CaptureError(f"depth must be 16-bit, got {raw.dtype}", dpath, i)
        depth = raw.astype(np.float32) * np.float32(1e-3)
        depth[raw == 65535] = 0.0
        if depth.shape != rgb.shape[:2]:
            raise CaptureError(
                f"depth size {depth.shape[::-1]} differs from colour size {rgb.shape[1::-1]}",
                dpath,
                i,
            )
        ppath = self.path / f"{stem}.pose.txt"
        pose = read_matrix(ppath, (4, 4), i)
        # checked here too (validate_frame checks every frame) to name the file at fault
        problem = rigid_problem(pose)
        if problem:
            raise CaptureError(problem, ppath, i)
        problem = intrinsics_problem(self.K, rgb.shape[1], rgb.shape[0])
        if problem:
            raise CaptureError(problem, self.path / "camera-intrinsics.txt", i)
        return Frame(index=i, rgb=rgb, depth=depth, K=self.K.copy(), pose=pose, source=str(dpath))


def _detect(path: Path) -> bool:
    return (
        path.is_dir()
        and (path / "camera-intrinsics.txt").is_file()
        and any(path.glob("frame-*.depth.png"))
    )


register(
    FormatSpec(
        name="7scenes",
        reader=SevenScenesCapture,
        detect=_detect,
        description="7-Scenes / 3DMatch frame folder (camera-intrinsics.txt, frame-*.{color,depth,pose})",
    )
)
