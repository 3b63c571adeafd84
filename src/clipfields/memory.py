"""The semantic memory: a trained run folder, queried by text, image, view and goal.

``mem = clipfields.load(RUN_DIR)`` loads the field (:func:`clipfields.train.load_field`) and the
run's scene cloud (``scene.safetensors``: the voxel-downsampled capture, ``xyz [M,3]`` metres,
``rgb [M,3]``). The field's outputs at the scene points are computed once and cached in
``RUN_DIR/cache/points-<key>.safetensors`` (float16, L2-normalised; ``key`` is made of the
sha256 of ``model.safetensors`` and of ``scene.safetensors``, so a retrained run never reuses
stale features; written atomically). A query is then one matrix product over the cache.

Queries (all return plain data, JSON-ready through ``to_json()``):

- :meth:`Memory.query` (text): ``"semantic"`` scores each scene point by the cosine between the
  text encoder's embedding of the query (the run's Sentence-BERT) and the semantic head;
  ``"visual"`` by the cosine between CLIP's text embedding and the visual head; ``"both"``
  standardises each score over the scene (z-scores: CLIP cosines span ~0.1 where Sentence-BERT's
  span ~1, so raw weights would mean "semantic only") and adds them with weights, default
  ``1:1`` (neutral: the kind of query is not known). ``weights="literal"`` (10:1) and
  ``"visual"`` (1:10) are the reference demo's choices for literal and appearance queries.
- top-k answers are spatially distinct: greedy non-maximum suppression keeps a point only if no
  better-scoring kept point lies within ``nms_radius`` (default 0.1 m, about one object).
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
from pathlib import Path

import numpy as np
import torch

from clipfields.dataset import atomic_save_safetensors, sha256_file
from clipfields.errors import ClipFieldsError, RunError
from clipfields.geometry import intrinsics_problem, rigid_problem, unproject

CACHE_VERSION = 1
MODES = ("semantic", "visual", "both")
WEIGHT_PRESETS = {"balanced": (1.0, 1.0), "literal": (10.0, 1.0), "visual": (1.0, 10.0)}
#: Cached features are held in float32 up to this many bytes, in bfloat16 above (the matrix
#: product reads the whole cache once per query, so memory bandwidth sets the latency).
FLOAT32_LIMIT_BYTES = 1 << 30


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
        best: ``[3]`` float64, the best scene point (metres, world frame).
        score: its score (cosine in [-1, 1]; a weighted sum of z-scores for ``"both"``).
        best_index: its row in the scene cloud.
        top_k: spatially distinct answers, best first: dicts ``{"xyz": [3], "score", "index"}``.
        scores: ``[M] float32`` score of every scene point.
        weights: ``(semantic, visual)`` weights for ``"both"``, else None.
        nms_radius: the suppression radius used for ``top_k`` (m).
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

    def to_json(self, include_scores: bool = False) -> dict:
        """``{"query", "mode", "best": [x,y,z], "score", "top_k": [...]}`` (+ ``"weights"``,
        ``"nms_radius"``; ``"scores"`` when asked: one float per scene point)."""
        out = {
            "query": self.query,
            "mode": self.mode,
            "best": [float(v) for v in self.best],
            "score": float(self.score),
            "top_k": self.top_k,
            "nms_radius": self.nms_radius,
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
        labels: ``[H,W] int32`` index into ``label_names``; -1 where the pixel has no depth.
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
        features: field outputs at the scene points: ``"semantic" [M,Dt]`` (required),
            ``"visual" [M,Dc]`` (optional), ``"instance" [M] int32`` ids (-1 none, optional).
            Semantic/visual rows are L2-normalised here.
        vocabulary: the run's labels; ``label_embeddings``: ``[L,Dt]`` their text embeddings.
        text_encoder, clip_encoder: objects with ``encode(list[str])`` resp.
            ``encode_text`` / ``encode_images``, or zero-argument callables building them on
            first use, or None (a query that needs one then raises).
        field: the :class:`~clipfields.field.model.ClipField`, for views far from the cloud.
        run_dir, config: the run folder and its ``config.json`` (informational).
        clip_reason: why the run has no visual head (for the error message).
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
    ):
        self.xyz = np.ascontiguousarray(xyz, dtype=np.float32)
        m = len(self.xyz)
        if m == 0:
            raise RunError("the scene cloud is empty")
        self.rgb = (
            np.full((m, 3), 160, np.uint8) if rgb is None else np.asarray(rgb, dtype=np.uint8)
        )
        if "semantic" not in features:
            raise RunError("features have no semantic head")
        self._feats: dict[str, torch.Tensor] = {}
        for name in ("semantic", "visual"):
            if features.get(name) is not None:
                f = np.asarray(features[name])
                if f.shape[0] != m:
                    raise RunError(f"{name} features have {f.shape[0]} rows for {m} points")
                self._feats[name] = self._hold(f)
        inst = features.get("instance")
        self.instance = None if inst is None else np.asarray(inst, dtype=np.int32)
        self.vocabulary = list(vocabulary)
        self.label_embeddings = _l2n(label_embeddings)
        self._text = text_encoder
        self._clip = clip_encoder
        self.field = field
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

    # ----------------------------------------------------------------------------- helpers
    @staticmethod
    def _hold(f: np.ndarray) -> torch.Tensor:
        f = _l2n(np.asarray(f, dtype=np.float32))
        t = torch.from_numpy(f)
        return t if f.nbytes <= FLOAT32_LIMIT_BYTES else t.to(torch.bfloat16)

    @property
    def num_points(self) -> int:
        return len(self.xyz)

    @property
    def has_visual(self) -> bool:
        """Whether the run has a visual (CLIP) head."""
        return "visual" in self._feats

    @property
    def has_instances(self) -> bool:
        return self.instance is not None

    def features(self, head: str) -> np.ndarray:
        """``[M,D] float32`` normalised cached outputs of ``head`` at the scene points."""
        if head not in self._feats:
            raise ClipFieldsError(f"the run has no {head} head")
        return self._feats[head].float().numpy()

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
        (``kind="text"``) or CLIP's text tower (``kind="clip"``); memoised (LRU, 512)."""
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

    def _scores(self, head: str, emb: np.ndarray) -> np.ndarray:
        F = self._feats[head]
        e = torch.from_numpy(np.ascontiguousarray(emb, dtype=np.float32)).to(F.dtype)
        want = F.shape[1]
        if e.shape[-1] != want:
            raise ClipFieldsError(
                f"embedding has {e.shape[-1]} dims but the {head} head has {want}: the encoder "
                "is not the one the run was trained with"
            )
        with torch.inference_mode():
            return (F @ e.T).float().numpy()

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
        if mode == "semantic":
            s = self._scores("semantic", self.embed_text([text], "text"))[:, 0]
        else:
            self._require_visual(f"a {mode} query")
            v = self._scores("visual", self.embed_text([text], "clip"))[:, 0]
            if mode == "visual":
                s = v
            else:
                w = self._weights(weights)
                sem = self._scores("semantic", self.embed_text([text], "text"))[:, 0]
                s = w[0] * _zscore(sem) + w[1] * _zscore(v)
        return self._result(text, mode, s, top_k, nms_radius, w)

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

    def _result(self, text, mode, s, top_k, nms_radius, w=None) -> QueryResult:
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
        b = int(keep[0])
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
        )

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
        S = self._scores("semantic", E)
        ids = S.argmax(axis=1).astype(np.int32)
        out = ids, S[np.arange(len(ids)), ids].astype(np.float32)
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

        Returns:
            a :class:`SegmentResult`.
        """
        depth, pose, K = check_view(depth, pose, K)
        if method not in ("auto", "field", "nearest"):
            raise ClipFieldsError(f"unknown segmentation method {method!r}")
        names, E = self._label_set(labels)
        h, w = depth.shape
        pts, flat = unproject(depth, K, pose)
        lab = np.full(h * w, -1, np.int32)
        sc = np.full(h * w, np.nan, np.float32)
        inst = None if self.instance is None else np.full(h * w, -1, np.int32)
        n = len(pts)
        use_field = np.zeros(n, bool)
        if method == "field":
            if self.field is None:
                raise ClipFieldsError("this memory has no field to evaluate")
            use_field[:] = True
        else:
            r = radius if radius is not None else max(2.5 * self.point_spacing, 0.01)
            d, nn = self.tree.query(pts, k=1, distance_upper_bound=r) if n else ([], [])
            d, nn = np.asarray(d), np.asarray(nn)
            near = np.isfinite(d)
            ids, best = self.label_scene(None) if labels is None else self.label_scene(names)
            lab[flat[near]] = ids[nn[near]]
            sc[flat[near]] = best[nn[near]]
            if inst is not None:
                inst[flat[near]] = self.instance[nn[near]]
            if method == "auto" and self.field is not None:
                use_field = ~near
        nf = int(use_field.sum())
        if nf:
            Et = torch.from_numpy(E)
            p = torch.from_numpy(pts[use_field])
            fi = flat[use_field]
            heads = ["semantic"] + (["instance"] if inst is not None else [])
            with torch.inference_mode():
                for s in range(0, nf, chunk):
                    out = self.field(p[s : s + chunk], heads=heads)
                    f = torch.nn.functional.normalize(out["semantic"].float(), dim=-1)
                    S = f @ Et.T
                    v, i = S.max(dim=1)
                    lab[fi[s : s + chunk]] = i.numpy().astype(np.int32)
                    sc[fi[s : s + chunk]] = v.numpy()
                    if inst is not None:
                        inst[fi[s : s + chunk]] = out["instance"].argmax(dim=1).numpy() - 1
        used = "field" if method == "field" else ("nearest+field" if nf else "nearest")
        return SegmentResult(
            labels=lab.reshape(h, w),
            scores=sc.reshape(h, w),
            label_names=list(names),
            instance=None if inst is None else inst.reshape(h, w),
            method=used,
            field_pixels=nf,
        )

    # ----------------------------------------------------------------------------- navigation
    def floor(self, up=None):
        """The :class:`~clipfields.navigation.FloorFrame` of the scene (memoised per ``up``)."""
        from clipfields.navigation import estimate_floor

        key = None if up is None else tuple(np.round(np.asarray(up, float), 6))
        if key not in self._floors:
            self._floors[key] = estimate_floor(self.xyz, up=up)
        return self._floors[key]

    def look_at(self, target, up=None, mode: str = "semantic", **kwargs) -> dict:
        """A goal for a mobile robot to look at ``target``.

        Args:
            target: a text query (answered with :meth:`query`, ``mode``) or a ``[3]`` point.
            up: ``[3]`` up vector of the world frame; None estimates it from the cloud.
            kwargs: :func:`clipfields.navigation.plan_look_at` options (``min_distance`` 0.5,
                ``max_distance`` 1.5, ``robot_height`` 1.4, ``robot_radius`` 0.2,
                ``camera_height`` 1.3, ``cell`` 0.05, ...).

        Returns:
            the goal dict of :func:`~clipfields.navigation.plan_look_at`, plus ``query`` and
            ``score`` when ``target`` is text.
        """
        from clipfields.navigation import plan_look_at

        extra = {}
        if isinstance(target, str):
            res = self.query(target, mode=mode, top_k=1)
            xyz = res.best
            extra = {"query": res.query, "mode": mode, "score": res.score}
        else:
            xyz = np.asarray(target, dtype=np.float64).reshape(-1)
        goal = plan_look_at(self.xyz, xyz, frame=self.floor(up), tree=self.tree, **kwargs)
        return {**extra, **goal}

    # ----------------------------------------------------------------------------- export
    def export_ply(self, path, result: QueryResult | np.ndarray, cmap: str = "turbo") -> Path:
        """Write a heatmap PLY: scene points coloured by score, ``score`` as a vertex property."""
        from clipfields.render import heatmap_ply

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
        from clipfields import render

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
            "heads": sorted(self._feats) + (["instance"] if self.has_instances else []),
            "vocabulary": self.vocabulary,
            "encoders": self.config.get("encoders"),
            "step": self.config.get("step"),
        }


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


def _cache_key(run_dir: Path) -> tuple[str, str, str]:
    m = sha256_file(run_dir / "model.safetensors")
    s = sha256_file(run_dir / "scene.safetensors")
    return m, s, f"{m[:16]}-{s[:8]}"


def _verify_model_checksum(run_dir: Path, m_sha: str) -> None:
    """Refuse weights whose sha256 differs from the one ``state.json`` recorded when they were
    saved: a bit flip or a partly replaced file still parses as safetensors."""
    try:
        want = json.loads((run_dir / "state.json").read_text())["sha256"]["model.safetensors"]
    except (OSError, ValueError, KeyError, TypeError):
        return  # no (readable) record: nothing to verify against
    if isinstance(want, str) and want != m_sha:
        raise RunError(
            f"{run_dir / 'model.safetensors'}: sha256 does not match the one recorded in "
            "state.json (the file was modified or only partly written); not loading it"
        )


def field_outputs(field, xyz: np.ndarray, chunk: int = 32768, progress: bool = True) -> dict:
    """Run ``field`` on ``xyz [M,3]`` in chunks: ``{"semantic": [M,Dt] f16 normalised,
    "visual": ... , "instance": [M] int32 (-1 none)}``."""
    from tqdm import tqdm

    heads = list(field.head_names)
    out = {h: [] for h in heads}
    x = torch.from_numpy(np.ascontiguousarray(xyz, dtype=np.float32))
    with torch.inference_mode():
        for s in tqdm(
            range(0, len(x), chunk),
            desc="caching field outputs",
            unit="chunk",
            disable=None if progress else True,
        ):
            o = field(x[s : s + chunk])
            for h in heads:
                if h == "instance":
                    out[h].append((o[h].argmax(dim=1) - 1).to(torch.int32))
                else:
                    out[h].append(torch.nn.functional.normalize(o[h].float(), dim=-1).half())
    return {h: torch.cat(v).numpy() for h, v in out.items()}


def load(
    run_dir,
    text_encoder=None,
    clip_encoder=None,
    backend: str = "auto",
    progress: bool = True,
) -> Memory:
    """Load a run folder as a :class:`Memory` (computing or reusing the feature cache).

    Args:
        run_dir: a run folder written by ``clipfields train``.
        text_encoder / clip_encoder: encoders to use instead of the ones named in the run's
            ``config.json`` (built lazily on the first query that needs them).
        backend: hash grid backend for the field.
        progress: tqdm bar while caching.

    Raises:
        RunError: no such folder, not a run, incompatible version, corrupt weights, no scene.
    """
    from clipfields.train import load_field

    run_dir = Path(run_dir)
    if not run_dir.is_dir():
        raise RunError(f"{run_dir}: no such run folder")
    field, cfg = load_field(run_dir, backend=backend)
    scene_path = run_dir / "scene.safetensors"
    if not scene_path.is_file():
        raise RunError(
            f"{scene_path}: missing; the run has no scene cloud to query (was the dataset "
            "built without one?)"
        )
    from safetensors.numpy import load_file

    try:
        scene = load_file(str(scene_path))
        xyz, rgb = scene["xyz"], scene.get("rgb")
    except Exception as e:
        raise RunError(f"{scene_path}: unreadable ({e})") from None
    m_sha, s_sha, key = _cache_key(run_dir)
    _verify_model_checksum(run_dir, m_sha)
    cpath = run_dir / "cache" / f"points-{key}.safetensors"
    feats = None
    if cpath.is_file():
        try:
            from safetensors import safe_open

            with safe_open(str(cpath), framework="np") as f:
                meta = f.metadata() or {}
            if (
                meta.get("model_sha256") == m_sha
                and meta.get("scene_sha256") == s_sha
                and meta.get("cache_version") == str(CACHE_VERSION)
            ):
                feats = load_file(str(cpath))
        except Exception:
            feats = None  # unreadable cache: recompute
    if feats is None:
        feats = field_outputs(field, xyz, progress=progress)
        try:
            atomic_save_safetensors(
                cpath,
                feats,
                metadata={
                    "cache_version": str(CACHE_VERSION),
                    "model_sha256": m_sha,
                    "scene_sha256": s_sha,
                    "heads": json.dumps(sorted(feats)),
                },
            )
            for old in cpath.parent.glob("points-*.safetensors"):
                if old != cpath:
                    old.unlink(missing_ok=True)
        except OSError:
            pass  # read-only run folder: keep the features in memory only
    enc = cfg.get("encoders") or {}
    tinfo = enc.get("text") or {}
    cinfo = enc.get("clip") or None
    vocab = list(cfg.get("vocabulary") or [])
    le = cfg["label_embeddings"]
    le = le.numpy() if hasattr(le, "numpy") else np.asarray(le)
    if text_encoder is None:
        spec = tinfo.get("path") if tinfo.get("path") and Path(tinfo["path"]).is_dir() else None
        spec = spec or tinfo.get("name")

        def text_encoder():
            from clipfields.encoders import TextEncoder

            return TextEncoder(spec)

    if clip_encoder is None and cinfo and "visual" in feats:
        cspec = cinfo.get("path") if cinfo.get("path") and Path(cinfo["path"]).is_dir() else None
        cspec = cspec or cinfo.get("name")

        def clip_encoder():
            from clipfields.encoders import ClipEncoder

            return ClipEncoder(cspec)

    return Memory(
        xyz,
        rgb,
        {k: feats[k] for k in ("semantic", "visual", "instance") if k in feats},
        vocab,
        le,
        text_encoder=text_encoder,
        clip_encoder=clip_encoder,
        field=field,
        run_dir=run_dir,
        config={k: v for k, v in cfg.items() if k != "label_embeddings"},
        clip_reason=None if "visual" in feats else _clip_reason(cfg),
    )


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
    "field_outputs",
    "load",
    "load_image",
    "top_k_distinct",
]
