"""The folders clipfields writes, by name: a run (:class:`RunFolder`), an exported memory
(:class:`MemoryFolder`) and a dataset (:class:`DatasetFolder`), and what other modules read of
their JSON files (the run's ``config.json`` version-checked, ``state.json``'s step and
checksums, a build's ``progress.json`` chunks, a dataset's ``meta.json``). No torch, no field.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

from clipfields.errors import ClipFieldsError, RunError
from clipfields.files import atomic_write_json, sha256_file
from clipfields.runs._json import read_json

RUN_VERSION = 1
# a run folder
MODEL_FILE = "model.safetensors"
OPTIM_FILE = "optimizer.safetensors"
STATE_FILE = "state.json"
CONFIG_FILE = "config.json"
SCENE_FILE = "scene.safetensors"  # (a dataset's scene cloud too, and the run's copy of it)
CACHE_DIR = "cache"
DATASET_DIR = "dataset"  # the dataset `clipfields build` writes inside its run folder
_POINTS_CACHE = "points-{}.safetensors"
_POINTS_DIGEST = "points-{}.sha256"  # the cache file's sha256, written after it
# an exported memory (and CONFIG_FILE, MODEL_FILE, SCENE_FILE)
UPDATES_DIR = "updates"  # a run's updates (clipfields.update): one folder each, 001, 002, ...
# inside an update's folder (UpdateFolder)
UPDATE_FRAMES_DIR = "frames"  # frames handed over in memory, written as a capture
UPDATE_NEW_DIR = "new"  # the new capture's own labelled dataset
UPDATE_DATASET_DIR = "dataset"  # the merged dataset (and its observations)
UPDATE_PARTIAL_DIR = "dataset.partial"  # the merged dataset while it is written
UPDATE_RUN_DIR = "run"  # the fine-tuned run
OBSERVATIONS_FILE = "observations.safetensors"  # inside an update's dataset folder
MEMORY_FILE = "memory.json"
FEATURES_FILE = "features.safetensors"
# a dataset folder (and SCENE_FILE)
META_FILE = "meta.json"
PROGRESS_FILE = "progress.json"
EMBEDDINGS_FILE = "embeddings.safetensors"
POINTS_DIR = "points"
PARTS_DIR = "parts"


def check_version(cfg: dict, path: Path) -> None:
    """:class:`RunError` unless ``cfg`` (read from ``path``) is an object of this run format."""
    if not isinstance(cfg, dict):
        raise RunError(f"{path}: corrupt (the top level is not a JSON object)")
    v = cfg.get("run_version")
    if v != RUN_VERSION:
        raise RunError(
            f"{path}: run format version {v!r}, this clipfields reads {RUN_VERSION}; "
            "retrain with `clipfields train`"
        )


def read_run_config(run_dir: str | Path) -> dict:
    """``config.json`` of a run folder, version-checked (raises :class:`RunError`)."""
    path = Path(run_dir) / CONFIG_FILE
    cfg = read_json(path)
    check_version(cfg, path)
    return cfg


def check_run_state(run_dir: str | Path) -> None:
    """:class:`RunError` naming a run's ``state.json`` when it has one that does not parse
    (:func:`read_json`): the sha256 it records verifies the weights, so a damaged record is
    not silently skipped. Training recovers it from the checkpoint (``resume=True``)."""
    path = Path(run_dir) / STATE_FILE
    if os.path.lexists(path):
        read_json(path)


def is_temp_name(name: str) -> bool:
    """A temp file of an interrupted atomic write: ours (``.NAME.XXXX.tmp``) or safetensors'
    own (``.tmpXXXXXX``)."""
    return (name.startswith(".") and name.endswith(".tmp")) or name.startswith(".tmp")


def is_unstarted(run_dir: str | Path) -> bool:
    """True if ``run_dir`` holds only the config of a run that never saved a checkpoint."""
    try:
        return read_json(Path(run_dir) / CONFIG_FILE).get("step", 0) == 0
    except ClipFieldsError:
        return False


def never_checkpointed(run_dir: str | Path) -> bool:
    """True for a run folder whose training started but never wrote a checkpoint."""
    run = RunFolder(run_dir)
    return (
        run.config.is_file()
        and not run.state.exists()
        and not run.optimizer.exists()
        and is_unstarted(run.path)
    )


@dataclass(frozen=True)
class _Folder:
    path: Path

    def __post_init__(self):
        object.__setattr__(self, "path", Path(self.path))

    def __truediv__(self, name: str) -> Path:
        return self.path / name


class RunFolder(_Folder):
    """A run folder (``clipfields train``): its files' paths and what is read of its JSON."""

    model = property(lambda self: self.path / MODEL_FILE)
    optimizer = property(lambda self: self.path / OPTIM_FILE)
    state = property(lambda self: self.path / STATE_FILE)
    config = property(lambda self: self.path / CONFIG_FILE)
    scene = property(lambda self: self.path / SCENE_FILE)
    cache_dir = property(lambda self: self.path / CACHE_DIR)
    dataset_dir = property(lambda self: self.path / DATASET_DIR)

    def is_run(self) -> bool:
        """Whether it holds a run's ``config.json`` (a run, or one stopped before its first
        checkpoint)."""
        return self.config.is_file()

    def has_checkpoint(self) -> bool:
        """Whether a checkpoint was written (or committed just before a kill)."""
        return self.state.exists() or self.optimizer.exists()

    def points_cache(self, key: str) -> Path:
        """The cached feature store of this run for cache key ``key``."""
        return self.cache_dir / _POINTS_CACHE.format(key)

    def points_digest(self, key: str) -> Path:
        """The sha256 of :meth:`points_cache` ``key``, written after it (the cache decides
        answers: a changed byte makes it be computed again)."""
        return self.cache_dir / _POINTS_DIGEST.format(key)

    def points_caches(self) -> list[Path]:
        """Every cached feature store in ``cache/`` (of any key), with their digests."""
        return sorted([*self.cache_dir.glob(_POINTS_CACHE.format("*")),
                       *self.cache_dir.glob(_POINTS_DIGEST.format("*"))])  # fmt: skip

    def checkpoint_step(self) -> int | None:
        """The step of the last checkpoint (``state.json``), None when there is no readable
        record."""
        try:
            return read_json(self.state)["step"]
        except (RunError, KeyError, TypeError):
            return None

    def update(self, k: int) -> UpdateFolder:
        """The folder of this run's ``k``-th update (``k >= 1``): its datasets and its run."""
        return UpdateFolder(self.path / UPDATES_DIR / f"{int(k):03d}")

    def update_dir(self, k: int) -> Path:
        """The path of :meth:`update` ``k``."""
        return self.update(k).path

    def updates(self) -> list[int]:
        """The numbers of the updates begun in this run (finished or not), ascending."""
        d = self.path / UPDATES_DIR
        if not d.is_dir():
            return []
        return sorted(int(p.name) for p in d.iterdir() if p.name.isdigit() and p.is_dir())

    def update_run(self, k: int) -> RunFolder:
        """The run of update ``k`` (:attr:`UpdateFolder.run`)."""
        return self.update(k).run

    def is_finished(self) -> bool:
        """Whether the run's ``config.json`` says it finished (False when unreadable)."""
        try:
            return read_json(self.config).get("finished") is True
        except (RunError, AttributeError):
            return False

    def current(self) -> RunFolder:
        """What a memory of this run opens: the run of its newest finished update, else the run
        itself (an update still running or killed leaves the previous one current)."""
        for k in reversed(self.updates()):
            run = self.update_run(k)
            if run.is_finished():
                return run
        return self

    def record_scene(self) -> None:
        """Record the sha256 of the run's current ``scene.safetensors`` in ``state.json``
        (atomically), after the scene was replaced on purpose (the same field over another
        cloud of the same place); loading verifies the scene against this record."""
        state = read_json(self.state)
        if not isinstance(state, dict) or not isinstance(state.get("sha256"), dict):
            raise RunError(f"{self.state}: no checksum record to update")
        state["sha256"][SCENE_FILE] = sha256_file(self.scene)
        atomic_write_json(self.state, state)

    def recorded_sha256(self, name: str = MODEL_FILE) -> str | None:
        """The sha256 ``state.json`` recorded for file ``name`` when it was saved (None: no
        readable record)."""
        try:
            want = read_json(self.state)["sha256"][name]
        except (RunError, KeyError, TypeError):
            return None
        return want if isinstance(want, str) else None


class UpdateFolder(_Folder):
    """One update of a run (:mod:`clipfields.update`, ``RUN/updates/NNN``): the frames it was
    handed (when they came in memory, written as a capture), the new capture's labelled
    dataset, the merged dataset (written as :attr:`partial`, then renamed) and the fine-tuned
    run."""

    frames = property(lambda self: self.path / UPDATE_FRAMES_DIR)
    new = property(lambda self: DatasetFolder(self.path / UPDATE_NEW_DIR))
    dataset = property(lambda self: DatasetFolder(self.path / UPDATE_DATASET_DIR))
    partial = property(lambda self: DatasetFolder(self.path / UPDATE_PARTIAL_DIR))
    run = property(lambda self: RunFolder(self.path / UPDATE_RUN_DIR))


class MemoryFolder(_Folder):
    """An exported memory (``clipfields export``): its files' paths."""

    manifest = property(lambda self: self.path / MEMORY_FILE)
    features = property(lambda self: self.path / FEATURES_FILE)
    model = property(lambda self: self.path / MODEL_FILE)
    config = property(lambda self: self.path / CONFIG_FILE)
    scene = property(lambda self: self.path / SCENE_FILE)
    #: The files ``memory.json`` lists (size and sha256), in its order.
    FILES = (CONFIG_FILE, MODEL_FILE, SCENE_FILE, FEATURES_FILE)


class DatasetFolder(_Folder):
    """A dataset folder (``clipfields label``): its files' paths, and their names relative to
    it (as ``meta.json`` and ``progress.json`` record them: the upper-case names)."""

    META, PROGRESS, EMBEDDINGS, SCENE = META_FILE, PROGRESS_FILE, EMBEDDINGS_FILE, SCENE_FILE
    POINTS, PARTS = POINTS_DIR, PARTS_DIR
    meta = property(lambda self: self.path / META_FILE)
    progress = property(lambda self: self.path / PROGRESS_FILE)
    embeddings = property(lambda self: self.path / EMBEDDINGS_FILE)
    scene = property(lambda self: self.path / SCENE_FILE)
    points_dir = property(lambda self: self.path / POINTS_DIR)
    parts_dir = property(lambda self: self.path / PARTS_DIR)

    @staticmethod
    def shard_name(k: int) -> str:
        """Point shard ``k``, relative to the folder."""
        return f"{POINTS_DIR}/shard-{k:05d}.safetensors"

    @staticmethod
    def scene_part_name(k: int) -> str:
        """Chunk ``k``'s scene voxel sums while building, relative to the folder."""
        return f"{PARTS_DIR}/scene-{k:05d}.safetensors"

    @staticmethod
    def views_part_name(k: int) -> str:
        """Chunk ``k``'s view embeddings while building, relative to the folder."""
        return f"{PARTS_DIR}/views-{k:05d}.safetensors"

    def shard(self, k: int) -> Path:
        return self.path / self.shard_name(k)

    def scene_part(self, k: int) -> Path:
        return self.path / self.scene_part_name(k)

    def views_part(self, k: int) -> Path:
        return self.path / self.views_part_name(k)

    def is_dataset(self) -> bool:
        """Whether it holds a finished (``meta.json``) or unfinished (``progress.json``) build."""
        return self.meta.exists() or self.progress.exists()

    def saved_chunks(self) -> list[dict] | None:
        """The finished chunks an unfinished build recorded in ``progress.json`` (each with
        its ``frames`` ``[first, last]``), None when there is no readable ledger."""
        try:
            return read_json(self.progress).get("chunks") or []
        except (ClipFieldsError, AttributeError):
            return None

    observations = property(lambda self: self.path / OBSERVATIONS_FILE)

    def read_meta(self) -> dict:
        """``meta.json`` (depth-limited :func:`read_json`), or ``{}`` when it is missing or
        unreadable (for advice only: :func:`clipfields.dataset.load_dataset` checks it)."""
        try:
            meta = read_json(self.meta)
        except RunError:
            return {}
        return meta if isinstance(meta, dict) else {}
