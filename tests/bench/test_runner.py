"""`python -m benchmarks.runner --quick` as a smoke test (no timing assertions)."""

import json

import pytest

from benchmarks.runner import PARTS, main


@pytest.mark.slow
def test_bench_quick_runs_every_part(bench_quick, capsys):
    rc, tmp_path, out = bench_quick  # `benchmarks.runner --quick -o tmp_path` (conftest)
    result = json.loads((tmp_path / "bench.json").read_text())
    failed = {k: v for k, v in result["parts"].items() if "error" in v}
    assert rc == 0 and not failed, failed
    assert set(result["parts"]) == set(PARTS)
    assert result["limits"]["gather_rows_per_s"] > 0 and result["limits"]["matmul_fp32_flops"] > 0
    # The table is printed last and names every part.
    assert out.rstrip().splitlines()[-1].startswith("wrote ")
    for part in PARTS:
        assert f"| {part} |" in out
    # Measured / floor ratios from the same run, and the table re-rendered from the JSON alone.
    r = result["ratios"]
    assert r["hashgrid_floor_ms"] > 0 and r["hashgrid_fwd_bwd_over_floor"] > 0
    assert r["heads_fwd_bwd_over_matmul_floor"] > 0
    # Pictures: the time-to-accuracy curve and the scaling curves, linked from the table.
    for png in ("accuracy-curve.png", "scaling.png"):
        assert (tmp_path / png).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
        assert f"]({png})" in (tmp_path / "bench.md").read_text()
    # The targets table leads, one row per target whose part ran, each with a verdict.
    md = (tmp_path / "bench.md").read_text()
    assert md.index("## Targets") < md.index("| part | metric | value |")
    from benchmarks.runner import targets

    rows = targets(result)
    assert len(rows) >= 15 and all(met in ("yes", "no", "-") or met.startswith(("yes", "no"))
                                   for _, _, met in rows)  # fmt: skip
    assert any("APC" in t for t, _, _ in rows) and any("compact_field" in t for t, _, _ in rows)
    presets = result["parts"]["train"]["faster_presets"]
    assert set(presets) == {"fast", "compact_field"}
    assert all(p["points_per_s"] > 0 for p in presets.values())
    assert main(["--report", str(tmp_path / "bench.json")]) == 0
    assert "| ratios | hashgrid_fwd_bwd_over_floor |" in capsys.readouterr().out


def test_report_of_a_missing_file_is_a_user_error(tmp_path, capsys):
    assert main(["--report", str(tmp_path / "nope.json")]) == 2
    assert "nope.json" in capsys.readouterr().err


def test_unknown_part_is_a_user_error(tmp_path, capsys):
    assert main(["--only", "nope", "-o", str(tmp_path)]) == 2
    assert "unknown bench part" in capsys.readouterr().err


def test_targets_give_verdicts_from_the_numbers():
    from benchmarks.runner import targets

    def result(step_ms, q200):
        return {
            "parts": {
                "train": {"config": "paper", "batch": 12544, "step_ms": step_ms,
                          "points_per_s": 12544 / step_ms * 1e3, "peak_rss_gb": 2.5,
                          "targets": {"step_ms": 250.0, "points_per_s": 50_000,
                                      "points_per_s_aim": 100_000, "peak_rss_gb": 4.0}},
                "query": {"text_query": {"200k": {"p50_ms": q200, "p99_ms": q200 + 5,
                                                  "encode_p50_ms": 40.0}}},
            },
            "ratios": {},
        }  # fmt: skip

    fast = dict((t.split(":")[0], met) for t, _, met in targets(result(120.0, 80.0)))
    slow = dict((t.split(":")[0], met) for t, _, met in targets(result(300.0, 130.0)))
    step = "training step, paper config, batch 12,544"
    query = "text query p50 <= 100 ms at 200k points (text encoding included)"
    assert fast[step] == "yes" and slow[step] == "no (aim: no)"
    assert fast[query] == "yes" and slow[query] == "no"
    assert fast["training peak RSS <= 4 GB"] == "yes"
    # the limits are the ones the parts recorded beside their numbers
    strict = result(120.0, 80.0)
    strict["parts"]["query"]["target_text_query_p50_ms"] = 50.0
    strict["parts"]["train"]["targets"]["step_ms"] = 100.0
    rows = dict((t.split(":")[0], met) for t, _, met in targets(strict))
    assert rows["text query p50 <= 50 ms at 200k points (text encoding included)"] == "no"
    assert rows[step] == "no"


def test_text_query_rows_of_issue_19_show_the_floor_beside_the_target():
    from benchmarks.query import text_query_floors
    from benchmarks.runner import targets

    tq = {k: {"points": n, "p50_ms": p50, "p99_ms": p50 + 9, "encode_p50_ms": 30.0,
              "dtype": "int8", "dims": 32}
          for k, n, p50 in (("50k", 50_000, 40.0), ("200k", 200_000, 45.0),
                            ("1000k", 1_000_000, 120.0))}  # fmt: skip
    te = {"ensemble": {"floor_ms": 30.0}, "plain": {"floor_ms": 10.0}}
    from clipfields.text import DEFAULT_TEMPLATE

    f = text_query_floors(tq, te, {"memory_bandwidth_Bps": 1e10})
    # the default template's encoding floor plus points x dims bytes at 10 GB/s
    enc = te[DEFAULT_TEMPLATE]["floor_ms"]
    assert f["1000k"]["search_floor_ms"] == 3.2 and f["1000k"]["floor_ms"] == enc + 3.2
    assert f["200k"]["over_floor"] == round(45.0 / (enc + 0.64), 2)
    assert f["50k"]["target_p50_ms"] is None and f["1000k"]["target_p50_ms"] == 100.0
    assert text_query_floors(tq, te, {}) == {}  # no bandwidth measured: no floor
    q = {"text_query": tq, "text_query_floors": f}
    rows = {t: (m, met) for t, m, met in targets({"parts": {"query": q}, "ratios": {}})}
    row = [(k, v) for k, v in rows.items() if "issue 19" in k]
    assert [k.split(" (")[0] for k, _ in row] == [
        "text query p50 <= 50 ms at 200,000 points",
        "text query p50 <= 100 ms at 1,000,000 points",
    ]
    want = (f"45.0 ms; floor {enc + 0.64:.1f} ms (encoding {enc:.1f} + reading the store 0.64): "
            f"x{45.0 / (enc + 0.64):.2f}")  # fmt: skip
    assert row[0][1] == (want, "yes")
    assert row[1][1][1] == "no"


def test_targets_show_the_training_floor_and_the_visual_head():
    from benchmarks.runner import targets

    train = {"config": "paper", "batch": 12544, "step_ms": 300.0, "points_per_s": 41813.0,
             "peak_rss_gb": 2.5, "heads_path": "fp32 fused head+loss", "step_floor_ms": 250.0,
             "step_over_floor": 1.2, "with_visual": {"step_ms": 500.0, "points_per_s": 25088.0},
             "targets": {"step_ms": 250.0, "points_per_s": 50_000, "points_per_s_aim": 100_000,
                         "peak_rss_gb": 4.0, "step_over_floor": 1.3}}  # fmt: skip
    rows = {t: (m, met) for t, m, met in targets({"parts": {"train": train}, "ratios": {}})}
    assert rows["training step / its floor <= x1.3 (fp32 fused head+loss)"] == (
        "floor 250.0 ms: x1.20",
        "yes",
    )
    assert rows["training step, with the visual head (same batch)"][0] == (
        "500.0 ms, 25,088 points/s"
    )
    train["step_over_floor"] = 1.5
    rows = {t: met for t, _, met in targets({"parts": {"train": train}, "ratios": {}})}
    assert rows["training step / its floor <= x1.3 (fp32 fused head+loss)"] == "no"


def test_text_encoding_rows_need_the_time_and_the_cosine():
    from benchmarks.runner import targets

    def result(p50, cos):
        row = {"prompts": 1, "tokens_p50": 4, "floor_ms": 5.0, "min_cosine": cos,
               "default": {"backend": "onnx", "p50_ms": p50, "over_floor": p50 / 5.0},
               "torch": {"backend": "torch", "p50_ms": 60.0}}  # fmt: skip
        te = {"target_ms": 25.0, "plain": row}
        return {"parts": {"query": {"text_encoding": te}}, "ratios": {}}

    def verdict(p50, cos):
        (row,) = [r for r in targets(result(p50, cos)) if r[0].startswith("text encoding")]
        assert "floor 5.0 ms" in row[1] and "sentence-transformers 60.0 ms" in row[1]
        return row[2]

    assert verdict(20.0, 0.99999) == "yes"
    assert verdict(30.0, 0.99999) == "no"  # too slow
    assert verdict(20.0, 0.9990) == "no"  # fast but not the same embeddings


def test_ingest_rows_show_the_decode_floor_beside_the_rate():
    from benchmarks.runner import ratios, targets

    g = {"frames": 1000, "frames_per_s": 120.0, "peak_rss_mb": 500.0, "target_frames_per_s": 150,
         "target_peak_rss_mb": 1500, "decode_floor_frames_per_s": 300.0,
         "ratio_to_decode_floor": 0.4, "load_avg_1min_at_start": 0.8}  # fmt: skip
    result = {"parts": {"ingest": g}, "limits": {}}
    rows = {t: (v, met) for t, v, met in targets(result)}
    rate = "ingestion, 1000 kitchen frames: >= 150 frames/s, peak RSS <= 1500 MB"
    assert rows[rate] == ("120.0 frames/s, 500 MB", "no")
    floor = [v for t, (v, _) in rows.items() if "decode floor" in t]
    assert floor == ["floor 300.0 frames/s: 0.40 (1-min load 0.8)"]
    assert ratios(result)["ingest_time_over_decode_floor"] == 2.5
    del g["decode_floor_frames_per_s"]  # an older bench.json: no floor row
    assert not [t for t, _, _ in targets(result) if "decode floor" in t]


def test_server_rows_give_both_passes_against_the_targets_and_the_floor():
    from benchmarks.runner import targets

    s = {"clients": 50, "queries": 2000, "errors": 0, "throughput_qps": 350.0, "p50_ms": 110.0,
         "p99_ms": 620.0, "again": {"throughput_qps": 400.0, "p99_ms": 290.0, "errors": 0},
         "http_floor_qps": 1600.0, "target_qps": 300, "target_p99_ms": 300}  # fmt: skip
    rows = {t: (m, met) for t, m, met in targets({"parts": {"server_load": s}, "ratios": {}})}
    first = [k for k in rows if "first pass" in k]
    again = [k for k in rows if "again" in k]
    assert len(first) == len(again) == 1
    assert rows[first[0]][1] == "no" and "p99 620 ms" in rows[first[0]][0]  # p99 over 300
    assert rows[again[0]][1] == "yes" and "1600 requests/s: 0.25" in rows[again[0]][0]
