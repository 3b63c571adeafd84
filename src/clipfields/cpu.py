"""What this CPU can run, probed once per process, and the kernels chosen from it.

The project's machines change CPU between sessions (an Intel Xeon with AMX one day, an AMD EPYC
with AVX2 only the next), and so do users'. Every CPU-dependent choice goes through this module:

- :func:`cpu_info` reads the model name and ISA flags (``/proc/cpuinfo``; the platform string
  elsewhere) and torch's own view (``torch.backends.cpu.get_cpu_capability()``).
- :func:`has_bf16` says whether bf16 GEMMs run natively: the CPU has bf16 matrix units
  (AMX-BF16 tiles or AVX512-BF16) **and** oneDNN can build a bf16 linear on it (a tiny probe,
  so a oneDNN limited by ``ONEDNN_MAX_CPU_ISA`` or a build without those kernels counts as no).
  Without them oneDNN refuses bf16 primitives ("could not create a primitive descriptor") and
  plain bf16 matmuls are emulated at ~1.5 GFLOP/s.
- :func:`require_bf16` is the clear refusal used where bf16 is asked for explicitly.
- :func:`has_int8_dot` says whether int8 GEMMs have dot-product units (VNNI, AMX-INT8); the
  feature store's int8 search picks its kernel from it.

Tests force the probe with :func:`override` so that both branches of every choice run on any
machine.
"""

from __future__ import annotations

import os
import platform
from contextlib import contextmanager
from dataclasses import dataclass, field
from functools import lru_cache
from pathlib import Path

from clipfields.errors import ClipFieldsError

#: ISA flags worth recording (``/proc/cpuinfo`` names), in the order they are reported.
ISA_FLAGS = (
    "sse4_2",
    "avx",
    "avx2",
    "fma",
    "f16c",
    "avx512f",
    "avx512bw",
    "avx512vl",
    "avx512_vnni",
    "avx_vnni",
    "avx512_bf16",
    "avx512_fp16",
    "amx_tile",
    "amx_bf16",
    "amx_int8",
)


@dataclass(frozen=True)
class CpuInfo:
    """This CPU as probed.

    Attributes:
        model: model name (``/proc/cpuinfo``'s "model name", or the platform string).
        flags: every ISA flag the kernel reports, lower case.
        torch_capability: torch's dispatch level (``"AVX512"``, ``"AVX2"``, ``"DEFAULT"``...).
        bf16: bf16 GEMMs run natively here (see :func:`has_bf16`).
        int8_dot: the CPU has int8 dot-product instructions (VNNI or AMX-INT8), which make
            ``torch._int_mm`` faster than float32 products (see :func:`has_int8_dot`).
    """

    model: str
    flags: frozenset[str] = field(repr=False)
    torch_capability: str
    bf16: bool
    int8_dot: bool = False

    @property
    def isa(self) -> list[str]:
        """The recorded :data:`ISA_FLAGS` this CPU has."""
        return [f for f in ISA_FLAGS if f in self.flags]

    @property
    def bf16_units(self) -> bool:
        """The CPU reports bf16 matrix units (AMX-BF16 or AVX512-BF16), whatever oneDNN says."""
        return bool({"amx_bf16", "avx512_bf16"} & self.flags)

    def describe(self) -> dict:
        """JSON-ready summary (bench reports, version output)."""
        return {
            "model": self.model,
            "isa": self.isa,
            "torch_capability": self.torch_capability,
            "bf16": self.bf16,
            "int8_dot": self.int8_dot,
        }


def _read_cpuinfo() -> tuple[str, frozenset[str]]:
    model, flags = None, None
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            key, _, val = line.partition(":")
            key = key.strip()
            if key == "model name" and model is None:
                model = val.strip()
            elif key in ("flags", "Features") and flags is None:
                flags = val.lower().split()
    except OSError:
        pass
    return model or platform.processor() or platform.machine(), frozenset(flags or ())


def signature() -> str:
    """CPU model and sorted ISA flags as read (never overridden): the key under which code
    compiled with ``-march=native`` is cached, so no binary built for one ISA is loaded on
    another (:func:`clipfields.field.cpp.build_dir`)."""
    model, flags = _read_cpuinfo()
    return model + "\n" + " ".join(sorted(flags))


def _onednn_bf16_works() -> bool:
    """Whether oneDNN builds and runs a bf16 linear here (what the trainer's bf16 heads use)."""
    import torch

    if not torch.backends.mkldnn.is_available():
        return False
    try:
        x = torch.ones(4, 8, dtype=torch.bfloat16)
        w = torch.ones(16, 8, dtype=torch.bfloat16)
        b = torch.zeros(16, dtype=torch.bfloat16)
        if hasattr(torch.ops.mkldnn, "_linear_pointwise"):
            y = torch.ops.mkldnn._linear_pointwise(x, w, b, "none", [], "")
        else:
            y = torch.nn.functional.linear(x, w, b)
        return bool(float(y[0, 0]) == 8.0)
    except Exception:
        return False


_OVERRIDE: dict[str, object] = {}


@lru_cache(maxsize=1)
def _probe() -> CpuInfo:
    import torch

    model, flags = _read_cpuinfo()
    units = bool({"amx_bf16", "avx512_bf16"} & flags) or _torch_reports_bf16(torch)
    return CpuInfo(
        model=model,
        flags=flags,
        torch_capability=str(torch.backends.cpu.get_cpu_capability()),
        bf16=units and _onednn_bf16_works(),
        int8_dot=bool(INT8_DOT_FLAGS & flags),
    )


def _torch_reports_bf16(torch) -> bool:
    for probe in ("_is_amx_tile_supported", "_is_avx512_bf16_supported"):
        fn = getattr(torch.cpu, probe, None)
        try:
            if fn is not None and fn():
                return True
        except Exception:  # pragma: no cover - probe missing/failing on exotic builds
            pass
    return False


def cpu_info() -> CpuInfo:
    """This CPU (probed once per process; :func:`override` replaces fields in tests)."""
    info = _probe()
    if _OVERRIDE:
        info = CpuInfo(**{**info.__dict__, **_OVERRIDE})
    return info


def has_bf16() -> bool:
    """Whether bf16 GEMMs run natively on this CPU (matrix units and a working oneDNN path)."""
    return cpu_info().bf16


#: ISA flags of int8 dot-product units. Without them (AVX2 only) torch's int8 GEMM widens
#: pairs of bytes in several instructions: measured on an AMD EPYC (Zen 2), ``torch._int_mm``
#: of ``[65536,32] x [32,2]`` took 3.0 ms, converting the codes to float32 and multiplying in
#: numpy 0.6 ms; on an Intel Xeon with AMX the integer kernel was the faster of the two.
INT8_DOT_FLAGS = frozenset({"avx512_vnni", "avx_vnni", "amx_int8"})


def has_int8_dot() -> bool:
    """Whether int8 GEMMs have dot-product units here (VNNI or AMX-INT8): the store's int8
    search (:mod:`clipfields.store`) uses ``torch._int_mm`` only then."""
    return cpu_info().int8_dot


def require_bf16(what: str) -> None:
    """Raise :class:`ClipFieldsError` naming ``what`` (the config setting that asked for bf16,
    e.g. ``"TrainConfig.precision='bf16'"``) when bf16 cannot run here."""
    if has_bf16():
        return
    info = cpu_info()
    why = (
        "oneDNN cannot build bf16 kernels here"
        + (
            f" (ONEDNN_MAX_CPU_ISA={os.environ['ONEDNN_MAX_CPU_ISA']})"
            if os.environ.get("ONEDNN_MAX_CPU_ISA")
            else ""
        )  # fmt: skip
        if info.bf16_units
        else "it has no bf16 matrix units (AMX-BF16 or AVX512-BF16)"
    )
    raise ClipFieldsError(
        f"{what} cannot run on this CPU ({info.model}): {why}; use 'auto' (picks fp32 "
        "here) or 'fp32'"
    )


@contextmanager
def override(**fields):
    """Pretend this CPU has other :class:`CpuInfo` fields for the block (tests), e.g.
    ``with override(bf16=False): ...``."""
    prev = dict(_OVERRIDE)
    _OVERRIDE.update(fields)
    try:
        yield
    finally:
        _OVERRIDE.clear()
        _OVERRIDE.update(prev)
