"""The update bench part's structure (no timing asserts): its captures are the base frames, the
added ones and the two together (the rebuild's), of one home with its query list; its summary
reports the ratio against the target."""

from __future__ import annotations

import json

import numpy as np
import pytest

from benchmarks import update as bench


def test_the_rebuild_capture_is_the_base_then_the_added_frames(tmp_path, monkeypatch):
    monkeypatch.setitem(bench.QUICK, "base", 3)
    monkeypatch.setitem(bench.QUICK, "more", 2)
    monkeypatch.setitem(bench.QUICK, "width", 32)
    monkeypatch.setitem(bench.QUICK, "height", 24)
    bench.child_generate(str(tmp_path), quick=True)
    n = {c: len(list((tmp_path / c / "pose").iterdir())) for c in ("base", "more", "all")}
    assert n == {"base": 3, "more": 2, "all": 5}
    for i in range(5):
        src = tmp_path / ("base" if i < 3 else "more") / "pose" / f"{i if i < 3 else i - 3}.txt"
        assert np.array_equal(np.loadtxt(tmp_path / "all" / "pose" / f"{i}.txt"), np.loadtxt(src))
    base0 = np.loadtxt(tmp_path / "base" / "pose" / "0.txt")
    assert not np.allclose(np.loadtxt(tmp_path / "more" / "pose" / "0.txt"), base0)  # new views
    q = json.loads((tmp_path / "queries.json").read_text())
    assert (
        q
        and json.loads((tmp_path / "all" / "apartment.json").read_text())["layout"] == bench.LAYOUT
    )


@pytest.mark.parametrize("ratio", [0.05, 0.4])
def test_the_summary_reports_the_ratio_and_the_target(ratio):
    acc = {"located": 3, "present": 4, "located_rate": 0.75, "fpr": 0.0, "absent": 2,
           "points": 10}  # fmt: skip
    build = {"seconds": 10.0, "label_s": 1.0, "steps": 5, "peak_rss_mb": 100.0}
    r = {"layout": 4, "frames": {"base": 10, "more": 1}, "image": "8x6", "quick": True,
         "base": build, "rebuild": build,
         "update": {"seconds": 10.0 * ratio, "steps": 3, "seen": 1, "carved": 0, "added": 2,
                    "peak_rss_mb": 90.0},
         "ratio": ratio, "target_ratio": bench.TARGET_RATIO, "met": ratio <= bench.TARGET_RATIO,
         "accuracy": {"base": acc, "updated": acc, "rebuilt": acc}}  # fmt: skip
    text = "\n".join(bench.summary(r))
    assert f"update / rebuild: {ratio:.1%}" in text
    assert ("met" if ratio <= 0.1 else "missed") in text and "located 3/4" in text


def test_a_rearranged_home_moves_one_object_removes_one_and_adds_one():
    """:func:`benchmarks.apartment.rearranged`: the moved object's boxes slid on the floor, the
    gone one's removed, a new one of another object's shape added with a new instance id, none
    overlapping another object; the same for the same seed."""
    from benchmarks.apartment import build_apartment, rearranged

    apt = build_apartment(bench.LAYOUT)
    after, ch = rearranged(apt, seed=0)
    again, ch2 = rearranged(apt, seed=0)
    assert ch == ch2 and np.array_equal(after.lo, again.lo)
    mv, gn, nw = ch["moved"], ch["gone"], ch["new"]
    assert gn["instance"] not in after.inst and gn["instance"] in apt.inst
    assert nw["instance"] == apt.inst.max() + 1 and nw["instance"] in after.inst
    shift = np.asarray(mv["after"][0]) - np.asarray(mv["before"][0])
    assert shift[2] == 0 and np.linalg.norm(shift[:2]) > 0.05
    np.testing.assert_allclose(after.lo[after.inst == mv["instance"]],
                               apt.lo[apt.inst == mv["instance"]] + shift)  # fmt: skip
    structure = np.isin(after.cls, [after.classes.index(c) for c in ("wall", "floor", "ceiling")])
    for who in (mv, nw):
        lo, hi = (np.asarray(b) for b in who["after"])
        others = ~structure & (after.inst != who["instance"])
        inside = np.all((after.lo[others] < hi - 1e-9) & (after.hi[others] > lo + 1e-9), axis=1)
        assert not inside.any(), who


def test_judge_changes_reads_the_objects_at_each_place():
    """An object of the moved label at its new place and none at its old, none of the gone
    label at its place (its query not found and seen gone: the last of its class), one of the
    new label at its place: all True; an object left at the gone one's place: gone False."""
    from types import SimpleNamespace as NS

    changes = {"moved": {"class": "chair", "before": [[0, 0, 0], [1, 1, 1]],
                         "after": [[5, 5, 0], [6, 6, 1]]},
               "gone": {"class": "plant", "before": [[2, 2, 0], [3, 3, 1]]},
               "new": {"class": "lamp", "after": [[8, 8, 0], [9, 9, 1]]}}  # fmt: skip

    class Mem:
        def __init__(self, objs):
            self.objs = objs

        def objects(self):
            return self.objs, None

        def query(self, text):
            return NS(found=False, seen_gone={"label": text})

    after = NS(objects_of_class=lambda name: [])
    good = [NS(label="chair", centroid=[5.5, 5.5, 0.5]), NS(label="lamp", centroid=[8.5, 8.5, 1])]
    assert bench.judge_changes(Mem(good), changes, after) == {
        "moved": True, "moved_old": True, "gone": True, "new": True}  # fmt: skip
    ghost = [*good, NS(label="plant", centroid=[2.5, 2.5, 0.2])]
    assert bench.judge_changes(Mem(ghost), changes, after)["gone"] is False
