"""Amazon Picking Challenge 2016 scenes (``andyzeng/apc-vision-toolbox`` layout).

Files: ``cam.info.txt`` (objects, colour intrinsics, per-frame camera-to-world poses),
``frame-NNNNNN.color.png``, ``frame-NNNNNN.depth.png`` (registered to colour; 0.1 mm units with
the 16 bits rotated right by 3: ``v = (raw >> 3) | (raw << 13)``, ``depth_m = v / 10000``),
``segm/frame-NNNNNN.segm.png`` (ground truth: 0 background, else ``6 * k`` with k the 1-based
index into :data:`APC_OBJECTS`), ``masks/frame-NNNNNN.OBJECT.mask.png`` (FCN confidence,
``value / 65535``) and ``masks/OBJECT.thresh.txt``.

With ``load_labels``: ``Frame.labels["semantic"]`` holds ids into ``label_names`` (which is
``["background"] + APC_OBJECTS``) and ``Frame.labels["scores"]`` the FCN maps ``[C,H,W]`` over
``score_names`` (the scene's objects).
"""

from __future__ import annotations

import json
import re
from pathlib import Path

import numpy as np

from clipfields.errors import CaptureError
from clipfields.frame import Frame
from clipfields.io import FormatSpec, register
from clipfields.io.base import Capture, read_image, read_png16

APC_OBJECTS = (
    "barkely_hide_bones cherokee_easy_tee_shirt clorox_utility_brush cloud_b_plush_bear "
    "command_hooks cool_shot_glue_sticks crayola_24_ct creativity_chenille_stems "
    "dasani_water_bottle dove_beauty_bar dr_browns_bottle_brush easter_turtle_sippy_cup "
    "elmers_washable_no_run_school_glue expo_dry_erase_board_eraser fiskars_scissors_red "
    "fitness_gear_3lb_dumbbell folgers_classic_roast_coffee hanes_tube_socks i_am_a_bunny_book "
    "jane_eyre_dvd kleenex_paper_towels kleenex_tissue_box kyjen_squeakin_eggs_plush_puppies "
    "laugh_out_loud_joke_book oral_b_toothbrush_green oral_b_toothbrush_red "
    "peva_shower_curtain_liner platinum_pets_dog_bowl rawlings_baseball rolodex_jumbo_pencil_cup "
    "safety_first_outlet_plugs scotch_bubble_mailer scotch_duct_tape soft_white_lightbulb "
    "staples_index_cards ticonderoga_12_pencils up_glucose_bottle womens_knit_gloves "
    "woods_extension_cord"
).split()
assert len(APC_OBJECTS) == 39

_NUM = re.compile(r"^[\s\d.eE+-]+$")


def parse_cam_info(path: Path) -> dict:
    """Parse ``cam.info.txt`` into objects, intrinsics and poses (see module docstring).

    Returns:
        dict with ``objects`` (list of str), ``K_color`` ``[3,3]``, ``K_depth`` ``[3,3]``,
        ``depth_to_color`` ``[4,4]``, ``bin_to_world`` ``[4,4]``, ``poses`` ``[F,4,4]``.
    """
    if not path.is_file():
        raise CaptureError("cam.info.txt is missing", path)
    objects = None
    blocks: list[list[list[float]]] = []
    current: list[list[float]] = []
    for lineno, line in enumerate(path.read_text().splitlines(), 1):
        s = line.strip()
        if s.startswith("#"):
            if current:
                blocks.append(current)
                current = []
            if s.lower().startswith("# objects:"):
                try:
                    objects = json.loads(s.split(":", 1)[1])
                except json.JSONDecodeError as e:
                    raise CaptureError(f"line {lineno}: bad objects list ({e})", path) from None
            continue
        if not s:
            continue
        if not _NUM.match(s):
            raise CaptureError(f"line {lineno}: expected numbers, got {s[:40]!r}", path)
        current.append([float(x) for x in s.split()])
    if current:
        blocks.append(current)
    mats = []
    for b in blocks:
        try:
            mats.append(np.array(b, dtype=np.float64))
        except ValueError:
            raise CaptureError("a matrix has rows of different lengths", path) from None
    if objects is None:
        raise CaptureError("no '# Objects:' line", path)
    if len(mats) < 5:
        raise CaptureError(f"expected >= 5 matrices (4 calibration + poses), got {len(mats)}", path)
    shapes = [(3, 3), (3, 3), (4, 4), (4, 4)]
    for j, (m, s) in enumerate(zip(mats[:4], shapes, strict=True)):
        if m.shape != s:
            raise CaptureError(f"matrix {j + 1} has shape {m.shape}, expected {s}", path)
    poses = mats[4:]
    for j, m in enumerate(poses):
        if m.shape != (4, 4):
            raise CaptureError(f"pose has shape {m.shape}, expected (4, 4)", path, j)
    return {
        "objects": list(objects),
        "K_color": mats[0],
        "K_depth": mats[1],
        "depth_to_color": mats[2],
        "bin_to_world": mats[3],
        "poses": np.stack(poses),
    }


def decode_depth(raw: np.ndarray) -> np.ndarray:
    """APC depth PNG (uint16, bits rotated right by 3, 0.1 mm) -> ``[H,W] float32`` metres."""
    raw = raw.astype(np.uint16)
    v = (raw >> np.uint16(3)) | (raw << np.uint16(13))
    return v.astype(np.float32) / np.float32(10000.0)


class APCCapture(Capture):
    """Reader for APC 2016 shelf/tote scenes (see module docstring)."""

    def __init__(self, path, options=None):
        super().__init__(path, options)
        info = parse_cam_info(self.path / "cam.info.txt")
        self.info = info
        self.objects: list[str] = info["objects"]
        unknown = [o for o in self.objects if o not in APC_OBJECTS]
        if unknown:
            raise CaptureError(f"unknown APC objects {unknown}", self.path / "cam.info.txt")
        self.label_names = ["background", *APC_OBJECTS]
        self.score_names = list(self.objects)
        for o in self.objects:
            t = self.path / "masks" / f"{o}.thresh.txt"
            if t.is_file():
                try:
                    self.score_thresholds[o] = float(t.read_text().split()[0])
                except (ValueError, IndexError):
                    raise CaptureError("threshold file is not a number", t) from None
        n_colour = len(list(self.path.glob("frame-*.color.png")))
        n_poses = len(info["poses"])
        if n_colour != n_poses and not self.options.skip_bad_frames:
            raise CaptureError(
                f"cam.info.txt has {n_poses} poses but the folder has {n_colour} colour images",
                self.path,
            )
        self._n = n_poses

    def _num_frames(self) -> int:
        return self._n

    def _read(self, i: int) -> Frame:
        stem = f"frame-{i:06d}"
        rgb = read_image(self.path / f"{stem}.color.png", i)
        dpath = self.path / f"{stem}.depth.png"
        depth = decode_depth(read_png16(dpath, i))
        if depth.shape != rgb.shape[:2]:
            raise CaptureError(
                f"depth size {depth.shape[::-1]} differs from colour size {rgb.shape[1::-1]}",
                dpath,
                i,
            )
        frame = Frame(
            index=i,
            rgb=rgb,
            depth=depth,
            K=self.info["K_color"].copy(),
            pose=self.info["poses"][i].copy(),
            source=str(dpath),
        )
        if self.options.load_labels:
            frame.labels = self._labels(i, depth.shape)
        return frame

    def _labels(self, i: int, shape) -> dict[str, np.ndarray]:
        stem = f"frame-{i:06d}"
        out: dict[str, np.ndarray] = {}
        spath = self.path / "segm" / f"{stem}.segm.png"
        if spath.is_file():
            segm = read_png16(spath, i, "segmentation mask").astype(np.int32)
            bad = (segm % 6 != 0) | (segm > 6 * len(APC_OBJECTS))
            if bad.any():
                vals = np.unique(segm[bad])[:5].tolist()
                raise CaptureError(f"segmentation values {vals} are not 6*k, k in 1..39", spath, i)
            out["semantic"] = segm // 6
        scores = []
        for o in self.score_names:
            mpath = self.path / "masks" / f"{stem}.{o}.mask.png"
            if not mpath.is_file():
                break
            scores.append(read_png16(mpath, i, "confidence map").astype(np.float32) / 65535.0)
        if scores and len(scores) == len(self.score_names):
            out["scores"] = np.stack(scores)
        return out


def _detect(path: Path) -> bool:
    return path.is_dir() and (path / "cam.info.txt").is_file()


register(
    FormatSpec(
        name="apc",
        reader=APCCapture,
        detect=_detect,
        description="APC 2016 scene (cam.info.txt, frame-*.color/depth.png, segm/, masks/)",
    )
)
