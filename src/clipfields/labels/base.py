"""The label sources' shared types: :class:`LabelInstance`, :class:`LabelSource`, the label
warnings and :func:`check_instance` (what the builder checks of every region). The sources
(:mod:`~clipfields.labels.masks`, :mod:`~clipfields.labels.labelme`,
:mod:`~clipfields.labels.detectors`, :mod:`~clipfields.labels.detic`) import these;
:mod:`clipfields.labels` re-exports them with :func:`~clipfields.labels.make_source`."""

from __future__ import annotations

import warnings
from dataclasses import dataclass

import numpy as np

from clipfields.errors import CaptureError
from clipfields.frame import Frame

SOURCES = ("gt", "labelme:DIR", "scores", "owlv2", "owlvit", "grounding-dino", "detic")


class LabelWarning(UserWarning):
    """A problem in one frame's labels that was skipped (named frame and file)."""


@dataclass
class LabelInstance:
    """One labelled region of one frame.

    Attributes:
        label: the label's name (a vocabulary entry).
        mask: ``[H,W] bool`` pixels of the region at the frame's RGB resolution, or None when
            only ``box`` is known (the builder then applies the depth-aware box mask).
        box: ``[4] float`` ``(x0, y0, x1, y1)`` pixels, or None (derived from the mask).
        confidence: a float in [0,1] for the whole region or an ``[H,W] float32`` map in [0,1]
            (read where ``mask`` is True).
        region_embedding: optional ``[Dc] float32`` embedding of the region (e.g. a detector's
            own image embedding); the builder's CLIP crop embedding is used otherwise.
        instance_id: optional id of the physical object instance (consistent across frames
            only when the source says so, e.g. ground-truth instance maps); None = unknown.
    """

    label: str
    mask: np.ndarray | None = None
    box: np.ndarray | None = None
    confidence: float | np.ndarray = 1.0
    region_embedding: np.ndarray | None = None
    instance_id: int | None = None

    def bbox(self) -> np.ndarray:
        """``[4] float64`` xyxy box: ``box`` if set, else the mask's bounding box (inclusive
        pixel extents + 1, so a one-pixel mask at (u, v) gives ``(u, v, u+1, v+1)``)."""
        if self.box is not None:
            return np.asarray(self.box, dtype=np.float64)
        ys, xs = np.nonzero(self.mask)
        return np.array([xs.min(), ys.min(), xs.max() + 1, ys.max() + 1], dtype=np.float64)


class LabelSource:
    """Base class: ``source(frame) -> list[LabelInstance]``.

    Attributes:
        name: the CLI spelling (``"gt"``, ``"labelme:/path"``...).
        needs_frame_labels: the source reads ``Frame.labels`` (the builder then opens the
            capture with ``load_labels=True`` for the labelled frames).
        vocabulary: the labels the source can produce, when known in advance (detectors'
            prompts); None when discovered from the data.
        model_seconds: accumulated time spent in neural models (for the build summary).
    """

    name = "base"
    needs_frame_labels = False

    def __init__(self):
        self.vocabulary: list[str] | None = None
        self.model_seconds = 0.0

    def __call__(self, frame: Frame) -> list[LabelInstance]:
        raise NotImplementedError

    def describe(self) -> dict:
        """JSON-able description recorded in the dataset's ``meta.json``."""
        return {"name": self.name}


def warn_label(problem: str, frame: Frame | int, path=None) -> None:
    """Emit one :class:`LabelWarning` naming the file and frame."""
    idx = frame.index if isinstance(frame, Frame) else frame
    src = path if path is not None else (frame.source if isinstance(frame, Frame) else None)
    warnings.warn(str(CaptureError(problem, src or None, idx)), LabelWarning, stacklevel=3)


def check_instance(inst: LabelInstance, frame: Frame, origin: str | None = None):
    """Validate one instance against its frame; returns it (possibly cleaned) or None to skip.

    Errors (:class:`CaptureError` naming the file and frame): a mask or confidence map whose
    size differs from the frame, a non-finite or out-of-range scalar confidence, a box that is
    not 4 finite numbers, no mask and no box. Warnings (the instance is skipped): an empty mask,
    a box outside the image. NaN pixels of a confidence map are dropped with a warning.
    """
    where = origin or frame.source or None
    h, w = frame.height, frame.width

    def fail(msg):
        raise CaptureError(f"label {inst.label!r}: {msg}", where, frame.index)

    if not isinstance(inst.label, str) or not inst.label.strip():
        fail("label name must be a non-empty string")
    if inst.mask is None and inst.box is None:
        fail("has neither a mask nor a box")
    if inst.box is not None:
        b = np.asarray(inst.box, dtype=np.float64).reshape(-1)
        if b.shape != (4,) or not np.all(np.isfinite(b)):
            fail(f"box must be 4 finite numbers (x0, y0, x1, y1), got {b.tolist()}")
        b = np.array([max(b[0], 0), max(b[1], 0), min(b[2], w), min(b[3], h)])
        if b[2] <= b[0] or b[3] <= b[1]:
            warn_label(f"label {inst.label!r}: box lies outside the image, skipped", frame, where)
            return None
        inst.box = b
    if inst.mask is not None:
        m = np.asarray(inst.mask)
        if m.shape != (h, w):
            fail(f"mask has size {m.shape[::-1]}, frame is {(w, h)}")
        inst.mask = m.astype(bool, copy=False)
    c = inst.confidence
    if isinstance(c, np.ndarray) and c.ndim > 0:
        if c.shape != (h, w):
            fail(f"confidence map has size {c.shape[::-1]}, frame is {(w, h)}")
        bad = ~np.isfinite(c)
        if inst.mask is not None and bad.any():
            nbad = int((bad & inst.mask).sum())
            if nbad:
                warn_label(
                    f"label {inst.label!r}: {nbad} NaN/inf confidence pixels dropped", frame, where
                )
                inst.mask = inst.mask & ~bad
        inst.confidence = np.clip(np.nan_to_num(c, nan=0.0), 0.0, 1.0).astype(np.float32)
    else:
        c = float(c)
        if not np.isfinite(c) or not 0.0 <= c <= 1.0:
            fail(f"confidence must be a finite number in [0, 1], got {c}")
        inst.confidence = c
    if inst.mask is not None and not inst.mask.any():
        warn_label(f"label {inst.label!r}: empty mask, skipped", frame, where)
        return None
    return inst
