"""The training bench part chooses precisions from the CPU like the trainer (no timing asserts)."""

from __future__ import annotations

import pytest

from clipfields import cpu
from clipfields.bench.runner import machine_description, to_markdown
from clipfields.bench.train import heads_precision_ms, synthetic_dataset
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
