"""The dataset type and its folder: :class:`PointDataset`, :func:`save_dataset`,
:func:`load_dataset` and the checks both run (:func:`check_points`, :func:`check_contents`).

The folder layout is in the :mod:`clipfields.dataset` docstring. Every file is written
atomically and each shard's sha256 is in ``meta.json``; loading verifies them.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from safetensors.numpy import load_file

from clipfields.errors import DatasetError
from clipfields.files import atomic_save_safetensors, atomic_write_json, sha256_file
from clipfields.runs import DatasetFolder

DATASET_VERSION = 1

POINT_FIELDS: dict[str, tuple[type, tuple[int, ...]]] = {
    "xyz": (np.float32, (3,)),
    "label": (np.int32, ()),
    "confidence": (np.float32, ()),
    "instance": (np.int32, ()),
    "frame": (np.int32, ()),
    "distance": (np.float32, ()),
    "view": (np.int32, ()),
    "rgb": (np.uint8, (3,)),
}


@dataclass
class PointDataset:
    """A labelled point dataset held in memory (all arrays numpy, N points).

    Attributes:
        points: dict of the :data:`POINT_FIELDS` arrays, each with N rows.
        vocabulary: label names; ``points["label"]`` indexes it.
        text_embeddings: ``[L,Dt] float32``, L2-normalised text embedding of each label.
        view_embeddings: ``[V,Dc] float32`` L2-normalised CLIP embeddings of views/regions, or
            None when the visual objective is off.
        view_frame: ``[V] int32`` frame index of each view row, or None.
        bounds: ``[2,3] float64`` (min, max) of the scene, metres, world frame.
        scene_xyz, scene_rgb: the voxel-downsampled capture cloud ``[M,3]`` (f32 m / u8), or None.
        meta: free-form metadata saved to ``meta.json`` (encoders, source, counts, notes).
    """

    points: dict[str, np.ndarray]
    vocabulary: list[str]
    text_embeddings: np.ndarray
    bounds: np.ndarray
    view_embeddings: np.ndarray | None = None
    view_frame: np.ndarray | None = None
    scene_xyz: np.ndarray | None = None
    scene_rgb: np.ndarray | None = None
    meta: dict = field(default_factory=dict)

    def __len__(self) -> int:
        return int(self.points["xyz"].shape[0])

    @property
    def has_visual(self) -> bool:
        return self.view_embeddings is not None


def check_points(points: dict[str, np.ndarray]) -> int:
    """Validate point arrays against :data:`POINT_FIELDS`; returns N."""
    n = None
    for name, (dtype, tail) in POINT_FIELDS.items():
        if name not in points:
            raise DatasetError(f"point field {name!r} is missing")
        a = points[name]
        if a.dtype != dtype or a.shape[1:] != tail:
            raise DatasetError(f"point field {name!r} must be {np.dtype(dtype)} [N{list(tail)}]")
        if n is None:
            n = a.shape[0]
        elif a.shape[0] != n:
            raise DatasetError(f"point field {name!r} has {a.shape[0]} rows, expected {n}")
    return int(n or 0)


def save_dataset(ds: PointDataset, out_dir: str | Path, shard_size: int = 1 << 20) -> None:
    """Write a whole in-memory dataset to ``out_dir`` (meta.json written last)."""
    out = DatasetFolder(out_dir)
    n = check_points(ds.points)
    shards = []
    for k, s in enumerate(range(0, max(n, 1), shard_size)):
        part = {name: a[s : s + shard_size] for name, a in ds.points.items()}
        fname = out.shard_name(k)
        digest = atomic_save_safetensors(out / fname, part)
        shards.append({"file": fname, "points": int(part["xyz"].shape[0]), "sha256": digest})
    emb = {"text_embeddings": ds.text_embeddings.astype(np.float32)}
    if ds.view_embeddings is not None:
        emb["view_embeddings"] = ds.view_embeddings.astype(np.float32)
        emb["view_frame"] = (
            ds.view_frame
            if ds.view_frame is not None
            else np.full(len(ds.view_embeddings), -1, np.int32)
        ).astype(np.int32)
    files = {out.EMBEDDINGS: atomic_save_safetensors(out.embeddings, emb)}
    if ds.scene_xyz is not None:
        files[out.SCENE] = atomic_save_safetensors(
            out.scene,
            {"xyz": ds.scene_xyz.astype(np.float32), "rgb": ds.scene_rgb.astype(np.uint8)},
        )
    meta = dict(ds.meta)
    meta.update(
        version=DATASET_VERSION,
        complete=True,
        vocabulary=list(ds.vocabulary),
        bounds=np.asarray(ds.bounds, dtype=np.float64).tolist(),
        num_points=n,
        shards=shards,
        files=files,
        visual=ds.view_embeddings is not None,
    )
    atomic_write_json(out.meta, meta)


class MappedPoints:
    """The labelled points of a dataset folder, memory-mapped: rows are read when taken
    (:meth:`take`), so drawing some of millions reads neither the rest nor a copy of them all.

    Each shard's safetensors header is read and checked (its arrays the :data:`POINT_FIELDS`,
    inside the file, their row counts ``meta.json``'s); its sha256 is not (a second reading
    of every byte): :meth:`take` checks the values of the rows it returns instead.

    Args:
        root: the dataset folder; shards: ``meta.json``'s ``"shards"`` list.

    Raises:
        DatasetError: a missing, truncated or malformed shard, naming it.
    """

    def __init__(self, root: Path, shards: list):
        self.arrays: list[dict[str, np.ndarray]] = []
        starts = [0]
        for s in shards:
            p = Path(root) / str(s["file"])
            self.arrays.append(_map_safetensors(p, int(s["points"])))
            starts.append(starts[-1] + int(s["points"]))
        self.starts = np.asarray(starts, np.int64)

    def __len__(self) -> int:
        return int(self.starts[-1])

    def take(self, rows: np.ndarray, names=None) -> dict[str, np.ndarray]:
        """``{name: [R, ...]}`` of the points at ``rows`` (``[R]`` sorted indices) for
        ``names`` (default: every :data:`POINT_FIELDS` one)."""
        rows = np.asarray(rows, np.int64)
        names = list(POINT_FIELDS) if names is None else list(names)
        shard = np.searchsorted(self.starts, rows, side="right") - 1
        cut = np.searchsorted(shard, np.arange(len(self.arrays) + 1))
        out = {}
        for n in names:
            dtype, tail = POINT_FIELDS[n]
            parts = [self.arrays[k][n][rows[cut[k] : cut[k + 1]] - self.starts[k]]
                     for k in range(len(self.arrays)) if cut[k + 1] > cut[k]]  # fmt: skip
            out[n] = np.concatenate(parts) if parts else np.zeros((0, *tail), dtype)
        return out


def _map_safetensors(path: Path, rows: int) -> dict[str, np.ndarray]:
    """The :data:`POINT_FIELDS` arrays of a points shard, read-only ``np.memmap`` views of its
    file (the safetensors layout: an 8-byte little-endian header length, the JSON header of
    each array's dtype, shape and byte range, then the data)."""
    dtypes = {"F32": np.float32, "I32": np.int32, "U8": np.uint8}
    try:
        with open(path, "rb") as fh:
            n = int.from_bytes(fh.read(8), "little")
            header = json.loads(fh.read(n)) if 0 < n < (1 << 24) else None
        size = path.stat().st_size
    except FileNotFoundError:
        raise DatasetError(f"{path}: missing") from None
    except (OSError, ValueError) as e:
        raise DatasetError(f"{path}: unreadable ({e})") from None
    out = {}
    for name, (dtype, tail) in POINT_FIELDS.items():
        h = (header or {}).get(name) or {}
        lo, hi = (h.get("data_offsets") or [0, -1])[:2]
        shape = (rows, *tail)
        if (dtypes.get(h.get("dtype")) is not dtype or list(h.get("shape") or []) != list(shape)
                or hi - lo != rows * np.dtype(dtype).itemsize * int(np.prod(tail))
                or 8 + n + hi > size):  # fmt: skip
            raise DatasetError(f"{path}: unreadable (point field {name!r} missing, malformed "
                               "or past the end of the file)")  # fmt: skip
        out[name] = (np.memmap(path, dtype=dtype, mode="r", offset=8 + n + lo, shape=shape)
                     if rows else np.zeros(shape, dtype))  # fmt: skip
    return out


def load_dataset(path: str | Path, verify: bool = True, *, points: bool = True) -> PointDataset:
    """Load a dataset folder, verifying version, completeness and file checksums.

    ``points=False``: the labelled points are left on disk (``points`` holds none of them;
    ``meta["num_points"]`` counts them; :class:`MappedPoints` of ``meta["shards"]`` reads
    them): the vocabulary, embeddings and scene cloud of a big dataset without its points."""
    root = Path(path)
    folder = DatasetFolder(root)
    mpath = folder.meta
    if not mpath.is_file():
        if folder.progress.is_file():
            raise DatasetError(
                f"{root}: dataset build did not finish; rerun the same `clipfields label` "
                "command to resume it"
            )
        raise DatasetError(f"{root}: not a clipfields dataset (no {folder.META})")
    try:
        meta = json.loads(mpath.read_text())
    except ValueError as e:  # JSONDecodeError, UnicodeDecodeError
        raise DatasetError(f"{mpath}: corrupt JSON ({e})") from None
    if not isinstance(meta, dict):
        raise DatasetError(f"{mpath}: corrupt (top level is not a JSON object)")
    if meta.get("version") != DATASET_VERSION:
        raise DatasetError(
            f"{mpath}: dataset version {meta.get('version')!r}, this clipfields reads "
            f"{DATASET_VERSION}; rebuild it with `clipfields label`"
        )
    if not meta.get("complete"):
        raise DatasetError(f"{root}: dataset build did not finish; rerun it to resume")

    def _load(rel: str, digest: str | None):
        p = root / rel
        if not p.is_file():
            raise DatasetError(f"{p}: missing")
        if verify and digest and sha256_file(p) != digest:
            raise DatasetError(f"{p}: checksum mismatch (truncated or modified)")
        try:
            return load_file(str(p))
        except Exception as e:  # safetensors raises several types for corrupt files
            raise DatasetError(f"{p}: unreadable ({e})") from None

    try:
        shard_files = [(str(s["file"]), s.get("sha256")) for s in meta["shards"]]
        vocabulary = list(meta["vocabulary"])
        bounds = np.asarray(meta["bounds"], dtype=np.float64)
        files = dict(meta.get("files") or {})
    except (KeyError, TypeError, ValueError, AttributeError) as e:
        raise DatasetError(f"{mpath}: malformed ({type(e).__name__}: {e})") from None
    if not all(isinstance(v, str) for v in vocabulary):
        raise DatasetError(f"{mpath}: vocabulary must be a list of label names")
    parts = [_load(f, d) for f, d in shard_files] if points else []
    try:
        points = {
            name: np.concatenate([p[name] for p in parts]) if parts else np.zeros((0, *tail), dtype)
            for name, (dtype, tail) in POINT_FIELDS.items()
        }
    except (KeyError, ValueError) as e:
        raise DatasetError(f"{folder.points_dir}: shards disagree or lack a field ({e})") from None
    check_points(points)
    emb = _load(folder.EMBEDDINGS, files.get(folder.EMBEDDINGS))
    scene = _load(folder.SCENE, files.get(folder.SCENE)) if folder.SCENE in files else None
    if "text_embeddings" not in emb or (scene is not None and "xyz" not in scene):
        raise DatasetError(f"{root}: embeddings or scene file lacks its arrays")
    ds = PointDataset(
        points=points,
        vocabulary=vocabulary,
        text_embeddings=emb["text_embeddings"],
        view_embeddings=emb.get("view_embeddings"),
        view_frame=emb.get("view_frame"),
        bounds=bounds,
        scene_xyz=None if scene is None else scene["xyz"],
        scene_rgb=None if scene is None else scene.get("rgb"),
        meta=meta,
    )
    check_contents(ds, root)
    return ds


def check_contents(ds: PointDataset, where) -> None:
    """Refuse a dataset whose values cannot be trained on (NaN/inf, ids out of range, an empty
    vocabulary); raises :class:`DatasetError` naming the folder and the field."""

    def bad(msg):
        raise DatasetError(f"{where}: {msg}")

    L = len(ds.vocabulary)
    if L == 0:
        bad("the vocabulary is empty (no label names)")
    te = np.asarray(ds.text_embeddings)
    if te.ndim != 2 or te.shape[0] != L:
        bad(f"text_embeddings has shape {list(te.shape)}, expected [{L}, D] (one per label)")
    if not np.isfinite(te).all():
        bad("text_embeddings has NaN or infinite values")
    b = np.asarray(ds.bounds)
    if b.shape != (2, 3) or not np.isfinite(b).all() or (b[0] > b[1]).any():
        bad("bounds must be finite [[min x,y,z], [max x,y,z]] with min <= max")
    p = ds.points
    for name in ("xyz", "confidence", "distance"):
        if not np.isfinite(p[name]).all():
            bad(f"point field {name!r} has NaN or infinite values")
    lab = p["label"]
    if len(lab) and (lab.min() < 0 or lab.max() >= L):
        bad(f"point labels must be in [0, {L}) (the vocabulary), found {lab.min()}..{lab.max()}")
    V = 0 if ds.view_embeddings is None else len(ds.view_embeddings)
    if ds.view_embeddings is not None and not np.isfinite(ds.view_embeddings).all():
        bad("view_embeddings has NaN or infinite values")
    view = p["view"]
    if len(view) and (view.min() < -1 or view.max() >= V):
        bad(f"point views must be -1 or in [0, {V}), found {view.min()}..{view.max()}")
    if len(p["instance"]) and p["instance"].min() < -1:
        bad("point instance ids must be >= -1")
