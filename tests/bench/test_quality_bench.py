"""The quality bench part: its quick run's structure and ranges (no quality assertions: quick
numbers only check the plumbing), its judge, and the rows it gives the runner's Targets."""

from __future__ import annotations

import json

import numpy as np
import pytest

from benchmarks import quality
from benchmarks.apartment import TEST_LAYOUTS, build_apartment
from benchmarks.runner import PARTS, targets


def test_quality_is_a_bench_part_on_the_held_out_layouts():
    assert "quality" in PARTS
    assert quality.SCHEDULE[-1] == 3000  # TrainConfig().steps: the default cap
    assert list(quality.SCHEDULE) == sorted(quality.SCHEDULE)
    assert set(TEST_LAYOUTS) == {4, 5, 6, 7}
    assert not set(quality.HOME_HELDOUT) & set(range(0, quality.HOME["frames"], 3))


def test_home_judge_hits_within_5_cm_of_an_expected_box():
    apt = build_apartment(4)
    o = apt.objects[0]
    lo, hi = (np.asarray(b, float) for b in o["boxes"][0])
    centre = (lo + hi) / 2
    judge = quality.HomeJudge(apt)
    hit, obj, d = judge.hit(centre, (o["class"],))
    assert hit and d == 0.0 and obj == o["class"]
    # 4 cm above the box's top face: within 5 cm; farther: the distance to the class decides
    above = np.array([centre[0], centre[1], hi[2] + 0.04])
    assert judge.hit(above, (o["class"],))[0]
    far = np.array([centre[0], centre[1], hi[2] + 0.08])
    hit, _, d = judge.hit(far, (o["class"],))
    assert d == pytest.approx(apt.distance_to_class(far[None], o["class"])[0]) and d > 0
    assert hit == (d <= quality.HIT_RADIUS_M)
    assert not judge.hit(None, (o["class"],))[0]


@pytest.mark.slow
def test_quick_part_has_both_methods_and_sane_numbers(bench_quick):
    """The quality part of the shared ``benchmarks.runner --quick`` run (tests/conftest.py),
    which runs ``quality.run(quick=True, out_dir=...)`` in a child."""
    _, tmp_path, out = bench_quick
    result = json.loads((tmp_path / "bench.json").read_text())
    res = result["parts"]["quality"]
    assert "error" not in res, res
    assert res["quick"] and "QUICK" in res["note"] and res["cpu"]
    assert list(res["scenes"]) == ["home4"]  # quick: layout 4 only, no APC
    s = res["scenes"]["home4"]
    assert s["stop_reason"] and s["stopped_by"] in ("steps", "plateau")
    assert s["label_s"] > 0 and s["train_s"] > 0 and s["steps"] == quality.QUICK_SCHEDULE[-1]
    c = s["curve"]
    assert [p["steps"] for p in c] == list(quality.QUICK_SCHEDULE)
    times = [p["seconds"] for p in c]
    assert times[0] > s["label_s"] and all(b > a for a, b in zip(times, times[1:], strict=False))
    for p in c:
        for k in ("located", "miou", "recall", "fpr"):
            assert 0.0 <= p[k] <= 1.0, (k, p)
    for who in (s["final"], s["voxelmap"]):  # both methods, on the same queries
        assert who["present"] == s["final"]["present"] > 0 and who["absent"] > 0
        assert 0 <= who["located"] <= who["present"]
        for k in ("located_rate", "recall", "fpr", "miou"):
            assert 0.0 <= who[k] <= 1.0, (k, who)
    assert s["peak_rss_mb"]["all"] >= s["peak_rss_mb"]["label"] > 0
    assert res["summary"]["layouts"] == [4]
    # its target row, with a verdict for each half, in the runner's Targets table
    rows = [r for r in targets(result) if r[0].startswith("default build of a 12-frame home")]
    assert len(rows) == 1 and all(v in ("yes", "no") for v in rows[0][2].split("; "))
    assert f"| {rows[0][0]} |" in out
    assert (tmp_path / "quality.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert "](quality.png)" in (tmp_path / "bench.md").read_text()
    text = quality.report(res)
    assert "QUICK MODE" in text and "voxel map" in text and "stop:" in text
