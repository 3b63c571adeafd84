"""Loading a memory: a run folder or an exported memory, opened as a :class:`Memory`.

:func:`load` reads a run folder (``config.json``, the scene cloud, its feature store, computed
once into the run's cache) or an exported memory (:func:`clipfields.export.export_memory`: its
own store), and builds the :class:`~clipfields.memory.Memory` with lazy loaders for the field
and the encoders; :func:`label_embeddings` reads the run's label embeddings without loading
the weights; ``_background`` and ``_clip_reason`` read what the run's config (or its dataset's
``meta.json``) says about the everything-else class and the missing visual head; ``_update``
is :meth:`Memory.update` of a memory of a run folder (:func:`clipfields.update.update_run`,
then the updated run loaded again).
"""

from __future__ import annotations

import functools
from pathlib import Path

import numpy as np

from clipfields.errors import RunError
from clipfields.export import is_memory_folder, load_exported_field, open_exported
from clipfields.memory._core import Memory, encoder_loaders
from clipfields.runs import (
    DatasetFolder,
    RunFolder,
    check_field_files,
    check_run_state,
    load_field,
    read_observations,
    read_run_config,
    run_store,
)
from clipfields.store import StoreConfig, read_scene


def label_embeddings(model_path: Path, vocabulary=None, dim: int | None = None) -> np.ndarray:
    """``[L,Dt] float32`` label embeddings from a weights file, without loading the weights;
    checked to be finite and, where given, one row per ``vocabulary`` label of ``dim`` values
    (:class:`RunError` naming the file)."""
    from safetensors import safe_open

    try:
        with safe_open(str(model_path), framework="np") as f:
            le = f.get_tensor("label_embeddings").astype(np.float32)
    except Exception as e:  # missing tensor, truncated or corrupt file
        raise RunError(f"{model_path}: no readable label_embeddings ({e})") from None
    rows = None if vocabulary is None else len(vocabulary)
    if le.ndim != 2 or (rows is not None and len(le) != rows) or (dim and le.shape[1] != dim):
        want = f"[{rows if rows is not None else 'L'}, {dim or 'D'}]"
        raise RunError(
            f"{model_path}: label_embeddings is {list(le.shape)}, the run's vocabulary and "
            f"features need {want}"
        )
    if not np.isfinite(le).all():
        raise RunError(f"{model_path}: label_embeddings has NaN or infinite values")
    return le


def load(
    run_dir,
    text_encoder=None,
    clip_encoder=None,
    backend: str = "auto",
    progress: bool = True,
    options: dict | None = None,
    store: StoreConfig | None = None,
) -> Memory:
    """Load a run folder, or a memory exported from one (``clipfields export``), as a
    :class:`Memory`.

    Args:
        run_dir: a run folder written by ``clipfields train`` (the run of its newest finished
            update, :mod:`clipfields.update`, when it has one), or an exported memory.
        text_encoder / clip_encoder: encoders to use instead of the ones named in the run's
            ``config.json`` (built lazily on the first query that needs them).
        backend: hash grid backend for the field (loaded on first use).
        progress: tqdm bar while computing a run's feature store.
        store: a run's :class:`~clipfields.store.StoreConfig` (default int8, 99.5% energy);
            an exported memory has its own store and ignores it.
        options: further :class:`Memory` arguments (``object_config``, ``found_rule``,
            ``prompt_template``).

    Raises:
        RunError: no such folder, not a run, incompatible version, corrupt weights, no scene.
    """

    run_dir = root = Path(run_dir)
    if not run_dir.is_dir():
        raise RunError(f"{run_dir}: no such run folder")
    exported = is_memory_folder(run_dir)  # (one without its memory.json is refused)
    if exported:
        cfg, xyz, rgb, fstore = open_exported(run_dir)
        field = None
    else:
        run_dir = RunFolder(run_dir).current().path  # its newest finished update, if any
        cfg = read_run_config(run_dir)
        check_field_files(run_dir, cfg)  # a damaged config or weights fail now, not later
        check_run_state(run_dir)  # state.json's checksum verifies the weights
        xyz, rgb = read_scene(RunFolder(run_dir).scene)
        fstore, field = run_store(run_dir, store, backend=backend, progress=progress)
    observations = None
    ds = cfg.get("dataset")
    if not exported and isinstance(ds, str):
        observations = read_observations(ds, len(xyz))
    if field is None:

        def field():
            if exported:
                return load_exported_field(run_dir, backend=backend)
            return load_field(run_dir, backend=backend)[0]

    vocab = list(cfg.get("vocabulary") or [])
    le = label_embeddings(RunFolder(run_dir).model, vocab, fstore.heads["semantic"].dim)
    has_visual = "visual" in fstore.heads
    text0, clip0 = encoder_loaders(cfg.get("encoders") or {}, has_visual)
    text_encoder = text_encoder if text_encoder is not None else text0
    clip_encoder = clip_encoder if clip_encoder is not None else clip0
    reopen = {"backend": backend, "options": options, "store": store}
    return Memory(
        xyz,
        rgb,
        fstore,
        vocab,
        le,
        text_encoder=text_encoder,
        clip_encoder=clip_encoder,
        field=field,
        run_dir=run_dir,
        config={k: v for k, v in cfg.items() if k != "label_embeddings"},
        clip_reason=None if has_visual else _clip_reason(cfg),
        background=_background(cfg),
        observations=observations,
        updater=None if exported else functools.partial(_update, root, reopen),
        **(options or {}),
    )


def _update(root: Path, reopen: dict, memory: Memory, capture, *, build, config, label_names,
            progress: bool) -> Memory:  # fmt: skip
    """:meth:`Memory.update` of a memory :func:`load` opened from run folder ``root``: the
    update, then the updated run loaded as ``memory`` was (``reopen``: backend, store and
    memory options), with ``memory``'s encoders."""
    # lazy: the trainer (torch) loads only when a memory is updated, never for a query
    from clipfields.update import update_run

    res = update_run(root, capture, build, config, label_names=label_names, progress=progress)
    new = load(root, memory._text, memory._clip, progress=progress, **reopen)
    new.last_update = res
    return new


def _dataset_meta(cfg: dict) -> dict:
    """The run's dataset's ``meta.json`` (:meth:`~clipfields.runs.DatasetFolder.read_meta`),
    or ``{}`` when there is none or it cannot be read: what it adds is advice."""
    ds = cfg.get("dataset")
    if not ds or not isinstance(ds, str):
        return {}
    return DatasetFolder(ds).read_meta()


def _background(cfg: dict) -> list[str] | None:
    """The run's everything-else class: ``config.json``'s ``background``, else the dataset's
    ``meta.json`` one (runs trained before it was recorded), else None (``"background"`` if the
    vocabulary has it)."""
    if "background" in cfg:
        return [cfg["background"]] if cfg["background"] else []
    bg = _dataset_meta(cfg).get("background")
    return [bg] if isinstance(bg, str) else None


def _clip_reason(cfg: dict) -> str:
    """Why a run has no visual head: the dataset's recorded reason when it can be read."""
    reason = cfg.get("visual_disabled_reason") or _dataset_meta(cfg).get("visual_disabled_reason")
    return reason if isinstance(reason, str) and reason else "the dataset had no CLIP embeddings"
