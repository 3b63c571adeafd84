"""``python -m benchmarks.runner``: one runner for every benchmark part.

Run from the repository root: ``python -m benchmarks.runner [--quick] [--only PART]
[-o DIR]``, or ``--report DIR/bench.json`` to re-render an earlier run's table.

Each part is a module ``benchmarks.<part>`` with ``run(quick: bool) -> dict``, listed in
:data:`PARTS` (a new part is a module and its name there). The runner
measures the machine's limits first (:mod:`benchmarks.limits`), runs the parts, writes
``bench.json`` and ``bench.md`` to the output folder, and prints the markdown table last.
Each part runs in its own interpreter (so peak RSS figures are the part's own); with
``--quick``, whose numbers only check the plumbing, all of them run one after the other in one
interpreter (about 4 s a part spent importing torch, clipfields and the part again: CI's time),
so a part's peak RSS there is the high-water mark so far. A part that fails is reported as
failed (with its log tail) and makes the exit code non-zero.
"""

from __future__ import annotations

import argparse
import datetime as _dt
import json
import platform
import subprocess
import sys
import time
from pathlib import Path

from benchmarks import INLINE_ENV, child_env
from benchmarks import limits as _limits
from benchmarks import query as _query
from benchmarks.train import POINTS_PER_S_AIM
from clipfields import cpu
from clipfields.cli import run_script, set_threading_policy
from clipfields.errors import ClipFieldsError
from clipfields.files import atomic_write_bytes, atomic_write_json

#: The parts, in the order they run: each a module ``benchmarks.<part>`` with ``run(quick)``.
PARTS = [
    "hashgrid", "train", "ingest", "dataset", "query", "server_load", "scaling", "accuracy", "room",
    "quality",
]  # fmt: skip


def machine_description() -> dict:
    """The machine the numbers come from: CPU model and ISA flags as probed
    (:mod:`clipfields.cpu`), cores, memory, torch, and the kernels/precisions chosen here."""
    import os

    import torch

    mem = None
    try:
        pages = os.sysconf("SC_PHYS_PAGES") * os.sysconf("SC_PAGE_SIZE")
        mem = round(pages / 2**30, 1)
    except (ValueError, OSError):
        pass
    info = cpu.cpu_info()
    return {
        "cpu": info.model,
        "isa": info.isa,
        "cores": os.cpu_count(),
        "memory_gib": mem,
        "torch": torch.__version__,
        "torch_threads": torch.get_num_threads(),
        "cpu_capability": info.torch_capability,
        "python": platform.python_version(),
        "chosen": {
            "heads_precision": "bf16" if info.bf16 else "fp32",
            "hash_grid": "C++ kernel built with -march=native for this CPU (torch reference "
            "where it cannot be built)",
        },
    }


def _flatten(prefix: str, obj, out: list):
    if isinstance(obj, dict):
        for k, v in obj.items():
            _flatten(f"{prefix}.{k}" if prefix else str(k), v, out)
    elif isinstance(obj, list | tuple) and len(obj) > 8:
        out.append((prefix, f"[{len(obj)} values]"))
    else:
        out.append((prefix, obj))


def _fmt(v) -> str:
    if isinstance(v, float):
        return f"{v:.4g}"
    return str(v)


def ratios(result: dict) -> dict:
    """Measured time / the floor the machine's limits allow, measured in the same run (1.0 =
    at the floor; see :mod:`benchmarks.limits` for what each floor assumes)."""
    lim, parts, out = result["limits"], result["parts"], {}
    h = parts.get("hashgrid", {})
    if "cpp" in h:
        batch = h.get("config", {}).get("batch", 12544)
        floor = _limits.hashgrid_floor(lim, batch)
        floor_ms = floor["floor_ms"]
        out["hashgrid_floor_ms"] = floor_ms
        out["hashgrid_floor"] = {k: floor[k] for k in ("lines", "latency_ms", "bandwidth_ms")}
        out["hashgrid_fwd_bwd_over_floor"] = h["cpp"]["forward_backward"]["median_ms"] / floor_ms
        lazy = h.get("cpp_with_lazy_adam", {}).get("forward_backward")
        if lazy:
            out["hashgrid_fwd_bwd_training_path_over_floor"] = lazy["median_ms"] / floor_ms
        out["hashgrid_cpp_speedup_over_torch_reference"] = h.get("speedup_forward_backward")
    for name, x in _room_scenes(parts.get("room", {})):
        if "search_over_floor" in x:
            out[f"room_{name}_search_over_bandwidth_floor"] = x["search_over_floor"]
    g = parts.get("ingest", {})
    if g.get("ratio_to_decode_floor"):
        out["ingest_time_over_decode_floor"] = 1.0 / g["ratio_to_decode_floor"]
    t = parts.get("train", {})
    if "heads_floor_ms" in t and "breakdown_ms" in t:
        b = t["breakdown_ms"]
        heads = b.get("heads_fwd", 0) + b.get("heads_bwd", 0)
        out["heads_fwd_bwd_over_matmul_floor"] = heads / t["heads_floor_ms"]
    return out


def _room_scenes(room: dict) -> list[tuple[str, dict]]:
    """``[(name, numbers)]`` of the room part's scenes: apartment, its dense variant, kitchen."""
    out = []
    for name in ("apartment", "kitchen"):
        x = room.get(name)
        if isinstance(x, dict) and "query" in x:
            out.append((name, x))
            if isinstance(x.get("dense"), dict) and "query" in x["dense"]:
                out.append((f"{name}_dense", x["dense"]))
    return out


def _room_rows(room: dict) -> list[tuple[str, str, str]]:
    """The room part's target rows (limits as the part recorded them)."""
    tg = room.get("targets", {})
    rss_lim, rss_pts = tg.get("load_query_peak_rss_gb"), tg.get("load_query_points", 0)
    q_lim, q_pts = tg.get("query_p50_ms"), tg.get("query_points", 0)
    mb_lim = tg.get("export_mb")
    rows = []
    for name, x in _room_scenes(room):
        pts = x["scene_points"]
        rss = x["peak_rss_mb"]["load_and_query"] / 1e3
        what = f"{name.replace('_', ' ')} ({pts:,} points)"
        if pts >= 0.9 * rss_pts:
            rows.append((f"peak RSS of load + query <= {rss_lim:g} GB at {rss_pts / 1e6:g}M points"
                         f": {what}", f"{rss:.2f} GB", _met(rss, rss_lim)))  # fmt: skip
        else:
            rows.append((f"peak RSS of load + query, {what}", f"{rss:.2f} GB", "-"))
        q = x["query"]
        at = q.get("at_1m")
        if at is not None:
            rows.append((f"text query p50 <= {q_lim:g} ms at {q_pts / 1e6:g}M points (text "
                         f"encoding included): first 1M points of {what}",
                         f"{at['p50_ms']:.1f} ms (p99 {at['p99_ms']:.1f}; encoding "
                         f"{at['encode_p50_ms']:.1f}, search {at['search_p50_ms']:.1f})",
                         _met(at["p50_ms"], q_lim)))  # fmt: skip
        rows.append((f"text query, {what}", f"p50 {q['p50_ms']:.1f} ms, p99 {q['p99_ms']:.1f} ms "
                     f"(search {q['search_p50_ms']:.1f})", "-"))  # fmt: skip
        cs = x.get("cold_start")
        if cs:
            rows.append((f"cold start: `clipfields query MEMORY \"{cs['text']}\"` as a new process "
                         f"<= {cs['target_s']:g} s, <= {cs['target_mb']:g} MB: {what}",
                         f"{cs['wall_s_p50']:.2f} s (max {cs['wall_s_max']:.2f} of {cs['n']}), "
                         f"{cs['peak_rss_mb']:.0f} MB" + (
                             f"; floor (`python -c \"import numpy\"`) {cs['floor_s']:.2f} s: "
                             f"x{cs['over_floor']:g}" if "floor_s" in cs else ""),
                         _both(_met(cs["wall_s_p50"], cs["target_s"]),
                               _met(cs["peak_rss_mb"], cs["target_mb"]))))  # fmt: skip
        mb = x["memory_size"]["bytes"] / 1e6
        size = f"{mb:.0f} MB (run folder {x['run_size']['bytes'] / 1e6:.0f} MB)"
        if name.endswith("_dense"):  # the target is for the default resolution's scene
            rows.append((f"exported memory, {what}", size, "-"))
        else:
            rows.append((f"exported memory <= {mb_lim:g} MB at the paper's grid size (default "
                         f"2 cm scene): {what}", size, _met(mb, mb_lim)))  # fmt: skip
        if "build" in x:
            rows.append((f"peak RSS of build (dataset; training), load, store: {what}",
                         f"{x['peak_rss_mb']['dataset'] / 1e3:.2f}; "
                         f"{x['peak_rss_mb']['train'] / 1e3:.2f}; "
                         f"{x['peak_rss_mb']['load'] / 1e3:.2f}; "
                         f"{x['peak_rss_mb']['store'] / 1e3:.2f} GB", "-"))  # fmt: skip
        qual = x.get("export", {}).get("quality")
        if qual and "classes_found_store" in qual:
            rows.append((f"class queries landing on their class ({what}): float32 features; "
                         "the store", f"{qual['classes_found_float32']}/{qual['class_queries']}; "
                         f"{qual['classes_found_store']}/{qual['class_queries']}", "-"))  # fmt: skip
    return rows


def _get(d: dict, path: str):
    for k in path.split("."):
        if not isinstance(d, dict) or k not in d:
            return None
        d = d[k]
    return d


def _met(value, limit, at_most: bool = True) -> str:
    """ "yes"/"no" for ``value`` against ``limit`` (``<=``, or ``>=`` with ``at_most=False``),
    "-" when the part did not record its limit (an older bench.json)."""
    if limit is None:
        return "-"
    return "yes" if (value <= limit if at_most else value >= limit) else "no"


def _both(*verdicts: str) -> str:
    return "no" if "no" in verdicts else ("-" if "-" in verdicts else "yes")


def targets(result: dict) -> list[tuple[str, str, str]]:
    """``(target, measured, met)`` rows: the issues' targets beside this run's numbers (only
    those whose part ran). The limits are the ones each part recorded beside its numbers;
    "met" is "yes", "no", or "-" where there is no limit."""
    p = result["parts"]
    rows: list[tuple[str, str, str]] = []

    t = p.get("train", {})
    if "step_ms" in t:
        tg, pts = t.get("targets", {}), t["points_per_s"]
        step, rate = tg.get("step_ms"), tg.get("points_per_s")
        aim = tg.get("points_per_s_aim", POINTS_PER_S_AIM)  # older bench.json files lack it
        met = _both(_met(t["step_ms"], step), _met(pts, rate, at_most=False))
        if aim is not None and pts < aim:
            met += " (aim: no)"
        rows.append((
            f"training step, {t['config']} config, batch {t['batch']:,}: <= {step:g} ms, "
            f">= {rate:,} points/s (aim {aim:,})",
            f"{t['step_ms']:.1f} ms, {pts:,.0f} points/s", met,
        ))  # fmt: skip
        if "step_floor_ms" in t:  # issue 19: the step near its floor (benchmarks/train.py)
            lim = tg.get("step_over_floor")
            rows.append((f"training step / its floor <= x{lim:g} ({t.get('heads_path')})",
                         f"floor {t['step_floor_ms']:.1f} ms: x{t['step_over_floor']:.2f}",
                         _met(t["step_over_floor"], lim)))  # fmt: skip
        v = t.get("with_visual")
        if v:
            rows.append(("training step, with the visual head (same batch)",
                         f"{v['step_ms']:.1f} ms, {v['points_per_s']:,.0f} points/s", "-"))  # fmt: skip
        rss = tg.get("peak_rss_gb")
        rows.append((f"training peak RSS <= {rss:g} GB", f"{t['peak_rss_gb']:.2f} GB",
                     _met(t["peak_rss_gb"], rss)))  # fmt: skip
        for name, f in t.get("faster_presets", {}).items():
            rows.append((f"training step, `{name}` (same batch)",
                         f"{f['step_ms']:.1f} ms, {f['points_per_s']:,.0f} points/s", "-"))  # fmt: skip
    h = p.get("hashgrid", {})
    fb = _get(h, "cpp.forward_backward.median_ms")
    if fb is not None:
        lazy = _get(h, "cpp_with_lazy_adam.forward_backward.median_ms")
        lim = h.get("target_forward_backward_ms")
        rows.append((f"hash grid forward+backward <= {lim:g} ms (standalone; as in training)",
                     f"{fb:.1f} ms; {lazy:.1f} ms", f"{_met(fb, lim)}; {_met(lazy, lim)}"))  # fmt: skip
        r = result.get("ratios", {})
        if "hashgrid_floor_ms" in r:
            rows.append(("hash grid vs the machine's floor (measured / floor; standalone, "
                         "training)", f"floor {r['hashgrid_floor_ms']:.2f} ms: "
                         f"x{r['hashgrid_fwd_bwd_over_floor']:.2f}, "
                         f"x{r.get('hashgrid_fwd_bwd_training_path_over_floor', float('nan')):.2f}",
                         "-"))  # fmt: skip
        rows.append(("C++ hash grid vs the PyTorch reference (forward+backward)",
                     f"x{h['speedup_forward_backward']:.1f}", "-"))  # fmt: skip
    g = p.get("ingest", {})
    if "frames_per_s" in g:
        fps, rss = g.get("target_frames_per_s"), g.get("target_peak_rss_mb")
        rows.append((f"ingestion, {g['frames']} kitchen frames: >= {fps} frames/s, peak RSS "
                     f"<= {rss} MB", f"{g['frames_per_s']:.1f} frames/s, {g['peak_rss_mb']:.0f} MB",
                     _both(_met(g["frames_per_s"], fps, at_most=False),
                           _met(g["peak_rss_mb"], rss))))  # fmt: skip
        if "decode_floor_frames_per_s" in g:  # older bench.json files lack the floor
            rows.append(("ingestion vs its decode floor (colour + depth decoding alone, same "
                         "threads; measured / floor frames/s)",
                         f"floor {g['decode_floor_frames_per_s']:.1f} frames/s: "
                         f"{g['ratio_to_decode_floor']:.2f} (1-min load "
                         f"{g['load_avg_1min_at_start']:g})", "-"))  # fmt: skip
    d = p.get("dataset", {})
    if "builder_frames_per_s" in d:
        fps, rss = d.get("target_frames_per_s"), d.get("target_peak_rss_mb")
        rows.append((f"dataset build, {d['frames']} kitchen frames, apart from model time: "
                     f">= {fps} frames/s, peak RSS <= {rss} MB",
                     f"{d['builder_frames_per_s']:.1f} frames/s, {d['peak_rss_mb']:.0f} MB",
                     _both(_met(d["builder_frames_per_s"], fps, at_most=False),
                           _met(d["peak_rss_mb"], rss))))  # fmt: skip
        for a in d.get("apc", {}).values():
            what = f"APC `{a['config']['labels']}`, {a['config']['text_encoder']}"
            if "clip" in a:
                what += f", CLIP {a['clip']['size']} ({a['clip']['weights']} weights)"
            rows.append((f"dataset build, {a['frames']} frames, {what}: peak RSS <= {rss} MB",
                         f"{a['builder_frames_per_s']:.1f} frames/s apart from model time, "
                         f"model {a['model_ms_per_frame']:.1f} ms/frame, "
                         f"{a['peak_rss_mb']:.0f} MB", _met(a["peak_rss_mb"], rss)))  # fmt: skip

    q = p.get("query", {})
    q200 = _get(q, "text_query.200k")
    if q200 is not None:  # older bench.json files lack the limits
        lim = q.get("target_text_query_p50_ms", _query.TARGET_QUERY_P50_MS)
        rows.append((f"text query p50 <= {lim:g} ms at 200k points (text encoding included)",
                     f"{q200['p50_ms']:.1f} ms (p99 {q200['p99_ms']:.1f}; encoding "
                     f"{q200['encode_p50_ms']:.1f})", _met(q200["p50_ms"], lim)))  # fmt: skip
        for k in ("50k", "1000k"):
            if k in q["text_query"]:
                rows.append((f"text query p50 at {k} points", f"{q['text_query'][k]['p50_ms']:.1f} ms",
                             "-"))  # fmt: skip
    for k, f in q.get("text_query_floors", {}).items():  # issue 19: beside its floor
        if f.get("target_p50_ms") is None:
            continue
        v = q["text_query"][k]
        rows.append((f"text query p50 <= {f['target_p50_ms']:g} ms at {v['points']:,} points "
                     "(issue 19; default template, encoding included)",
                     f"{v['p50_ms']:.1f} ms; floor {f['floor_ms']:.1f} ms (encoding "
                     f"{f['encoding_floor_ms']:.1f} + reading the store {f['search_floor_ms']:.2f})"
                     f": x{f['over_floor']:.2f}", _met(v["p50_ms"], f["target_p50_ms"])))  # fmt: skip
    te = q.get("text_encoding", {})
    for k, v in te.items():
        if not (isinstance(v, dict) and "default" in v):
            continue
        d, lim = v["default"], te.get("target_ms")
        rows.append((f"text encoding, `{k}` template ({v['prompts']} prompts, {v['tokens_p50']} "
                     f"tokens): <= {lim:g} ms, cosine >= 0.9999 to sentence-transformers",
                     f"{d['p50_ms']:.1f} ms ({d['backend']}; floor {v['floor_ms']:.1f} ms: "
                     f"x{d['over_floor']:.2f}); sentence-transformers {v['torch']['p50_ms']:.1f} "
                     f"ms; cosine {v['min_cosine']:.7f}",
                     _both(_met(d["p50_ms"], lim), _met(0.9999, v["min_cosine"]))))  # fmt: skip
    seg = _get(q, "segment_640x480.auto_s")
    if seg is not None:
        lim = q.get("target_segment_s", _query.TARGET_SEGMENT_S)
        rows.append((f"segmentation of a 640x480 view <= {lim:g} s", f"{seg:.2f} s",
                     _met(seg, lim)))  # fmt: skip
    la = _get(q, "look_at.first_call_s")
    if la is not None:
        rows.append(("look_at (first call; floor cached)",
                     f"{la:.2f} s; {q['look_at']['cached_floor_median_s'] * 1e3:.0f} ms", "-"))  # fmt: skip
    s = p.get("server_load", {})
    if "errors" in s:
        rows.append((f"server: {s['clients']} clients, {s['queries']} queries, 0 errors",
                     f"{s['errors']} errors, {s['throughput_qps']:.1f} queries/s, p50 "
                     f"{s['p50_ms']:.0f} ms, p99 {s['p99_ms']:.0f} ms", _met(s["errors"], 0)))  # fmt: skip
        if "again" in s:  # older bench.json files lack the second pass and the floor
            a, qps, p99 = s["again"], s.get("target_qps"), s.get("target_p99_ms")
            for name, r in (("first pass, every text new to the server", s),
                            ("again, every text cached", a)):  # fmt: skip
                rows.append((f"server, {s['clients']} clients, {name}: >= {qps} queries/s, p99 "
                             f"<= {p99} ms", f"{r['throughput_qps']:.1f} queries/s, p99 "
                             f"{r['p99_ms']:.0f} ms; HTTP floor (GET /health, same clients) "
                             f"{s['http_floor_qps']:.0f} requests/s: "
                             f"{r['throughput_qps'] / s['http_floor_qps']:.2f}",
                             _both(_met(r["throughput_qps"], qps, at_most=False),
                                   _met(r["p99_ms"], p99))))  # fmt: skip
        if "one_client" in s:
            o = s["one_client"]
            rows.append(("server, one client asking one query after another (latency)",
                         f"p50 {o['p50_ms']:.1f} ms, p99 {o['p99_ms']:.1f} ms", "-"))  # fmt: skip
    a = p.get("accuracy", {})
    if "time_to_95pct_s" in a:
        rows.append(("time to accuracy: APC, 3 labelled views, 95% of the 10x-longer run's "
                     "held-out mIoU", f"{a['time_to_95pct_s']:.2f} s ({a['steps_to_95pct']} "
                     f"steps; final mIoU {a['final']['miou']:.3f})", "-"))  # fmt: skip
    rows += _room_rows(p.get("room", {}))
    rows += [tuple(r) for r in p.get("quality", {}).get("target_rows", [])]  # as it recorded them
    sc = p.get("scaling", {})
    for name in ("ingest", "dataset", "query"):
        if name in sc:
            x = sc[name]
            extra = ""
            if name == "query":
                extra = f"; search alone {x['search']['exponent']} ({x['search']['verdict']})"
            rows.append((f"scaling of {name} with {x['unit']} {x['sizes']}",
                         f"exponent {x['exponent']} ({x['verdict']}){extra}", "-"))  # fmt: skip
    return rows


def to_markdown(result: dict) -> str:
    lines = [
        f"# clipfields benchmark — {result['date']}",
        "",
        f"Machine: {result['machine']['cpu']}, {result['machine']['cores']} cores, "
        f"{result['machine']['memory_gib']} GiB, torch {result['machine']['torch']} "
        f"({result['machine']['torch_threads']} threads, {result['machine']['cpu_capability']}). "
        f"Mode: {'quick' if result['quick'] else 'full'}.",
        "",
        f"ISA: {' '.join(result['machine'].get('isa') or ['?'])}. Chosen: heads "
        f"{result['machine'].get('chosen', {}).get('heads_precision', '?')}, hash grid "
        f"{result['machine'].get('chosen', {}).get('hash_grid', '?')}.",
        "",
        "| part | metric | value |",
        "| --- | --- | --- |",
    ]
    goals = targets(result)
    if goals:
        lines[-2:-2] = ["## Targets", "", "| target | measured | met |", "| --- | --- | --- |"]
        lines[-2:-2] = [f"| {a} | {b} | {c} |" for a, b, c in goals]
        lines[-2:-2] = ["", "## Every number", ""]
    plots = [(p, Path(r["plot"]).name) for p, r in result["parts"].items() if r.get("plot")]
    if plots:
        lines[-2:-2] = ["Pictures (in the same folder): " + ", ".join(
            f"[{name}]({name}) ({part})" for part, name in plots) + ".", ""]  # fmt: skip
    rows: list = []
    _flatten("", result["limits"], rows)
    for k, v in rows:
        lines.append(f"| limits | {k} | {_fmt(v)} |")
    rows = []
    _flatten("", result.get("ratios", {}), rows)
    for k, v in rows:
        lines.append(f"| ratios | {k} | {_fmt(v)} |")
    for part, res in result["parts"].items():
        rows = []
        _flatten("", res, rows)
        for k, v in rows:
            lines.append(f"| {part} | {k} | {_fmt(v)} |")
    return "\n".join(lines) + "\n"


def run(quick: bool = False, only: list[str] | None = None, out_dir: str | Path = "bench-out"):
    """Run the benchmark; returns ``(result dict, markdown, ok)``."""
    parts = only or PARTS
    unknown = [p for p in parts if p not in PARTS and p != "limits"]
    if unknown:
        raise ClipFieldsError(f"unknown bench part(s) {unknown}; known: {', '.join(PARTS)}")
    result = {
        "date": _dt.datetime.now(_dt.UTC).isoformat(timespec="seconds"),
        "quick": quick,
        "machine": machine_description(),
        "limits": _measure_limits(quick),
        "parts": {},
    }
    todo = [p for p in parts if p != "limits"]
    folder = Path(out_dir).resolve()
    if quick:
        result["parts"] = _run_parts(todo, result["limits"], folder, quick=True)
    else:  # one interpreter a part, so its peak RSS is its own
        for part in todo:
            t0 = time.perf_counter()
            res = _run_parts([part], result["limits"], folder, quick=False)[part]
            res["part_wall_s"] = round(time.perf_counter() - t0, 2)
            result["parts"][part] = res
    ok = all("error" not in r for r in result["parts"].values())
    result["ratios"] = ratios(result)
    md = to_markdown(result)
    out = Path(out_dir)
    atomic_write_json(out / "bench.json", result)
    atomic_write_bytes(out / "bench.md", md.encode())
    return result, md, ok


_CHILD_ALL = """
import importlib, inspect, json, sys, time, traceback
job = json.loads(sys.stdin.read())
out = {}
for part in job["parts"]:
    t0 = time.perf_counter()
    try:
        mod = importlib.import_module("benchmarks." + part)
        params = inspect.signature(mod.run).parameters
        kw = {"limits": job["limits"]} if "limits" in params else {}
        if "out_dir" in params:
            kw["out_dir"] = job["out_dir"]
        res = json.loads(json.dumps(mod.run(quick=job["quick"], **kw), default=float))
    except (Exception, SystemExit) as e:  # one part failing is its own row
        res = {"error": f"{type(e).__name__}: {e}",
               "log_tail": traceback.format_exc().strip().splitlines()[-15:]}
    res["part_wall_s"] = round(time.perf_counter() - t0, 2)
    out[part] = res
sys.stdout.write("\\n@@RESULT@@" + json.dumps(out, default=float))
"""


def _run_parts(parts: list[str], limits: dict, out_dir: Path, *, quick: bool) -> dict:
    """``parts`` in one fresh interpreter, one after the other (``quick``: every part, its
    stages inline; otherwise :func:`run` gives one part a call): ``{part: result}``; a part
    that raised has ``error`` and ``log_tail``, and when the interpreter itself died every
    part has. Parts whose ``run`` takes ``out_dir`` write their pictures (PNG) there."""
    job = {"parts": parts, "limits": limits, "out_dir": str(out_dir), "quick": bool(quick)}
    proc = subprocess.run(
        [sys.executable, "-c", _CHILD_ALL],
        input=json.dumps(job),
        capture_output=True,
        text=True,
        env=child_env(**({INLINE_ENV: "1"} if quick else {})),
    )
    out = proc.stdout
    if proc.returncode != 0 or "@@RESULT@@" not in out:
        tail = (proc.stderr or out).strip().splitlines()[-15:]
        return {p: {"error": f"exit code {proc.returncode}", "log_tail": tail} for p in parts}
    return json.loads(out.rsplit("@@RESULT@@", 1)[1])


def _measure_limits(quick: bool) -> dict:
    """The machine's limits, measured in a child process: the large arrays it allocates would
    otherwise raise this process's peak RSS, which Linux hands on to every part it starts
    (``ru_maxrss`` survives fork and exec), inflating their peak RSS figures."""
    code = (
        "import json, sys\nfrom benchmarks import limits\n"
        f"sys.stdout.write('\\n@@RESULT@@' + json.dumps(limits.measure(quick={bool(quick)})))\n"
    )
    proc = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, env=child_env()
    )
    if proc.returncode != 0 or "@@RESULT@@" not in proc.stdout:
        raise RuntimeError(f"measuring the machine's limits failed: {proc.stderr[-2000:]}")
    return json.loads(proc.stdout.rsplit("@@RESULT@@", 1)[1])


def main(argv: list[str] | None = None) -> int:
    """``python -m benchmarks.runner``: run the suite (writes ``bench.json`` and ``bench.md``,
    prints the table), or re-render an earlier run's table (``--report``). A user error (an
    unknown part, an unreadable ``bench.json``) is one ``error:`` line and exit code 2; a part
    that failed makes it 1."""
    ap = argparse.ArgumentParser(
        prog="python -m benchmarks.runner",
        description="run the performance suite (writes bench.json and bench.md, prints the table)",
    )
    ap.add_argument("--quick", action="store_true", help="small sizes; a smoke test for CI")
    ap.add_argument(
        "--only", action="append", metavar="PART",
        help=f"run only this part (repeatable): {', '.join(PARTS)}",
    )  # fmt: skip
    ap.add_argument("-o", "--output", default="bench-out", help="output folder")
    ap.add_argument(
        "--report",
        metavar="BENCH_JSON",
        help="re-render the table (ratios included) of an earlier run's bench.json; runs nothing",
    )
    args = ap.parse_args(argv)
    set_threading_policy()  # the CLI's (passive OpenMP waiting), which every part's child inherits

    def body() -> int:
        if args.report:
            try:
                result = json.loads(Path(args.report).read_text())
            except (OSError, ValueError) as e:
                raise ClipFieldsError(f"{args.report}: cannot read a bench.json ({e})") from None
            result["ratios"] = ratios(result)
            print(to_markdown(result))
            return 0
        _, md, ok = run(quick=args.quick, only=args.only, out_dir=args.output)
        print(md)
        print(f"wrote {args.output}/bench.json and {args.output}/bench.md")
        return 0 if ok else 1

    return run_script(body)  # one error:/interrupted: line; SIGTERM ends it as Ctrl-C does


if __name__ == "__main__":
    sys.exit(main())
