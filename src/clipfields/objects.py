"""Objects, not points: the memory's scene grouped into objects, and queries answered by object.

**Grouping** (:func:`group_objects`, done once per memory). Every scene point gets the run's
best label and its cosine (:meth:`clipfields.memory.Memory.label_scene`). A point is
*confidently labelled* when that cosine is at least ``min_relative`` (default 0.9) times the
median cosine of all the points that label wins: the rule is relative, so it does not depend on
how far a given loss pushes features towards their labels. Then:

- with an **instance head trained on real instance ids** (the label source gave them; see
  :func:`instances_are_real`), the confident points of each predicted instance id form one
  object per label the id's points have (the instance head may put two touching objects of
  different labels under one id; the semantic head tells them apart), keeping the
  voxel-connected parts that hold at least ``instance_min_fraction`` of those points (drops
  speckle the head assigns far away); a label with fewer than ``min_points`` points of an id
  is left to the spatial clustering;
- **otherwise**, and for the points no instance claims, the confident points of each label are
  split into connected components on a voxel grid (``cell`` m, default 2.5 x the cloud's point
  spacing, :func:`point_spacing`; 26-connectivity; :func:`connected_components`): each
  component is an object.

**No slivers.** A part is dropped when it has fewer than ``min_points`` points (an absolute
noise floor, 30), fewer than ``min_label_fraction`` (0.05) of the points of its label's largest
part (a 30-point piece of wall labelled refrigerator beside the real refrigerator), or fewer than
``min_scene_fraction`` (0.02) of the median, over the labels, of each label's largest part; and
optionally (``min_label_score``) when its score is low beside its label's largest part's. Each
:class:`SceneObject` has an id, label, score (mean cosine of its points to its label),
centroid, axis-aligned 3D box (world frame, metres) and point count; ``background`` marks
objects of the run's everything-else class, ``structure`` those of a structure class
(:data:`STRUCTURE_LABELS`: wall, floor, ceiling, and the background class).

**No remains.** In a memory with a history (:mod:`clipfields.update`), an object that lies at a
place where a larger part of its label was carved away, all its points older than that carving,
is what carving could not remove of a gone object (its base on the floor) and is dropped
(:func:`remains_of_gone`).

**Answering** (:func:`rank_objects`). A query's per-point scores ``s`` (from
:meth:`~clipfields.memory.Memory.query`) are averaged over each object's points. In the semantic
space the object's *relative score* is that mean divided by the object's own score (mean cosine
of its points to its own label), that own score floored at the median own score of the scene's
answerable objects: about the cosine between the query text and what the field learned the
object is. A text query in semantic mode ranks objects by their **label score**, the query's
text cosine to the label the field gave the object (``rank_by="label"``), and objects of one
label by relative score times a support weight ``n / (n + n0)`` (``n`` its points, ``n0``
:data:`SUPPORT_FRACTION` of the median object's); its answer is the best point inside the best
object. (The field's per-point cosines are the object's label learned back, blurred where the
field is unsure; ranking by them lost queries to the voxel-map baseline, which matches the query
to the label names, on the calibration homes.) Visual and both modes, and image queries, rank by
mean score times support. Structure objects answer only a query that
names them (:func:`names_structure`: the vocabulary label nearest the query's text is that
structure label, at text cosine >= :data:`STRUCTURE_NAME_COS`): "the wall" returns the wall,
"the black screen on the wall" does not.

**"Not here"** (:class:`FoundRule`). A query is *found* when the scene explains it better than
things known not to be in it. The reference things are :data:`REFERENCE_NAMES` (the 200
ScanNet200 class names and the COCO names they lack: 255 names) minus those *near* a label of
the run's whole vocabulary (text cosine >= ``near``, or the same name): a label whose object
the grouping lost is still never its own reference. With ``r`` the best object's label score
(a text cosine, like ``c``: the rule does not depend on how far training went) and ``c`` the
query's best text cosine to a remaining reference name::

    found  =  r - c >= margin

("a motorcycle" in the apartment is closer to the reference "motorcycle" than to anything
there: not found). ``near`` and ``margin`` (:data:`FOUND_NEAR`, :data:`FOUND_MARGIN`) are ONE
pair for every scene, chosen with ``python -m clipfields.eval.queries --calibrate --scenes
apc,apartment,home1,home2,home3`` on the *calibration* queries of the APC shelf, the apartment
and generated homes 1-3 at once (lists kept apart from the queries reported; homes 4-7 are held
out), with each scene's field trained by the default build: for each ``near`` the margin
interval maximising the smallest of the scenes' recall minus false-positive rate (ties: the
larger mean), the widest interval, its middle; the ``near`` with the best of these (ties: the
widest interval, then the larger ``near``), together with the query template
(:data:`clipfields.text.DEFAULT_TEMPLATE`). The numbers are in docs/results.md; the rule meets
neither recall 0.9 nor false-positive rate 0.1 on every scene. For
visual and both modes the same semantic rule decides ``found`` (the semantic head is the one
that knows the scene's labels).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from scipy import sparse
from scipy.sparse import coo_matrix

from clipfields.errors import ClipFieldsError
from clipfields.fusion import voxel_coords
from clipfields.labels.vocab import SCANNET200
from clipfields.text import normalize_text

#: Calibrated "found" rule settings (see the module docstring and docs/results.md).
FOUND_MARGIN = -0.018
FOUND_NEAR = 0.85

#: The 80 COCO class names: with ScanNet200 (indoor furniture and objects), the default
#: reference names of the found rule (animals, vehicles, food and sports gear too).
COCO80 = (
    "person", "bicycle", "car", "motorcycle", "airplane", "bus", "train", "truck", "boat",
    "traffic light", "fire hydrant", "stop sign", "parking meter", "bench", "bird", "cat", "dog",
    "horse", "sheep", "cow", "elephant", "bear", "zebra", "giraffe", "backpack", "umbrella",
    "handbag", "tie", "suitcase", "frisbee", "skis", "snowboard", "sports ball", "kite",
    "baseball bat", "baseball glove", "skateboard", "surfboard", "tennis racket", "bottle",
    "wine glass", "cup", "fork", "knife", "spoon", "bowl", "banana", "apple", "sandwich",
    "orange", "broccoli", "carrot", "hot dog", "pizza", "donut", "cake", "chair", "couch",
    "potted plant", "bed", "dining table", "toilet", "tv", "laptop", "mouse", "remote",
    "keyboard", "cell phone", "microwave", "oven", "toaster", "sink", "refrigerator", "book",
    "clock", "vase", "scissors", "teddy bear", "hair drier", "toothbrush",
)  # fmt: skip

#: The found rule's default reference names: ScanNet200 then the COCO names it lacks.
REFERENCE_NAMES = tuple(dict.fromkeys(normalize_text(n) for n in SCANNET200 + COCO80))

#: Structure classes: answer a query only when it names them (:func:`names_structure`); the
#: run's everything-else (background) class is one too.
STRUCTURE_LABELS = ("wall", "floor", "ceiling")

#: A query names a structure label when that label is the vocabulary label nearest the query's
#: text and their text cosine is at least this.
STRUCTURE_NAME_COS = 0.7

#: The ranking's support weight: an object of ``n`` points weighs ``n / (n + n0)``, ``n0`` this
#: fraction of the median point count of the scene's answerable objects.
SUPPORT_FRACTION = 0.02

# The 13 "forward" neighbour offsets of the 26-neighbourhood (each edge is found once).
_OFFSETS = np.array(
    [
        (i, j, k)
        for i in (-1, 0, 1)
        for j in (-1, 0, 1)
        for k in (-1, 0, 1)
        if (i, j, k) > (0, 0, 0)
    ],
    dtype=np.int64,
)


@dataclass
class ObjectConfig:
    """How the scene is grouped into objects (:func:`group_objects`).

    Attributes:
        min_relative: a point is confidently labelled when its cosine to its best label is at
            least this fraction of the median cosine of the points that label wins.
        cell: voxel size (m) of the connected-component grid; None: 2.5 x the point spacing.
        min_points: objects with fewer points are dropped (an absolute noise floor).
        min_label_fraction: objects with fewer points than this fraction of their label's
            largest object are dropped (a sliver of wall labelled refrigerator beside the real
            refrigerator).
        min_scene_fraction: objects with fewer points than this fraction of the median, over
            the scene's labels, of each label's largest object are dropped (slivers of a label
            with no real object in the scene).
        min_label_score: objects whose score (mean cosine of their points to their label) is
            below this fraction of the score of their label's largest object are dropped.
        instance_min_fraction: with an instance head, the voxel-connected parts of one instance
            id holding less than this fraction of its points are dropped.
        use_instances: use the instance head when the run has one trained on real instance ids.
    """

    min_relative: float = 0.9
    cell: float | None = None
    min_points: int = 30
    min_label_fraction: float = 0.05
    min_scene_fraction: float = 0.02
    min_label_score: float = 0.0
    instance_min_fraction: float = 0.1
    use_instances: bool = True

    def check(self) -> None:

        if not 0.0 <= self.min_relative <= 1.0:
            raise ClipFieldsError(
                f"ObjectConfig.min_relative must be in [0, 1], got {self.min_relative}"
            )
        if self.cell is not None and not self.cell > 0:
            raise ClipFieldsError(f"ObjectConfig.cell must be > 0 metres, got {self.cell}")
        if self.min_points < 1:
            raise ClipFieldsError(f"ObjectConfig.min_points must be >= 1, got {self.min_points}")
        for name in ("min_label_fraction", "min_scene_fraction", "min_label_score"):
            v = getattr(self, name)
            if not 0.0 <= v <= 1.0:
                raise ClipFieldsError(f"ObjectConfig.{name} must be in [0, 1], got {v}")
        if not 0.0 <= self.instance_min_fraction <= 1.0:
            raise ClipFieldsError(
                "ObjectConfig.instance_min_fraction must be in [0, 1], got "
                f"{self.instance_min_fraction}"
            )


@dataclass
class FoundRule:
    """``found = r - c >= margin`` (see the module docstring).

    Attributes:
        margin: how much better (relative score minus text cosine) the best scene object must
            match the query than the best reference name not near the scene.
        near: a reference name whose text cosine to a scene object's label is at least this is
            taken to be in the scene and is not a reference.
        reference: the reference names (default :data:`REFERENCE_NAMES`: ScanNet200 and COCO).
    """

    margin: float = FOUND_MARGIN
    near: float = FOUND_NEAR
    reference: tuple[str, ...] | None = None

    def names(self) -> tuple[str, ...]:
        if self.reference is not None:
            return tuple(self.reference)

        return REFERENCE_NAMES

    def decide(
        self, best_relative: float, query_ref: np.ndarray, ref_near: np.ndarray
    ) -> tuple[bool, dict]:
        """The decision and its evidence.

        Args:
            best_relative: ``r``, the best object relative score (NaN: no objects).
            query_ref: ``[R]`` the query's text cosine to each reference name.
            ref_near: ``[R] bool`` reference names near a scene object's label.
        """
        names = self.names()
        far = ~np.asarray(ref_near, bool)
        if far.any():
            j = int(np.flatnonzero(far)[np.argmax(np.asarray(query_ref)[far])])
            c, cname = float(query_ref[j]), names[j]
        else:
            c, cname = -1.0, None
        ok = bool(np.isfinite(best_relative) and best_relative - c >= self.margin)
        return ok, {
            "rule": "best object relative score - best reference cosine >= margin",
            "score": None if not np.isfinite(best_relative) else float(best_relative),
            "reference": cname,
            "reference_score": c,
            "margin": float(self.margin),
            "near": float(self.near),
        }


@dataclass
class SceneObject:
    """One object of the scene.

    Attributes:
        id: index in the memory's object list.
        label: its label (a vocabulary name); ``label_index`` its row in the vocabulary.
        score: mean cosine of its points to its label.
        centroid: ``[3]`` mean of its points (metres, world frame).
        box_min, box_max: ``[3]`` axis-aligned bounds of its points (metres, world frame).
        point_count: number of scene points.
        indices: ``[n] int64`` its rows in the scene cloud (not in the JSON).
        background: whether the label is the run's everything-else class.
        source: ``"instance"`` (instance head) or ``"cluster"`` (spatial clustering).
        structure: a structure class (wall, floor, ceiling, background: :func:`is_structure`),
            which answers only a query that names it.
        first_seen, last_seen: the capture its points were first and last seen in (0 the
            run's own, k its k-th update, :mod:`clipfields.update`), None when the memory has
            no history.
    """

    id: int
    label: str
    label_index: int
    score: float
    centroid: np.ndarray
    box_min: np.ndarray
    box_max: np.ndarray
    point_count: int
    indices: np.ndarray = field(repr=False)
    background: bool = False
    source: str = "cluster"
    structure: bool = False
    first_seen: int | None = None
    last_seen: int | None = None

    @property
    def extent(self) -> np.ndarray:
        """``[3]`` box size, metres."""
        return self.box_max - self.box_min

    def to_json(self) -> dict:
        return {
            "id": int(self.id),
            "label": self.label,
            "score": float(self.score),
            "centroid": [float(v) for v in self.centroid],
            "box": {
                "min": [float(v) for v in self.box_min],
                "max": [float(v) for v in self.box_max],
            },
            "point_count": int(self.point_count),
            "background": bool(self.background),
            "source": self.source,
            "structure": bool(self.structure),
            "first_seen": self.first_seen,
            "last_seen": self.last_seen,
        }


def connected_components(xyz: np.ndarray, cell: float) -> np.ndarray:
    """Voxel-connected components of a point set.

    Args:
        xyz: ``[N,3]`` points, metres.
        cell: voxel edge, metres; two points are connected when their voxels touch (share a
            face, edge or corner: 26-connectivity), directly or through other occupied voxels.

    Returns:
        ``[N] int64`` component id per point, ``0..C-1``, numbered by decreasing size.
    """
    n = len(xyz)
    if n == 0:
        return np.zeros(0, np.int64)
    ijk = voxel_coords(xyz, cell)
    ijk -= ijk.min(axis=0) - 1  # >= 1, so every neighbour offset stays >= 0
    dims = ijk.max(axis=0) + 2
    if float(np.prod(dims.astype(np.float64))) >= 2.0**62:
        raise ValueError(f"the point set is too large for voxels of {cell} m")
    key = (ijk[:, 0] * dims[1] + ijk[:, 1]) * dims[2] + ijk[:, 2]
    uniq, inv = np.unique(key, return_inverse=True)
    inv = inv.ravel()
    vox = np.stack(np.unravel_index(uniq, tuple(dims)), axis=1)
    rows, cols = [np.arange(len(uniq))], [np.arange(len(uniq))]
    for off in _OFFSETS:
        nb = vox + off
        nkey = (nb[:, 0] * dims[1] + nb[:, 1]) * dims[2] + nb[:, 2]
        pos = np.minimum(np.searchsorted(uniq, nkey), len(uniq) - 1)
        hit = uniq[pos] == nkey
        rows.append(np.flatnonzero(hit))
        cols.append(pos[hit])
    r, c = np.concatenate(rows), np.concatenate(cols)
    # lazy: csgraph loads scipy.sparse.linalg and scipy.linalg (~180 ms), grouping only
    from scipy.sparse.csgraph import connected_components

    g = coo_matrix((np.ones(len(r), np.int8), (r, c)), shape=(len(uniq), len(uniq)))
    _, lab = connected_components(g, directed=False)
    comp = lab[inv]
    sizes = np.bincount(comp)
    rank = np.empty_like(sizes)
    rank[np.argsort(-sizes, kind="stable")] = np.arange(len(sizes))
    return rank[comp].astype(np.int64)


def point_spacing(xyz: np.ndarray, *, tree=None, sample: int = 2000, seed: int = 0) -> float:
    """The typical distance (m) between neighbouring points of a scene cloud, what the
    grouping's default ``cell`` is sized by: the median, over ``sample`` points drawn with
    ``seed``, of each one's distance to its **second**-nearest other point.

    The second, not the first: a surface that lies on a voxel boundary (a floor at z = 0, walls
    on round coordinates, noisy depth about a boundary) fills two voxel layers whose mean points
    are a millimetre or so apart, so most of its points' nearest neighbour is a twin across the
    boundary, and the nearest-neighbour median (3.4 mm on a 1,000-frame generated home fused at
    2 cm) says nothing of the spacing along the surface (2 cm) that a connected part must
    bridge. On a grid without twins the second-nearest neighbour is as near as the first.

    Args:
        xyz: ``[M,3]`` points, metres.
        tree: a ``scipy.spatial.cKDTree`` over ``xyz`` to reuse, or None to build one.
        sample: how many points to measure at (all when ``M`` is smaller).
        seed: the sample's seed.

    Returns:
        the spacing in metres; 0.01 for a cloud of fewer than 3 points.
    """
    xyz = np.asarray(xyz, np.float32)
    if len(xyz) < 3:
        return 0.01
    if tree is None:
        from scipy.spatial import cKDTree  # lazy: scipy.spatial only where a cloud is measured

        tree = cKDTree(xyz)
    idx = np.random.default_rng(seed).choice(len(xyz), min(sample, len(xyz)), replace=False)
    d, _ = tree.query(xyz[idx], k=3)
    return float(np.median(d[:, 2]))


def grouping_cell(config: ObjectConfig, spacing: float | None) -> float:
    """The grouping's cell (m): ``config.cell``, or by default 2.5 x ``spacing``
    (:func:`point_spacing`; 5 mm when None)."""
    return config.cell if config.cell is not None else 2.5 * float(spacing or 0.005)


def confident_points(ids: np.ndarray, best: np.ndarray, min_relative: float) -> np.ndarray:
    """``[M] bool``: points whose cosine ``best`` to their label ``ids`` is at least
    ``min_relative`` x the median cosine of the points that label wins."""
    ids = np.asarray(ids)
    best = np.asarray(best, np.float32)
    ok = np.zeros(len(ids), bool)
    for j in np.unique(ids):
        sel = ids == j
        med = float(np.median(best[sel]))
        ok[sel] = best[sel] >= min_relative * med if med > 0 else best[sel] > 0
    return ok


def instances_are_real(config: dict) -> bool:
    """Whether a run's instance head was trained on real instance ids: those the label source
    gave (ground-truth instance maps, detector instances), not ids derived from the class.

    The dataset builder stores only the ids its label source provides, so a run trained from a
    dataset has real ids unless its config says otherwise (``"instance_ids": "class"``).
    """
    return str(config.get("instance_ids", "source")) != "class"


def _make(idx, xyz, label_index, vocab, best, background, source, structure) -> SceneObject:
    p = xyz[idx].astype(np.float64)
    return SceneObject(
        id=-1,
        label=vocab[label_index],
        label_index=int(label_index),
        score=float(np.mean(best[idx])),
        centroid=p.mean(axis=0),
        box_min=p.min(axis=0),
        box_max=p.max(axis=0),
        point_count=int(len(idx)),
        indices=np.asarray(idx, np.int64),
        background=bool(background),
        source=source,
        structure=bool(structure),
    )


def group_objects(
    xyz: np.ndarray,
    ids: np.ndarray,
    best: np.ndarray,
    vocabulary: list[str],
    background: set[str] | frozenset[str] = frozenset(),
    instance: np.ndarray | None = None,
    config: ObjectConfig | None = None,
    point_spacing: float | None = None,
) -> list[SceneObject]:
    """Group a labelled scene cloud into objects (see the module docstring).

    Args:
        xyz: ``[M,3]`` scene points, metres, world frame.
        ids: ``[M] int`` best label per point (rows of ``vocabulary``); ``best``: ``[M]`` its
            cosine.
        vocabulary: label names; ``background``: the names of everything-else classes.
        instance: ``[M] int`` instance head ids (-1 none), or None (spatial clustering only).
        config: :class:`ObjectConfig`.
        point_spacing: the cloud's typical point spacing (m), for the default ``cell``.

    Returns:
        objects sorted by label then size (largest first), ``id`` = position in the list.
    """
    cfg = config or ObjectConfig()
    cfg.check()
    xyz = np.asarray(xyz, np.float32)
    ids = np.asarray(ids, np.int64)
    best = np.asarray(best, np.float32)
    cell = grouping_cell(cfg, point_spacing)
    ok = confident_points(ids, best, cfg.min_relative)
    is_bg = np.array([n in background for n in vocabulary], bool)
    parts: list[tuple[np.ndarray, int, str]] = []  # (points, label, source)
    rest = ok.copy()
    if instance is not None and cfg.use_instances:
        inst = np.asarray(instance, np.int64)
        claim = ok & (inst >= 0) & ~is_bg[ids]
        for k in np.unique(inst[claim]):
            # one object per (instance id, label): where the instance head puts points of two
            # labels under one id (a desk and the chair pushed under it), the semantic head
            # still tells them apart; a label with too few points of the id is left to the
            # spatial clustering below
            for j in np.unique(ids[claim & (inst == k)]):
                idx = np.flatnonzero(claim & (inst == k) & (ids == j))
                if len(idx) < cfg.min_points:
                    continue
                comp = connected_components(xyz[idx], cell)
                sizes = np.bincount(comp)
                keep = np.flatnonzero(sizes >= cfg.instance_min_fraction * len(idx))
                part = idx[np.isin(comp, keep)]
                rest[idx] = False
                if len(part) >= cfg.min_points:
                    parts.append((part, int(j), "instance"))
    for j in np.unique(ids[rest]):
        idx = np.flatnonzero(rest & (ids == j))
        comp = connected_components(xyz[idx], cell)
        for c in range(int(comp.max()) + 1 if len(comp) else 0):
            part = idx[comp == c]
            if len(part) < cfg.min_points:
                break  # components are numbered by decreasing size
            parts.append((part, int(j), "cluster"))
    out = [
        _make(p, xyz, j, vocabulary, best, is_bg[j], src, is_structure(vocabulary[j], background))
        for p, j, src in _drop_slivers(parts, best, cfg)
    ]
    out.sort(key=lambda o: (o.label_index, -o.point_count))
    for i, o in enumerate(out):
        o.id = i
    return out


def carved_parts(gone_xyz: np.ndarray, gone_label: np.ndarray, gone_in: np.ndarray, cell: float,
                 *, capture: int | None = None) -> list[tuple[int, int, np.ndarray]]:  # fmt: skip
    """The points carving removed (:class:`clipfields.runs.Observations` ``gone_*``), grouped
    as the scene's objects are: for each label and capture that carved them, the 26-connected
    parts at ``cell`` (:func:`connected_components`), largest first.

    Args:
        gone_xyz, gone_label, gone_in: ``[G,3]`` the carved points (metres, world frame),
            ``[G]`` their labels (vocabulary rows; -1, none, are left out) and the capture
            that carved them.
        cell: the grouping's cell, metres (:func:`grouping_cell`).
        capture: only the points this capture carved (None: every capture's).

    Returns:
        ``(label, capture, rows [n] int64 of the gone arrays)``, one per part.
    """
    label, where = np.asarray(gone_label), np.asarray(gone_in)
    ok = (label >= 0) if capture is None else (label >= 0) & (where == capture)
    out = []
    for j, k in sorted(set(zip(label[ok].tolist(), where[ok].tolist(), strict=True))):
        idx = np.flatnonzero(ok & (label == j) & (where == k))
        comp = connected_components(np.asarray(gone_xyz)[idx], cell)
        out += [(j, k, idx[comp == c]) for c in range(int(comp.max()) + 1)]
    return out


def remains_of_gone(objects: list[SceneObject], first_seen: np.ndarray, gone_xyz: np.ndarray,
                    gone_label: np.ndarray, gone_in: np.ndarray, cell: float) -> np.ndarray:  # fmt: skip
    """Which objects are the remains of a gone object: ``[K] bool``, one per object.

    Carving (:mod:`clipfields.update`) removes the points a later view saw through, but not an
    object's base, which depth cannot tell from the floor it stood on: there the field may
    still answer with the gone object's label (a ~90-point "potted plant" at the plant's foot).
    An object is such remains when its points all predate a carving (``first_seen`` of every
    one before its capture) and its centroid lies in the box, grown by ``cell``, of a part
    (:func:`carved_parts`) of the points of its label that carving removed, a part with more
    points than the object.

    Args:
        objects: the grouped objects (:func:`group_objects`).
        first_seen: ``[M] int`` the capture each scene point was first seen in.
        gone_xyz, gone_label, gone_in: the carved points, as :func:`carved_parts` takes them.
        cell: the grouping's cell, metres.
    """
    out = np.zeros(len(objects), bool)
    gone_label = np.asarray(gone_label)
    mine = np.isin(gone_label, [o.label_index for o in objects])  # labels no object has: none
    if not mine.any():
        return out
    xyz = np.asarray(gone_xyz)[mine]
    newest = [int(np.max(first_seen[o.indices])) for o in objects]
    for j, k, part in carved_parts(xyz, gone_label[mine], np.asarray(gone_in)[mine], cell):
        lo, hi = xyz[part].min(0) - cell, xyz[part].max(0) + cell
        for i, o in enumerate(objects):
            if (o.label_index == j and o.point_count < len(part) and newest[i] < k
                    and bool(np.all((o.centroid >= lo) & (o.centroid <= hi)))):  # fmt: skip
                out[i] = True
    return out


def _drop_slivers(parts, best, cfg: ObjectConfig):
    """The parts that pass the floors relative to the scene (:class:`ObjectConfig`
    ``min_label_fraction``, ``min_scene_fraction``, ``min_label_score``)."""
    if not parts:
        return []
    largest: dict[int, tuple[int, float]] = {}  # label -> (its largest part's size, score)
    for p, j, _ in parts:
        if len(p) > largest.get(j, (0, 0.0))[0]:
            largest[j] = (len(p), float(np.mean(best[p])))
    scene = float(np.median([n for n, _ in largest.values()]))
    keep = []
    for p, j, src in parts:
        n, sc = largest[j]
        if len(p) < cfg.min_label_fraction * n or len(p) < cfg.min_scene_fraction * scene:
            continue
        if float(np.mean(best[p])) < cfg.min_label_score * sc:
            continue
        keep.append((p, j, src))
    return keep


def is_structure(label: str, background=frozenset()) -> bool:
    """Whether ``label`` is a structure class (:data:`STRUCTURE_LABELS`, or one of the run's
    everything-else ``background`` names)."""
    return label in background or normalize_text(label) in STRUCTURE_LABELS


def names_structure(query_label_cos: np.ndarray, structure: np.ndarray,
                    threshold: float = STRUCTURE_NAME_COS) -> int | None:  # fmt: skip
    """The structure label a query names, or None.

    Args:
        query_label_cos: ``[L]`` the query's text cosine to each vocabulary label.
        structure: ``[L] bool`` which labels are structure classes.
        threshold: :data:`STRUCTURE_NAME_COS`.

    Returns:
        the label index when the label nearest the query is a structure class at cosine
        ``>= threshold``, else None.
    """
    c = np.asarray(query_label_cos, np.float64)
    if len(c) == 0:
        return None
    j = int(np.argmax(c))
    return j if bool(np.asarray(structure)[j]) and c[j] >= threshold else None


def object_index(objects: list[SceneObject], num_points: int) -> np.ndarray:
    """``[M] int64``: the object each scene point belongs to, -1 none."""
    owner = np.full(num_points, -1, np.int64)
    for o in objects:
        owner[o.indices] = o.id
    return owner


def mean_operator(owner: np.ndarray, n_objects: int) -> sparse.csr_matrix:
    """``[n_objects, M]`` sparse float64: row ``o`` holds ``1 / |o|`` at each of object ``o``'s
    points, so ``op @ scores`` is every object's mean score in one pass over the points (built
    once per scene: a query then pays one sparse product, not a mask, two gathers and two
    bincounts over the M points)."""
    owner = np.asarray(owner)
    pts = np.flatnonzero(owner >= 0)
    of = owner[pts]
    cnt = np.bincount(of, minlength=n_objects)
    vals = 1.0 / np.maximum(cnt, 1)[of]
    return sparse.csr_matrix((vals, (of, pts)), shape=(n_objects, len(owner)))


def object_means(
    scores: np.ndarray, owner: np.ndarray, n_objects: int, op: sparse.csr_matrix | None = None
) -> np.ndarray:
    """``[n_objects]`` mean of per-point ``scores [M]`` over each object's points (0 for an
    object without points); ``op``: :func:`mean_operator` of ``owner``, when built already."""
    op = mean_operator(owner, n_objects) if op is None else op
    return op @ np.asarray(scores, np.float64)


@dataclass
class ObjectAnswer:
    """The object-level part of an answer (see :func:`rank_objects`).

    Attributes:
        order: ids of the objects that may answer (structure objects only when the query names
            them), best first.
        mean: ``[n_objects]`` mean query score over each object's points.
        relative: ``[n_objects]`` semantic relative score (mean semantic cosine over the
            object's own score, that own score floored at the scene's median: see the module
            docstring).
        best_relative: the score the found rule judges: the best object's label score
            (``rank_by="label"``), else the relative score of the best object of the semantic
            ranking (relative score times support) among those in ``order`` (NaN: none).
        support: ``[n_objects]`` the ranking's support weight of each object.
        label: ``[n_objects]`` the query's text cosine to each object's label (``rank_by=
            "label"``), or None.
    """

    order: np.ndarray
    mean: np.ndarray
    relative: np.ndarray
    best_relative: float
    support: np.ndarray | None = None
    label: np.ndarray | None = None


def rank_objects(
    objects: list[SceneObject],
    owner: np.ndarray,
    scores: np.ndarray,
    semantic_scores: np.ndarray,
    rank_by: str = "relative",
    *,
    op: sparse.csr_matrix | None = None,
    structure_label: int | None = None,
    support_fraction: float = SUPPORT_FRACTION,
    label_scores: np.ndarray | None = None,
) -> ObjectAnswer:
    """Rank objects for one query.

    Args:
        objects, owner: from :func:`group_objects` / :func:`object_index`.
        scores: ``[M]`` the query's scores in its mode; ``semantic_scores``: ``[M]`` the query's
            semantic cosines (the same array in semantic mode).
        rank_by: ``"label"`` (the query's text cosine to the object's label, ``label_scores``;
            between objects of one label, the relative score times support), ``"relative"``
            (semantic relative score) or ``"mean"`` (mean of ``scores``), these two times the
            object's support weight; ties (two instances of one class) put the larger object
            first.
        op: :func:`mean_operator` of ``owner``, when built already (a memory keeps one).
        structure_label: the structure label the query names (:func:`names_structure`): its
            objects may answer; other structure objects never do.
        support_fraction: an object of ``n`` points weighs ``n / (n + n0)``, ``n0`` this
            fraction of the median point count of the objects that may answer.
        label_scores: ``[L]`` the query's text cosine to each vocabulary label (``rank_by=
            "label"``).
    """
    n = len(objects)
    if n == 0:
        e = np.zeros(0)
        return ObjectAnswer(np.zeros(0, np.int64), e, e, float("nan"), e)
    own = np.array([max(o.score, 1e-6) for o in objects])
    size = np.array([o.point_count for o in objects], np.float64)
    ok = np.array([not o.structure or o.label_index == structure_label for o in objects])
    op = mean_operator(owner, n) if op is None else op
    mean = object_means(scores, owner, n, op)
    sem = mean if semantic_scores is scores else object_means(semantic_scores, owner, n, op)
    base = ok if ok.any() else np.ones(n, bool)
    rel = sem / np.maximum(own, float(np.median(own[base])))
    n0 = support_fraction * float(np.median(size[base]))
    support = size / (size + n0) if n0 > 0 else np.ones(n)
    cand = np.flatnonzero(ok)
    if rank_by == "label":
        if label_scores is None:
            raise ValueError("rank_by='label' needs label_scores")
        lab = np.asarray(label_scores, np.float64)[[o.label_index for o in objects]]
        within = rel * support
        order = cand[np.lexsort((-size[cand], -np.round(within[cand], 6),
                                 -np.round(lab[cand], 6)))]  # fmt: skip
        best = float(lab[order[0]]) if len(order) else float("nan")
        return ObjectAnswer(order.astype(np.int64), mean, rel, best, support, lab)
    key = (rel if rank_by == "relative" else mean) * support
    order = cand[np.lexsort((-size[cand], -np.round(key[cand], 6)))]
    # the found rule judges the semantic ranking's best object, whatever mode ranked
    best = float(rel[cand[np.argmax((rel * support)[cand])]]) if len(cand) else float("nan")
    return ObjectAnswer(order.astype(np.int64), mean, rel, best, support)


def reference_near(E, L, names, vocabulary, near: float) -> np.ndarray:
    """``[R] bool``: the reference names (``E [R,D]``) taken to be in the scene: text cosine
    ``>= near`` to a vocabulary label (``L [V,D]``), or the same name once normalised."""
    own = {normalize_text(v) for v in vocabulary}
    same = np.array([normalize_text(n) in own for n in names], bool)
    if len(L) == 0:
        return same
    return same | ((np.asarray(E) @ np.asarray(L).T).max(axis=1) >= near)


__all__ = [
    "FOUND_MARGIN",
    "FOUND_NEAR",
    "COCO80",
    "REFERENCE_NAMES",
    "STRUCTURE_LABELS",
    "STRUCTURE_NAME_COS",
    "SUPPORT_FRACTION",
    "FoundRule",
    "ObjectAnswer",
    "ObjectConfig",
    "SceneObject",
    "carved_parts",
    "confident_points",
    "connected_components",
    "group_objects",
    "grouping_cell",
    "instances_are_real",
    "is_structure",
    "names_structure",
    "object_index",
    "mean_operator",
    "object_means",
    "point_spacing",
    "rank_objects",
    "reference_near",
    "remains_of_gone",
]
