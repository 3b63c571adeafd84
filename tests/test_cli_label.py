"""``clipfields label`` on the real APC scene (real all-mpnet-base-v2 text encoder, CLIP off)."""

import json

import numpy as np
import pytest

from clipfields.cli import main
from clipfields.dataset import BuildConfig, build_dataset, load_dataset
from clipfields.encoders import TextEncoder

OBJECTS = {
    "creativity_chenille_stems",
    "i_am_a_bunny_book",
    "kleenex_tissue_box",
    "laugh_out_loud_joke_book",
}


@pytest.fixture(scope="module")
def mpnet():
    return TextEncoder("mpnet")


@pytest.mark.slow
def test_cli_apc_gt_three_frames(apc_path, tmp_path, capsys, mpnet):
    out = tmp_path / "k3"
    rc = main(["label", str(apc_path), "--labels", "gt", "--num-labelled", "3", "--seed", "0",
               "--clip", "none", "-o", str(out)])  # fmt: skip
    text = capsys.readouterr().out
    print(text)
    assert rc == 0
    assert "frames: 15  labelled frames: 3" in text and "time (s):" in text
    ds = load_dataset(out)
    assert set(ds.vocabulary) == OBJECTS | {"background"}  # the shelf: background
    assert ds.text_embeddings.shape == (5, 768) and ds.meta["text_encoder"]["dim"] == 768
    assert len(np.unique(ds.points["frame"])) == 3 and len(ds.meta["label_frames"]) == 3
    for name in OBJECTS:
        assert f"{name}" in text
    assert ds.meta["clip"] is None and ds.meta["visual_disabled_reason"]
    # the text embedding rows follow the vocabulary: tissue box ~ "kleenex tissues"
    q = mpnet.encode(["a box of kleenex tissues"])[0]
    assert ds.vocabulary[int(np.argmax(ds.text_embeddings @ q))] == "kleenex_tissue_box"


def test_apc_gt_all_frames_and_fcn_scores(apc_path, tmp_path, mpnet):
    gt = build_dataset(apc_path, tmp_path / "gt",
                       BuildConfig(labels="gt", clip="none", voxel_size=0.005),  # a shelf bin
                       text_encoder=mpnet, progress=False)  # fmt: skip
    sc = build_dataset(apc_path, tmp_path / "sc", BuildConfig(labels="scores", clip="none"),
                       text_encoder=mpnet, progress=False)  # fmt: skip
    print("gt, all frames:", json.dumps(gt.summary["labels"]))
    print("FCN scores:", json.dumps(sc.summary["labels"]))
    for r in (gt, sc):
        assert r.summary["frames"] == 15 and r.summary["labelled_frames"] == 15
        assert set(r.summary["labels"]) == OBJECTS | {"background"}  # the shelf: background
        assert all(v > 1000 for v in r.summary["labels"].values())
        # most pixels with depth are shelf
        assert r.summary["labels"]["background"] > max(
            v for k, v in r.summary["labels"].items() if k != "background"
        )
    g, s = load_dataset(gt.path), load_dataset(sc.path)
    assert g.meta["background"] == s.meta["background"] == "background"
    np.testing.assert_array_equal(g.points["confidence"], 1.0)
    thr = sc.summary and load_dataset(sc.path).meta["source"]["thresholds"]
    for i, name in enumerate(s.vocabulary):
        c = s.points["confidence"][s.points["label"] == i]
        if name == "background":  # 1 - the largest map value, which is below its threshold
            assert c.min() >= 1.0 - max(thr.values()) - 1e-6 and c.max() <= 1.0
            continue
        assert c.min() > thr[name] and c.max() <= 1.0  # from the map, above the threshold
    # the FCN's object points lie near the ground truth's for the same object (centroids)
    for name in OBJECTS:
        cg = g.points["xyz"][g.points["label"] == g.vocabulary.index(name)].mean(0)
        cs = s.points["xyz"][s.points["label"] == s.vocabulary.index(name)].mean(0)
        assert np.linalg.norm(cg - cs) < 0.1, name
    assert g.scene_xyz.shape[0] > 10_000


def test_cli_user_errors_exit_2(apc_path, tmp_path, capsys):
    v = tmp_path / "vocab.txt"
    v.write_text("\n# nothing\n")
    rc = main(["label", str(apc_path), "--labels", "gt", "--vocab", str(v), "-o",
               str(tmp_path / "o")])  # fmt: skip
    err = capsys.readouterr().err
    assert rc == 2 and f"error: {v}: the vocabulary is empty" in err and "Traceback" not in err
    rc = main(["label", str(apc_path), "--labels", "gt", "--label-frames", "0,99", "--clip",
               "none", "--text-encoder", "minilm", "-o", str(tmp_path / "o2")])  # fmt: skip
    err = capsys.readouterr().err
    assert rc == 2 and "--label-frames [99] are not frames" in err
    rc = main(["label", str(apc_path), "--labels", "labelme:" + str(tmp_path / "none"),
               "-o", str(tmp_path / "o3")])  # fmt: skip
    assert rc == 2 and "LabelMe folder not found" in capsys.readouterr().err
