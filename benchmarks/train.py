"""Benchmark of one full training step in the paper's configuration.

Paper config: hash grid 18 levels x 8 features, 2**20 rows per hashed level (~490 MiB table),
heads hidden 600, semantic 768-d (Sentence-BERT) and visual 512-d (CLIP), batch 12,544 points,
Adam (the table's optimiser is :class:`clipfields.field.optim.TableAdam` when it exists). The
dataset is synthetic: 40 labels with random unit 768-d text embeddings, points uniform in a
4 m box. The main numbers are with the **semantic head only** (the issue-19 target; what
``clipfields build`` trains without CLIP); ``with_visual`` repeats them with the visual head on
(300 views with random unit 512-d CLIP embeddings: pessimistic for the visual loss, whose cost
grows with the unique views in a batch; a real capture has one view per frame, the APC scene
15: ``--views 15`` measures that case).

It times the *trainer's own* step (:meth:`clipfields.train.Trainer.train_step`, the code
``clipfields train`` runs), with the breakdown that method records: grid forward, heads forward,
losses, heads+losses backward, grid backward, optimiser. The hash grid backend is whatever
``HashGrid(backend="auto")`` picks, so the C++ kernel is used as soon as it builds. The heads'
precision is ``--precision`` (default ``auto``: bf16 where the CPU has bf16 units, else fp32);
in fp32 the trainer fuses the contrastive heads with their losses
(:mod:`clipfields.field.fused`), and the bench alternates its steps with the plain autograd
path's on the same trainer (``--plain`` swaps the two), so the two are compared under the same
load.

The step's floor (:func:`benchmarks.limits.train_step_floor`, with the machine's limits
measured in the same process, or the runner's): the FLOPs of the heads as the trainer computes
them (:func:`heads_flops`) at the measured matmul rate + the hash grid's floor + the optimisers'
bytes at the memory bandwidth. The floor of the plain heads' FLOPs is reported beside it.

The faster settings are timed too, at the same batch (:func:`faster_presets`): ``--preset fast``
(a learning-rate change only) and the demo's compact field.

Targets: step <= 250 ms (>= 50,000 points/s), peak RSS <= 4 GB (issue 4); step <= 1.3x its
floor (issue 19).

Threads: torch's default (one per core). On a machine shared with other busy processes, the
OpenMP threads of a 2-thread step wait on each other whenever one is descheduled: measured here at
load ~3 on 2 cores, ``--threads 1`` was ~2.7x faster in wall time than 2 threads (the 2 threads
burned ~3x the CPU); on a quiet machine 2 threads are ~1.8x faster. The result reports both the
wall time and the CPU time per thread, with the load average.

Usage: ``python -m benchmarks.train [--quick] [--json] [--views V] [--threads T]
[--precision P] [--plain] [--no-compare] [--no-visual] [--no-floor]``.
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

from benchmarks import limits as _limits
from benchmarks.limits import heads_floor_s, train_step_floor
from clipfields import cpu
from clipfields.dataset import PointDataset
from clipfields.eval.apc import demo_field_config
from clipfields.field import FieldConfig
from clipfields.field.fused import choose_form, form_flops, fused_contrastive_loss
from clipfields.field.losses import contrastive_loss
from clipfields.train import TrainConfig, Trainer, deterministic_mode

STEP_TARGET_S = 0.250
POINTS_PER_S_TARGET = 50_000
POINTS_PER_S_AIM = 100_000
RSS_TARGET_GB = 4.0
#: Issue 19: the paper config's step at most this multiple of its floor.
STEP_OVER_FLOOR_TARGET = 1.3
BATCH = 12544


def synthetic_dataset(
    n: int = 200_000, labels: int = 40, views: int = 300, seed: int = 0, visual: bool = True
):
    """A :class:`~clipfields.dataset.PointDataset` with the paper's embedding sizes; without
    ``visual`` it has no CLIP view embeddings (the field then has the semantic head only)."""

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
        view_embeddings=clip / np.linalg.norm(clip, axis=1, keepdims=True) if visual else None,
        view_frame=np.arange(views, dtype=np.int32) if visual else None,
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
    precision: str = "auto",
    plain: bool = False,
    compare: bool = True,
    visual: bool = True,
):
    """Time full training steps; returns a dict of milliseconds, points/s, RSS and target checks.

    The main numbers are the paper field with the **semantic head only** (the issue's target;
    what ``clipfields build`` trains without CLIP); ``with_visual`` repeats the measurement
    with the visual head on (the dataset then has ``views`` CLIP view embeddings).

    Args:
        quick: 1 warm-up + 2 timed steps (else 2 + 5) on a smaller synthetic dataset; same
            paper config and batch.
        limits: the machine limits (:mod:`benchmarks.limits`, measured in the same run),
            to report the step's floor (:func:`~benchmarks.limits.train_step_floor`)
            beside the measured time.
        field_config: override the field (tests use a tiny grid); default: the paper's.
        batch: points per step (default the paper's 12,544).
        views: CLIP views of the synthetic dataset (unique visual targets per batch).
        precision: ``TrainConfig.precision`` (``"auto"`` picks from the CPU).
        plain: fp32 only: time the plain autograd heads (``Trainer.fused_heads = False``)
            instead of the fused ones.
        compare: fp32 only: time the other path too, on the same trainer, its steps
            alternating with the measured path's, and report both and their ratio.
        visual: also measure with the visual head on (``with_visual``).
    """

    warmup, timed = (1, 2) if quick else (2, 5)
    n = 50_000 if quick else 200_000
    fc = field_config or FieldConfig()
    ds = synthetic_dataset(n=n, views=views, visual=False)
    kw = dict(precision=precision, plain=plain, compare=compare, limits=limits)
    tr, res = _measure(ds, fc, batch, warmup, timed, **kw)
    res = {
        "config": "paper" if field_config is None else "custom",
        "heads": tr.model.head_names,
        "batch": batch,
        "views": views,
        "backend": tr.model.grid.backend,
        "table_optimizer": tr.table_optimizer,
        **res,
        "threads": torch.get_num_threads(),
        "timed_steps": timed,
        "targets": {
            "step_ms": STEP_TARGET_S * 1e3,
            "points_per_s": POINTS_PER_S_TARGET,
            "points_per_s_aim": POINTS_PER_S_AIM,
            "peak_rss_gb": RSS_TARGET_GB,
        },
    }
    if not quick:
        res["heads_fwd_bwd_ms"] = heads_precision_ms(tr, batch)
    del tr
    if visual:
        dsv = synthetic_dataset(n=n, views=views, visual=True)
        trv, res["with_visual"] = _measure(dsv, fc, batch, warmup, timed, **kw)
        res["with_visual"]["heads"] = trv.model.head_names
        del trv, dsv
    if field_config is None:  # the presets are the paper field's variants
        res["faster_presets"] = faster_presets(ds, batch, quick, precision=precision)
    res["peak_rss_gb"] = peak_rss_gb()
    res["pass"] = {
        "step": res["step_ms"] <= STEP_TARGET_S * 1e3,
        "points_per_s": res["points_per_s"] >= POINTS_PER_S_TARGET,
        "peak_rss": res["peak_rss_gb"] <= RSS_TARGET_GB,
    }
    if "step_over_floor" in res:
        res["targets"]["step_over_floor"] = STEP_OVER_FLOOR_TARGET
        res["pass"]["step_over_floor"] = bool(res["step_over_floor"] <= STEP_OVER_FLOOR_TARGET)
    return res


def _stage_ms(timings: dict, timed: int) -> dict:
    b = {k: v / timed * 1e3 for k, v in timings.items()}
    b["grid_total"] = b["grid_fwd"] + b["grid_bwd"]
    b["heads_total"] = b["heads_fwd"] + b["heads_bwd"]
    return b


def _measure(ds, fc, batch, warmup, timed, precision, plain, compare, limits):
    """``(trainer, numbers)`` of one trainer: :func:`_time_trainer`, its floor and, in fp32 with
    ``compare``, the other head path timed in alternation."""
    over = {"precision": precision}
    tr, setup_s, steps, cpu, timings, loss, other = _time_trainer(
        ds, fc, batch, warmup, timed, plain=plain, alternate=compare, **over
    )
    step_s = float(np.median(steps))
    res = {
        "precision_heads": tr.precision,
        "heads_path": _path_name(tr),
        "setup_s": setup_s,
        "step_ms": step_s * 1e3,
        "step_ms_min": min(steps) * 1e3,
        # CPU seconds of the process per step / threads: what the step would take if its
        # threads ran undisturbed and perfectly parallel (a check when others load the machine)
        "step_cpu_ms_per_thread": float(np.median(cpu)) * 1e3 / torch.get_num_threads(),
        "load_average_1min": os.getloadavg()[0],
        "breakdown_ms": _stage_ms(timings, timed),
        "points_per_s": batch / step_s,
        "final_loss": loss["total"],
    }
    if other is not None:
        o_steps, o_cpu, o_timings, name = other
        o_s = float(np.median(o_steps))
        res["alternated"] = {
            "heads_path": name,
            "step_ms": o_s * 1e3,
            "points_per_s": batch / o_s,
            "step_cpu_ms_per_thread": float(np.median(o_cpu)) * 1e3 / torch.get_num_threads(),
            "breakdown_ms": _stage_ms(o_timings, timed),
            # each measured step against the other path's step right after it (wall, CPU)
            "step_ratio_median": float(np.median(np.array(o_steps) / np.array(steps))),
            "cpu_ratio_median": float(np.median(np.array(o_cpu) / np.array(cpu))),
        }
    b = tr.batch(0)
    targets = {"semantic": int(torch.unique(b["label"]).numel())}
    if "visual" in tr.model.heads:
        targets["visual"] = int(torch.unique(b["view"][b["view"] >= 0]).numel())
    res["unique_targets_per_batch"] = targets
    res["heads_gflop"] = heads_flops(tr, batch, targets) / 1e9
    if limits is not None and "matmul_fp32_flops" in limits:
        fcfg = tr.field_config
        dims = [d for d in (fcfg.text_dim, fcfg.clip_dim, _instance_dim(fcfg)) if d]
        bf16 = tr.precision == "bf16"
        res["heads_floor_ms"] = 1e3 * heads_floor_s(
            limits, batch, dims, fcfg.hidden, tr.model.grid.out_dim, bf16=bf16,
            flops=res["heads_gflop"] * 1e9,
        )  # fmt: skip
        res["heads_floor_plain_ms"] = 1e3 * heads_floor_s(
            limits, batch, dims, fcfg.hidden, tr.model.grid.out_dim, bf16=bf16
        )
        head_params = sum(p.numel() for n_, p in tr.model.named_parameters() if n_ != "grid.table")
        fl = train_step_floor(limits, batch, res["heads_gflop"] * 1e9, head_params,
                              fcfg.grid, bf16=bf16)  # fmt: skip
        res["step_floor_ms"] = fl["floor_ms"]
        res["step_floor_parts_ms"] = {k: fl[k] for k in ("heads_ms", "grid_ms", "optimizer_ms")}
        res["step_over_floor"] = res["step_ms"] / fl["floor_ms"]
        plain_fl = train_step_floor(limits, batch, heads_flops(tr, batch, targets, plain=True),
                                    head_params, fcfg.grid, bf16=bf16)  # fmt: skip
        res["step_floor_plain_heads_ms"] = plain_fl["floor_ms"]
        res["step_over_floor_plain_heads"] = res["step_ms"] / plain_fl["floor_ms"]
        res["step_cpu_per_thread_over_floor"] = res["step_cpu_ms_per_thread"] / fl["floor_ms"]
    return tr, res


def _instance_dim(fc):
    return fc.num_instances + 1 if fc.num_instances else None


def _path_name(tr) -> str:
    if tr.precision == "bf16":
        return "bf16 fused heads"
    return "fp32 fused head+loss" if tr.fused_heads else "fp32 plain autograd"


def heads_flops(tr, batch: int, targets: dict, plain: bool = False) -> float:
    """FLOPs of the heads (and the contrastive losses' products) in one step of trainer ``tr``,
    the path it runs (:func:`clipfields.field.fused.form_flops`: the fused form each head
    takes, or the plain heads; ``plain``: the plain heads whatever it runs), with ``targets``
    unique targets per contrastive head."""

    fc, d_in = tr.field_config, tr.model.grid.out_dim
    total = 0.0
    for name in tr.model.head_names:
        d = tr.model.heads[name][2].out_features
        u = targets.get(name, 0)
        if name in targets and tr.precision == "fp32" and tr.fused_heads and not plain:
            form = choose_form(batch, d_in, fc.hidden, d, u)
        else:
            form = "plain"
        total += form_flops(batch, d_in, fc.hidden, d, u, form)
    return total


def _time_trainer(
    ds, field_config, batch: int, warmup: int, timed: int, plain=False, alternate=False, **over
):
    """Build a :class:`~clipfields.train.Trainer` and time ``timed`` steps after ``warmup``;
    returns ``(trainer, setup_s, step_s list, cpu_s list, summed breakdown, last loss, other)``.
    With ``alternate`` (fp32 only) each timed step is followed by one of the other head path
    (fused <-> plain) on the same trainer; ``other`` is then ``(its step_s list, its cpu_s
    list, its summed breakdown, its name)``, else None."""

    cfg = TrainConfig(batch_size=batch, seed=0, **{"precision": "auto", "stop": "steps", **over})
    with deterministic_mode():  # as `clipfields train` runs
        t0 = time.perf_counter()
        tr = Trainer(ds, cfg, field_config)
        setup_s = time.perf_counter() - t0
        main_fused = not plain
        alternate = alternate and tr.precision == "fp32"
        k = 0
        for _ in range(warmup):
            for fused in (main_fused, not main_fused) if alternate else (main_fused,):
                tr.fused_heads = fused
                tr.train_step(tr.batch(k))
                k += 1
        timings: dict = {}
        o_timings: dict = {}
        steps, cpu, o_steps, o_cpu = [], [], [], []
        for _ in range(timed):
            tr.fused_heads = main_fused
            b = tr.batch(k)
            t, c = time.perf_counter(), time.process_time()
            loss = tr.train_step(b, timings)
            steps.append(time.perf_counter() - t)
            cpu.append(time.process_time() - c)
            k += 1
            if alternate:
                tr.fused_heads = not main_fused
                b = tr.batch(k)
                t, c = time.perf_counter(), time.process_time()
                tr.train_step(b, o_timings)
                o_steps.append(time.perf_counter() - t)
                o_cpu.append(time.process_time() - c)
                k += 1
        tr.fused_heads = main_fused
    other = None
    if alternate:
        tr.fused_heads = not main_fused
        other = (o_steps, o_cpu, o_timings, _path_name(tr))
        tr.fused_heads = main_fused
    return tr, setup_s, steps, cpu, timings, loss, other


def faster_presets(ds, batch: int, quick: bool, precision: str = "auto") -> dict:
    """Step time of the faster settings at the same batch and dataset (``ds``; the main
    measurement's, so the same heads) and precision.

    - ``fast`` (``clipfields train --preset fast``): the paper's field with lr 1e-3. It changes
      no shape, so its step is timed to show it costs what the paper config does;
    - ``compact_field``: the demo's field (:func:`clipfields.eval.apc.demo_field_config`: 6 levels
      x 2 features, 2**14 rows, 64-wide heads), the one the time-to-accuracy part trains.
    """

    warmup, timed = (1, 2) if quick else (2, 5)
    clip_dim = int(ds.view_embeddings.shape[1]) if ds.has_visual else None
    cases = {
        "fast": (FieldConfig(), {"lr": 1e-3}),
        "compact_field": (demo_field_config(clip_dim, int(ds.text_embeddings.shape[1])), {}),
    }
    out = {}
    for name, (fc, over) in cases.items():
        tr, _, steps, _, timings, _, _ = _time_trainer(
            ds, fc, batch, warmup, timed, precision=precision, **over
        )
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
    """Heads-only forward+backward (input gradient included, as in training), best of
    ``repeats``, ms: every head in fp32, under bf16 autocast (:meth:`ClipField.decode`) and
    with the trainer's fused bf16 heads (:meth:`ClipField.decode_train`) on a sum-of-squares
    loss; and the semantic head with its contrastive loss (40 labels), plain fp32 autograd
    and fused (:func:`clipfields.field.fused.fused_contrastive_loss`), timed alternately. On a
    CPU that cannot run bf16 (:func:`clipfields.cpu.has_bf16`) the bf16 variants are reported
    as ``"refused"``."""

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
    tr.model.bf16 = False
    head, m = tr.model.heads["semantic"], tr.model
    g = torch.Generator().manual_seed(0)
    label = torch.randint(0, tr.label_embeddings.shape[0], (batch,), generator=g)
    conf = torch.rand(batch, generator=g)
    cases = {
        "fp32_semantic_with_loss": lambda: contrastive_loss(
            head(feats), tr.label_embeddings, label, conf, m.logit_scale("semantic")
        ),
        "fp32_semantic_fused_with_loss": lambda: fused_contrastive_loss(
            feats, head, tr.label_embeddings, label, conf, m.logit_scale("semantic")
        ),
    }
    best = dict.fromkeys(cases, float("inf"))
    for i in range(repeats + 1):
        for name, fn in cases.items():
            t = time.perf_counter()
            fn().backward()
            if i:
                best[name] = min(best[name], time.perf_counter() - t)
            feats.grad = None
    out.update({k: v * 1e3 for k, v in best.items()})
    tr.model.bf16 = prev
    tr.model.zero_grad(set_to_none=True)
    return out


def _floor_line(r: dict, indent: str = "  ") -> list[str]:
    if "step_floor_ms" not in r:
        return []
    f = r["step_floor_parts_ms"]
    return [
        f"{indent}step floor      {r['step_floor_ms']:9.1f} ms (heads {r['heads_gflop']:.1f} GFLOP"
        f" at the fp32/bf16 matmul rate {f['heads_ms']:.1f} + grid {f['grid_ms']:.1f} + "
        f"optimizers {f['optimizer_ms']:.1f}): step / floor x{r['step_over_floor']:.2f} "
        f"(target <= x{STEP_OVER_FLOOR_TARGET}), CPU time a thread / floor "
        f"x{r['step_cpu_per_thread_over_floor']:.2f}",
        f"{indent}heads floor     {r['heads_floor_ms']:9.1f} ms for the work done; "
        f"{r['heads_floor_plain_ms']:.1f} ms for the plain heads' FLOPs (step / the floor with "
        f"those x{r['step_over_floor_plain_heads']:.2f})",
    ]


def _alternated_line(r: dict, indent: str = "  ") -> list[str]:
    a = r.get("alternated")
    if not a:
        return []
    return [
        f"{indent}alternated with {a['heads_path']}: {a['step_ms']:.1f} ms, "
        f"{a['points_per_s']:,.0f} points/s (CPU time/thread {a['step_cpu_ms_per_thread']:.1f} "
        f"ms); its step / this step, median of pairs: wall x{a['step_ratio_median']:.2f}, CPU "
        f"x{a['cpu_ratio_median']:.2f}"
    ]


def format_result(r: dict) -> str:
    b = r["breakdown_ms"]
    ok = {True: "PASS", False: "FAIL"}
    lines = [
        f"training step, {r['config']} config, heads {'+'.join(r['heads'])}, batch "
        f"{r['batch']}, grid backend {r['backend']}, {r['heads_path']}, table optimizer "
        f"{r['table_optimizer']}, {r['threads']} threads",
        f"  step            {r['step_ms']:9.1f} ms (median of {r['timed_steps']}; min "
        f"{r['step_ms_min']:.1f})   target <= {r['targets']['step_ms']:.0f} ms  "
        f"{ok[r['pass']['step']]}",
        f"  points/s        {r['points_per_s']:9,.0f}      target >= "
        f"{r['targets']['points_per_s']:,}  {ok[r['pass']['points_per_s']]}",
        *_floor_line(r),
        *_alternated_line(r),
        f"  peak RSS        {r['peak_rss_gb']:9.2f} GB   target <= {r['targets']['peak_rss_gb']} GB"
        f"  {ok[r['pass']['peak_rss']]}",
        f"  CPU time/thread {r['step_cpu_ms_per_thread']:9.1f} ms per step (load average "
        f"{r['load_average_1min']:.1f} on {os.cpu_count()} cores)",
        "  breakdown (mean ms):",
    ]
    for k in ("grid_fwd", "grid_bwd", "heads_fwd", "heads_bwd", "losses", "optimizer"):
        lines.append(f"    {k:<12} {b[k]:9.1f}")
    v = r.get("with_visual")
    if v:
        lines += [
            f"with the visual head ({'+'.join(v['heads'])}, {r['views']} views, "
            f"{v['unique_targets_per_batch'].get('visual')} in a batch), {v['heads_path']}:",
            f"  step            {v['step_ms']:9.1f} ms, {v['points_per_s']:,.0f} points/s "
            f"(CPU time/thread {v['step_cpu_ms_per_thread']:.1f} ms, load average "
            f"{v['load_average_1min']:.1f})",
            *_floor_line(v),
            *_alternated_line(v),
        ]
    if "heads_fwd_bwd_ms" in r:
        h = {k: v if isinstance(v, str) else f"{v:.1f} ms"
             for k, v in r["heads_fwd_bwd_ms"].items()}  # fmt: skip
        lines.append(
            f"  heads fwd+bwd alone: fp32 {h['fp32']}, bf16 autocast {h['bf16']}, "
            f"bf16 fused (training) {h['bf16_fused']}; semantic head + loss: fp32 "
            f"{h['fp32_semantic_with_loss']}, fp32 fused {h['fp32_semantic_fused_with_loss']}"
        )
    for name, p in r.get("faster_presets", {}).items():
        lines.append(f"  preset {name:<14} {p['step_ms']:9.1f} ms   {p['points_per_s']:9,.0f} "
                     f"points/s (table {p['table_mib']:.1f} MiB, heads {p['hidden']} wide)")  # fmt: skip
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m benchmarks.train", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)  # fmt: skip
    p.add_argument("--quick", action="store_true", help="fewer steps (same config and batch)")
    p.add_argument("--json", action="store_true", help="print the result as JSON")
    p.add_argument("--views", type=int, default=300, help="CLIP views (default 300; APC: 15)")
    p.add_argument("--threads", type=int, default=None, help="torch threads (default: cores)")
    p.add_argument("--precision", choices=("auto", "fp32", "bf16"), default="auto",
                   help="heads' precision (TrainConfig.precision; auto picks from the CPU)")  # fmt: skip
    p.add_argument("--plain", action="store_true",
                   help="fp32: time the plain autograd heads (Trainer.fused_heads=False)")  # fmt: skip
    p.add_argument("--no-compare", action="store_true",
                   help="fp32: do not alternate the steps with the other head path")  # fmt: skip
    p.add_argument("--no-visual", action="store_true",
                   help="skip the measurement with the visual head on")  # fmt: skip
    p.add_argument("--no-floor", action="store_true",
                   help="do not measure the machine's limits (no floor is reported)")  # fmt: skip
    args = p.parse_args(argv)
    if args.threads:
        torch.set_num_threads(args.threads)
    lim = None
    if not args.no_floor:
        lim = _limits.measure(quick=args.quick)
    r = run(quick=args.quick, views=args.views, precision=args.precision, plain=args.plain,
            compare=not args.no_compare, visual=not args.no_visual, limits=lim)  # fmt: skip
    if lim is not None:
        r["limits"] = lim
    print(json.dumps(r, indent=2) if args.json else format_result(r))
    return 0 if all(r["pass"].values()) else 1


if __name__ == "__main__":
    sys.exit(main())
