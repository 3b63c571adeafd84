"""Everything-else classes: the ground truth's id 0, the pixels no score map or detection
claims, kept under a (renamable) background name; structural classes stay."""

from __future__ import annotations

import types

import numpy as np
import pytest

from clipfields.errors import ClipFieldsError
from clipfields.labels import make_source
from clipfields.labels.detectors import background_confidence
from labels.synth import H, W, make_frame


def _cap(**kw):
    base = dict(label_names=[], score_names=[], score_thresholds={}, path="cap")
    base.update(kw)
    return types.SimpleNamespace(**base)


def _sem():
    sem = np.zeros((H, W), np.int32)
    sem[10:20, 10:20] = 1
    return sem


def test_gt_keeps_id_0_as_background_and_renames_it():
    f = make_frame(0)
    f.labels = {"semantic": _sem()}
    cap = _cap(label_names=["background", "cup"])
    out = {i.label: i for i in make_source("gt", cap)(f)}
    assert set(out) == {"background", "cup"}
    assert out["background"].mask.sum() == H * W - 100 and out["background"].confidence == 1.0
    assert not (out["background"].mask & out["cup"].mask).any()
    assert out["background"].instance_id is None
    shelf = {i.label for i in make_source("gt", cap, background="shelf")(f)}
    assert shelf == {"shelf", "cup"}
    none = [i.label for i in make_source("gt", cap, background=None)(f)]
    assert none == ["cup"]
    # with --vocab, the background is allowed without being listed
    assert {i.label for i in make_source("gt", cap, vocabulary=["cup"])(f)} == {"background", "cup"}


def test_gt_structural_classes_stay_and_unnamed_id_0_is_unlabelled():
    # ScanNet-like: id 0 has no name ("unannotated"), wall and floor are ordinary classes.
    f = make_frame(0)
    sem = np.zeros((H, W), np.int32)
    sem[:10] = 1
    sem[-10:] = 2
    f.labels = {"semantic": sem}
    src = make_source("gt", _cap(label_names=["", "wall", "floor"]))
    assert src.background is None
    assert sorted(i.label for i in src(f)) == ["floor", "wall"]


def test_background_name_must_not_be_empty():
    with pytest.raises(ClipFieldsError, match="BuildConfig.background"):
        make_source("gt", _cap(label_names=["background", "cup"]), background="  ")


def test_score_maps_leave_unclaimed_pixels_to_background_with_1_minus_max():
    f = make_frame(1)
    s = np.full((2, H, W), 0.1, np.float32)
    s[0, 5:10, 5:10] = 0.9
    s[1, 30:32, 30:32] = 0.4  # below its threshold: background, confidence 0.6
    f.labels = {"scores": s}
    cap = _cap(score_names=["a", "b"], score_thresholds={"a": 0.5, "b": 0.5})
    out = {i.label: i for i in make_source("scores", cap)(f)}
    assert set(out) == {"a", "background"}
    bg = out["background"]
    assert bg.mask.sum() == H * W - 25 and not bg.mask[5:10, 5:10].any()
    assert bg.confidence[30, 30] == pytest.approx(0.6) and bg.confidence[0, 0] == pytest.approx(0.9)
    assert "background" not in {i.label for i in make_source("scores", cap, background=None)(f)}


def test_background_confidence_of_detections():
    boxes = np.array([[0, 0, 10, 10], [5, 5, 20, 20]], float)
    conf = background_confidence((30, 30), boxes, np.array([0.9, 0.4]), threshold=0.1)
    assert conf.shape == (30, 30) and conf.dtype == np.float32
    assert conf[2, 2] == pytest.approx(0.1)  # inside the 0.9 box only
    assert conf[7, 7] == pytest.approx(0.1)  # both boxes: the best score counts
    assert conf[15, 15] == pytest.approx(0.6)  # the 0.4 box only
    assert conf[25, 25] == pytest.approx(0.9)  # no box: 1 - threshold


def test_cli_background_option_reaches_the_build_config(capsys):
    from clipfields.cli import build_parser, main
    from clipfields.commands.label import config_from_args

    for cmd in ("label", "build"):
        p = build_parser()
        base = [cmd, "cap", "--labels", "gt", "-o", "out"]
        assert config_from_args(p.parse_args(base)).background == "background"
        assert config_from_args(p.parse_args([*base, "--background", "shelf"])).background == (
            "shelf"
        )
        assert config_from_args(p.parse_args([*base, "--no-background"])).background is None
    assert main(["label", "cap", "--labels", "gt", "-o", "out", "--background", " "]) == 2
    assert "error: --background needs a non-empty name" in capsys.readouterr().err
