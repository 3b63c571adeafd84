import json
import types
import warnings

import numpy as np
import pytest

from clipfields.errors import CaptureError, ClipFieldsError
from clipfields.labels import LabelInstance, LabelWarning, check_instance, make_source
from clipfields.labels.boxes import depth_box_mask
from clipfields.labels.labelme import LabelMeSource
from clipfields.labels.vocab import SCANNET200, load_vocabulary
from labels.synth import H, W, make_frame


def _cap(**kw):
    base = dict(label_names=[], score_names=[], score_thresholds={}, path="cap")
    base.update(kw)
    return types.SimpleNamespace(**base)


def test_gt_source_splits_semantic_and_instance():
    f = make_frame(0)
    sem = np.zeros((H, W), np.int32)
    sem[10:20, 10:20] = 1
    sem[30:40, 30:40] = 2
    inst = np.zeros((H, W), np.int32)
    inst[10:20, 10:15] = 7
    inst[10:20, 15:20] = 8
    f.labels = {"semantic": sem, "instance": inst}
    src = make_source("gt", _cap(label_names=["background", "cup", "plate"]))
    out = src(f)
    got = sorted((i.label, i.instance_id, int(i.mask.sum())) for i in out)
    assert got == [("background", None, H * W - 200), ("cup", 7, 50), ("cup", 8, 50),
                   ("plate", None, 100)]  # fmt: skip


def test_gt_unknown_ids_and_vocab_are_errors():
    f = make_frame(3)
    f.labels = {"semantic": np.full((H, W), 5, np.int32)}
    src = make_source("gt", _cap(label_names=["background", "cup"]))
    with pytest.raises(CaptureError, match=r"f3: frame 3: label ids \[5\] are unknown"):
        src(f)
    f.labels = {"semantic": np.ones((H, W), np.int32)}
    src = make_source("gt", _cap(label_names=["background", "cup"]), vocabulary=["plate"])
    with pytest.raises(CaptureError, match="'cup' is not in the vocabulary"):
        src(f)


def test_gt_needs_label_names_and_labels():
    with pytest.raises(CaptureError, match="no ground-truth label names"):
        make_source("gt", _cap())
    src = make_source("gt", _cap(label_names=["background", "cup"]))
    with pytest.raises(CaptureError, match="frame 0: no ground-truth label image"):
        src(make_frame(0))


def test_scores_source_thresholds_and_confidence_map():
    f = make_frame(1)
    s = np.zeros((2, H, W), np.float32)
    s[0, 5:10, 5:10] = 0.9
    s[0, 20:22, 20:22] = 0.3  # below 0.5
    s[1, 0, 0] = np.nan
    f.labels = {"scores": s}
    src = make_source("scores", _cap(score_names=["a", "b"], score_thresholds={"a": 0.5}))
    with pytest.warns(LabelWarning) as rec:
        out = src(f)
    msgs = " | ".join(str(r.message) for r in rec)
    assert "no threshold for class 'b'" in msgs and "1 NaN/inf confidence pixels" in msgs
    assert [i.label for i in out] == ["a", "background"]
    assert out[0].mask.sum() == 25
    assert out[0].confidence[5, 5] == pytest.approx(0.9)


def test_check_instance_errors_and_warnings():
    f = make_frame(2)
    with pytest.raises(CaptureError, match=r"f2: frame 2: label 'x': mask has size \(3, 3\)"):
        check_instance(LabelInstance("x", mask=np.ones((3, 3), bool)), f)
    with pytest.raises(CaptureError, match="confidence must be a finite number"):
        check_instance(LabelInstance("x", mask=np.ones((H, W), bool), confidence=np.nan), f)
    with pytest.warns(LabelWarning, match="frame 2: label 'x': empty mask, skipped"):
        assert check_instance(LabelInstance("x", mask=np.zeros((H, W), bool)), f) is None
    conf = np.full((H, W), 0.5, np.float32)
    conf[0, 0] = np.nan
    with pytest.warns(LabelWarning, match="1 NaN/inf confidence pixels dropped"):
        inst = check_instance(LabelInstance("x", mask=np.ones((H, W), bool), confidence=conf), f)
    assert not inst.mask[0, 0] and inst.mask.sum() == H * W - 1
    with pytest.warns(LabelWarning, match="box lies outside"):
        assert check_instance(LabelInstance("x", box=[100, 100, 120, 120]), f) is None


def test_depth_box_mask_keeps_foreground():
    d = np.full((H, W), 2.0, np.float32)
    d[10:30, 10:30] = 1.0
    m = depth_box_mask(d, [5, 5, 35, 35])  # box larger than the object: background inside
    assert m[10:30, 10:30].all()
    assert m.sum() == 400
    assert not depth_box_mask(np.zeros((H, W), np.float32), [0, 0, 10, 10]).any()


def _labelme(path, shapes, w=W, h=H):
    path.write_text(json.dumps({"imageWidth": w, "imageHeight": h, "shapes": shapes}))


def test_labelme_polygons(tmp_path):
    _labelme(
        tmp_path / "frame-000001.json",
        [
            {"label": "cup", "points": [[10, 10], [20, 10], [20, 20], [10, 20]], "group_id": 4},
            {"label": "plate", "points": [[30, 5], [40, 15]], "shape_type": "rectangle"},
            {"label": "edge", "points": [[0, 0], [5, 5]], "shape_type": "line"},
        ],
    )
    src = LabelMeSource(tmp_path)
    assert src.frames == [1]
    assert src(make_frame(0)) == []
    with pytest.warns(LabelWarning, match="shape 2 .*no area"):
        out = src(make_frame(1))
    assert [(i.label, i.instance_id) for i in out] == [("cup", 4), ("plate", None)]
    assert out[0].mask[15, 15] and not out[0].mask[25, 25]
    assert out[1].mask.sum() == 11 * 11


def test_labelme_bad_files(tmp_path):
    (tmp_path / "frame-000000.json").write_text("{not json")
    with pytest.raises(ClipFieldsError, match="frame-000000.json: malformed LabelMe JSON"):
        LabelMeSource(tmp_path)(make_frame(0))
    _labelme(tmp_path / "frame-000000.json", [], w=640, h=480)
    with pytest.raises(
        CaptureError, match=r"frame-000000.json: frame 0: annotation is for a 640x480"
    ):
        LabelMeSource(tmp_path)(make_frame(0))
    _labelme(tmp_path / "frame-000000.json", [{"label": "cup", "points": "x"}])
    with pytest.raises(CaptureError, match="points are not"):
        LabelMeSource(tmp_path)(make_frame(0))
    _labelme(tmp_path / "frame-000000.json", [{"label": "cup", "points": [[1, 1], [5, 1], [5, 5]]}])
    with pytest.raises(CaptureError, match="'cup' is not in the vocabulary"):
        LabelMeSource(tmp_path, vocabulary=["plate"])(make_frame(0))


def test_vocabulary_loading(tmp_path):
    assert len(SCANNET200) == 200 and len(set(SCANNET200)) == 200
    assert load_vocabulary("cup, plate,cup") == ["cup", "plate"]
    p = tmp_path / "v.txt"
    p.write_text("# comment\n\nmug\nbowl  # soup\n")
    assert load_vocabulary(str(p)) == ["mug", "bowl"]
    p.write_text("# only comments\n\n")
    with pytest.raises(ClipFieldsError, match=r"v.txt: the vocabulary is empty"):
        load_vocabulary(str(p))
    with pytest.raises(ClipFieldsError, match="vocabulary file not found"):
        load_vocabulary(str(tmp_path / "missing.txt"))


def test_detic_missing_is_clear():
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        with pytest.raises(ClipFieldsError, match="Detic is not installed"):
            make_source("detic")


def test_unknown_source():
    with pytest.raises(ClipFieldsError, match="unknown label source 'foo'"):
        make_source("foo")
