"""The CLIP path end to end on the real APC scene, with a tiny random-config CLIP saved to a
temp folder: dataset view embeddings -> visual head -> visual/both queries -> localize."""

import json

import numpy as np
import pytest

import clipfields
from clipfields.cli import main
from clipfields.dataset import BuildConfig, build_dataset, load_dataset
from clipfields.field import FieldConfig, HashGridConfig
from clipfields.io import open_capture
from clipfields.train import TrainConfig, train
from labels.tiny_models import tiny_clip


@pytest.fixture(scope="module")
def clip_run(apc_path, tmp_path_factory):
    tmp = tmp_path_factory.mktemp("clip")
    clip_dir = tiny_clip(tmp / "tiny-clip")
    cfg = BuildConfig(labels="gt", label_frames=[0, 5, 10], clip=str(clip_dir))
    cfg.text_encoder = "minilm"
    res = build_dataset(apc_path, tmp / "ds", cfg, progress=False)
    ds = load_dataset(res.path)
    grid = HashGridConfig(levels=6, log2_table_size=14)
    fc = FieldConfig(grid=grid, hidden=64, text_dim=ds.text_embeddings.shape[1])
    fc.clip_dim = ds.view_embeddings.shape[1]
    tc = TrainConfig(steps=20, batch_size=2048, checkpoint_every=0)
    train(res.path, tmp / "run", tc, fc, progress=False)
    return tmp / "run", ds, clip_dir


def test_dataset_has_view_and_region_embeddings(clip_run):
    _, ds, _ = clip_run
    # One whole-view embedding per frame, plus one region crop per labelled object and one for
    # the background (3 x 5).
    assert ds.meta["clip"]["dim"] == 24 and ds.view_embeddings.shape == (15 + 15, 24)
    assert np.allclose(np.linalg.norm(ds.view_embeddings, axis=1), 1, atol=1e-5)
    assert set(np.unique(ds.view_frame)) == set(range(15))
    view = ds.points["view"]
    assert (view >= 0).all() and set(np.unique(ds.points["frame"])) == {0, 5, 10}
    # Every point's embedding row comes from the frame that saw it.
    np.testing.assert_array_equal(ds.view_frame[view], ds.points["frame"])


def test_visual_queries_and_localize_use_the_recorded_clip(clip_run, apc_path):
    run, _, _ = clip_run
    mem = clipfields.load(run, progress=False)  # finds the tiny CLIP from the run's record
    assert mem.has_visual
    lo, hi = mem.xyz.min(0), mem.xyz.max(0)
    for mode in ("visual", "both"):
        r = mem.query("tissue box", mode=mode, top_k=3)
        assert r.scores.shape == (len(mem.xyz),) and np.isfinite(r.scores).all()
        assert np.all(r.best >= lo - 1e-6) and np.all(r.best <= hi + 1e-6)
    frame = open_capture(apc_path).read(7)
    loc = mem.localize(frame.rgb, top_k=5)
    assert loc.mode == "image" and len(loc.top_k) == 5
    assert loc.scores.shape == (len(mem.xyz),)


def test_localize_cli_json(clip_run, apc_path, capsys):
    run, _, _ = clip_run
    img = apc_path / "frame-000007.color.png"
    assert main(["localize", str(run), str(img), "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["mode"] == "image" and len(out["best"]) == 3
