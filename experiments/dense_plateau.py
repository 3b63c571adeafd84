"""``python -m experiments.dense_plateau``: does the default build's early stop follow the
answers on a dense capture (issue 25: from 1,000 frames the default build located 11 of 89
present queries, from 60 frames 55)?

On a generated home (:mod:`benchmarks.apartment`, *calibration* layouts only: 1-3, never a test
layout) captured as ``--frames`` views at 160x120 pixels (as ``benchmarks.update``), the
dataset is built as ``clipfields build --labels gt`` builds it, then fitted once
(:func:`clipfields.train.fit`, what ``clipfields build`` trains with) with ``TrainConfig()``'s
settings except that the plateau rule never stops (``patience`` huge), so its trajectory is the
default build's, up to the last of ``--steps``. At each of them a memory of the field as it is
(:meth:`clipfields.memory.Memory.from_field`, in RAM) is asked the home's query bank (:class:`benchmarks.quality.HomeJudge`: located = within 5 cm of a box of an
expected class), beside the plateau rule's own held-out score at that step and the mean
per-label accuracy on a stratified sample (256 labelled points of each label); then the step at
which the shipped rule (``TrainConfig().patience``, ``min_delta``, ``min_steps``) stops on that
same curve. Prints one table per layout; ``--json PATH`` writes the numbers.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

from benchmarks.apartment import (
    build_apartment,
    calibration_only,
    trajectory,
    write_apartment,
    write_home_queries,
)

STEPS = (100, 250, 500, 1000, 1500)


def _score(mem, queries: Path, capture: Path, apt, layout: int) -> dict:
    from benchmarks.quality import HomeJudge, _rates
    from benchmarks.update import memory_shape
    from clipfields.eval.queries import QueryScene, evaluate, load_queries
    from clipfields.io import open_capture

    scene = QueryScene(name=f"home{layout}", capture=capture, label_frames=[], test_frames=[],
                       queries=queries)  # fmt: skip
    rows = evaluate(scene, mem, load_queries(queries), capture=open_capture(capture),
                    judge=HomeJudge(apt), methods=("field",))  # fmt: skip
    missed = [r["text"] for r in rows if r["kind"] != "absent" and not r["field"]["hit"]]
    return _rates(rows, "field") | {"missed": missed} | memory_shape(mem)


def stratified_sample(labels, per_label: int, seed: int = 0):
    """Row indices: up to ``per_label`` labelled points of each label (a seeded draw)."""
    import numpy as np

    rng = np.random.default_rng(seed)
    rows = []
    for k in np.unique(labels):
        idx = np.nonzero(labels == k)[0]
        rows.append(rng.choice(idx, min(per_label, len(idx)), replace=False))
    return np.sort(np.concatenate(rows))


def per_label_accuracy(field, label_embeddings, xyz, labels) -> float:
    """Mean per-label accuracy of ``field``'s semantic head on the points ``xyz [N,3]``
    (metres) with labels ``labels [N]``: argmax of the cosine to ``label_embeddings [L,D]``."""
    import numpy as np
    import torch

    bank = torch.nn.functional.normalize(torch.as_tensor(label_embeddings), dim=-1)
    with torch.no_grad():
        sem = field(torch.from_numpy(np.ascontiguousarray(xyz, np.float32)),
                    heads=["semantic"])["semantic"]  # fmt: skip
        pred = (torch.nn.functional.normalize(sem, dim=-1) @ bank.T).argmax(1).numpy()
    return float(np.mean([np.mean(pred[labels == k] == k) for k in np.unique(labels)]))


def shipped_stop(curve: list, cfg) -> int | None:
    """The step at which :class:`clipfields.train._fit.Plateau` with ``cfg``'s constants stops
    on ``curve`` (``[[step, score], ...]``), or None when it does not within it."""
    from clipfields.train._fit import Plateau

    p = Plateau(cfg.eval_every, cfg.patience, cfg.min_delta, cfg.min_steps)
    for step, score in curve:
        if p.update(int(step), float(score)):
            return int(step)
    return None


def run_layout(
    layout: int, frames: int, steps: tuple[int, ...], work: Path, size: tuple[int, int] = (160, 120)
) -> dict:
    from clipfields.dataset import BuildConfig, build_dataset
    from clipfields.train import TrainConfig

    apt = build_apartment(layout)
    cap, queries = work / "capture", work / "queries.json"
    write_apartment(cap, width=size[0], height=size[1], apt=apt,
                    poses=trajectory(frames, 0, apt), color_format="png")  # fmt: skip
    write_home_queries(queries, apt)
    t0 = time.perf_counter()
    ds = build_dataset(cap, work / "dataset", BuildConfig(labels="gt", clip="none"),
                       progress=False)  # fmt: skip
    out = {"layout": layout, "frames": frames, "image": f"{size[0]}x{size[1]}",
           "label_s": round(time.perf_counter() - t0, 1),
           "points": int(ds.summary.get("points", 0)),
           "scene_points": int(ds.summary.get("scene_points", 0)),
           "voxel": None, "rows": []}  # fmt: skip
    from benchmarks.quality import _CachedText
    from clipfields.dataset import load_dataset
    from clipfields.encoders import TextEncoder
    from clipfields.memory import Memory
    from clipfields.train import fit

    d = load_dataset(ds.path)
    out["voxel"] = (d.meta.get("build") or {}).get("voxel_size")
    strat = stratified_sample(d.points["label"], 256)
    sx, sl = d.points["xyz"][strat], d.points["label"][strat]
    enc = _CachedText(TextEncoder("mpnet"))
    default = TrainConfig()
    clock = {"start": time.perf_counter(), "eval": 0.0}
    curve: list = []

    def on_step(p) -> None:
        if p.trainer.step not in steps:
            return
        t0 = time.perf_counter()
        train_s = t0 - clock["start"] - clock["eval"]
        curve[:] = [list(c) for c in p.plateau.curve] if p.plateau is not None else []
        with p.field_as_fitted() as field:
            strat_acc = per_label_accuracy(field, p.trainer.label_embeddings, sx, sl)
            mem = Memory.from_field(field, d, text_encoder=enc)
            rates = _score(mem, queries, cap, apt, layout)
        n = p.trainer.step
        out["rows"].append({"steps": n, "train_s": round(train_s, 1),
                            "heldout": curve[-1][1] if curve else None,
                            "stratified": round(strat_acc, 4), **rates})  # fmt: skip
        print(f"home {layout}: {n} steps ({train_s:.0f} s): held-out {out['rows'][-1]['heldout']}"
              f", stratified {strat_acc:.3f}, located {rates['located']}/{rates['present']}, "
              f"FPR {rates['fpr']:.2f}; {rates['objects']} objects of {rates['object_labels']} "
              f"labels, point spacing {rates['point_spacing_mm']} mm (nearest neighbour "
              f"{rates['nn_quantiles_mm']} mm)", flush=True)  # fmt: skip
        clock["eval"] += time.perf_counter() - t0

    fit(d, TrainConfig(steps=max(steps), patience=10**9), None, on_step=on_step)
    out["curve"] = curve
    out["shipped_stop"] = shipped_stop(curve, default)
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m experiments.dense_plateau", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)  # fmt: skip
    ap.add_argument("--layouts", type=int, nargs="+", default=[1], help="calibration layouts")
    ap.add_argument("--frames", type=int, default=1000, help="views of the capture")
    ap.add_argument("--size", type=int, nargs=2, default=[160, 120], metavar=("W", "H"),
                    help="image size in pixels")  # fmt: skip
    ap.add_argument("--steps", default=",".join(map(str, STEPS)),
                    help="comma-separated step counts to score at")  # fmt: skip
    ap.add_argument("--json", metavar="PATH", default=None, help="also write the numbers")
    a = ap.parse_args(argv)
    calibration_only(a.layouts)
    steps = tuple(sorted(int(s) for s in a.steps.split(",")))
    results = []
    for layout in a.layouts:
        with tempfile.TemporaryDirectory(prefix=f"cf-dense-{layout}-") as tmp:
            r = run_layout(layout, a.frames, steps, Path(tmp), tuple(a.size))
        results.append(r)
        print(f"home {layout}, {a.frames} frames at {r['image']}, {r['points']:,} labelled points, "
              f"{r['scene_points']:,} scene points at {r['voxel']} m: the shipped plateau rule "
              f"stops at step {r['shipped_stop']}")  # fmt: skip
        print("| steps | train s | held-out (plateau score) | stratified (256 a label) | located"
              " | FPR |")  # fmt: skip
        print("| --- | --- | --- | --- | --- | --- |")
        for row in r["rows"]:
            h = "-" if row["heldout"] is None else f"{row['heldout']:.3f}"
            print(f"| {row['steps']} | {row['train_s']} | {h} | {row['stratified']:.3f} | "
                  f"{row['located']}/{row['present']} | {row['fpr']:.2f} |")  # fmt: skip
    if a.json:
        Path(a.json).write_text(json.dumps(results, indent=2))
    return 0


if __name__ == "__main__":
    from clipfields.cli import run_script

    sys.exit(run_script(main))
