"""The ingest bench on the first 100 kitchen frames: the measured rate and its decode floor are
reported side by side (no timing assertions)."""

from __future__ import annotations

from benchmarks import ingest as bench_ingest
from clipfields.io import open_capture


def test_quick_ingest_bench_reports_the_decode_floor(kitchen_path, capsys):
    assert bench_ingest.main(["--quick", "--workers", "2"]) == 0
    out = capsys.readouterr().out
    rows = dict(line.split(None, 1) for line in out.splitlines()[1:])
    assert int(rows["frames"]) == 100 and int(rows["workers"]) == 2
    fps, floor = float(rows["frames_per_s"]), float(rows["decode_floor_frames_per_s"])
    assert fps > 0 and floor > 0 and float(rows["decode_floor_cpu_ms_per_frame"]) > 0
    assert abs(float(rows["ratio_to_decode_floor"]) - fps / floor) < 0.01 * fps / floor + 1e-3
    assert int(rows["target_frames_per_s"]) == bench_ingest.TARGET_FRAMES_PER_S


def test_decode_floor_decodes_the_capture_frames(kitchen_path):
    cap = open_capture(kitchen_path, stop=6, stride=2)
    r = bench_ingest.decode_floor(cap, workers=2)
    assert set(r) == {"decode_floor_frames_per_s", "decode_floor_cpu_ms_per_frame"}
    assert r["decode_floor_frames_per_s"] > 0
