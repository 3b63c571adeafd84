"""Benchmark of one full training step in the paper's configuration.

Paper config: hash grid 18 levels x 8 features, 2**20 rows per hashed level (~490 MiB table),
heads hidden 600, semantic 768-d (Sentence-BERT) and visual 512-d (CLIP), batch 12,544 points,
Adam (the table's optimiser is :class:`clipfields.field.optim.TableAdam` when it exists). The
dataset is synthetic: 40 labels with random unit 768-d text embeddings, 300 views with random
unit 512-d CLIP embeddings, points uniform in a 4 m box. 300 views per batch is pessimistic for
the visual loss (its cost grows with the unique views in a batch; a real capture has one view
per frame, the APC scene 15): ``--views 15`` measures that case.

It times the *trainer's own* step (:meth:`clipfields.train.Trainer.train_step`, the code
``clipfields train`` runs), with the breakdown that method records: grid forward, heads forward,
losses, heads+losses backward, grid backward, optimiser. The hash grid backend is whatever
``HashGrid(backend="auto")`` picks, so the C++ kernel is used as soon as it builds.

The faster settings are timed too, at the same batch (:func:`faster_presets`): ``--preset fast``
(a learning-rate change only) and the demo's compact field.

Targets (issue 4): step <= 250 ms (>= 50,000 points/s), peak RSS <= 4 GB.

Threads: torch's default (one per core). On a machine shared with other busy processes, the
OpenMP threads of a 2-thread step wait on each other whenever one is descheduled: measured here at
load ~3 on 2 cores, ``--threads 1`` was ~2.7x faster in wall time than 2 threads (the 2 threads
burned ~3x the CPU); on a quiet machine 2 threads are ~1.8x faster. The result reports both the
wall time and the CPU time per thread, with the load average.

Usage: ``python -m clipfields.bench.train [--quick] [--json] [--views V] [--threads T]``.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import sys
import time

import numpy as np
import torch

STEP_TARGET_S = 0.250
POINTS_PER_S_TARGET = 50_000
POINTS_PER_S_AIM = 100_000
RSS_TARGET_GB = 4.0
BATCH = 12544


def synthetic_dataset(n: int = 200_000, labels: int = 40, views: int = 300, seed: int = 0):
    """A :class:`~clipfields.dataset.PointDataset` with the paper's embedding sizes."""
    from clipfields.dataset import PointDataset

    rng = np.random.default_rng(seed)
    xyz = rng.uniform(-2, 2, (n, 3)).astype(np.float32)
    text = rng.normal(size=(labels, 768)).astype(np.float32)
    clip = rng.normal(size=(views, 512)).astype(np.float32)
    points = {
        "xyz": xyz,
        "label": rng.integers(0, labels, n).astype(np.int32),
        "confidence": rng.uniform(0.5, 1.0, n).astype(np.float32),
        "instance": np.full(n, -1, np.int32),
        "frame": rng.integers(0, views, n).astype(np.int32),
        "distance": rng.uniform(0.3, 4.0, n).astype(np.float32),
        "view": rng.integers(0, views, n).astype(np.int32),
        "rgb": rng.integers(0, 256, (n, 3)).astype(np.uint8),
    }
    return PointDataset(
        points=points,
        vocabulary=[f"label {i}" for i in range(labels)],
        text_embeddings=text / np.linalg.norm(text, axis=1, keepdims=True),
        bounds=np.array([[-2, -2, -2], [2, 2, 2]], np.float64),
        view_embeddings=clip / np.linalg.norm(clip, axis=1, keepdims=True),
        view_frame=np.arange(views, dtype=np.int32),
        meta={"text_encoder": {"name": "synthetic", "dim": 768}},
    )


def peak_rss_gb() -> float:
    """Peak resident set size of this process so far, GB (1e9 bytes; Linux ru_maxrss is KiB)."""
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024 / 1e9


def run(
    quick: bool = False,
    limits: dict | None = None,
    field_config=None,
    batch: int = BATCH,
    views: int = 300,
):
    """Time full training steps; returns a dict of milliseconds, points/s, RSS and target checks.

    Args:
        quick: 1 warm-up + 2 timed steps (else 2 + 5) on a smaller synthetic dataset; same
            paper config and batch.
        limits: the runner's machine limits (:mod:`clipfields.bench.limits`), to report the
            heads' matmul floor beside the measured time.
        field_config: override the field (tests use a tiny grid); default: the paper's.
        batch: points per step (default the paper's 12,544).
        views: CLIP views of the synthetic dataset (unique visual targets per batch).
    """
    from clipfields.field import FieldConfig

    warmup, timed = (1, 2) if quick else (2, 5)
    ds = synthetic_dataset(n=50_000 if quick else 200_000, views=views)
    tr, setup_s, steps, cpu, timings, loss = _time_trainer(
        ds, field_config or FieldConfig(), batch, warmup, timed
    )
    step_s = float(np.median(steps))
    res = {
        "config": "paper" if field_config is None else "custom",
        "batch": batch,
        "views": views,
        "backend": tr.model.grid.backend,
        "table_optimizer": tr.table_optimizer,
        "precision_heads": tr.precision,
        "threads": torch.get_num_threads(),
        "timed_steps": timed,
        "setup_s": setup_s,
        "step_ms": step_s * 1e3,
        "step_ms_min": min(steps) * 1e3,
        # CPU seconds of the process per step / threads: what the step would take if its
        # threads ran undisturbed and perfectly parallel (a check when others load the machine)
        "step_cpu_ms_per_thread": float(np.median(cpu)) * 1e3 / torch.get_num_threads(),
        "load_average_1min": os.getloadavg()[0],
        "breakdown_ms": {k: v / timed * 1e3 for k, v in timings.items()},
        "points_per_s": batch / step_s,
        "peak_rss_gb": peak_rss_gb(),
        "final_loss": loss["total"],
        "targets": {
            "step_ms": STEP_TARGET_S * 1e3,
            "points_per_s": POINTS_PER_S_TARGET,
            "points_per_s_aim": POINTS_PER_S_AIM,
            "peak_rss_gb": RSS_TARGET_GB,
        },
    }
    b = res["breakdown_ms"]
    res["breakdown_ms"]["grid_total"] = b["grid_fwd"] + b["grid_bwd"]
    res["breakdown_ms"]["heads_total"] = b["heads_fwd"] + b["heads_bwd"]
    if limits is not None and "matmul_fp32_flops" in limits:
        from clipfields.bench.limits import heads_floor_s

        dims = [tr.field_config.text_dim] + [tr.field_config.clip_dim or 0]
        res["heads_floor_ms"] = 1e3 * heads_floor_s(
            limits, batch, [d for d in dims if d], tr.field_config.hidden,
            tr.model.grid.out_dim, bf16=tr.precision == "bf16",
        )  # fmt: skip
    if not quick:
        res["heads_fwd_bwd_ms"] = heads_precision_ms(tr, batch)
    if field_config is None:  # the presets are the paper field's variants
        del tr
        res["faster_presets"] = faster_presets(ds, batch, quick)
    res["pass"] = {
        "step": res["step_ms"] <= STEP_TARGET_S * 1e3,
        "points_per_s": res["points_per_s"] >= POINTS_PER_S_TARGET,
        "peak_rss": res["peak_rss_gb"] <= RSS_TARGET_GB,
    }
    return res


def _time_trainer(ds, field_config, batch: int, warmup: int, timed: int, **train_overrides):
    """Build a :class:`~clipfields.train.Trainer` and time ``timed`` steps after ``warmup``;
    returns ``(trainer, setup_s, step_s list, cpu_s list, summed breakdown, last loss)``."""
    from clipfields.train import TrainConfig, Trainer, deterministic_mode

    cfg = TrainConfig(batch_size=batch, seed=0, precision="auto", **train_overrides)
    with deterministic_mode():  # as `clipfields train` runs
        t0 = time.perf_counter()
        tr = Trainer(ds, cfg, field_config)
        setup_s = time.perf_counter() - t0
        for k in range(warmup):
            tr.train_step(tr.batch(k))
        timings: dict = {}
        steps, cpu = [], []
        for k in range(warmup, warmup + timed):
            b = tr.batch(k)
            t, c = time.perf_counter(), time.process_time()
            loss = tr.train_step(b, timings)
            steps.append(time.perf_counter() - t)
            cpu.append(time.process_time() - c)
    return tr, setup_s, steps, cpu, timings, loss


def faster_presets(ds, batch: int, quick: bool) -> dict:
    """Step time of the faster settings at the same batch and dataset.

    - ``fast`` (``clipfields train --preset fast``): the paper's field with lr 1e-3. It changes
      no shape, so its step is timed to show it costs what the paper config does;
    - ``compact_field``: the demo's field (:func:`clipfields.demo.demo_field_config`: 6 levels
      x 2 features, 2**14 rows, 64-wide heads), the one the time-to-accuracy part trains.
    """
    from clipfields.demo import demo_field_config
    from clipfields.field import FieldConfig

    warmup, timed = (1, 2) if quick else (2, 5)
    clip_dim = int(ds.view_embeddings.shape[1])
    cases = {
        "fast": (FieldConfig(), {"lr": 1e-3}),
        "compact_field": (demo_field_config(clip_dim, int(ds.text_embeddings.shape[1])), {}),
    }
    out = {}
    for name, (fc, over) in cases.items():
        tr, _, steps, _, timings, _ = _time_trainer(ds, fc, batch, warmup, timed, **over)
        step_s = float(np.median(steps))
        out[name] = {
            "step_ms": step_s * 1e3,
            "points_per_s": batch / step_s,
            "breakdown_ms": {k: v / timed * 1e3 for k, v in timings.items()},
            "table_mib": tr.model.grid.table.numel() * 4 / 2**20,
            "hidden": fc.hidden,
        }
        del tr
    return out


def heads_precision_ms(tr, batch: int, repeats: int = 3) -> dict:
    """Heads-only forward+backward (input gradient included, as in training) in fp32, under
    bf16 autocast (:meth:`ClipField.decode`) and with the trainer's fused bf16 heads
    (:meth:`ClipField.decode_train`), best of ``repeats``, ms. On a CPU that cannot run bf16
    (:func:`clipfields.cpu.has_bf16`) the bf16 variants are reported as ``"refused"``."""
    from clipfields import cpu

    feats = torch.rand(batch, tr.model.grid.out_dim, requires_grad=True)
    out = {}
    prev = tr.model.bf16
    for name, bf16, fn in (
        ("fp32", False, tr.model.decode),
        ("bf16", True, tr.model.decode),
        ("bf16_fused", True, tr.model.decode_train),
    ):
        if bf16 and not cpu.has_bf16():
            out[name] = "refused"
            continue
        tr.model.bf16 = bf16
        best = float("inf")
        for _ in range(repeats + 1):
            t = time.perf_counter()
            o = fn(feats)
            sum(v.float().square().mean() for v in o.values()).backward()
            best = min(best, time.perf_counter() - t)
            feats.grad = None
        out[name] = best * 1e3
    tr.model.bf16 = prev
    tr.model.zero_grad(set_to_none=True)
    return out


def format_result(r: dict) -> str:
    b = r["breakdown_ms"]
    ok = {True: "PASS", False: "FAIL"}
    lines = [
        f"training step, {r['config']} config, batch {r['batch']}, {r['views']} views, "
        f"grid backend {r['backend']}, "
        f"heads {r['precision_heads']}, table optimizer {r['table_optimizer']}, "
        f"{r['threads']} threads",
        f"  step            {r['step_ms']:9.1f} ms (median of {r['timed_steps']}; min "
        f"{r['step_ms_min']:.1f})   target <= {r['targets']['step_ms']:.0f} ms  "
        f"{ok[r['pass']['step']]}",
        f"  points/s        {r['points_per_s']:9,.0f}      target >= "
        f"{r['targets']['points_per_s']:,}  {ok[r['pass']['points_per_s']]}",
        f"  peak RSS        {r['peak_rss_gb']:9.2f} GB   target <= {r['targets']['peak_rss_gb']} GB"
        f"  {ok[r['pass']['peak_rss']]}",
        f"  CPU time/thread {r['step_cpu_ms_per_thread']:9.1f} ms per step (load average "
        f"{r['load_average_1min']:.1f} on {os.cpu_count()} cores)",
        "  breakdown (mean ms):",
    ]
    for k in ("grid_fwd", "grid_bwd", "heads_fwd", "heads_bwd", "losses", "optimizer"):
        lines.append(f"    {k:<12} {b[k]:9.1f}")
    if "heads_fwd_bwd_ms" in r:
        h = {k: v if isinstance(v, str) else f"{v:.1f} ms"
             for k, v in r["heads_fwd_bwd_ms"].items()}  # fmt: skip
        lines.append(
            f"  heads fwd+bwd alone: fp32 {h['fp32']}, bf16 autocast {h['bf16']}, "
            f"bf16 fused (training) {h['bf16_fused']}"
        )
    if "heads_floor_ms" in r:
        lines.append(f"  heads matmul floor {r['heads_floor_ms']:.1f} ms")
    for name, p in r.get("faster_presets", {}).items():
        lines.append(f"  preset {name:<14} {p['step_ms']:9.1f} ms   {p['points_per_s']:9,.0f} "
                     f"points/s (table {p['table_mib']:.1f} MiB, heads {p['hidden']} wide)")  # fmt: skip
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m clipfields.bench.train", description=__doc__)
    p.add_argument("--quick", action="store_true", help="fewer steps (same config and batch)")
    p.add_argument("--json", action="store_true", help="print the result as JSON")
    p.add_argument("--views", type=int, default=300, help="CLIP views (default 300; APC: 15)")
    p.add_argument("--threads", type=int, default=None, help="torch threads (default: cores)")
    args = p.parse_args(argv)
    if args.threads:
        torch.set_num_threads(args.threads)
    r = run(quick=args.quick, views=args.views)
    print(json.dumps(r, indent=2) if args.json else format_result(r))
    return 0 if all(r["pass"].values()) else 1


if __name__ == "__main__":
    sys.exit(main())
