"""The machine's own limits, measured in the same run as our numbers.

Every timed number in ``clipfields bench`` is reported next to a floor derived from these:
- memory bandwidth (a large ``numpy`` copy, bytes read + written per second);
- random-gather rate: rows of a hash-grid-sized table (``[rows, 8] float32``, ~490 MiB for the
  paper config) fetched at random indices per second -> the hash grid's forward+backward floor;
- matrix-multiply throughput (fp32 and bf16) at the heads' shapes -> the heads' floor.
"""

from __future__ import annotations

import time
from concurrent.futures import ThreadPoolExecutor

import numpy as np
import torch


def _best_time(fn, repeats: int) -> float:
    fn()
    best = float("inf")
    for _ in range(repeats):
        t = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - t)
    return best


def memory_bandwidth(mib: int = 512, repeats: int = 3) -> float:
    """Bytes per second of a large array copy (read + write counted)."""
    a = np.ones(mib * (1 << 20) // 8, np.float64)
    b = np.empty_like(a)
    t = _best_time(lambda: np.copyto(b, a), repeats)
    return 2 * a.nbytes / t


def gather_rate(rows: int, features: int = 8, n: int = 1 << 21, repeats: int = 3) -> float:
    """Rows per second gathered at random from a ``[rows, features] float32`` table, i.e. the
    memory-latency-bound cost of a hash grid lookup. One ``np.take`` per thread, each on its own
    share of the indices, all threads at once (the best of numpy and torch ``index_select``)."""
    table = np.random.default_rng(0).random((rows, features), dtype=np.float32)
    idx = np.random.default_rng(1).integers(0, rows, n)
    threads = max(1, torch.get_num_threads())
    parts = np.array_split(idx, threads)
    pool = ThreadPoolExecutor(threads)

    def np_gather():
        list(pool.map(lambda p: np.take(table, p, axis=0), parts))

    tt, ti = torch.from_numpy(table), torch.from_numpy(idx)
    best = min(_best_time(np_gather, repeats), _best_time(lambda: tt.index_select(0, ti), repeats))
    pool.shutdown()
    return n / best


def matmul_flops(m: int, k: int, n: int, dtype=torch.float32, repeats: int = 5) -> float:
    """FLOP/s of ``[m,k] @ [k,n]`` in ``dtype`` with torch on the CPU."""
    a = torch.randn(m, k).to(dtype)
    b = torch.randn(k, n).to(dtype)
    t = _best_time(lambda: a @ b, repeats)
    return 2 * m * k * n / t


def measure(quick: bool = False, table_rows: int | None = None) -> dict:
    """All limits as a dict (bytes/s, rows/s, FLOP/s)."""
    from clipfields.field.hashgrid import HashGridConfig

    cfg = HashGridConfig()
    rows = table_rows or cfg.level_layout()[0][-1]
    r = 2 if quick else 4
    out = {
        "threads": torch.get_num_threads(),
        "memory_bandwidth_Bps": memory_bandwidth(128 if quick else 512, r),
        "gather_rows_per_s": gather_rate(rows, cfg.features, 1 << (19 if quick else 21), r),
        "table_rows": rows,
    }
    m = 12544
    for name, dtype in (("fp32", torch.float32), ("bf16", torch.bfloat16)):
        out[f"matmul_{name}_flops"] = matmul_flops(m, 600, 768, dtype, r)
    return out


def hashgrid_floor_s(limits: dict, batch: int, config=None) -> float:
    """Random-access estimate of hash grid forward+backward time: for each point and each
    *hashed* level, 8 corner rows gathered at random (forward) and scattered (backward) at the
    measured random-gather rate. Dense coarse levels are left out (they stay in cache); corner
    rows that share a cache line make it possible to beat this estimate."""
    from clipfields.field.hashgrid import HashGridConfig

    config = config or HashGridConfig()
    hashed = sum(not d for d in config.level_layout()[2])
    return 2 * batch * hashed * 8 / limits["gather_rows_per_s"]


def heads_floor_s(limits: dict, batch: int, dims: list[int], hidden=600, in_dim=144, bf16=False):
    """Lower bound for the heads' forward+backward (3x the forward FLOPs) at measured matmul
    throughput."""
    flops = sum(2 * batch * (in_dim * hidden + hidden * d) for d in dims) * 3
    key = "matmul_bf16_flops" if bf16 else "matmul_fp32_flops"
    return flops / limits[key]
