"""The evaluation's scene and labels: the APC scene loaded once (:class:`Scene` of
:class:`View` s: depth, pose, intrinsics, ground truth in the scene's label set, instance masks,
FCN confidence maps; :func:`load_scene`), and the per-pixel labels every method is fitted on
(:class:`LabelSpec`, :func:`make_labels`, with label noise :func:`flip_labels`).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from clipfields.errors import ClipFieldsError
from clipfields.eval import metrics as M
from clipfields.io import open_capture


@dataclass
class View:
    """One view of the scene, in the scene's label set (ids ``0..C-1``, 0 = background).

    Attributes:
        index: frame index in the capture.
        depth, K, pose: as in :class:`clipfields.frame.Frame`.
        gt: ``[H,W] int32`` ground truth, ``IGNORE`` where there is no depth.
        fcn_scores: ``[C,H,W] float32`` FCN scores (row 0, background, is ``1 - max``), or None.
        fcn_label: ``[H,W] int32`` FCN thresholded prediction (argmax of the classes above
            their threshold; background where none is), or None.
        instances: ``[H,W] int32`` ground-truth instance ids (0 = none, and 0 where there is
            no depth; :func:`load_scene` says where they come from), or None (then
            :func:`ground_truth_instances` takes one instance per object class present).
    """

    index: int
    depth: np.ndarray
    K: np.ndarray
    pose: np.ndarray
    gt: np.ndarray
    fcn_scores: np.ndarray | None = None
    fcn_label: np.ndarray | None = None
    instances: np.ndarray | None = None


@dataclass
class Scene:
    """A loaded evaluation scene: ``views`` and ``class_names`` (``class_names[0]`` is
    ``"background"``), and where it came from."""

    path: str
    class_names: list[str]
    views: list[View]
    stride: int = 1

    @property
    def num_classes(self) -> int:
        return len(self.class_names)

    def view(self, index: int) -> View:
        for v in self.views:
            if v.index == index:
                return v
        raise KeyError(index)

    @property
    def indices(self) -> list[int]:
        return [v.index for v in self.views]


def fcn_prediction(
    scores: np.ndarray, thresholds: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Thresholded FCN prediction from per-object maps.

    Args:
        scores: ``[C-1,H,W]`` object confidences in [0,1].
        thresholds: ``[C-1]`` per-object thresholds (a pixel is a candidate for an object when
            its confidence is above the threshold, as the APC toolbox cuts its masks).

    Returns:
        ``(label [H,W] int32, confidence [H,W] f32, full_scores [C,H,W] f32)``: the
        highest-confidence object among the candidates, else background (0); the confidence of
        that object (``1 - max`` for background); and the scores with a background row
        ``1 - max`` prepended.
    """
    s = np.asarray(scores, np.float32)
    t = np.asarray(thresholds, np.float32)[:, None, None]
    cand = np.where(s > t, s, -1.0)
    best = np.argmax(cand, axis=0)
    any_c = cand.max(axis=0) > 0
    label = np.where(any_c, best + 1, 0).astype(np.int32)
    mx = s.max(axis=0)
    conf = np.where(any_c, np.take_along_axis(s, best[None], 0)[0], 1.0 - mx).astype(np.float32)
    full = np.concatenate([(1.0 - mx)[None], s], axis=0).astype(np.float32)
    return label, conf, full


def subsample_view_arrays(depth, K, stride: int):
    """Keep every ``stride``-th pixel in each direction: ``(depth[::s, ::s], K')`` with ``K'``
    exact for the kept pixels (pixel ``(u', v')`` is the original ``(s u', s v')``)."""
    if stride == 1:
        return depth, K
    K2 = np.asarray(K, np.float64).copy()
    K2[:2] /= stride
    return depth[::stride, ::stride], K2


def load_scene(path: str | Path, stride: int = 1) -> Scene:
    """Load an APC-style capture with ground truth (and FCN maps) for evaluation.

    ``stride`` keeps every ``stride``-th pixel in each direction of every map (depth, ground
    truth, FCN; intrinsics adjusted), for every method alike: it divides the cost of labels
    and scoring by ``stride**2``.

    The label set is ``background`` + the capture's own objects (``capture.score_names``, the
    objects listed in ``cam.info.txt``); a ground-truth id of any other object becomes background
    (there are none in the sample scene).
    """

    cap = open_capture(path, load_labels=True)
    objects = list(cap.score_names)
    if not objects or not cap.label_names:
        raise ClipFieldsError(f"{path}: evaluation needs ground truth and the scene's object list")
    names = ["background", *objects]
    lut = np.zeros(len(cap.label_names), np.int32)
    for k, o in enumerate(objects, 1):
        lut[cap.label_names.index(o)] = k
    thr = np.array([cap.score_thresholds.get(o, 0.5) for o in objects], np.float32)
    views = []
    for f in cap:
        if "semantic" not in f.labels:
            raise ClipFieldsError(f"{f.source}: frame {f.index} has no ground truth")
        depth, K = subsample_view_arrays(f.depth, f.K, stride)
        gt = lut[f.labels["semantic"][::stride, ::stride]]
        gt = np.where(depth > 0, gt, M.IGNORE).astype(np.int32)
        v = View(f.index, np.ascontiguousarray(depth), K, f.pose, np.ascontiguousarray(gt))
        # instance masks: the capture's own where its reader gives them; the APC reader gives
        # none, and the APC ground truth has one mask per object of the bin (each object listed
        # once), so there the object's id in that mask is its instance id
        inst = f.labels.get("instance", f.labels["semantic"])[::stride, ::stride]
        v.instances = np.ascontiguousarray(np.where(depth > 0, inst, 0).astype(np.int32))
        if "scores" in f.labels:
            sc = np.ascontiguousarray(f.labels["scores"][:, ::stride, ::stride])
            v.fcn_label, _, v.fcn_scores = fcn_prediction(sc, thr)
        views.append(v)
    if len(views) < 2:
        raise ClipFieldsError(f"{path}: evaluation needs at least 2 views")
    return Scene(str(path), names, views, stride)


@dataclass(frozen=True)
class LabelSpec:
    """Which labels a method is fitted on.

    Attributes:
        views: frame indices that give labels.
        source: ``"gt"`` (ground truth) or ``"fcn"`` (FCN thresholded maps, confidence-weighted;
            no ground truth).
        noise: probability of flipping each object of each labelled view to another label
            (``gt`` only).
        seed: seed of the noise and of the method's own randomness.
    """

    views: tuple[int, ...]
    source: str = "gt"
    noise: float = 0.0
    seed: int = 0

    @property
    def gt_views(self) -> frozenset[int]:
        """Views whose ground truth the labels use (never scored)."""
        return frozenset(self.views) if self.source == "gt" else frozenset()


@dataclass
class ViewLabels:
    """Labels of one view: ``labels [H,W] int32`` (``IGNORE`` = no label), ``weights``, and
    ``instances [H,W] int32`` (0 = none) where the label source has instance ids: the capture's
    instance masks for ``gt`` labels; None for ``fcn`` labels (per-class maps, one per object
    class and view, with no identity of their own: the class id is not taken for one)."""

    view: View
    labels: np.ndarray
    weights: np.ndarray
    instances: np.ndarray | None = None


def flip_labels(gt: np.ndarray, num_classes: int, p: float, rng) -> tuple[np.ndarray, int]:
    """Per object present in ``gt`` (ids ``1..C-1``), with probability ``p`` relabel its whole
    mask to a label drawn uniformly from the ``C-1`` other labels (background included).

    Returns ``(labels, number of flipped objects)``.
    """
    out = gt.copy()
    flipped = 0
    for c in range(1, num_classes):
        m = gt == c
        if not m.any() or rng.random() >= p:
            continue
        other = [k for k in range(num_classes) if k != c]
        out[m] = other[int(rng.integers(len(other)))]
        flipped += 1
    return out, flipped


def make_labels(scene: Scene, spec: LabelSpec) -> list[ViewLabels]:
    """The per-pixel labels and weights every method is fitted on (see :class:`LabelSpec`)."""
    rng = np.random.default_rng([spec.seed, 7919])
    out = []
    for i in spec.views:
        v = scene.view(i)
        if spec.source == "gt":
            lab = v.gt
            if spec.noise > 0:
                lab, _ = flip_labels(v.gt, scene.num_classes, spec.noise, rng)
            w = np.ones(lab.shape, np.float32)
        elif spec.source == "fcn":
            if v.fcn_scores is None:
                raise ClipFieldsError(f"view {i} has no FCN maps")
            lab = np.where(v.depth > 0, v.fcn_label, M.IGNORE).astype(np.int32)
            w = np.take_along_axis(v.fcn_scores, np.maximum(v.fcn_label, 0)[None], 0)[0]
            # the background row is 1 - max; the object rows are the FCN confidences
        else:
            raise ClipFieldsError(f"unknown label source {spec.source!r}")
        inst = v.instances if spec.source == "gt" else None
        out.append(ViewLabels(v, lab.astype(np.int32), w.astype(np.float32), inst))
    return out
