"""Exported memories: what a robot needs to answer queries, and nothing else.

``clipfields export RUN -o MEMORY`` (:func:`export_memory`) writes a folder::

    memory.json           memory_version, clipfields version, the source run and its step, the
                          store's description, and the size and sha256 of every file below
    config.json           the run's config (vocabulary, encoders, field shape, step)
    model.safetensors     the field's weights in float16 (hash table and heads; the scene
                          bounds, logit scales and label embeddings stay float32)
    scene.safetensors     the scene cloud (xyz [M,3] f32, rgb [M,3] u8), as in the run
    features.safetensors  the run's feature store (:mod:`clipfields.store`), as its queries use it

No optimizer state, no training state, no dataset: the run keeps those, untouched, for resuming.
The store is the run's own (computed from its float32 weights, so queries on the memory give
exactly the run's answers); the float16 weights only serve views far from the scene cloud
(:meth:`~clipfields.memory.Memory.segment`). ``clipfields.load(MEMORY)`` opens it read-only,
checking every file against ``memory.json``; the field is loaded (float16 -> float32) on first
use only.
"""

from __future__ import annotations

import json
import os
import shutil
from pathlib import Path

import numpy as np

from clipfields._version import __version__
from clipfields.errors import ClipFieldsError, RunError
from clipfields.files import atomic_write_json, sha256_file, temp_dir_beside
from clipfields.runfiles import CONFIG_FILE, MODEL_FILE, SCENE_FILE, read_run_config
from clipfields.store import (
    NP_DTYPES,
    StoreConfig,
    StreamedSafetensors,
    open_store,
    read_scene,
    run_store,
    write_store,
)

MEMORY_VERSION = 1
MEMORY_FILE = "memory.json"
FEATURES_FILE = "features.safetensors"
#: Float tensors kept in float32: positions (bounds, metres), temperatures, label embeddings.
KEEP_FLOAT32 = ("bounds_min", "bounds_max", "label_embeddings", "log_logit_scales.")


def _half_specs(model_path: Path):
    """``(specs, metadata)`` of the float16 copy of a weights file (shapes from its header)."""
    from safetensors import safe_open

    specs = []
    with safe_open(str(model_path), framework="pt") as f:
        meta = dict(f.metadata() or {})
        for name in f.keys():
            sl = f.get_slice(name)
            dt = sl.get_dtype()
            shape = tuple(sl.get_shape())
            if dt == "F32" and not name.startswith(KEEP_FLOAT32):
                specs.append((name, np.float16, shape))
            elif dt in NP_DTYPES:
                specs.append((name, NP_DTYPES[dt], shape))
            else:
                raise RunError(f"{model_path}: tensor {name!r} has unsupported dtype {dt}")
    # wide dtypes first (alignment), then float16
    specs.sort(key=lambda s: -np.dtype(s[1]).itemsize)
    return specs, meta


def write_half_weights(src: Path, dst: Path) -> None:
    """Copy a run's ``model.safetensors`` to ``dst`` with its weights in float16, one tensor at
    a time (peak memory: the largest tensor). Raises :class:`RunError` when a weight does not
    fit float16's range (|x| > 65504)."""
    from safetensors import safe_open

    specs, meta = _half_specs(src)
    meta["weights_dtype"] = "float16"
    w = StreamedSafetensors(dst, specs, meta)
    try:
        with safe_open(str(src), framework="np") as f:
            for name, dtype, _ in specs:
                t = f.get_tensor(name)
                out = w.array(name)
                out[...] = t.astype(dtype)
                if dtype == np.float16 and not np.isfinite(out).all():
                    raise RunError(
                        f"{src}: tensor {name!r} has values beyond float16's range (|x| > "
                        "65504); it cannot be exported in float16"
                    )
                del t
        w.commit()
    except BaseException:
        w.abort()
        raise


def _copy(src: Path, dst: Path) -> None:
    shutil.copyfile(src, dst)


def export_memory(
    run_dir,
    out,
    store: StoreConfig | None = None,
    overwrite: bool = False,
    progress: bool = True,
) -> dict:
    """Write the exported memory of a run folder to ``out`` (see the module docstring).

    Args:
        run_dir: a run folder (``clipfields train``).
        out: the memory folder to create; it must not exist, unless ``overwrite`` and it holds
            an exported memory (it is then replaced).
        store: the feature store settings (default: the run's default, whose cache ``load``
            has usually written already; another setting computes and caches that store).
        progress: tqdm bar when the store has to be computed.

    Returns:
        ``{"path", "bytes", "files": {name: bytes}, "points", "store"}``.

    Raises:
        RunError: not a run, corrupt weights, no scene; ClipFieldsError: ``out`` exists.
    """

    run_dir, out = Path(run_dir), Path(out)
    if not run_dir.is_dir():
        raise RunError(f"{run_dir}: no such run folder")
    if (run_dir / MEMORY_FILE).is_file():
        raise ClipFieldsError(f"{run_dir}: is already an exported memory, not a run folder")
    cfg = read_run_config(run_dir)
    if out.exists():
        if not (overwrite and out.is_dir() and (out / MEMORY_FILE).is_file()):
            raise ClipFieldsError(
                f"{out}: already exists; choose a new folder"
                + (
                    " (overwrite=True replaces only an exported memory)"
                    if overwrite
                    else " or pass overwrite=True to replace an exported memory"
                )  # fmt: skip
            )
    fstore, field = run_store(run_dir, store, progress=progress)
    xyz, _ = read_scene(run_dir / SCENE_FILE)
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = None
    try:
        tmp = temp_dir_beside(out)
        write_half_weights(run_dir / MODEL_FILE, tmp / MODEL_FILE)
        _copy(run_dir / SCENE_FILE, tmp / SCENE_FILE)
        _copy(run_dir / CONFIG_FILE, tmp / CONFIG_FILE)
        if fstore.path is not None and fstore.path.is_file():
            _copy(fstore.path, tmp / FEATURES_FILE)
        else:  # the run folder is read-only: its store was temporary
            write_store(tmp / FEATURES_FILE, field, xyz, store, fstore.meta)
        files = {}
        for name in (CONFIG_FILE, MODEL_FILE, SCENE_FILE, FEATURES_FILE):
            p = tmp / name
            files[name] = {"bytes": p.stat().st_size, "sha256": sha256_file(p)}
        manifest = {
            "memory_version": MEMORY_VERSION,
            "clipfields_version": __version__,
            "source_run": str(run_dir.resolve()),
            "step": cfg.get("step"),
            "weights_dtype": "float16",
            "points": int(len(xyz)),
            "store": fstore.describe() | {"heads_info": json.loads(fstore.meta.get("heads", "{}"))},
            "files": files,
        }
        atomic_write_json(tmp / MEMORY_FILE, manifest)
        if out.exists():
            shutil.rmtree(out)
        os.replace(tmp, out)
    except BaseException:
        if tmp is not None:
            shutil.rmtree(tmp, ignore_errors=True)
        raise
    total = sum(p.stat().st_size for p in out.iterdir())
    return {
        "path": str(out),
        "bytes": total,
        "files": {n: f["bytes"] for n, f in files.items()},
        "points": int(len(xyz)),
        "store": fstore.describe(),
    }


def read_manifest(path: Path) -> dict:
    """``memory.json`` of an exported memory, version-checked (:class:`RunError` naming it)."""
    p = Path(path) / MEMORY_FILE
    try:
        m = json.loads(p.read_text())
    except (OSError, ValueError) as e:
        raise RunError(f"{p}: unreadable ({e})") from None
    if not isinstance(m, dict) or m.get("memory_version") != MEMORY_VERSION:
        got = m.get("memory_version") if isinstance(m, dict) else None
        raise RunError(
            f"{p}: exported memory version {got!r}, this clipfields reads {MEMORY_VERSION}; "
            "export the run again"
        )
    return m


def verify_file(root: Path, manifest: dict, name: str) -> Path:
    """Check one file of an exported memory against ``memory.json`` (size, sha256)."""
    p = root / name
    want = (manifest.get("files") or {}).get(name)
    if not isinstance(want, dict):
        raise RunError(f"{root / MEMORY_FILE}: does not list {name}")
    if not p.is_file():
        raise RunError(f"{p}: missing")
    if p.stat().st_size != want.get("bytes") or sha256_file(p) != want.get("sha256"):
        raise RunError(
            f"{p}: does not match {MEMORY_FILE} (modified, truncated or only partly copied)"
        )
    return p


def open_exported(path):
    """Open an exported memory: ``(config, xyz, rgb, store)``, every file but the weights
    checked against ``memory.json`` (the weights, and the field config against them, are
    checked when the field is loaded: answering from the store needs neither, nor torch)."""

    root = Path(path)
    manifest = read_manifest(root)
    verify_file(root, manifest, CONFIG_FILE)
    cfg = read_run_config(root)
    cfg["exported"] = {k: manifest.get(k) for k in ("source_run", "step", "weights_dtype")}
    xyz, rgb = read_scene(verify_file(root, manifest, SCENE_FILE))
    store = open_store(verify_file(root, manifest, FEATURES_FILE))
    if store.num_points != len(xyz):
        raise RunError(
            f"{root / FEATURES_FILE}: holds {store.num_points} points, the scene {len(xyz)}"
        )
    return cfg, xyz, rgb, store


def load_exported_field(path, backend: str = "auto"):
    """The field of an exported memory (float16 weights, checked, loaded as float32)."""
    from clipfields.train import load_field  # lazy: torch and the field, when a query needs it

    root = Path(path)
    verify_file(root, read_manifest(root), MODEL_FILE)
    return load_field(root, backend=backend)[0]
