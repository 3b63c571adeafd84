"""Time-to-accuracy benchmark: held-out mIoU against wall-clock training time (APC shelf).

``python -m benchmarks.accuracy [--quick] [-o DIR]``; :func:`run` returns the numbers
(used by ``python -m benchmarks.runner``).

The demo's setting (:mod:`clipfields.demo`): a dataset from the 3 ground-truth-labelled views
(frames 0, 5, 10; mpnet text, CLIP off), the demo's compact field
(:func:`~clipfields.eval.apc.demo_field_config`) and its training settings (batch 2048, lr 1e-3).
One :func:`clipfields.train.fit` is looked at on a step schedule that doubles: 10, 20, 40,
80, ... steps in total. At each point a memory of the field as it is
(:meth:`clipfields.memory.Memory.from_field`, in RAM) segments frames 2, 7, 12, scored
against their ground truth (:func:`~clipfields.eval.apc.heldout_scores`). The time axis is the
training steps' own cumulative wall time (``FitProgress.step_seconds``; evaluation excluded).

- **converged**: the first chunk whose mIoU moved by less than 0.01 from the previous one
  (or the last doubling chunk, 320 steps, if none did);
- **final**: training then continues to 10x the converged point's steps (evaluated on the
  way at 2x and 5x); the mIoU there is the final value;
- **time to 95%**: the cumulative training seconds (and steps) of the first point of the
  curve whose mIoU is >= 0.95 x final.

``--quick``: 10, 40, 160 steps only (no 10x run; final = the last chunk). With an output
folder, the curve is written there as ``accuracy-curve.png`` (and ``accuracy.json``).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time
from pathlib import Path

from benchmarks import save_figure
from clipfields.dataset import BuildConfig, build_dataset, load_dataset
from clipfields.encoders import TextEncoder
from clipfields.eval.apc import (
    HELDOUT_FRAMES,
    LABEL_FRAMES,
    SCENE,
    demo_field_config,
    heldout_scores,
)
from clipfields.io import open_capture
from clipfields.memory import Memory
from clipfields.paths import sample_scene
from clipfields.train import TrainConfig, fit

CONVERGED_DELTA = 0.01
DOUBLING = [10, 20, 40, 80, 160, 320]
QUICK = [10, 40, 160]


def plot_curve(curve: list[dict], path: Path, final: float | None = None) -> Path:
    """Write mIoU against cumulative training seconds as a PNG."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 4), dpi=100)
    xs = [c["seconds"] for c in curve]
    ax.plot(xs, [c["miou"] for c in curve], "o-", label="held-out mIoU")
    for c in curve:
        ax.annotate(str(c["steps"]), (c["seconds"], c["miou"]), fontsize=7,
                    textcoords="offset points", xytext=(3, -10))  # fmt: skip
    if final is not None:
        ax.axhline(0.95 * final, color="gray", ls="--", lw=1, label="95% of final")
    ax.set_xscale("log")  # the doubling schedule: evenly spaced points
    ax.set_xlabel("cumulative training wall time (s, log scale)")
    ax.set_ylabel("held-out mIoU (frames 2, 7, 12)")
    ax.set_ylim(0, 1.02)
    ax.set_title("APC shelf, 3 labelled views: time to accuracy")
    ax.grid(alpha=0.3)
    ax.legend(loc="lower right")
    return save_figure(fig, path)


def _build(tmp: Path, enc):

    scene = sample_scene(SCENE)
    bc = BuildConfig(labels="gt", label_frames=LABEL_FRAMES, clip="none", text_encoder="mpnet",
                     voxel_size=0.005)  # the demo's shelf-bin resolution  # fmt: skip
    t0 = time.perf_counter()
    build_dataset(scene, tmp / "dataset", bc, text_encoder=enc, progress=False)
    build_s = time.perf_counter() - t0
    return scene, load_dataset(tmp / "dataset"), build_s


def run(quick: bool = False, limits: dict | None = None, out_dir: str | Path | None = None):
    """Run the benchmark (see the module docstring); returns a JSON-able dict."""

    enc = TextEncoder("mpnet")
    t_all = time.perf_counter()
    with tempfile.TemporaryDirectory(prefix="cf-bench-acc-") as tmp:
        tmp = Path(tmp)
        scene, dset, build_s = _build(tmp, enc)
        clip_dim = None if dset.view_embeddings is None else int(dset.view_embeddings.shape[1])
        fc = demo_field_config(clip_dim, int(dset.text_embeddings.shape[1]))
        cap = open_capture(scene, load_labels=True)
        curve: list[dict] = []
        # the held-out scores at these total steps of one fit; after the DOUBLING points
        # converge at c (or run out), 2c, 5c and 10c
        points = list(QUICK if quick else DOUBLING)
        converged = None

        def evaluate(p) -> None:  # on_step: at a listed step, a memory of the field as it is
            nonlocal points, converged
            if not points or p.trainer.step != points[0]:
                return
            points.pop(0)
            with p.field_as_fitted() as field:
                mem = Memory.from_field(field, dset, text_encoder=enc)
                hs = heldout_scores(mem, cap, HELDOUT_FRAMES, mem.vocabulary)
            pt = {"steps": p.trainer.step, "seconds": round(p.step_seconds, 3),
                  "miou": round(hs["miou"], 4), "pixel_accuracy": round(hs["pixel_accuracy"], 4),
                  "train_loss": round(float(p.last["total"]), 4)}  # fmt: skip
            curve.append(pt)
            if quick or converged is not None:
                return
            if len(curve) > 1 and abs(pt["miou"] - curve[-2]["miou"]) < CONVERGED_DELTA:
                converged = pt
            elif not points:
                converged = pt
            if converged is not None:
                points = [m * converged["steps"] for m in (2, 5, 10)]

        cap_steps = QUICK[-1] if quick else 10 * DOUBLING[-1]
        tc = TrainConfig(steps=cap_steps, batch_size=2048, lr=1e-3, checkpoint_every=0,
                         stop="steps")  # fmt: skip
        fit(dset, tc, fc, on_step=evaluate, should_stop=lambda: not points)
        final = curve[-1]
        reach = next((c for c in curve if c["miou"] >= 0.95 * final["miou"]), final)
        res = {
            "scene": scene.name,
            "label_frames": LABEL_FRAMES,
            "heldout_frames": HELDOUT_FRAMES,
            "field": fc.to_dict(),
            "batch_size": 2048,
            "lr": 1e-3,
            "dataset_points": len(dset),
            "dataset_build_s": round(build_s, 2),
            "curve": curve,
            "converged": converged,
            "converged_rule": f"first chunk with |delta mIoU| < {CONVERGED_DELTA}",
            "final": final,
            "final_is_10x_converged": not quick,
            "target_95pct_miou": round(0.95 * final["miou"], 4),
            "time_to_95pct_s": reach["seconds"],
            "steps_to_95pct": reach["steps"],
            "load_avg_1min": round(os.getloadavg()[0], 2),
            "seconds": round(time.perf_counter() - t_all, 1),
        }
    if out_dir is not None:
        out = Path(out_dir)
        res["plot"] = str(plot_curve(curve, out / "accuracy-curve.png", final["miou"]))
        (out / "accuracy.json").write_text(json.dumps(res, indent=2))
    return res


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m benchmarks.accuracy", description=__doc__)
    ap.add_argument("--quick", action="store_true", help="a few short chunks only")
    ap.add_argument("-o", "--out", default=None, help="folder for the PNG curve and JSON")
    a = ap.parse_args(argv)
    r = run(quick=a.quick, out_dir=a.out)
    print(json.dumps(r, indent=2))
    for c in r["curve"]:
        print(f"{c['steps']:6d} steps  {c['seconds']:8.2f} s  mIoU {c['miou']:.3f}")
    print(f"final mIoU {r['final']['miou']:.3f} at {r['final']['steps']} steps; 95% reached at "
          f"{r['time_to_95pct_s']} s ({r['steps_to_95pct']} steps)")  # fmt: skip
    return 0


if __name__ == "__main__":
    sys.exit(main())
