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

The package's private modules: ``_result`` (:class:`QueryResult`, :class:`SegmentResult`,
:func:`not_found_reason`, :func:`top_k_distinct`), ``_query`` (text and image queries),
``_segment`` (:func:`check_view`, segmentation), ``_goal`` (navigation goals), ``_render``
(heatmap images), ``_core`` (the :class:`Memory` class, whose long methods call those) and
``_load`` (:func:`load`); this module re-exports the public names.
"""

from clipfields.memory._core import Memory
from clipfields.memory._load import label_embeddings, load
from clipfields.memory._query import MODES, WEIGHT_PRESETS, load_image
from clipfields.memory._result import QueryResult, SegmentResult, not_found_reason, top_k_distinct
from clipfields.memory._segment import MAX_COORD_M, MAX_RAY_SLOPE, check_view
from clipfields.store import CACHE_VERSION

__all__ = [
    "CACHE_VERSION",
    "MAX_COORD_M",
    "MAX_RAY_SLOPE",
    "MODES",
    "WEIGHT_PRESETS",
    "Memory",
    "QueryResult",
    "SegmentResult",
    "check_view",
    "label_embeddings",
    "load",
    "load_image",
    "not_found_reason",
    "top_k_distinct",
]
