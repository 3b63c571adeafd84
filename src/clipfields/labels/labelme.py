"""LabelMe polygon annotations (``labelme`` JSON, one file per annotated image).

A JSON file in the folder belongs to the frame whose index is the last number in its file
name (``frame-000012.json``, ``000012.color.json``, ``12.json``), or, failing that, in its
``imagePath``. Shapes: ``polygon`` (filled), ``rectangle`` (two corners), ``circle`` (centre
and a point on the rim); other shape types (lines, points) carry no area and are skipped with
a warning. ``group_id`` becomes the instance id. Only the annotated frames are labelled when
the user does not choose label frames.
"""

from __future__ import annotations

import json
import math
import re
from pathlib import Path

import cv2
import numpy as np

from clipfields.errors import CaptureError, ClipFieldsError
from clipfields.frame import Frame
from clipfields.labels.base import LabelInstance, LabelSource, warn_label

_NUM = re.compile(r"(\d+)")


def _frame_number(name: str) -> int | None:
    nums = _NUM.findall(Path(name).name)
    return int(nums[-1]) if nums else None


class LabelMeSource(LabelSource):
    """Masks rasterised from LabelMe JSON files in ``folder`` (see module docstring).

    Attributes:
        files: ``{frame index: json path}``.
    """

    name = "labelme"

    def __init__(self, folder, capture=None, vocabulary=None):
        super().__init__()
        self.folder = Path(folder)
        if not self.folder.is_dir():
            raise ClipFieldsError(f"{self.folder}: LabelMe folder not found")
        self.allowed = vocabulary
        self.files: dict[int, Path] = {}
        for p in sorted(self.folder.glob("*.json")):
            idx = _frame_number(p.stem)
            if idx is None:
                data = self._load(p)
                idx = _frame_number(str(data.get("imagePath", "")))
            if idx is None:
                raise ClipFieldsError(
                    f"{p}: cannot tell which frame this LabelMe file belongs to (no number in "
                    "its name or imagePath)"
                )
            if idx in self.files:
                raise ClipFieldsError(f"{p}: frame {idx} is already annotated by {self.files[idx]}")
            self.files[idx] = p
        if not self.files:
            raise ClipFieldsError(f"{self.folder}: no LabelMe .json files")
        self.name = f"labelme:{self.folder}"

    @property
    def frames(self) -> list[int]:
        """Frame indices that have an annotation file."""
        return sorted(self.files)

    def describe(self) -> dict:
        return {"name": "labelme", "folder": str(self.folder), "frames": self.frames}

    @staticmethod
    def _load(p: Path) -> dict:
        try:
            data = json.loads(p.read_text(encoding="utf-8"))
        except (json.JSONDecodeError, UnicodeDecodeError) as e:
            raise ClipFieldsError(f"{p}: malformed LabelMe JSON ({e})") from None
        if not isinstance(data, dict):
            raise ClipFieldsError(f"{p}: malformed LabelMe JSON (top level is not an object)")
        return data

    def __call__(self, frame: Frame) -> list[LabelInstance]:
        p = self.files.get(frame.index)
        if p is None:
            return []
        data = self._load(p)
        h, w = frame.height, frame.width

        def fail(msg):
            raise CaptureError(msg, p, frame.index)

        ih, iw = data.get("imageHeight"), data.get("imageWidth")
        for key, v in (("imageHeight", ih), ("imageWidth", iw)):
            if v is not None and (isinstance(v, bool) or not isinstance(v, int | float)
                                  or not math.isfinite(v)):  # fmt: skip
                fail(f"malformed LabelMe JSON: '{key}' must be a number, got {v!r}")
        if ih is not None and iw is not None and (int(ih), int(iw)) != (h, w):
            fail(f"annotation is for a {iw}x{ih} image, the frame is {w}x{h}")
        shapes = data.get("shapes")
        if not isinstance(shapes, list):
            fail("malformed LabelMe JSON: 'shapes' must be a list")
        out = []
        for k, s in enumerate(shapes):
            if not isinstance(s, dict) or "label" not in s or "points" not in s:
                fail(f"malformed LabelMe JSON: shape {k} needs 'label' and 'points'")
            label = str(s["label"]).strip()
            if not label:
                fail(f"shape {k} has an empty label")
            if self.allowed is not None and label not in self.allowed:
                fail(
                    f"shape {k}: label {label!r} is not in the vocabulary given "
                    "(BuildConfig.vocabulary); add it there or drop that vocabulary"
                )
            try:
                pts = np.asarray(s["points"], dtype=np.float64).reshape(-1, 2)
            except (TypeError, ValueError):
                fail(f"malformed LabelMe JSON: shape {k} points are not [[x, y], ...]")
            if not np.all(np.isfinite(pts)):
                fail(f"shape {k} has non-finite points")
            kind = s.get("shape_type") or "polygon"
            mask = np.zeros((h, w), np.uint8)
            if kind == "polygon" and len(pts) >= 3:
                cv2.fillPoly(mask, [np.rint(pts).astype(np.int32)], 1)
            elif kind == "rectangle" and len(pts) == 2:
                (x0, y0), (x1, y1) = np.rint(pts.min(0)), np.rint(pts.max(0))
                cv2.rectangle(mask, (int(x0), int(y0)), (int(x1), int(y1)), 1, thickness=-1)
            elif kind == "circle" and len(pts) == 2:
                r = int(round(float(np.linalg.norm(pts[1] - pts[0]))))
                cv2.circle(mask, tuple(int(v) for v in np.rint(pts[0])), r, 1, thickness=-1)
            else:
                warn_label(f"shape {k} ({kind}, {len(pts)} points) has no area; skipped", frame, p)
                continue
            if (
                pts[:, 0].max() < 0
                or pts[:, 1].max() < 0
                or pts[:, 0].min() >= w
                or (pts[:, 1].min() >= h)
            ):
                fail(f"shape {k} ({label!r}) lies outside the {w}x{h} image")
            gid = s.get("group_id")
            out.append(
                LabelInstance(
                    label=label,
                    mask=mask.astype(bool),
                    confidence=1.0,
                    instance_id=None if gid is None else int(gid),
                )
            )
        return out
