"""The labelled point dataset: what the field learns from.

On disk (a folder)::

    meta.json                 version, encoders and dims, vocabulary, bounds, counts, shards
                              (file, points, sha256), source capture, label frames, notes
    embeddings.safetensors    text_embeddings [L,Dt] f32 (one row per vocabulary label),
                              view_embeddings [V,Dc] f32 (one row per view or region; absent
                              when CLIP is off), view_frame [V] i32
    points/shard-NNNNN.safetensors
                              xyz [N,3] f32 (metres, world), label [N] i32 (vocabulary index),
                              confidence [N] f32 in [0,1], instance [N] i32 (-1 none),
                              frame [N] i32, distance [N] f32 (metres, camera to point),
                              view [N] i32 (row of view_embeddings, -1 none), rgb [N,3] u8
    scene.safetensors         xyz [M,3] f32, rgb [M,3] u8: voxel-downsampled cloud of the whole
                              capture (every frame, labelled or not), for queries

Every file is written atomically (temp file + rename) and each shard's size and sha256 are in
``meta.json``; :func:`load_dataset` verifies them, so a half-written shard is never taken for a
complete one.
"""

from __future__ import annotations

import hashlib
import json
import os
import tempfile
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from safetensors.numpy import load_file, save_file

from clipfields.errors import DatasetError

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


def atomic_write_bytes(path: Path, data: bytes) -> None:
    """Write ``data`` to ``path`` via a temp file in the same folder and a rename."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def atomic_save_safetensors(path: Path, tensors: dict[str, np.ndarray], metadata=None) -> str:
    """Save numpy arrays as safetensors atomically; returns the file's sha256 hex digest."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    os.close(fd)
    try:
        save_file({k: np.ascontiguousarray(v) for k, v in tensors.items()}, tmp, metadata=metadata)
        digest = sha256_file(Path(tmp))
        with open(tmp, "rb") as f:
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    return digest


def atomic_write_json(path: Path, obj) -> None:
    atomic_write_bytes(Path(path), (json.dumps(obj, indent=2) + "\n").encode())


def sha256_file(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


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
    out = Path(out_dir)
    n = check_points(ds.points)
    shards = []
    for k, s in enumerate(range(0, max(n, 1), shard_size)):
        part = {name: a[s : s + shard_size] for name, a in ds.points.items()}
        fname = f"points/shard-{k:05d}.safetensors"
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
    files = {"embeddings.safetensors": atomic_save_safetensors(out / "embeddings.safetensors", emb)}
    if ds.scene_xyz is not None:
        files["scene.safetensors"] = atomic_save_safetensors(
            out / "scene.safetensors",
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
    atomic_write_json(out / "meta.json", meta)


def load_dataset(path: str | Path, verify: bool = True) -> PointDataset:
    """Load a dataset folder, verifying version, completeness and file checksums."""
    root = Path(path)
    mpath = root / "meta.json"
    if not mpath.is_file():
        raise DatasetError(f"{root}: not a clipfields dataset (no meta.json)")
    try:
        meta = json.loads(mpath.read_text())
    except json.JSONDecodeError as e:
        raise DatasetError(f"{mpath}: corrupt JSON ({e})") from None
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

    parts = [_load(s["file"], s.get("sha256")) for s in meta["shards"]]
    points = {
        name: np.concatenate([p[name] for p in parts]) if parts else np.zeros((0, *tail), dtype)
        for name, (dtype, tail) in POINT_FIELDS.items()
    }
    check_points(points)
    files = meta.get("files", {})
    emb = _load("embeddings.safetensors", files.get("embeddings.safetensors"))
    scene = (
        _load("scene.safetensors", files.get("scene.safetensors"))
        if "scene.safetensors" in files
        else None
    )
    return PointDataset(
        points=points,
        vocabulary=list(meta["vocabulary"]),
        text_embeddings=emb["text_embeddings"],
        view_embeddings=emb.get("view_embeddings"),
        view_frame=emb.get("view_frame"),
        bounds=np.asarray(meta["bounds"], dtype=np.float64),
        scene_xyz=None if scene is None else scene["xyz"],
        scene_rgb=None if scene is None else scene["rgb"],
        meta=meta,
    )
