"""``train()``: fit a field (:mod:`clipfields.train._fit`) and persist it by callback into a
run folder: a new run's ``config.json`` and scene copy, a checkpoint every
``checkpoint_every`` steps and at the end, resuming from the last one, and the stop on
SIGINT/SIGTERM with a checkpoint where the loop stopped.
"""

from __future__ import annotations

import math
import time
from dataclasses import asdict
from pathlib import Path

import numpy as np

from clipfields._version import __version__
from clipfields.dataset import PointDataset, load_dataset
from clipfields.errors import ClipFieldsError, RunError
from clipfields.field.model import FieldConfig
from clipfields.files import atomic_write_json
from clipfields.runs import (
    CONFIG_FILE,
    MODEL_FILE,
    OPTIM_FILE,
    RUN_VERSION,
    SCENE_FILE,
    STATE_FILE,
    check_version,
    read_json,
    read_run_config,
)
from clipfields.runs._folders import CACHE_DIR, DATASET_DIR
from clipfields.runs._folders import is_temp_name as _is_temp_name
from clipfields.runs._folders import is_unstarted as _is_unstarted
from clipfields.runs._folders import never_checkpointed as _never_checkpointed
from clipfields.runs._weights import check_shapes as _check_shapes_before_allocating
from clipfields.runs._weights import saved_shapes as _saved_shapes
from clipfields.train._auto import auto_field_config
from clipfields.train._checkpoint import (
    _copy_scene,
    _resume_into,
    recover_checkpoint,
    save_checkpoint,
    save_final,
)
from clipfields.train._config import TrainConfig, TrainResult, deterministic_mode
from clipfields.train._fit import FitProgress, fit_loop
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
) -> TrainResult:
    """Train a field on a dataset folder and write (or continue) a run folder: the loop of
    :func:`~clipfields.train.fit` (:func:`~clipfields.train.fit_loop`), persisted by its
    checkpoint callback.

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

    Returns:
        a :class:`TrainResult`.
    """
    run_dir = Path(run_dir)
    state = None
    if resume and _never_checkpointed(run_dir):
        # stopped before its first checkpoint: nothing to resume, so start it afresh with the
        # run's own settings (what resuming it would have continued)
        run_cfg = read_run_config(run_dir)
        try:
            config0 = TrainConfig.from_dict(run_cfg["train"])
            fc0 = FieldConfig.from_dict(run_cfg["field"])
        except (KeyError, TypeError, ValueError, AttributeError) as e:
            raise RunError(f"{run_dir / CONFIG_FILE}: bad train/field config ({e})") from None
        if config is not None:
            config0.steps, config0.minutes = config.steps, config.minutes
            config0.checkpoint_every = config.checkpoint_every
        if getattr(field_config, "backend", None) is not None:
            fc0.backend = field_config.backend
        config, field_config, resume = config0, fc0, False
        if dataset_dir is None:
            dataset_dir = run_cfg.get("dataset")
    if resume:
        recover_checkpoint(run_dir)
        run_cfg = read_run_config(run_dir)
        state = read_json(run_dir / STATE_FILE)
        check_version(state, run_dir / STATE_FILE)
        cfg = TrainConfig.from_dict(run_cfg["train"])
        if config is not None:
            cfg.steps, cfg.minutes = config.steps, config.minutes
            cfg.checkpoint_every = config.checkpoint_every
        try:
            fc = FieldConfig.from_dict(run_cfg["field"])
        except (KeyError, TypeError, ValueError, AttributeError) as e:
            raise RunError(f"{run_dir / CONFIG_FILE}: bad field config ({e})") from None
        if getattr(field_config, "backend", None) is not None:
            fc.backend = field_config.backend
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
            left = {p.name for p in run_dir.iterdir()} - {DATASET_DIR}
            temps = {n for n in left if _is_temp_name(n)}
            kept = left - temps
            if kept - {CONFIG_FILE, SCENE_FILE, CACHE_DIR} or (kept and not _is_unstarted(run_dir)):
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
        _check_shapes_before_allocating(fc, _saved_shapes(run_dir / MODEL_FILE), run_dir)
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

    with deterministic_mode(), StopRequest() as stop:
        tr = Trainer(dataset, cfg, fc)
        if resume:
            if tr.field_config.to_dict() | {"backend": ""} != fc.to_dict() | {"backend": ""}:
                raise RunError(f"{run_dir}: the dataset no longer matches the run's field")
            if list(dataset.vocabulary) != run_cfg["vocabulary"]:
                raise RunError(f"{run_dir}: the dataset's vocabulary differs from the run's")
            _resume_into(tr, run_dir, state)
            run_cfg["train"] = cfg.to_dict()
            run_cfg["finished"] = False
            atomic_write_json(run_dir / CONFIG_FILE, run_cfg)
        else:
            run_dir.mkdir(parents=True, exist_ok=True)
            meta = dataset.meta
            run_cfg = {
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
            atomic_write_json(run_dir / CONFIG_FILE, run_cfg)
            _copy_scene(dataset_path, run_dir)
        backend = tr.model.grid.backend
        saved_step = state["step"] if state is not None else None

        def extra(p: FitProgress | None) -> dict:  # what state.json keeps besides the step
            e = {"train_seconds": step_seconds if p is None else p.step_seconds}
            pl = plateau_state if p is None or p.plateau is None else p.plateau.state()
            if pl is not None:
                e["plateau"] = pl
            return e

        plateau_state = (state or {}).get("plateau")
        step_seconds = 0.0

        def checkpoint(p: FitProgress) -> None:  # every checkpoint_every steps
            nonlocal saved_step
            try:
                save_checkpoint(tr, run_dir, run_cfg, extra(p))
                saved_step = tr.step
            except Exception as e:
                if not is_disk_full(e):
                    raise
                _warn_unsaved(run_dir, tr.step, saved_step, e)

        fp = fit_loop(
            tr, on_checkpoint=checkpoint, should_stop=lambda: bool(stop.signum),
            progress=progress, plateau_state=plateau_state,
        )  # fmt: skip
        start_step, target, t_start = fp.start_step, fp.target, fp.started
        step_seconds, history, last = fp.step_seconds, fp.history, fp.last
        if fp.plateau is not None:
            plateau_state = fp.plateau.state()
        if stop.signum:  # SIGINT/SIGTERM: checkpoint where the loop stopped (between steps)
            saved = saved_step == tr.step
            if not saved:
                try:
                    save_checkpoint(tr, run_dir, run_cfg, extra(None))
                    saved, saved_step = True, tr.step
                except Exception as e:
                    if not is_disk_full(e):
                        raise
            raise TrainingStopped(stop.signum, run_dir, tr.step, saved_step, int(target)
                                  if target != math.inf else None)  # fmt: skip
        stopped_by = fp.stopped_by if fp.stopped_by in ("plateau", "steps") else "time"
        if stopped_by == "plateau":
            reason = fp.plateau.reason()
        elif stopped_by == "steps":
            reason = f"steps: reached the step cap {tr.step}"
        else:
            reason = f"time: spent the budget of {cfg.minutes:g} min"
        train_acc = tr.accuracy(tr.train_idx)
        held_acc = tr.accuracy(tr.heldout_idx)
        seconds = time.monotonic() - t_start
        done = tr.step - start_step
        result = TrainResult(
            run_dir=run_dir,
            start_step=start_step,
            step=tr.step,
            seconds=seconds,
            points_per_s=done * cfg.batch_size / step_seconds if step_seconds else 0.0,
            final_loss=last["total"],
            smoothed_loss=float(np.mean(history[-10:])) if history else float("nan"),
            losses=last,
            precision=tr.precision,
            backend=backend,
            table_optimizer=tr.table_optimizer,
            train_accuracy=train_acc,
            heldout_accuracy=held_acc,
            finished=True,
            stopped_by=stopped_by,
            history=history,
            stop_reason=reason,
            curve=[] if fp.plateau is None else fp.plateau.curve,
        )
        run_cfg["finished"] = True
        run_cfg["summary"] = {
            k: v for k, v in asdict(result).items() if k not in ("history", "run_dir")
        }
        save_final(tr, run_dir, run_cfg, extra(None), saved_step)
        return result
