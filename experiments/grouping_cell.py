"""``python -m experiments.grouping_cell``: how large should the grouping's cell be (issue 25:
from 1,000 frames the default memory of a generated home had 9 objects of 2 labels, from 60
frames 39 of 25)?

The objects are voxel-connected parts of the confidently labelled points at a cell of a multiple
of the memory's point spacing (:func:`clipfields.objects.point_spacing`). That spacing was the
median distance to a point's *nearest* neighbour, which twin voxel layers (a surface on a voxel
boundary) shrink to ~3.4 mm on a dense capture at a 2 cm voxel; it is now the median distance
to the *second*-nearest, ~17-18 mm on sparse and dense captures alike. This experiment chooses
the multiple.

On each generated home (:mod:`benchmarks.apartment`, *calibration* layouts only: 1-3, never a
test layout) captured as each of ``--frames`` views at 160x120 pixels (as ``benchmarks.update``),
the dataset is built as ``clipfields build --labels gt`` builds it and fitted once with
``TrainConfig()`` (the default build: stop at the plateau). Then one memory of that field
(:meth:`clipfields.memory.Memory.from_field`, in RAM) per cell is asked the home's query bank
(:class:`benchmarks.quality.HomeJudge`: located = within 5 cm of a box of an expected class):
each of ``--factors`` times the spacing, and the rule before (2.5 x the nearest-neighbour
median). Prints one table per capture; ``--json PATH`` writes the numbers.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

from benchmarks.apartment import (
    CALIBRATION_LAYOUTS,
    build_apartment,
    calibration_only,
    trajectory,
    write_apartment,
    write_home_queries,
)

FACTORS = (1.5, 1.75, 2.0, 2.5)


def nearest_spacing(xyz, sample: int = 2000, seed: int = 0) -> float:
    """The rule before: the median distance (m) to a point's nearest neighbour, over
    ``sample`` points of ``xyz [M,3]`` (metres) drawn with ``seed``."""
    import numpy as np
    from scipy.spatial import cKDTree

    xyz = np.asarray(xyz, np.float32)
    idx = np.random.default_rng(seed).choice(len(xyz), min(sample, len(xyz)), replace=False)
    d, _ = cKDTree(xyz).query(xyz[idx], k=2)
    return float(np.median(d[:, 1]))


def run_capture(layout: int, frames: int, factors: tuple[float, ...], work: Path,
                size: tuple[int, int] = (160, 120)) -> dict:  # fmt: skip
    """Build, fit and score one capture of calibration home ``layout`` at each cell."""
    from clipfields.dataset import BuildConfig, build_dataset, load_dataset
    from experiments.dense_plateau import _score

    apt = build_apartment(layout)
    cap, queries = work / "capture", work / "queries.json"
    write_apartment(cap, width=size[0], height=size[1], apt=apt,
                    poses=trajectory(frames, 0, apt), color_format="png")  # fmt: skip
    write_home_queries(queries, apt)
    ds = build_dataset(cap, work / "dataset", BuildConfig(labels="gt", clip="none"),
                       progress=False)  # fmt: skip

    def score(mem) -> dict:
        return _score(mem, queries, cap, apt, layout)

    return _sweep(load_dataset(ds.path), factors, score, layout=layout, frames=frames,
                  image=f"{size[0]}x{size[1]}")  # fmt: skip


def run_apc(factors: tuple[float, ...], work: Path) -> dict:
    """The APC shelf, built and fitted as ``benchmarks.quality`` does (ground truth on its label
    frames, ``TrainConfig()``), scored on its *calibration* queries at each cell."""
    from benchmarks.quality import _rates
    from clipfields.dataset import BuildConfig, build_dataset, load_dataset
    from clipfields.eval.queries import Judge, apc_scene, evaluate, load_queries
    from clipfields.io import open_capture

    scene = apc_scene()
    bc = BuildConfig(labels="gt", label_frames=list(scene.label_frames), clip="none")
    ds = build_dataset(scene.capture, work / "apc-dataset", bc, progress=False)
    cap = open_capture(scene.capture, scene.format, load_labels=True)
    judge = Judge(cap, scene.background, scene.hit_radius, scene.gt_stride)
    queries = load_queries(scene.queries, split="calibration")
    h, w = cap.read(scene.label_frames[0]).depth.shape

    def score(mem) -> dict:
        rows = evaluate(scene, mem, queries, capture=cap, judge=judge, methods=("field",))
        objs, _ = mem.objects()
        return _rates(rows, "field") | {"objects": len(objs),
                                        "object_labels": len({o.label for o in objs})}  # fmt: skip

    return _sweep(load_dataset(ds.path), factors, score, layout="apc", frames=len(cap),
                  image=f"{w}x{h}")  # fmt: skip


def _sweep(d, factors: tuple[float, ...], score, **info) -> dict:
    """Fit the dataset ``d`` once with ``TrainConfig()``, then ``score(memory)`` a memory of
    that field at each cell (:func:`_cells`): ``info`` and the numbers, one row a cell."""
    from benchmarks.quality import _CachedText
    from clipfields.encoders import TextEncoder
    from clipfields.memory import Memory
    from clipfields.objects import ObjectConfig, point_spacing
    from clipfields.train import TrainConfig, fit

    t0 = time.perf_counter()
    field = fit(d, TrainConfig(), None)
    out = info | {"scene_points": len(d.scene_xyz),
                  "voxel": (d.meta.get("build") or {}).get("voxel_size"),
                  "fit_s": round(time.perf_counter() - t0, 1),
                  "spacing_mm": round(1e3 * point_spacing(d.scene_xyz), 2),
                  "nearest_mm": round(1e3 * nearest_spacing(d.scene_xyz), 2), "rows": []}  # fmt: skip
    enc = _CachedText(TextEncoder("mpnet"))
    for name, cell in _cells(out, factors):
        mem = Memory.from_field(field, d, text_encoder=enc, object_config=ObjectConfig(cell=cell))
        out["rows"].append({"rule": name, "cell_mm": round(1e3 * cell, 1)} | score(mem))
    return out


def _cells(out: dict, factors) -> list[tuple[str, float]]:
    """``(name, cell m)``: the rule before, then each factor times the spacing."""
    return [("2.5 x nearest (before)", 2.5 * out["nearest_mm"] / 1e3)] + [
        (f"{f:g} x spacing", f * out["spacing_mm"] / 1e3) for f in factors
    ]


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m experiments.grouping_cell", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)  # fmt: skip
    ap.add_argument("--layouts", type=int, nargs="*", default=list(CALIBRATION_LAYOUTS),
                    help="calibration layouts (none: the APC shelf only)")  # fmt: skip
    ap.add_argument("--frames", type=int, nargs="+", default=[60, 1000],
                    help="views of each capture")  # fmt: skip
    ap.add_argument("--factors", type=float, nargs="+", default=list(FACTORS),
                    help="cells to try, as multiples of the point spacing")  # fmt: skip
    ap.add_argument("--no-apc", action="store_true", help="skip the APC shelf")
    ap.add_argument("--json", metavar="PATH", default=None, help="also write the numbers")
    a = ap.parse_args(argv)
    calibration_only(a.layouts)
    results = []
    runs = [(k, f) for k in a.layouts for f in a.frames] + ([] if a.no_apc else [("apc", 0)])
    for layout, frames in runs:
        with tempfile.TemporaryDirectory(prefix=f"cf-cell-{layout}-") as tmp:
            if layout == "apc":
                r = run_apc(tuple(a.factors), Path(tmp))
            else:
                r = run_capture(layout, frames, tuple(a.factors), Path(tmp))
        results.append(r)
        name = "APC shelf (calibration queries)" if layout == "apc" else f"home {layout}"
        print(f"{name}, {r['frames']} frames at {r['image']}, {r['scene_points']:,} scene "
              f"points at {r['voxel']} m, fitted in {r['fit_s']} s: point spacing "
              f"{r['spacing_mm']} mm (nearest neighbour {r['nearest_mm']} mm)")  # fmt: skip
        print("| cell | mm | located | FPR | objects | labels with one |")
        print("| --- | --- | --- | --- | --- | --- |")
        for row in r["rows"]:
            print(f"| {row['rule']} | {row['cell_mm']} | {row['located']}/{row['present']} | "
                  f"{row['fpr']:.2f} | {row['objects']} | {row['object_labels']} |",
                  flush=True)  # fmt: skip
    if a.json:
        Path(a.json).write_text(json.dumps(results, indent=2))
    return 0


if __name__ == "__main__":
    from clipfields.cli import run_script

    sys.exit(run_script(main))
