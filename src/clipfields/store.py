"""The feature store: the field's outputs at the scene points, compact and memory-mapped.

A query scores every scene point against a text embedding, so a memory keeps the field's
(L2-normalised) semantic and visual outputs at its scene points. Stored as they come (``[M,768]``
float32) they take 3 KB a point: 8 GB for a 2.7 M-point room. The store keeps, per head:

- a projection onto the ``k`` directions that carry the features' energy (an uncentred PCA:
  the top eigenvectors of ``E[f f^T]``, fitted on up to ``StoreConfig.fit_points`` scene points
  drawn at random). A field trained on L labels puts nearly all of its outputs' energy into
  about L directions (the room benchmark's apartment, 25 labels, the paper's field: 32 of 768
  dims keep 99.9%; ``python -m clipfields.bench.room --only apartment`` prints it under
  ``export.store.heads_info``): ``k`` is the fewest multiple of 16 that keeps
  ``StoreConfig.energy`` (default 99.9%) of it, or ``StoreConfig.dims``;
- the projected rows in ``int8`` with one float32 scale per row (``y_i ~ scale_i * codes_i``,
  ``scale_i = max|y_i| / 127``), or in float16 / float32 (``StoreConfig.dtype``).

The score of point ``i`` for a query embedding ``e`` is ``scale_i * codes_i . (B e)`` with ``B``
the ``[k,D]`` basis: one pass over the codes, in chunks of ``StoreConfig.chunk`` rows. For int8
codes the product runs in integers (``torch._int_mm``, exact int32 sums) against the query
quantised in two int8 parts, ``B e ~ s (q_hi + q_lo / 254)``: each query coordinate within
``max|B e| / 64516``, so the query side costs ~1e-5 of the score's range; the codes' rounding
(at most ``scale_i / 2`` a coordinate) is the store's own error. Where that kernel is missing, chunks are converted to float32 one at a time.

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

A run folder's store (:func:`run_store`) is cached in ``cache/points-<key>.safetensors``, keyed
to the sha256 of its weights and scene (:func:`read_scene`) and to the :class:`StoreConfig`.
"""

from __future__ import annotations

import hashlib
import json
import os
from contextlib import contextmanager
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import torch

from clipfields.errors import RunError, bad_option
from clipfields.files import sha256_file, temp_file_beside
from clipfields.train import load_field

STORE_VERSION = 1
CACHE_VERSION = 2  # 2: compact feature stores (this module); 1: float16 [M, D] arrays
HEADS = ("semantic", "visual")
FIELD_CHUNK = 16384  # points per field pass while writing (bounds the heads' activations)
#: In-memory full features (:meth:`FeatureStore.from_arrays`) are float32 up to this many bytes a
#: head, float16 above (a search reads them all: memory traffic sets its time).
FLOAT32_LIMIT_BYTES = 1 << 30
DTYPES = {"int8": np.int8, "float16": np.float16, "float32": np.float32}
#: numpy dtype -> safetensors dtype name, and back.
ST_DTYPES = {
    np.dtype(np.float32): "F32", np.dtype(np.float16): "F16", np.dtype(np.int8): "I8",
    np.dtype(np.int32): "I32", np.dtype(np.uint8): "U8", np.dtype(np.int64): "I64",
    np.dtype(np.float64): "F64", np.dtype(np.int16): "I16",
}  # fmt: skip
NP_DTYPES = {v: k for k, v in ST_DTYPES.items()}


@dataclass
class StoreConfig:
    """How the field's outputs are stored (see the module docstring).

    Attributes:
        dtype: ``"int8"`` (default; one scale per row), ``"float16"`` or ``"float32"``.
        dims: projected dimensions per head; None (default) picks the fewest multiple of 16
            keeping ``energy``; a value >= the head's dim stores it unprojected.
        energy: the share of the features' mean squared norm the projection keeps (default
            0.999, set before measuring; checked on the room benchmark's apartment, where every
            class query lands on its class with the store as with the float32 features).
        fit_points: scene points (drawn at random with ``seed``) the projection is fitted on.
        chunk: rows per chunk when searching the store (the field runs on chunks of at most
            :data:`FIELD_CHUNK` points).
        seed: seeds the draw of ``fit_points``.
    """

    dtype: str = "int8"
    dims: int | None = None
    energy: float = 0.999
    fit_points: int = 65536
    chunk: int = 65536
    seed: int = 0

    def check(self) -> None:
        if self.dtype not in DTYPES:
            bad_option("StoreConfig.dtype", self.dtype, f"one of {', '.join(DTYPES)}")
        if self.dims is not None and (isinstance(self.dims, bool) or int(self.dims) < 1):
            bad_option("StoreConfig.dims", self.dims, "a positive number of dimensions")
        if not (isinstance(self.energy, int | float) and 0.0 < self.energy <= 1.0):
            bad_option("StoreConfig.energy", self.energy, "a number in (0, 1]")
        for name in ("fit_points", "chunk"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or v < 1:
                bad_option(f"StoreConfig.{name}", v, "a positive integer")

    def key(self) -> str:
        """Short hash of the settings that change the stored values (not ``chunk``)."""
        d = {k: v for k, v in asdict(self).items() if k != "chunk"}
        return hashlib.sha256(json.dumps(d, sort_keys=True).encode()).hexdigest()[:8]


# ------------------------------------------------------------------------ safetensors I/O


def _header_bytes(specs: list[tuple[str, np.dtype, tuple]], metadata: dict | None):
    """The safetensors header for tensors laid out in ``specs`` order: ``(bytes, offsets)``."""
    header: dict = {}
    if metadata:
        header["__metadata__"] = {str(k): str(v) for k, v in metadata.items()}
    offsets, pos = {}, 0
    for name, dtype, shape in specs:
        n = int(np.prod(shape, dtype=np.int64)) * np.dtype(dtype).itemsize
        header[name] = {"dtype": ST_DTYPES[np.dtype(dtype)], "shape": [int(s) for s in shape],
                        "data_offsets": [pos, pos + n]}  # fmt: skip
        offsets[name] = (pos, pos + n)
        pos += n
    raw = json.dumps(header, separators=(",", ":")).encode()
    raw += b" " * (-len(raw) % 8)  # the data start stays 8-byte aligned (as safetensors pads)
    return len(raw).to_bytes(8, "little") + raw, offsets, pos


class StreamedSafetensors:
    """Write a safetensors file whose tensors are filled in pieces (too large to hold at once).

    ``specs`` fixes names, dtypes and shapes up front (the header); :meth:`array` gives a
    writable memory-mapped view of one tensor's bytes; :meth:`commit` flushes, fsyncs and
    renames the temp file onto ``path`` (atomic). The result is an ordinary safetensors file
    (``safetensors.safe_open`` reads it). Tensors are laid out in ``specs`` order: list wider
    dtypes first so every tensor starts aligned to its element size.
    """

    def __init__(self, path, specs: list[tuple[str, object, tuple]], metadata=None):
        self.path = Path(path)
        head, self._offsets, total = _header_bytes(
            [(n, np.dtype(d), tuple(s)) for n, d, s in specs], metadata
        )
        self._specs = {n: (np.dtype(d), tuple(s)) for n, d, s in specs}
        self._tmp = temp_file_beside(self.path)
        with open(self._tmp, "wb") as f:
            f.write(head)
            f.truncate(len(head) + total)
        self._data = (
            np.memmap(self._tmp, np.uint8, "r+", offset=len(head), shape=(total,))
            if total
            else np.zeros(0, np.uint8)
        )

    def array(self, name: str) -> np.ndarray:
        dtype, shape = self._specs[name]
        a, b = self._offsets[name]
        return self._data[a:b].view(dtype).reshape(shape)

    def commit(self) -> None:
        if isinstance(self._data, np.memmap):
            self._data.flush()
        del self._data
        with open(self._tmp, "rb") as f:
            os.fsync(f.fileno())
        os.replace(self._tmp, self.path)

    def abort(self) -> None:
        self._data = None
        Path(self._tmp).unlink(missing_ok=True)


def mmap_safetensors(path) -> tuple[dict[str, np.ndarray], dict]:
    """Memory-map every tensor of a safetensors file: ``({name: array}, metadata)``.

    The file is first opened with ``safetensors.safe_open`` (which validates it); the arrays are
    copy-on-write maps of its pages (``np.memmap`` mode ``"c"``: writable for torch, never
    written back, no copy until written). Raises :class:`RunError` naming the file when it is
    missing or not a valid safetensors file.
    """
    from safetensors import safe_open

    path = Path(path)
    try:
        with safe_open(str(path), framework="np") as f:
            meta = f.metadata() or {}
            names = list(f.keys())
        with open(path, "rb") as f:
            n = int.from_bytes(f.read(8), "little")
            header = json.loads(f.read(n))
    except FileNotFoundError:
        raise RunError(f"{path}: missing") from None
    except Exception as e:  # safetensors raises several types for corrupt files
        raise RunError(f"{path}: unreadable, truncated or corrupt ({e})") from None
    start = 8 + n
    out: dict[str, np.ndarray] = {}
    for name in names:
        h = header[name]
        dtype = NP_DTYPES.get(h["dtype"])
        if dtype is None:
            raise RunError(f"{path}: tensor {name!r} has unsupported dtype {h['dtype']}")
        a, b = h["data_offsets"]
        shape = tuple(h["shape"])
        if b == a:
            out[name] = np.zeros(shape, dtype)
            continue
        out[name] = np.memmap(path, dtype, "c", offset=start + a, shape=shape)
    return out, meta


# ----------------------------------------------------------------------------- searching


def _int_mm_ok() -> bool:
    """Whether ``torch._int_mm`` (int8 x int8 -> exact int32) runs on this CPU build."""
    try:
        a = torch.ones(17, 8, dtype=torch.int8)
        return bool((torch._int_mm(a, torch.ones(8, 8, dtype=torch.int8)) == 8).all())
    except (AttributeError, RuntimeError, NotImplementedError):
        return False


_INT_MM: bool | None = None


@contextmanager
def one_thread():
    """Run torch ops of the calling thread on one thread (torch's thread count is per calling
    thread under OpenMP; other threads keep theirs). The int8 search is a stream of small
    chunked products, memory-bound and cache-friendly: a second thread hardly speeds it up,
    and with OpenMP's default spin-waiting on a machine whose cores are busy with other work
    every chunk's fork/join can stall on a descheduled thread. One thread is also what a
    query should take of a robot's CPU."""
    n = torch.get_num_threads()
    if n == 1:
        yield
        return
    torch.set_num_threads(1)
    try:
        yield
    finally:
        torch.set_num_threads(n)


#: The low part of a split query counts in steps of ``s / LO_STEPS`` (``s``: the high part's).
LO_STEPS = 254.0


def _split_int8(q: np.ndarray) -> tuple[torch.Tensor, np.ndarray]:
    """``q [k,n] float`` -> ``(Q [k, 2n] int8, s [n])`` with
    ``q[:, j] ~ s[j] * (Q[:, 2j] + Q[:, 2j+1] / LO_STEPS)``, ``s[j] = max|q[:, j]| / 127``:
    each coordinate within ``s[j] / (2 * LO_STEPS)`` (the high part's rounding residual, at
    most ``s / 2``, is itself rounded to ``s / LO_STEPS``)."""
    k, n = q.shape
    s = np.maximum(np.abs(q).max(axis=0), 1e-30) / 127.0
    hi = np.clip(np.rint(q / s), -127, 127)
    lo = np.clip(np.rint((q - hi * s) / s * LO_STEPS), -127, 127)
    Q = np.zeros((k, 2 * n), np.int8)
    Q[:, 0 : 2 * n : 2] = hi
    Q[:, 1 : 2 * n : 2] = lo
    return torch.from_numpy(Q), s


class HeadStore:
    """One head's stored features (arrays may be memory-mapped).

    Args:
        codes: ``[M,k]`` int8 / float16 / float32.
        scale: ``[M]`` float32 per-row scale (int8 codes), else None.
        basis: ``[k,D]`` float32 orthonormal rows (None: no projection, k = D).
        chunk: rows per chunk when searching.
    """

    def __init__(self, codes, scale=None, basis=None, chunk: int = 65536):
        self.codes = codes
        self.scale = scale
        self.basis = None if basis is None else np.ascontiguousarray(basis, np.float32)
        self.chunk = int(chunk)
        self.dim = int(codes.shape[1] if basis is None else self.basis.shape[1])

    @property
    def dims(self) -> int:
        return int(self.codes.shape[1])

    @property
    def nbytes(self) -> int:
        n = self.codes.nbytes + (0 if self.scale is None else self.scale.nbytes)
        return int(n + (0 if self.basis is None else self.basis.nbytes))

    def project(self, emb: np.ndarray) -> np.ndarray:
        """``[n,D]`` query embeddings -> ``[n,k]`` in the store's coordinates."""
        e = np.asarray(emb, np.float32)
        return e if self.basis is None else e @ self.basis.T

    def _chunks(self):
        m = len(self.codes)
        for s in range(0, m, self.chunk):
            yield s, min(s + self.chunk, m)

    def scores(self, emb: np.ndarray) -> np.ndarray:
        """``[M,n] float32``: the stored features' dot products with ``emb [n,D]``."""
        global _INT_MM
        q = self.project(emb)  # [n,k]
        m, n = len(self.codes), q.shape[0]
        out = np.empty((m, n), np.float32)
        dt = self.codes.dtype
        if dt == np.int8:
            if _INT_MM is None:
                _INT_MM = _int_mm_ok()
        if dt == np.int8 and _INT_MM:
            Q, s = _split_int8(q.T.astype(np.float64))
            W = np.zeros((Q.shape[1], n), np.float32)  # int32 sums [C, 2n] -> scores [C, n]
            W[0 : 2 * n : 2, :] = np.diag(s)
            W[1 : 2 * n : 2, :] = np.diag(s / LO_STEPS)
            tw = torch.from_numpy(W)
            tout = torch.from_numpy(out)
            with one_thread():
                for a, b in self._chunks():
                    r = torch._int_mm(torch.from_numpy(self.codes[a:b]), Q)
                    torch.mm(r.float(), tw, out=tout[a:b])  # exact: |sums| < 2**24
        elif dt == np.int8:  # no integer kernel: convert one chunk at a time
            tq = torch.from_numpy(np.ascontiguousarray(q.T, np.float32))
            tout = torch.from_numpy(out)
            with one_thread():
                for a, b in self._chunks():
                    tout[a:b] = torch.from_numpy(self.codes[a:b]).float() @ tq
        else:  # float codes: one product over the rows as they are (torch's threads)
            tq = torch.from_numpy(np.ascontiguousarray(q.T, dt))
            with torch.inference_mode():
                out[:] = (torch.from_numpy(np.asarray(self.codes)) @ tq).float().numpy()
        if self.scale is not None:
            out *= np.asarray(self.scale)[:, None]
        return out

    def best(self, emb: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``(ids [M] int32, scores [M] float32)``: per point, the best of the ``n`` rows of
        ``emb`` and its score, chunk by chunk (never an ``[M,n]`` array)."""
        m = len(self.codes)
        ids = np.empty(m, np.int32)
        best = np.empty(m, np.float32)
        full = self.chunk
        for a, b in self._chunks():
            part = HeadStore(self.codes[a:b], None if self.scale is None else self.scale[a:b],
                             self.basis, full)  # fmt: skip
            s = part.scores(emb)
            ids[a:b] = s.argmax(1)
            best[a:b] = s[np.arange(b - a), ids[a:b]]
        return ids, best

    def decode(self) -> np.ndarray:
        """``[M,D] float32`` reconstructed features (for tests and analysis; a full copy)."""
        f = np.asarray(self.codes, np.float32)
        if self.scale is not None:
            f = f * np.asarray(self.scale)[:, None]
        return f if self.basis is None else f @ self.basis


class FeatureStore:
    """The stored outputs of a field at ``M`` scene points.

    Attributes:
        heads: ``{"semantic": HeadStore, "visual": HeadStore}`` (visual only with CLIP).
        instance: ``[M] int32`` instance ids (-1 none), or None.
        meta: the file's metadata (empty for an in-memory store).
        path: the file, or None.
    """

    def __init__(self, heads: dict[str, HeadStore], instance=None, meta=None, path=None):
        if "semantic" not in heads:
            raise RunError("features have no semantic head")
        self.heads = heads
        self.instance = instance
        self.meta = dict(meta or {})
        self.path = None if path is None else Path(path)
        m = {len(h.codes) for h in heads.values()} | (
            set() if instance is None else {len(instance)}
        )
        if len(m) != 1:
            raise RunError(f"feature store heads disagree on the number of points: {sorted(m)}")
        self.num_points = m.pop()

    @classmethod
    def from_arrays(cls, features: dict, chunk: int = 65536) -> FeatureStore:
        """An in-memory store of full features (no projection, no quantisation): ``{"semantic":
        [M,Dt], "visual": [M,Dc] | None, "instance": [M] | None}``; the rows are L2-normalised
        here and held in float32, or float16 above :data:`FLOAT32_LIMIT_BYTES` a head."""
        heads = {}
        for name in HEADS:
            f = features.get(name)
            if f is None:
                continue
            f = np.asarray(f, np.float32)
            f = f / np.maximum(np.linalg.norm(f, axis=1, keepdims=True), 1e-12)
            if f.nbytes > FLOAT32_LIMIT_BYTES:  # a search reads it all: halve the bytes
                f = f.astype(np.float16)
            heads[name] = HeadStore(np.ascontiguousarray(f), chunk=chunk)
        inst = features.get("instance")
        return cls(heads, None if inst is None else np.asarray(inst, np.int32))

    @property
    def nbytes(self) -> int:
        n = sum(h.nbytes for h in self.heads.values())
        return int(n + (0 if self.instance is None else self.instance.nbytes))

    def describe(self) -> dict:
        """``{"points", "bytes", "heads": {name: {"dim", "dims", "dtype"}}}``."""
        return {
            "points": self.num_points,
            "bytes": self.nbytes,
            "heads": {
                n: {"dim": h.dim, "dims": h.dims, "dtype": str(h.codes.dtype)}
                for n, h in self.heads.items()
            },  # fmt: skip
        }


def open_store(path, chunk: int | None = None) -> FeatureStore:
    """Open a store file written by :func:`write_store`, memory-mapped.

    Raises:
        RunError: missing, corrupt, another store version, or missing tensors (named file).
    """
    arrays, meta = mmap_safetensors(path)
    if meta.get("store_version") != str(STORE_VERSION):
        raise RunError(
            f"{path}: feature store version {meta.get('store_version')!r}, this clipfields "
            f"reads {STORE_VERSION}"
        )
    try:
        info = json.loads(meta.get("heads", "{}"))
        chunk = chunk or int(meta.get("chunk", 65536))
        heads = {}
        for name in info:
            heads[name] = HeadStore(arrays[f"{name}.codes"], arrays.get(f"{name}.scale"),
                                    arrays.get(f"{name}.basis"), chunk)  # fmt: skip
    except (KeyError, ValueError, TypeError) as e:
        raise RunError(f"{path}: malformed feature store ({type(e).__name__}: {e})") from None
    return FeatureStore(heads, arrays.get("instance"), meta, path)


# ----------------------------------------------------------------------------- writing


def _normalize(x: torch.Tensor) -> np.ndarray:
    return torch.nn.functional.normalize(x.float(), dim=-1).numpy()


def fit_basis(
    f: np.ndarray | None, dims: int | None, energy: float, moment: np.ndarray | None = None
) -> tuple[np.ndarray | None, float]:
    """The projection of one head from sample features ``f [n,D]`` (unit rows), or from their
    second moment ``moment = f^T f / n`` ``[D,D]`` (accumulated in chunks).

    Returns:
        ``(basis [k,D] float32 or None for no projection, energy kept)``: the top ``k``
        eigenvectors of the second moment, ``k = dims`` or the fewest multiple of 16 keeping
        ``energy`` of its trace.
    """
    if moment is None:
        f = np.asarray(f, np.float64)
        moment = f.T @ f / max(len(f), 1)
    C = np.asarray(moment, np.float64)
    d = C.shape[0]
    w, v = np.linalg.eigh(C)
    w, v = w[::-1].clip(min=0.0), v[:, ::-1]
    cum = np.cumsum(w) / max(float(w.sum()), 1e-30)
    if dims is None:
        k = int(np.searchsorted(cum, energy - 1e-12) + 1)
        k = min(d, -(-k // 16) * 16)
    else:
        k = min(int(dims), d)
    if k >= d:
        return None, 1.0
    return np.ascontiguousarray(v[:, :k].T, np.float32), float(cum[k - 1])


def write_store(
    path,
    field,
    xyz: np.ndarray,
    config: StoreConfig | None = None,
    metadata: dict | None = None,
    progress: bool = False,
) -> FeatureStore:
    """Run ``field`` over the scene points ``xyz [M,3]`` (metres) and write its store to
    ``path`` (atomically), in chunks; returns it opened (memory-mapped).

    Args:
        field: a :class:`~clipfields.field.model.ClipField` (eval mode).
        config: :class:`StoreConfig` (default: int8, projection keeping 99.9%).
        metadata: extra string metadata (e.g. the sha256 of the weights and the scene).
    """
    from tqdm import tqdm

    config = config or StoreConfig()
    config.check()
    xyz = np.asarray(xyz, np.float32)
    m = len(xyz)
    if m == 0:
        raise RunError("the scene cloud is empty")
    heads = [h for h in field.head_names if h in HEADS]
    with_instance = "instance" in field.head_names
    dtype = np.dtype(DTYPES[config.dtype])
    # 1. the projection, from a random sample of the scene
    rng = np.random.default_rng(config.seed)
    n_fit = min(m, config.fit_points)
    sample = np.sort(rng.choice(m, n_fit, replace=False)) if n_fit < m else np.arange(m)
    bases, kept = {}, {}
    moments = {h: 0.0 for h in heads}  # f^T f summed chunk by chunk (float64)
    with torch.inference_mode():
        for s in range(0, n_fit, FIELD_CHUNK):
            out = field(torch.from_numpy(xyz[sample[s : s + FIELD_CHUNK]]), heads=heads)
            for h in heads:
                f = _normalize(out[h])
                moments[h] = moments[h] + (f.T @ f).astype(np.float64)
    for h in heads:
        bases[h], kept[h] = fit_basis(None, config.dims, config.energy, moments[h] / n_fit)
    del moments
    dims = {h: (field.heads[h][2].out_features if bases[h] is None else len(bases[h]))
            for h in heads}  # fmt: skip
    # 2. the file: wide dtypes first (alignment), codes last
    specs = []
    for h in heads:
        if bases[h] is not None:
            specs.append((f"{h}.basis", np.float32, bases[h].shape))
    if dtype == np.int8:
        specs += [(f"{h}.scale", np.float32, (m,)) for h in heads]
    if with_instance:
        specs.append(("instance", np.int32, (m,)))
    specs += [(f"{h}.codes", dtype, (m, dims[h])) for h in heads]
    info = {h: {"dim": int(field.heads[h][2].out_features), "dims": int(dims[h]),
                "energy": round(kept[h], 6)} for h in heads}  # fmt: skip
    meta = {"store_version": str(STORE_VERSION), "dtype": config.dtype, "heads": json.dumps(info),
            "chunk": str(config.chunk), "config": json.dumps(asdict(config)),
            **(metadata or {})}  # fmt: skip
    w = StreamedSafetensors(path, specs, meta)
    try:
        for h in heads:
            if bases[h] is not None:
                w.array(f"{h}.basis")[:] = bases[h]
        x = torch.from_numpy(xyz)
        names = heads + (["instance"] if with_instance else [])
        bar = tqdm(total=m, desc="caching field outputs", unit="pt", unit_scale=True,
                   disable=None if progress else True)  # fmt: skip
        with torch.inference_mode(), bar:
            for s in range(0, m, FIELD_CHUNK):
                e = min(s + FIELD_CHUNK, m)
                out = field(x[s:e], heads=names)
                for h in heads:
                    f = _normalize(out[h])
                    y = f if bases[h] is None else f @ bases[h].T
                    codes = w.array(f"{h}.codes")
                    if dtype == np.int8:
                        sc = np.maximum(np.abs(y).max(axis=1), 1e-12) / 127.0
                        codes[s:e] = np.clip(np.rint(y / sc[:, None]), -127, 127)
                        w.array(f"{h}.scale")[s:e] = sc
                    else:
                        codes[s:e] = y.astype(dtype)
                if with_instance:
                    w.array("instance")[s:e] = (out["instance"].argmax(dim=1) - 1).numpy()
                bar.update(e - s)
        w.commit()
    except BaseException:
        w.abort()
        raise
    return open_store(path, config.chunk)


def quality(reference: FeatureStore, store: FeatureStore, emb: np.ndarray, xyz=None) -> dict:
    """How much a compact store changes the answers against ``reference`` (e.g. float32, no
    projection) for query embeddings ``emb [n,D]`` (semantic head).

    Returns:
        ``{"queries", "same_best_point", "best_point_distance_m": {"median", "max"} (with
        xyz), "score_error": {"max", "mean"}}`` (score errors in cosine units).
    """
    a = reference.heads["semantic"].scores(emb)
    b = store.heads["semantic"].scores(emb)
    ia, ib = a.argmax(0), b.argmax(0)
    out = {"queries": int(len(ia)), "same_best_point": int((ia == ib).sum())}
    if xyz is not None:
        d = np.linalg.norm(np.asarray(xyz)[ia] - np.asarray(xyz)[ib], axis=1)
        out["best_point_distance_m"] = {"median": float(np.median(d)), "max": float(d.max())}
    err = np.abs(a - b)
    out["score_error"] = {"max": float(err.max()), "mean": float(err.mean())}
    return out


# ------------------------------------------------------------- the store of a run folder


def _cache_key(run_dir: Path, config: StoreConfig) -> tuple[str, str, str]:
    m = sha256_file(run_dir / "model.safetensors")
    s = sha256_file(run_dir / "scene.safetensors")
    return m, s, f"{m[:16]}-{s[:8]}-{config.key()}"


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


def read_scene(path: Path) -> tuple[np.ndarray, np.ndarray | None]:
    """``(xyz [M,3] float32, rgb [M,3] uint8 | None)`` of a ``scene.safetensors``,
    memory-mapped (:func:`clipfields.store.mmap_safetensors`)."""
    if not path.is_file():
        raise RunError(
            f"{path}: missing; the run has no scene cloud to query (was the dataset built "
            "without one?)"
        )
    arrays, _ = mmap_safetensors(path)
    xyz, rgb = arrays.get("xyz"), arrays.get("rgb")
    if xyz is None or xyz.ndim != 2 or xyz.shape[1] != 3 or xyz.dtype != np.float32:
        raise RunError(f"{path}: unreadable (no xyz [M,3] float32 array)")
    return xyz, rgb


def run_store(
    run_dir, config: StoreConfig | None = None, backend: str = "auto", progress: bool = True
) -> tuple[FeatureStore, object | None]:
    """The feature store of a run folder: its valid cache, or computed now (in chunks) and
    cached in ``cache/points-<key>.safetensors`` (stale caches removed).

    Returns:
        ``(store, field)``: the store (memory-mapped) and the field when it had to be loaded
        to compute the store, else None. A read-only run folder gets its store in a temporary
        file, unlinked once mapped.

    Raises:
        RunError: not a run, corrupt weights (checked against ``state.json``), no scene.
    """

    run_dir = Path(run_dir)
    config = config or StoreConfig()
    config.check()
    if not (run_dir / "model.safetensors").is_file():
        raise RunError(f"{run_dir / 'model.safetensors'}: missing (the run has no saved weights)")
    xyz, _ = read_scene(run_dir / "scene.safetensors")
    m_sha, s_sha, key = _cache_key(run_dir, config)
    _verify_model_checksum(run_dir, m_sha)
    cpath = run_dir / "cache" / f"points-{key}.safetensors"
    if cpath.is_file():
        try:
            store = open_store(cpath, config.chunk)
            meta = store.meta
            if (
                meta.get("model_sha256") == m_sha
                and meta.get("scene_sha256") == s_sha
                and meta.get("cache_version") == str(CACHE_VERSION)
                and store.num_points == len(xyz)
            ):
                return store, None
        except RunError:
            pass  # unreadable cache: recompute
    field, _ = load_field(run_dir, backend=backend)
    meta = {"cache_version": str(CACHE_VERSION), "model_sha256": m_sha, "scene_sha256": s_sha}
    try:
        cpath.parent.mkdir(parents=True, exist_ok=True)
        store = write_store(cpath, field, xyz, config, meta, progress=progress)
    except OSError:  # a read-only run folder: a temporary store, mapped, then unlinked
        import os
        import tempfile

        fd, tmp = tempfile.mkstemp(prefix="clipfields-store-", suffix=".safetensors")
        os.close(fd)
        try:
            store = write_store(tmp, field, xyz, config, meta, progress=progress)
        finally:
            Path(tmp).unlink(missing_ok=True)
        return store, field
    for old in cpath.parent.glob("points-*.safetensors"):
        if old != cpath:
            old.unlink(missing_ok=True)
    return store, field
