"""The storage layer: every file clipfields writes for a run, an exported memory and a dataset,
by name (:class:`RunFolder`, :class:`MemoryFolder`, :class:`DatasetFolder` and the constants),
the one JSON reader (:func:`read_json`), the run's ``config.json`` (:func:`read_run_config`,
:class:`RunConfig`) and ``state.json`` (its step and checksums), the weights
(:func:`load_field`, :func:`check_field_files`) and a run's cached feature store
(:func:`run_store`). No other module spells these names.

A run folder (``docs/design.md``; written by :func:`clipfields.train.train`)::

    config.json              clipfields version, run_version, field, train, dataset, encoders,
                             vocabulary, precision, step, finished, summary
    model.safetensors        the field's state dict + label_embeddings [L,Dt] f32
    optimizer.safetensors    the optimizers' tensors
    state.json               step, optimizer structure, RNG state, sha256 of model and optimizer
    scene.safetensors        xyz [M,3] f32 (metres), rgb [M,3] u8: the dataset's scene cloud
    cache/points-<key>.safetensors
                             the feature store (:mod:`clipfields.store`) of the weights and scene
    dataset/                 the dataset of ``clipfields build`` (by default)
    .clipfields.lock         while a process writes it (:func:`writer_lock`: one writer)
    updates/NNN/             update NNN (:mod:`clipfields.update`, :class:`UpdateFolder`):
                             frames/ (frames handed over in memory, written as a ScanNet-layout
                             capture), new/ (the new capture's dataset), dataset/ (the merged
                             one, with observations.safetensors: :class:`Observations`; written
                             as dataset.partial/ and renamed), run/ (the fine-tuned run, a run
                             folder); :meth:`RunFolder.current` is the newest finished one

An exported memory (:mod:`clipfields.export`): ``memory.json`` (manifest: sizes and sha256),
``config.json``, ``model.safetensors`` (float16), ``scene.safetensors``,
``features.safetensors``. A dataset (:mod:`clipfields.dataset`): ``meta.json``,
``embeddings.safetensors``, ``points/shard-NNNNN.safetensors``, ``scene.safetensors``, and
while building ``progress.json`` and ``parts/{scene,views}-NNNNN.safetensors``.

Importing this package needs neither torch nor the field (a query on an exported memory
opens it without them); :func:`load_field` and :func:`check_field_files` import them.

The package: :mod:`._json` (:func:`read_json`), :mod:`._folders` (the names, the folder
objects, the config and state readers), :mod:`._config` (:class:`RunConfig`),
:mod:`._observations` (:class:`Observations`, :func:`read_observations`), :mod:`._weights`
(reading the weights), :mod:`._cache` (:func:`run_store`) and :mod:`._lock`
(:func:`writer_lock`, one writer per folder). Import from here: the private
modules' names are not API (the trainer's helpers for writing run folders, ``is_temp_name``,
``saved_shapes``, ``load_safetensors``, ... are re-exported for it).
"""

from clipfields.runs._cache import run_store
from clipfields.runs._config import RunConfig
from clipfields.runs._folders import (
    CACHE_DIR,
    CONFIG_FILE,
    DATASET_DIR,
    MODEL_FILE,
    OPTIM_FILE,
    RUN_VERSION,
    SCENE_FILE,
    STATE_FILE,
    DatasetFolder,
    MemoryFolder,
    RunFolder,
    UpdateFolder,
    check_run_state,
    check_version,
    is_temp_name,
    is_unstarted,
    never_checkpointed,
    read_run_config,
)
from clipfields.runs._json import JSON_MAX_DEPTH, read_json
from clipfields.runs._lock import LOCK_FILE, FolderBusyError, writer_lock
from clipfields.runs._observations import Observations, read_observations
from clipfields.runs._weights import (
    check_field_files,
    check_shapes,
    load_field,
    load_safetensors,
    saved_shapes,
)

__all__ = [
    "CACHE_DIR",
    "CONFIG_FILE",
    "DATASET_DIR",
    "JSON_MAX_DEPTH",
    "LOCK_FILE",
    "MODEL_FILE",
    "OPTIM_FILE",
    "RUN_VERSION",
    "SCENE_FILE",
    "STATE_FILE",
    "DatasetFolder",
    "FolderBusyError",
    "MemoryFolder",
    "Observations",
    "RunConfig",
    "RunFolder",
    "UpdateFolder",
    "check_field_files",
    "check_run_state",
    "check_shapes",
    "check_version",
    "is_temp_name",
    "is_unstarted",
    "load_field",
    "load_safetensors",
    "never_checkpointed",
    "read_json",
    "read_observations",
    "read_run_config",
    "run_store",
    "saved_shapes",
    "writer_lock",
]
