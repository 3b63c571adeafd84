"""Quick runs of the scaling and time-to-accuracy benchmarks (structure and sanity only, no
timing thresholds)."""

import json
import math

import pytest

from benchmarks import scaling


def test_fit_exponent_verdicts():
    n = [10, 100, 1000]
    assert scaling.fit_exponent(n, [1, 10, 100]) == {"exponent": 1.0, "verdict": "linear"}
    assert scaling.fit_exponent(n, [1, 100, 10000])["verdict"] == "super-linear"
    assert scaling.fit_exponent(n, [1, 2, 4])["verdict"] == "sub-linear"
    assert scaling.fit_exponent(n, [1, 0, 4]) == {"exponent": None, "verdict": None}


def _check_series(s, min_sizes=3):
    assert len(s["sizes"]) >= min_sizes and len(s["seconds"]) == len(s["sizes"])
    assert all(a < b for a, b in zip(s["sizes"], s["sizes"][1:], strict=False))
    assert all(t > 0 for t in s["seconds"])
    assert math.isfinite(s["exponent"])
    assert s["verdict"] in ("linear", "sub-linear", "super-linear")
    lo, hi = 0.85, 1.15
    want = (
        "linear"
        if lo <= s["exponent"] <= hi
        else ("sub-linear" if s["exponent"] < lo else "super-linear")
    )
    assert s["verdict"] == want


@pytest.mark.slow
def test_scaling_quick(bench_quick_result):
    """The scaling part of the shared ``benchmarks.runner --quick`` run (tests/conftest.py)."""
    r = bench_quick_result["parts"]["scaling"]
    json.dumps(r)
    for name in ("ingest", "dataset", "query"):
        _check_series(r[name])
    _check_series(r["query"]["search"])
    assert r["ingest"]["unit"] == r["dataset"]["unit"] == "frames"
    assert r["query"]["unit"] == "points"
    assert r["ingest"]["sizes"] == [25, 50, 100]


@pytest.mark.slow
def test_accuracy_quick(bench_quick):
    """The accuracy part of the shared ``benchmarks.runner --quick`` run (tests/conftest.py),
    which runs ``accuracy.run(quick=True, out_dir=...)`` in a child."""
    _, tmp_path, _ = bench_quick
    r = json.loads((tmp_path / "bench.json").read_text())["parts"]["accuracy"]
    assert "error" not in r, r
    # accuracy.json is the part's own json.dumps(r) (no default=): r is JSON as returned
    assert json.loads((tmp_path / "accuracy.json").read_text()) == {
        k: v for k, v in r.items() if k != "part_wall_s"
    }
    assert r["final_is_10x_converged"] is False  # the quick schedule
    curve = r["curve"]
    assert len(curve) >= 3
    assert all(a["steps"] < b["steps"] for a, b in zip(curve, curve[1:], strict=False))
    assert all(a["seconds"] < b["seconds"] for a, b in zip(curve, curve[1:], strict=False))
    assert all(0.0 <= c["miou"] <= 1.0 for c in curve)
    assert curve[-1]["miou"] > curve[0]["miou"]
    assert r["final"] == curve[-1]
    assert r["time_to_95pct_s"] in [c["seconds"] for c in curve]
    assert r["curve"][0]["seconds"] <= r["time_to_95pct_s"] <= r["final"]["seconds"]
    png = tmp_path / "accuracy-curve.png"
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert json.loads((tmp_path / "accuracy.json").read_text())["curve"] == curve


def test_plot_scaling_writes_a_png(tmp_path):
    def series(unit, sizes, secs):
        return {"unit": unit, "sizes": sizes, "seconds": secs, **scaling.fit_exponent(sizes, secs)}

    res = {
        "ingest": series("frames", [10, 100, 1000], [0.1, 1.0, 10.0]),
        "dataset": series("frames", [10, 100, 1000], [0.5, 1.0, 4.0]),
        "query": {**series("points", [1e4, 1e5, 1e6], [0.05, 0.06, 0.2]),
                  "search": series("points", [1e4, 1e5, 1e6], [0.001, 0.01, 0.1])},
        "linear_band": [0.85, 1.15],
    }  # fmt: skip
    out = scaling.plot_scaling(res, tmp_path / "s" / "scaling.png")
    data = out.read_bytes()
    assert data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) > 10_000
