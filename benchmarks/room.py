"""Room-scale benchmark: build, export, load and query whole scenes, with the paper's field.

``python -m benchmarks.room [--quick] [--only apartment|kitchen] [--keep DIR]``
(``--requery DIR``: only time the queries and cold starts again on the memories ``--keep``
left); :func:`run`
returns the numbers (``python -m benchmarks.runner`` part ``room``). Two scenes:

- ``apartment``: the generated four-room apartment (:mod:`benchmarks.apartment`, 25
  classes with exact labels; 200 frames at 320x240), ground-truth labels on every 4th frame,
  the scene fused at the default 2 cm. Then ``apartment.dense``: the same run with its scene
  fused again at 1 cm (:func:`child_refuse`, ~2 M points: the size of the load + query memory
  target), exported, loaded and queried the same way. ``--quick``: 40 frames at 128x96, 10
  training steps, the dense scene at 1.4 cm, and a compact field (:data:`QUICK_FIELD`, a
  smoke test of the stages: its sizes and times are not the paper field's).
- ``kitchen``: the 1000-frame 7-Scenes RedKitchen (no labels: three depth-band masks on 20
  labelled frames, :class:`~benchmarks.dataset.DepthBandSource`; a scale test, its
  answers mean nothing), at 2 cm (pinned: the automatic voxel would be 1 cm). ``--quick`` leaves
  it out (the CI smoke test runs the stages on the apartment; the kitchen's are the same code)
  unless asked for with ``--only kitchen``: then every 20th frame, the compact field.

For each, in its own child process (so each peak RSS is that stage's alone; the figure is
``VmHWM`` of ``/proc/self/status``, the peak resident set of the process including the pages
of memory-mapped files it touched): the dataset build, training the paper's field (18 x 8 hash
grid, 2**20 rows a level, 600-wide heads, 768-d all-mpnet-base-v2 text; CLIP off: no weights
here; ``--preset fast``, 400 / 150 steps, no weight decay on the semantic head:
``TrainConfig.decay_normalized_heads``), ``export`` (which first computes the run's feature
store), and, on the exported memory, ``load`` alone and ``load`` + queries (``load_run``: the
run folder, its store cached). Reported: scene points, the run folder's and the exported
memory's sizes (and per file), each stage's seconds and peak RSS, text query p50/p99 over 40
distinct queries with the mpnet encoding included (never memoised; the encoder's share and the
search alone beside), the store's quality against the field's exact float32 outputs, streamed
over every scene point, for the run's label names and the query bench's 33 phrases (how many
keep the same best point, the float32 score the store's answer gives up, the largest score
error) and, for the apartment, how many classes a query by name lands on (the class of the
nearest box within 3 cm of the best point), with float32 features and with the store.

Floors and ratios: a search must read the store's semantic codes once; the floor is their size
over the machine's measured memory bandwidth (``limits``), and ``search_over_floor`` is the
measured search p50 over it. Where the scene has more than 1 M points, the query child also
times the first 1 M points of the same store (``query.at_1m``) for the 1 M-point target.

Targets (issue 15): peak RSS of load + query <= 2 GB for a 2 M-point scene; query p50 <= 100 ms
at 1 M points; exported memory <= 300 MB at the paper's grid size.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import clipfields
from benchmarks import child_env, eval_stage, inline_stages
from benchmarks.apartment import APARTMENT_CLASSES, build_apartment, write_apartment
from benchmarks.dataset import DepthBandSource
from benchmarks.limits import memory_bandwidth
from benchmarks.query import QUERIES, _Encoder
from clipfields.dataset import BuildConfig, build_dataset
from clipfields.encoders import TextEncoder
from clipfields.export import export_memory
from clipfields.field import FieldConfig, HashGridConfig
from clipfields.files import atomic_save_safetensors
from clipfields.ingest import ingest, pixel_stride_for
from clipfields.io import open_capture
from clipfields.memory import Memory
from clipfields.paths import sample_scene
from clipfields.runs import (
    CACHE_DIR,
    OPTIM_FILE,
    RunFolder,
    load_field,
    read_run_config,
    run_store,
)
from clipfields.store import FeatureStore, HeadStore, read_scene
from clipfields.train import TrainConfig, train

TARGET_LOAD_QUERY_RSS_GB = 2.0
TARGET_RSS_POINTS = 2_000_000
TARGET_QUERY_P50_MS = 100.0
TARGET_QUERY_POINTS = 1_000_000
TARGET_EXPORT_MB = 300.0
#: Issue 19: ``clipfields query MEMORY TEXT`` as a one-shot process.
TARGET_COLD_START_S = 2.0
TARGET_COLD_START_MB = 1000.0
#: ``--quick``'s field (the full bench trains the paper's, :class:`FieldConfig`'s defaults):
#: the stages run the same code on a field whose run folder is megabytes, not 1.5 GB.
QUICK_FIELD = {"levels": 8, "features": 2, "log2_table_size": 14, "hidden": 64}


def _hwm_mb() -> float:
    """Peak resident set size of this process (``VmHWM``), MB."""
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith("VmHWM:"):
            return round(int(line.split()[1]) / 1024, 1)
    import resource

    return round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024, 1)


def _du(path: Path) -> dict:
    files = {p.relative_to(path).as_posix(): p.stat().st_size for p in path.rglob("*")
             if p.is_file()}  # fmt: skip
    return {"bytes": sum(files.values()), "files": files}


def config(scene: str, quick: bool) -> dict:
    """The settings of one scene's benchmark (see the module docstring)."""
    if scene == "apartment":
        frames = 40 if quick else 200
        return {
            "generate": {
                "frames": frames,
                "width": 128 if quick else 320,
                "height": 96 if quick else 240,
                "seed": 0,
            },
            # ground truth on every 4th frame; the scene at 2 cm (what the automatic voxel gives)
            "build": {
                "labels": "gt",
                "label_frames": list(range(0, frames, 4)),
                "text_encoder": "mpnet",
                "clip": "none",
                "voxel_size": 0.02,
            },
            "steps": 10 if quick else 400,
            "dense_voxel": 0.014 if quick else 0.01,
            "field": QUICK_FIELD if quick else None,
        }
    return {
        "build": {
            "labels": "depth-bands",
            "stride": 20 if quick else 1,
            "num_labelled": 20,
            "text_encoder": "mpnet",
            "clip": "none",
            "max_points_per_frame": 20_000,
            "voxel_size": 0.02,  # the scale test's resolution (the automatic one is 1 cm)
        },
        "steps": 10 if quick else 150,
        "field": QUICK_FIELD if quick else None,
    }


# ----------------------------------------------------------------------------- children


def child_generate(out: str, frames: int, width: int, height: int, seed: int) -> dict:

    t0 = time.perf_counter()
    write_apartment(out, frames=frames, width=width, height=height, seed=seed)
    return {"seconds": round(time.perf_counter() - t0, 2), "peak_rss_mb": _hwm_mb()}


def child_build(capture: str, out: str, build: dict) -> dict:

    cfg = BuildConfig(**build)
    source = DepthBandSource() if cfg.labels == "depth-bands" else None
    t0 = time.perf_counter()
    res = build_dataset(capture, out, cfg, source=source, overwrite=True, progress=False)
    s = res.summary
    return {"seconds": round(time.perf_counter() - t0, 2), "frames": s["frames"],
            "labelled_frames": s["labelled_frames"], "labelled_points": s["points"],
            "labels": len(s["labels"]), "scene_points": s["scene_points"],
            "voxel_m": cfg.voxel_size, "scene_pixel_stride": s["scene_pixel_stride"],
            "peak_rss_mb": _hwm_mb()}  # fmt: skip


def _field_config(field: dict | None) -> FieldConfig:
    """The paper's field (``None``), or a smaller one: ``{levels, features, log2_table_size,
    hidden}`` (:data:`QUICK_FIELD`)."""
    if field is None:
        return FieldConfig(clip_dim=None)
    grid = HashGridConfig(levels=field["levels"], features=field["features"],
                          log2_table_size=field["log2_table_size"])  # fmt: skip
    return FieldConfig(grid=grid, hidden=field["hidden"], clip_dim=None)


def child_train(dataset: str, run: str, steps: int, field: dict | None = None) -> dict:

    # no decay on the semantic head: with it, 3 of 6 runs of this scene ended in a late loss
    # spike that lost classes (TrainConfig.decay_normalized_heads; docs/benchmarks.md)
    cfg = TrainConfig.preset("fast", steps=steps, checkpoint_every=0, decay_normalized_heads=False)
    t0 = time.perf_counter()
    res = train(dataset, run, cfg, _field_config(field), progress=False)
    return {"seconds": round(time.perf_counter() - t0, 2), "steps": res.step,
            "points_per_s": round(res.points_per_s), "train_accuracy": round(res.train_accuracy, 4),
            "peak_rss_mb": _hwm_mb()}  # fmt: skip


def _class_queries(run: str) -> list[str]:

    cfg = read_run_config(run)
    return list(cfg.get("text_prompts") or cfg["vocabulary"])


def child_export(run: str, out: str, quality: str | None = "generic") -> dict:
    """Export (computing the run's feature store first), then, unless ``quality`` is None, the
    store's quality against the field's exact float32 outputs, streamed over every scene point
    (``"apartment"``: also the classes found at the best points)."""
    import numpy as np
    import torch

    t0 = time.perf_counter()
    store, field = run_store(run, progress=False)
    store_s = time.perf_counter() - t0
    hwm_store = _hwm_mb()
    t1 = time.perf_counter()
    res = export_memory(run, out, progress=False)
    export_s = time.perf_counter() - t1
    res_out = {
        "store_seconds": round(store_s, 2),
        "store_points_per_s": round(store.num_points / max(store_s, 1e-9)),
        "store_peak_rss_mb": hwm_store,
        "export_seconds": round(export_s, 2),
        "store": store.describe() | {"heads_info": json.loads(store.meta.get("heads", "{}"))},
        "memory_bytes": res["bytes"],
        "memory_files": res["files"],
    }
    if quality is None:
        return res_out | {"peak_rss_mb": _hwm_mb()}
    xyz, _ = read_scene(RunFolder(run).scene)

    classes = _class_queries(run)
    queries = classes + [x for x in QUERIES if x not in classes]
    enc = TextEncoder("mpnet")
    E = enc.encode(queries).astype(np.float32)
    E /= np.linalg.norm(E, axis=1, keepdims=True)
    approx = store.heads["semantic"].scores(E)
    if field is None:
        field, _ = load_field(run)
    exact = np.empty_like(approx)
    t2 = time.perf_counter()
    with torch.inference_mode():
        for s in range(0, len(xyz), 16384):
            f = field(torch.from_numpy(np.asarray(xyz[s : s + 16384])), heads=["semantic"])
            f = torch.nn.functional.normalize(f["semantic"], dim=-1).numpy()
            exact[s : s + 16384] = f @ E.T
    exact_s = time.perf_counter() - t2
    ia, ib = exact.argmax(0), approx.argmax(0)
    cols = np.arange(len(queries))
    regret = exact[ia, cols] - exact[ib, cols]
    dist = np.linalg.norm(np.asarray(xyz)[ia] - np.asarray(xyz)[ib], axis=1)
    q = {
        "queries": len(queries),
        "same_best_point": int((ia == ib).sum()),
        "best_point_distance_m": {
            "median": round(float(np.median(dist)), 4),
            "max": round(float(dist.max()), 4),
        },  # fmt: skip
        "score_given_up": {
            "max": round(float(regret.max()), 5),
            "mean": round(float(regret.mean()), 6),
        },  # fmt: skip
        "score_error_max": round(float(np.abs(exact - approx).max()), 5),
    }
    if quality == "apartment":
        apt = build_apartment()
        n = len(classes)  # the class names come first
        ca = apt.class_at(np.asarray(xyz)[ia[:n]])
        cb = apt.class_at(np.asarray(xyz)[ib[:n]])
        want = np.array([APARTMENT_CLASSES.index(c) for c in classes])
        q["class_queries"] = n
        q["same_class_at_best_point"] = int((ca == cb).sum())
        q["classes_found_float32"] = int((ca == want).sum())
        q["classes_found_store"] = int((cb == want).sum())
    return res_out | {"exact_pass_seconds": round(exact_s, 2), "quality": q,
                      "peak_rss_mb": _hwm_mb()}  # fmt: skip


def child_load(path: str) -> dict:

    t0 = time.perf_counter()
    mem = clipfields.load(path, progress=False)
    return {"seconds": round(time.perf_counter() - t0, 3), "points": mem.num_points,
            "peak_rss_mb": _hwm_mb()}  # fmt: skip


def _pct(xs, q):
    import numpy as np

    return round(float(np.percentile(np.asarray(xs) * 1e3, q)), 2)


def _time_queries(mem, queries, enc) -> dict:
    total, encode = [], []
    for q in queries:
        t0 = time.perf_counter()
        mem.query(q, top_k=10)
        total.append(time.perf_counter() - t0)
        encode.append(enc.last)
    search = [a - b for a, b in zip(total, encode, strict=True)]
    return {"points": mem.num_points, "n": len(total), "p50_ms": _pct(total, 50),
            "p99_ms": _pct(total, 99), "encode_p50_ms": _pct(encode, 50),
            "search_p50_ms": _pct(search, 50)}  # fmt: skip


def child_query(path: str, n_queries: int) -> dict:
    """Load the exported memory, then time distinct text queries (mpnet encoding included)."""

    enc = _Encoder()
    mem = clipfields.load(path, text_encoder=enc, progress=False)
    mem.query("warm-up query")  # the encoder's first call, the store's pages
    qs = [q if j < len(QUERIES) else f"{q} {j}" for j, q in
          enumerate((QUERIES * (1 + n_queries // len(QUERIES)))[:n_queries])]  # fmt: skip
    out = {"text_encoder": enc.name, **_time_queries(mem, qs, enc)}
    out["peak_rss_mb"] = _hwm_mb()
    if mem.num_points > TARGET_QUERY_POINTS:  # the same store, first 1 M points
        n = TARGET_QUERY_POINTS
        h = mem.store.heads["semantic"]
        sub = FeatureStore({"semantic": HeadStore(h.codes[:n], h.scale[:n] if h.scale is not None
                                                  else None, h.basis, h.chunk)})  # fmt: skip
        m1 = Memory(mem.xyz[:n], mem.rgb[:n], sub, mem.vocabulary, mem.label_embeddings,
                    text_encoder=enc)  # fmt: skip
        m1.query("warm-up query")
        # the same strings: m1 has its own (empty) text cache, so each is encoded again
        out["at_1m"] = _time_queries(m1, qs, enc)
    return out


_CODE = """
import json, sys
from benchmarks import {module}
sys.stdout.write("\\n@@RESULT@@" + json.dumps({module}.{call}, default=float))
"""


def run_child(module: str, call: str) -> dict:
    """Run ``benchmarks.<module>.<call>`` in a fresh interpreter (so its peak RSS is its
    own) and return its JSON value; the bench parts' one way to run a stage apart (in this
    process for a quick run: :func:`benchmarks.inline_stages`)."""
    if inline_stages():
        return eval_stage(f"{module}.{call}", (module,))
    # passive OpenMP waiting, as the CLI sets it (clipfields.cli): with the default spinning,
    # an mpnet query ran many times slower on the busy 2-core machine
    env = child_env(OMP_WAIT_POLICY=os.environ.get("OMP_WAIT_POLICY", "PASSIVE"))
    p = subprocess.run([sys.executable, "-c", _CODE.format(module=module, call=call)],
                       capture_output=True, text=True, env=env)  # fmt: skip
    if p.returncode != 0 or "@@RESULT@@" not in p.stdout:
        raise RuntimeError(f"{module} bench child {call[:60]} failed:\n{p.stderr[-3000:]}")
    return json.loads(p.stdout.rsplit("@@RESULT@@", 1)[1])


def _child(call: str) -> dict:
    return run_child("room", call)


# ----------------------------------------------------------------------------- driver


def child_refuse(capture: str, src_run: str, dst_run: str, voxel: float) -> dict:
    """A copy of a run (no cache) whose scene is the capture fused at ``voxel`` metres with the
    builder's fusion code and pixel stride: the same field over a denser scene."""

    shutil.copytree(src_run, dst_run, ignore=shutil.ignore_patterns(CACHE_DIR, OPTIM_FILE))
    cap = open_capture(capture)
    t0 = time.perf_counter()
    res = ingest(cap, voxel_size=voxel, pixel_stride=pixel_stride_for(cap.read(0), voxel))
    atomic_save_safetensors(RunFolder(dst_run).scene, {"xyz": res.xyz, "rgb": res.rgb})
    RunFolder(dst_run).record_scene()  # a scene replaced on purpose: its checksum recorded
    return {"voxel_m": voxel, "scene_points": res.points_out,
            "seconds": round(time.perf_counter() - t0, 2), "peak_rss_mb": _hwm_mb()}  # fmt: skip


def cold_start(mem: Path, text: str = "sofa", repeats: int = 3) -> dict:
    """``clipfields query MEM TEXT`` as a new process, ``repeats`` times: wall seconds from the
    process's start to its exit (the answer printed) and its own peak RSS (``os.wait4``'s
    ``ru_maxrss``), median and max. The encoder's one-off ONNX export is done already (the
    query child ran first); what is measured is every later process. Targets (issue 19):
    <= 2 s and <= 1 GB."""
    walls, rss = _processes([sys.executable, "-m", "clipfields", "query", str(mem), text],
                            repeats)  # fmt: skip
    floor, _ = _processes([sys.executable, "-c", "import numpy"], repeats)
    p50 = sorted(walls)[len(walls) // 2]
    floor_p50 = sorted(floor)[len(floor) // 2]
    return {"text": text, "n": repeats, "wall_s_p50": round(p50, 2),
            "wall_s_max": round(max(walls), 2), "peak_rss_mb": round(max(rss), 1),
            "floor_s": round(floor_p50, 3), "over_floor": round(p50 / floor_p50, 1),
            "target_s": TARGET_COLD_START_S, "target_mb": TARGET_COLD_START_MB}  # fmt: skip


def _processes(cmd: list[str], repeats: int) -> tuple[list[float], list[float]]:
    """Run ``cmd`` ``repeats`` times: wall seconds from start to exit and peak RSS (MB) of
    each run. The floor of a cold start is ``python -c "import numpy"``: a new interpreter
    and the one library any answer from the store needs, nothing of ours."""
    env = {**os.environ, "OMP_WAIT_POLICY": os.environ.get("OMP_WAIT_POLICY", "PASSIVE")}
    walls, rss = [], []
    for _ in range(repeats):
        with tempfile.TemporaryFile() as err:
            t0 = time.perf_counter()
            p = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=err, env=env)
            _, status, usage = os.wait4(p.pid, 0)  # the child's own rusage (Popen not reaping)
            walls.append(time.perf_counter() - t0)
            p.returncode = os.waitstatus_to_exitcode(status)
            if p.returncode:
                err.seek(0)
                raise RuntimeError(f"{' '.join(cmd[1:])}: exit {p.returncode}: "
                                   f"{err.read().decode(errors='replace')[-400:]}")  # fmt: skip
        rss.append(usage.ru_maxrss / 1024)
    return walls, rss


def _deploy(run: Path, mem: Path, quality: str | None, quick: bool, limits, points: int) -> dict:
    """Export, then load and query in children; ``quality``: None (skip the exact pass),
    ``"generic"`` or ``"apartment"`` (classes found)."""
    out: dict = {"scene_points": points, "run_size_before_store": _du(run)["bytes"]}
    out["export"] = _child(f"child_export({str(run)!r}, {str(mem)!r}, {quality!r})")
    out["run_size"] = _du(run)
    out["memory_size"] = _du(mem)
    out["load_run"] = _child(f"child_load({str(run)!r})")
    out["load_memory"] = _child(f"child_load({str(mem)!r})")
    out["query"] = _child(f"child_query({str(mem)!r}, {8 if quick else 40})")
    out["cold_start"] = cold_start(mem, repeats=1 if quick else 3)
    out["peak_rss_mb"] = {
        "store": out["export"]["store_peak_rss_mb"],
        "load": out["load_memory"]["peak_rss_mb"],
        "load_run": out["load_run"]["peak_rss_mb"],
        "load_and_query": out["query"]["peak_rss_mb"],
    }
    if limits and limits.get("memory_bandwidth_Bps"):
        sem = out["export"]["store"]["heads"]["semantic"]
        codes = points * sem["dims"] * (1 if sem["dtype"] == "int8" else 2)
        floor_ms = 1e3 * codes / limits["memory_bandwidth_Bps"]
        out["search_floor_ms"] = round(floor_ms, 3)
        out["search_over_floor"] = round(out["query"]["search_p50_ms"] / max(floor_ms, 1e-9), 1)
    return out


def bench_scene(scene: str, quick: bool, tmp: Path, limits: dict | None = None) -> dict:
    """One scene's numbers (every stage in its own child; see the module docstring)."""

    cfg = config(scene, quick)
    out: dict = {"config": cfg}
    if scene == "apartment":
        capture = tmp / "apartment"
        g = cfg["generate"]
        out["generate"] = _child(f"child_generate({str(capture)!r}, {g['frames']}, {g['width']}, "
                                 f"{g['height']}, {g['seed']})")  # fmt: skip
    else:
        capture = sample_scene("7scenes-redkitchen")
    ds, run, mem = tmp / f"{scene}-ds", tmp / f"{scene}-run", tmp / f"{scene}-mem"
    out["build"] = _child(f"child_build({str(capture)!r}, {str(ds)!r}, {cfg['build']!r})")
    out["train"] = _child(f"child_train({str(ds)!r}, {str(run)!r}, {cfg['steps']}, "
                          f"{cfg['field']!r})")  # fmt: skip
    shutil.rmtree(ds, ignore_errors=True)
    out.update(_deploy(run, mem, scene if scene == "apartment" else "generic", quick, limits,
                       out["build"]["scene_points"]))  # fmt: skip
    out["peak_rss_mb"] = {
        "build": max(out["build"]["peak_rss_mb"], out["train"]["peak_rss_mb"]),
        "dataset": out["build"]["peak_rss_mb"],
        "train": out["train"]["peak_rss_mb"],
        **out["peak_rss_mb"],
    }
    if "dense_voxel" in cfg:  # the same field over the scene fused finer (~2 M points)
        dense = tmp / f"{scene}-run-dense"
        d = {"refuse": _child(f"child_refuse({str(capture)!r}, {str(run)!r}, {str(dense)!r}, "
                              f"{cfg['dense_voxel']})")}  # fmt: skip
        d.update(_deploy(dense, tmp / f"{scene}-mem-dense", None, quick, limits,
                         d["refuse"]["scene_points"]))  # fmt: skip
        out["dense"] = d
        shutil.rmtree(dense, ignore_errors=True)
    shutil.rmtree(run, ignore_errors=True)
    return out


def run(
    quick: bool = False, limits: dict | None = None, only: str | None = None, keep=None
) -> dict:
    """Both scenes (or ``only`` one); returns a JSON-able dict (see the module docstring).
    ``keep``: a folder to leave the exported memories in (``SCENE-mem``, ``SCENE-mem-dense``)
    for timing queries again (``room.child_query(path, n)``); default a temporary folder."""
    out: dict = {"load_avg_1min_at_start": round(os.getloadavg()[0], 2)}
    t0 = time.perf_counter()
    with tempfile.TemporaryDirectory(prefix="cf-bench-room-") as tmp:
        work = Path(keep) if keep else Path(tmp)
        work.mkdir(parents=True, exist_ok=True)
        # --quick: the apartment alone unless another scene is asked for (CI's time)
        for scene in ("apartment", "kitchen") if only or not quick else ("apartment",):
            if only in (None, scene):
                out[scene] = bench_scene(scene, quick, work, limits)
    out["seconds"] = round(time.perf_counter() - t0, 1)
    out["targets"] = {
        "load_query_peak_rss_gb": TARGET_LOAD_QUERY_RSS_GB,
        "load_query_points": TARGET_RSS_POINTS,
        "query_p50_ms": TARGET_QUERY_P50_MS,
        "query_points": TARGET_QUERY_POINTS,
        "export_mb": TARGET_EXPORT_MB,
    }
    out["load_avg_1min_at_end"] = round(os.getloadavg()[0], 2)
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m benchmarks.room", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)  # fmt: skip
    ap.add_argument(
        "--quick", action="store_true", help="small apartment, every 10th kitchen frame"
    )
    ap.add_argument("--only", choices=("apartment", "kitchen"), default=None)
    ap.add_argument("--keep", metavar="DIR", default=None,
                    help="leave the exported memories in DIR (default: a temporary folder)")  # fmt: skip
    ap.add_argument("--requery", metavar="DIR", default=None,
                    help="only time queries again (40, in a child each) and cold starts on the "
                         "memories --keep left in DIR")  # fmt: skip
    a = ap.parse_args(argv)
    if a.requery:
        res = {"load_avg_1min_at_start": round(os.getloadavg()[0], 2)}
        for m in sorted(Path(a.requery).glob("*-mem*")):
            res[m.name] = {"query": _child(f"child_query({str(m)!r}, 40)"),
                           "cold_start": cold_start(m)}  # fmt: skip
        res["load_avg_1min_at_end"] = round(os.getloadavg()[0], 2)
        print(json.dumps(res, indent=2))
        return 0

    lim = {"memory_bandwidth_Bps": memory_bandwidth(256, 2)}
    r = run(quick=a.quick, limits=lim, only=a.only, keep=a.keep)
    print(json.dumps(r, indent=2))
    for scene in ("apartment", "kitchen"):
        if scene not in r:
            continue
        s = r[scene]
        q = s["query"]
        print(f"{scene}: {s['scene_points']:,} points; run {s['run_size']['bytes'] / 1e6:.0f} MB, "
              f"memory {s['memory_size']['bytes'] / 1e6:.0f} MB; peak RSS (MB) {s['peak_rss_mb']}; "
              f"query p50 {q['p50_ms']} ms p99 {q['p99_ms']} ms (encode {q['encode_p50_ms']}, "
              f"search {q['search_p50_ms']})")  # fmt: skip
    return 0


if __name__ == "__main__":
    sys.exit(main())
