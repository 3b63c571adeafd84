"""The evaluation harness and the paper's experiments on the APC shelf scene.

Protocol (every experiment, every method):

- The scene is loaded once (:func:`load_scene`): per view depth, pose, intrinsics, the ground
  truth mapped to the scene's label set (``background`` + the scene's objects, ids ``0..C-1``),
  the capture's instance masks (``Frame.labels["instance"]``; APC captures have none, and
  their ground truth has one mask per object, each object once, so there an object's id is its
  instance id) and the FCN's confidence maps. Pixels without depth are ``IGNORE`` in
  the ground truth and are never scored.
- A :class:`LabelSpec` says which views give labels, from which source (``gt`` ground truth,
  ``gt`` with label noise, or ``fcn`` predictions) and with which seed. Every method is fitted
  on exactly the same per-pixel labels and weights (:func:`make_labels`).
- :func:`evaluate` scores a fitted method on test views and *refuses* any view whose ground
  truth was used for labels (:class:`HeldOutError`), so a labelled view is never scored.

Methods (:data:`METHODS`): ``field`` (the CLIP-Field, see :mod:`clipfields.eval.field_method`),
``voxelmap`` and ``reprojection`` (:mod:`clipfields.eval.baselines`), and ``fcn`` (the FCN's own
thresholded maps; only for the ``fcn`` experiment, where no ground truth is used).
"""

from __future__ import annotations

import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from clipfields.errors import ClipFieldsError
from clipfields.eval import metrics as M
from clipfields.eval.baselines import Reprojection, VoxelMap
from clipfields.eval.field_method import fit_field as _fit
from clipfields.eval.metrics import Prediction
from clipfields.io import open_capture

EXPERIMENTS = ("fewshot", "instance", "fcn", "noise")


class HeldOutError(ClipFieldsError):
    """A view whose ground truth was used for labels was about to be scored."""


# --- the scene --------------------------------------------------------------------------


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


# --- labels -----------------------------------------------------------------------------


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


# --- methods ----------------------------------------------------------------------------


class Fitted:
    """A method fitted on one :class:`LabelSpec`; ``predict(view) -> Prediction``."""

    name = "method"
    has_instances = False

    def __init__(self, spec: LabelSpec):
        self.spec = spec
        self.fit_seconds = 0.0

    def predict(self, view: View) -> Prediction:
        raise NotImplementedError


class _BaselineFitted(Fitted):
    def __init__(self, spec, model):
        super().__init__(spec)
        self.model = model

    def predict(self, view: View) -> Prediction:
        labels, scores, margin = self.model.segment(
            view.depth, view.K, view.pose, return_confidence=True
        )
        return Prediction(labels, scores, confidence=margin)


@dataclass
class MethodOptions:
    """Settings of every method (recorded in each report).

    Attributes:
        voxel_size, voxel_max_distance: :class:`~clipfields.eval.baselines.VoxelMap`.
        depth_tolerance, fill_radius: :class:`~clipfields.eval.baselines.Reprojection`.
        field_steps, field_batch, field_lr: training steps, batch size and Adam learning rate
            of the field (1e-2, Instant-NGP's rate: the paper's 1e-4 does not converge in the
            few hundred steps a CPU evaluation can afford).
        work_dir: where the field's datasets and runs go (a temporary folder when None).
    """

    voxel_size: float = 0.01
    voxel_max_distance: float = 0.05
    depth_tolerance: float = 0.02
    fill_radius: float = 4.0
    field_steps: int = 300
    field_batch: int = 2048
    field_lr: float = 1e-2
    work_dir: str | None = None
    extra: dict = field(default_factory=dict)


def fit_voxelmap(scene: Scene, spec: LabelSpec, opt: MethodOptions) -> Fitted:
    """The labelled voxel map baseline on the spec's labels."""
    vm = VoxelMap(scene.num_classes, opt.voxel_size, opt.voxel_max_distance)
    for vl in make_labels(scene, spec):
        vm.add_view(vl.view.depth, vl.view.K, vl.view.pose, vl.labels, vl.weights)
    vm.build()
    f = _BaselineFitted(spec, vm)
    f.name = "voxelmap"
    return f


def fit_reprojection(scene: Scene, spec: LabelSpec, opt: MethodOptions) -> Fitted:
    """The 2D reprojection baseline on the spec's labels."""
    rp = Reprojection(scene.num_classes, opt.depth_tolerance, opt.fill_radius)
    for vl in make_labels(scene, spec):
        rp.add_view(vl.view.depth, vl.view.K, vl.view.pose, vl.labels, vl.weights)
    f = _BaselineFitted(spec, rp)
    f.name = "reprojection"
    return f


class _FCNFitted(Fitted):
    name = "fcn"

    def predict(self, view: View) -> Prediction:
        if view.fcn_scores is None:
            raise ClipFieldsError(f"view {view.index} has no FCN maps")
        return Prediction(view.fcn_label, view.fcn_scores)


def fit_fcn(scene: Scene, spec: LabelSpec, opt: MethodOptions) -> Fitted:
    """The FCN's own thresholded maps (uses no labels; valid only with ``source="fcn"``)."""
    if spec.source != "fcn":
        raise ClipFieldsError("the fcn method is only compared in the fcn experiment")
    return _FCNFitted(spec)


def fit_field(scene: Scene, spec: LabelSpec, opt: MethodOptions) -> Fitted:
    """The CLIP-Field trained on the spec's labels (see :mod:`clipfields.eval.field_method`)."""

    return _fit(scene, make_labels(scene, spec), spec, opt)


METHODS = {
    "field": fit_field,
    "voxelmap": fit_voxelmap,
    "reprojection": fit_reprojection,
    "fcn": fit_fcn,
}


# --- scoring ----------------------------------------------------------------------------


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


# --- experiments ------------------------------------------------------------------------


@dataclass
class Config:
    """What an experiment run does (all recorded in the report).

    Attributes:
        seeds: number of seeds (random view subsets / noise draws / field inits).
        ks: numbers of labelled views.
        noise_levels: flip probabilities of the noise experiment.
        noise_ks: numbers of labelled views of the noise experiment.
        methods: methods to run (``fcn`` is added in the fcn experiment).
        quick: the CI mode (recorded).
    """

    seeds: int = 3
    ks: tuple[int, ...] = (1, 2, 3, 5)
    noise_levels: tuple[float, ...] = (0.0, 0.1, 0.2, 0.3, 0.4, 0.5)
    noise_ks: tuple[int, ...] = (1, 3, 5)
    methods: tuple[str, ...] = ("field", "voxelmap", "reprojection")
    quick: bool = False
    options: MethodOptions = field(default_factory=MethodOptions)


def quick_config(methods=None, seeds: int | None = None) -> Config:
    """The CI mode: fewer seeds, K values, noise levels and field steps."""
    cfg = Config(
        seeds=seeds or 1,
        ks=(1, 3),
        noise_levels=(0.0, 0.3),
        noise_ks=(3,),
        quick=True,
        options=MethodOptions(field_steps=150),
    )
    if methods:
        cfg.methods = tuple(methods)
    return cfg


def choose_views(indices: list[int], k: int, seed: int) -> tuple[int, ...]:
    """A random subset of ``k`` label views (sorted), the same for every method."""
    if not 0 < k < len(indices):
        raise ClipFieldsError(f"cannot pick {k} label views out of {len(indices)}")
    rng = np.random.default_rng([seed, k, 104729])
    return tuple(sorted(int(x) for x in rng.choice(indices, size=k, replace=False)))


class Runner:
    """Fits and scores methods. Scores are cached by (method, labels, test views), so
    experiments sharing a protocol (``fewshot`` and ``instance``) share fits; fitted models are
    dropped after scoring (a field is ~50 MB)."""

    def __init__(self, scene: Scene, cfg: Config, log=print):
        self.scene, self.cfg, self.log = scene, cfg, log
        self._cache: dict = {}

    def fit(self, method: str, spec: LabelSpec) -> Fitted:
        t = time.perf_counter()
        f = METHODS[method](self.scene, spec, self.cfg.options)
        f.fit_seconds = f.fit_seconds or (time.perf_counter() - t)
        return f

    def score(self, method: str, spec: LabelSpec, test_views=None, instances=True) -> dict:
        if test_views is None:
            test_views = [i for i in self.scene.indices if i not in spec.views]
        key = (method, spec, tuple(test_views))
        if key in self._cache and (self._cache[key]["instance_ap"] is not None or not instances):
            return dict(self._cache[key])
        r = evaluate(self.fit(method, spec), self.scene, test_views, instances)
        r.update(method=method, label_views=list(spec.views), source=spec.source)
        r.update(noise=spec.noise, seed=spec.seed)
        self.log(
            f"  {method:13s} views={list(spec.views)} src={spec.source} p={spec.noise:.1f} "
            f"seed={spec.seed}: mIoU={_fmt(r['miou'])} mAP={_fmt(r['map'])} "
            f"instAP={_fmt(r['instance_ap'])} (fit {r['fit_seconds']:.1f}s, "
            f"eval {r['seconds']:.1f}s)"
        )
        self._cache[key] = r
        return dict(r)


def _fmt(x):
    return "  n/a" if x is None else f"{x:.3f}"


def run_fewshot(runner: Runner) -> list[dict]:
    """Experiment 1: K labelled views (random subsets per seed), scored on all other views."""
    rows = []
    for k in runner.cfg.ks:
        for s in range(runner.cfg.seeds):
            spec = LabelSpec(choose_views(runner.scene.indices, k, s), "gt", 0.0, s)
            for m in runner.cfg.methods:
                rows.append(dict(runner.score(m, spec), k=k))
    return rows


def run_instance(runner: Runner) -> list[dict]:
    """Experiment 2: same protocol as fewshot, reported on the instance metrics."""
    return run_fewshot(runner)


def run_fcn(runner: Runner) -> list[dict]:
    """Experiment 3: every view labelled by the FCN (no ground truth); score on all views."""
    rows = []
    allv = tuple(runner.scene.indices)
    methods = [*runner.cfg.methods, "fcn"]
    for s in range(runner.cfg.seeds):
        spec = LabelSpec(allv, "fcn", 0.0, s)
        for m in methods:
            if m != "field" and s > 0:
                continue  # deterministic: one run
            rows.append(dict(runner.score(m, spec, list(allv)), k=len(allv)))
    return rows


def run_noise(runner: Runner) -> list[dict]:
    """Experiment 4: per frame and object flip probability p, for several K."""
    rows = []
    for k in runner.cfg.noise_ks:
        for p in runner.cfg.noise_levels:
            for s in range(runner.cfg.seeds):
                spec = LabelSpec(choose_views(runner.scene.indices, k, s), "gt", float(p), s)
                for m in runner.cfg.methods:
                    rows.append(dict(runner.score(m, spec, instances=False), k=k))
    return rows


RUNNERS = {
    "fewshot": run_fewshot,
    "instance": run_instance,
    "fcn": run_fcn,
    "noise": run_noise,
}


def run_experiment(name: str, scene: Scene, cfg: Config, runner: Runner | None = None, log=print):
    """Run one experiment; returns ``{"experiment", "config", "scene", "rows", "seconds"}``."""
    if name not in RUNNERS:
        raise ClipFieldsError(f"unknown experiment {name!r}; choose from {', '.join(RUNNERS)}")
    runner = runner or Runner(scene, cfg, log)
    t = time.perf_counter()
    log(f"[{name}] methods={list(cfg.methods)} seeds={cfg.seeds}")
    rows = RUNNERS[name](runner)
    return {
        "experiment": name,
        "config": _config_dict(cfg),
        "scene": {"path": scene.path, "classes": scene.class_names, "views": scene.indices},
        "rows": rows,
        "seconds": time.perf_counter() - t,
    }


def _config_dict(cfg: Config) -> dict:
    d = asdict(cfg)
    d["ks"], d["noise_levels"], d["noise_ks"] = (
        list(cfg.ks),
        list(cfg.noise_levels),
        list(cfg.noise_ks),
    )
    d["methods"] = list(cfg.methods)
    return d
