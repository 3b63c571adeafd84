"""Writing and resuming run folders: a checkpoint written so that a kill at any moment leaves
a resumable run (:func:`save_checkpoint`), rolled forward after a kill past its commit point
(:func:`recover_checkpoint`), the final save that survives a full disk (:func:`save_final`,
retried, else rescued elsewhere), the scene copy, and loading a checkpoint back into a
:class:`~clipfields.train._trainer.Trainer` (:func:`_resume_into`).
"""

from __future__ import annotations

import base64
import json
import os
import shutil
import time
from pathlib import Path

import numpy as np
import torch
from safetensors.torch import save_file

from clipfields.errors import ClipFieldsError, RunError
from clipfields.files import atomic_write_json, fix_mode, sha256_file, temp_file_beside
from clipfields.runs import (
    CONFIG_FILE,
    MODEL_FILE,
    OPTIM_FILE,
    RUN_VERSION,
    SCENE_FILE,
    STATE_FILE,
    load_safetensors,
    read_json,
)
from clipfields.train._signals import is_disk_full
from clipfields.train._trainer import Trainer, _opt_kind


def _tmp_safetensors(path: Path, tensors: dict, metadata: dict) -> tuple[str, str]:
    """Write a safetensors temp file beside ``path``; returns ``(tmp path, sha256)``."""
    tmp = None
    try:
        tmp = temp_file_beside(path)
        save_file({k: v.contiguous() for k, v in tensors.items()}, tmp, metadata=metadata)
        fix_mode(tmp)  # save_file recreates the file: give it a normal mode, not mkstemp's 0600
        with open(tmp, "rb") as f:
            os.fsync(f.fileno())
        return tmp, sha256_file(Path(tmp))
    except BaseException:
        if tmp is not None:
            Path(tmp).unlink(missing_ok=True)
        raise


def _model_metadata(run_cfg: dict, step: int) -> dict:
    return {
        "format": "clipfields-run",
        "run_version": str(RUN_VERSION),
        "step": str(step),
        "vocabulary": json.dumps(run_cfg["vocabulary"]),
        "encoders": json.dumps(run_cfg["encoders"]),
        "field": json.dumps(run_cfg["field"]),
    }


def save_checkpoint(tr: Trainer, run_dir: Path, run_cfg: dict, extra_state: dict) -> None:
    """Write a checkpoint so that a kill at any moment leaves a resumable run.

    Order: the model and optimizer go to fsynced temp files; the optimizer's safetensors
    metadata carries the complete new state (step, RNG, the model's sha256 and its temp file's
    name). Renaming the optimizer into place is the commit point. Then the model is renamed and
    ``state.json`` / ``config.json`` are written. A kill after the commit point is rolled
    forward by :func:`recover_checkpoint`; a kill before it leaves the previous checkpoint.
    """
    step = tr.step
    model_t = {k: v.detach() for k, v in tr.model.state_dict().items()}
    model_t["label_embeddings"] = tr.label_embeddings
    opt_t, opt_tree = tr.optimizer_state()
    tmps = []
    try:
        m_tmp, m_sha = _tmp_safetensors(
            run_dir / MODEL_FILE, model_t, _model_metadata(run_cfg, step)
        )
        tmps.append(m_tmp)
        state = {
            "run_version": RUN_VERSION,
            "step": step,
            "optimizers": opt_tree,
            "optimizer_kinds": {k: _opt_kind(o) for k, o in tr.optimizers.items()},
            "rng": {
                "sampler": tr.sampler.state(step),
                "torch_cpu": base64.b64encode(torch.get_rng_state().numpy().tobytes()).decode(),
            },
            # the scene copy too (written once, at the start): a changed point is refused
            "sha256": {
                MODEL_FILE: m_sha,
                **(
                    {SCENE_FILE: sha256_file(run_dir / SCENE_FILE)}
                    if (run_dir / SCENE_FILE).is_file()
                    else {}
                ),
            },  # fmt: skip
            "model_tmp": Path(m_tmp).name,
            **extra_state,
        }
        o_meta = {"step": str(step), "run_version": str(RUN_VERSION), "state": json.dumps(state)}
        o_tmp, o_sha = _tmp_safetensors(run_dir / OPTIM_FILE, opt_t, o_meta)
        tmps.append(o_tmp)
    except BaseException:
        for t in tmps:
            Path(t).unlink(missing_ok=True)
        raise
    os.replace(o_tmp, run_dir / OPTIM_FILE)  # commit point
    os.replace(m_tmp, run_dir / MODEL_FILE)
    state["sha256"][OPTIM_FILE] = o_sha
    atomic_write_json(run_dir / STATE_FILE, state)
    run_cfg["step"] = step
    atomic_write_json(run_dir / CONFIG_FILE, run_cfg)


#: Seconds :func:`save_final` waits before each retry of a final save that hit a full disk
#: (``$CLIPFIELDS_SAVE_RETRY_WAITS``, comma-separated, overrides it; empty: no retry).
SAVE_RETRY_WAITS = (2.0, 10.0)
RETRY_ENV = "CLIPFIELDS_SAVE_RETRY_WAITS"
#: Environment variable naming where :func:`save_final` rescues a run it cannot save in place
#: (default: ``<system temp dir>/clipfields-rescue``).
RESCUE_ENV = "CLIPFIELDS_RESCUE_DIR"


def save_final(tr: Trainer, run_dir: Path, run_cfg: dict, extra_state: dict,
               saved_step: int | None = None) -> None:  # fmt: skip
    """The final checkpoint, so a full disk does not throw the training away: retried after
    :data:`SAVE_RETRY_WAITS` (temp files of each failed try removed); if the disk is still
    full, the whole run (config, weights, optimizer, state, scene) is written to a rescue
    folder on another file system (:data:`RESCUE_ENV`, else the system temp dir) and a
    :class:`RunError` says where, what the run folder still holds and how to go on."""
    import sys

    waits = SAVE_RETRY_WAITS
    if os.environ.get(RETRY_ENV) is not None:
        try:
            waits = tuple(float(w) for w in os.environ[RETRY_ENV].split(",") if w.strip())
        except ValueError:
            raise ClipFieldsError(
                f"${RETRY_ENV} must be comma-separated seconds, got {os.environ[RETRY_ENV]!r}"
            ) from None
    last = None
    for wait in (*waits, None):
        try:
            save_checkpoint(tr, run_dir, run_cfg, extra_state)
            return
        except Exception as e:
            if not is_disk_full(e):
                raise
            last = e
        if wait is not None:
            print(
                f"warning: {run_dir}: no space left on device writing the final checkpoint "
                f"(step {tr.step}); retrying in {wait:g} s (free some space)",
                file=sys.stderr,
            )
            time.sleep(wait)
    kept = (f"still holds the checkpoint of step {saved_step}" if saved_step is not None
            else "holds no checkpoint")  # fmt: skip
    try:
        rescue = _rescue_run(tr, run_dir, run_cfg, extra_state)
    except Exception as e:
        raise RunError(
            f"{run_dir}: no space left on device writing the final checkpoint (step {tr.step}; "
            f"{last}), nor room to rescue it elsewhere ({e}); the run folder {kept}"
        ) from None
    done = "finished" if run_cfg.get("finished") else f"step {tr.step}"
    raise RunError(
        f"{run_dir}: no space left on device writing the final checkpoint (step {tr.step}), "
        f"tried {len(waits) + 1} times; the run folder {kept}. The {done} run was "
        f"saved whole to {rescue} instead: use it there (e.g. `clipfields query {rescue} ...`), "
        f"or free space and move its files back over the run's (the run's dataset, which its "
        f"config names, stays where it is): `mv -f {rescue}/* {run_dir}/ && rmdir {rescue}`"
    )


def _rescue_run(tr: Trainer, run_dir: Path, run_cfg: dict, extra_state: dict) -> Path:
    """Write the run (checkpoint, config, scene) to a new folder beside the system's temp
    files; returns it."""
    import tempfile

    root = Path(os.environ.get(RESCUE_ENV) or Path(tempfile.gettempdir()) / "clipfields-rescue")
    root.mkdir(parents=True, exist_ok=True)
    dest = Path(tempfile.mkdtemp(prefix=f"{run_dir.name}-step{tr.step}-", dir=root))
    try:
        scene = run_dir / SCENE_FILE
        if not scene.is_file() and run_cfg.get("dataset"):
            scene = Path(run_cfg["dataset"]) / SCENE_FILE
        if scene.is_file():
            shutil.copyfile(scene, dest / SCENE_FILE)
        cfg = dict(run_cfg, rescued_from=str(run_dir.resolve()))
        save_checkpoint(tr, dest, cfg, extra_state)
    except BaseException:
        shutil.rmtree(dest, ignore_errors=True)
        raise
    return dest


def recover_checkpoint(run_dir: str | Path) -> bool:
    """Finish a checkpoint whose writing was interrupted after its commit point.

    If ``optimizer.safetensors`` carries a newer state than ``state.json`` (the run was killed
    between the renames of :func:`save_checkpoint`), the model temp file it names is renamed into
    place (when the final model is not already the one it records) and ``state.json`` and
    ``config.json`` are brought up to that step. Orphaned checkpoint temp files are removed.
    Returns True if anything was rolled forward.

    Raises:
        RunError: the checkpoint's model can be found neither in place nor as its temp file.
    """
    from safetensors import safe_open

    run_dir = Path(run_dir)
    opath, mpath = run_dir / OPTIM_FILE, run_dir / MODEL_FILE
    rolled = False
    if opath.is_file():
        try:
            with safe_open(str(opath), framework="pt") as f:
                emb = json.loads((f.metadata() or {}).get("state", "null"))
        except Exception:  # unreadable optimizer file: resume reports it properly
            emb = None
        try:
            st = read_json(run_dir / STATE_FILE) if (run_dir / STATE_FILE).exists() else None
        except ClipFieldsError:
            st = None
        if isinstance(emb, dict) and (st is None or st.get("step") != emb.get("step")):
            want = emb["sha256"][MODEL_FILE]
            if not (mpath.is_file() and sha256_file(mpath) == want):
                mtmp = run_dir / emb.get("model_tmp", "")
                if not (emb.get("model_tmp") and mtmp.is_file() and sha256_file(mtmp) == want):
                    raise RunError(
                        f"{run_dir}: the checkpoint of step {emb.get('step')} lost its model "
                        "file; it cannot be recovered"
                    )
                os.replace(mtmp, mpath)
            emb["sha256"][OPTIM_FILE] = sha256_file(opath)
            atomic_write_json(run_dir / STATE_FILE, emb)
            cfg_path = run_dir / CONFIG_FILE
            if cfg_path.exists():
                cfg = read_json(cfg_path)
                cfg["step"] = emb["step"]
                atomic_write_json(cfg_path, cfg)
            rolled = True
    # Temp files of interrupted writes: ours, and safetensors' own (``save_file`` writes a
    # ``.tmpXXXXXX`` beside its target and renames it).
    for pattern in (f".{MODEL_FILE}.*.tmp", f".{OPTIM_FILE}.*.tmp", ".tmp*"):
        for t in run_dir.glob(pattern):
            if t.is_file():
                t.unlink(missing_ok=True)
    return rolled


def _copy_scene(dataset_dir: Path | None, run_dir: Path) -> None:
    if dataset_dir is None:
        return
    src = dataset_dir / SCENE_FILE
    if not src.is_file():
        return
    tmp = None
    try:
        tmp = temp_file_beside(run_dir / SCENE_FILE)
        shutil.copyfile(src, tmp)
        os.replace(tmp, run_dir / SCENE_FILE)
    except BaseException:
        if tmp is not None:
            Path(tmp).unlink(missing_ok=True)
        raise


def _resume_into(tr: Trainer, run_dir: Path, state: dict) -> None:
    step = int(state["step"])
    mpath, opath = run_dir / MODEL_FILE, run_dir / OPTIM_FILE
    for p in (mpath, opath):
        want = state.get("sha256", {}).get(p.name)
        if p.is_file() and want and sha256_file(p) != want:
            raise RunError(
                f"{p}: does not match {STATE_FILE} (the run was killed while checkpointing?); "
                "the checkpoint cannot be resumed"
            )
    tensors, meta = load_safetensors(mpath)
    tensors.pop("label_embeddings", None)
    if meta.get("step") != str(step):
        raise RunError(f"{mpath}: step {meta.get('step')} but {STATE_FILE} says {step}")
    try:
        tr.model.load_state_dict(tensors, strict=True)
    except RuntimeError as e:
        raise RunError(f"{mpath}: weights do not match the run config ({e})") from None
    opt_t, ometa = load_safetensors(opath)
    if ometa.get("step") != str(step):
        raise RunError(f"{opath}: step {ometa.get('step')} but {STATE_FILE} says {step}")
    kinds = {k: _opt_kind(o) for k, o in tr.optimizers.items()}
    if state.get("optimizer_kinds") != kinds:
        raise RunError(
            f"{run_dir}: saved with optimizers {state.get('optimizer_kinds')}, this install "
            f"uses {kinds}; resuming would not reproduce the run"
        )
    tr.load_optimizer_state(opt_t, state["optimizers"])
    rng = state.get("rng", {}).get("torch_cpu")
    if rng:
        torch.set_rng_state(torch.from_numpy(np.frombuffer(base64.b64decode(rng), np.uint8).copy()))
    tr.step = step
