"""The feature store: the field's outputs at the scene points, compact and memory-mapped.

A query scores every scene point against a text embedding, so a memory keeps the field's
(L2-normalised) semantic and visual outputs at its scene points. Stored as they come (``[M,768]``
float32) they take 3 KB a point: 8 GB for a 2.7 M-point room. The store keeps, per head:

- a projection onto the ``k`` directions that carry the features' energy (an uncentred PCA:
  the top eigenvectors of ``E[f f^T]``, fitted on up to ``StoreConfig.fit_points`` scene points
  drawn at random). A field trained on L labels puts nearly all of its outputs' energy into
  about L directions (the room benchmark's apartment, 25 labels, the paper's field: 32 of 768
  dims keep 99.7%, 48 keep 99.9%; ``python -m benchmarks.room --only apartment`` prints it under
  ``export.store.heads_info``): ``k`` is the fewest multiple of 16 that keeps
  ``StoreConfig.energy`` (default 99.5%) of it, or ``StoreConfig.dims``;
- the projected rows in ``int8`` with one float32 scale per row (``y_i ~ scale_i * codes_i``,
  ``scale_i = max|y_i| / 127``), or in float16 / float32 (``StoreConfig.dtype``).

The score of point ``i`` for a query embedding ``e`` is ``scale_i * codes_i . (B e)`` with ``B``
the ``[k,D]`` basis: one pass over the codes, in chunks of ``StoreConfig.chunk`` rows. For int8
codes the product runs in integers (``torch._int_mm``, exact int32 sums) against the query
quantised in two int8 parts, ``B e ~ s (q_hi + q_lo / 254)``: each query coordinate within
``max|B e| / 64516``, so the query side costs ~1e-5 of the score's range; the codes' rounding
(at most ``scale_i / 2`` a coordinate) is the store's own error. That kernel runs where torch
is loaded and the CPU has int8 dot-product units (:func:`clipfields.cpu.has_int8_dot`);
elsewhere chunks are converted to float32 one at a time and multiplied by the float query in
numpy on one BLAS thread (on an AVX2-only CPU, the faster of the two).

Storage: one safetensors file, written in a single streamed pass (the header is known before
the data: shapes follow from the scene size and ``k``), read back memory-mapped
(:func:`mmap_safetensors`; the pages are the file's, shared, never copied to float32)::

    {head}.basis   [k,D] float32   (absent when k = D: no projection)
    {head}.scale   [M]   float32   (int8 codes only)
    instance       [M]   int32     (instance id per point, -1 none; runs with an instance head)
    {head}.codes   [M,k] int8 | float16 | float32

with metadata ``store_version``, ``dtype`` and ``heads`` (JSON ``{head: {"dim", "dims",
"energy"}}``) plus the caller's keys. Peak memory while writing is one chunk of field outputs;
while searching, one chunk of converted codes and the ``[M]`` scores.

A store can be cached in a file whose metadata holds the caller's key (:func:`cached_store`):
a run folder's (:func:`clipfields.runs.run_store`) is keyed to the sha256 of its weights and
scene (:func:`read_scene`) and to the :class:`StoreConfig`. This package knows no file names:
every path comes from the caller.

The package: :mod:`._format` (:class:`StoreConfig`, the constants, streamed and memory-mapped
safetensors I/O), :mod:`._search` (:class:`HeadStore`, :class:`FeatureStore`, the chunked
int8 search, :func:`open_store`) and :mod:`._write` (:func:`fit_basis`, :func:`write_store`,
:func:`quality`, :func:`read_scene`, :func:`cached_store`).
"""

from clipfields.store._format import (
    CACHE_VERSION,
    DTYPES,
    FIELD_CHUNK,
    FLOAT32_LIMIT_BYTES,
    HEADS,
    NP_DTYPES,
    ST_DTYPES,
    STORE_VERSION,
    StoreConfig,
    StreamedSafetensors,
    mmap_safetensors,
)
from clipfields.store._search import (
    LO_STEPS,
    FeatureStore,
    HeadStore,
    one_thread,
    open_store,
    store_of_arrays,
)
from clipfields.store._write import cached_store, fit_basis, quality, read_scene, write_store

__all__ = [
    "CACHE_VERSION",
    "DTYPES",
    "FIELD_CHUNK",
    "FLOAT32_LIMIT_BYTES",
    "HEADS",
    "LO_STEPS",
    "NP_DTYPES",
    "STORE_VERSION",
    "ST_DTYPES",
    "FeatureStore",
    "HeadStore",
    "StoreConfig",
    "StreamedSafetensors",
    "cached_store",
    "fit_basis",
    "mmap_safetensors",
    "one_thread",
    "open_store",
    "quality",
    "read_scene",
    "store_of_arrays",
    "write_store",
]
