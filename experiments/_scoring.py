"""Scoring a fitted method on held-out views (:func:`evaluate`: semantic metrics and, with
instances, detection AP against the ground-truth instances); a view whose ground truth gave
labels is refused (:class:`HeldOutError`).
"""

from __future__ import annotations

import time

import numpy as np

from clipfields.errors import ClipFieldsError
from clipfields.eval import metrics as M
from clipfields.eval.metrics import Prediction
from experiments._methods import Fitted
from experiments._scene import Scene, View


class HeldOutError(ClipFieldsError):
    """A view whose ground truth was used for labels was about to be scored."""


def instance_detections(
    pred: Prediction, view: View, image: int, score: str = "ranked"
) -> list[M.Detection]:
    """Detections of one view: one per predicted instance id (or, for methods without an
    instance map, one per predicted object label). The category of an instance is the most
    frequent predicted label inside its mask. Only pixels with depth count.

    ``score``: ``"ranked"`` (default) scores a mask by the mean of the method's ranking
    confidence over it: the instance score for instance maps, ``pred.confidence`` (the
    baselines' vote margin) for label maps that have one, else the top class score;
    ``"top_score"`` by the mean top class score of a label map (the baselines' mean vote
    fraction, near 1 everywhere) and the instance score for instance maps.
    """
    if score not in ("ranked", "top_score"):
        raise ValueError(f"score must be 'ranked' or 'top_score', got {score!r}")
    valid = view.gt != M.IGNORE
    if pred.instances is not None:
        inst, isc = pred.instances, pred.instance_scores
        dets = M.masks_from_label_map(inst, isc, image, categories=None, valid=valid)
        for d in dets:
            lab = pred.labels[d.mask]
            d.category = int(np.bincount(lab, minlength=1).argmax()) if lab.size else 0
        return [d for d in dets if d.category != 0]
    conf = pred.confidence if score == "ranked" else None
    top = pred.scores.max(axis=0) if conf is None else conf
    return M.masks_from_label_map(pred.labels, top, image, valid=valid)


def ground_truth_instances(view: View, image: int) -> list[M.GroundTruth]:
    """The ground-truth instances of a view: one per id of its instance masks
    (``view.instances``), with the most frequent ground-truth label inside as the category
    (ids whose pixels are all background are not instances). A view without instance masks
    falls back to one instance per object class present."""
    out = []
    valid = view.gt != M.IGNORE
    if view.instances is not None:
        for i in np.unique(view.instances[valid]):
            if i <= 0:
                continue
            m = (view.instances == i) & valid
            c = int(np.bincount(view.gt[m]).argmax())
            if c > 0:
                out.append(M.GroundTruth(image=image, category=c, mask=m))
        return out
    for c in np.unique(view.gt):
        if c <= 0:
            continue
        out.append(M.GroundTruth(image=image, category=int(c), mask=view.gt == c))
    return out


def evaluate(fitted: Fitted, scene: Scene, test_views: list[int], instances: bool = True) -> dict:
    """Score a fitted method on ``test_views`` (never on a view whose ground truth it saw).

    Returns a JSON-able dict: ``miou``, ``pixel_accuracy``, ``iou`` (per class), ``map``,
    ``ap`` (per class), ``instance_ap`` (COCO AP@[.5:.95] with categories), ``instance_ap50``,
    ``instance_ap75``, ``instance_ap_agnostic`` (class-agnostic), all with masks ranked by each
    method's ranking confidence (:func:`instance_detections`, ``score="ranked"``), and
    ``instance_ap_top_score``, ``instance_ap50_top_score``: the same masks ranked by their mean
    top class score (the baselines' old score), ``views``, ``seconds``. With
    ``instances=False`` the instance metrics are skipped (None).
    """
    used = fitted.spec.gt_views & set(test_views)
    if used:
        raise HeldOutError(
            f"views {sorted(used)} gave ground-truth labels to {fitted.name}; they are never scored"
        )
    if not test_views:
        raise ClipFieldsError("no test views to score")
    t0 = time.perf_counter()
    C = scene.num_classes
    conf = np.zeros((C, C), np.int64)
    ap = M.PixelAPAccumulator(C)
    dets, dets_top, gts = [], [], []
    for i in test_views:
        v = scene.view(i)
        p = fitted.predict(v)
        conf += M.confusion_matrix(p.labels, v.gt, C)
        ap.add(p.scores, v.gt)
        if instances:
            dets += instance_detections(p, v, i)
            dets_top += instance_detections(p, v, i, score="top_score")
            gts += ground_truth_instances(v, i)
    seg = M.segmentation_scores(conf)
    nan = {"ap": float("nan"), "ap50": float("nan"), "ap75": float("nan")}
    inst = M.coco_mask_ap(dets, gts) if instances else nan
    inst_ag = M.coco_mask_ap(dets, gts, class_agnostic=True) if instances else nan
    inst_top = M.coco_mask_ap(dets_top, gts) if instances else nan
    per_ap = ap.per_class()

    def _f(x):
        return None if not np.isfinite(x) else float(x)

    return {
        "miou": _f(seg.miou),
        "pixel_accuracy": _f(seg.pixel_accuracy),
        "iou": [_f(x) for x in seg.iou],
        "map": _f(ap.mean()),
        "ap": [_f(x) for x in per_ap],
        "instance_ap": _f(inst["ap"]),
        "instance_ap50": _f(inst["ap50"]),
        "instance_ap75": _f(inst["ap75"]),
        "instance_ap_agnostic": _f(inst_ag["ap"]),
        "instance_ap_top_score": _f(inst_top["ap"]),
        "instance_ap50_top_score": _f(inst_top["ap50"]),
        "instance_head": bool(fitted.has_instances),
        "views": list(test_views),
        "seconds": time.perf_counter() - t0,
        "fit_seconds": fitted.fit_seconds,
    }
