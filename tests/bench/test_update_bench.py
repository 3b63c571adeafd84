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
