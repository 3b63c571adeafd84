"""The storage layer's folder objects, its readers of ``state.json`` / ``progress.json`` /
``meta.json``, :class:`RunConfig` and :func:`load_field` (one read of the weights)."""

from __future__ import annotations

import json
from dataclasses import FrozenInstanceError
from pathlib import Path

import numpy as np
import pytest

from clipfields.errors import RunError
from clipfields.runs import (
    RUN_VERSION,
    DatasetFolder,
    MemoryFolder,
    RunConfig,
    RunFolder,
    load_field,
    read_run_config,
)


def test_run_folder_paths(tmp_path):
    run = RunFolder(str(tmp_path))
    assert run.path == tmp_path and run == RunFolder(tmp_path)
    assert (run.model.name, run.optimizer.name, run.state.name, run.config.name) == (
        "model.safetensors", "optimizer.safetensors", "state.json", "config.json",
    )  # fmt: skip
    assert run.scene == tmp_path / "scene.safetensors" and run.dataset_dir == tmp_path / "dataset"
    assert run.points_cache("ab-cd") == tmp_path / "cache" / "points-ab-cd.safetensors"
    assert not run.is_run() and not run.has_checkpoint() and run.points_caches() == []
    run.cache_dir.mkdir()
    for k in ("b", "a"):
        run.points_cache(k).touch()
    (run.cache_dir / "other.safetensors").touch()
    assert run.points_caches() == [run.points_cache("a"), run.points_cache("b")]
    with pytest.raises(FrozenInstanceError):
        run.path = Path("elsewhere")


def test_state_readers(tmp_path):
    run = RunFolder(tmp_path)
    assert run.checkpoint_step() is None and run.recorded_sha256() is None  # no state.json
    run.state.write_text(json.dumps({"step": 7, "sha256": {"model.safetensors": "ab"}}))
    assert run.checkpoint_step() == 7 and run.recorded_sha256() == "ab"
    assert run.recorded_sha256("optimizer.safetensors") is None and run.has_checkpoint()
    for damaged in ("{", "[1, 2]", '{"sha256": 3}', "[" * 100 + "]" * 100):
        run.state.write_text(damaged)
        assert run.checkpoint_step() is None and run.recorded_sha256() is None


def test_memory_and_dataset_folders(tmp_path):
    mem = MemoryFolder(tmp_path)
    assert (mem.manifest.name, mem.features.name) == ("memory.json", "features.safetensors")
    assert MemoryFolder.FILES == (
        "config.json", "model.safetensors", "scene.safetensors", "features.safetensors",
    )  # fmt: skip
    ds = DatasetFolder(tmp_path)
    assert ds.shard_name(3) == "points/shard-00003.safetensors"
    assert ds.shard(3) == tmp_path / "points" / "shard-00003.safetensors"
    assert ds.scene_part(12) == tmp_path / "parts" / "scene-00012.safetensors"
    assert ds.views_part_name(0) == "parts/views-00000.safetensors"
    assert (ds.META, ds.PROGRESS, ds.EMBEDDINGS) == (
        "meta.json", "progress.json", "embeddings.safetensors",
    )  # fmt: skip
    assert not ds.is_dataset() and ds.saved_chunks() is None and ds.read_meta() == {}
    ds.progress.write_text(json.dumps({"chunks": [{"frames": [0, 9]}]}))
    assert ds.is_dataset() and ds.saved_chunks() == [{"frames": [0, 9]}]
    ds.progress.write_text("[]")  # not an object: no readable ledger
    assert ds.saved_chunks() is None
    ds.meta.write_text("{corrupt")
    assert ds.read_meta() == {}
    ds.meta.write_text('{"background": "floor"}')
    assert ds.read_meta() == {"background": "floor"}


CONFIG = {
    "clipfields_version": "0.1", "run_version": RUN_VERSION, "field": {"hidden": 16},
    "train": {"steps": 3}, "precision": "fp32", "dataset": None,
    "encoders": {"text": {"name": "t", "dim": 16}, "clip": None}, "vocabulary": ["a", "b"],
    "step": 3, "finished": True, "summary": {"loss": 0.5}, "background": None,
}  # fmt: skip


def test_run_config_round_trip_keeps_unknown_keys(tmp_path):
    rc = RunConfig.from_dict(CONFIG)
    assert rc.vocabulary == ["a", "b"] and rc.step == 3 and rc.finished
    assert rc.extra == {"summary": {"loss": 0.5}, "background": None}
    assert rc.to_dict() == CONFIG
    (tmp_path / "config.json").write_text(json.dumps(rc.to_dict()))
    assert RunConfig.read(tmp_path) == rc
    assert read_run_config(tmp_path) == CONFIG


@pytest.mark.parametrize(
    "change, match",
    [
        ({"run_version": 99}, "run format version 99"),
        ({"vocabulary": "ab"}, "'vocabulary' is str"),
        ({"vocabulary": [1]}, "not a list of label names"),
        ({"step": True}, "'step' is bool"),
        ({"field": None}, "'field' is NoneType"),
    ],
)
def test_run_config_refuses(tmp_path, change, match):
    with pytest.raises(RunError, match=match):
        RunConfig.from_dict(CONFIG | change, tmp_path / "config.json")
    cfg = {k: v for k, v in CONFIG.items() if k != "encoders"}
    with pytest.raises(RunError, match=r"config.json: malformed \(no 'encoders'\)"):
        RunConfig.from_dict(cfg)


def test_load_field_reads_the_weights_once(tmp_path, monkeypatch):
    import safetensors

    from clipfields.dataset import PointDataset, save_dataset
    from clipfields.field import FieldConfig, HashGridConfig
    from clipfields.train import TrainConfig, train

    rng = np.random.default_rng(0)
    n = 400
    xyz = rng.uniform(-1, 1, (n, 3)).astype(np.float32)
    pts = {
        "xyz": xyz, "label": (xyz[:, 0] > 0).astype(np.int32),
        "confidence": np.ones(n, np.float32), "instance": np.full(n, -1, np.int32),
        "frame": np.zeros(n, np.int32), "distance": np.ones(n, np.float32),
        "view": np.full(n, -1, np.int32), "rgb": np.zeros((n, 3), np.uint8),
    }  # fmt: skip
    emb = rng.normal(size=(2, 8)).astype(np.float32)
    ds = PointDataset(points=pts, vocabulary=["a", "b"],
                      text_embeddings=emb / np.linalg.norm(emb, axis=1, keepdims=True),
                      bounds=np.array([[-1] * 3, [1] * 3], np.float64),
                      meta={"text_encoder": {"name": "fake", "dim": 8}, "clip": None})  # fmt: skip
    save_dataset(ds, tmp_path / "ds")
    fc = FieldConfig(
        grid=HashGridConfig(levels=2, features=2, log2_table_size=8, base_resolution=4),
        hidden=8, text_dim=8, clip_dim=None, backend="torch",
    )  # fmt: skip
    cfg = TrainConfig(steps=2, batch_size=64, checkpoint_every=0, precision="fp32")
    train(tmp_path / "ds", tmp_path / "run", cfg, fc, progress=False)
    run = RunFolder(tmp_path / "run")
    opened = []
    real = safetensors.safe_open

    def counting(path, *a, **k):
        opened.append(Path(path).name)
        return real(path, *a, **k)

    monkeypatch.setattr(safetensors, "safe_open", counting)
    field, config = load_field(run.path)
    assert opened == ["model.safetensors"]
    assert config["vocabulary"] == ["a", "b"] and tuple(config["label_embeddings"].shape) == (2, 8)
    assert not field.training
    run.model.unlink()
    with pytest.raises(RunError, match="model.safetensors: missing"):
        load_field(run.path)
