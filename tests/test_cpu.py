"""The CPU probe and every choice made from it, both branches on any machine."""

from __future__ import annotations

import os
import subprocess
import sys

import pytest

from clipfields import cpu
from clipfields.errors import ClipFieldsError
from clipfields.field import ClipField, FieldConfig, HashGridConfig, cpp
from clipfields.train import TrainConfig, resolve_precision

SMALL = FieldConfig(grid=HashGridConfig(levels=2, features=2, log2_table_size=8), hidden=8,
                    text_dim=4, backend="torch")  # fmt: skip


def test_probe_reads_this_cpu():
    info = cpu.cpu_info()
    assert info.model and info.flags
    assert info.isa == [f for f in cpu.ISA_FLAGS if f in info.flags]
    d = info.describe()
    assert set(d) == {"model", "isa", "torch_capability", "bf16", "int8_dot"}
    # bf16 is claimed only where the CPU reports bf16 matrix units
    if not ({"amx_bf16", "avx512_bf16"} & info.flags):
        assert not info.bf16
    # int8 dot-product units are read from the flags (VNNI, AMX-INT8)
    assert d["int8_dot"] is info.int8_dot is cpu.has_int8_dot()
    assert info.int8_dot == bool(cpu.INT8_DOT_FLAGS & info.flags)


@pytest.mark.parametrize("bf16", [True, False])
def test_auto_precision_follows_the_probe(bf16):
    with cpu.override(bf16=bf16):
        assert resolve_precision("auto") == ("bf16" if bf16 else "fp32")
        assert resolve_precision("fp32") == "fp32"


def test_bf16_refused_clearly_without_bf16_units():
    with cpu.override(bf16=False, flags=frozenset({"avx2", "fma"})):
        with pytest.raises(ClipFieldsError) as e:
            resolve_precision("bf16")
        msg = str(e.value)
        assert "TrainConfig.precision='bf16' cannot run on this CPU" in msg
        assert "no bf16 matrix units" in msg and "'fp32'" in msg
        with pytest.raises(ClipFieldsError, match="TrainConfig.precision"):
            TrainConfig(precision="bf16").check()
        f = ClipField(SMALL)
        with pytest.raises(ClipFieldsError, match="ClipField.bf16=True cannot run"):
            f.bf16 = True
        assert not f.bf16
        TrainConfig(precision="auto").check()  # auto stays valid: it picks fp32


def test_bf16_refusal_names_onednn_when_units_exist():
    with cpu.override(bf16=False, flags=frozenset({"avx2", "amx_bf16"})):
        with pytest.raises(ClipFieldsError, match="oneDNN cannot build bf16 kernels"):
            cpu.require_bf16("TrainConfig.precision='bf16'")


def test_override_is_scoped():
    before = cpu.has_bf16()
    with cpu.override(bf16=not before):
        assert cpu.has_bf16() is (not before)
    assert cpu.has_bf16() is before


def test_cli_precision_bf16_is_one_error_line(tmp_path):
    """``--precision bf16`` where bf16 cannot run: exit 2, one ``error:`` line, no traceback.
    ONEDNN_MAX_CPU_ISA=AVX2 makes oneDNN on any CPU behave as on an AVX2-only one."""
    env = {**os.environ, "ONEDNN_MAX_CPU_ISA": "AVX2"}
    probe = subprocess.run(
        [sys.executable, "-c", "from clipfields import cpu; print(cpu.has_bf16())"],
        env=env, capture_output=True, text=True, check=True,
    )  # fmt: skip
    assert probe.stdout.strip() == "False", probe.stdout + probe.stderr
    p = subprocess.run(
        [sys.executable, "-m", "clipfields", "train", str(tmp_path / "missing-ds"),
         "-o", str(tmp_path / "run"), "--precision", "bf16"],
        env=env, capture_output=True, text=True,
    )  # fmt: skip
    assert p.returncode == 2, p.stderr
    lines = [ln for ln in p.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1 and lines[0].startswith("error: "), p.stderr
    assert "bf16" in lines[0] and "Traceback" not in p.stderr
    assert not (tmp_path / "run").exists()


def test_extension_build_dir_is_keyed_by_isa(monkeypatch):
    """No binary compiled with -march=native for one CPU is loaded on another."""
    a = cpp.build_dir()
    monkeypatch.setattr(cpu, "signature", lambda: "AMD EPYC\navx avx2 fma")
    b = cpp.build_dir()
    monkeypatch.setattr(cpu, "signature", lambda: "Intel Xeon\namx_bf16 avx avx2 avx512f fma")
    c = cpp.build_dir()
    assert len({a, b, c}) == 3
    assert "-march=native" in cpp._CFLAGS
