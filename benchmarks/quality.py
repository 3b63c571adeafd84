"""Quality against wall time: the default build's field beside the voxel map (issue 25).

``python -m benchmarks.quality [--quick] [--layouts 4,5,6,7] [--no-apc] [-o OUT.json]``;
:func:`run` returns the numbers (``python -m benchmarks.runner`` part ``quality``).

Scenes, each in its own child process (so its peak RSS is its own):

- **generated homes**, every layout of :data:`~benchmarks.apartment.TEST_LAYOUTS` (4-7:
  never used to choose a setting; layouts 1-3 calibrate): ``write_apartment(DIR, frames=60,
  width=192, height=144, seed=0, layout=K)``, ground truth on every 3rd frame, then the
  default build, exactly ``clipfields build DIR --labels gt --label-frames 0,3,... --clip none``:
  ``BuildConfig(labels="gt", label_frames=..., clip="none")`` (mpnet text, the query voxel
  chosen from the scene) and ``train()`` with ``TrainConfig()`` and no field config (the field
  sized by :func:`~clipfields.train.auto_field_config`, the stop at a plateau of held-out
  accuracy, 3000 steps at most);
- **the APC shelf** (:func:`clipfields.eval.queries.apc_scene`: its 3 label frames, its held-out
  frames and its *test* queries), the same default build (5 mm voxel from the scene).

**Against wall time.** One :func:`~clipfields.train.fit` with ``TrainConfig(steps=3000)`` (the
plateau rule stops it first, as it stops ``clipfields build``) is looked at on the way, at the
steps of :data:`SCHEDULE` it reaches and where it stops: a memory of the field as it is
(:meth:`clipfields.memory.Memory.from_field`, in RAM) is scored. Scoring is not counted in the
time axis, which is the labelling's wall seconds plus reading the dataset back and the fit's
wall time so far (``train_loop_s``: the fit without scoring, beside). A build also writes
checkpoints, which this leaves out.

Scores at each point:

- **located**: the fraction of the present test queries whose answer (the memory's
  ``best`` point, :func:`clipfields.eval.queries.answer_field`) lies on an expected object:
  homes: within :data:`HIT_RADIUS_M` (5 cm) of a box of an expected class
  (``Apartment.distance_to_class``); APC: the harness's :class:`~clipfields.eval.queries.Judge`
  (the nearest ground-truth-labelled 3D point within 2 cm carries an expected label);
- **found** recall (present queries found) and false-positive rate (absent queries found);
- **mIoU**: held-out segmentation (:func:`clipfields.eval.apc.heldout_scores`) on frames that
  were never label frames (homes: :data:`HOME_HELDOUT`; APC: frames 2, 7, 12).

**The voxel map** (:class:`clipfields.eval.queries.Baselines`: the label frames' ground truth in
1 cm voxels, a query answered by the scene label closest in text, at the centre of that label's
largest part; ``found`` by the same rule) answers the same queries, judged the same way; its
held-out mIoU segments the same frames by nearest labelled voxel
(:meth:`~clipfields.eval.baselines.VoxelMap.predict_points`; farther than its 5 cm: the
background class, the baseline's closed-set rule, or no label where the run has no background
class, as in a generated home). It needs no training: one level per scene.

**Targets** (issue 25): each test layout's default build (labels + training) takes <= 300 s and
its field locates at least as many queries as the voxel map.

``--quick``: layout 4 only, 12 frames at 96x72, training capped at 20 steps (scored at 10 and 20),
every 4th query, and no APC: it checks the plumbing, its numbers mean nothing. With an output
folder (``run``'s ``out_dir``), the curves are drawn to ``quality.png`` there; ``main``'s
``-o OUT.json`` draws them to ``OUT.png`` beside the JSON.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import sys
import tempfile
import time
from pathlib import Path
from types import SimpleNamespace

import numpy as np
from scipy.spatial import cKDTree

from benchmarks import save_figure
from benchmarks.apartment import TEST_LAYOUTS, write_apartment, write_home_queries
from benchmarks.room import run_child
from benchmarks.runner import machine_description
from clipfields import cpu
from clipfields.dataset import BuildConfig, build_dataset, load_dataset
from clipfields.encoders import TextEncoder
from clipfields.eval.apc import heldout_scores
from clipfields.eval.queries import (
    Baselines,
    Judge,
    QueryScene,
    apc_scene,
    evaluate,
    load_queries,
)
from clipfields.geometry import unproject
from clipfields.io import open_capture
from clipfields.memory import Memory
from clipfields.text import TEMPLATES, normalize_text
from clipfields.train import TrainConfig, describe_field, fit

#: The steps a fit is scored at (total steps); the last is ``TrainConfig().steps``, the default cap.
SCHEDULE = (50, 100, 200, 400, 800, 1600, 3000)
QUICK_SCHEDULE = (10, 20)
#: The generated homes' captures (full, quick): frames, image size, walk seed; labels on every
#: ``label_every``-th frame.
HOME = {"frames": 60, "width": 192, "height": 144, "seed": 0, "label_every": 3}
QUICK_HOME = {"frames": 12, "width": 96, "height": 72, "seed": 0, "label_every": 3}
#: Held-out frames of a home (none a label frame), as the query harness's home scenes.
HOME_HELDOUT = (1, 13, 25, 37, 49, 58)
QUICK_HOME_HELDOUT = (1, 5, 10)
#: ``--quick`` asks every this-many-th query only.
QUICK_QUERY_EVERY = 4
#: A home answer is located within this distance of a box of an expected class, metres.
HIT_RADIUS_M = 0.05
#: Issue 25: a 60-frame room's default build (labels + training) in at most this many seconds.
TARGET_BUILD_S = 300.0


def _hwm_mb() -> float:
    """Peak resident set size of this process (``VmHWM``), MB."""
    try:
        for line in Path("/proc/self/status").read_text().splitlines():
            if line.startswith("VmHWM:"):
                return round(int(line.split()[1]) / 1024, 1)
    except OSError:
        pass
    return round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024, 1)


class HomeJudge:
    """The generated home's judge for :func:`clipfields.eval.queries.evaluate`: a present
    query's answer is a hit when it lies within ``radius`` of a box of an expected class."""

    def __init__(self, apt, radius: float = HIT_RADIUS_M):
        self.apt, self.radius = apt, float(radius)

    def hit(self, point, expect) -> tuple[bool, str, float]:
        """``(hit, object there, distance to the nearest expected box)``."""
        if point is None:
            return False, "none", float("inf")
        p = np.asarray(point, np.float64).reshape(1, 3)
        d = min(float(self.apt.distance_to_class(p, c)[0]) for c in expect)
        j = int(self.apt.class_at(p, tol=self.radius)[0])
        return d <= self.radius, self.apt.classes[j] if j >= 0 else "nothing", d


class _VoxelSegmenter:
    """The voxel map as ``heldout_scores`` wants a memory: ``segment(depth, pose, K).labels``
    (vocabulary indices; a pixel farther than the map's ``max_distance`` from every labelled
    voxel gets the background class, or no label where the run has none)."""

    def __init__(self, vm, vocabulary, background: str | None):
        self.vm, self.vocabulary = vm, list(vocabulary)
        self.bg = self.vocabulary.index(background) if background is not None else -1
        self.tree = cKDTree(vm.centres)

    def segment(self, depth, pose, K):
        h, w = depth.shape
        labels = np.full(h * w, -1, np.int64)
        xyz, idx = unproject(depth, K, pose)
        if len(idx):
            lab, _ = self.vm.predict_points(xyz)
            d, _ = self.tree.query(np.asarray(xyz, np.float64), k=1)
            labels[idx] = np.where(d <= self.vm.max_distance, lab, self.bg)
        return SimpleNamespace(labels=labels.reshape(h, w))


#: The class ground-truth id 0 is scored as where the run has no background class (every pixel
#: of a generated home is a wall, floor, ceiling or object): no method predicts it, so it only
#: counts where id 0 occurs, and then as wrong.
_NO_BACKGROUND = "<unannotated>"


def _heldout(mem, capture, frames, background: str | None) -> dict:
    """:func:`~clipfields.eval.apc.heldout_scores` of ``mem`` (anything with ``segment``) over
    the run's vocabulary, with :data:`_NO_BACKGROUND` where the run has no background class."""
    vocab = list(mem.vocabulary)
    if background is None:
        vocab, background = [*vocab, _NO_BACKGROUND], _NO_BACKGROUND
    hs = heldout_scores(mem, capture, frames, vocab, background)
    hs.pop("_segs", None)
    hs["per_class_iou"].pop(_NO_BACKGROUND, None)
    return hs


class _CachedText:
    """The text encoder, memoising every text it encodes, so the memory made at each look
    does not encode the same queries again (the memory's own cache is per memory)."""

    def __init__(self, enc):
        self.enc, self.cache = enc, {}

    def encode(self, texts):
        missing = list(dict.fromkeys(t for t in texts if t not in self.cache))
        if missing:
            self.cache.update(zip(missing, np.asarray(self.enc.encode(missing)), strict=True))
        return np.stack([self.cache[t] for t in texts])

    def __getattr__(self, name):
        return getattr(self.enc, name)


def _prompts(mem, texts: list[str]) -> list[list[str]]:
    """The prompts ``mem`` encodes for each of ``texts`` (its template; normalised)."""
    template = TEMPLATES[mem.prompt_template]
    return [[normalize_text(t.replace("{}", normalize_text(x))) for t in template] for x in texts]


def _rates(rows: list[dict], method: str) -> dict:
    """Located (present queries hit), found recall and false-positive rate of ``method``."""
    pres = [r[method] for r in rows if r["kind"] != "absent"]
    absn = [r[method] for r in rows if r["kind"] == "absent"]
    return {
        "located": sum(bool(a["hit"]) for a in pres),
        "present": len(pres),
        "located_rate": round(float(np.mean([a["hit"] for a in pres])), 4) if pres else None,
        "recall": round(float(np.mean([a["found"] for a in pres])), 4) if pres else None,
        "absent": len(absn),
        "fpr": round(float(np.mean([a["found"] for a in absn])), 4) if absn else None,
    }


def _score_fit(scene, cap, judge, queries, heldout, ds_dir: Path, label_s: float,
              schedule, train: dict | None = None) -> dict:  # fmt: skip
    """One :func:`~clipfields.train.fit` of the default build on ``ds_dir``, scored at each
    step of ``schedule`` it reaches and where it stops; the voxel map once. Returns the curve,
    the training's result and the voxel map's numbers."""
    t0 = time.perf_counter()
    ds = load_dataset(ds_dir)
    read_s = time.perf_counter() - t0  # what `clipfields build` spends reading it back
    enc = _CachedText(TextEncoder("mpnet"))
    curve, out = [], {"voxel": None, "rows": None, "eval_s": 0.0}
    t_fit = time.perf_counter()

    def score(p) -> None:  # a memory of the field as it is now, scored (not timed)
        t0 = time.perf_counter()
        train_s = read_s + (t0 - t_fit) - out["eval_s"]
        with p.field_as_fitted() as field:
            mem = Memory.from_field(field, ds, text_encoder=enc)
            if not curve:  # every query's prompts in one batch, once
                enc.encode([p for e in _prompts(mem, [q.text for q in queries]) for p in e])
            rows = evaluate(scene, mem, queries, capture=cap, judge=judge, methods=("field",))
            bg = mem.background[0] if mem.background else None
            hs = _heldout(mem, cap, heldout, bg)
        held = p.trainer.accuracy(p.trainer.heldout_idx)
        f = _rates(rows, "field")
        curve.append({"seconds": round(label_s + train_s, 2), "steps": p.trainer.step,
                      "located": f["located_rate"], "miou": round(hs["miou"], 4),
                      "recall": f["recall"], "fpr": f["fpr"],
                      "heldout_accuracy": None if held is None else round(held, 4)})  # fmt: skip
        out["rows"], out["train_s"] = rows, train_s
        if out["voxel"] is None:  # needs no training: one level (the memory gives the embeddings)
            bl = Baselines(scene, cap, mem)
            vrows = evaluate(scene, mem, queries, capture=cap, judge=judge, baselines=bl,
                             methods=("voxelmap",))  # fmt: skip
            vseg = _VoxelSegmenter(bl.vm, mem.vocabulary, bg)
            vhs = _heldout(vseg, cap, heldout, bg)
            voxel = _rates(vrows, "voxelmap") | {"miou": round(vhs["miou"], 4),
                                                 "voxel_m": bl.vm.voxel_size}  # fmt: skip
            voxel["rows"] = [{"text": r["text"], "kind": r["kind"], "hit": r["voxelmap"]["hit"],
                              "found": r["voxelmap"]["found"], "label": r["voxelmap"]["label"]}
                             for r in vrows]  # fmt: skip
            out["voxel"] = voxel
        out["eval_s"] += time.perf_counter() - t0

    def on_step(p) -> None:
        if p.trainer.step in schedule[:-1]:
            score(p)

    def on_end(p) -> None:  # the stop (plateau or the cap): scored unless it just was
        if not curve or curve[-1]["steps"] != p.trainer.step:
            score(p)
        out["result"], out["field"] = p.result(), p.trainer.field_config

    tc = TrainConfig(**{**(train or {}), "steps": schedule[-1]})
    fit(ds, tc, None, on_step=on_step, on_end=on_end)
    tr, rows = out["result"], out["rows"]
    field_rows = [{"text": r["text"], "kind": r["kind"], "hit": r["field"]["hit"],
                   "found": r["field"]["found"], "object": r["field"].get("object")}
                  for r in rows]  # fmt: skip
    return {
        "curve": curve,
        "final": _rates(rows, "field") | {"miou": curve[-1]["miou"]},
        "field_rows": field_rows,
        "voxelmap": out["voxel"],
        "steps": tr.step,
        "stopped_by": tr.stopped_by,
        "stop_reason": tr.stop_reason,
        "plateau_curve": tr.curve,
        "train_s": round(out["train_s"], 2),
        "train_loop_s": round(tr.seconds - out["eval_s"], 2),
        "eval_s": round(out["eval_s"], 2),
        "points_per_s": round(tr.points_per_s),
        "precision": tr.precision,
        "field": describe_field(out["field"]),
        "dataset_points": len(ds),
        "voxel_m": (ds.meta.get("build") or {}).get("voxel_size"),
        "vocabulary": len(ds.vocabulary),
    }


def child_home(layout: int, quick: bool, work: str, train: dict | None = None) -> dict:
    """One generated home, start to end (see the module docstring)."""
    g = QUICK_HOME if quick else HOME
    work = Path(work)
    cap_dir = work / f"home-{layout}"
    t0 = time.perf_counter()
    apt = write_apartment(cap_dir, frames=g["frames"], width=g["width"], height=g["height"],
                          seed=g["seed"], layout=layout)  # fmt: skip
    generate_s = time.perf_counter() - t0
    queries = load_queries(write_home_queries(cap_dir / "queries.json", apt))
    if quick:  # every 4th query (present and absent both): encoding them is the slow part
        queries = queries[::QUICK_QUERY_EVERY]
    label_frames = list(range(0, g["frames"], g["label_every"]))
    heldout = [i for i in (QUICK_HOME_HELDOUT if quick else HOME_HELDOUT)
               if i < g["frames"] and i not in label_frames]  # fmt: skip
    scene = QueryScene(name=f"home{layout}", capture=cap_dir, label_frames=label_frames,
                       test_frames=heldout, queries=cap_dir / "queries.json")  # fmt: skip
    bc = BuildConfig(labels="gt", label_frames=label_frames, clip="none")
    t0 = time.perf_counter()
    res = build_dataset(cap_dir, work / f"home-{layout}-dataset", bc, progress=False)
    label_s = time.perf_counter() - t0
    rss_label = _hwm_mb()
    cap = open_capture(cap_dir, load_labels=True)
    out = {"scene": f"home layout {layout}", "layout": layout, "capture": g,
           "label_frames": label_frames, "heldout_frames": heldout,
           "generate_s": round(generate_s, 2), "label_s": round(label_s, 2),
           "scene_points": res.summary["scene_points"],
           "label_breakdown_s": res.summary.get("seconds")}  # fmt: skip
    out |= _score_fit(scene, cap, HomeJudge(apt), queries, heldout, res.path, label_s,
                      QUICK_SCHEDULE if quick else SCHEDULE, train)  # fmt: skip
    out["judge"] = f"best point within {HIT_RADIUS_M * 100:g} cm of a box of an expected class"
    out["peak_rss_mb"] = {"label": rss_label, "all": _hwm_mb()}
    return out


def child_apc(quick: bool, work: str, train: dict | None = None) -> dict:
    """The APC shelf scene (see the module docstring)."""
    scene = apc_scene()
    bc = BuildConfig(labels="gt", label_frames=list(scene.label_frames), clip="none")
    t0 = time.perf_counter()
    res = build_dataset(scene.capture, Path(work) / "apc-dataset", bc, progress=False)
    label_s = time.perf_counter() - t0
    rss_label = _hwm_mb()
    cap = open_capture(scene.capture, scene.format, load_labels=True)
    judge = Judge(cap, scene.background, scene.hit_radius, scene.gt_stride)
    queries = load_queries(scene.queries, split="test")
    if quick:
        queries = queries[::QUICK_QUERY_EVERY]
    out = {"scene": "APC shelf", "label_frames": list(scene.label_frames),
           "heldout_frames": list(scene.test_frames), "label_s": round(label_s, 2),
           "scene_points": res.summary["scene_points"],
           "label_breakdown_s": res.summary.get("seconds")}  # fmt: skip
    out |= _score_fit(scene, cap, judge, queries, list(scene.test_frames), res.path, label_s,
                      QUICK_SCHEDULE if quick else SCHEDULE, train)  # fmt: skip
    out["judge"] = (f"the harness's Judge: nearest ground-truth-labelled point within "
                    f"{scene.hit_radius * 100:g} cm carries an expected label")  # fmt: skip
    out["peak_rss_mb"] = {"label": rss_label, "all": _hwm_mb()}
    return out


def _child(call: str) -> dict:
    """Run ``quality.<call>`` in a fresh interpreter (its own peak RSS); returns its value."""
    return run_child("quality", call)


def _build_s(s: dict) -> float:
    return round(s["label_s"] + s["train_s"], 2)


def summarise(scenes: dict) -> dict:
    """Means over the layouts run, and the verdicts of the issue's targets per layout."""
    homes = [s for s in scenes.values() if "layout" in s]
    out: dict = {"layouts": [s["layout"] for s in homes]}
    if not homes:
        return out

    def mean(xs):
        xs = [x for x in xs if x is not None]
        return round(float(np.mean(xs)), 4) if xs else None

    for who in ("field", "voxelmap"):
        got = [s["final"] if who == "field" else s["voxelmap"] for s in homes]
        out[who] = {"located_rate": mean([g["located_rate"] for g in got]),
                    "located": sum(g["located"] for g in got),
                    "present": sum(g["present"] for g in got),
                    "recall": mean([g["recall"] for g in got]),
                    "fpr": mean([g["fpr"] for g in got]),
                    "miou": mean([g["miou"] for g in got])}  # fmt: skip
    out["build_s"] = {"mean": mean([_build_s(s) for s in homes]),
                      "max": max(_build_s(s) for s in homes)}  # fmt: skip
    out["targets_met"] = sum(
        _build_s(s) <= TARGET_BUILD_S and s["final"]["located"] >= s["voxelmap"]["located"]
        for s in homes
    )
    return out


def target_rows(res: dict) -> list[list[str]]:
    """``[target, measured, met]`` rows for the runner's Targets table."""
    rows = []
    for s in res.get("scenes", {}).values():
        f, v = s["final"], s["voxelmap"]
        b = _build_s(s)
        measured = (f"build {b:.0f} s (labels {s['label_s']:.0f} + training {s['train_s']:.0f}, "
                    f"{s['steps']} steps, {s['stopped_by']}); located {f['located']}/"
                    f"{f['present']} vs voxel map {v['located']}/{v['present']}; mIoU "
                    f"{f['miou']:.3f} vs {v['miou']:.3f}")  # fmt: skip
        if "layout" in s:
            met = ("yes" if b <= TARGET_BUILD_S else "no") + "; " + (
                "yes" if f["located"] >= v["located"] else "no")  # fmt: skip
            quick = " (QUICK: a plumbing check, not the target)" if res.get("quick") else ""
            split = "held out" if s["layout"] in TEST_LAYOUTS else "a calibration layout"
            rows.append([f"default build of a {s['capture']['frames']}-frame home (layout "
                         f"{s['layout']}, {split}) <= {TARGET_BUILD_S:g} s; field locates >= "
                         f"the voxel map{quick}", measured, met])  # fmt: skip
        else:
            rows.append([f"default build, {s['scene']}: located, field vs voxel map", measured,
                         "-"])  # fmt: skip
    return rows


def plot(res: dict, path: Path) -> Path:
    """Located rate and mIoU against wall time, one panel a scene; the voxel map dashed."""
    import matplotlib  # lazy: matplotlib only where a picture is drawn

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    scenes = list(res["scenes"].values())
    cols = min(3, len(scenes))
    rows = -(-len(scenes) // cols)
    fig, axes = plt.subplots(rows, cols, figsize=(4.2 * cols, 3.4 * rows), dpi=100,
                             squeeze=False)  # fmt: skip
    for ax, s in zip(axes.ravel(), scenes, strict=False):
        c = s["curve"]
        xs = [p["seconds"] for p in c]
        ax.plot(xs, [p["located"] for p in c], "o-", color="C0", label="field located")
        ax.plot(xs, [p["miou"] for p in c], "s-", color="C1", label="field mIoU")
        ax.axhline(s["voxelmap"]["located_rate"], color="C0", ls="--", lw=1,
                   label="voxel map located")  # fmt: skip
        ax.axhline(s["voxelmap"]["miou"], color="C1", ls="--", lw=1, label="voxel map mIoU")
        for p in c:
            ax.annotate(str(p["steps"]), (p["seconds"], p["located"]), fontsize=7,
                        textcoords="offset points", xytext=(2, 4))  # fmt: skip
        ax.set_ylim(0, 1.02)
        ax.set_title(f"{s['scene']} ({s['stopped_by']} at {s['steps']})", fontsize=9)
        ax.set_xlabel("wall time: labels + training (s)")
        ax.grid(alpha=0.3)
    for ax in axes.ravel()[len(scenes) :]:
        ax.axis("off")
    axes[0, 0].set_ylabel("rate")
    axes[0, 0].legend(loc="lower right", fontsize=7)
    fig.suptitle(("QUICK (plumbing only): " if res.get("quick") else "") + "default build:\n"
                 "located rate and held-out mIoU against wall time (voxel map dashed)",
                 fontsize=9)  # fmt: skip
    return save_figure(fig, path)


def run(quick: bool = False, limits: dict | None = None, out_dir: str | Path | None = None,
        layouts=None, apc: bool | None = None, train: dict | None = None) -> dict:  # fmt: skip
    """Every scene (see the module docstring); returns a JSON-able dict. ``layouts``: the
    homes (default :data:`TEST_LAYOUTS`, quick: 4); ``apc``: the APC shelf too (default: not
    in quick mode); ``train``: :class:`~clipfields.train.TrainConfig` fields to change from
    the defaults (to compare a setting on the calibration layouts, 1-3)."""
    layouts = list(layouts or ((4,) if quick else TEST_LAYOUTS))
    apc = (not quick) if apc is None else apc
    out: dict = {
        "quick": quick,
        "note": "QUICK MODE: a plumbing check; the numbers mean nothing"
        if quick
        else "layouts 4-7 were never used to choose a setting",
        "cpu": cpu.cpu_info().model,
        "load_avg_1min_at_start": round(os.getloadavg()[0], 2),
        "schedule": list(QUICK_SCHEDULE if quick else SCHEDULE),
        "train": dict(train or {}),
        "targets": {
            "build_s": TARGET_BUILD_S,
            "located": "field >= voxel map",
            "hit_radius_m": HIT_RADIUS_M,
        },  # fmt: skip
        "scenes": {},
    }
    t0 = time.perf_counter()
    with tempfile.TemporaryDirectory(prefix="cf-bench-quality-") as tmp:
        for k in layouts:
            out["scenes"][f"home{k}"] = _child(
                f"child_home({int(k)}, {bool(quick)}, {tmp!r}, {dict(train or {})!r})"
            )
        if apc:
            out["scenes"]["apc"] = _child(
                f"child_apc({bool(quick)}, {tmp!r}, {dict(train or {})!r})"
            )
    out["summary"] = summarise(out["scenes"])
    out["target_rows"] = target_rows(out)
    out["seconds"] = round(time.perf_counter() - t0, 1)
    out["load_avg_1min_at_end"] = round(os.getloadavg()[0], 2)
    if out_dir is not None and out["scenes"]:
        out["plot"] = str(plot(out, Path(out_dir) / "quality.png"))
    return out


def _pct(x) -> str:
    return "n/a" if x is None else f"{x:.2f}"


def report(res: dict, machine: dict | None = None) -> str:
    """The printed report: per scene, the summary, the CPU and the machine."""
    lines = []
    if res.get("quick"):
        lines.append("QUICK MODE: small images, few frames, a step cap: a plumbing check only; "
                     "these numbers mean nothing.")  # fmt: skip
    lines.append(f"CPU: {res['cpu']}; 1-min load average {res['load_avg_1min_at_start']} at the "
                 f"start, {res['load_avg_1min_at_end']} at the end; {res['seconds']:.0f} s in all")  # fmt: skip
    if machine:
        lines.append("machine: " + json.dumps(machine))
    for s in res["scenes"].values():
        f, v = s["final"], s["voxelmap"]
        lines += [
            "",
            f"== {s['scene']}: {s['scene_points']:,} scene points at {s.get('voxel_m')} m, "
            f"{s['dataset_points']:,} labelled points, {s['vocabulary']} labels; {s['field']}",
            f"build: labels {s['label_s']:.1f} s + training {s['train_s']:.1f} s (loops "
            f"{s['train_loop_s']:.1f} s) = {_build_s(s):.1f} s; {s['steps']} steps "
            f"({s['points_per_s']:,} points/s, heads {s['precision']}); peak RSS "
            f"{s['peak_rss_mb']['label']:.0f} MB labelling, {s['peak_rss_mb']['all']:.0f} MB all",
            f"stop: {s['stop_reason']}",
            "curve: wall s | steps | located | mIoU | recall | FPR",
        ]
        for p in s["curve"]:
            lines.append(f"  {p['seconds']:8.1f} | {p['steps']:5d} | {_pct(p['located'])} | "
                         f"{p['miou']:.3f} | {_pct(p['recall'])} | {_pct(p['fpr'])}")  # fmt: skip
        lines += [
            f"field:     located {f['located']}/{f['present']} ({_pct(f['located_rate'])}), "
            f"found recall {_pct(f['recall'])}, FPR {_pct(f['fpr'])} ({f['absent']} absent), "
            f"mIoU {f['miou']:.3f}",
            f"voxel map: located {v['located']}/{v['present']} ({_pct(v['located_rate'])}), "
            f"found recall {_pct(v['recall'])}, FPR {_pct(v['fpr'])} ({v['absent']} absent), "
            f"mIoU {v['miou']:.3f}",
        ]
    sm = res.get("summary", {})
    if sm.get("layouts"):
        f, v = sm["field"], sm["voxelmap"]
        lines += [
            "",
            f"== summary over the layouts {sm['layouts']} (mean per layout):",
            f"field:     located {f['located']}/{f['present']} (mean rate "
            f"{_pct(f['located_rate'])}), recall {_pct(f['recall'])}, FPR {_pct(f['fpr'])}, "
            f"mIoU {_pct(f['miou'])}",
            f"voxel map: located {v['located']}/{v['present']} (mean rate "
            f"{_pct(v['located_rate'])}), recall {_pct(v['recall'])}, FPR {_pct(v['fpr'])}, "
            f"mIoU {_pct(v['miou'])}",
            f"build: mean {sm['build_s']['mean']:.1f} s, max {sm['build_s']['max']:.1f} s",
            f"targets met (build <= {TARGET_BUILD_S:g} s and field located >= voxel map): "
            f"{sm['targets_met']} of {len(sm['layouts'])} layouts",
        ]
    lines += ["", "| target | measured | met |", "| --- | --- | --- |"]
    lines += [f"| {a} | {b} | {c} |" for a, b, c in res.get("target_rows", [])]
    return "\n".join(lines)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m benchmarks.quality", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)  # fmt: skip
    ap.add_argument("--quick", action="store_true", help="layout 4, tiny capture, 20 steps")
    ap.add_argument(
        "--layouts", default=None, help="comma-separated home layouts (default 4,5,6,7)"
    )
    ap.add_argument("--no-apc", action="store_true", help="leave the APC shelf out")
    ap.add_argument("--apc", action="store_true", help="the APC shelf even with --quick")
    ap.add_argument("--train", action="append", default=[], metavar="FIELD=VALUE",
                    help="a TrainConfig field to change (JSON value; repeatable), e.g. "
                    "label_balance=0.5")  # fmt: skip
    ap.add_argument("-o", "--out", default=None, metavar="OUT.json",
                    help="write the numbers there and the curves to OUT.png beside")  # fmt: skip
    a = ap.parse_args(argv)
    train = {}
    for kv in a.train:
        k, sep, v = kv.partition("=")
        if not sep or k not in TrainConfig.__dataclass_fields__:
            ap.error(f"--train takes FIELD=VALUE with a TrainConfig field, got {kv!r}")
        try:
            train[k] = json.loads(v)
        except ValueError:
            ap.error(f"--train {k}: {v!r} is not a JSON value")

    layouts = [int(x) for x in a.layouts.split(",")] if a.layouts else None
    apc = False if a.no_apc else (True if a.apc else None)
    res = run(quick=a.quick, layouts=layouts, apc=apc, train=train)
    res["machine"] = machine_description()
    if a.out:
        out = Path(a.out)
        out.parent.mkdir(parents=True, exist_ok=True)
        if res["scenes"]:
            res["plot"] = str(plot(res, out.with_suffix(".png")))
        out.write_text(json.dumps(res, indent=2))
    print(report(res, res["machine"]))
    return 0


if __name__ == "__main__":
    sys.exit(main())
