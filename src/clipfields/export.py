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
import stat
from pathlib import Path

import numpy as np

from clipfields._version import __version__
from clipfields.errors import ClipFieldsError, DiskFullError, RunError
from clipfields.files import atomic_write_json, sha256_file, temp_dir_beside
from clipfields.runs import (
    MemoryFolder,
    RunFolder,
    check_run_state,
    load_field,
    read_json,
    read_run_config,
    run_store,
)
from clipfields.store import (
    NP_DTYPES,
    StoreConfig,
    StreamedSafetensors,
    open_store,
    read_scene,
    write_store,
)

MEMORY_VERSION = 1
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
        run_dir: a run folder (``clipfields train``; with updates, :mod:`clipfields.update`,
            its newest finished one is exported).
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
    if is_memory_folder(run_dir):
        raise ClipFieldsError(f"{run_dir}: is already an exported memory, not a run folder")
    run_dir = RunFolder(run_dir).current().path  # its newest finished update, if any
    cfg = read_run_config(run_dir)
    check_run_state(run_dir)  # (its checksum verifies the weights the memory is made from)
    if out.exists():
        if not (overwrite and out.is_dir() and MemoryFolder(out).manifest.is_file()):
            raise ClipFieldsError(
                f"{out}: already exists; choose a new folder"
                + (
                    " (overwrite=True replaces only an exported memory)"
                    if overwrite
                    else " or pass overwrite=True to replace an exported memory"
                )  # fmt: skip
            )
    run = RunFolder(run_dir)
    fstore, field = run_store(run_dir, store, progress=progress)
    xyz, _ = read_scene(run.scene)
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = aside = None
    try:
        tmp = temp_dir_beside(out)
        mem = MemoryFolder(tmp)
        write_half_weights(run.model, mem.model)
        _copy(run.scene, mem.scene)
        _copy(run.config, mem.config)
        if fstore.path is not None and fstore.path.is_file():
            _copy(fstore.path, mem.features)
        else:  # the run folder is read-only: its store was temporary
            write_store(mem.features, field, xyz, store, fstore.meta)
        files = {}
        for name in MemoryFolder.FILES:
            p = mem / name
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
        atomic_write_json(mem.manifest, manifest)
        if out.exists():  # the old memory set aside (renamed) until the new one is in place
            aside = temp_dir_beside(out)
            os.replace(out, aside)
        os.replace(tmp, out)
        tmp = None
        if aside is not None:
            shutil.rmtree(aside)
    except BaseException as e:  # a signal (SIGTERM raises, see clipfields.commands) or an error
        if tmp is not None:
            shutil.rmtree(tmp, ignore_errors=True)
        if aside is not None:
            if out.exists():
                shutil.rmtree(aside, ignore_errors=True)
            else:  # interrupted between the two renames: the old memory goes back
                os.replace(aside, out)
        if isinstance(e, DiskFullError):  # named by the memory, not by its temp folder
            raise DiskFullError(
                f"{out}: no space left on device for the exported memory (nothing was written, "
                "the run is unchanged); free some space and export again"
            ) from None
        raise
    total = sum(p.stat().st_size for p in out.iterdir())
    return {
        "path": str(out),
        "bytes": total,
        "files": {n: f["bytes"] for n, f in files.items()},
        "points": int(len(xyz)),
        "store": fstore.describe(),
    }


def is_memory_folder(path) -> bool:
    """Whether folder ``path`` is (or was) an exported memory, not a run folder: it has a
    ``memory.json`` of any kind (a FIFO, a link, a folder), or an exported memory's other
    files (``features.safetensors`` at its top, which a run keeps in ``cache/``; or float16
    weights with no training state beside them). Such a folder is opened only as a memory
    (:func:`read_manifest` refuses one without a readable ``memory.json``), never as a run
    whose feature cache would be written into it."""
    mem = MemoryFolder(path)
    if os.path.lexists(mem.manifest) or os.path.lexists(mem.features):
        return True
    if RunFolder(path).has_checkpoint():
        return False
    return _weights_dtype(mem.model) == "float16"


def _weights_dtype(model_path: Path) -> str | None:
    """The ``weights_dtype`` an exported weights file records in its header (None: none, or
    not a readable regular file: the run's checks report that)."""
    from safetensors import safe_open

    try:
        if not stat.S_ISREG(os.stat(model_path).st_mode):
            return None
        with safe_open(str(model_path), framework="np") as f:
            return (f.metadata() or {}).get("weights_dtype")
    except Exception:  # missing, truncated, corrupt: not the question asked here
        return None


def read_manifest(path: Path) -> dict:
    """``memory.json`` of an exported memory, version-checked (:class:`RunError` naming it)."""
    p = MemoryFolder(path).manifest
    m = read_json(
        p, missing="the folder holds an exported memory's files but not its manifest; export "
        "the run again"
    )  # fmt: skip
    if not isinstance(m, dict) or m.get("memory_version") != MEMORY_VERSION:
        got = m.get("memory_version") if isinstance(m, dict) else None
        raise RunError(
            f"{p}: exported memory version {got!r}, this clipfields reads {MEMORY_VERSION}; "
            "export the run again"
        )
    return m


def verify_file(p: Path, manifest: dict) -> Path:
    """Check file ``p`` of an exported memory against its ``memory.json`` (size, sha256)."""
    name, listing = p.name, MemoryFolder(p.parent).manifest
    listed = manifest.get("files")
    want = listed.get(name) if isinstance(listed, dict) else None
    if not isinstance(want, dict):
        raise RunError(f"{listing}: does not list {name}")
    try:
        st = os.stat(p)
        if not stat.S_ISREG(st.st_mode):  # never opened: a FIFO would block the reader
            raise RunError(f"{p}: not a regular file")
        same = st.st_size == want.get("bytes") and sha256_file(p) == want.get("sha256")
    except FileNotFoundError:
        raise RunError(f"{p}: missing") from None
    except OSError as e:
        raise RunError(f"{p}: unreadable ({e.strerror or e})") from None
    if not same:
        raise RunError(
            f"{p}: does not match {listing.name} (modified, truncated or only partly copied)"
        )
    return p


def open_exported(path):
    """Open an exported memory: ``(config, xyz, rgb, store)``, every file checked against
    ``memory.json`` (the weights too: the label embeddings the answers are scored against are
    read from them; loading the field checks them again and the field config against them,
    when a view needs it: answering from the store needs neither torch nor the field), and
    what the files hold checked for consistency (:func:`check_memory`)."""

    mem = MemoryFolder(path)
    manifest = read_manifest(mem.path)
    verify_file(mem.config, manifest)
    cfg = read_run_config(mem.path)
    cfg["exported"] = {k: manifest.get(k) for k in ("source_run", "step", "weights_dtype")}
    verify_file(mem.model, manifest)
    xyz, rgb = read_scene(verify_file(mem.scene, manifest))
    store = open_store(verify_file(mem.features, manifest))
    check_memory(mem.path, cfg, xyz, rgb, store)
    return cfg, xyz, rgb, store


def _bad(path: Path, problem: str):
    raise RunError(f"{path}: {problem} (a damaged or inconsistent memory; export the run again)")


def check_memory(root: Path, cfg: dict, xyz, rgb, store) -> None:
    """Refuse an exported memory whose files agree with ``memory.json`` (re-signed) but not
    with each other or with what a query needs: points that are not finite, a store whose
    heads, bases, scales or chunk size do not fit together or the run's encoders
    (:class:`RunError` naming the file). Cheap beside the checksums: the bases and scales
    are read whole, the codes only where they are floats (int8 codes have no bad value)."""
    mem = MemoryFolder(root)
    scene, feats = mem.scene, mem.features
    m = len(xyz)
    if not np.isfinite(xyz).all():
        _bad(scene, "the scene points have NaN or infinite coordinates")
    if rgb is not None and (rgb.shape != (m, 3) or rgb.dtype != np.uint8):
        _bad(scene, f"rgb is {rgb.dtype} {list(rgb.shape)}, not uint8 [{m}, 3]")
    if store.num_points != m:
        _bad(feats, f"holds {store.num_points} points, the scene {m}")
    enc = cfg.get("encoders") if isinstance(cfg.get("encoders"), dict) else {}
    want_dims = {"semantic": enc.get("text"), "visual": enc.get("clip")}
    for name, h in store.heads.items():
        what = f"head {name!r}"
        if name not in want_dims:
            _bad(feats, f"has an unknown {what}")
        codes = h.codes
        if codes.ndim != 2 or codes.dtype not in (np.int8, np.float16, np.float32):
            _bad(feats, f"{what}: codes are {codes.dtype} {list(codes.shape)}, not a 2-D "
                 "int8/float16/float32 array")  # fmt: skip
        k = codes.shape[1]
        if h.basis is not None:
            b = h.basis
            if b.ndim != 2 or b.shape[0] != k or b.shape[1] < k:
                _bad(feats, f"{what}: a {list(b.shape)} basis for codes of {k} dims")
            if not np.isfinite(b).all():
                _bad(feats, f"{what}: the basis has NaN or infinite values")
        if codes.dtype == np.int8:
            sc = h.scale
            if sc is None or sc.shape != (m,):
                got = None if sc is None else list(sc.shape)
                _bad(feats, f"{what}: int8 codes need a [{m}] scale, got {got}")
            if not (np.isfinite(sc).all() and (sc >= 0).all()):
                _bad(feats, f"{what}: the scales have negative, NaN or infinite values")
        else:
            for a in range(0, m, 65536):
                if not np.isfinite(codes[a : a + 65536]).all():
                    _bad(feats, f"{what}: the codes have NaN or infinite values")
        if not isinstance(h.chunk, int) or h.chunk < 1:
            _bad(feats, f"{what}: chunk {h.chunk} is not a positive number of rows")
        info = want_dims[name]
        dim = info.get("dim") if isinstance(info, dict) else None
        if isinstance(dim, int) and h.dim != dim:
            _bad(feats, f"{what}: features of {h.dim} dims, the run's encoder gives {dim}")
    inst = store.instance
    if inst is not None and (inst.shape != (m,) or inst.dtype != np.int32):
        _bad(feats, f"instance is {inst.dtype} {list(inst.shape)}, not int32 [{m}]")


def load_exported_field(path, backend: str = "auto"):
    """The field of an exported memory (float16 weights, checked, loaded as float32)."""
    mem = MemoryFolder(path)
    verify_file(mem.model, read_manifest(mem.path))
    return load_field(mem.path, backend=backend)[0]
