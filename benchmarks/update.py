"""Dynamic memory: adding frames to a memory against rebuilding it (issue 27).

``python -m benchmarks.update [--quick] [-o OUT.json]``; :func:`run` returns the numbers.

A generated home (:func:`benchmarks.apartment.write_apartment`, layout :data:`LAYOUT`, one of
the held-out test layouts 4-7 that never chose a setting) captured along its walk
(:func:`~benchmarks.apartment.trajectory`) as :data:`FULL` ``base`` frames (seed 0) at
160x120 pixels, plus ``more`` frames of a second walk through the same, unchanged home
(seed 1: new views, no object moved). Every stage runs in its own child process, so each peak
RSS (``VmHWM``) is its own:

- **base**: the memory of the ``base`` frames with ``clipfields build``'s defaults
  (``BuildConfig(labels="gt", clip="none")``: ground truth on every frame, mpnet text, the
  voxel chosen from the scene; ``train()`` with ``TrainConfig()``: the field sized by
  :func:`~clipfields.train.auto_field_config`, the stop at a plateau of held-out accuracy);
- **update**: the ``more`` frames added to a copy of that run with
  :func:`clipfields.update.update_run` (``UpdateConfig()``: label the new frames, carve, merge,
  fine-tune 300 steps), what ``clipfields update RUN CAPTURE --labels gt`` runs;
- **rebuild**: the ``base + more`` frames built from scratch, as the base was.

Reported: each stage's wall seconds and peak RSS, the update's time over the rebuild's (target
<= 10 %), and the held-out accuracy of the updated and the rebuilt memory: **located**, the
share of the home's present test queries (:func:`~benchmarks.apartment.home_queries`, a fixed
bank chosen in advance) whose answer lies within 5 cm of a box of an expected class
(:class:`benchmarks.quality.HomeJudge`), and the false-positive rate on its absent ones;
scored in one more child, not timed.

``--quick``: 24 + 6 frames at 64x48, 20 training steps and a 10-step update, every 4th query:
it checks the plumbing, its numbers mean nothing.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import sys
import tempfile
import time
from pathlib import Path

#: The home (a test layout: never used to choose a setting).
LAYOUT = 4
#: Frames of the base capture and of the added one, image size, walk seeds.
FULL = {"base": 1000, "more": 100, "width": 160, "height": 120, "seeds": (0, 1)}
QUICK = {"base": 24, "more": 6, "width": 64, "height": 48, "seeds": (0, 1)}
#: ``--quick``: training steps of a build, the update's fine-tuning steps, every n-th query.
QUICK_STEPS, QUICK_UPDATE_STEPS, QUICK_QUERY_EVERY = 20, 10, 4
#: Issue 27: an update of 100 frames takes at most this share of the 1,100-frame rebuild.
TARGET_RATIO = 0.10


def _hwm_mb() -> float:
    from benchmarks.quality import _hwm_mb as hwm

    return hwm()


def child_generate(work: str, quick: bool) -> dict:
    """Write ``work/base``, ``work/more`` and ``work/all`` (base then more, the same frames)
    and the home's query list ``work/queries.json``."""
    from benchmarks.apartment import (
        build_apartment,
        trajectory,
        write_apartment,
        write_home_queries,
    )

    g = QUICK if quick else FULL
    work = Path(work)
    t0 = time.perf_counter()
    apt = build_apartment(LAYOUT)
    base = trajectory(g["base"], g["seeds"][0], apt)
    more = trajectory(g["more"], g["seeds"][1], apt)
    for name, poses in (("base", base), ("more", more), ("all", base + more)):
        write_apartment(work / name, width=g["width"], height=g["height"], apt=apt, poses=poses,
                        color_format="png")  # fmt: skip
    write_home_queries(work / "queries.json", apt)
    return {"seconds": round(time.perf_counter() - t0, 1)}


def child_build(capture: str, run: str, quick: bool) -> dict:
    """``clipfields build``'s defaults on ``capture`` into ``run`` (dataset ``run/dataset``)."""
    from clipfields.dataset import BuildConfig, build_dataset
    from clipfields.train import TrainConfig, train

    t0 = time.perf_counter()
    ds = build_dataset(capture, Path(run) / "dataset", BuildConfig(labels="gt", clip="none"),
                       progress=False)  # fmt: skip
    label_s = time.perf_counter() - t0
    tc = TrainConfig(steps=QUICK_STEPS) if quick else TrainConfig()
    res = train(ds.path, run, tc, None, progress=False)
    return {"seconds": round(time.perf_counter() - t0, 2), "label_s": round(label_s, 2),
            "steps": int(res.step), "scene_points": int(ds.summary["scene_points"]),
            "points": int(ds.summary.get("points", 0)), "stop_reason": res.stop_reason,
            "losses": {k: round(float(v), 4) for k, v in (res.losses or {}).items()},
            "peak_rss_mb": _hwm_mb()}  # fmt: skip


def child_update(run: str, capture: str, quick: bool) -> dict:
    """:func:`clipfields.update.update_run` of ``capture`` into ``run`` (ground-truth labels)."""
    from clipfields.dataset import BuildConfig
    from clipfields.update import UpdateConfig, update_run

    uc = UpdateConfig(steps=QUICK_UPDATE_STEPS) if quick else UpdateConfig()
    t0 = time.perf_counter()
    r = update_run(run, capture, BuildConfig(labels="gt", clip="none"), uc, progress=False)
    secs = time.perf_counter() - t0
    return {"seconds": round(secs, 2), "steps": int(r.train.step),
            "fine_tune_s": round(float(r.train.seconds), 2),
            "merge_s": round(secs - float(r.train.seconds), 2),  # label, carve, merge, write
            "seen": r.seen, "carved": r.carved, "kept": r.kept, "added": r.added,
            "relabelled": r.relabelled, "new_labels": list(r.new_labels),
            "peak_rss_mb": _hwm_mb()}  # fmt: skip


def memory_shape(mem) -> dict:
    """What the memory's objects are made of: their number, the labels that have one, and the
    scene cloud's ``point_spacing`` (which sizes the grouping's cell) with the nearest-neighbour
    distance quantiles 10/25/50/75/90 % of every 97th point, millimetres."""
    import numpy as np

    objs, _ = mem.objects()
    d, _ = mem.tree.query(mem.xyz[::97], k=2)
    return {"objects": len(objs), "object_labels": len({o.label for o in objs}),
            "point_spacing_mm": round(1e3 * mem.point_spacing, 2),
            "nn_quantiles_mm": [round(1e3 * float(v), 2)
                                for v in np.quantile(d[:, 1], [0.1, 0.25, 0.5, 0.75, 0.9])]}  # fmt: skip


def child_score(runs: list[str], queries: str, quick: bool) -> dict:
    """Located and false-positive rate of each run's memory on the home's queries."""
    from benchmarks.apartment import build_apartment
    from benchmarks.quality import HomeJudge, _rates
    from clipfields.eval.queries import QueryScene, evaluate, load_queries
    from clipfields.io import open_capture
    from clipfields.memory import load

    apt = build_apartment(LAYOUT)
    qs = load_queries(queries)
    if quick:
        qs = qs[::QUICK_QUERY_EVERY]
    scene = QueryScene(name=f"home{LAYOUT}", capture=Path(queries).parent / "all",
                       label_frames=[], test_frames=[], queries=queries)  # fmt: skip
    cap = open_capture(scene.capture)  # (the judge needs no frame of it)
    out = {}
    for run in runs:
        mem = load(run, progress=False)
        rows = evaluate(scene, mem, qs, capture=cap, judge=HomeJudge(apt), methods=("field",))
        out[run] = _rates(rows, "field") | {"points": mem.num_points} | memory_shape(mem)
    return out


def run(quick: bool = False, work: str | Path | None = None) -> dict:
    """Generate, build, update, rebuild and score (see the module docstring)."""
    from benchmarks.room import run_child
    from benchmarks.runner import machine_description

    def child(call: str) -> dict:
        return run_child("update", call)

    g = QUICK if quick else FULL
    out: dict = {"machine": machine_description(), "quick": quick, "layout": LAYOUT,
                 "frames": {"base": g["base"], "more": g["more"]},
                 "image": f"{g['width']}x{g['height']}",
                 "load_avg_1min_at_start": round(os.getloadavg()[0], 2)}  # fmt: skip
    with tempfile.TemporaryDirectory(prefix="cf-bench-update-") as tmp:
        w = Path(work) if work else Path(tmp)
        w.mkdir(parents=True, exist_ok=True)
        out["generate"] = child(f"child_generate({str(w)!r}, {quick})")
        out["base"] = child(f"child_build({str(w / 'base')!r}, {str(w / 'run')!r}, {quick})")
        # the update goes onto a copy: the base run stays for the record
        shutil.copytree(w / "run", w / "updated", ignore=shutil.ignore_patterns("dataset"))
        out["update"] = child(f"child_update({str(w / 'updated')!r}, {str(w / 'more')!r}, "
                              f"{quick})")  # fmt: skip
        out["rebuild"] = child(f"child_build({str(w / 'all')!r}, {str(w / 'rebuilt')!r}, "
                               f"{quick})")  # fmt: skip
        runs = [str(w / n) for n in ("run", "updated", "rebuilt")]
        scores = child(f"child_score({runs!r}, {str(w / 'queries.json')!r}, {quick})")
        out["accuracy"] = dict(zip(("base", "updated", "rebuilt"), scores.values(), strict=True))
    out["ratio"] = round(out["update"]["seconds"] / out["rebuild"]["seconds"], 4)
    out["target_ratio"] = TARGET_RATIO
    out["met"] = out["ratio"] <= TARGET_RATIO
    out["load_avg_1min_at_end"] = round(os.getloadavg()[0], 2)
    return out


def summary(r: dict) -> list[str]:
    """The printed lines of a result."""
    acc = r["accuracy"]

    def a(k):
        s = acc[k]
        return (f"located {s['located']}/{s['present']} ({s['located_rate']:.1%}), "
                f"FPR {s['fpr']:.1%} over {s['absent']} absent, {s['points']:,} points; "
                f"{s.get('objects')} objects of {s.get('object_labels')} labels, point spacing "
                f"{s.get('point_spacing_mm')} mm (nearest neighbour {s.get('nn_quantiles_mm')} mm)")  # fmt: skip

    u, b, base = r["update"], r["rebuild"], r["base"]
    return [
        f"home layout {r['layout']}, {r['frames']['base']} + {r['frames']['more']} frames at "
        f"{r['image']}{' (quick: numbers mean nothing)' if r['quick'] else ''}",
        f"base build ({r['frames']['base']} frames): {base['seconds']:.1f} s "
        f"(labels {base['label_s']:.1f} s, {base['steps']} steps), peak RSS "
        f"{base['peak_rss_mb']:.0f} MB",
        f"  {base.get('points', 0):,} labelled points; stop: {base.get('stop_reason')}; final "
        f"losses {base.get('losses')}",
        f"update (+{r['frames']['more']} frames): {u['seconds']:.1f} s ({u['steps']} steps; "
        f"{u['seen']:,} seen, {u['carved']:,} carved, {u['added']:,} added), peak RSS "
        f"{u['peak_rss_mb']:.0f} MB",
        f"  fine-tuning {u.get('fine_tune_s', float('nan')):.1f} s; labelling, carving, merging "
        f"and writing {u.get('merge_s', float('nan')):.1f} s",
        f"rebuild ({r['frames']['base'] + r['frames']['more']} frames): {b['seconds']:.1f} s "
        f"(labels {b['label_s']:.1f} s, {b['steps']} steps), peak RSS {b['peak_rss_mb']:.0f} MB",
        f"update / rebuild: {r['ratio']:.1%} (target <= {r['target_ratio']:.0%}: "
        f"{'met' if r['met'] else 'missed'})",
        f"held-out accuracy: base {a('base')}",
        f"  updated {a('updated')}",
        f"  rebuilt {a('rebuilt')}",
    ]


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m benchmarks.update", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)  # fmt: skip
    ap.add_argument("--quick", action="store_true", help="24 + 6 tiny frames (plumbing only)")
    ap.add_argument("-o", "--output", metavar="OUT.json", default=None,
                    help="also write the result as JSON")  # fmt: skip
    ap.add_argument("--keep", metavar="DIR", default=None,
                    help="work in DIR and leave the captures and runs there")  # fmt: skip
    a = ap.parse_args(argv)
    r = run(quick=a.quick, work=a.keep)
    if a.output:
        Path(a.output).write_text(json.dumps(r, indent=2))
    print(json.dumps(r, indent=2))
    print("\n".join(summary(r)))
    return 0


if __name__ == "__main__":
    sys.exit(main())
