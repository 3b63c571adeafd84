"""Writing a feature store: the projection fit (:func:`fit_basis`), the streamed write of a
field's outputs at the scene points (:func:`write_store`), the store's error against a
reference (:func:`quality`), a scene cloud read (:func:`read_scene`) and a store cached in a
file keyed by the caller (:func:`cached_store`; a run folder's is
:func:`clipfields.runs.run_store`'s). Paths come from the caller: no file names here.
"""

from __future__ import annotations

import json
import warnings
from collections.abc import Callable, Iterable
from dataclasses import asdict
from pathlib import Path

import numpy as np

from clipfields.errors import DiskFullError, RunError, StoreNotCachedWarning
from clipfields.files import atomic_write_bytes, sha256_file
from clipfields.store._format import (
    CACHE_VERSION,
    DTYPES,
    FIELD_CHUNK,
    HEADS,
    STORE_VERSION,
    StoreConfig,
    StreamedSafetensors,
    mmap_safetensors,
)
from clipfields.store._search import FeatureStore, open_store, store_of_arrays


def _normalize(x) -> np.ndarray:
    """``[n,D]`` torch rows -> unit rows, float32 numpy."""
    import torch  # lazy: writing a store runs the field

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
    ``path`` (atomically), in chunks; returns it opened (memory-mapped). ``path`` None: the
    same store held in RAM (nothing written).

    Args:
        field: a :class:`~clipfields.field.model.ClipField` (eval mode).
        config: :class:`StoreConfig` (default: int8, projection keeping 99.5%).
        metadata: extra string metadata (e.g. the sha256 of the weights and the scene).
    """
    import torch  # lazy: a query on a written store needs no torch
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
    w = StreamedSafetensors(path, specs, meta) if path is not None else _InMemory(specs)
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
    if path is None:
        return store_of_arrays(w.arrays, meta, config.chunk)
    return open_store(path, config.chunk)


class _InMemory:
    """:class:`StreamedSafetensors`'s interface over arrays in RAM (``write_store(None, ...)``)."""

    def __init__(self, specs: list[tuple[str, object, tuple]]):
        self.arrays = {n: np.zeros(shape, dtype) for n, dtype, shape in specs}

    def array(self, name: str) -> np.ndarray:
        return self.arrays[name]

    def commit(self) -> None:
        pass

    def abort(self) -> None:
        self.arrays = {}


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


def cached_store(
    path: Path,
    xyz: np.ndarray,
    key: dict[str, str],
    load_field: Callable[[], object],
    config: StoreConfig | None = None,
    stale: Iterable[Path] = (),
    progress: bool = True,
    digest: Path | None = None,
) -> tuple[FeatureStore, object | None]:
    """The store of the scene points ``xyz [M,3]`` (metres) cached at ``path``: the file when
    its metadata holds ``key`` (e.g. the weights' and scene's sha256), this
    :data:`CACHE_VERSION` and ``M`` points; else written there now from the field
    ``load_field()`` returns (the files in ``stale`` other than ``path`` removed after).

    Returns:
        ``(store, field)``: the store (memory-mapped) and the field when it had to be loaded,
        else None. Where ``path`` cannot be written (a read-only folder), the store goes to a
        temporary file, unlinked once mapped.

    ``digest``: a file holding the cache's sha256, written after it and checked before the
    cache is used (a cache whose bytes changed is computed again); None: not checked.
    """
    config = config or StoreConfig()
    path = Path(path)
    if path.is_file() and digest is not None:
        try:
            ok = Path(digest).read_text().strip() == sha256_file(path)
        except (OSError, UnicodeDecodeError):
            ok = False
        if not ok:  # changed, or written before digests were: computed again
            path.unlink(missing_ok=True)
    if path.is_file():
        try:
            store = open_store(path, config.chunk)
            meta = store.meta
            if (
                all(meta.get(k) == v for k, v in key.items())
                and meta.get("cache_version") == str(CACHE_VERSION)
                and store.num_points == len(xyz)
            ):
                return store, None
        except RunError:
            pass  # unreadable cache: recompute
    field = load_field()
    meta = {"cache_version": str(CACHE_VERSION), **key}
    try:
        try:
            path.parent.mkdir(parents=True, exist_ok=True)
            store = write_store(path, field, xyz, config, meta, progress=progress)
        except OSError:  # a read-only folder: a temporary store, mapped, then unlinked
            import os
            import tempfile

            fd, tmp = tempfile.mkstemp(prefix="clipfields-store-", suffix=".safetensors")
            os.close(fd)
            try:
                store = write_store(tmp, field, xyz, config, meta, progress=progress)
            finally:
                Path(tmp).unlink(missing_ok=True)
            return store, field
    except DiskFullError as e:  # no room for the cache: the store in RAM, for this process
        warnings.warn(StoreNotCachedWarning(
            f"{e}; the feature store is kept in memory instead (not cached: free some space to "
            "cache it)", str(e)), stacklevel=2)  # fmt: skip
        return write_store(None, field, xyz, config, meta, progress=progress), field
    if digest is not None:
        atomic_write_bytes(Path(digest), (sha256_file(path) + "\n").encode())
    for old in stale:
        if old not in (path, digest):
            old.unlink(missing_ok=True)
    return store, field
