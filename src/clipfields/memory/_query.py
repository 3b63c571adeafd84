"""Text and image queries: where in the scene is what a text names or an image shows.

The bodies of :meth:`~clipfields.memory.Memory.query` and
:meth:`~clipfields.memory.Memory.localize`, as functions of the memory they answer over
(``mem``): scoring the scene points against the query's embedding (one chunked pass over the
feature store), combining the semantic and visual scores (``"both"``: weighted z-scores), and
turning the scores into a :class:`~clipfields.memory.QueryResult` (spatially distinct top-k
points, ranked objects, the "not here" rule's verdict). Also the query modes and weight presets,
and :func:`load_image` (an image query's input).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from clipfields.errors import ClipFieldsError
from clipfields.memory._result import QueryResult, l2n, top_k_distinct, zscore
from clipfields.objects import is_structure, names_structure, rank_objects, reference_near

MODES = ("semantic", "visual", "both")
WEIGHT_PRESETS = {"balanced": (1.0, 1.0), "literal": (10.0, 1.0), "visual": (1.0, 10.0)}


def _check_query(text, mode) -> str:
    """The query text, stripped; :class:`ClipFieldsError` for an empty one or a bad mode."""
    if not isinstance(text, str) or not text.strip():
        raise ClipFieldsError("the query is empty; ask for something, e.g. 'tissue box'")
    if mode not in MODES:
        raise ClipFieldsError(f"unknown query mode {mode!r}; use one of {', '.join(MODES)}")
    return text.strip()


def query_many(mem, texts, *, mode, top_k, nms_radius, weights) -> list[QueryResult]:
    """:meth:`~clipfields.memory.Memory.query_many` over ``mem``: the results of
    :func:`query` for each of ``texts``, with the semantic scores of all of them in one pass
    over the feature store (``[M,n]``: the store is read once, not once a text)."""
    texts = [_check_query(t, mode) for t in texts]
    if mode != "semantic" or len(texts) < 2:
        return [query(mem, t, mode=mode, top_k=top_k, nms_radius=nms_radius, weights=weights)
                for t in texts]  # fmt: skip
    q = mem.query_embeddings(texts, "text")  # [n,D]: the new texts' prompts in one batch
    sem = mem._scores("semantic", q)  # [M,n]
    out = []
    for j, t in enumerate(texts):
        s = np.ascontiguousarray(sem[:, j])  # its own [M] (a result keeps its scores)
        out.append(result(mem, t, mode, s, top_k=top_k, nms_radius=nms_radius, semantic=s,
                          query_embedding=q[j : j + 1]))  # fmt: skip
    return out


def query(mem, text, *, mode, top_k, nms_radius, weights) -> QueryResult:
    """:meth:`~clipfields.memory.Memory.query` over ``mem`` (arguments as there)."""
    text = _check_query(text, mode)
    w = None
    if mode != "semantic":
        mem._require_visual(f"a {mode} query")
    q = mem.query_embedding(text, "text")
    sem = mem._scores("semantic", q)[:, 0]
    if mode == "semantic":
        s = sem
    else:
        v = mem._scores("visual", mem.query_embedding(text, "clip"))[:, 0]
        if mode == "visual":
            s = v
        else:
            w = parse_weights(weights)
            s = w[0] * zscore(sem) + w[1] * zscore(v)
    return result(
        mem,
        text,
        mode,
        s,
        top_k=top_k,
        nms_radius=nms_radius,
        w=w,
        semantic=sem,
        query_embedding=q,
    )


def parse_weights(weights) -> tuple[float, float]:
    """``(semantic, visual)`` weights from a :data:`WEIGHT_PRESETS` name or a pair."""
    if isinstance(weights, str):
        if weights not in WEIGHT_PRESETS:
            raise ClipFieldsError(
                f"unknown weights {weights!r}; use {', '.join(WEIGHT_PRESETS)} or (s, v)"
            )
        return WEIGHT_PRESETS[weights]
    w = tuple(float(x) for x in weights)
    if len(w) != 2 or min(w) < 0 or sum(w) <= 0:
        raise ClipFieldsError(f"weights must be two non-negative numbers, got {weights}")
    return w


def result(
    mem, text, mode, s, *, top_k, nms_radius, w=None, semantic=None, query_embedding=None
) -> QueryResult:
    """The :class:`~clipfields.memory.QueryResult` of scores ``s [M]`` over ``mem``'s scene
    points: top-k distinct points, ranked objects and (given the text's ``query_embedding``)
    the found rule's verdict; ``semantic [M]``, the semantic scores objects are judged by
    (default ``s``)."""
    if int(top_k) < 1:
        raise ClipFieldsError(f"top_k must be >= 1, got {top_k}")
    if nms_radius < 0:
        raise ClipFieldsError(f"nms_radius must be >= 0, got {nms_radius}")
    s = np.asarray(s, dtype=np.float32)
    keep = top_k_distinct(mem.xyz, s, int(top_k), float(nms_radius))
    top = [
        {"xyz": [float(c) for c in mem.xyz[i]], "score": float(s[i]), "index": int(i)} for i in keep
    ]
    objs, owner = mem.objects()
    sem = s if semantic is None else np.asarray(semantic, np.float32)
    named, label_scores = None, None  # the structure label the query names (walls answer
    if query_embedding is not None:  # only "the wall"); the query's cosine to each label
        label_scores = mem.label_embeddings @ query_embedding.reshape(-1)
        named = names_structure(label_scores, structure_mask(mem))
    rank_by = "mean" if mode != "semantic" else "relative" if label_scores is None else "label"
    ans = rank_objects(objs, owner, s, sem, rank_by=rank_by, op=mem.object_mean_operator(),
                       structure_label=named, label_scores=label_scores)  # fmt: skip
    ranked = []
    for oid in ans.order[: int(top_k)]:
        o = objs[int(oid)]
        b = answer_point(mem.xyz, o.indices, s)
        ranked.append(
            o.to_json()
            | {
                "query_score": float(ans.mean[oid]),
                "relative_score": float(ans.relative[oid]),
                **({} if ans.label is None else {"label_score": float(ans.label[oid])}),
                "best_point": {
                    "xyz": [float(c) for c in mem.xyz[b]],
                    "score": float(s[b]),
                    "index": b,
                },
            }
        )
    best_obj = objs[int(ans.order[0])] if len(ans.order) else None
    b = ranked[0]["best_point"]["index"] if ranked else int(keep[0])
    found, evidence, gone = None, None, None
    if query_embedding is not None:
        q_ref = reference(mem)[0] @ query_embedding.reshape(-1)
        found, evidence = mem.found_rule.decide(ans.best_relative, q_ref, reference(mem)[1])
    if found is False and label_scores is not None:
        here = None if ans.label is None or not len(ans.order) else float(ans.label[ans.order[0]])
        gone = seen_gone(mem, label_scores, here)
    return QueryResult(
        query=text,
        mode=mode,
        best=mem.xyz[b].astype(np.float64),
        score=float(s[b]),
        best_index=b,
        top_k=top,
        scores=s,
        weights=w,
        nms_radius=float(nms_radius),
        objects=ranked,
        found=found,
        found_rule=evidence,
        object=best_obj,
        seen_gone=gone,
    )


def seen_gone(mem, label_scores: np.ndarray, here: float | None) -> dict | None:
    """Where what a query asks for was seen before later views carved it away
    (:class:`~clipfields.runs.Observations`), or None: the carved points' label closest to the
    query in text (``label_scores [L]``: the query's cosine to each label), when it is closer
    than the label of the best object still here (``here``); structure and the everything-else
    class never count. ``{"label", "xyz": [3] (the centroid of that label's points the latest
    carving removed, metres), "points", "last_seen", "gone_in", "label_score"}``."""
    obs = mem.observations
    if obs is None or not len(obs.gone_label):
        return None
    ok = (obs.gone_label >= 0) & ~structure_mask(mem)[np.maximum(obs.gone_label, 0)]
    if not ok.any():
        return None
    cand = np.unique(obs.gone_label[ok])
    j = int(cand[np.argmax(label_scores[cand])])
    r = float(label_scores[j])
    if here is not None and here >= r:
        return None
    sel = ok & (obs.gone_label == j)
    sel &= obs.gone_in == obs.gone_in[sel].max()
    return {
        "label": mem.vocabulary[j],
        "xyz": [float(v) for v in obs.gone_xyz[sel].mean(axis=0)],
        "points": int(sel.sum()),
        "last_seen": int(obs.gone_last_seen[sel].max()),
        "gone_in": int(obs.gone_in[sel].max()),
        "label_score": r,
    }


def structure_mask(mem) -> np.ndarray:
    """``[L] bool``: which of the run's labels are structure classes (:func:`~clipfields.
    objects.is_structure`)."""
    bg = set(mem.background)
    return np.array([is_structure(n, bg) for n in mem.vocabulary], bool)


def answer_point(xyz: np.ndarray, idx: np.ndarray, s: np.ndarray, top: float = 0.75) -> int:
    """The point an object answers with: of its points ``idx`` (rows of ``xyz [M,3]``, metres)
    scoring at least the ``top`` quantile of their scores ``s``, the one nearest those points'
    centroid: inside the object's best-matching part, away from its edges, where the single
    best-scoring point can sit on a boundary the field blurred (on the APC shelf it fell on
    the shelf beside the chenille stems)."""
    idx = np.asarray(idx, np.int64)
    sc = s[idx]
    core = idx[sc >= np.quantile(sc, top)]
    p = xyz[core].astype(np.float64)
    return int(core[int(np.argmin(((p - p.mean(axis=0)) ** 2).sum(axis=1)))])


def reference(mem) -> tuple[np.ndarray, np.ndarray]:
    """``(E [R,Dt], near [R] bool)``: the found rule's reference names embedded with the
    run's text encoder, and which are near a label of the run's vocabulary (the whole of it:
    a label whose object the grouping lost is still no reference for itself; memoised for the
    rule's names and ``near``: a memory given another rule recomputes them)."""
    rule = mem.found_rule
    key = (rule.reference, float(rule.near))  # cheap per query: names() follows reference
    with mem._objects_lock:
        ref = mem._ref
    if ref is None or ref[0] != key:
        names = list(rule.names())
        E = mem.embed_kept(names)
        near = reference_near(E, mem.label_embeddings, names, mem.vocabulary, key[1])
        ref = (key, (E, near))
        with mem._objects_lock:
            mem._ref = ref
    return ref[1]


def localize(mem, image, *, top_k, nms_radius) -> QueryResult:
    """:meth:`~clipfields.memory.Memory.localize` over ``mem`` (arguments as there)."""
    mem._require_visual("localizing an image")
    img = load_image(image)
    enc = mem._encoder("clip")
    e = l2n(enc.encode_images([img]))
    s = mem._scores("visual", e)[:, 0]
    return result(mem, "<image>", "image", s, top_k=top_k, nms_radius=nms_radius)


def load_image(image) -> np.ndarray:
    """``[H,W,3] uint8`` from an array or an image file path."""
    if isinstance(image, str | Path):
        p = Path(image)
        if not p.is_file():
            raise ClipFieldsError(f"{p}: image not found")
        try:
            from PIL import Image

            with Image.open(p) as im:
                return np.asarray(im.convert("RGB"))
        except Exception as e:
            raise ClipFieldsError(f"{p}: cannot read image ({type(e).__name__}: {e})") from None
    a = np.asarray(image)
    if a.ndim == 2:
        a = np.repeat(a[..., None], 3, axis=2)
    if a.ndim != 3 or a.shape[2] not in (3, 4) or a.size == 0:
        raise ClipFieldsError(f"image must be [H,W,3], got shape {a.shape}")
    if a.dtype != np.uint8:
        a = np.clip(a * (255.0 if a.max() <= 1.0 else 1.0), 0, 255).astype(np.uint8)
    return np.ascontiguousarray(a[..., :3])


# --------------------------------------------------------------------------------- loading
