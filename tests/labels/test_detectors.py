"""Detector, SAM and CLIP code paths end to end with tiny random-config models (saved to tmp,
loaded through the same ``from_pretrained`` code as real weights)."""

import warnings
from pathlib import Path

import numpy as np
import pytest

from clipfields.dataset import BuildConfig, build_dataset, load_dataset
from clipfields.encoders import ClipEncoder, TextEncoder
from clipfields.labels import make_source
from labels.synth import make_frame, write_capture
from labels.tiny_models import tiny_clip, tiny_grounding_dino, tiny_owl, tiny_sam

warnings.filterwarnings("ignore", message=".*torchvision.*")


@pytest.fixture(scope="module")
def models(tmp_path_factory):
    t = tmp_path_factory.mktemp("tiny")
    return {
        "owlv2": tiny_owl(t / "owlv2", v2=True),
        "owlvit": tiny_owl(t / "owlvit", v2=False),
        "grounding-dino": tiny_grounding_dino(t / "gdino"),
        "sam": tiny_sam(t / "sam"),
        "clip": tiny_clip(t / "clip"),
    }


@pytest.fixture(scope="module")
def minilm():
    return TextEncoder("minilm")


@pytest.mark.parametrize("kind", ["owlv2", "owlvit", "grounding-dino"])
def test_detector_gives_instances(models, kind):
    src = make_source(kind, vocabulary=["cup", "plate"], detector_model=str(models[kind]),
                      threshold=0.0)  # fmt: skip
    f = make_frame(0)
    out = src(f)
    bg = [i for i in out if i.label == "background"]
    out = [i for i in out if i.label != "background"]
    assert 0 < len(out) <= src.max_detections
    # the pixels no detection's mask claims are background, 1 - score where a box covers them
    claimed = np.logical_or.reduce([i.mask for i in out])
    assert not claimed.all() and len(bg) == 1  # the detections do not cover the whole frame
    assert bg[0].confidence.shape == (f.height, f.width)
    np.testing.assert_array_equal(bg[0].mask, ~claimed & (bg[0].confidence > 0))
    outside = ~claimed & (bg[0].confidence > 0)
    assert bg[0].confidence[outside].max() <= 1.0 - src.threshold + 1e-6
    for inst in out:
        assert inst.label in ("cup", "plate")
        assert inst.mask.shape == (f.height, f.width) and inst.mask.any()
        assert 0.0 <= inst.confidence <= 1.0
        b = inst.box
        assert b.shape == (4,) and 0 <= b[0] < b[2] <= f.width and 0 <= b[1] < b[3] <= f.height
    assert src.model_seconds > 0


def test_high_threshold_gives_nothing(models):
    src = make_source("owlvit", vocabulary=["cup"], detector_model=str(models["owlvit"]),
                      threshold=1.0)  # fmt: skip
    assert src(make_frame(0)) == []


def test_sam_masks_boxes(models):
    src = make_source("owlv2", vocabulary=["cup", "plate"], detector_model=str(models["owlv2"]),
                      sam=str(models["sam"]), threshold=0.0)  # fmt: skip
    out = src(make_frame(1))
    assert out and all(i.mask.shape == (48, 64) for i in out)
    assert src.describe()["masks"] == "sam"


def test_clip_encoder_shapes(models):
    c = ClipEncoder(str(models["clip"]))
    f = make_frame(0)
    v = c.encode_images([f.rgb, f.rgb])
    r = c.encode_regions(f.rgb, [[0, 0, 10, 10], [30, 20, 31, 21]])
    t = c.encode_text(["a cup", "a plate"])
    assert v.shape == (2, 24) and r.shape == (2, 24) and t.shape == (2, 24)
    for e in (v, r, t):
        assert e.dtype == np.float32
        np.testing.assert_allclose(np.linalg.norm(e, axis=1), 1.0, atol=1e-5)
    np.testing.assert_allclose(v[0], v[1], atol=1e-6)


@pytest.mark.parametrize("kind", ["owlv2", "grounding-dino"])
def test_build_with_detector_and_clip(tmp_path, models, minilm, kind):
    cap = write_capture(tmp_path / "cap", n=4)
    cfg = BuildConfig(labels=kind, vocabulary=["cup", "plate", "box"],
                      detector_model=str(models[kind]), detector_threshold=0.0,
                      clip=str(models["clip"]), frames_per_shard=2, label_frames=[0, 2])  # fmt: skip
    res = build_dataset(cap, tmp_path / "ds", cfg, text_encoder=minilm, progress=False)
    ds = load_dataset(res.path)
    assert len(ds) > 0 and set(np.unique(ds.points["frame"])) <= {0, 2}
    assert ds.vocabulary[:3] == ["cup", "plate", "box"]
    assert ds.text_embeddings.shape == (len(ds.vocabulary), 384)
    V = ds.view_embeddings.shape[0]
    assert ds.view_embeddings.shape == (V, 24) and ds.view_frame.shape == (V,)
    # 4 whole views + one region per detection in the 2 label frames
    assert V > 4 and set(ds.view_frame.tolist()) == {0, 1, 2, 3}
    assert ds.points["view"].min() >= 0 and ds.points["view"].max() < V
    # each point's region row comes from its own frame
    assert np.all(ds.view_frame[ds.points["view"]] == ds.points["frame"])
    clip = ds.meta["clip"]
    assert clip["name"] == "clip" and clip["dim"] == 24 and "visual_disabled_reason" not in ds.meta
    assert Path(clip["path"]).is_dir()  # a local CLIP folder is recorded so runs can reload it
