"""The hash grid benchmark's layout A/B (structure only, no timing thresholds)."""

import pytest


@pytest.mark.slow
def test_compare_layouts_times_both_layouts():
    from benchmarks.hashgrid import compare_layouts

    # a small table (the paper grid's 2**24 rows took 50 s of CI here): the structure only
    c = compare_layouts(rounds=1, reps=2, grid={"log2_table_size": 16, "levels": 8}, warmup=1)
    assert len(c["aligned"]) == len(c["unaligned"]) == 1
    assert all(v > 0 for v in c["aligned"] + c["unaligned"])
    assert c["aligned_over_unaligned"] == pytest.approx(c["aligned"][0] / c["unaligned"][0])
