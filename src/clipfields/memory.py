"""The semantic memory: a trained run folder, queried by text, image, view and goal.

``mem = clipfields.load(PATH)`` opens a run folder or an exported memory
(:func:`clipfields.export.export_memory`): the scene cloud (``scene.safetensors``: the
voxel-downsampled capture, ``xyz [M,3]`` metres, ``rgb [M,3]``) and the field's outputs at the
scene points, kept in a compact feature store (:mod:`clipfields.store`: projected, int8 with a
scale per point, memory-mapped, searched in chunks). A run computes its store once, in chunks,
into ``RUN_DIR/cache/points-<key>.safetensors`` (``key``: the sha256 of ``model.safetensors``
and of ``scene.safetensors`` and the store settings, so a retrained run never reuses stale
features; written atomically); an exported memory carries its own (``features.safetensors``).
The field itself is loaded on first use only (views far from the cloud), so a query needs the
store, the scene and the text encoder, nothing else. A query is then one pass over the store.

Queries (all return plain data, JSON-ready through ``to_json()``):

- :meth:`Memory.query` (text): ``"semantic"`` scores each scene point by the cosine between the
  text encoder's embedding of the query (the run's Sentence-BERT) and the semantic head;
  ``"visual"`` by the cosine between CLIP's text embedding and the visual head; ``"both"``
  standardises each score over the scene (z-scores: CLIP cosines span ~0.1 where Sentence-BERT's
  span ~1, so raw weights would mean "semantic only") and adds them with weights, default
  ``1:1`` (neutral: the kind of query is not known). ``weights="literal"`` (10:1) and
  ``"visual"`` (1:10) are the reference demo's choices for literal and appearance queries.
- objects: the scene is grouped into objects once (:mod:`clipfields.objects`: the instance head
  where it was trained on real instance ids, else connected components of confidently-labelled
  points); a query ranks them (``objects``), says whether what it asks for is there at all
  (``found``, a calibrated rule) and answers ``best`` = the best-scoring point *inside the best
  object*.
- top-k answers are spatially distinct: greedy non-maximum suppression keeps a point only if no
  better-scoring kept point lies within ``nms_radius`` (default 0.1 m, about one object).
- texts: queries and label lists go through :func:`clipfields.text.normalize_text` (the rule the
  dataset builder applies to label names), so ``kleenex_tissue_box`` and ``Kleenex tissue box``
  are the text the field was trained on.
- :meth:`Memory.segment`: per-pixel labels of a posed depth view (open vocabulary).
- :meth:`Memory.localize`: a CLIP image embedding against the visual head.
- :meth:`Memory.look_at`: a standing pose for a mobile robot (:mod:`clipfields.navigation`).
- :meth:`Memory.export_ply` / :meth:`Memory.render_png`: heatmaps (:mod:`clipfields.render`).
"""

from __future__ import annotations

import json
import threading
from collections import OrderedDict
from dataclasses import dataclass
from dataclasses import field as dataclass_field
from pathlib import Path

import numpy as np
import torch

from clipfields import render
from clipfields.encoders import ClipEncoder, TextEncoder
from clipfields.errors import ClipFieldsError, RunError
from clipfields.export import MEMORY_FILE, load_exported_field, open_exported
from clipfields.geometry import intrinsics_problem, rigid_problem, unproject
from clipfields.navigation import check_plan_options, estimate_floor, plan_look_at
from clipfields.objects import (
    FoundRule,
    ObjectConfig,
    SceneObject,
    group_objects,
    instances_are_real,
    object_index,
    rank_objects,
)
from clipfields.render import heatmap_ply
from clipfields.store import CACHE_VERSION, FeatureStore, StoreConfig, read_scene, run_store
from clipfields.text import DEFAULT_TEMPLATE, TEMPLATES, normalize_text
from clipfields.train import check_field_files, load_field, read_run_config

MODES = ("semantic", "visual", "both")
WEIGHT_PRESETS = {"balanced": (1.0, 1.0), "literal": (10.0, 1.0), "visual": (1.0, 10.0)}
#: :func:`check_view`'s plausibility limits: the largest ``|pixel offset| / focal length`` and
#: the largest pose translation / back-projected coordinate (metres).
MAX_RAY_SLOPE = 1e4
MAX_COORD_M = 1e6


def _l2n(x: np.ndarray) -> np.ndarray:
    x = np.asarray(x, dtype=np.float32)
    return x / np.maximum(np.linalg.norm(x, axis=-1, keepdims=True), 1e-12)


def check_view(depth, pose, K) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Validate a posed depth view; returns ``(depth [H,W] f32, pose [4,4] f64, K [3,3] f64)``.

    Raises:
        ClipFieldsError: depth not ``[H,W]``; a non-rigid pose; intrinsics that are not a
            pinhole matrix, or whose principal point lies outside the image or more than 25% of
            the image size from its centre (intrinsics of another resolution).
    """
    depth = np.asarray(depth)
    if depth.ndim != 2 or depth.size == 0:
        raise ClipFieldsError(f"depth must be a [H,W] image, got shape {depth.shape}")
    depth = depth.astype(np.float32)
    if not np.all(np.isfinite(depth)):
        depth = np.where(np.isfinite(depth), depth, 0.0).astype(np.float32)
    h, w = depth.shape
    prob = rigid_problem(pose)
    if prob:
        raise ClipFieldsError(prob)
    K = np.asarray(K, dtype=np.float64)
    prob = intrinsics_problem(K, w, h)
    if prob:
        raise ClipFieldsError(f"intrinsics do not fit the {w}x{h} depth image: {prob}")
    cx, cy = K[0, 2], K[1, 2]
    # rays steeper than this (a field of view over ~179.99 degrees) are a broken K, and would
    # back-project to points far beyond float32 (fx = 1e-300: infinite points)
    for f, half, name in (
        (K[0, 0], max(cx, w - 1 - cx), "fx"),
        (K[1, 1], max(cy, h - 1 - cy), "fy"),
    ):
        if half / f > MAX_RAY_SLOPE:
            raise ClipFieldsError(
                f"intrinsics do not fit the {w}x{h} depth image: {name}={f:g} pixels is "
                f"implausibly small (rays up to {half / f:.3g} times wider than deep)"
            )
    t = np.asarray(pose, dtype=np.float64)[:3, 3]
    if np.abs(t).max() > MAX_COORD_M:
        raise ClipFieldsError(
            f"pose translation {t.tolist()} is implausibly far (over {MAX_COORD_M:g} m from the "
            "origin)"
        )
    if abs(cx - (w - 1) / 2) > 0.25 * w or abs(cy - (h - 1) / 2) > 0.25 * h:
        raise ClipFieldsError(
            f"intrinsics do not fit the {w}x{h} depth image: principal point ({cx:g}, {cy:g}) "
            f"is far from the image centre ({(w - 1) / 2:g}, {(h - 1) / 2:g}); are they for "
            "another resolution?"
        )
    return depth, np.asarray(pose, dtype=np.float64), K


@dataclass
class QueryResult:
    """The answer to a text or image query.

    Attributes:
        query: the text (``"<image>"`` for :meth:`Memory.localize`).
        mode: ``"semantic"``, ``"visual"``, ``"both"`` or ``"image"``.
        best: ``[3]`` float64, the best-scoring scene point inside the best object (the best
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
            :mod:`clipfields.objects`) and ``best_point`` ``{"xyz", "score", "index"}``.
        found: whether what the query asks for is in the scene (:class:`~clipfields.objects.
            FoundRule`); None for image queries (no calibrated rule).
        found_rule: the rule's evidence (``score``: best relative score, ``reference`` and
            ``reference_score``: the best reference name not near the scene and the query's
            cosine to it, ``margin``, ``near``); None for image queries.
        object: the best object's :class:`~clipfields.objects.SceneObject`, or None.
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

    def to_json(self, include_scores: bool = False) -> dict:
        """``{"query", "mode", "best": [x,y,z], "score", "top_k": [...], "nms_radius",
        "objects": [...], "found", "found_rule": {...}}`` (+ ``"weights"``;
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
            (with ``unknown``, the last name is ``"unknown"``: see :meth:`Memory.segment`).
        scores: ``[H,W] float32`` cosine of the winning label; NaN where no depth.
        label_names: the labels the ids index.
        instance: ``[H,W] int32`` instance ids (-1 none / no depth), or None when the run has
            no instance head.
        method: how point features were obtained (``"nearest"``, ``"field"`` or
            ``"nearest+field"``; see :meth:`Memory.segment`).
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


class Memory:
    """A queryable semantic memory over a scene cloud.

    Usually made by :func:`load`; can be built from arrays (tests, servers).

    Args:
        xyz: ``[M,3]`` scene points (metres, world frame); ``rgb``: ``[M,3] uint8`` or None.
        features: a :class:`~clipfields.store.FeatureStore` (what :func:`load` gives), or the
            field outputs at the scene points as arrays: ``"semantic" [M,Dt]`` (required),
            ``"visual" [M,Dc]`` (optional), ``"instance" [M] int32`` ids (-1 none, optional),
            L2-normalised here and held as they are
            (:meth:`~clipfields.store.FeatureStore.from_arrays`).
        vocabulary: the run's labels; ``label_embeddings``: ``[L,Dt]`` their text embeddings.
        text_encoder, clip_encoder: objects with ``encode(list[str])`` resp.
            ``encode_text`` / ``encode_images``, or zero-argument callables building them on
            first use, or None (a query that needs one then raises).
        field: the :class:`~clipfields.field.model.ClipField` for views far from the cloud, or
            a zero-argument callable loading it on first use, or None.
        run_dir, config: the run folder and its ``config.json`` (informational; its
            ``"instance_ids"`` says whether the instance head's ids are real, see
            :func:`clipfields.objects.instances_are_real`).
        clip_reason: why the run has no visual head (for the error message).
        background: the vocabulary's everything-else class name(s) (a name, a list, or None:
            ``"background"`` when the vocabulary has it).
        object_config: :class:`~clipfields.objects.ObjectConfig` (grouping into objects).
        found_rule: :class:`~clipfields.objects.FoundRule` (the "not here" decision).
        prompt_template: a :data:`clipfields.text.TEMPLATES` name wrapping text queries
            (default :data:`clipfields.text.DEFAULT_TEMPLATE`).
    """

    def __init__(
        self,
        xyz,
        rgb,
        features: dict,
        vocabulary,
        label_embeddings,
        text_encoder=None,
        clip_encoder=None,
        field=None,
        run_dir=None,
        config: dict | None = None,
        clip_reason: str | None = None,
        background: str | list[str] | None = None,
        object_config: ObjectConfig | None = None,
        found_rule: FoundRule | None = None,
        prompt_template: str = DEFAULT_TEMPLATE,
    ):
        self.xyz = np.ascontiguousarray(xyz, dtype=np.float32)
        m = len(self.xyz)
        if m == 0:
            raise RunError("the scene cloud is empty")
        self.rgb = (
            np.full((m, 3), 160, np.uint8) if rgb is None else np.asarray(rgb, dtype=np.uint8)
        )
        store = (
            features
            if isinstance(features, FeatureStore)
            else FeatureStore.from_arrays({k: v for k, v in features.items() if v is not None})
        )
        if store.num_points != m:
            head = "instance" if store.instance is not None and len(store.instance) != m else None
            for name, h in store.heads.items():
                head = name if len(h.codes) != m else head
            raise RunError(f"{head} features have {store.num_points} rows for {m} points")
        self.store = store
        self.instance = store.instance
        self.vocabulary = list(vocabulary)
        self.label_embeddings = _l2n(label_embeddings)
        self._text = text_encoder
        self._clip = clip_encoder
        # a loader is told apart from a field once, here: what the setter or the loader gives
        # is the field, whatever its type (the server wraps it in a checking proxy)
        loader = field is not None and not isinstance(field, torch.nn.Module)
        self._field_loader = field if loader else None
        self._field = None if loader else field
        self._field_lock = threading.Lock()
        self.run_dir = None if run_dir is None else Path(run_dir)
        self.config = config or {}
        self.clip_reason = clip_reason
        self._text_cache: OrderedDict = OrderedDict()
        self._cache_lock = threading.Lock()
        self._encode_lock = threading.Lock()
        self._tree = None
        self._spacing = None
        self._floors: dict = {}
        self._vocab_scene: tuple[np.ndarray, np.ndarray] | None = None
        if background is None:
            background = ["background"] if "background" in self.vocabulary else []
        elif isinstance(background, str):
            background = [background]
        self.background = [b for b in background if b in self.vocabulary]
        self.object_config = object_config or ObjectConfig()
        self.object_config.check()
        self.found_rule = found_rule or FoundRule()
        if prompt_template not in TEMPLATES:
            raise ClipFieldsError(
                f"unknown prompt template {prompt_template!r}; use one of {', '.join(TEMPLATES)}"
            )
        self.prompt_template = prompt_template
        self._objects: list[SceneObject] | None = None
        self._owner: np.ndarray | None = None
        self._objects_lock = threading.Lock()
        self._ref: tuple[np.ndarray, np.ndarray] | None = None

    # ----------------------------------------------------------------------------- helpers
    @property
    def field(self):
        """The :class:`~clipfields.field.model.ClipField` (loaded on first use), or None."""
        if self._field is None and self._field_loader is not None:
            with self._field_lock:
                if self._field is None and self._field_loader is not None:
                    self._field = self._field_loader()
                    self._field_loader = None
        return self._field

    @field.setter
    def field(self, value) -> None:
        with self._field_lock:
            self._field, self._field_loader = value, None

    def wrap_field(self, wrap) -> None:
        """Replace the field by ``wrap(field)``: now if it is loaded, else when it is first
        loaded (the loader stays lazy)."""
        with self._field_lock:
            if self._field is not None:
                self._field = wrap(self._field)
            elif self._field_loader is not None:
                load = self._field_loader
                self._field_loader = lambda: wrap(load())

    @property
    def has_field(self) -> bool:
        """Whether a field is available (without loading it)."""
        return self._field is not None or self._field_loader is not None

    @property
    def num_points(self) -> int:
        return len(self.xyz)

    @property
    def has_visual(self) -> bool:
        """Whether the run has a visual (CLIP) head."""
        return "visual" in self.store.heads

    @property
    def has_instances(self) -> bool:
        return self.instance is not None

    def features(self, head: str) -> np.ndarray:
        """``[M,D] float32`` cached outputs of ``head`` at the scene points, as the store holds
        them (a full decoded copy, for analysis: queries never build it)."""
        if head not in self.store.heads:
            raise ClipFieldsError(f"the run has no {head} head")
        return self.store.heads[head].decode()

    def _encoder(self, kind: str):
        attr = "_text" if kind == "text" else "_clip"
        enc = getattr(self, attr)
        method = "encode" if kind == "text" else "encode_text"
        if enc is not None and not hasattr(enc, method):
            enc = enc()  # a factory: build the encoder on first use
            setattr(self, attr, enc)
        if enc is None:
            raise ClipFieldsError(f"no {kind} encoder available for this memory")
        return enc

    def _require_visual(self, what: str) -> None:
        if not self.has_visual:
            why = f" ({self.clip_reason})" if self.clip_reason else ""
            raise ClipFieldsError(
                f"{what} needs CLIP, but this run was trained without a visual head{why}; use "
                "the semantic mode, or retrain with CLIP"
            )

    def embed_text(self, texts: list[str], kind: str = "text") -> np.ndarray:
        """``[n,D] float32`` normalised embeddings of ``texts`` with the run's text encoder
        (``kind="text"``) or CLIP's text tower (``kind="clip"``); memoised (LRU, 512).

        Each text is first put in the canonical spelling of :func:`clipfields.text.
        normalize_text` (the one label names get at build time)."""
        texts = [normalize_text(t) for t in texts]
        with self._cache_lock:
            found = {t: self._text_cache.get((kind, t)) for t in texts}
        missing = [t for t, v in found.items() if v is None]
        if missing:
            enc = self._encoder(kind)
            with self._encode_lock:  # tokenizers are not thread-safe
                e = enc.encode(missing) if kind == "text" else enc.encode_text(missing)
            found.update(zip(missing, _l2n(e), strict=True))
        with self._cache_lock:  # concurrent queries (the server) share the cache
            for t in texts:
                self._text_cache[(kind, t)] = found[t]
                self._text_cache.move_to_end((kind, t))
            while len(self._text_cache) > 512:
                self._text_cache.popitem(last=False)
        return np.stack([found[t] for t in texts])

    def query_embedding(self, text: str, kind: str = "text") -> np.ndarray:
        """``[1,D]`` embedding of a query: the normalised mean of its prompts under
        ``prompt_template`` (:data:`clipfields.text.TEMPLATES`; ``"plain"`` is the text)."""
        prompts = [t.replace("{}", normalize_text(text)) for t in TEMPLATES[self.prompt_template]]
        e = self.embed_text(prompts, kind)
        return _l2n(e.mean(axis=0, keepdims=True))

    def _head(self, head: str, emb: np.ndarray):
        h = self.store.heads[head]
        got = np.asarray(emb).shape[-1]
        if got != h.dim:
            raise ClipFieldsError(
                f"embedding has {got} dims but the {head} head has {h.dim}: the encoder "
                "is not the one the run was trained with"
            )
        return h

    def _scores(self, head: str, emb: np.ndarray) -> np.ndarray:
        """``[M,n] float32`` scores of every scene point for ``emb [n,D]`` (one chunked pass
        over the feature store)."""
        emb = np.ascontiguousarray(emb, dtype=np.float32)
        return self._head(head, emb).scores(emb)

    @property
    def tree(self):
        """KD-tree over the scene cloud (built on first use)."""
        if self._tree is None:
            from scipy.spatial import cKDTree

            self._tree = cKDTree(self.xyz)
        return self._tree

    @property
    def point_spacing(self) -> float:
        """Median distance (m) between a scene point and its nearest neighbour."""
        if self._spacing is None:
            rng = np.random.default_rng(0)
            idx = rng.choice(self.num_points, min(2000, self.num_points), replace=False)
            d, _ = self.tree.query(self.xyz[idx], k=2)
            self._spacing = float(np.median(d[:, 1])) if self.num_points > 1 else 0.01
        return self._spacing

    # ----------------------------------------------------------------------------- queries
    def query(
        self,
        text: str,
        mode: str = "semantic",
        top_k: int = 10,
        nms_radius: float = 0.1,
        weights: str | tuple[float, float] = "balanced",
    ) -> QueryResult:
        """Where in the scene is ``text``?

        Args:
            text: a non-empty natural-language query.
            mode: ``"semantic"`` (text encoder vs semantic head), ``"visual"`` (CLIP text vs
                visual head) or ``"both"`` (weighted z-scores; see the module docstring).
            top_k: how many spatially distinct answers to return (>= 1).
            nms_radius: minimum distance (m) between two top-k answers (0: plain top-k).
            weights: ``(semantic, visual)`` for ``"both"``, or a preset name ``"balanced"``
                (1:1), ``"literal"`` (10:1), ``"visual"`` (1:10).

        Returns:
            a :class:`QueryResult`.
        """
        if not isinstance(text, str) or not text.strip():
            raise ClipFieldsError("the query is empty; ask for something, e.g. 'tissue box'")
        text = text.strip()
        if mode not in MODES:
            raise ClipFieldsError(f"unknown query mode {mode!r}; use one of {', '.join(MODES)}")
        w = None
        if mode != "semantic":
            self._require_visual(f"a {mode} query")
        q = self.query_embedding(text, "text")
        sem = self._scores("semantic", q)[:, 0]
        if mode == "semantic":
            s = sem
        else:
            v = self._scores("visual", self.query_embedding(text, "clip"))[:, 0]
            if mode == "visual":
                s = v
            else:
                w = self._weights(weights)
                s = w[0] * _zscore(sem) + w[1] * _zscore(v)
        return self._result(text, mode, s, top_k, nms_radius, w, semantic=sem, query_embedding=q)

    @staticmethod
    def _weights(weights) -> tuple[float, float]:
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

    def _result(
        self, text, mode, s, top_k, nms_radius, w=None, semantic=None, query_embedding=None
    ) -> QueryResult:
        if int(top_k) < 1:
            raise ClipFieldsError(f"top_k must be >= 1, got {top_k}")
        if nms_radius < 0:
            raise ClipFieldsError(f"nms_radius must be >= 0, got {nms_radius}")
        s = np.asarray(s, dtype=np.float32)
        keep = top_k_distinct(self.xyz, s, int(top_k), float(nms_radius))
        top = [
            {"xyz": [float(c) for c in self.xyz[i]], "score": float(s[i]), "index": int(i)}
            for i in keep
        ]
        objs, owner = self.objects()
        sem = s if semantic is None else np.asarray(semantic, np.float32)
        ans = rank_objects(
            objs, owner, s, sem, rank_by="relative" if mode == "semantic" else "mean"
        )
        ranked = []
        for oid in ans.order[: int(top_k)]:
            o = objs[int(oid)]
            b = int(o.indices[int(np.argmax(s[o.indices]))])
            ranked.append(
                o.to_json()
                | {
                    "query_score": float(ans.mean[oid]),
                    "relative_score": float(ans.relative[oid]),
                    "best_point": {
                        "xyz": [float(c) for c in self.xyz[b]],
                        "score": float(s[b]),
                        "index": b,
                    },
                }
            )
        best_obj = objs[int(ans.order[0])] if len(ans.order) else None
        b = ranked[0]["best_point"]["index"] if ranked else int(keep[0])
        found, evidence = None, None
        if query_embedding is not None:
            q_ref = self._reference()[0] @ query_embedding.reshape(-1)
            found, evidence = self.found_rule.decide(ans.best_relative, q_ref, self._reference()[1])
        return QueryResult(
            query=text,
            mode=mode,
            best=self.xyz[b].astype(np.float64),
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
        )

    def _reference(self) -> tuple[np.ndarray, np.ndarray]:
        """``(E [R,Dt], near [R] bool)``: the found rule's reference names embedded with the
        run's text encoder, and which are near a label of the scene's objects (memoised)."""
        with self._objects_lock:
            ref = self._ref
        if ref is None:
            objs, _ = self.objects()
            E = self.embed_text(list(self.found_rule.names()), "text")
            labels = sorted({o.label_index for o in objs})
            L = self.label_embeddings[labels] if labels else np.zeros((0, E.shape[1]), np.float32)
            near = (
                (E @ L.T).max(axis=1) >= self.found_rule.near
                if len(labels)
                else np.zeros(len(E), bool)
            )
            ref = (E, near)
            with self._objects_lock:
                self._ref = ref
        return ref

    def objects(self) -> tuple[list[SceneObject], np.ndarray]:
        """The scene's objects (:func:`clipfields.objects.group_objects`, computed once) and
        ``[M] int64`` the object of every scene point (-1 none)."""
        with self._objects_lock:
            if self._objects is None:
                ids, best = self.label_scene(None)
                inst = self.instance if instances_are_real(self.config) else None
                self._objects = group_objects(
                    self.xyz, ids, best, self.vocabulary, background=set(self.background),
                    instance=inst, config=self.object_config, point_spacing=self.point_spacing,
                )  # fmt: skip
                self._owner = object_index(self._objects, self.num_points)
            return self._objects, self._owner

    def localize(self, image, top_k: int = 10, nms_radius: float = 0.1) -> QueryResult:
        """Which scene points look like ``image`` (``[H,W,3] uint8`` or a path)?

        The CLIP image embedding of the whole image against the visual head; the result's
        ``best`` / ``top_k`` are where what the image shows is, ``scores`` the heatmap.

        Raises:
            ClipFieldsError: the run has no visual head, or the image cannot be read.
        """
        self._require_visual("localizing an image")
        img = load_image(image)
        enc = self._encoder("clip")
        e = _l2n(enc.encode_images([img]))
        s = self._scores("visual", e)[:, 0]
        return self._result("<image>", "image", s, top_k, nms_radius)

    def label_scene(self, labels: list[str] | None = None) -> tuple[np.ndarray, np.ndarray]:
        """Label every scene point: ``(ids [M] int32, cosine [M] float32)`` over ``labels``
        (default: the run's vocabulary)."""
        names, E = self._label_set(labels)
        if labels is None and self._vocab_scene is not None:
            return self._vocab_scene
        E = np.ascontiguousarray(E, dtype=np.float32)
        out = self._head("semantic", E).best(E)  # chunk by chunk: never [M, L]
        if labels is None:
            self._vocab_scene = out
        return out

    def _label_set(self, labels):
        if labels is None:
            return self.vocabulary, self.label_embeddings
        labels = [labels] if isinstance(labels, str) else list(labels)
        if not labels:
            raise ClipFieldsError("the label list is empty")
        bad = [x for x in labels if not isinstance(x, str) or not x.strip()]
        if bad:
            raise ClipFieldsError(f"labels must be non-empty strings, got {bad[:3]}")
        return labels, self.embed_text([x.strip() for x in labels], "text")

    def segment(
        self,
        depth,
        pose,
        K,
        labels: list[str] | None = None,
        method: str = "auto",
        radius: float | None = None,
        chunk: int = 65536,
        unknown: float | None = None,
    ) -> SegmentResult:
        """Per-pixel labels of a posed depth view.

        Each pixel with depth is back-projected to a world point. With ``method="auto"`` (the
        default) it takes the cached field output of the nearest scene point when one lies
        within ``radius`` (default ``max(2.5 x point spacing, 1 cm)``) and runs the field
        itself on the rest; ``"field"`` runs the field on every pixel; ``"nearest"`` never
        does (pixels with no scene point within ``radius`` get -1).

        Args:
            depth: ``[H,W]`` metres, 0 = no depth (those pixels get label -1).
            pose: ``[4,4]`` camera-to-world (OpenCV axes). K: ``[3,3]`` intrinsics of the image.
            labels: any list of strings (encoded with the run's text encoder); None = the run's
                vocabulary.
            unknown: answer "unknown" where no label is likely: a pixel whose cosine to its
                best label is below ``unknown`` (a fraction in (0, 1]) times the median cosine
                of the scene points that label wins (over the same label list) gets the extra
                label ``"unknown"``, appended to ``label_names``. The field is then less sure
                of that pixel than of a typical point of the label; the rule is relative, like
                the object grouping's (:class:`~clipfields.objects.ObjectConfig`
                ``min_relative``, 0.9). None (default): every pixel with depth gets a label.

        Returns:
            a :class:`SegmentResult`.
        """
        if unknown is not None and not 0.0 < float(unknown) <= 1.0:
            raise ClipFieldsError(f"unknown must be a fraction in (0, 1], got {unknown}")
        depth, pose, K = check_view(depth, pose, K)
        if method not in ("auto", "field", "nearest"):
            raise ClipFieldsError(f"unknown segmentation method {method!r}")
        names, E = self._label_set(labels)
        h, w = depth.shape
        with np.errstate(over="ignore", invalid="ignore"):  # overflow is refused just below
            pts, flat = unproject(depth, K, pose)
            n_bad = int((~(np.abs(pts) <= MAX_COORD_M)).any(axis=1).sum())  # NaN counts too
        if n_bad:
            raise ClipFieldsError(
                f"{n_bad} pixels back-project to points over {MAX_COORD_M:g} m away or not finite "
                "(absurd depth values for these intrinsics and pose)"
            )
        lab = np.full(h * w, -1, np.int32)
        sc = np.full(h * w, np.nan, np.float32)
        inst = None if self.instance is None else np.full(h * w, -1, np.int32)
        n = len(pts)
        use_field = np.zeros(n, bool)
        if method == "field":
            if not self.has_field:
                raise ClipFieldsError("this memory has no field to evaluate")
            use_field[:] = True
        else:
            r = radius if radius is not None else max(2.5 * self.point_spacing, 0.01)
            if n:
                d, nn = self.tree.query(pts, k=1, distance_upper_bound=r)
            else:  # a view that sees nothing: every pixel stays -1
                d, nn = np.zeros(0), np.zeros(0, np.int64)
            near = np.isfinite(d)
            ids, best = self.label_scene(None) if labels is None else self.label_scene(names)
            lab[flat[near]] = ids[nn[near]]
            sc[flat[near]] = best[nn[near]]
            if inst is not None:
                inst[flat[near]] = self.instance[nn[near]]
            if method == "auto" and self.has_field:
                use_field = ~near
        nf = int(use_field.sum())
        if nf:
            Et = torch.from_numpy(E)
            p = torch.from_numpy(pts[use_field])
            fi = flat[use_field]
            heads = ["semantic"] + (["instance"] if inst is not None else [])
            # streamed, not ClipField.predict: each chunk's [chunk, D] outputs are reduced to
            # labels before the next is computed (a 2048x2048 view far from the cloud would
            # otherwise hold 4M x 768 floats), and every chunk is one call of the field, which
            # the server's abandonment check wraps
            with torch.inference_mode():
                for s in range(0, nf, chunk):
                    out = self.field(p[s : s + chunk], heads=heads)
                    f = torch.nn.functional.normalize(out["semantic"].float(), dim=-1)
                    v, i = (f @ Et.T).max(dim=1)
                    lab[fi[s : s + chunk]] = i.numpy().astype(np.int32)
                    sc[fi[s : s + chunk]] = v.numpy()
                    if inst is not None:
                        inst[fi[s : s + chunk]] = out["instance"].argmax(dim=1).numpy() - 1
        used = "field" if method == "field" else ("nearest+field" if nf else "nearest")
        names = list(names)
        if unknown is not None:
            ids_s, best_s = self.label_scene(None if labels is None else names)
            med = np.full(len(names), np.inf, np.float32)
            for j in np.unique(ids_s):
                med[j] = np.median(best_s[ids_s == j])
            has = lab >= 0
            low = np.zeros_like(has)
            low[has] = sc[has] < float(unknown) * med[lab[has]]
            lab[low] = len(names)
            names.append("unknown")
        return SegmentResult(
            labels=lab.reshape(h, w),
            scores=sc.reshape(h, w),
            label_names=names,
            instance=None if inst is None else inst.reshape(h, w),
            method=used,
            field_pixels=nf,
        )

    # ----------------------------------------------------------------------------- navigation
    def floor(self, up=None):
        """The :class:`~clipfields.navigation.FloorFrame` of the scene (memoised per ``up``)."""

        key = None if up is None else tuple(np.round(np.asarray(up, float), 6))
        if key not in self._floors:
            self._floors[key] = estimate_floor(self.xyz, up=up)
        return self._floors[key]

    def look_at(
        self, target, up=None, mode: str = "semantic", require_found: bool = True, **kwargs
    ) -> dict:
        """A goal for a mobile robot to look at ``target``.

        Args:
            target: a text query (answered with :meth:`query`, ``mode``) or a ``[3]`` point.
                For a text query the goal looks at the best object's centroid, with line of
                sight tested up to its 3D box (:func:`clipfields.navigation.plan_look_at`'s
                ``box``); the best point stands in when the scene has no objects.
            up: ``[3]`` up vector of the world frame; None estimates it from the cloud.
            require_found: for a text query the rule of :attr:`QueryResult.found` says is not
                in the scene, raise instead of planning to the best guess.
            kwargs: :func:`clipfields.navigation.plan_look_at` options (``min_distance`` 0.5,
                ``max_distance`` 1.5, ``robot_height`` 1.4, ``robot_radius`` 0.2,
                ``camera_height`` 1.3, ``cell`` 0.05, ...).

        Returns:
            the goal dict of :func:`~clipfields.navigation.plan_look_at`, plus ``query``,
            ``mode``, ``score``, ``found`` and ``object`` (the best object's JSON, or None) when
            ``target`` is text.

        Raises:
            ClipFieldsError: ``require_found`` and the query is not found; no reachable goal.
        """

        check_plan_options(**kwargs)  # bad options are reported before the query is answered
        extra = {}
        box = None
        if isinstance(target, str):
            res = self.query(target, mode=mode, top_k=1)
            if require_found and not res.found:
                raise ClipFieldsError(
                    f"{res.query!r} is not in this scene: {not_found_reason(res)}"
                )
            obj = res.object
            if obj is not None:
                xyz, box = obj.centroid, (obj.box_min, obj.box_max)
            else:
                xyz = res.best
            extra = {"query": res.query, "mode": mode, "score": res.score, "found": res.found,
                     "object": None if obj is None else obj.to_json()}  # fmt: skip
        else:
            xyz = np.asarray(target, dtype=np.float64).reshape(-1)
        goal = plan_look_at(self.xyz, xyz, frame=self.floor(up), tree=self.tree, box=box, **kwargs)
        return {**extra, **goal}

    # ----------------------------------------------------------------------------- export
    def export_ply(self, path, result: QueryResult | np.ndarray, cmap: str = "turbo") -> Path:
        """Write a heatmap PLY: scene points coloured by score, ``score`` as a vertex property."""

        scores = result.scores if isinstance(result, QueryResult) else np.asarray(result)
        heatmap_ply(path, self.xyz, scores, cmap=cmap)
        return Path(path)

    def render_png(
        self,
        path,
        result: QueryResult | np.ndarray,
        pose=None,
        K=None,
        width: int = 800,
        height: int = 600,
        up=None,
        cmap: str = "turbo",
    ) -> np.ndarray:
        """Render the heatmap from a camera (``pose`` + ``K``; default a bird's-eye view along
        the scene's up) with z-buffered splats, mark the top answers, save a PNG; returns the
        ``[H,W,3] uint8`` image."""

        scores = result.scores if isinstance(result, QueryResult) else np.asarray(result)
        if pose is None:
            if up is None:
                up = self.floor().up
            pose, K = render.birds_eye_camera(self.xyz, up, width, height)
        elif K is None:
            raise ClipFieldsError("render_png needs K with pose")
        colors = render.heat_colors(scores, self.rgb, cmap=cmap)
        img, _ = render.render_points(
            self.xyz, colors, pose, K, width, height, point_size=1.2 * self.point_spacing
        )
        if isinstance(result, QueryResult):
            pts = np.array([t["xyz"] for t in result.top_k])
            img = render.draw_markers(img, pts, pose, K)
            img = render.add_caption(img, f"{result.query} [{result.mode}]")
        if path is not None:
            render.save_png(path, img)
        return img

    def info(self) -> dict:
        """Plain summary of the memory (points, heads, vocabulary, encoders)."""
        return {
            "run_dir": None if self.run_dir is None else str(self.run_dir),
            "points": self.num_points,
            "heads": sorted(self.store.heads) + (["instance"] if self.has_instances else []),
            "store": self.store.describe(),
            "vocabulary": self.vocabulary,
            "encoders": self.config.get("encoders"),
            "step": self.config.get("step"),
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


def _zscore(s: np.ndarray) -> np.ndarray:
    s = np.asarray(s, dtype=np.float32)
    return (s - s.mean()) / max(float(s.std()), 1e-6)


def top_k_distinct(xyz: np.ndarray, scores: np.ndarray, k: int, radius: float) -> np.ndarray:
    """Indices of up to ``k`` best-scoring points, each at least ``radius`` m from every better
    one kept (greedy non-maximum suppression over the best ``max(2000, 200k)`` candidates)."""
    n = len(scores)
    c = min(n, max(2000, 200 * k))
    cand = np.argpartition(-scores, c - 1)[:c] if c < n else np.arange(n)
    cand = cand[np.argsort(-scores[cand], kind="stable")]
    if radius <= 0:
        return cand[:k]
    P = xyz[cand].astype(np.float64)
    alive = np.ones(len(cand), bool)
    keep = []
    r2 = radius * radius
    for j in range(len(cand)):
        if not alive[j]:
            continue
        keep.append(cand[j])
        if len(keep) == k:
            break
        alive &= ((P - P[j]) ** 2).sum(axis=1) >= r2
    return np.asarray(keep, dtype=np.int64)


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


def label_embeddings(model_path: Path) -> np.ndarray:
    """``[L,Dt] float32`` label embeddings from a weights file, without loading the weights."""
    from safetensors import safe_open

    try:
        with safe_open(str(model_path), framework="np") as f:
            return f.get_tensor("label_embeddings").astype(np.float32)
    except Exception as e:  # missing tensor, truncated or corrupt file
        raise RunError(f"{model_path}: no readable label_embeddings ({e})") from None


def load(
    run_dir,
    text_encoder=None,
    clip_encoder=None,
    backend: str = "auto",
    progress: bool = True,
    options: dict | None = None,
    store: StoreConfig | None = None,
) -> Memory:
    """Load a run folder, or a memory exported from one (``clipfields export``), as a
    :class:`Memory`.

    Args:
        run_dir: a run folder written by ``clipfields train``, or an exported memory.
        text_encoder / clip_encoder: encoders to use instead of the ones named in the run's
            ``config.json`` (built lazily on the first query that needs them).
        backend: hash grid backend for the field (loaded on first use).
        progress: tqdm bar while computing a run's feature store.
        store: a run's :class:`~clipfields.store.StoreConfig` (default int8, 99.9% energy);
            an exported memory has its own store and ignores it.
        options: further :class:`Memory` arguments (``object_config``, ``found_rule``,
            ``prompt_template``).

    Raises:
        RunError: no such folder, not a run, incompatible version, corrupt weights, no scene.
    """

    run_dir = Path(run_dir)
    if not run_dir.is_dir():
        raise RunError(f"{run_dir}: no such run folder")
    exported = (run_dir / MEMORY_FILE).is_file()
    if exported:
        cfg, xyz, rgb, fstore = open_exported(run_dir)
        field = None
    else:
        cfg = read_run_config(run_dir)
        check_field_files(run_dir, cfg)  # a damaged config or weights fail now, not later
        xyz, rgb = read_scene(run_dir / "scene.safetensors")
        fstore, field = run_store(run_dir, store, backend=backend, progress=progress)
    if field is None:

        def field():
            if exported:
                return load_exported_field(run_dir, backend=backend)
            return load_field(run_dir, backend=backend)[0]

    enc = cfg.get("encoders") or {}
    tinfo = enc.get("text") or {}
    cinfo = enc.get("clip") or None
    vocab = list(cfg.get("vocabulary") or [])
    le = label_embeddings(run_dir / "model.safetensors")
    if text_encoder is None:
        spec = tinfo.get("path") if tinfo.get("path") and Path(tinfo["path"]).is_dir() else None
        spec = spec or tinfo.get("name")

        def text_encoder():

            return TextEncoder(spec)

    has_visual = "visual" in fstore.heads
    if clip_encoder is None and cinfo and has_visual:
        cspec = cinfo.get("path") if cinfo.get("path") and Path(cinfo["path"]).is_dir() else None
        cspec = cspec or cinfo.get("name")

        def clip_encoder():

            return ClipEncoder(cspec)

    return Memory(
        xyz,
        rgb,
        fstore,
        vocab,
        le,
        text_encoder=text_encoder,
        clip_encoder=clip_encoder,
        field=field,
        run_dir=run_dir,
        config={k: v for k, v in cfg.items() if k != "label_embeddings"},
        clip_reason=None if has_visual else _clip_reason(cfg),
        background=_background(cfg),
        **(options or {}),
    )


def _background(cfg: dict) -> list[str] | None:
    """The run's everything-else class: ``config.json``'s ``background``, else the dataset's
    ``meta.json`` one (runs trained before it was recorded), else None (``"background"`` if the
    vocabulary has it)."""
    if "background" in cfg:
        return [cfg["background"]] if cfg["background"] else []
    ds = cfg.get("dataset")
    if ds:
        try:
            bg = json.loads((Path(ds) / "meta.json").read_text()).get("background")
        except (OSError, ValueError, AttributeError):
            bg = None
        if isinstance(bg, str):
            return [bg]
    return None


def _clip_reason(cfg: dict) -> str:
    """Why a run has no visual head: the dataset's recorded reason when it can be read."""
    reason = cfg.get("visual_disabled_reason")
    ds = cfg.get("dataset")
    if not reason and ds:
        try:
            reason = json.loads((Path(ds) / "meta.json").read_text()).get("visual_disabled_reason")
        except (OSError, ValueError):
            reason = None
    return reason or "the dataset had no CLIP embeddings"


__all__ = [
    "CACHE_VERSION",
    "Memory",
    "QueryResult",
    "SegmentResult",
    "check_view",
    "load",
    "load_image",
    "top_k_distinct",
]
