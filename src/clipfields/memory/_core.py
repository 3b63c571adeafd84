"""The :class:`Memory` class: a queryable semantic memory over a scene cloud.

Holds the scene cloud, the feature store and the run's labels and encoders, with what queries
share and memoise (text embeddings, the KD-tree, the scene's labels and objects, floors); its
long methods delegate to the package's private modules, each a function of the memory:
``_query`` (text and image queries), ``_segment`` (per-pixel labels of a view), ``_goal``
(navigation goals) and ``_render`` (heatmap images). :func:`clipfields.memory.load` builds one
from a run folder or an exported memory.
"""

from __future__ import annotations

import sys
import threading
from collections import OrderedDict
from pathlib import Path

import numpy as np

from clipfields.encoders import ClipEncoder, TextEncoder
from clipfields.errors import ClipFieldsError, RunError
from clipfields.memory import _goal, _query, _render, _segment
from clipfields.memory._result import QueryResult, SegmentResult, l2n
from clipfields.navigation import estimate_floor
from clipfields.objects import (
    FoundRule,
    ObjectConfig,
    SceneObject,
    group_objects,
    grouping_cell,
    instances_are_real,
    mean_operator,
    object_index,
    point_spacing,
    remains_of_gone,
)
from clipfields.render import heatmap_ply
from clipfields.store import FeatureStore, write_store
from clipfields.text import DEFAULT_TEMPLATE, TEMPLATES, normalize_text


def _is_module(obj) -> bool:
    """Whether ``obj`` is a torch module (without importing torch: if torch is not loaded,
    nothing is one)."""
    torch = sys.modules.get("torch")
    return torch is not None and isinstance(obj, torch.nn.Module)


def encoder_loaders(encoders: dict, has_visual: bool) -> tuple:
    """``(text, clip)``: zero-argument callables building the encoders a run or dataset names
    (``encoders``: ``{"text": {"name", "path"}, "clip": {...} | None}``, as ``config.json``
    and a dataset's ``meta.json`` record them; a recorded ``path`` that still exists is
    preferred to the ``name``); ``clip`` is None without a visual head or a recorded model."""

    def spec(info: dict):
        p = info.get("path")
        return p if p and Path(p).is_dir() else info.get("name")

    tspec = spec(encoders.get("text") or {})
    cinfo = encoders.get("clip") or None
    cspec = spec(cinfo) if cinfo and has_visual else None
    return (lambda: TextEncoder(tspec)), (None if cspec is None else lambda: ClipEncoder(cspec))


class Memory:
    """A queryable semantic memory over a scene cloud.

    Usually made by :func:`~clipfields.memory.load`; can be built from arrays (tests, servers).

    Args:
        xyz: ``[M,3]`` scene points (metres, world frame); ``rgb``: ``[M,3] uint8`` or None.
        features: a :class:`~clipfields.store.FeatureStore` (what :func:`~clipfields.memory.load` gives), or the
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
        observations: the scene's capture history (:class:`clipfields.runs.Observations`:
            when each point was seen, what later views carved away), or None.
        updater: what :meth:`update` calls: ``updater(memory, capture, **options) ->
            Memory`` (:func:`~clipfields.memory.load` gives a memory of a run folder one);
            None: the memory cannot be updated.

    Attributes:
        last_update: the :class:`clipfields.update.UpdateResult` that made this memory
            (:meth:`update`), else None.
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
        observations=None,
        updater=None,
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
        self.label_embeddings = l2n(label_embeddings)
        self._text = text_encoder
        self._clip = clip_encoder
        # a loader is told apart from a field once, here: what the setter or the loader gives
        # is the field, whatever its type (the server wraps it in a checking proxy)
        loader = field is not None and not _is_module(field)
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
        self._means = None
        self._objects_lock = threading.Lock()
        self._ref: tuple | None = None  # ((reference, near), (E, near mask)): _query.reference
        if observations is not None and len(observations.first_seen) != m:
            raise RunError(f"observations of {len(observations.first_seen)} points for {m}")
        self.observations = observations
        self._updater = updater
        self.last_update = None

    @classmethod
    def from_field(
        cls,
        field,
        dataset,
        *,
        text_encoder=None,
        clip_encoder=None,
        store=None,
        progress: bool = False,
        **options,
    ) -> Memory:
        """A memory in RAM of a field fitted on ``dataset`` (:func:`clipfields.train.fit`):
        its feature store computed over the dataset's scene cloud, nothing read or written.
        The same memory, answer for answer, as :func:`clipfields.memory.load` opens from the
        run folder :func:`clipfields.train.train` writes with those weights.

        Args:
            field: the :class:`~clipfields.field.model.ClipField` (eval mode).
            dataset: its :class:`~clipfields.dataset.PointDataset`, with its scene cloud
                (``scene_xyz [M,3]`` float32 metres, ``scene_rgb``), vocabulary, label
                embeddings and ``meta`` (encoders, background).
            text_encoder / clip_encoder: encoders, or callables building them (default: the
                ones the dataset's ``meta`` names, built on first use).
            store: :class:`~clipfields.store.StoreConfig` (default int8, 99.5% energy).
            progress: tqdm bar while computing the store.
            options: further :class:`Memory` arguments (``object_config``, ``found_rule``,
                ``prompt_template``).
        """
        if dataset.scene_xyz is None:
            raise RunError("the dataset has no scene cloud (PointDataset.scene_xyz)")
        fstore = write_store(None, field, dataset.scene_xyz, store, progress=progress)
        meta = dataset.meta
        encoders = {"text": meta.get("text_encoder"), "clip": meta.get("clip")}
        text0, clip0 = encoder_loaders(encoders, "visual" in fstore.heads)
        bg = meta.get("background")
        reason = meta.get("visual_disabled_reason") or "the dataset had no CLIP embeddings"
        return cls(
            dataset.scene_xyz,
            dataset.scene_rgb,
            fstore,
            list(dataset.vocabulary),
            np.asarray(dataset.text_embeddings, np.float32),
            text_encoder=text_encoder if text_encoder is not None else text0,
            clip_encoder=clip_encoder if clip_encoder is not None else clip0,
            field=field,
            config={
                "encoders": encoders,
                "vocabulary": list(dataset.vocabulary),
                "background": bg,
            },  # fmt: skip
            clip_reason=None if "visual" in fstore.heads else reason,
            background=[bg] if isinstance(bg, str) and bg else [],
            **options,
        )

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
                # the same text asked by concurrent requests is encoded once: the ones that
                # waited for the lock find it in the cache
                with self._cache_lock:
                    for t in missing:
                        found[t] = self._text_cache.get((kind, t))
                missing = [t for t, v in found.items() if v is None]
                if missing:
                    e = enc.encode(missing) if kind == "text" else enc.encode_text(missing)
                    found.update(zip(missing, l2n(e), strict=True))
                    self._remember(kind, missing, found)  # before the next waiter looks
        self._remember(kind, texts, found)
        return np.stack([found[t] for t in texts])

    def _remember(self, kind: str, texts: list[str], found: dict) -> None:
        with self._cache_lock:  # concurrent queries (the server) share the cache
            for t in texts:
                self._text_cache[(kind, t)] = found[t]
                self._text_cache.move_to_end((kind, t))
            while len(self._text_cache) > 512:
                self._text_cache.popitem(last=False)

    def embed_kept(self, texts: list[str]) -> np.ndarray:
        """:meth:`embed_text` of a fixed list (the found rule's reference names): through the
        encoder's on-disk copy (:meth:`clipfields.encoders.TextEncoder.encode_kept`) where it
        has one, so a new process does not embed them again; not in the query cache."""
        texts = [normalize_text(t) for t in texts]
        enc = self._encoder("text")
        keep = getattr(enc, "encode_kept", None)
        if keep is None:
            return self.embed_text(texts, "text")
        with self._encode_lock:
            return l2n(keep(texts))

    def query_embedding(self, text: str, kind: str = "text") -> np.ndarray:
        """``[1,D]`` embedding of a query: the normalised mean of its prompts under
        ``prompt_template`` (:data:`clipfields.text.TEMPLATES`; ``"plain"`` is the text)."""
        return self.query_embeddings([text], kind)

    def query_embeddings(self, texts: list[str], kind: str = "text") -> np.ndarray:
        """``[n,D]``: :meth:`query_embedding` of each of ``texts``, the prompts of all of them
        encoded in one call (the ones not cached yet: one batch for the encoder)."""
        template = TEMPLATES[self.prompt_template]
        prompts = [t.replace("{}", normalize_text(x)) for x in texts for t in template]
        e = self.embed_text(prompts, kind).reshape(len(texts), len(template), -1)
        return l2n(e.mean(axis=1))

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
        """The scene cloud's typical point spacing (m): :func:`clipfields.objects.point_spacing`
        (the median distance to a point's second-nearest neighbour, blind to the twin voxel
        layers of a surface on a voxel boundary)."""
        if self._spacing is None:
            self._spacing = point_spacing(self.xyz, tree=self.tree if self.num_points else None)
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
                visual head) or ``"both"`` (weighted z-scores; see :mod:`clipfields.memory`).
            top_k: how many spatially distinct answers to return (>= 1).
            nms_radius: minimum distance (m) between two top-k answers (0: plain top-k).
            weights: ``(semantic, visual)`` for ``"both"``, or a preset name ``"balanced"``
                (1:1), ``"literal"`` (10:1), ``"visual"`` (1:10).

        Returns:
            a :class:`QueryResult`.
        """
        return _query.query(
            self, text, mode=mode, top_k=top_k, nms_radius=nms_radius, weights=weights
        )

    def query_many(
        self,
        texts: list[str],
        mode: str = "semantic",
        top_k: int = 10,
        nms_radius: float = 0.1,
        weights: str | tuple[float, float] = "balanced",
    ) -> list[QueryResult]:
        """:meth:`query` for each of ``texts`` (options as there), the same answers; in
        ``"semantic"`` mode the scores of all texts come from one pass over the feature store,
        which is what a server answering concurrent requests wants.

        Raises:
            ClipFieldsError: as :meth:`query`, for the first text that is not a valid query.
        """
        return _query.query_many(
            self, list(texts), mode=mode, top_k=top_k, nms_radius=nms_radius, weights=weights
        )

    def _reference(self) -> tuple[np.ndarray, np.ndarray]:
        """``(E [R,Dt], near [R] bool)``: the found rule's reference names embedded with the
        run's text encoder, and which are near a label of the scene's objects (memoised)."""
        return _query.reference(self)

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
                if self.observations is not None:
                    obs = self.observations
                    cell = grouping_cell(self.object_config, self.point_spacing)
                    gone = remains_of_gone(self._objects, obs.first_seen, obs.gone_xyz,
                                           obs.gone_label, obs.gone_in, cell)  # fmt: skip
                    self._objects = [o for o, g in zip(self._objects, gone, strict=True) if not g]
                    for i, o in enumerate(self._objects):
                        o.id = i
                        o.first_seen = int(obs.first_seen[o.indices].min())
                        o.last_seen = int(obs.last_seen[o.indices].max())
                self._owner = object_index(self._objects, self.num_points)
                self._means = mean_operator(self._owner, len(self._objects))
            return self._objects, self._owner

    def object_mean_operator(self):
        """:func:`clipfields.objects.mean_operator` of :meth:`objects` (built once)."""
        self.objects()
        return self._means

    def localize(self, image, top_k: int = 10, nms_radius: float = 0.1) -> QueryResult:
        """Which scene points look like ``image`` (``[H,W,3] uint8`` or a path)?

        The CLIP image embedding of the whole image against the visual head; the result's
        ``best`` / ``top_k`` are where what the image shows is, ``scores`` the heatmap.

        Raises:
            ClipFieldsError: the run has no visual head, or the image cannot be read.
        """
        return _query.localize(self, image, top_k=top_k, nms_radius=nms_radius)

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
        return _segment.segment(
            self,
            depth,
            pose,
            K,
            labels=labels,
            method=method,
            radius=radius,
            chunk=chunk,
            unknown=unknown,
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
        return _goal.look_at(self, target, up=up, mode=mode, require_found=require_found, **kwargs)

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
        return _render.render_png(
            self, path, result, pose=pose, K=K, width=width, height=height, up=up, cmap=cmap
        )

    # ----------------------------------------------------------------------------- updates
    @property
    def can_update(self) -> bool:
        """Whether :meth:`update` can add observations: the memory was loaded from a run
        folder (not an exported memory, nor one built in RAM)."""
        return self._updater is not None

    def update(
        self,
        capture,
        *,
        build=None,
        config=None,
        label_names: list[str] | None = None,
        progress: bool = False,
    ) -> Memory:
        """Add observations: fold ``capture`` into the run this memory was loaded from
        (:func:`clipfields.update.update_run`, the code ``clipfields update`` runs: what is
        gone carved away, what is new added, the field fine-tuned) and return the memory of
        the updated run, its :attr:`last_update` the update's
        :class:`~clipfields.update.UpdateResult`.

        This memory is left as it was and keeps answering from the run's previous state (its
        files stay: an update only adds ``RUN/updates/NNN``), so a server swaps the returned
        one in when it is ready and no query ever sees a half-updated memory. The update goes
        onto the run's newest state (:meth:`clipfields.runs.RunFolder.current`), whichever
        memory of the run it is called on. The new memory shares this one's encoders.

        Args:
            capture: a capture folder or file, or a sequence of :class:`clipfields.frame.Frame`
                (one camera; see :func:`~clipfields.update.update_run`).
            build: how the new frames are labelled (:class:`clipfields.dataset.BuildConfig`;
                default ``gt``: the frames' own ``labels["semantic"]``).
            config: :class:`clipfields.update.UpdateConfig` (fine-tuning steps, replay,
                depth tolerance).
            label_names: with frames, ``label_names[i]`` names their label id ``i``.
            progress: tqdm bars while labelling, fine-tuning and computing the new store.

        Raises:
            ClipFieldsError: the memory was not loaded from a run folder (an exported memory,
            or one built in RAM); a malformed frame or setting (nothing is changed then).
        """
        if self._updater is None:
            raise ClipFieldsError(
                "this memory cannot be updated: it was not loaded from a run folder (an "
                "exported memory or one built in RAM); update its run and load or export it "
                "again"
            )
        return self._updater(self, capture, build=build, config=config,
                             label_names=label_names, progress=progress)  # fmt: skip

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
