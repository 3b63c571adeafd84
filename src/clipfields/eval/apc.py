"""The APC shelf sample scene as the demo and the query evaluation use it.

Its label and held-out frames, the field and training that ``python -m clipfields.eval.queries
--select`` chose for the demo (on the *validation* frames, neither label nor held-out, and the
calibration queries; docs/results.md), and the held-out segmentation score
(:func:`heldout_scores`). :mod:`clipfields.demo` runs the pipeline with these;
:mod:`clipfields.eval.queries` evaluates and selects them.
"""

from __future__ import annotations

import time

import numpy as np

from clipfields.errors import ClipFieldsError
from clipfields.field import FieldConfig, HashGridConfig

SCENE = "apc-shelf-scene-0000"
LABEL_FRAMES = [0, 5, 10]
HELDOUT_FRAMES = [2, 7, 12]
#: The demo's training (chosen by ``python -m clipfields.eval.queries --select`` on the
#: validation frames and calibration queries; see the module docstring).
DEMO_TRAIN = {"grid": "compact", "lr": 1e-3, "steps": 150, "batch": 2048}


def demo_field_config(clip_dim: int | None, text_dim: int):
    """The demo's compact field: 6 levels x 2 features, 2**14 rows, 64-wide heads.

    It is the ``"compact"`` candidate of ``python -m clipfields.eval.queries --select``; with
    :data:`DEMO_TRAIN` it scored best on the validation frames (docs/results.md). The paper's
    config is ``clipfields train``'s default.
    """
    grid = HashGridConfig(levels=6, features=2, log2_table_size=14, base_resolution=16,
                          per_level_scale=1.6)  # fmt: skip
    return FieldConfig(grid=grid, hidden=64, text_dim=text_dim, clip_dim=clip_dim)


# ----------------------------------------------------------------------------- ground truth


def heldout_scores(mem, capture, frames, run_vocab=None, background: str | None = None) -> dict:
    """Segment ``frames`` and compare with ground truth on every pixel with depth.

    The classes are the run's vocabulary (``run_vocab``, default ``mem.vocabulary``); the
    ground truth's id 0 counts as the run's background class (``background``, default the
    memory's), so the shelf is scored too. A pixel with depth that the memory leaves unlabelled
    counts as wrong; ground-truth objects the vocabulary lacks are counted in ``unscored``.

    Returns:
        ``{"miou", "pixel_accuracy", "per_class_iou": {name: iou}, "frames", "pixels",
        "unscored", "seconds_per_view", "_segs"}``.
    """
    vocab = list(run_vocab if run_vocab is not None else mem.vocabulary)
    if background is None:
        background = mem.background[0] if getattr(mem, "background", None) else None
    if background is None or background not in vocab:
        raise ClipFieldsError(
            "the run has no background class, so pixels that are no object cannot be scored; "
            "label it with a background (BuildConfig.background)"
        )
    names = capture.label_names
    lut = np.full(len(names), -1, np.int64)
    for i, n in enumerate(names):
        key = background if i == 0 else n
        if key in vocab:
            lut[i] = vocab.index(key)
    C = len(vocab)
    conf = np.zeros((C, C + 1), np.int64)  # column C: no label
    unscored = 0
    secs = []
    segs = {}
    for i in frames:
        f = capture.read(i)
        t0 = time.perf_counter()
        seg = mem.segment(f.depth, f.pose, f.K)
        secs.append(time.perf_counter() - t0)
        segs[i] = (seg, f)
        gt = lut[f.labels["semantic"]]
        has = f.depth > 0
        unscored += int((has & (gt < 0)).sum())
        valid = has & (gt >= 0)
        pred = np.where(seg.labels >= 0, seg.labels, C)[valid]
        np.add.at(conf, (gt[valid], pred), 1)
    tp = np.diag(conf[:, :C]).astype(np.float64)
    union = conf.sum(1) + conf[:, :C].sum(0) - tp
    present = union > 0
    iou = np.where(present, tp / np.maximum(union, 1), np.nan)
    total = int(conf.sum())
    return {
        "miou": float(np.nanmean(iou)) if present.any() else float("nan"),
        "pixel_accuracy": float(tp.sum() / max(total, 1)),
        "per_class_iou": {n: (None if np.isnan(v) else float(v)) for n, v in zip(vocab, iou,
                                                                                  strict=True)},
        "frames": list(frames),
        "pixels": total,
        "unscored": unscored,
        "seconds_per_view": float(np.median(secs)) if secs else float("nan"),
        "_segs": segs,
    }  # fmt: skip
