"""Label sources that read per-pixel maps a capture carries: ground truth and score maps."""

from __future__ import annotations

import numpy as np

from clipfields.errors import CaptureError, ClipFieldsError
from clipfields.frame import Frame
from clipfields.labels.base import LabelInstance, LabelSource, warn_label

#: Default name of the everything-else class (ground-truth id 0, pixels no detection claims).
DEFAULT_BACKGROUND = "background"


def check_background(name) -> str | None:
    """A background class name, stripped, or None (no background class); raises
    :class:`ClipFieldsError` for an empty or non-string name."""

    if name is None:
        return None
    if not isinstance(name, str) or not name.strip():
        raise ClipFieldsError(
            f"the background class needs a non-empty name (BuildConfig.background), got {name!r}"
        )
    return name.strip()


def _check_vocab(label: str, vocabulary, frame: Frame, what: str):
    if vocabulary is not None and label not in vocabulary:
        raise CaptureError(
            f"{what} label {label!r} is not in the vocabulary given (BuildConfig.vocabulary, "
            f"{len(vocabulary)} names); add it there or drop that vocabulary",
            frame.source or None,
            frame.index,
        )


class GroundTruthSource(LabelSource):
    """Masks from ``Frame.labels["semantic"]`` (ids into ``capture.label_names``, 0 =
    background) and, when present, ``Frame.labels["instance"]`` (0 = none).

    One :class:`LabelInstance` per (semantic id, instance id) pair present in the frame, with
    confidence 1. Without an instance map the instance id is None.

    Id 0 (what is not one of the capture's objects: shelf, walls...) is kept as a class named
    ``background`` (default ``"background"``; ``background="NAME"`` renames it, None drops id 0
    as before), with no instance id. A capture that gives id 0 no name (``label_names[0] ==
    ""``, e.g. ScanNet's "unannotated") has nothing to keep: id 0 stays unlabelled there. The
    capture's own structural classes (ScanNet's wall, floor...) are ordinary non-zero ids and
    are kept under their names.
    """

    name = "gt"
    needs_frame_labels = True

    def __init__(self, capture, vocabulary=None, background: str | None = DEFAULT_BACKGROUND):
        super().__init__()
        self.background = check_background(background)
        self.label_names = list(getattr(capture, "label_names", []) or [])
        if not self.label_names:
            where = getattr(capture, "path", None)
            raise CaptureError(
                "this capture has no ground-truth label names; the label source gt "
                "(BuildConfig.labels) needs a format with semantic label images (e.g. APC segm/)",
                where,
            )
        self.allowed = vocabulary
        if self.background is not None and not self.label_names[0]:
            self.background = None  # id 0 means "not annotated" in this capture

    def describe(self) -> dict:
        return {"name": self.name, "background": self.background}

    def _name(self, i: int) -> str:
        return self.background if i == 0 else self.label_names[i]

    def __call__(self, frame: Frame) -> list[LabelInstance]:
        sem = frame.labels.get("semantic")
        if sem is None:
            raise CaptureError(
                "no ground-truth label image for this frame (BuildConfig.labels gt)",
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
        if self.background is None:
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
            name = self._name(i)
            if i != 0:
                _check_vocab(name, self.allowed, frame, "ground-truth")
            m = sem == i
            if inst is None or i == 0:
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
    itself as the per-pixel confidence.

    The pixels no class claims (none above its threshold) are the ``background`` class (None:
    left unlabelled), with confidence ``1 - max`` of the class maps there, the same rule the
    evaluation's FCN baseline uses.
    """

    name = "scores"
    needs_frame_labels = True
    default_threshold = 0.5

    def __init__(self, capture, vocabulary=None, background: str | None = DEFAULT_BACKGROUND):
        super().__init__()
        self.background = check_background(background)
        self.score_names = list(getattr(capture, "score_names", []) or [])
        if not self.score_names:
            raise CaptureError(
                "this capture has no per-class confidence maps; the label source scores "
                "(BuildConfig.labels) needs a format with score maps (e.g. APC masks/)",
                getattr(capture, "path", None),
            )
        self.thresholds = dict(getattr(capture, "score_thresholds", {}) or {})
        self.allowed = vocabulary
        self._warned: set[str] = set()

    def describe(self) -> dict:
        return {
            "name": self.name,
            "thresholds": {n: self._thr(n) for n in self.score_names},
            "background": self.background,
        }

    def _thr(self, name: str) -> float:
        return float(self.thresholds.get(name, self.default_threshold))

    def __call__(self, frame: Frame) -> list[LabelInstance]:
        scores = frame.labels.get("scores")
        if scores is None:
            raise CaptureError(
                "no confidence maps for this frame (BuildConfig.labels scores)",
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
        claimed = np.zeros(scores.shape[1:], bool)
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
            claimed |= m
            if not m.any():
                continue
            out.append(LabelInstance(label=name, mask=m, confidence=s))
        if self.background is not None:
            finite = np.isfinite(scores).all(axis=0)
            rest = ~claimed & finite
            if rest.any():
                conf = 1.0 - np.where(finite, scores, 0.0).max(axis=0)
                out.append(
                    LabelInstance(
                        label=self.background, mask=rest, confidence=conf.astype(np.float32)
                    )
                )
        return out
