"""What the memory's queries return, and the scoring helpers they share.

:class:`QueryResult` (a text or image query's answer) and :class:`SegmentResult` (per-pixel
labels of a view), both JSON-ready through ``to_json()``; :func:`not_found_reason` (one line
for a query :attr:`QueryResult.found` says is not in the scene); :func:`top_k_distinct`
(spatially distinct top-k answers, greedy non-maximum suppression); and the small numeric
helpers the query modules share (``l2n``: L2 normalisation, ``zscore``: standardisation).
"""

from __future__ import annotations

from dataclasses import dataclass
from dataclasses import field as dataclass_field

import numpy as np

from clipfields.objects import SceneObject


def l2n(x: np.ndarray) -> np.ndarray:
    """``x`` as float32 with each row (last axis) scaled to unit L2 norm."""
    x = np.asarray(x, dtype=np.float32)
    return x / np.maximum(np.linalg.norm(x, axis=-1, keepdims=True), 1e-12)


def zscore(s: np.ndarray) -> np.ndarray:
    """``s`` standardised over its entries (float32; a flat ``s`` gives zeros)."""
    s = np.asarray(s, dtype=np.float32)
    return (s - s.mean()) / max(float(s.std()), 1e-6)


@dataclass
class QueryResult:
    """The answer to a text or image query.

    Attributes:
        query: the text (``"<image>"`` for :meth:`~clipfields.memory.Memory.localize`).
        mode: ``"semantic"``, ``"visual"``, ``"both"`` or ``"image"``.
        best: ``[3]`` float64, the best object's answer point (its ``best_point``; the best
            point overall when the scene has no objects), metres, world frame.
        score: its score (cosine in [-1, 1]; a weighted sum of z-scores for ``"both"``).
        best_index: its row in the scene cloud.
        top_k: spatially distinct answers, best first: dicts ``{"xyz": [3], "score", "index"}``.
        scores: ``[M] float32`` score of every scene point.
        weights: ``(semantic, visual)`` weights for ``"both"``, else None.
        nms_radius: the suppression radius used for ``top_k`` (m).
        objects: distinct objects, best first (at most ``top_k``): the
            :meth:`~clipfields.objects.SceneObject.to_json` dicts plus ``query_score`` (mean
            query score over the object's points), ``relative_score`` (see
            :mod:`clipfields.objects`), ``label_score`` (semantic text queries: the query's
            text cosine to the object's label, what ranks them) and ``best_point`` ``{"xyz",
            "score", "index"}`` (:func:`~clipfields.memory._query.answer_point`: the point of
            the object's top-scoring quarter nearest that quarter's centroid).
        found: whether what the query asks for is in the scene (:class:`~clipfields.objects.
            FoundRule`); None for image queries (no calibrated rule).
        found_rule: the rule's evidence (``score``: the best object's label score, ``reference`` and
            ``reference_score``: the best reference name not near the scene and the query's
            cosine to it, ``margin``, ``near``); None for image queries.
        object: the best object's :class:`~clipfields.objects.SceneObject`, or None.
        seen_gone: when not found and a later capture carved away what the query asks for
            (an updated memory, :mod:`clipfields.update`): ``{"label", "xyz": [3] metres (its
            last place), "points", "last_seen" and "gone_in" (capture numbers),
            "label_score"}``; None otherwise (never seen, or found).
    """

    query: str
    mode: str
    best: np.ndarray
    score: float
    best_index: int
    top_k: list[dict]
    scores: np.ndarray
    weights: tuple[float, float] | None = None
    nms_radius: float = 0.1
    objects: list[dict] = dataclass_field(default_factory=list)
    found: bool | None = None
    found_rule: dict | None = None
    object: SceneObject | None = None
    seen_gone: dict | None = None

    def to_json(self, include_scores: bool = False) -> dict:
        """``{"query", "mode", "best": [x,y,z], "score", "top_k": [...], "nms_radius",
        "objects": [...], "found", "found_rule": {...}, "seen_gone"}`` (+ ``"weights"``;
        ``"scores"`` when asked: one float per scene point)."""
        out = {
            "query": self.query,
            "mode": self.mode,
            "best": [float(v) for v in self.best],
            "score": float(self.score),
            "top_k": self.top_k,
            "nms_radius": self.nms_radius,
            "found": self.found,
            "found_rule": self.found_rule,
            "seen_gone": self.seen_gone,
            "objects": self.objects,
        }
        if self.weights is not None:
            out["weights"] = list(self.weights)
        if include_scores:
            out["scores"] = self.scores.astype(float).tolist()
        return out


@dataclass
class SegmentResult:
    """Per-pixel labels of a posed view.

    Attributes:
        labels: ``[H,W] int32`` index into ``label_names``; -1 where the pixel has no depth
            (with ``unknown``, the last name is ``"unknown"``: see :meth:`~clipfields.memory.Memory.segment`).
        scores: ``[H,W] float32`` cosine of the winning label; NaN where no depth.
        label_names: the labels the ids index.
        instance: ``[H,W] int32`` instance ids (-1 none / no depth), or None when the run has
            no instance head.
        method: how point features were obtained (``"nearest"``, ``"field"`` or
            ``"nearest+field"``; see :meth:`~clipfields.memory.Memory.segment`).
        field_pixels: how many pixels needed a pass through the network.
    """

    labels: np.ndarray
    scores: np.ndarray
    label_names: list[str]
    instance: np.ndarray | None = None
    method: str = "nearest"
    field_pixels: int = 0

    def to_json(self) -> dict:
        """Summary: label names and pixel counts per label (no per-pixel data)."""
        ids, cnt = np.unique(self.labels[self.labels >= 0], return_counts=True)
        return {
            "label_names": list(self.label_names),
            "height": int(self.labels.shape[0]),
            "width": int(self.labels.shape[1]),
            "pixels": {self.label_names[int(i)]: int(c) for i, c in zip(ids, cnt, strict=True)},
            "no_depth": int((self.labels < 0).sum()),
            "method": self.method,
            "has_instances": self.instance is not None,
        }


def not_found_reason(res: QueryResult) -> str:
    """One line saying why :attr:`QueryResult.found` is false."""
    ev = res.found_rule or {}
    if ev.get("score") is None:
        return "the scene has no objects"
    ref = ev.get("reference")
    return (
        f"its best object ({res.object.label if res.object else '?'}) scores "
        f"{ev['score']:.2f}, not {ev['margin']:+.2f} above the {ev['reference_score']:.2f} "
        f"of {ref!r}, a thing not in the scene"
    )


def top_k_distinct(xyz: np.ndarray, scores: np.ndarray, k: int, radius: float) -> np.ndarray:
    """Indices of up to ``k`` best-scoring points, each at least ``radius`` m from every better
    one kept (greedy non-maximum suppression over the best ``max(2000, 200k)`` candidates).

    The candidates are visited best first in blocks of 256: a block's points are first checked
    against the points kept so far, then against each other as they are kept, so a query whose
    answers lie among its first few hundred candidates never measures the other ones."""
    n = len(scores)
    c = min(n, max(2000, 200 * k))
    cand = np.argpartition(-scores, c - 1)[:c] if c < n else np.arange(n)
    cand = cand[np.argsort(-scores[cand], kind="stable")]
    if radius <= 0:
        return cand[:k]
    r2 = radius * radius
    keep: list[int] = []
    kept = np.empty((0, 3), np.float64)
    for start in range(0, len(cand), 256):
        block = cand[start : start + 256]
        P = xyz[block].astype(np.float64)
        alive = ((P[:, None, :] - kept[None, :, :]) ** 2).sum(axis=2).min(
            axis=1, initial=np.inf
        ) >= r2
        for j in np.flatnonzero(alive):
            if not alive[j]:
                continue
            keep.append(int(block[j]))
            if len(keep) == k:
                return np.asarray(keep, dtype=np.int64)
            kept = np.vstack([kept, P[j]])
            alive &= ((P - P[j]) ** 2).sum(axis=1) >= r2
    return np.asarray(keep, dtype=np.int64)
