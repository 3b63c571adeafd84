"""The machine's limits and the floors built on them (arithmetic only: no timing assertions)."""

from __future__ import annotations

import math

import pytest

from benchmarks import limits
from clipfields.field import cpp
from clipfields.field.hashgrid import HashGridConfig

LIM = {"gather_rows_per_s": 1e8, "memory_bandwidth_Bps": 1e10}


def _distinct(n: float, k: float) -> float:
    """Expected distinct lines among k uniform draws from n."""
    return n * (1 - (1 - 1 / n) ** k)


def test_hashgrid_floor_paper_config_arithmetic():
    cfg = HashGridConfig()
    _, sizes, dense = cfg.level_layout()
    assert sum(dense) == 3 and sum(not d for d in dense) == 15
    f = limits.hashgrid_floor(LIM, 1000)
    assert f["hashed_levels"] == 15 and f["lines_per_cell"] == 4
    n = (1 << 20) * 8 * 4 / 64  # lines of one hashed level
    lines = 2 * 15 * _distinct(n, 4 * 1000)
    assert f["lines"] == pytest.approx(lines, rel=1e-9)
    # repeats of a line within one level of a batch of 1000 are rare: ~2*1000*15*4
    assert f["lines"] == pytest.approx(2 * 1000 * 15 * 4, rel=5e-3) and f["lines"] < 120000
    assert f["latency_ms"] == pytest.approx(1e3 * lines / 1e8, rel=1e-9)
    assert f["bandwidth_ms"] == pytest.approx(1e3 * lines * 64 / 1e10, rel=1e-9)
    assert f["floor_ms"] == max(f["latency_ms"], f["bandwidth_ms"])
    assert limits.hashgrid_floor_s(LIM, 1000) == pytest.approx(f["floor_ms"] / 1e3)
    assert isinstance(f["assumption"], str) and "4 distinct" in f["assumption"]


def test_hashgrid_floor_takes_the_bandwidth_term_when_it_is_larger():
    slow = {"gather_rows_per_s": 1e10, "memory_bandwidth_Bps": 1e9}
    f = limits.hashgrid_floor(slow, 1000)
    assert f["floor_ms"] == f["bandwidth_ms"] > f["latency_ms"]


def test_hashgrid_floor_line_counts_follow_the_row_size():
    # (features, lines per cell, most lines one random float32 row can touch)
    for features, per_cell, per_row in [(1, 4, 1), (2, 4, 1), (8, 4, 1), (12, 8, 2), (16, 8, 1),
                                        (32, 16, 2)]:  # fmt: skip
        assert limits._line_counts(features) == (per_cell, per_row), features
    f = limits.hashgrid_floor(LIM, 1000, HashGridConfig(features=16))
    assert f["lines_per_cell"] == 8
    n = (1 << 20) * 16 * 4 / 64
    assert f["lines"] == pytest.approx(2 * 15 * _distinct(n, 8 * 1000), rel=1e-9)


def test_hashgrid_floor_counts_distinct_lines_of_a_small_table():
    # 2 hashed levels of 64 rows x 2 features = 8 lines each: a large batch touches all 8
    cfg = HashGridConfig(levels=4, features=2, log2_table_size=6, base_resolution=1)
    f = limits.hashgrid_floor(LIM, 10_000, cfg)
    assert f["hashed_levels"] == 2
    assert f["lines"] == pytest.approx(2 * 2 * 8, rel=1e-6)
    assert math.isfinite(f["floor_ms"]) and f["floor_ms"] > 0


@pytest.mark.slow  # reads the shared `benchmarks.runner --quick` run
def test_measure_quick_returns_positive_numbers_and_the_gather_method(bench_quick_result):
    """``limits.measure(quick=True)`` as the shared ``benchmarks.runner --quick`` run measured
    it (tests/conftest.py; a child process on this machine)."""
    m = bench_quick_result["limits"]
    for key in ("threads", "memory_bandwidth_Bps", "gather_rows_per_s", "table_rows",
                "matmul_fp32_flops", "matmul_bf16_flops"):  # fmt: skip
        assert m[key] > 0, key
    assert m["table_rows"] == HashGridConfig().level_layout()[0][-1]
    try:
        cpp.load_extension()
        want = "cpp-prefetch"
    except cpp.ExtensionBuildError:
        want = "numpy"
    assert m["gather_method"] == want
    if want == "cpp-prefetch":
        assert m["gather_prefetch_distance"] in limits.PREFETCH_DISTANCES
    assert limits.hashgrid_floor(m, 12544)["floor_ms"] > 0


def test_gather_falls_back_to_numpy_without_the_extension(monkeypatch):
    def no_ext():
        raise cpp.ExtensionBuildError("no compiler")

    monkeypatch.setattr(cpp, "load_extension", no_ext)
    g = limits.gather_measure(1000, 8, n=1 << 12, repeats=1)
    assert g["gather_method"] == "numpy" and g["gather_rows_per_s"] > 0
    assert g["gather_prefetch_distance"] is None


def test_gather_indices_follow_the_kernels_level_by_level_pattern():
    windows = limits.level_windows()
    assert len(windows) == 15 and windows[-1][1] == HashGridConfig().level_layout()[0][-1]
    idx = limits.gather_indices(windows[-1][1], 5000, windows, block=1000).numpy()
    assert idx.shape == (5000,)
    for k in range(5):
        lo, hi = windows[k]
        blk = idx[1000 * k : 1000 * (k + 1)]
        assert blk.min() >= lo and blk.max() < hi
    uni = limits.gather_indices(100, 1000).numpy()
    assert uni.min() >= 0 and uni.max() < 100


def test_optimizer_floor_counts_touched_rows_and_head_parameters():
    # 4 levels of at most 64 rows: a batch of 10,000 points touches every row
    cfg = HashGridConfig(levels=4, features=2, log2_table_size=6, base_resolution=1)
    rows = sum(cfg.level_layout()[1])
    f = limits.optimizer_floor(LIM, 10_000, cfg, head_params=1000)
    assert f["table_rows"] == pytest.approx(rows, rel=1e-9)
    assert f["bytes"] == pytest.approx(7 * 4 * (rows * 2 + 1000), rel=1e-9)
    assert f["floor_ms"] == pytest.approx(1e3 * f["bytes"] / LIM["memory_bandwidth_Bps"])
    # one point touches at most 8 rows a level
    assert limits.optimizer_floor(LIM, 1, cfg)["table_rows"] <= 8 * 4


def test_train_step_floor_is_the_sum_of_its_parts():
    lim = {**LIM, "matmul_fp32_flops": 1e11, "matmul_bf16_flops": 4e11}
    f = limits.train_step_floor(lim, 12544, 2e10, 10_000)
    assert f["heads_ms"] == pytest.approx(200.0)
    assert f["grid_ms"] == pytest.approx(limits.hashgrid_floor(lim, 12544)["floor_ms"])
    assert f["optimizer_ms"] == pytest.approx(limits.optimizer_floor(lim, 12544, None,
                                                                     10_000)["floor_ms"])  # fmt: skip
    assert f["floor_ms"] == pytest.approx(f["heads_ms"] + f["grid_ms"] + f["optimizer_ms"])
    assert limits.train_step_floor(lim, 12544, 2e10, 10_000, bf16=True)["heads_ms"] == 50.0
    # the plain heads' count: 3x the forward products
    assert limits.heads_flops(100, [768], 600, 144) == 3 * 2 * 100 * (144 * 600 + 600 * 768)
