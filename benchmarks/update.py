"""Dynamic memory: adding frames to a memory against rebuilding it (issue 27).

``python -m benchmarks.update [--quick] [-o OUT.json]``; :func:`run` returns the numbers.

A generated home (:func:`benchmarks.apartment.write_apartment`, layout :data:`LAYOUT`, one of
the held-out test layouts 4-7 that never chose a setting) captured along its walk
(:func:`~benchmarks.apartment.trajectory`) as :data:`FULL` ``base`` frames (seed 0) at
160x120 pixels, plus ``more`` frames of a second walk through the same, unchanged home
(seed 1: new views, no object moved), and ``more`` frames of the same second walk through the
home rearranged (:func:`benchmarks.apartment.rearranged`: one object moved, one gone, one new).
Every stage runs in its own child process, so each peak RSS (``VmHWM``) is its own:

- **base**: the memory of the ``base`` frames with ``clipfields build``'s defaults
  (``BuildConfig(labels="gt", clip="none")``: ground truth on every frame, mpnet text, the
  voxel chosen from the scene; ``train()`` with ``TrainConfig()``: the field sized by
  :func:`~clipfields.train.auto_field_config`, the stop at a plateau of held-out accuracy);
- **update**: the ``more`` frames added to a copy of that run with
  :func:`clipfields.update.update_run` (``UpdateConfig()``: label the new frames, carve, merge,
  fine-tune while the news teach it something), what ``clipfields update RUN CAPTURE --labels
  gt`` runs; :data:`REPEATS` times, each on a fresh copy, the median timed (one run's seconds
  vary by +-15 % on the 2-core machine);
- **rebuild**: the ``base + more`` frames built from scratch, as the base was;
- **rearranged**: the rearranged home's ``more`` frames added to a copy of the base run, as the
  update (timed once; the same rebuild is its reference).

Reported: each stage's wall seconds and peak RSS, the update's time over the rebuild's (target
<= 10 %), and the held-out accuracy of the updated and the rebuilt memory: **located**, the
share of the home's present test queries (:func:`~benchmarks.apartment.home_queries`, a fixed
bank chosen in advance) whose answer lies within 5 cm of a box of an expected class
(:class:`benchmarks.quality.HomeJudge`), and the false-positive rate on its absent ones; for the
rearranged home the same on its own queries and the issue's checks (:func:`judge_changes`);
scored in one more child, not timed. Both timed stages start their clocks after their imports
(:func:`_imports`).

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
#: Timed updates of the unchanged home (the median is reported).
REPEATS = 3
#: How near (m) an object's centre must be to a box to stand there (:func:`judge_changes`).
NEAR = 0.05
#: Issue 27: an update of 100 frames takes at most this share of the 1,100-frame rebuild.
TARGET_RATIO = 0.10


def _hwm_mb() -> float:
    from benchmarks.quality import _hwm_mb as hwm

    return hwm()


def child_generate(work: str, quick: bool) -> dict:
    """Write ``work/base``, ``work/more`` and ``work/all`` (base then more, the same frames),
    the home's query list ``work/queries.json``, and the rearranged home's second walk
    ``work/more-rearranged`` with its queries ``work/queries-rearranged.json`` and its changes
    ``work/changes.json``."""
    from benchmarks.apartment import (
        build_apartment,
        rearranged,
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
    after, changes = rearranged(apt, seed=0)
    write_apartment(work / "more-rearranged", width=g["width"], height=g["height"], apt=after,
                    poses=trajectory(g["more"], g["seeds"][1], after), color_format="png")  # fmt: skip
    write_home_queries(work / "queries-rearranged.json", after)
    (work / "changes.json").write_text(json.dumps(changes))
    return {"seconds": round(time.perf_counter() - t0, 1),
            "changes": {k: v["class"] for k, v in changes.items()}}  # fmt: skip


def _imports() -> None:
    """What both timed stages import before their clock starts: the modules, and
    ``torch._dynamo``, which torch imports on an optimiser's first use (seconds on the 2-core
    EPYC, once a process: a server or a Python session pays it once, not every update)."""
    import torch._dynamo  # noqa: F401


def child_build(capture: str, run: str, quick: bool) -> dict:
    """``clipfields build``'s defaults on ``capture`` into ``run`` (dataset ``run/dataset``)."""
    from clipfields.dataset import BuildConfig, build_dataset
    from clipfields.train import TrainConfig, train

    _imports()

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

    _imports()
    uc = UpdateConfig(steps=QUICK_UPDATE_STEPS) if quick else UpdateConfig()
    t0 = time.perf_counter()
    r = update_run(run, capture, BuildConfig(labels="gt", clip="none"), uc, progress=False)
    secs = time.perf_counter() - t0
    return {"seconds": round(secs, 2), "steps": int(r.train.step),
            "fine_tune_s": round(float(r.train.seconds), 2),
            "merge_s": round(secs - float(r.train.seconds), 2),  # label, carve, merge, write
            "seen": r.seen, "carved": r.carved, "kept": r.kept, "added": r.added,
            "relabelled": r.relabelled, "new_labels": list(r.new_labels),
            "news_accuracy": r.news_accuracy, "stop_reason": r.train.stop_reason,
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


def _at(objs, label: str, box) -> bool:
    """Whether an object labelled ``label`` has its centre within :data:`NEAR` of ``box``
    (``[lo, hi]``, metres, world frame)."""
    import numpy as np

    lo, hi = (np.asarray(b, float) for b in box)
    for o in objs:
        c = np.asarray(o.centroid, float)
        if o.label == label and np.linalg.norm(np.maximum(np.maximum(lo - c, c - hi), 0)) <= NEAR:
            return True
    return False


def judge_changes(mem, changes: dict, after) -> dict:
    """The issue's checks of a memory updated with a rearranged home (``changes`` of
    :func:`benchmarks.apartment.rearranged`, ``after`` its layout): ``{"moved": an object of
    its label at its new place, "moved_old": none at its old place, "gone": none at its place
    and, when it was the last of its class, its query not found and seen gone, "new": an
    object of its label at its place}``."""
    objs, _ = mem.objects()
    mv, gn, nw = changes["moved"], changes["gone"], changes["new"]
    gone_ok = not _at(objs, gn["class"], gn["before"])
    if not after.objects_of_class(gn["class"]):
        q = mem.query(gn["class"])
        gone_ok = gone_ok and q.found is False and q.seen_gone is not None
    return {"moved": _at(objs, mv["class"], mv["after"]),
            "moved_old": not _at(objs, mv["class"], mv["before"]),
            "gone": gone_ok, "new": _at(objs, nw["class"], nw["after"])}  # fmt: skip


def child_score(runs: list[str], work: str, quick: bool) -> dict:
    """Located and false-positive rate of each run's memory on its home's queries (a run
    whose name starts with ``rearranged``: the rearranged home's, and :func:`judge_changes`)."""
    from benchmarks.apartment import build_apartment, rearranged
    from benchmarks.quality import HomeJudge, _rates
    from clipfields.eval.queries import QueryScene, evaluate, load_queries
    from clipfields.io import open_capture
    from clipfields.memory import load

    work = Path(work)
    apt = build_apartment(LAYOUT)
    after, _ = rearranged(apt, seed=0)
    changes = json.loads((work / "changes.json").read_text())
    out = {}
    for run in runs:
        moved = Path(run).name.startswith("rearranged")
        queries = work / ("queries-rearranged.json" if moved else "queries.json")
        qs = load_queries(queries)
        if quick:
            qs = qs[::QUICK_QUERY_EVERY]
        cap = work / ("more-rearranged" if moved else "all")
        scene = QueryScene(name=f"home{LAYOUT}", capture=cap, label_frames=[], test_frames=[],
                           queries=queries)  # fmt: skip
        mem = load(run, progress=False)
        judge = HomeJudge(after if moved else apt)
        rows = evaluate(scene, mem, qs, capture=open_capture(cap), judge=judge,
                        methods=("field",))  # fmt: skip
        out[run] = _rates(rows, "field") | {"points": mem.num_points} | memory_shape(mem)
        if moved:
            out[run]["changes"] = judge_changes(mem, changes, after)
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
        out["changes"] = out["generate"]["changes"]
        out["base"] = child(f"child_build({str(w / 'base')!r}, {str(w / 'run')!r}, {quick})")

        def update(name: str, capture: str) -> dict:  # onto a copy: the base run stays
            shutil.copytree(w / "run", w / name, ignore=shutil.ignore_patterns("dataset"))
            return child(f"child_update({str(w / name)!r}, {str(w / capture)!r}, {quick})")

        tries = [update("updated" if i == 0 else f"updated-{i}", "more")
                 for i in range(1 if quick else REPEATS)]  # fmt: skip
        out["update"] = sorted(tries, key=lambda u: u["seconds"])[len(tries) // 2] | {
            "tries_s": [u["seconds"] for u in tries]}  # fmt: skip
        out["rearranged"] = update("rearranged", "more-rearranged")
        out["rebuild"] = child(f"child_build({str(w / 'all')!r}, {str(w / 'rebuilt')!r}, "
                               f"{quick})")  # fmt: skip
        runs = [str(w / n) for n in ("run", "updated", "rebuilt", "rearranged")]
        scores = child(f"child_score({runs!r}, {str(w)!r}, {quick})")
        out["accuracy"] = dict(zip(("base", "updated", "rebuilt", "rearranged"),
                                   scores.values(), strict=True))  # fmt: skip
    out["ratio"] = round(out["update"]["seconds"] / out["rebuild"]["seconds"], 4)
    out["rearranged_ratio"] = round(out["rearranged"]["seconds"] / out["rebuild"]["seconds"], 4)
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

    def upd(u):
        return [
            f"{u['seconds']:.1f} s ({u['steps']} steps; {u['seen']:,} seen, {u['carved']:,} "
            f"carved, {u['added']:,} added), peak RSS {u['peak_rss_mb']:.0f} MB",
            f"  fine-tuning loop {u.get('fine_tune_s', float('nan')):.1f} s (stop: "
            f"{u.get('stop_reason')}; the field's accuracy on the news before it: "
            f"{u.get('news_accuracy')}); labelling, carving, merging, set-up and writing "
            f"{u.get('merge_s', float('nan')):.1f} s",
        ]  # fmt: skip

    u, b, base = r["update"], r["rebuild"], r["base"]
    lines = [
        f"home layout {r['layout']}, {r['frames']['base']} + {r['frames']['more']} frames at "
        f"{r['image']}{' (quick: numbers mean nothing)' if r['quick'] else ''}",
        f"base build ({r['frames']['base']} frames): {base['seconds']:.1f} s "
        f"(labels {base['label_s']:.1f} s, {base['steps']} steps), peak RSS "
        f"{base['peak_rss_mb']:.0f} MB",
        f"  {base.get('points', 0):,} labelled points; stop: {base.get('stop_reason')}; final "
        f"losses {base.get('losses')}",
    ]
    first, *rest = upd(u)
    tries = u.get("tries_s")
    lines += [f"update (+{r['frames']['more']} frames of the unchanged home; the median of "
              f"{len(tries or [1])}: {tries}): {first}", *rest]  # fmt: skip
    if "rearranged" in r:
        first, *rest = upd(r["rearranged"])
        ch = r.get("changes") or {}
        lines += [f"update (+{r['frames']['more']} frames of the home rearranged: moved "
                  f"{ch.get('moved')}, gone {ch.get('gone')}, new {ch.get('new')}): {first}",
                  *rest]  # fmt: skip
    lines += [
        f"rebuild ({r['frames']['base'] + r['frames']['more']} frames): {b['seconds']:.1f} s "
        f"(labels {b['label_s']:.1f} s, {b['steps']} steps), peak RSS {b['peak_rss_mb']:.0f} MB",
        f"update / rebuild: {r['ratio']:.1%} (target <= {r['target_ratio']:.0%}: "
        f"{'met' if r['met'] else 'missed'})",
    ]
    if "rearranged_ratio" in r:
        lines.append(f"rearranged update / rebuild: {r['rearranged_ratio']:.1%}")
    lines += [f"held-out accuracy: base {a('base')}", f"  updated {a('updated')}",
              f"  rebuilt {a('rebuilt')}"]  # fmt: skip
    if "rearranged" in acc:
        lines += [f"  rearranged (its own queries) {a('rearranged')}",
                  f"  rearranged, the issue's checks: {acc['rearranged'].get('changes')}"]  # fmt: skip
    return lines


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
