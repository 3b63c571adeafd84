"""The dataset-build benchmark on the real APC scene: structure and sanity (no timing
thresholds), and the random CLIP it times at real size."""

import json

import numpy as np
import pytest

from benchmarks import dataset as bench
from benchmarks.models import random_clip

APC_OBJECTS = {
    "creativity_chenille_stems",
    "i_am_a_bunny_book",
    "kleenex_tissue_box",
    "laugh_out_loud_joke_book",
}
ENTRY_KEYS = {
    "scene",
    "config",
    "frames",
    "points",
    "scene_points",
    "labels",
    "seconds",
    "builder_seconds",
    "builder_frames_per_s",
    "build_cpu_seconds",
    "load_average_1min",
    "peak_rss_mb",
    "views",
    "model_ms_per_frame",
    "model_load_seconds",
}


def _check_entry(r: dict):
    assert ENTRY_KEYS <= set(r), ENTRY_KEYS - set(r)
    t = r["seconds"]
    assert set(t) == {"model_load", "decode", "model", "unproject_write", "text_encoder", "total"}
    assert r["frames"] == 15 and r["scene"] == "apc-shelf-scene-0000"
    assert r["points"] > 0 and r["scene_points"] > 0
    assert set(r["labels"]) <= APC_OBJECTS | {"background"}
    assert sum(r["labels"].values()) == r["points"]
    assert r["peak_rss_mb"] > 0 and r["load_average_1min"] >= 0
    # The published formulas, from the stage times.
    own = t["total"] - t["model_load"] - t["model"] - t["text_encoder"]
    assert own > 0 and r["builder_seconds"] == pytest.approx(own, abs=2e-3)
    assert r["builder_frames_per_s"] == pytest.approx(15 / own, rel=0.02, abs=0.1)
    model_ms = 1e3 * (t["model"] + t["text_encoder"]) / 15
    assert r["model_ms_per_frame"] == pytest.approx(model_ms, abs=0.01)
    assert r["model_load_seconds"] == t["model_load"] > 0
    assert t["text_encoder"] > 0  # mpnet encodes the vocabulary
    assert r["config"]["text_encoder"] == "mpnet" and r["config"]["stride"] == 1


@pytest.fixture(scope="module")
def apc_quick(bench_quick, bench_quick_result):
    """The APC builds of the dataset part of the shared ``benchmarks.runner --quick`` run
    (tests/conftest.py: ``bench.run_apc(True, ...)`` in a child) and that run's folder."""
    return bench_quick_result["parts"]["dataset"]["apc"], bench_quick[1]


@pytest.mark.slow  # reads the shared `benchmarks.runner --quick` run
def test_apc_quick_structure(apc_quick):
    res, tmp = apc_quick
    assert set(res) == {"gt", "scores", "gt_clip"}
    for r in res.values():
        _check_entry(r)
    json.dumps(res)  # the runner writes it as JSON
    gt, scores, clip = res["gt"], res["scores"], res["gt_clip"]
    # No model without CLIP: ground-truth masks and FCN maps are read, not inferred.
    for r in (gt, scores):
        assert r["seconds"]["model"] == 0 and r["views"] == 0 and r["config"]["clip"] == "none"
    assert set(gt["labels"]) == APC_OBJECTS | {"background"}  # the shelf is kept (issue 14)
    assert scores["config"]["labels"] == "scores" and gt["config"]["labels"] == "gt"
    # CLIP: one view per frame plus one region crop per object seen (and one for the
    # background), all timed as model time.
    assert 15 < clip["views"] <= 15 + 15 * (len(APC_OBJECTS) + 1)  # + the background region
    assert clip["seconds"]["model"] > 0 and clip["model_ms_per_frame"] > 0
    assert clip["model_ms_per_frame"] > 1e3 * clip["seconds"]["text_encoder"] / 15
    # CLIP does not change which points are kept (same seed, same masks).
    assert clip["points"] == gt["points"] and clip["labels"] == gt["labels"]
    # The random CLIP says what it is, and its temp folder is gone.
    c = clip["clip"]
    assert c["weights"] == "random" and c["size"] == "tiny" and "random" in c["note"]
    assert "tiny" in c["note"] and "NOT representative" in c["note"]
    assert "random tiny" in clip["config"]["clip"]
    assert not (tmp / "random-clip").exists()


@pytest.mark.slow
def test_random_clip_is_vit_b32_at_real_size(tmp_path):
    """The real-size random CLIP has openai/clip-vit-base-patch32's architecture (151,277,313
    parameters) and preprocessing (224 px resize and centre crop), and loads as a ClipEncoder."""
    from clipfields.encoders import ClipEncoder

    info = random_clip(tmp_path / "clip", "vit-b/32")
    assert info["weights"] == "random" and "random weights" in info["note"]
    assert info["parameters"] == 151_277_313
    cfg = json.loads((tmp_path / "clip" / "config.json").read_text())
    v, t = cfg["vision_config"], cfg["text_config"]
    assert (v["image_size"], v["patch_size"], v["hidden_size"], v["num_hidden_layers"]) == (
        224,
        32,
        768,
        12,
    )
    assert (t["hidden_size"], t["num_hidden_layers"], t["vocab_size"]) == (512, 12, 49408)
    assert cfg["projection_dim"] == 512
    pp = json.loads((tmp_path / "clip" / "processor_config.json").read_text())["image_processor"]
    assert pp["crop_size"] == {"height": 224, "width": 224} and pp["size"]["shortest_edge"] == 224
    enc = ClipEncoder(str(tmp_path / "clip"))
    img = np.random.default_rng(0).integers(0, 256, (480, 640, 3), dtype=np.uint8)
    e = enc.encode_images([img])
    assert enc.dim == 512 and e.shape == (1, 512) and np.isfinite(e).all()
    assert enc.encode_text(["kleenex tissue box"]).shape == (1, 512)


@pytest.mark.slow
def test_quick_main_prints_both_scenes(bench_quick_result, monkeypatch, capsys):
    """The whole quick part (the shared ``benchmarks.runner --quick`` run's, tests/conftest.py,
    handed to main() instead of running it again): the kitchen numbers stay at the top level
    (published keys), the APC builds under ``apc``; main() prints a line per build."""
    part = {k: v for k, v in bench_quick_result["parts"]["dataset"].items() if k != "part_wall_s"}
    monkeypatch.setattr(bench, "run", lambda quick: part if quick else pytest.fail("not quick"))
    assert bench.main(["--quick"]) == 0
    out = capsys.readouterr().out
    res = json.loads(out[: out.index("\n}\n") + 2])
    for k in ("frames", "points", "builder_frames_per_s", "peak_rss_mb", "seconds"):
        assert k in res
    assert res["frames"] == 100 and res["points"] > 0 and res["seconds"]["model"] == 0
    assert res["target_frames_per_s"] == 50 and res["model_ms_per_frame"] >= 0
    assert set(res["apc"]) == {"gt", "scores", "gt_clip"}
    for label in ("kitchen", "APC gt (mpnet)", "APC scores", "APC gt + CLIP tiny"):
        assert label in out
