"""``train()``: :func:`~clipfields.train.fit` a field, persisted by its callbacks into a
run folder: a new run's ``config.json`` and scene copy, a checkpoint every
``checkpoint_every`` steps and at the end, resuming from the last one, and the stop on
SIGINT/SIGTERM with a checkpoint where the loop stopped.
"""

from __future__ import annotations

import math
from dataclasses import asdict
from pathlib import Path

from clipfields._version import __version__
from clipfields.dataset import PointDataset, load_dataset
from clipfields.errors import ClipFieldsError, RunError
from clipfields.field.model import FieldConfig
from clipfields.files import atomic_write_json
from clipfields.runs import (
    CACHE_DIR,
    CONFIG_FILE,
    DATASET_DIR,
    LOCK_FILE,
    MODEL_FILE,
    OPTIM_FILE,
    RUN_VERSION,
    SCENE_FILE,
    STATE_FILE,
    check_shapes,
    check_version,
    is_temp_name,
    is_unstarted,
    never_checkpointed,
    read_json,
    read_run_config,
    saved_shapes,
    writer_lock,
)
from clipfields.train._auto import auto_field_config
from clipfields.train._checkpoint import (
    _copy_scene,
    _resume_into,
    recover_checkpoint,
    save_checkpoint,
    save_final,
)
from clipfields.train._config import TrainConfig, TrainResult
from clipfields.train._fit import FitProgress, fit
from clipfields.train._signals import StopRequest, TrainingStopped, _warn_unsaved, is_disk_full
from clipfields.train._trainer import Trainer


def train(
    dataset_dir: str | Path | None,
    run_dir: str | Path,
    config: TrainConfig | None = None,
    field_config: FieldConfig | None = None,
    *,
    resume: bool = False,
    progress: bool = True,
    dataset: PointDataset | None = None,
    init=None,
) -> TrainResult:
    """Train a field on a dataset folder and write (or continue) a run folder:
    :func:`~clipfields.train.fit` with callbacks that write the run (``on_start``: its
    ``config.json`` and scene copy, or a resumed checkpoint loaded; ``on_checkpoint``;
    ``on_end``: the last checkpoint and the summary).

    Args:
        dataset_dir: the dataset folder (:func:`clipfields.dataset.load_dataset`); on resume
            None means the one recorded in ``config.json``.
        run_dir: the run folder to create (must be empty or absent) or, with ``resume``, to
            continue.
        config: hyper-parameters (default :class:`TrainConfig`: sized for a CPU, stopping at
            a plateau). On resume only ``steps``, ``minutes`` and ``checkpoint_every`` are
            taken from it (the rest is the run's own).
        field_config: grid/hidden/backend of a new run: a
            :class:`~clipfields.field.model.FieldConfig`, a callable that makes one from the
            :class:`~clipfields.dataset.PointDataset`, or None for
            :func:`~clipfields.train.auto_field_config` of the dataset.
        resume: continue from the run's last checkpoint.
        progress: show a tqdm bar on stderr (hidden off a TTY).
        dataset: an in-memory dataset to use instead of reading ``dataset_dir``.
        init: a :class:`~clipfields.field.model.ClipField` whose weights a new run starts
            from instead of a random initialisation (fine-tuning: its field must be the one
            ``field_config`` and the dataset give, shape for shape); ignored on resume.

    Returns:
        a :class:`TrainResult`.
    """
    with writer_lock(run_dir, "training into it"):
        return _train(dataset_dir, Path(run_dir), config, field_config, resume=resume,
                      progress=progress, dataset=dataset, init=init)  # fmt: skip


def _train(dataset_dir, run_dir: Path, config, field_config, *, resume, progress, dataset, init):
    """:func:`train`, its run folder's writer lock held."""
    state = run_cfg = None
    if resume and never_checkpointed(run_dir):
        # stopped before its first checkpoint: nothing to resume, so start it afresh with the
        # run's own settings (what resuming it would have continued)
        run_cfg = read_run_config(run_dir)
        config, field_config = _run_configs(run_dir, run_cfg, config, field_config)
        resume = False
        if dataset_dir is None:
            dataset_dir = run_cfg.get("dataset")
    if resume:
        recover_checkpoint(run_dir)
        run_cfg = read_run_config(run_dir)
        state = read_json(run_dir / STATE_FILE)
        check_version(state, run_dir / STATE_FILE)
        cfg, fc = _run_configs(run_dir, run_cfg, config, field_config)
        cfg.precision = run_cfg.get("precision", cfg.precision)
        if dataset_dir is None:
            dataset_dir = run_cfg.get("dataset")
    else:
        cfg = config or TrainConfig()
        fc = field_config  # None or a callable: sized from the dataset once it is loaded
        if run_dir.exists():
            # Allowed: a `dataset/` folder (`clipfields build`), and what a run stopped before
            # its first checkpoint leaves (config.json at step 0, the scene copy, temp files):
            # nothing to resume, so it starts afresh without hand cleanup.
            if (run_dir / STATE_FILE).exists() or (run_dir / OPTIM_FILE).exists():
                raise RunError(f"{run_dir}: already holds a run; pass resume=True or a new folder")
            left = {p.name for p in run_dir.iterdir()} - {DATASET_DIR, LOCK_FILE}
            temps = {n for n in left if is_temp_name(n)}
            kept = left - temps
            if kept - {CONFIG_FILE, SCENE_FILE, CACHE_DIR} or (kept and not is_unstarted(run_dir)):
                raise RunError(f"{run_dir}: exists and is not empty; choose a new run folder")
            for n in temps:
                (run_dir / n).unlink(missing_ok=True)
    cfg.check()

    def check_field(fc):
        try:
            fc.check()
        except ClipFieldsError as e:
            if resume:  # the values come from the run's own config.json
                raise RunError(f"{run_dir / CONFIG_FILE}: {e}") from None
            raise

    if isinstance(fc, FieldConfig):
        check_field(fc)
    if resume:  # the run's config against its saved weights, before building anything
        check_shapes(fc, saved_shapes(run_dir / MODEL_FILE), run_dir)
    dataset_path = Path(dataset_dir).resolve() if dataset_dir is not None else None
    if dataset is None:
        if dataset_path is None:
            raise ClipFieldsError("no dataset given")
        dataset = load_dataset(dataset_path)
    if fc is None:
        fc = auto_field_config(dataset)
    elif not isinstance(fc, FieldConfig):
        fc = fc(dataset)
    check_field(fc)

    plateau_state = (state or {}).get("plateau")
    saved_step = state["step"] if state is not None else None
    run_cfg = run_cfg if resume else None  # a new one is written when the loop starts
    out: dict = {}

    def extra(p: FitProgress) -> dict:  # what state.json keeps besides the step
        e = {"train_seconds": p.step_seconds}
        pl = plateau_state if p.plateau is None else p.plateau.state()
        if pl is not None:
            e["plateau"] = pl
        return e

    def start(tr: Trainer) -> None:  # the run folder: continued, or written new
        nonlocal run_cfg
        if resume:
            if tr.field_config.to_dict() | {"backend": ""} != fc.to_dict() | {"backend": ""}:
                raise RunError(f"{run_dir}: the dataset no longer matches the run's field")
            if list(dataset.vocabulary) != run_cfg["vocabulary"]:
                raise RunError(f"{run_dir}: the dataset's vocabulary differs from the run's")
            _resume_into(tr, run_dir, state)
            run_cfg["train"] = cfg.to_dict()
            run_cfg["finished"] = False
        else:
            if init is not None:
                mine, theirs = tr.model.state_dict(), init.state_dict()
                bad = sorted(k for k in mine.keys() | theirs.keys()
                             if k not in mine or k not in theirs or mine[k].shape != theirs[k].shape)  # fmt: skip
                if bad:
                    raise ClipFieldsError(
                        f"the initial field does not fit this run's field ({', '.join(bad[:4])})"
                    )
                tr.model.load_state_dict(theirs, strict=True)
            run_dir.mkdir(parents=True, exist_ok=True)
            run_cfg = _new_run_config(tr, cfg, dataset, dataset_path)
        atomic_write_json(run_dir / CONFIG_FILE, run_cfg)
        if not resume:
            _copy_scene(dataset_path, run_dir)

    def checkpoint(p: FitProgress) -> None:  # every checkpoint_every steps
        nonlocal saved_step
        try:
            save_checkpoint(p.trainer, run_dir, run_cfg, extra(p))
            saved_step = p.trainer.step
        except Exception as e:
            if not is_disk_full(e):
                raise
            _warn_unsaved(run_dir, p.trainer.step, saved_step, e)

    def end(p: FitProgress) -> None:  # the last checkpoint, the summary and the result
        nonlocal saved_step
        tr = p.trainer
        if stop.signum:  # SIGINT/SIGTERM: checkpoint where the loop stopped (between steps)
            if saved_step != tr.step:
                try:
                    save_checkpoint(tr, run_dir, run_cfg, extra(p))
                    saved_step = tr.step
                except Exception as e:
                    if not is_disk_full(e):
                        raise
            raise TrainingStopped(stop.signum, run_dir, tr.step, saved_step, int(p.target)
                                  if p.target != math.inf else None)  # fmt: skip
        out["result"] = result = p.result(run_dir)
        run_cfg["finished"] = True
        run_cfg["summary"] = {
            k: v for k, v in asdict(result).items() if k not in ("history", "run_dir")
        }
        save_final(tr, run_dir, run_cfg, extra(p), saved_step)

    with StopRequest() as stop:
        fit(
            dataset, cfg, fc, on_start=start, on_checkpoint=checkpoint, on_end=end,
            should_stop=lambda: bool(stop.signum), progress=progress,
            plateau_state=plateau_state, score_first=init is not None,
        )  # fmt: skip
    return out["result"]


def _run_configs(
    run_dir: Path, run_cfg: dict, config: TrainConfig | None, field_config
) -> tuple[TrainConfig, FieldConfig]:
    """A run's own :class:`TrainConfig` and :class:`FieldConfig` (its ``config.json``), with the
    caps of ``config`` (``steps``, ``minutes``, ``checkpoint_every``) and the ``backend`` of
    ``field_config`` when given: what a resumed run continues with."""
    try:
        cfg = TrainConfig.from_dict(run_cfg["train"])
        fc = FieldConfig.from_dict(run_cfg["field"])
    except (KeyError, TypeError, ValueError, AttributeError) as e:
        raise RunError(f"{run_dir / CONFIG_FILE}: bad train/field config ({e})") from None
    if config is not None:
        cfg.steps, cfg.minutes = config.steps, config.minutes
        cfg.checkpoint_every = config.checkpoint_every
    if getattr(field_config, "backend", None) is not None:
        fc.backend = field_config.backend
    return cfg, fc


def _new_run_config(tr: Trainer, cfg: TrainConfig, dataset: PointDataset, dataset_path) -> dict:
    """A new run's ``config.json``: versions, the configs, the dataset's encoders, vocabulary
    and background, at step 0."""
    meta = dataset.meta
    return {
        "clipfields_version": __version__,
        "run_version": RUN_VERSION,
        "field": tr.field_config.to_dict(),
        "train": cfg.to_dict(),
        "precision": tr.precision,
        "dataset": None if dataset_path is None else str(dataset_path),
        "encoders": {"text": meta.get("text_encoder"), "clip": meta.get("clip")},
        "vocabulary": list(dataset.vocabulary),
        "text_prompts": list(meta.get("text_prompts") or dataset.vocabulary),
        "background": meta.get("background"),
        "num_points": len(dataset),
        "heldout_frames": list(meta.get("heldout_frames") or []),
        "step": 0,
        "finished": False,
    }
