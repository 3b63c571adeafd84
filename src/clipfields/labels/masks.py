"""Label sources that read per-pixel maps a capture carries: ground truth and score maps."""

from __future__ import annotations

import numpy as np

from clipfields.errors import CaptureError
from clipfields.frame import Frame
from clipfields.labels import LabelInstance, LabelSource, warn_label


def _check_vocab(label: str, vocabulary, frame: Frame, what: str):
    if vocabulary is not None and label not in vocabulary:
        raise CaptureError(
            f"{what} label {label!r} is not in the vocabulary given with --vocab "
            f"({len(vocabulary)} names); add it there or drop --vocab",
            frame.source or None,
            frame.index,
        )


class GroundTruthSource(LabelSource):
    """Masks from ``Frame.labels["semantic"]`` (ids into ``capture.label_names``, 0 =
    background) and, when present, ``Frame.labels["instance"]`` (0 = none).

    One :class:`LabelInstance` per (semantic id, instance id) pair present in the frame, with
    confidence 1. Without an instance map the instance id is None.
    """

    name = "gt"
    needs_frame_labels = True

    def __init__(self, capture, vocabulary=None):
        super().__init__()
        self.label_names = list(getattr(capture, "label_names", []) or [])
        if not self.label_names:
            where = getattr(capture, "path", None)
            raise CaptureError(
                "this capture has no ground-truth label names; --labels gt needs a format with "
                "semantic label images (e.g. APC segm/)",
                where,
            )
        self.allowed = vocabulary

    def __call__(self, frame: Frame) -> list[LabelInstance]:
        sem = frame.labels.get("semantic")
        if sem is None:
            raise CaptureError(
                "no ground-truth label image for this frame (--labels gt)",
                frame.source or None,
                frame.index,
            )
        sem = np.asarray(sem)
        if sem.shape != (frame.height, frame.width):
            raise CaptureError(
                f"label image has size {sem.shape[::-1]}, frame is {(frame.width, frame.height)}",
                frame.source or None,
                frame.index,
            )
        inst = frame.labels.get("instance")
        ids = np.unique(sem)
        ids = ids[ids != 0]
        bad = ids[(ids < 0) | (ids >= len(self.label_names))]
        if len(bad):
            raise CaptureError(
                f"label ids {bad[:5].tolist()} are unknown (the capture names "
                f"{len(self.label_names)} labels, ids 0..{len(self.label_names) - 1})",
                frame.source or None,
                frame.index,
            )
        out = []
        for i in ids.tolist():
            name = self.label_names[i]
            _check_vocab(name, self.allowed, frame, "ground-truth")
            m = sem == i
            if inst is None:
                out.append(LabelInstance(label=name, mask=m, confidence=1.0))
                continue
            for j in np.unique(inst[m]).tolist():
                mj = m & (inst == j)
                out.append(
                    LabelInstance(
                        label=name, mask=mj, confidence=1.0, instance_id=None if j == 0 else int(j)
                    )
                )
        return out


class ScoreMapSource(LabelSource):
    """Per-class confidence maps ``Frame.labels["scores"]`` ``[C,H,W]`` over
    ``capture.score_names``: the pixels above the class's threshold
    (``capture.score_thresholds``, 0.5 with one warning when a class has none), with the map
    itself as the per-pixel confidence."""

    name = "scores"
    needs_frame_labels = True
    default_threshold = 0.5

    def __init__(self, capture, vocabulary=None):
        super().__init__()
        self.score_names = list(getattr(capture, "score_names", []) or [])
        if not self.score_names:
            raise CaptureError(
                "this capture has no per-class confidence maps; --labels scores needs a format "
                "with score maps (e.g. APC masks/)",
                getattr(capture, "path", None),
            )
        self.thresholds = dict(getattr(capture, "score_thresholds", {}) or {})
        self.allowed = vocabulary
        self._warned: set[str] = set()

    def describe(self) -> dict:
        return {"name": self.name, "thresholds": {n: self._thr(n) for n in self.score_names}}

    def _thr(self, name: str) -> float:
        return float(self.thresholds.get(name, self.default_threshold))

    def __call__(self, frame: Frame) -> list[LabelInstance]:
        scores = frame.labels.get("scores")
        if scores is None:
            raise CaptureError(
                "no confidence maps for this frame (--labels scores)",
                frame.source or None,
                frame.index,
            )
        if scores.shape[0] != len(self.score_names):
            raise CaptureError(
                f"{scores.shape[0]} confidence maps, the capture names {len(self.score_names)}",
                frame.source or None,
                frame.index,
            )
        out = []
        for c, name in enumerate(self.score_names):
            _check_vocab(name, self.allowed, frame, "score-map")
            if name not in self.thresholds and name not in self._warned:
                self._warned.add(name)
                warn_label(
                    f"no threshold for class {name!r}; using {self.default_threshold}", frame
                )
            s = scores[c]
            nbad = int(np.count_nonzero(~np.isfinite(s)))
            if nbad:
                warn_label(f"class {name!r}: {nbad} NaN/inf confidence pixels ignored", frame)
            m = s > self._thr(name)  # NaN compares False: never kept
            if not m.any():
                continue
            out.append(LabelInstance(label=name, mask=m, confidence=s))
        return out
