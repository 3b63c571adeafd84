"""A run's (or exported memory's) weights: ``model.safetensors`` read (:func:`load_safetensors`,
header only: :func:`saved_shapes`), checked against the field config before anything is
allocated (:func:`check_field_files`), and the field loaded (:func:`load_field`). Torch and the
field are imported only when called, so importing :mod:`clipfields.runs` needs neither.
"""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING

from clipfields.errors import ClipFieldsError, RunError
from clipfields.runs._folders import (
    CONFIG_FILE,
    MODEL_FILE,
    RUN_VERSION,
    never_checkpointed,
    read_run_config,
)

if TYPE_CHECKING:
    from clipfields.field.model import ClipField, FieldConfig


def _missing(path: Path) -> RunError:
    return RunError(f"{path}: missing (the run has no saved weights)")


def _corrupt(path: Path, e: Exception) -> RunError:
    return RunError(f"{path}: unreadable, truncated or corrupt ({e})")


def load_safetensors(path: Path) -> tuple[dict, dict]:
    """``(tensors, metadata)`` of a safetensors file (torch tensors), read in one pass."""
    from safetensors import safe_open

    if not path.is_file():
        raise _missing(path)
    try:
        with safe_open(str(path), framework="pt") as f:
            return {k: f.get_tensor(k) for k in f.keys()}, f.metadata() or {}
    except Exception as e:  # safetensors raises several types on truncated/corrupt files
        raise _corrupt(path, e) from None


def saved_shapes(path: Path) -> dict[str, tuple[int, ...]]:
    """``{name: shape}`` of a safetensors file, read from its header alone."""
    from safetensors import safe_open

    if not path.is_file():
        raise _missing(path)
    try:
        with safe_open(str(path), framework="pt") as f:
            return {k: tuple(f.get_slice(k).get_shape()) for k in f.keys()}
    except Exception as e:  # safetensors raises several types on truncated/corrupt files
        raise _corrupt(path, e) from None


def check_shapes(fc: FieldConfig, tensors: dict, run_dir: Path) -> None:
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
    from clipfields.field.model import FieldConfig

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
    import torch
    from safetensors import safe_open

    from clipfields.field.model import ClipField, FieldConfig

    run_dir = Path(run_dir)
    cfg = read_run_config(run_dir) if cfg is None else cfg
    wpath = run_dir / MODEL_FILE
    if not wpath.is_file():
        raise _missing(wpath)
    try:
        with safe_open(str(wpath), framework="pt") as f:
            meta = f.metadata() or {}
            shapes = {k: tuple(f.get_slice(k).get_shape()) for k in f.keys()}
    except Exception as e:  # safetensors raises several types on truncated/corrupt files
        raise _corrupt(wpath, e) from None
    fc = _field_config(run_dir, cfg, wpath, meta)
    check_shapes(fc, shapes, run_dir)  # before any field is built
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
    """Load a trained field from its run folder (or exported memory) alone, reading
    ``model.safetensors`` once: its header (version, shapes checked against the field config
    before anything is allocated), then its tensors.

    Args:
        run_dir: the run folder written by :func:`clipfields.train.train`.
        backend: hash grid backend for inference (``"auto"``, ``"cpp"``, ``"torch"``).

    Returns:
        ``(field, config)``: the :class:`ClipField` in eval mode (float32, CPU; ``field.bf16``
        False) and ``config.json`` as a dict with, in addition, ``config["label_embeddings"]``
        (``[L, Dt] float32`` tensor, row ``i`` = ``config["vocabulary"][i]``).

    Raises:
        RunError: missing/corrupt ``config.json``, wrong run version, missing or truncated
            ``model.safetensors``, or weights that do not match the config.
    """
    from safetensors import safe_open

    from clipfields.field.model import ClipField

    run_dir = Path(run_dir)
    cfg = read_run_config(run_dir)
    wpath = run_dir / MODEL_FILE
    if not wpath.is_file():
        if never_checkpointed(run_dir):
            raise RunError(
                f"{run_dir}: the run stopped before its first checkpoint, so it has no weights "
                "yet; resume its training (train(..., resume=True))"
            )
        raise _missing(wpath)
    try:
        f = safe_open(str(wpath), framework="pt")
    except Exception as e:  # safetensors raises several types on truncated/corrupt files
        raise _corrupt(wpath, e) from None
    with f:
        try:
            meta = f.metadata() or {}
            shapes = {k: tuple(f.get_slice(k).get_shape()) for k in f.keys()}
        except Exception as e:
            raise _corrupt(wpath, e) from None
        fc = _field_config(run_dir, cfg, wpath, meta, backend=backend)
        check_shapes(fc, shapes, run_dir)
        if "label_embeddings" not in shapes:
            raise RunError(f"{wpath}: no label_embeddings")
        try:
            tensors = {k: f.get_tensor(k) for k in shapes}
        except Exception as e:
            raise _corrupt(wpath, e) from None
    field_ = ClipField(fc)
    label_embeddings = tensors.pop("label_embeddings")
    try:
        field_.load_state_dict(tensors, strict=True)
    except RuntimeError as e:
        raise RunError(f"{wpath}: weights do not match config.json ({e})") from None
    field_.eval()
    out = dict(cfg)
    out["label_embeddings"] = label_embeddings
    return field_, out
