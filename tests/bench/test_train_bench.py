"""The training bench part chooses precisions from the CPU like the trainer (no timing asserts)."""

from __future__ import annotations

import json

import pytest

from benchmarks.runner import machine_description, to_markdown
from benchmarks.train import heads_precision_ms, synthetic_dataset
from clipfields import cpu
from clipfields.field import FieldConfig, HashGridConfig
from clipfields.train import TrainConfig, Trainer

TINY = FieldConfig(grid=HashGridConfig(levels=2, features=2, log2_table_size=8), hidden=8,
                   backend="torch")  # fmt: skip


@pytest.fixture(scope="module")
def trainer():
    ds = synthetic_dataset(n=2000, labels=5, views=4)
    return Trainer(ds, TrainConfig(batch_size=256, precision="fp32"), TINY)


def test_heads_bench_refuses_bf16_where_the_cpu_cannot(trainer):
    with cpu.override(bf16=False):
        r = heads_precision_ms(trainer, 256, repeats=1)
    assert r["bf16"] == r["bf16_fused"] == "refused" and r["fp32"] > 0
    if cpu.has_bf16():  # the other branch runs the kernels where they exist
        r = heads_precision_ms(trainer, 256, repeats=1)
        assert r["bf16"] > 0 and r["bf16_fused"] > 0


@pytest.mark.parametrize("bf16", [True, False])
def test_machine_record_names_cpu_isa_and_choices(bf16):
    with cpu.override(bf16=bf16):
        m = machine_description()
    info = cpu.cpu_info()
    assert m["cpu"] == info.model and m["isa"] == info.isa
    assert m["chosen"]["heads_precision"] == ("bf16" if bf16 else "fp32")
    md = to_markdown({"date": "d", "machine": m, "quick": True, "limits": {}, "parts": {}})
    assert f"ISA: {' '.join(info.isa)}" in md and f"heads {'bf16' if bf16 else 'fp32'}" in md


def test_fp32_bench_alternates_the_paths_and_reports_floors():
    """fp32: the fused and plain steps alternate on one trainer; semantic-only main numbers,
    the visual head's beside them; the floor of the work done is below the plain heads'."""
    from benchmarks.train import format_result, run

    lim = {"gather_rows_per_s": 1e8, "memory_bandwidth_Bps": 1e10, "matmul_fp32_flops": 1e11,
           "matmul_bf16_flops": 4e11}  # fmt: skip
    small = FieldConfig(grid=HashGridConfig(levels=2, features=2, log2_table_size=8), hidden=64,
                        backend="torch")  # fmt: skip
    r = run(quick=True, field_config=small, batch=512, precision="fp32", limits=lim, views=4)
    assert r["heads"] == ["semantic"] and r["with_visual"]["heads"] == ["semantic", "visual"]
    assert r["heads_path"] == "fp32 fused head+loss"
    assert r["alternated"]["heads_path"] == "fp32 plain autograd"
    for part in (r, r["with_visual"]):
        assert part["step_floor_ms"] == pytest.approx(sum(part["step_floor_parts_ms"].values()))
        assert part["heads_floor_ms"] < part["heads_floor_plain_ms"]  # 768 > 64: Gram form
        assert part["step_over_floor"] == pytest.approx(part["step_ms"] / part["step_floor_ms"])
    assert r["unique_targets_per_batch"] == {"semantic": 40}
    assert r["with_visual"]["unique_targets_per_batch"]["visual"] == 4
    assert "step_over_floor" in r["pass"]
    json.dumps(r)  # the runner stores it as JSON
    text = format_result(r)
    assert "alternated with fp32 plain autograd" in text and "with the visual head" in text
    r = run(quick=True, field_config=small, batch=512, precision="fp32", plain=True,
            compare=False, visual=False)  # fmt: skip
    assert r["heads_path"] == "fp32 plain autograd" and "alternated" not in r
    assert "with_visual" not in r and "step_floor_ms" not in r
