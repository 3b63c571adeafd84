"""A run folder's feature store, cached in ``cache/points-<key>.safetensors`` and keyed to the
sha256 of its weights and scene and to the :class:`~clipfields.store.StoreConfig`
(:func:`run_store`); the weights checked against the sha256 ``state.json`` recorded.
"""

from __future__ import annotations

from pathlib import Path

from clipfields.errors import RunError
from clipfields.files import sha256_file
from clipfields.runs._folders import MODEL_FILE, SCENE_FILE, STATE_FILE, RunFolder
from clipfields.runs._weights import load_field
from clipfields.store import FeatureStore, StoreConfig, cached_store, read_scene


def _verify_checksum(run: RunFolder, name: str, sha: str) -> None:
    """Refuse the run's file ``name`` (the weights, the scene copy) whose sha256 ``sha``
    differs from the one ``state.json`` recorded when it was saved: a bit flip or a partly
    replaced file still parses as safetensors. No (readable) record, as in runs saved before the
    scene's was recorded: nothing to verify against (load and export refuse a corrupt
    ``state.json`` before this: :func:`~clipfields.runs.check_run_state`)."""
    want = run.recorded_sha256(name)
    if want is not None and want != sha:
        raise RunError(
            f"{run.path / name}: sha256 does not match the one recorded in {STATE_FILE} (the "
            "file was modified or only partly written); not loading it"
        )


def run_store(
    run_dir, config: StoreConfig | None = None, backend: str = "auto", progress: bool = True
) -> tuple[FeatureStore, object | None]:
    """The feature store of a run folder: its valid cache, or computed now (in chunks) and
    cached in ``cache/points-<key>.safetensors`` (stale caches removed).

    Returns:
        ``(store, field)``: the store (memory-mapped) and the field when it had to be loaded
        to compute the store, else None. A read-only run folder gets its store in a temporary
        file, unlinked once mapped.

    Raises:
        RunError: not a run, corrupt weights (checked against ``state.json``), no scene.
    """
    run = RunFolder(Path(run_dir))
    config = config or StoreConfig()
    config.check()
    if not run.model.is_file():
        raise RunError(f"{run.model}: missing (the run has no saved weights)")
    xyz, _ = read_scene(run.scene)
    m_sha, s_sha = sha256_file(run.model), sha256_file(run.scene)
    _verify_checksum(run, MODEL_FILE, m_sha)
    _verify_checksum(run, SCENE_FILE, s_sha)
    key = f"{m_sha[:16]}-{s_sha[:8]}-{config.key()}"
    return cached_store(
        run.points_cache(key),
        xyz,
        {"model_sha256": m_sha, "scene_sha256": s_sha},
        lambda: load_field(run.path, backend=backend)[0],
        config,
        stale=run.points_caches(),
        digest=run.points_digest(key),
        progress=progress,
    )
