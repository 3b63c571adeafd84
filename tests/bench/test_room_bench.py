"""The room-scale bench part: its settings, and the targets/ratios the runner derives from it
(no timing assertions; the part itself runs in ``test_runner``'s slow quick run)."""

from __future__ import annotations

from benchmarks import room
from benchmarks.runner import PARTS, ratios, targets


def scene(points, rss_mb, mb, at_1m=None, dense=None, build=True):
    x = {
        "scene_points": points,
        "peak_rss_mb": {
            "load_and_query": rss_mb,
            "load": 250.0,
            "store": 1500.0,
            "dataset": 900.0,
            "train": 3400.0,
        },  # fmt: skip
        "query": {"p50_ms": 70.0, "p99_ms": 90.0, "encode_p50_ms": 55.0, "search_p50_ms": 15.0},
        "memory_size": {"bytes": mb * 1e6},
        "run_size": {"bytes": 1600e6},
        "search_over_floor": 40.0,
    }
    if not build:
        x["peak_rss_mb"] = {"load_and_query": rss_mb, "load": 250.0, "store": 1500.0}
    else:
        x["build"] = {}
    if at_1m:
        x["query"]["at_1m"] = {"p50_ms": at_1m, "p99_ms": at_1m + 9, "encode_p50_ms": 55.0,
                               "search_p50_ms": at_1m - 55}  # fmt: skip
    if dense:
        x["dense"] = dense
    return x


def result(rss_dense, q1m, mb):
    dense = scene(2_100_000, rss_dense, 420, at_1m=q1m, build=False)
    r = {"apartment": scene(560_000, 820.0, mb, dense=dense), "kitchen": scene(230_000, 800.0, 265),
         "targets": {"load_query_peak_rss_gb": 2.0, "load_query_points": 2_000_000,
                     "query_p50_ms": 100.0, "query_points": 1_000_000, "export_mb": 300.0}}  # fmt: skip
    return {"parts": {"room": r}, "ratios": {}, "limits": {}}


def test_room_is_a_bench_part_with_room_scale_settings():
    assert "room" in PARTS
    full = room.config("apartment", quick=False)
    assert full["dense_voxel"] == 0.01 and full["generate"]["frames"] >= 200
    # the room-scale resolution, pinned: the builder's automatic voxel gives the kitchen 1 cm
    assert full["build"]["voxel_size"] == 0.02
    kitchen = room.config("kitchen", quick=False)["build"]
    assert kitchen["stride"] == 1 and kitchen["voxel_size"] == 0.02  # all 1000 frames at 2 cm


def test_room_targets_give_verdicts_from_the_numbers():
    good = {t: met for t, _, met in targets(result(900.0, 80.0, 280))}
    bad = {t: met for t, _, met in targets(result(2500.0, 130.0, 320))}
    rss = next(t for t in good if t.startswith("peak RSS of load + query <= 2 GB"))
    q = next(t for t in good if t.startswith("text query p50 <= 100 ms at 1M"))
    exp = [t for t in good if t.startswith("exported memory <= 300 MB") and "apartment" in t][0]
    assert good[rss] == good[q] == good[exp] == "yes"
    assert bad[rss] == bad[q] == bad[exp] == "no"
    # the dense scene's size is reported, not held to the default-resolution target
    assert any(t.startswith("exported memory, apartment dense") for t in good)
    assert all("kitchen" not in t for t in good if t.startswith("peak RSS of load + query <="))
    r = ratios(result(900.0, 80.0, 280))
    assert r["room_apartment_dense_search_over_bandwidth_floor"] == 40.0


def test_cold_start_row_needs_both_the_time_and_the_memory():
    def verdict(wall, mb):
        r = result(900.0, 80.0, 280)
        r["parts"]["room"]["kitchen"]["cold_start"] = {
            "text": "sofa", "n": 3, "wall_s_p50": wall, "wall_s_max": wall + 0.1,
            "peak_rss_mb": mb, "target_s": 2.0, "target_mb": 1000.0}  # fmt: skip
        (row,) = [x for x in targets(r) if x[0].startswith("cold start")]
        assert "kitchen" in row[0] and f"{wall:.2f} s" in row[1]
        return row[2]

    assert verdict(1.5, 900.0) == "yes"
    assert verdict(3.5, 900.0) == "no"
    assert verdict(1.5, 1200.0) == "no"


def test_cold_start_row_shows_its_floor_and_ratio():
    r = result(900.0, 80.0, 280)
    r["parts"]["room"]["kitchen"]["cold_start"] = {
        "text": "sofa", "n": 3, "wall_s_p50": 1.5, "wall_s_max": 1.6, "peak_rss_mb": 600.0,
        "floor_s": 0.12, "over_floor": 12.5, "target_s": 2.0, "target_mb": 1000.0}  # fmt: skip
    (row,) = [x for x in targets(r) if x[0].startswith("cold start")]
    assert '`python -c "import numpy"`) 0.12 s: x12.5' in row[1] and row[2] == "yes"


def test_cold_start_times_a_real_process_and_reports_its_own_memory(tmp_path):
    """A query on a folder that is not a memory exits 2: the measurement says so, loudly."""
    import pytest

    with pytest.raises(RuntimeError, match="exit 2.*no such run folder"):
        room.cold_start(tmp_path / "missing", repeats=1)
