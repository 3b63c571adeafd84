"""The machine's own limits, measured in the same run as our numbers.

Every timed number of ``python -m benchmarks.runner`` is reported next to a floor derived from
these:

- memory bandwidth (a large ``numpy`` copy, one thread or all, bytes read + written per
  second);
- random-gather rate: rows of a hash-grid-sized table (``[rows, 8] float32``, ~490 MiB for the
  paper config, on 2 MiB pages like the real table) fetched at random per second by the C++
  microkernel :func:`clipfields.field.cpp.gather_rows` (the hash grid kernel's threads and
  software prefetch, nothing else per row), with the kernel's access pattern: uniform within
  one hashed level's rows at a time, level after level (random access within one 32 MiB level
  is 1.3-1.5x cheaper than over the whole table: TLB reach, caches). ``np.take`` /
  ``index_select`` (uniform) only when the extension cannot be built
  (``measure()["gather_method"]`` says which) -> the hash grid's forward+backward floor,
  :func:`hashgrid_floor`: a lower bound counting the 64-byte lines each lookup must touch;
- matrix-multiply throughput (fp32 and bf16) at the heads' shapes -> the heads' floor.

A training step's floor (:func:`train_step_floor`) adds the three: the heads' FLOPs at the
matmul rate, the hash grid's floor and the optimisers' bytes at the memory bandwidth
(:func:`optimizer_floor`).
"""

from __future__ import annotations

import time
from concurrent.futures import ThreadPoolExecutor

import numpy as np
import torch

from clipfields.field import HashGridConfig, cpp


def _best_time(fn, repeats: int) -> float:
    fn()
    best = float("inf")
    for _ in range(repeats):
        t = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - t)
    return best


def memory_bandwidth(mib: int = 512, repeats: int = 3) -> float:
    """Bytes per second of a large array copy (read + write counted): the best of one thread
    and all of torch's threads at once, each copying its own share (one thread alone reaches
    about half of what two do on the development machine, and the kernels use all)."""
    a = np.ones(mib * (1 << 20) // 8, np.float64)
    b = np.empty_like(a)
    threads = max(1, torch.get_num_threads())
    t = _best_time(lambda: np.copyto(b, a), repeats)
    if threads > 1:
        pairs = list(zip(np.array_split(a, threads), np.array_split(b, threads), strict=True))
        with ThreadPoolExecutor(threads) as pool:  # np.copyto releases the GIL
            t = min(t, _best_time(lambda: list(pool.map(lambda p: np.copyto(p[1], p[0]), pairs)),
                                  repeats))  # fmt: skip
    return 2 * a.nbytes / t


PREFETCH_DISTANCES = (32, 64, 128, 256)
"""Prefetch distances (rows ahead) tried by :func:`gather_rate_cpp`; the best rate is kept. The hash
grid kernel prefetches 8 points x 8 corners = 64 rows ahead."""


def _gather_table(rows: int, features: int) -> torch.Tensor:
    """A ``[rows, features] float32`` table on 2 MiB pages when possible, as the bench's table
    (:func:`clipfields.field.cpp.use_hugepages_`, applied before the pages are first touched,
    which spares its copy)."""

    table = torch.empty(rows, features, dtype=torch.float32)
    cpp.load_extension().advise_hugepages(table)  # False (nothing changed) without THP
    return table.fill_(1.0)  # the values do not matter, the pages must exist


def level_windows(config=None) -> list[tuple[int, int]]:
    """``[(first row, end row)]`` of each *hashed* level of ``config``'s stacked table."""

    offsets, _, dense = (config or HashGridConfig()).level_layout()
    return [(offsets[i], offsets[i + 1]) for i, d in enumerate(dense) if not d]


def gather_indices(
    rows: int, n: int, windows: list[tuple[int, int]] | None = None, block: int = 1 << 16, seed=1
) -> torch.Tensor:
    """``[n] int64`` random row indices: uniform over ``[0, rows)`` without ``windows``; with
    them, the hash grid kernel's pattern: blocks of ``block`` indices uniform within one window
    (a hashed level's rows), the windows in turn (the kernel works on one level at a time:
    ~50k random x-pairs per level and batch in the forward, ~100k rows in the backward)."""
    rng = np.random.default_rng(seed)
    if not windows:
        return torch.from_numpy(rng.integers(0, rows, n, dtype=np.int64))
    parts, k, total = [], 0, 0
    while total < n:
        lo, hi = windows[k % len(windows)]
        m = min(block, n - total)
        parts.append(rng.integers(lo, hi, m, dtype=np.int64))
        total, k = total + m, k + 1
    return torch.from_numpy(np.concatenate(parts))


def gather_rate_cpp(
    rows: int,
    features: int = 8,
    n: int = 1 << 21,
    repeats: int = 3,
    distances: tuple[int, ...] = PREFETCH_DISTANCES,
    windows: list[tuple[int, int]] | None = None,
) -> tuple[float, int]:
    """``(rows per second, prefetch distance)``: the best rate of
    :func:`clipfields.field.cpp.gather_rows` fetching ``n`` rows at random int64 indices
    (:func:`gather_indices`: uniform, or level by level with ``windows``) from a
    ``[rows, features] float32`` table (huge pages when available), best of ``repeats`` after a
    warm-up, over the prefetch ``distances``, with fresh indices every pass. A faster gather
    can only lower the floors built on it. Raises
    :class:`clipfields.field.cpp.ExtensionBuildError` without the extension.
    """

    cpp.load_extension()  # raises ExtensionBuildError before the table is allocated
    table = _gather_table(rows, features)
    best_rate, best_d, seed = 0.0, distances[0], 1
    for d in distances:
        for rep in range(repeats + 1):  # the first is the warm-up
            # fresh indices every time, as the bench draws fresh points: replaying the same
            # ones would time lines left in the cache by the previous pass (seen: 5x faster)
            idx = gather_indices(rows, n, windows, seed=seed)
            seed += 1
            t = time.perf_counter()
            cpp.gather_rows(table, idx, d)
            t = time.perf_counter() - t
            if rep and n / t > best_rate:
                best_rate, best_d = n / t, d
    return best_rate, best_d


def gather_rate_numpy(rows: int, features: int = 8, n: int = 1 << 21, repeats: int = 3) -> float:
    """Rows per second gathered at random from a ``[rows, features] float32`` table by
    ``np.take`` (one per thread, each on its own share of the indices, all threads at once) or
    torch ``index_select``, the best of both. Per-row overhead makes this slower than the C++
    kernel's own access pattern: it is only the fallback when the extension cannot be built."""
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


def gather_measure(
    rows: int,
    features: int = 8,
    n: int = 1 << 21,
    repeats: int = 3,
    windows: list[tuple[int, int]] | None = None,
) -> dict:
    """``{"gather_rows_per_s", "gather_method", "gather_prefetch_distance"}``: the C++ microkernel
    (``"cpp-prefetch"``, :func:`gather_rate_cpp`) or, when the extension cannot be built,
    numpy/torch (``"numpy"``, uniform indices, distance None)."""

    try:
        rate, d = gather_rate_cpp(rows, features, n, repeats, windows=windows)
        return {"gather_rows_per_s": rate, "gather_method": "cpp-prefetch",
                "gather_prefetch_distance": d}  # fmt: skip
    except cpp.ExtensionBuildError:
        rate = gather_rate_numpy(rows, features, n, repeats)
        return {"gather_rows_per_s": rate, "gather_method": "numpy",
                "gather_prefetch_distance": None}  # fmt: skip


def matmul_flops(m: int, k: int, n: int, dtype=torch.float32, repeats: int = 5) -> float:
    """FLOP/s of ``[m,k] @ [k,n]`` in ``dtype`` with torch on the CPU."""
    a = torch.randn(m, k).to(dtype)
    b = torch.randn(k, n).to(dtype)
    t = _best_time(lambda: a @ b, repeats)
    return 2 * m * k * n / t


def measure(quick: bool = False, table_rows: int | None = None) -> dict:
    """All limits as a dict (bytes/s, rows/s, FLOP/s), plus ``gather_method`` (``"cpp-prefetch"``
    or ``"numpy"``) and ``gather_prefetch_distance`` (rows ahead; None for numpy)."""

    cfg = HashGridConfig()
    rows = table_rows or cfg.level_layout()[0][-1]
    windows = level_windows(cfg) if rows == cfg.level_layout()[0][-1] else None
    r = 2 if quick else 4
    out = {
        "threads": torch.get_num_threads(),
        "memory_bandwidth_Bps": memory_bandwidth(128 if quick else 512, r),
        # the kernel's pattern (level by level) on the grid's table, uniform on another size
        **gather_measure(rows, cfg.features, 1 << (19 if quick else 21), r, windows),
        "table_rows": rows,
    }
    m = 12544
    for name, dtype in (("fp32", torch.float32), ("bf16", torch.bfloat16)):
        out[f"matmul_{name}_flops"] = matmul_flops(m, 600, 768, dtype, r)
    return out


LINE_BYTES = 64


def _line_counts(features: int, element_bytes: int = 4) -> tuple[int, int]:
    """``(lines per cell and level, most lines one random row can touch)`` for rows of
    ``features * element_bytes`` bytes in a 64-byte aligned table (see :func:`hashgrid_floor`)."""
    b = features * element_bytes
    per_cell = 4 * -(-2 * b // LINE_BYTES)  # 4 x-pairs, each 2b contiguous bytes at best
    if LINE_BYTES % b == 0 or b % LINE_BYTES == 0:
        per_row = max(1, b // LINE_BYTES)  # aligned rows never straddle a line
    else:
        per_row = (b + LINE_BYTES - 2) // LINE_BYTES + 1  # worst placement of b bytes
    return per_cell, per_row


def hashgrid_floor(limits: dict, batch: int, config=None) -> dict:
    """A lower bound on the hash grid's forward+backward time, and what it is made of.

    What any implementation must do, per point and per *hashed* level:

    - forward: read the 8 corner rows from the table. They come as 4 pairs of x-neighbours
      ``(x, y, z), (x+1, y, z)``; corners that differ in y or z hash to unrelated rows, and only
      an x-pair can share a 64-byte line (``h = x ^ y*P1 ^ z*P2``: x and x+1 differ in the low
      bits only; two unrelated rows share a line only by a hash collision, ~1e-5 per point and
      level, ignored). A pair is ``2 * F * 4`` contiguous bytes at best, so a cell touches at
      least ``4 * ceil(2 * F * 4 / 64)`` distinct lines: 4 for F = 8 (32-byte rows, 2 per line;
      reached only when every x-pair falls into one aligned line; with the line-aligned level
      offsets of :meth:`~clipfields.field.hashgrid.HashGridConfig.level_layout` that happens
      for the pairs with x even, about half of them), 8 for F = 16.
    - backward: read-modify-write the same number of lines of the gradient buffer (a separate
      array, so no line is shared with the forward's).
    - a line touched again by another point of the same batch and level may be a cache hit, so
      per level only the expected number of *distinct* lines counts:
      ``n * (1 - (1 - 1/n) ** (c * batch))`` for ``c`` lines per cell drawn from the level's
      ``n = rows * F * 4 / 64`` lines (4.6% below ``c * batch`` for the paper config at batch
      12,544). Dense coarse levels (at most ``2**log2_table_size`` rows, ~10 MB in all, mostly
      cached) count as free, and so does all arithmetic.

    Each of these lines is one random access, and costs at least ``1 / (gather_rows_per_s *
    k)``: the measured random-gather rate (a table of the grid's size, level by level as the
    kernel goes), with ``k`` the most lines one random row can touch (k = 1 for power-of-two
    rows up to 64 bytes: a random 32-byte row is exactly one line). An x-pair that straddles
    two *adjacent* lines may cost little more than one (the L2 fetches 128-byte line pairs), so
    counting one line per x-pair, not two, is what keeps this a bound. All lines together also
    cost at least ``lines * 64 / memory_bandwidth_Bps`` as far as they come from DRAM (a
    machine with a large L3 may serve some from there; the gather rate then rises, and this
    term, usually half the other or less, could overstate). The floor is the larger of the two
    terms. The table is assumed float32 and 64-byte aligned (torch's allocator). Not counted,
    so the kernel stays well above the floor: about 6 rather than 4 distinct lines per point and
    level in practice (only the x-pairs with x even share a line), the corner
    and weight arithmetic, the backward's zeroing of the previous rows and its row list.

    Returns:
        ``floor_ms``, ``lines`` (forward + backward, expected distinct), ``lines_per_cell``,
        ``hashed_levels``, ``latency_ms``, ``bandwidth_ms`` and ``assumption`` (a short text).
    """

    config = config or HashGridConfig()
    _, sizes, dense = config.level_layout()
    per_cell, per_row = _line_counts(config.features)
    row_bytes = config.features * 4
    lines = 0.0
    hashed = 0
    for size, is_dense in zip(sizes, dense, strict=True):
        if is_dense:
            continue
        hashed += 1
        n = max(1.0, size * row_bytes / LINE_BYTES)
        k = per_cell * batch
        # expected distinct lines among k uniform draws from n; -expm1(k*log1p(-1/n)) is
        # 1 - (1 - 1/n)**k without cancellation
        distinct = n * -np.expm1(k * np.log1p(-1.0 / n)) if n > 1 else 1.0
        lines += 2 * min(float(k), float(distinct))  # forward (table) + backward (gradient)
    latency_s = lines / (limits["gather_rows_per_s"] * per_row)
    bandwidth_s = lines * LINE_BYTES / limits["memory_bandwidth_Bps"]
    return {
        "floor_ms": 1e3 * max(latency_s, bandwidth_s),
        "lines": lines,
        "lines_per_cell": per_cell,
        "hashed_levels": hashed,
        "latency_ms": 1e3 * latency_s,
        "bandwidth_ms": 1e3 * bandwidth_s,
        "assumption": (
            f"{per_cell} distinct 64 B lines per point and hashed level (x-pairs share a line "
            "at best), forward + backward, repeats within a level free, dense levels free; "
            "max(lines / gather rate, lines * 64 B / bandwidth)"
        ),
    }


def hashgrid_floor_s(limits: dict, batch: int, config=None) -> float:
    """Lower bound on the hash grid's forward+backward time in seconds (:func:`hashgrid_floor`)."""
    return hashgrid_floor(limits, batch, config)["floor_ms"] / 1e3


def heads_flops(batch: int, dims: list[int], hidden=600, in_dim=144) -> float:
    """FLOPs of the plain heads' forward+backward: 3x the forward's ``2 m k n`` products (the
    backward's two GEMMs per layer); the losses' products are not counted."""
    return sum(2 * batch * (in_dim * hidden + hidden * d) for d in dims) * 3


def heads_floor_s(
    limits: dict, batch: int, dims: list[int], hidden=600, in_dim=144, bf16=False, flops=None
):
    """Lower bound for the heads' forward+backward at measured matmul throughput: ``flops``
    (default :func:`heads_flops`, the plain heads) / the fp32 or bf16 matmul rate."""
    if flops is None:
        flops = heads_flops(batch, dims, hidden, in_dim)
    key = "matmul_bf16_flops" if bf16 else "matmul_fp32_flops"
    return flops / limits[key]


def optimizer_floor(limits: dict, batch: int, config=None, head_params: int = 0) -> dict:
    """A lower bound on the optimiser steps of a training step (lazy table Adam + the heads'
    Adam), at the measured memory bandwidth.

    Every parameter the step updates is read with its gradient and both moments and written
    back with both moments (7 x 4 bytes a float32 element): the heads' ``head_params`` and the
    table rows the batch touches. Touched rows per level are the expected distinct rows among
    ``8 * batch`` uniform draws from the level's rows (8 corners a point; the bench's points
    are uniform in the box), ``n * (1 - (1 - 1/n) ** (8 * batch))``, dense levels included.
    Bytes are counted, not 64-byte lines (a random 32-byte row is half a line), and the row
    list and the zeroing of the gradient are not counted: a bound, not an estimate.

    Returns:
        ``floor_ms``, ``table_rows`` (expected touched), ``bytes``, ``assumption``.
    """

    config = config or HashGridConfig()
    _, sizes, _ = config.level_layout()
    rows = 0.0
    for n in sizes:
        k = 8 * batch
        rows += float(n * -np.expm1(k * np.log1p(-1.0 / n))) if n > 1 else 1.0
    elements = rows * config.features + head_params
    nbytes = 7 * 4 * elements
    return {
        "floor_ms": 1e3 * nbytes / limits["memory_bandwidth_Bps"],
        "table_rows": rows,
        "bytes": nbytes,
        "assumption": "touched table rows + head parameters: param, grad, 2 moments read, "
        "param, 2 moments written (7 x 4 B an element) at the copy bandwidth",
    }


def train_step_floor(
    limits: dict,
    batch: int,
    heads_flops: float,
    head_params: int,
    grid_config=None,
    bf16: bool = False,
) -> dict:
    """Lower bound on a whole training step: the heads' ``heads_flops`` at the measured matmul
    rate (fp32, or bf16 with ``bf16``) + the hash grid's forward+backward floor
    (:func:`hashgrid_floor`) + the optimisers' floor (:func:`optimizer_floor`).

    Returns:
        ``floor_ms`` and its parts ``heads_ms``, ``grid_ms``, ``optimizer_ms``.
    """
    key = "matmul_bf16_flops" if bf16 else "matmul_fp32_flops"
    heads_ms = 1e3 * heads_flops / limits[key]
    grid_ms = hashgrid_floor(limits, batch, grid_config)["floor_ms"]
    opt_ms = optimizer_floor(limits, batch, grid_config, head_params)["floor_ms"]
    return {
        "floor_ms": heads_ms + grid_ms + opt_ms,
        "heads_ms": heads_ms,
        "grid_ms": grid_ms,
        "optimizer_ms": opt_ms,
    }
