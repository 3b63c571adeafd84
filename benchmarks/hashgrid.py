"""Hash grid benchmark: C++ kernel vs the PyTorch reference, and TableAdam, at the paper config.

``python -m benchmarks.hashgrid [--quick]`` prints a table; :func:`run` returns the numbers
(used by ``python -m benchmarks.runner``). Paper config: 18 levels x 8 features, 2**20 rows per
hashed level, base resolution 16, scale 2 (3 dense + 15 hashed levels, 490 MiB float32 table);
batch 12,544 uniform random points in ``[0,1]^3``.

Each timing is the median (and min) over N repetitions after warm-up, in milliseconds of wall
time, with fresh points every repetition. ``fwd+bwd`` is ``grid(x)`` then ``out.backward(g)`` with
``table.grad`` set to None before, exactly as in training. Wall times on a shared machine are
noisy; the 1-minute load average at the start and end is reported next to them.
"""

from __future__ import annotations

import argparse
import os
import resource
import statistics
import time

import torch

from clipfields.field import HashGrid, HashGridConfig, cpp
from clipfields.field.optim import TableAdam

BATCH = 12544


def _stats(samples: list[float], cpu: list[float] | None = None) -> dict:
    ms = [1e3 * s for s in samples]
    r = {"median_ms": statistics.median(ms), "min_ms": min(ms), "n": len(ms)}
    if cpu:
        # process CPU time (all threads): on a shared, overloaded machine wall time includes
        # waiting for a core; cpu_ms / threads is then the better estimate of the work.
        r["cpu_median_ms"] = 1e3 * statistics.median(cpu)
    return r


def _time_grid(grid: HashGrid, reps: int, warmup: int, opt=None) -> dict:
    """Forward, backward and forward+backward of ``grid`` (and ``opt.step()`` when given)."""
    g = torch.Generator().manual_seed(0)
    fwd, bwd, both, step = [], [], [], []
    cf, cb, cboth, cs = [], [], [], []
    cpu = time.process_time
    for i in range(warmup + reps):
        x = torch.rand(BATCH, 3, generator=g)
        go = torch.randn(BATCH, grid.out_dim, generator=g)
        grid.table.grad = None
        t0, c0 = time.perf_counter(), cpu()
        out = grid(x)
        t1, c1 = time.perf_counter(), cpu()
        out.backward(go)
        t2, c2 = time.perf_counter(), cpu()
        if opt is not None:
            opt.step()
        t3, c3 = time.perf_counter(), cpu()
        if i >= warmup:
            fwd.append(t1 - t0)
            bwd.append(t2 - t1)
            both.append(t2 - t0)
            step.append(t3 - t2)
            cf.append(c1 - c0)
            cb.append(c2 - c1)
            cboth.append(c2 - c0)
            cs.append(c3 - c2)
    r = {
        "forward": _stats(fwd, cf),
        "backward": _stats(bwd, cb),
        "forward_backward": _stats(both, cboth),
    }
    if opt is not None:
        r["optimizer_step"] = _stats(step, cs)
    return r


def _time_steps(opt, grid: HashGrid, reps: int, warmup: int) -> dict:
    """``opt.step()`` alone, after a fresh backward each time (backward not timed)."""
    g = torch.Generator().manual_seed(1)
    ts, cs, rows = [], [], 0
    for i in range(warmup + reps):
        x = torch.rand(BATCH, 3, generator=g)
        opt.zero_grad()
        grid(x).sum().backward()
        t0, c0 = time.perf_counter(), time.process_time()
        opt.step()
        if i >= warmup:
            ts.append(time.perf_counter() - t0)
            cs.append(time.process_time() - c0)
            rows = opt.last_step_info.get("rows", 0) if hasattr(opt, "last_step_info") else rows
    r = _stats(ts, cs)
    r["rows_updated"] = rows
    return r


def run(quick: bool = False) -> dict:
    """Run the benchmark; returns nested dicts of numbers (milliseconds, MiB, ratios)."""

    reps, ref_reps, opt_reps = (8, 2, 5) if quick else (30, 5, 10)
    cfg = HashGridConfig()
    load0 = os.getloadavg()[0]
    torch.manual_seed(0)
    t0 = time.perf_counter()
    cpp.load_extension()
    build_s = time.perf_counter() - t0
    result: dict = {
        "config": {
            "levels": cfg.levels,
            "features": cfg.features,
            "log2_table_size": cfg.log2_table_size,
            "batch": BATCH,
            "table_mib": cfg.level_layout()[0][-1] * cfg.features * 4 / 2**20,
            "threads": torch.get_num_threads(),
        },
        "extension_load_s": build_s,
    }
    grid = HashGrid(cfg, backend="cpp")
    result["table_on_hugepages"] = cpp.use_hugepages_(grid.table)
    result["cpp"] = _time_grid(grid, reps, warmup=3)
    lazy = TableAdam(grid.table, lazy=True)
    result["cpp_with_lazy_adam"] = _time_grid(grid, reps, warmup=3, opt=lazy)
    result["table_adam_lazy"] = _time_steps(lazy, grid, opt_reps, warmup=2)
    del lazy
    dense = TableAdam(grid.table, lazy=False)
    result["table_adam_dense"] = _time_steps(dense, grid, max(3, opt_reps // 2), warmup=1)
    del dense
    if not quick:
        tadam = torch.optim.Adam([grid.table], lr=1e-4, weight_decay=3e-3)
        result["torch_adam_dense"] = _time_steps(tadam, grid, 3, warmup=1)
        del tadam
    ref = HashGrid(cfg, backend="torch")
    ref.table.data = grid.table.data
    result["torch_reference"] = _time_grid(ref, ref_reps, warmup=1)
    c, r = result["cpp"], result["torch_reference"]
    result["speedup_forward_backward"] = (
        r["forward_backward"]["median_ms"] / c["forward_backward"]["median_ms"]
    )
    result["speedup_forward"] = r["forward"]["median_ms"] / c["forward"]["median_ms"]
    result["lazy_vs_dense_step"] = (
        result["table_adam_dense"]["median_ms"] / result["table_adam_lazy"]["median_ms"]
    )
    result["peak_rss_mib"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    result["load_average_1min"] = {"start": load0, "end": os.getloadavg()[0]}
    result["target_forward_backward_ms"] = 30.0
    result["meets_target"] = c["forward_backward"]["median_ms"] <= 30.0
    return result


def compare_layouts(rounds: int = 3, reps: int = 12, *, grid: dict | None = None,
                    warmup: int = 3) -> dict:  # fmt: skip
    """Forward+backward of the paper grid (or ``HashGridConfig(**grid)``) with line-aligned
    level offsets (the default) and without (``line_align=False``, the layout of runs saved
    before it), interleaved in one process so that both see the same machine; median ms per
    round, and the mean ratio."""

    out: dict = {"aligned": [], "unaligned": []}
    for _ in range(rounds):
        for name, align in (("unaligned", False), ("aligned", True)):
            g = HashGrid(HashGridConfig(**(grid or {}), line_align=align), backend="cpp")
            cpp.use_hugepages_(g.table)
            out[name].append(_time_grid(g, reps, warmup=warmup)["forward_backward"]["median_ms"])
            del g
    out["aligned_over_unaligned"] = statistics.mean(
        a / u for a, u in zip(out["aligned"], out["unaligned"], strict=True)
    )
    return out


def format_table(r: dict) -> str:
    rows = [("what", "median ms", "min ms", "cpu ms", "n")]

    def add(name, s):
        c = s.get("cpu_median_ms")
        cs = "-" if c is None else f"{c:.1f}"
        rows.append((name, f"{s['median_ms']:.1f}", f"{s['min_ms']:.1f}", cs, str(s["n"])))

    for part in ("forward", "backward", "forward_backward"):
        add(f"cpp {part}", r["cpp"][part])
    for part in ("forward", "backward", "forward_backward", "optimizer_step"):
        add(f"cpp + lazy TableAdam: {part}", r["cpp_with_lazy_adam"][part])
    for part in ("forward", "backward", "forward_backward"):
        add(f"torch reference {part}", r["torch_reference"][part])
    add(f"TableAdam lazy step ({r['table_adam_lazy']['rows_updated']} rows)", r["table_adam_lazy"])
    add("TableAdam dense step", r["table_adam_dense"])
    if "torch_adam_dense" in r:
        add("torch.optim.Adam step (dense, default)", r["torch_adam_dense"])
    w = [max(len(row[i]) for row in rows) for i in range(5)]
    lines = ["  ".join(c.ljust(w[i]) if i == 0 else c.rjust(w[i]) for i, c in enumerate(row))
             for row in rows]  # fmt: skip
    lines.insert(1, "-" * len(lines[0]))
    la = r["load_average_1min"]
    lines += [
        "",
        f"speed-up over reference: forward+backward x{r['speedup_forward_backward']:.0f}, "
        f"forward x{r['speedup_forward']:.0f}",
        f"lazy vs dense TableAdam step: x{r['lazy_vs_dense_step']:.0f}",
        f"forward+backward target <= 30 ms: {'met' if r['meets_target'] else 'NOT met'}",
        "cpu ms: median process CPU time over all threads (wall time on a loaded machine "
        "includes waiting for a core)",
        f"table on 2 MiB pages (cpp.use_hugepages_): {r['table_on_hugepages']}",
        f"peak RSS {r['peak_rss_mib']:.0f} MiB; threads {r['config']['threads']}; "
        f"load average {la['start']:.1f} -> {la['end']:.1f}",
    ]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m benchmarks.hashgrid", description=__doc__)
    ap.add_argument("--quick", action="store_true", help="fewer repetitions")
    ap.add_argument("--json", help="also write the numbers to this JSON file")
    ap.add_argument("--compare-layouts", action="store_true",
                    help="only time line-aligned against unaligned level offsets (A/B)")  # fmt: skip
    args = ap.parse_args(argv)
    if args.compare_layouts:
        c = compare_layouts()
        for name in ("unaligned", "aligned"):
            print(f"{name:>9} forward+backward median ms per round: "
                  + ", ".join(f"{v:.1f}" for v in c[name]))  # fmt: skip
        print(f"aligned / unaligned: {c['aligned_over_unaligned']:.3f}")
        return 0
    r = run(quick=args.quick)
    print(format_table(r))
    if args.json:
        import json

        with open(args.json, "w") as f:
            json.dump(r, f, indent=2)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
