"""Metrics on hand-made cases with known answers, and COCO AP against pycocotools."""

from __future__ import annotations

import numpy as np
import pytest

from clipfields.eval import metrics as M


def test_iou_hand_case():
    gt = np.array([[0, 0, 1, 1], [0, 2, 2, -1]])
    pred = np.array([[0, 1, 1, 1], [0, 2, 0, 2]])
    conf = M.confusion_matrix(pred, gt, 3)
    # class 0: gt {(0,0),(0,1),(1,0)}, pred {(0,0),(1,0),(1,2)} -> tp 2, union 4
    # class 1: gt {(0,2),(0,3)}, pred {(0,1),(0,2),(0,3)} -> tp 2, union 3
    # class 2: gt {(1,1),(1,2)}, pred {(1,1)} (the ignored (1,3) does not count) -> 1/2
    s = M.segmentation_scores(conf)
    np.testing.assert_allclose(s.iou, [2 / 4, 2 / 3, 1 / 2])
    assert s.miou == pytest.approx((0.5 + 2 / 3 + 0.5) / 3)
    assert s.pixel_accuracy == pytest.approx(5 / 7)
    assert s.support.tolist() == [3, 2, 2]


def test_iou_absent_class_is_nan_but_false_positive_counts():
    gt = np.array([0, 0, 1, 1])
    pred = np.array([0, 2, 1, 1])
    s = M.segmentation_scores(M.confusion_matrix(pred, gt, 4))
    assert np.isnan(s.iou[3])  # neither in gt nor predicted
    assert s.iou[2] == 0.0  # predicted but absent: counts as 0
    assert s.miou == pytest.approx((0.5 + 1.0 + 0.0) / 3)


def test_confusion_rejects_bad_prediction():
    with pytest.raises(ValueError):
        M.confusion_matrix(np.array([5]), np.array([0]), 3)


def test_average_precision_hand_case():
    # ranking: + - + -  -> P at hits: 1, 2/3 -> AP = 0.5*1 + 0.5*2/3
    ap = M.average_precision([0.9, 0.8, 0.7, 0.1], [1, 0, 1, 0])
    assert ap == pytest.approx(0.5 + 1 / 3)
    assert M.average_precision([0.5, 0.4], [1, 1]) == pytest.approx(1.0)
    assert np.isnan(M.average_precision([0.5], [0]))
    # ties form one threshold: all tied -> AP = prevalence
    assert M.average_precision([0.3] * 4, [1, 0, 0, 1]) == pytest.approx(0.5)


def test_average_precision_matches_sklearn_on_random():
    import sklearn.metrics as sk  # a dev dependency: the cross-check must run, not skip

    rng = np.random.default_rng(0)
    for _ in range(20):
        n = int(rng.integers(5, 300))
        y = rng.random(n) < 0.3
        if not y.any():
            y[0] = True
        s = np.round(rng.random(n), 1)  # many ties
        assert M.average_precision(s, y) == pytest.approx(sk.average_precision_score(y, s))


def test_pixel_ap_accumulator_ignores_and_means():
    acc = M.PixelAPAccumulator(2)
    scores = np.array([[0.9, 0.2, 0.6, 0.5], [0.1, 0.8, 0.4, 0.5]])
    gt = np.array([0, 1, 1, -1])
    acc.add(scores, gt)
    ap = acc.per_class()
    # class 0 ranking over 3 pixels: 0.9(+) 0.6(-) 0.2(-) -> 1
    # class 1: 0.8(+) 0.4(+) 0.1(-) -> 1
    np.testing.assert_allclose(ap, [1.0, 1.0])
    acc.add(np.array([[0.95], [0.05]]), np.array([1]))
    # class 1 now has a positive ranked last: 0.8(+) 0.4(+) 0.1(-) 0.05(+) -> (1+1+3/4)/3
    assert acc.per_class()[1] == pytest.approx((1 + 1 + 0.75) / 3)
    assert acc.mean() == pytest.approx(np.mean(acc.per_class()))


def _box(h, w, y0, y1, x0, x1):
    m = np.zeros((h, w), bool)
    m[y0:y1, x0:x1] = True
    return m


def test_coco_ap_perfect_and_miss():
    g = [M.GroundTruth(0, 1, _box(10, 10, 0, 5, 0, 5))]
    d = [M.Detection(0, 1, _box(10, 10, 0, 5, 0, 5), 0.9)]
    assert M.coco_mask_ap(d, g)["ap"] == pytest.approx(1.0)
    # IoU 20/25 = 0.8: matched at thresholds .50-.80 (7 of 10)
    d2 = [M.Detection(0, 1, _box(10, 10, 0, 4, 0, 5), 0.9)]
    r = M.coco_mask_ap(d2, g)
    assert r["ap"] == pytest.approx(0.7)
    assert r["ap50"] == pytest.approx(1.0) and r["ap75"] == pytest.approx(1.0)
    assert M.coco_mask_ap([], g)["ap"] == 0.0
    # wrong class: class-aware AP 0 for the gt class, class-agnostic AP 1
    d3 = [M.Detection(0, 2, _box(10, 10, 0, 5, 0, 5), 0.9)]
    assert M.coco_mask_ap(d3, g)["per_category"][1] == 0.0
    assert M.coco_mask_ap(d3, g, class_agnostic=True)["ap"] == pytest.approx(1.0)


def test_coco_ap_101_point_interpolation():
    # two gts, detections: hit (0.9), false positive (0.8), hit (0.7)
    # recall/precision: (0.5, 1), (0.5, .5), (1, 2/3) -> interpolated p = 1 for r <= .5,
    # 2/3 for .5 < r <= 1: 51 points at 1, 50 at 2/3.
    g = [
        M.GroundTruth(0, 1, _box(20, 20, 0, 5, 0, 5)),
        M.GroundTruth(1, 1, _box(20, 20, 0, 5, 0, 5)),
    ]
    d = [
        M.Detection(0, 1, _box(20, 20, 0, 5, 0, 5), 0.9),
        M.Detection(0, 1, _box(20, 20, 10, 15, 10, 15), 0.8),
        M.Detection(1, 1, _box(20, 20, 0, 5, 0, 5), 0.7),
    ]
    assert M.coco_mask_ap(d, g)["ap"] == pytest.approx((51 + 50 * 2 / 3) / 101)


def _random_case(rng, n_img=4, h=24, w=24, n_cat=3):
    dets, gts = [], []
    for im in range(n_img):
        for _ in range(int(rng.integers(0, 4))):
            y, x = rng.integers(0, h - 6, 2)
            gts.append(
                M.GroundTruth(im, int(rng.integers(1, n_cat + 1)), _box(h, w, y, y + 6, x, x + 6))
            )
        for g in list(gts):
            if g.image == im and rng.random() < 0.8:
                m = np.roll(g.mask, tuple(rng.integers(-2, 3, 2)), axis=(0, 1))
                cat = g.category if rng.random() < 0.85 else int(rng.integers(1, n_cat + 1))
                dets.append(M.Detection(im, cat, m, float(rng.random())))
        for _ in range(int(rng.integers(0, 3))):
            y, x = rng.integers(0, h - 5, 2)
            dets.append(
                M.Detection(
                    im,
                    int(rng.integers(1, n_cat + 1)),
                    _box(h, w, y, y + 5, x, x + 5),
                    float(rng.random()),
                )
            )
    return dets, gts


def _pycoco_ap(dets, gts, n_img, h, w):
    import contextlib
    import io

    from pycocotools import mask as mask_util
    from pycocotools.coco import COCO
    from pycocotools.cocoeval import COCOeval

    def rle(m):
        r = mask_util.encode(np.asfortranarray(m.astype(np.uint8)))
        r["counts"] = r["counts"].decode()
        return r

    cats = sorted({g.category for g in gts} | {d.category for d in dets})
    ds = {
        "images": [{"id": i, "height": h, "width": w} for i in range(n_img)],
        "categories": [{"id": c} for c in cats],
        "annotations": [
            {
                "id": k + 1,
                "image_id": g.image,
                "category_id": g.category,
                "segmentation": rle(g.mask),
                "area": float(g.mask.sum()),
                "bbox": list(mask_util.toBbox(rle(g.mask))),
                "iscrowd": 0,
            }
            for k, g in enumerate(gts)
        ],
    }
    with contextlib.redirect_stdout(io.StringIO()):
        coco = COCO()
        coco.dataset = ds
        coco.createIndex()
        res = coco.loadRes(
            [
                {
                    "image_id": d.image,
                    "category_id": d.category,
                    "segmentation": rle(d.mask),
                    "score": d.score,
                }
                for d in dets
            ]
        )
        ev = COCOeval(coco, res, "segm")
        ev.evaluate()
        ev.accumulate()
        ev.summarize()
    return ev.stats[0], ev.stats[1]


def test_coco_ap_matches_pycocotools_on_random_cases():
    rng = np.random.default_rng(1)
    checked = 0
    for _ in range(25):
        dets, gts = _random_case(rng)
        if not gts or not dets:
            continue
        ours = M.coco_mask_ap(dets, gts)
        ap, ap50 = _pycoco_ap(dets, gts, 4, 24, 24)
        assert ours["ap"] == pytest.approx(ap, abs=1e-9)
        assert ours["ap50"] == pytest.approx(ap50, abs=1e-9)
        checked += 1
    assert checked >= 15


def test_masks_from_label_map():
    lab = np.array([[0, 1, 1], [2, 2, 0]])
    sc = np.array([[0.1, 0.5, 0.7], [0.2, 0.4, 0.9]])
    d = M.masks_from_label_map(lab, sc, image=3)
    assert [x.category for x in d] == [1, 2]
    assert d[0].score == pytest.approx(0.6) and d[1].score == pytest.approx(0.3)
    valid = np.array([[1, 1, 0], [1, 1, 1]], bool)
    d = M.masks_from_label_map(lab, sc, image=3, valid=valid)
    assert d[0].mask.sum() == 1 and d[0].score == pytest.approx(0.5)
