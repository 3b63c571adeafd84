"""Reading run folders: the file names, format version and ``config.json``
(:func:`read_run_config`, from :mod:`clipfields.runfiles`), the weights checked against the field config before anything is
allocated (:func:`check_field_files`), :func:`load_field`, and what a run that stopped before
its first checkpoint looks like. Writing is :mod:`clipfields.train._checkpoint`'s.
"""

from __future__ import annotations

from pathlib import Path

import torch
from safetensors import safe_open
from safetensors.torch import load_file

from clipfields.errors import ClipFieldsError, RunError
from clipfields.field.model import ClipField, FieldConfig
from clipfields.runfiles import (
    CONFIG_FILE,
    MODEL_FILE,
    OPTIM_FILE,
    RUN_VERSION,
    STATE_FILE,
    read_json,
    read_run_config,
)


def _load_safetensors(path: Path) -> tuple[dict, dict]:
    if not path.is_file():
        raise RunError(f"{path}: missing (the run has no saved weights)")
    try:
        with safe_open(str(path), framework="pt") as f:
            meta = f.metadata() or {}
        return load_file(str(path)), meta
    except Exception as e:  # safetensors raises several types on truncated/corrupt files
        raise RunError(f"{path}: unreadable, truncated or corrupt ({e})") from None


def _saved_shapes(path: Path) -> dict[str, tuple[int, ...]]:
    """``{name: shape}`` of a safetensors file, read from its header alone."""
    if not path.is_file():
        raise RunError(f"{path}: missing (the run has no saved weights)")
    try:
        with safe_open(str(path), framework="pt") as f:
            return {k: tuple(f.get_slice(k).get_shape()) for k in f.keys()}
    except Exception as e:  # safetensors raises several types on truncated/corrupt files
        raise RunError(f"{path}: unreadable, truncated or corrupt ({e})") from None


def _check_shapes_before_allocating(fc: FieldConfig, tensors: dict, run_dir: Path) -> None:
    """Refuse a config whose field does not match the saved weights *before* building it (an
    absurd size in a damaged config.json must not be allocated): every parameter's shape
    (:meth:`FieldConfig.tensor_shapes`) against the tensor (or shape) saved under its name."""
    try:
        want = fc.tensor_shapes()
    except (TypeError, ValueError, OverflowError) as e:
        raise RunError(f"{run_dir / CONFIG_FILE}: bad field config ({e})") from None
    for name, shape in want.items():
        t = tensors.get(name)
        got = None if t is None else tuple(getattr(t, "shape", t))
        if got != shape:
            raise RunError(
                f"{run_dir / CONFIG_FILE}: the field config and {MODEL_FILE} do not match: the "
                f"config asks for {name} of shape {shape}, the weights hold {got}; the config "
                "or the weights are damaged"
            )


def _field_config(run_dir: Path, cfg: dict, wpath: Path, meta: dict, backend=None) -> FieldConfig:
    """The run's :class:`FieldConfig` from ``config.json``, checked (sane ranges and the memory
    it would take, before anything is built; the error names the field, e.g.
    ``FieldConfig.hidden``), after the weights' run format version ``meta``.

    Raises:
        RunError: naming ``model.safetensors`` (version) or ``config.json``.
    """
    if meta.get("run_version") != str(RUN_VERSION):
        raise RunError(
            f"{wpath}: run format version {meta.get('run_version')!r}, expected {RUN_VERSION}"
        )
    try:
        fc = FieldConfig.from_dict(cfg["field"])
    except (KeyError, TypeError, ValueError, AttributeError) as e:
        raise RunError(f"{run_dir / CONFIG_FILE}: bad field config ({e})") from None
    if backend is not None:
        fc.backend = backend
    try:
        fc.check()
    except ClipFieldsError as e:
        raise RunError(f"{run_dir / CONFIG_FILE}: {e}") from None
    return fc


def check_field_files(run_dir: str | Path, cfg: dict | None = None) -> FieldConfig:
    """Check, without loading the weights, that a run's (or an exported memory's) field config
    and ``model.safetensors`` header agree (what :func:`load_field` would refuse): the version,
    a parseable field config, the hash table's shape. Returns the :class:`FieldConfig`.

    Raises:
        RunError: naming ``config.json`` or ``model.safetensors``.
    """
    run_dir = Path(run_dir)
    cfg = read_run_config(run_dir) if cfg is None else cfg
    wpath = run_dir / MODEL_FILE
    if not wpath.is_file():
        raise RunError(f"{wpath}: missing (the run has no saved weights)")
    try:
        with safe_open(str(wpath), framework="pt") as f:
            meta = f.metadata() or {}
            shapes = {k: tuple(f.get_slice(k).get_shape()) for k in f.keys()}
    except Exception as e:  # safetensors raises several types on truncated/corrupt files
        raise RunError(f"{wpath}: unreadable, truncated or corrupt ({e})") from None
    fc = _field_config(run_dir, cfg, wpath, meta)
    _check_shapes_before_allocating(fc, shapes, run_dir)  # before any field is built
    if "label_embeddings" not in shapes:
        raise RunError(f"{wpath}: no label_embeddings")
    meta_fc = FieldConfig.from_dict(fc.to_dict() | {"backend": "torch"})
    with torch.device("meta"):  # shapes only, nothing allocated
        want = {k: tuple(v.shape) for k, v in ClipField(meta_fc).state_dict().items()}
    got = {k: v for k, v in shapes.items() if k != "label_embeddings"}
    if want != got:
        bad = sorted(k for k in set(want) | set(got) if want.get(k) != got.get(k))
        raise RunError(
            f"{wpath}: weights do not match config.json ({', '.join(bad[:4])}: "
            f"{[got.get(k) for k in bad[:4]]} stored, {[want.get(k) for k in bad[:4]]} expected)"
        )
    return fc


def load_field(run_dir: str | Path, backend: str = "auto") -> tuple[ClipField, dict]:
    """Load a trained field from its run folder alone.

    Args:
        run_dir: the run folder written by :func:`train`.
        backend: hash grid backend for inference (``"auto"``, ``"cpp"``, ``"torch"``).

    Returns:
        ``(field, config)``: the :class:`ClipField` in eval mode (float32, CPU; ``field.bf16``
        False) and ``config.json`` as a dict with, in addition, ``config["label_embeddings"]``
        (``[L, Dt] float32`` tensor, row ``i`` = ``config["vocabulary"][i]``).

    Raises:
        RunError: missing/corrupt ``config.json``, wrong run version, missing or truncated
            ``model.safetensors``, or weights that do not match the config.
    """
    run_dir = Path(run_dir)
    cfg = read_run_config(run_dir)
    wpath = run_dir / MODEL_FILE
    if not wpath.is_file() and _never_checkpointed(run_dir):
        raise RunError(
            f"{run_dir}: the run stopped before its first checkpoint, so it has no weights yet; "
            "resume its training (train(..., resume=True))"
        )
    tensors, meta = _load_safetensors(wpath)
    fc = _field_config(run_dir, cfg, wpath, meta, backend=backend)
    _check_shapes_before_allocating(fc, tensors, run_dir)
    field_ = ClipField(fc)
    label_embeddings = tensors.pop("label_embeddings", None)
    if label_embeddings is None:
        raise RunError(f"{wpath}: no label_embeddings")
    try:
        field_.load_state_dict(tensors, strict=True)
    except RuntimeError as e:
        raise RunError(f"{wpath}: weights do not match config.json ({e})") from None
    field_.eval()
    out = dict(cfg)
    out["label_embeddings"] = label_embeddings
    return field_, out


def _is_temp_name(name: str) -> bool:
    """A temp file of an interrupted atomic write: ours (``.NAME.XXXX.tmp``) or safetensors'
    own (``.tmpXXXXXX``)."""
    return (name.startswith(".") and name.endswith(".tmp")) or name.startswith(".tmp")


def _never_checkpointed(run_dir: Path) -> bool:
    """True for a run folder whose training started but never wrote a checkpoint."""
    return (
        (run_dir / CONFIG_FILE).is_file()
        and not (run_dir / STATE_FILE).exists()
        and not (run_dir / OPTIM_FILE).exists()
        and _is_unstarted(run_dir)
    )


def _is_unstarted(run_dir: Path) -> bool:
    """True if ``run_dir`` holds only the config of a run that never saved a checkpoint."""
    try:
        return read_json(run_dir / CONFIG_FILE).get("step", 0) == 0
    except ClipFieldsError:
        return False
