"""The query-table evaluation: the query file, the calibration's margin choice, the summary and
the table (the end-to-end run on the APC scene is in tests/test_demo.py)."""

from __future__ import annotations

import json

import numpy as np
import pytest

from clipfields.demo import QUERIES
from clipfields.errors import ClipFieldsError
from clipfields.eval.queries import KINDS, apc_scene, load_queries, summarise, table
from clipfields.eval.queries._tune import _best_margin


def _apc_queries_file():
    from pathlib import Path

    import clipfields

    return Path(clipfields.__file__).parent / "data" / "queries-apc-shelf-scene-0000.json"


def test_the_apc_query_file_has_30_test_queries_of_every_kind_apart_from_calibration():
    test = load_queries(_apc_queries_file(), "test")
    cal = load_queries(_apc_queries_file(), "calibration")
    assert len(test) >= 30
    assert {q.kind for q in test} == set(KINDS) == {q.kind for q in cal}
    assert sum(q.absent for q in test) >= 8
    norm = {q.text.lower() for q in cal}
    assert not norm & {q.text.lower() for q in test}  # no query is in both splits
    # the demo's queries are test queries (never used to choose settings)
    assert {t for _, t, _ in QUERIES} <= {q.text for q in test}
    objects = {"kleenex_tissue_box", "creativity_chenille_stems", "i_am_a_bunny_book",
               "laugh_out_loud_joke_book"}  # fmt: skip
    assert all(set(q.expect) <= objects for q in test + cal)


@pytest.mark.parametrize(
    "entry, message",
    [
        ({"kind": "literal", "expect": "x", "split": "test"}, "non-empty 'text'"),
        ({"text": "a", "kind": "odd", "expect": "x", "split": "test"}, "'kind' must be"),
        ({"text": "a", "kind": "literal", "expect": "x", "split": "dev"}, "'split' must be"),
        ({"text": "a", "kind": "literal", "expect": 3, "split": "test"}, "'expect' must be"),
        ({"text": "a", "kind": "absent", "expect": "x", "split": "test"}, "kind 'absent'"),
        ({"text": "a", "kind": "literal", "expect": "absent", "split": "test"}, "kind 'absent'"),
    ],
)
def test_bad_query_entries_name_the_file_and_entry(tmp_path, entry, message):
    p = tmp_path / "q.json"
    p.write_text(json.dumps({"queries": [entry]}))
    with pytest.raises(ClipFieldsError, match=f"{p}: query 0: .*{message}"):
        load_queries(p)
    p.write_text("{")
    with pytest.raises(ClipFieldsError, match="cannot read the query file"):
        load_queries(p)


def test_best_margin_is_the_middle_of_the_best_interval():
    d = np.array([0.5, 0.3, 0.1, -0.2, -0.4])
    y = np.array([True, True, True, False, False])
    m = _best_margin(d, y)
    assert m["j"] == 1.0 and m["recall"] == 1.0 and m["fpr"] == 0.0
    assert (m["margin_low"], m["margin_high"]) == (pytest.approx(-0.2), pytest.approx(0.1))
    assert m["margin"] == pytest.approx(-0.05)
    # overlapping classes: the best achievable, not perfect
    d2 = np.array([0.5, -0.3, 0.1, 0.2, -0.4])
    m2 = _best_margin(d2, y)
    assert m2["j"] == pytest.approx(0.5)  # margin in (-0.4, -0.3]: recall 1, FPR 1/2
    found = d2 >= m2["margin"]
    assert found[y].mean() - found[~y].mean() == pytest.approx(m2["j"])


def _row(kind, hit, found, expect="x"):
    r = {"text": f"{kind}-{hit}-{found}", "kind": kind, "expect": expect, "split": "test"}
    for m in ("field", "voxelmap"):
        r[m] = {"label": "x", "found": found, "hit": hit, "object": "x"}
    if kind != "absent":
        r["reprojection"] = {"views": [{"frame": 1, "hit": hit}], "hits": int(hit)}
    return r


def test_summary_and_table():
    rows = [_row("literal", True, True), _row("literal", False, True),
            _row("functional", True, False), _row("absent", True, False, "absent"),
            _row("absent", False, True, "absent")]  # fmt: skip
    s = summarise(rows)
    assert s["kinds"]["literal"]["field"] == 0.5 and s["kinds"]["literal"]["field_hit_found"] == 0.5
    assert s["kinds"]["functional"]["field_hit_found"] == 0.0
    assert s["kinds"]["absent"]["field"] == 0.5
    assert s["found"]["field"] == {"recall": pytest.approx(2 / 3), "false_positive_rate": 0.5,
                                   "present": 3, "absent": 2}  # fmt: skip
    t = table(rows, s)
    assert "| literal | 2 | 0.50 | 0.50 | 0.50 | 0.50 (2) |" in t
    assert "| field | 0.67 (3) | 0.50 (2) |" in t


def test_apc_scene_names_the_demo_frames(apc_path):
    sc = apc_scene()
    assert sc.label_frames == [0, 5, 10] and sc.test_frames == [2, 7, 12]
    assert sc.queries.is_file()


def test_joint_margin_is_best_for_the_worst_scene():
    from clipfields.eval.queries._tune import _best_joint_margin, calibrate_found_joint

    # scene a separates at any margin in (-0.2, 0.1]; scene b only in (-0.5, -0.3]: both at
    # once can do no better than (-0.2, 0.1] with b's recall 1/2
    a = (np.array([0.5, 0.3, 0.1, -0.2, -0.4]), np.array([True, True, True, False, False]))
    b = (np.array([0.2, -0.3, -0.5, -0.6]), np.array([True, True, False, False]))
    m = _best_joint_margin([a[0], b[0]], [a[1], b[1]])
    assert m["j"] == pytest.approx(0.5) and m["scenes"][0] == {"recall": 1.0, "fpr": 0.0}
    assert m["scenes"][1]["recall"] == 0.5 and m["scenes"][1]["fpr"] == 0.0
    # one scene: the same choice as _best_margin
    assert _best_joint_margin([a[0]], [a[1]])["margin"] == _best_margin(*a)["margin"]
    # a reference that is a vocabulary label (close = inf) is never compared with
    x = {"r": np.array([0.8, 0.2]), "cq": np.array([[0.9, 0.1], [0.1, 0.7]]),
         "close": np.array([np.inf, 0.1]), "present": np.array([True, False])}  # fmt: skip
    cal = calibrate_found_joint([x, x], nears=[0.5], names=["s1", "s2"])
    assert cal["j"] == 1.0 and [s["scene"] for s in cal["scenes"]] == ["s1", "s2"]


def test_the_apartment_scene_is_registered_with_its_training():
    from clipfields.eval.queries import SCENES
    from clipfields.eval.queries._scenes import APARTMENT_TRAIN

    assert {"apc", "apartment"} <= set(SCENES)
    assert APARTMENT_TRAIN["steps"] == 400 and APARTMENT_TRAIN["preset"] == "fast"


@pytest.fixture(scope="module")
def apc_memory(tmp_path_factory, apc_path):
    from clipfields.eval.apc import DEMO_TRAIN
    from clipfields.eval.queries import build_dataset_for, field_memory

    work = tmp_path_factory.mktemp("apc-queries")
    return field_memory(build_dataset_for(apc_scene(), work / "dataset"), DEMO_TRAIN)


@pytest.mark.slow
def test_a_book_on_the_apc_shelf_returns_both_books_first(apc_memory):
    r = apc_memory.query("a book", top_k=5)
    assert {o["label"] for o in r.objects[:2]} == {"i_am_a_bunny_book", "laugh_out_loud_joke_book"}
    # the shelf (the background class) answers only when asked by name
    assert all(not o["structure"] for o in r.objects)
    assert apc_memory.query("the background").objects[0]["label"] == "background"
