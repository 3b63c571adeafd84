"""Training a :class:`~clipfields.field.model.ClipField` on a labelled point dataset, in memory
(:func:`fit` returns the field; callbacks report progress and checkpoints) or into a run folder
(:func:`train`: the same loop, persisted by its checkpoint callback), and run folders.

A run folder (``docs/design.md``)::

    config.json              clipfields version, run_version, field (FieldConfig), train
                             (TrainConfig), dataset path, encoders {text, clip}, vocabulary,
                             precision, step, finished, summary
    model.safetensors        ClipField state dict (grid.table, heads.*, log_logit_scales.*,
                             bounds_min, bounds_max) + "label_embeddings" [L,Dt]; metadata:
                             run_version, step, vocabulary (JSON), encoders (JSON), field (JSON)
    optimizer.safetensors    every tensor of the optimizers' state dicts
    state.json               step, the optimizers' state-dict structure (tensors by name),
                             sampler/RNG state, sha256 of model and optimizer files
    scene.safetensors        copied from the dataset when it has one

A checkpoint (every ``checkpoint_every`` steps and at the end) writes the three files as temp
files first, then renames them into place (optimizer, model, state.json last) and rewrites
``config.json``; each records its step, and resuming checks they agree. Only safetensors and JSON
are ever read back.

Stopping: SIGINT/SIGTERM during training finish the current step, write a checkpoint there and
raise :class:`TrainingStopped` (:class:`StopRequest`); a second signal stops at once, temp files
removed. A checkpoint that hits a full disk is skipped with a warning (training goes on); the
final one is retried and, failing that, the whole run is written to a rescue folder elsewhere
(:func:`save_final`), so a full disk never throws the training away. A run stopped before its
first checkpoint (config.json at step 0, the scene copy, temp files) is started afresh by
``resume=True`` or by the same call without it.

Determinism: the model is initialised from ``torch.manual_seed(seed)``; batch ``k`` is a pure
function of ``(seed, k)`` (epoch-wise permutations from a generator seeded with ``(seed,
epoch)``), so a resumed run samples exactly the batches the uninterrupted run would have; and
``torch.use_deterministic_algorithms(True, warn_only=True)`` is on while training.

The package: :mod:`._config` (hyper-parameters, presets, precision), :mod:`._trainer` (the
in-memory :class:`Trainer`: sampler, optimisers, one step), :mod:`._fit` (the training loop and
:func:`fit`, in memory, reporting by callback), :mod:`._signals` (stopping, full disks),
:mod:`._auto` (the field a dataset gets by default), :mod:`._checkpoint` (writing, recovering
and resuming checkpoints) and :mod:`._train` (:func:`train` = fit + checkpointing). The run
folder's names, reading it and :func:`load_field` are :mod:`clipfields.runs`' (re-exported).
Code that patches a module-level name (``SAVE_RETRY_WAITS``, ``save_file``) patches it in the
private module that looks it up (:mod:`._checkpoint`).
"""

from clipfields.runs import (
    CONFIG_FILE,
    MODEL_FILE,
    OPTIM_FILE,
    RUN_VERSION,
    SCENE_FILE,
    STATE_FILE,
    check_field_files,
    load_field,
    read_run_config,
)
from clipfields.train._auto import auto_field_config, describe_field
from clipfields.train._checkpoint import (
    RESCUE_ENV,
    RETRY_ENV,
    SAVE_RETRY_WAITS,
    recover_checkpoint,
    save_checkpoint,
    save_final,
)
from clipfields.train._config import (
    PRESETS,
    TrainConfig,
    TrainResult,
    deterministic_mode,
    resolve_precision,
)
from clipfields.train._fit import FitProgress, Plateau, fit, fit_loop
from clipfields.train._signals import StopRequest, Terminated, TrainingStopped, is_disk_full
from clipfields.train._train import train
from clipfields.train._trainer import BatchSampler, Trainer, make_optimizers

__all__ = [
    "CONFIG_FILE",
    "MODEL_FILE",
    "OPTIM_FILE",
    "PRESETS",
    "RESCUE_ENV",
    "RETRY_ENV",
    "RUN_VERSION",
    "SAVE_RETRY_WAITS",
    "SCENE_FILE",
    "STATE_FILE",
    "BatchSampler",
    "FitProgress",
    "Plateau",
    "StopRequest",
    "Terminated",
    "TrainConfig",
    "TrainResult",
    "Trainer",
    "TrainingStopped",
    "auto_field_config",
    "check_field_files",
    "deterministic_mode",
    "describe_field",
    "fit",
    "fit_loop",
    "is_disk_full",
    "load_field",
    "make_optimizers",
    "read_run_config",
    "recover_checkpoint",
    "resolve_precision",
    "save_checkpoint",
    "save_final",
    "train",
]
