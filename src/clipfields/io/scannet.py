"""ScanNet scenes exported with the ScanNet ``SensReader`` (``export_sampled_data``).

Layout of a scene folder::

    color/N.jpg                      colour, 1296x968 in ScanNet v2
    depth/N.png                      uint16 millimetres, 640x480 (0 = no depth)
    pose/N.txt                       4x4 camera-to-world, metres, OpenCV axes
    intrinsic/intrinsic_color.txt    4x4 (top-left 3x3 is K of the colour camera)
    intrinsic/intrinsic_depth.txt    4x4 (K of the depth camera)
    label-filt/N.png                 optional uint16 ScanNet label ids (0 = unannotated)
    instance-filt/N.png              optional instance ids (0 = unannotated)

Colour and depth are registered (same optical centre and axes) but have different sizes and
intrinsics, so resampling one to the other follows the rays: pixel ``u`` of the target image
reads the source pixel ``round(fx_s / fx_t * (u - cx_t) + cx_s)`` (rows likewise), nearest
neighbour, 0 outside the source. The ``resolution`` format option chooses the frame size:

- ``color`` (default): frames at the colour size with the colour K; depth (and labels at the
  depth size) are resampled by nearest neighbour;
- ``depth``: frames at the depth size with the depth K; the colour image is resampled
  bilinearly (never the depth), which is 4x fewer pixels and faster.

ScanNet marks frames whose tracking failed with ``-inf`` poses: those are bad frames (an error,
or skipped with ``skip_bad_frames``). With ``load_labels``, ``label-filt/N.png`` becomes
``Frame.labels["semantic"]``; names come from ``scannetv2-labels.combined.tsv`` (the
``label_map`` format option, else the first found in the scene folder or its two parents):
``label_names[id]`` is the ``category`` of ScanNet id ``id``, ``""`` for ids not in the map.
Without a map, ``label_names`` is empty and the ids are raw ScanNet ids. ``instance-filt/N.png``
(ScanNet's 2D instance export: the scene's object ids, the same object the same id in every
frame) becomes ``Frame.labels["instance"]``, so two chairs stay two instances.
"""

from __future__ import annotations

import csv
import re
from pathlib import Path

import cv2
import numpy as np

from clipfields.errors import CaptureError
from clipfields.frame import Frame
from clipfields.geometry import rigid_problem
from clipfields.io import FormatSpec, register
from clipfields.io.base import (
    Capture,
    index_frame_files,
    read_image,
    read_matrix,
    read_png16,
    take_format_options,
)

_NUM = re.compile(r"^(\d+)$")
LABEL_MAP_NAME = "scannetv2-labels.combined.tsv"


def ray_map(K_src, K_dst, src_size, dst_size) -> tuple[np.ndarray, np.ndarray]:
    """Per-axis source pixel indices for resampling along the same rays.

    Args:
        K_src, K_dst: ``[3,3]`` intrinsics of the source and target images.
        src_size, dst_size: ``(width, height)``.

    Returns:
        ``(cols [W_dst] intp, rows [H_dst] intp)``; -1 where the ray leaves the source image.
    """
    (ws, hs), (wd, hd) = src_size, dst_size
    u = np.arange(wd, dtype=np.float64)
    v = np.arange(hd, dtype=np.float64)
    cols = np.rint(K_src[0, 0] / K_dst[0, 0] * (u - K_dst[0, 2]) + K_src[0, 2]).astype(np.intp)
    rows = np.rint(K_src[1, 1] / K_dst[1, 1] * (v - K_dst[1, 2]) + K_src[1, 2]).astype(np.intp)
    cols[(cols < 0) | (cols >= ws)] = -1
    rows[(rows < 0) | (rows >= hs)] = -1
    return cols, rows


def apply_map(img: np.ndarray, cols: np.ndarray, rows: np.ndarray) -> np.ndarray:
    """Nearest-neighbour resampling with :func:`ray_map` indices (0 where -1)."""
    out = img[np.maximum(rows, 0)[:, None], np.maximum(cols, 0)[None, :]]
    out[rows < 0] = 0
    out[:, cols < 0] = 0
    return out


def read_label_map(path: Path) -> list[str]:
    """``label_names`` from ``scannetv2-labels.combined.tsv`` (index = ScanNet id)."""
    try:
        with open(path, newline="") as f:
            rows = list(csv.DictReader(f, delimiter="\t"))
    except OSError as e:
        raise CaptureError(f"label map cannot be read ({e})", path) from None
    if not rows or "id" not in rows[0]:
        raise CaptureError("label map has no 'id' column (expected a ScanNet .tsv)", path)
    col = "category" if "category" in rows[0] else "raw_category"
    names: dict[int, str] = {}
    for n, r in enumerate(rows, 2):
        try:
            names[int(r["id"])] = r.get(col) or ""
        except (TypeError, ValueError):
            raise CaptureError(f"line {n}: id {r['id']!r} is not an integer", path) from None
    out = [""] * (max(names) + 1)
    for i, name in names.items():
        out[i] = name
    out[0] = "unannotated"
    return out


def _stems(folder: Path, suffixes: tuple[str, ...], what: str) -> dict[int, Path]:
    if not folder.is_dir():
        raise CaptureError(f"{what} folder is missing", folder)
    return index_frame_files(
        folder,
        lambda p: int(p.stem) if p.suffix.lower() in suffixes and _NUM.match(p.stem) else None,
    )


class ScanNetCapture(Capture):
    """Reader for exported ScanNet scenes (see module docstring)."""

    def __init__(self, path, options=None):
        super().__init__(path, options)
        root = self.path
        if not root.is_dir():
            raise CaptureError("a ScanNet scene must be a folder", root)
        opts = take_format_options(
            self.options, "scannet", {"resolution": (str, "color"), "label_map": (str, None)}
        )
        if opts["resolution"] not in ("color", "depth"):
            raise CaptureError(
                f"scannet format option resolution must be 'color' or 'depth', got "
                f"{opts['resolution']!r}"
            )
        self.resolution = opts["resolution"]
        self.K_color = read_matrix(root / "intrinsic" / "intrinsic_color.txt", (4, 4))[:3, :3]
        self.K_depth = read_matrix(root / "intrinsic" / "intrinsic_depth.txt", (4, 4))[:3, :3]
        self._color = _stems(root / "color", (".jpg", ".png"), "color")
        self._depth = _stems(root / "depth", (".png",), "depth")
        self._pose = _stems(root / "pose", (".txt",), "pose")
        if not self._color:
            raise CaptureError("no color/N.jpg frames", root / "color")
        self._ids = sorted(self._color)
        if not self.options.skip_bad_frames:
            for what, have, folder in (
                ("depth images", self._depth, "depth"),
                ("poses", self._pose, "pose"),
            ):
                missing = [i for i in self._ids if i not in have]
                extra = sorted(set(have) - set(self._color))
                if missing or extra:
                    first = (
                        f"first missing: {folder}/{missing[0]}"
                        if missing
                        else f"first without colour: {have[extra[0]].name}"
                    )
                    raise CaptureError(
                        f"{len(self._ids)} colour images but {len(have)} {what}; {first}", root
                    )
        self._maps: dict = {}
        self.label_names = []
        lm = opts["label_map"]
        if lm:
            self.label_names = read_label_map(Path(lm))
        else:
            for d in (root, root.parent, root.parent.parent):
                if (d / LABEL_MAP_NAME).is_file():
                    self.label_names = read_label_map(d / LABEL_MAP_NAME)
                    break

    def _num_frames(self) -> int:
        return len(self._ids)

    def _map(self, src_shape, dst_shape, K_src, K_dst):
        key = (src_shape, dst_shape)
        if key not in self._maps:
            self._maps[key] = ray_map(
                K_src, K_dst, (src_shape[1], src_shape[0]), (dst_shape[1], dst_shape[0])
            )
        return self._maps[key]

    def _read(self, i: int) -> Frame:
        fid = self._ids[i]
        root = self.path
        cpath = self._color[fid]
        dpath = self._depth.get(fid, root / "depth" / f"{fid}.png")
        ppath = self._pose.get(fid, root / "pose" / f"{fid}.txt")
        pose = read_matrix(ppath, (4, 4), i)
        p = rigid_problem(pose)
        if p:
            raise CaptureError(p, ppath, i)
        rgb = read_image(cpath, i)
        color_shape = rgb.shape[:2]
        raw = read_png16(dpath, i)
        if raw.dtype != np.uint16:
            raise CaptureError(f"depth must be 16-bit millimetres, got {raw.dtype}", dpath, i)
        depth = raw.astype(np.float32) * np.float32(1e-3)
        labels, lpaths = {}, {}
        for name, folder, what in (("semantic", "label-filt", "label image"),
                                   ("instance", "instance-filt", "instance image")):  # fmt: skip
            lpath = root / folder / f"{fid}.png"
            if self.options.load_labels and lpath.is_file():
                labels[name] = read_png16(lpath, i, what).astype(np.int32)
                lpaths[name] = (lpath, what)
        if self.resolution == "color":
            K, size = self.K_color, rgb.shape[:2]
            if depth.shape != size:
                cols, rows = self._map(depth.shape, size, self.K_depth, self.K_color)
                depth = apply_map(depth, cols, rows)
        else:
            K, size = self.K_depth, depth.shape
            if rgb.shape[:2] != size:
                # exact (unrounded) ray positions in the colour image, for bilinear colour
                u = np.arange(size[1]) - self.K_depth[0, 2]
                v = np.arange(size[0]) - self.K_depth[1, 2]
                fx = self.K_color[0, 0] / self.K_depth[0, 0] * u + self.K_color[0, 2]
                fy = self.K_color[1, 1] / self.K_depth[1, 1] * v + self.K_color[1, 2]
                mx = np.broadcast_to(fx[None, :].astype(np.float32), size).copy()
                my = np.broadcast_to(fy[:, None].astype(np.float32), size).copy()
                rgb = cv2.remap(rgb, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT)
        for name, m in list(labels.items()):
            if m.shape == size:
                continue
            src_K = self.K_depth if m.shape == raw.shape else self.K_color
            if m.shape not in (raw.shape, color_shape):
                raise CaptureError(
                    f"{lpaths[name][1]} is {m.shape[1]}x{m.shape[0]}, neither the colour nor the "
                    "depth size",
                    lpaths[name][0],
                    i,
                )
            cols, rows = self._map(m.shape, size, src_K, K)
            labels[name] = apply_map(m, cols, rows)
        return Frame(
            index=i,
            rgb=rgb,
            depth=np.ascontiguousarray(depth),
            K=K.copy(),
            pose=pose,
            labels=labels,
            source=str(dpath),
        )


def _detect(path: Path) -> bool:
    return (
        path.is_dir()
        and (path / "color").is_dir()
        and (path / "depth").is_dir()
        and (path / "intrinsic").is_dir()
    )


register(
    FormatSpec(
        name="scannet",
        reader=ScanNetCapture,
        detect=_detect,
        description="ScanNet export (color/, depth/ mm, pose/, intrinsic/, label-filt/)",
    )
)
