"""Segmentation metrics: confusion-matrix IoU, per-pixel average precision, COCO mask AP.

All functions take per-pixel maps of held-out views. Conventions:

- labels are small non-negative integers ``0..C-1`` (0 = background in clipfields);
- ``ignore_index`` (default ``-1``) in the ground truth marks pixels that are never scored;
  pixels without depth are passed as ignore by the harness (:mod:`experiments`);
- classes that never occur in the ground truth *and* are never predicted have no IoU (NaN) and
  are left out of the mean; a class that is predicted but absent from the ground truth has IoU 0.

Instance AP follows the COCO definition (``pycocotools.cocoeval.COCOeval``, ``iouType="segm"``,
area range "all", at most 100 detections per image): IoU thresholds ``.50:.05:.95``,
101-point interpolated precision over recall ``0:.01:1``, per-category AP averaged over the
categories that have ground truth.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

IGNORE = -1

#: COCO's IoU thresholds and recall sampling points.
COCO_IOU_THRESHOLDS = np.linspace(0.5, 0.95, 10)
COCO_RECALL_POINTS = np.linspace(0.0, 1.0, 101)


# --- a method's output ------------------------------------------------------------------


@dataclass
class Prediction:
    """A method's output for one view: ``labels [H,W]``, ``scores [C,H,W]``, optionally an
    instance map ``instances [H,W]`` (0 = none) with ``instance_scores [H,W]``, and optionally
    ``confidence [H,W]``: a per-pixel confidence that ranks the masks of a label map (the
    baselines' vote margin); None ranks them by the top class score."""

    labels: np.ndarray
    scores: np.ndarray
    instances: np.ndarray | None = None
    instance_scores: np.ndarray | None = None
    confidence: np.ndarray | None = None


# --- semantic segmentation ---------------------------------------------------------------


def confusion_matrix(
    pred: np.ndarray, gt: np.ndarray, num_classes: int, ignore_index: int = IGNORE
) -> np.ndarray:
    """``[C,C] int64`` confusion counts, rows = ground truth, columns = prediction.

    Pixels whose ground truth is ``ignore_index`` (or outside ``0..C-1``) are skipped; a
    prediction outside ``0..C-1`` on a scored pixel is an error (raises ValueError).
    """
    pred = np.asarray(pred).ravel()
    gt = np.asarray(gt).ravel()
    if pred.shape != gt.shape:
        raise ValueError(f"prediction has {pred.size} pixels, ground truth {gt.size}")
    keep = (gt != ignore_index) & (gt >= 0) & (gt < num_classes)
    p, g = pred[keep].astype(np.int64), gt[keep].astype(np.int64)
    if p.size and (p.min() < 0 or p.max() >= num_classes):
        raise ValueError(f"predicted labels must lie in 0..{num_classes - 1}")
    return np.bincount(g * num_classes + p, minlength=num_classes**2).reshape(
        num_classes, num_classes
    )


@dataclass
class SegmentationScores:
    """IoU-style scores from a confusion matrix.

    Attributes:
        iou: ``[C]`` per-class IoU (NaN where the class is neither in the ground truth nor
            predicted).
        miou: mean of the non-NaN entries of ``iou``.
        pixel_accuracy: correct / scored pixels.
        support: ``[C]`` ground-truth pixel count per class.
    """

    iou: np.ndarray
    miou: float
    pixel_accuracy: float
    support: np.ndarray


def segmentation_scores(conf: np.ndarray) -> SegmentationScores:
    """Per-class IoU, mIoU and pixel accuracy from a ``[C,C]`` confusion matrix."""
    conf = np.asarray(conf, dtype=np.float64)
    tp = np.diag(conf)
    union = conf.sum(0) + conf.sum(1) - tp
    with np.errstate(invalid="ignore", divide="ignore"):
        iou = np.where(union > 0, tp / np.where(union > 0, union, 1), np.nan)
    total = conf.sum()
    valid = ~np.isnan(iou)
    return SegmentationScores(
        iou=iou,
        miou=float(iou[valid].mean()) if valid.any() else float("nan"),
        pixel_accuracy=float(tp.sum() / total) if total > 0 else float("nan"),
        support=conf.sum(1).astype(np.int64),
    )


# --- per-pixel average precision ---------------------------------------------------------


def average_precision(scores: np.ndarray, positive: np.ndarray) -> float:
    """Average precision of a ranking, ``sum_n (R_n - R_{n-1}) P_n`` (no interpolation).

    Tied scores form one threshold (as in scikit-learn's ``average_precision_score``). NaN
    when there is no positive.
    """
    s = np.asarray(scores, dtype=np.float64).ravel()
    y = np.asarray(positive, dtype=bool).ravel()
    if s.shape != y.shape:
        raise ValueError("scores and labels differ in size")
    npos = int(y.sum())
    if npos == 0:
        return float("nan")
    order = np.argsort(-s, kind="mergesort")
    s, y = s[order], y[order]
    tp = np.cumsum(y)
    # last index of each run of equal scores = one threshold
    last = np.r_[np.flatnonzero(np.diff(s) != 0), s.size - 1]
    tp = tp[last].astype(np.float64)
    fp = (last + 1) - tp
    precision = tp / (tp + fp)
    recall = tp / npos
    dr = np.diff(np.r_[0.0, recall])
    return float((dr * precision).sum())


class PixelAPAccumulator:
    """Collects per-pixel class scores over views and computes per-class AP (and mAP).

    The ranking is over all scored pixels of all views together (one precision-recall curve
    per class). Scores are stored as float16 to keep memory small (ties from rounding are
    treated as ties, so the AP is that of the rounded scores).
    """

    def __init__(self, num_classes: int, ignore_index: int = IGNORE):
        self.num_classes = num_classes
        self.ignore_index = ignore_index
        self._scores: list[np.ndarray] = []
        self._gt: list[np.ndarray] = []

    def add(self, scores: np.ndarray, gt: np.ndarray) -> None:
        """Add one view: ``scores [C,H,W]`` (or ``[C,N]``), ``gt [H,W]`` (or ``[N]``)."""
        s = np.asarray(scores).reshape(self.num_classes, -1)
        g = np.asarray(gt).ravel()
        if s.shape[1] != g.size:
            raise ValueError("scores and ground truth differ in size")
        keep = (g != self.ignore_index) & (g >= 0) & (g < self.num_classes)
        self._scores.append(s[:, keep].astype(np.float16))
        self._gt.append(g[keep].astype(np.int16))

    def per_class(self) -> np.ndarray:
        """``[C]`` AP per class (NaN for classes absent from the ground truth)."""
        if not self._gt:
            return np.full(self.num_classes, np.nan)
        s = np.concatenate(self._scores, axis=1)
        g = np.concatenate(self._gt)
        return np.array([average_precision(s[c], g == c) for c in range(self.num_classes)])

    def mean(self) -> float:
        """mAP: mean of the per-class APs over classes present in the ground truth."""
        ap = self.per_class()
        return float(np.nanmean(ap)) if np.isfinite(ap).any() else float("nan")


# --- instance masks, COCO AP@[.5:.95] --------------------------------------------------


@dataclass
class Detection:
    """One predicted instance mask in one image.

    Attributes:
        image: image (view) id.
        category: class id.
        mask: ``[H,W] bool``.
        score: confidence (higher first).
    """

    image: int
    category: int
    mask: np.ndarray
    score: float


@dataclass
class GroundTruth:
    """One ground-truth instance mask in one image (``image``, ``category``, ``mask``)."""

    image: int
    category: int
    mask: np.ndarray


def mask_iou(a: list[np.ndarray], b: list[np.ndarray]) -> np.ndarray:
    """``[len(a), len(b)]`` IoU of boolean masks (0 where both are empty)."""
    if not a or not b:
        return np.zeros((len(a), len(b)))
    A = np.stack([m.ravel() for m in a]).astype(np.float64)
    B = np.stack([m.ravel() for m in b]).astype(np.float64)
    inter = A @ B.T
    union = A.sum(1)[:, None] + B.sum(1)[None, :] - inter
    return np.where(union > 0, inter / np.where(union > 0, union, 1), 0.0)


def coco_mask_ap(
    detections: list[Detection],
    ground_truth: list[GroundTruth],
    iou_thresholds: np.ndarray = COCO_IOU_THRESHOLDS,
    max_dets: int = 100,
    class_agnostic: bool = False,
) -> dict:
    """COCO mask AP, re-implemented from ``pycocotools.cocoeval`` (no crowd regions).

    Per image and category, detections (top ``max_dets`` per image and category by score) are matched
    greedily in descending score to the unmatched ground truth of highest IoU ``>= t``; the
    matches of all images are then ranked by score, precision is made monotone
    (non-increasing in recall) and sampled at the 101 recall points (0 past the last recall
    reached).

    Args:
        class_agnostic: treat every mask as one category (matches ignore the class).

    Returns:
        dict with ``ap`` (AP@[.5:.95], mean over categories with ground truth), ``ap50``,
        ``ap75``, ``per_category`` ``{category: AP@[.5:.95]}`` and ``per_threshold`` (list,
        mean over categories at each threshold). NaN values where nothing has ground truth.
    """
    if class_agnostic:
        detections = [Detection(d.image, 0, d.mask, d.score) for d in detections]
        ground_truth = [GroundTruth(g.image, 0, g.mask) for g in ground_truth]
    thr = np.asarray(iou_thresholds, dtype=np.float64)
    cats = sorted({g.category for g in ground_truth} | {d.category for d in detections})
    # keep only the top max_dets detections per image and category (COCO's evaluateImg)
    groups: dict[tuple[int, int], list[Detection]] = {}
    for d in detections:
        groups.setdefault((d.image, d.category), []).append(d)
    kept: list[Detection] = []
    for dets in groups.values():
        order = np.argsort([-d.score for d in dets], kind="mergesort")
        kept += [dets[i] for i in order[:max_dets]]

    ap = np.full((len(thr), len(cats)), np.nan)
    for ci, c in enumerate(cats):
        gts_c = [g for g in ground_truth if g.category == c]
        dets_c = [d for d in kept if d.category == c]
        npos = len(gts_c)
        if npos == 0:
            continue  # COCO: -1, left out of the mean
        images = sorted({g.image for g in gts_c} | {d.image for d in dets_c})
        scores, matched = [], []  # matched: [T] bool per detection
        for im in images:
            g_im = [g for g in gts_c if g.image == im]
            d_im = [d for d in dets_c if d.image == im]
            if not d_im:
                continue
            order = np.argsort([-d.score for d in d_im], kind="mergesort")
            d_im = [d_im[i] for i in order]
            ious = mask_iou([d.mask for d in d_im], [g.mask for g in g_im])
            m = np.zeros((len(thr), len(d_im)), bool)
            for ti, t in enumerate(thr):
                taken = np.zeros(len(g_im), bool)
                for di in range(len(d_im)):
                    best, best_iou = -1, min(t, 1 - 1e-10)
                    for gi in range(len(g_im)):
                        if taken[gi] or ious[di, gi] < best_iou:
                            continue
                        best, best_iou = gi, ious[di, gi]
                    if best >= 0:
                        taken[best] = True
                        m[ti, di] = True
            scores += [d.score for d in d_im]
            matched.append(m)
        if not scores:
            ap[:, ci] = 0.0
            continue
        order = np.argsort(-np.asarray(scores), kind="mergesort")
        m = np.concatenate(matched, axis=1)[:, order]
        for ti in range(len(thr)):
            tp = np.cumsum(m[ti]).astype(np.float64)
            fp = np.cumsum(~m[ti]).astype(np.float64)
            rc = tp / npos
            pr = tp / (fp + tp + np.spacing(1))
            pr = np.maximum.accumulate(pr[::-1])[::-1]
            idx = np.searchsorted(rc, COCO_RECALL_POINTS, side="left")
            q = np.zeros(len(COCO_RECALL_POINTS))
            ok = idx < len(pr)
            q[ok] = pr[idx[ok]]
            ap[ti, ci] = q.mean()

    def _mean(a):
        a = a[np.isfinite(a)]
        return float(a.mean()) if a.size else float("nan")

    def _at(t):
        hit = np.flatnonzero(np.isclose(thr, t))
        return _mean(ap[hit[0]]) if hit.size else float("nan")

    return {
        "ap": _mean(ap),
        "ap50": _at(0.5),
        "ap75": _at(0.75),
        "per_category": {
            int(c): (float(np.nanmean(ap[:, ci])) if np.isfinite(ap[:, ci]).any() else None)
            for ci, c in enumerate(cats)
        },
        "per_threshold": [_mean(ap[ti]) for ti in range(len(thr))],
    }


def masks_from_label_map(
    labels: np.ndarray,
    scores: np.ndarray | None,
    image: int,
    categories: dict[int, int] | None = None,
    valid: np.ndarray | None = None,
    skip: tuple[int, ...] = (0,),
) -> list[Detection]:
    """Turn a per-pixel instance (or label) map into detections, one per id present.

    Args:
        labels: ``[H,W]`` int ids.
        scores: ``[H,W]`` per-pixel confidence of the assigned id; a detection's score is its
            mean over the mask (1.0 when None).
        image: image id for the detections.
        categories: id -> category; None uses the id itself.
        valid: ``[H,W] bool`` pixels that count (others are dropped from every mask).
        skip: ids that are not instances (default: 0 = none/background).
    """
    lab = np.asarray(labels)
    if valid is not None:
        lab = np.where(valid, lab, -(10**9))
    out = []
    for i in np.unique(lab):
        if i in skip or i == -(10**9):
            continue
        m = lab == i
        s = 1.0 if scores is None else float(np.asarray(scores)[m].mean())
        cat = int(i) if categories is None else categories.get(int(i))
        if cat is None:
            continue
        out.append(Detection(image=image, category=int(cat), mask=m, score=s))
    return out
