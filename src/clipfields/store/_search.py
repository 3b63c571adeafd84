"""Searching a feature store: :class:`HeadStore` (one head's projected codes, scored against
query embeddings chunk by chunk; int8 codes in exact integer products against a two-part int8
query), :class:`FeatureStore` (the heads of a scene) and :func:`open_store` (a store file,
memory-mapped).

The int8 products run in ``torch._int_mm`` (exact int32 sums against a two-part int8 query)
when the process has torch loaded already (a server, training, the viewer) and the CPU has
int8 dot-product units (VNNI, AMX-INT8: :func:`clipfields.cpu.has_int8_dot`); otherwise in
numpy, each chunk of codes in float32 against the float query: within the two-part query's
rounding of the same scores, and a one-shot query does not import torch (about a second) for
one product. On an AVX2-only CPU the numpy chunks are the faster kernel (about 5x).
"""

from __future__ import annotations

import json
import sys
from contextlib import contextmanager
from pathlib import Path

import numpy as np

from clipfields import cpu
from clipfields.errors import RunError
from clipfields.store._format import (
    FLOAT32_LIMIT_BYTES,
    HEADS,
    STORE_VERSION,
    mmap_safetensors,
)


def _int_mm_ok() -> bool:
    """Whether ``torch._int_mm`` (int8 x int8 -> exact int32) runs on this CPU build."""
    import torch  # lazy: only a process that has torch loaded gets here

    try:
        a = torch.ones(17, 8, dtype=torch.int8)
        return bool((torch._int_mm(a, torch.ones(8, 8, dtype=torch.int8)) == 8).all())
    except (AttributeError, RuntimeError, NotImplementedError):
        return False


_INT_MM: bool | None = None


def _torch_int_mm():
    """torch, when it is loaded in this process, its ``_int_mm`` runs here and the CPU has
    int8 dot-product units (:func:`clipfields.cpu.has_int8_dot`); else None (numpy's float32
    chunks, the faster kernel without those units)."""
    global _INT_MM
    torch = sys.modules.get("torch")
    if torch is None or _INT_MM is False:
        return None
    if not cpu.has_int8_dot():  # (its probe imports torch, loaded by now)
        return None
    if _INT_MM is None:
        _INT_MM = _int_mm_ok()
    return torch if _INT_MM else None


@contextmanager
def one_thread():
    """Run torch ops of the calling thread on one thread (torch's thread count is per calling
    thread under OpenMP; other threads keep theirs). The int8 search is a stream of small
    chunked products, memory-bound and cache-friendly: a second thread hardly speeds it up,
    and with OpenMP's default spin-waiting on a machine whose cores are busy with other work
    every chunk's fork/join can stall on a descheduled thread. One thread is also what a
    query should take of a robot's CPU."""
    import torch  # lazy: (as above)

    n = torch.get_num_threads()
    if n == 1:
        yield
        return
    torch.set_num_threads(1)
    try:
        yield
    finally:
        torch.set_num_threads(n)


_BLAS = None


def one_blas_thread():
    """numpy's BLAS (OpenBLAS) on one thread for the block, as :func:`one_thread` does for
    torch, and for the same reasons. OpenBLAS's idle threads also spin for a while after each
    call (they ignore ``OMP_WAIT_POLICY``): beside the text encoder's ONNX Runtime threads on 2
    cores, a query's encoding took 100 ms instead of 60 (AMD EPYC, 200k points).

    The BLAS thread count is process-wide: two threads searching at once (a server's workers)
    may leave it at one after both blocks, as the second restores what it saw. One BLAS thread
    is what such a process wants anyway; nothing else of ours relies on more."""
    global _BLAS
    if _BLAS is None:
        from threadpoolctl import ThreadpoolController  # lazy: the numpy search's alone

        _BLAS = ThreadpoolController()  # the BLAS libraries loaded now (numpy's)
    return _BLAS.limit(limits=1, user_api="blas")


#: The low part of a split query counts in steps of ``s / LO_STEPS`` (``s``: the high part's).
LO_STEPS = 254.0


def _split_int8(q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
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
    return Q, s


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
        q = self.project(emb)  # [n,k]
        m, n = len(self.codes), q.shape[0]
        out = np.empty((m, n), np.float32)
        dt = self.codes.dtype
        torch = _torch_int_mm() if dt == np.int8 else None
        if torch is not None:
            Q, s = _split_int8(q.T.astype(np.float64))
            W = np.zeros((Q.shape[1], n), np.float32)  # int32 sums [C, 2n] -> scores [C, n]
            W[0 : 2 * n : 2, :] = np.diag(s)
            W[1 : 2 * n : 2, :] = np.diag(s / LO_STEPS)
            tq, tw, tout = torch.from_numpy(Q), torch.from_numpy(W), torch.from_numpy(out)
            with one_thread():
                for a, b in self._chunks():
                    r = torch._int_mm(torch.from_numpy(self.codes[a:b]), tq)
                    torch.mm(r.float(), tw, out=tout[a:b])  # exact: |sums| < 2**24
        elif dt == np.int8:  # numpy: one chunk of codes in float32 at a time, the float query
            qf = np.ascontiguousarray(q.T, np.float32)
            with one_blas_thread():
                for a, b in self._chunks():
                    np.matmul(self.codes[a:b].astype(np.float32), qf, out=out[a:b])
        else:  # float codes (an in-memory store of full features): torch's float16 products
            import torch  # lazy: float stores are in-memory ones, beside a field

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
    return store_of_arrays(arrays, meta, chunk, path)


def store_of_arrays(arrays: dict, meta: dict, chunk: int | None = None, path=None) -> FeatureStore:
    """The :class:`FeatureStore` of a store's tensors ``arrays`` (by name, as
    :func:`write_store` lays them out) and metadata ``meta``: what :func:`open_store` reads
    from a file, or what ``write_store(None, ...)`` computed in memory (``path`` None)."""
    where = path if path is not None else "in-memory feature store"
    if meta.get("store_version") != str(STORE_VERSION):
        raise RunError(
            f"{where}: feature store version {meta.get('store_version')!r}, this clipfields "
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
        raise RunError(f"{where}: malformed feature store ({type(e).__name__}: {e})") from None
    return FeatureStore(heads, arrays.get("instance"), meta, path)
