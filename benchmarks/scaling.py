"""Scaling benchmark: how ingestion, dataset build and query time grow with the input size.

``python -m benchmarks.scaling [--quick]`` prints JSON; :func:`run` returns it (used by
``python -m benchmarks.runner``).

- **ingest** vs frames: :func:`clipfields.ingest.ingest` (1 cm voxels) on the first N frames of
  the 7-Scenes kitchen, N = 100 / 300 / 1000 (``--quick``: 25 / 50 / 100). Time: the ingest's
  own wall clock (``IngestResult.seconds``).
- **dataset** vs frames: :func:`clipfields.dataset.build_dataset` on the kitchen with the
  model-free :class:`~benchmarks.dataset.DepthBandSource` and minilm (the settings of
  :mod:`benchmarks.dataset`), frames chosen by ``stride`` (every 10th / 3rd / 1st frame:
  100 / 334 / 1000 frames; ``--quick``: 25 / 50 / 100). Time: the builder's own time (total
  minus model loading, model and text encoding), and the total beside it.
- **query** vs points: :func:`benchmarks.query.bench_text_query` (real mpnet encoder,
  random cached features) at 50k / 200k / 1M points (``--quick``: 20k / 50k / 100k): p50 end
  to end, and the search part alone (p50 minus the encoder's time).

For each series: the sizes, the times, the exponent ``b`` of a least-squares fit
``log t = a + b log n`` (:func:`numpy.polyfit`), and a verdict: "linear" for ``b`` in
[0.85, 1.15], "sub-linear" below, "super-linear" above. A fixed cost (model warm-up, the query's
text encoding) pulls the exponent below 1 at small sizes; wall times on a shared machine are
noisy, so the load average is reported too. With an output folder the three series are drawn
on log-log axes, with their fitted lines, as ``scaling.png``.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from benchmarks import save_figure
from benchmarks.dataset import DepthBandSource, kitchen_config
from benchmarks.query import _Encoder, bench_text_query
from clipfields.dataset import BuildConfig, build_dataset
from clipfields.encoders import TextEncoder
from clipfields.ingest import ingest
from clipfields.io import open_capture
from clipfields.paths import sample_scene

KITCHEN = "7scenes-redkitchen"
KITCHEN_FRAMES = 1000


def fit_exponent(sizes, times) -> dict:
    """Least-squares log-log fit; returns ``{"exponent", "verdict"}`` (verdict None if the
    fit is not possible, e.g. a non-positive time)."""
    x = np.asarray(sizes, float)
    y = np.asarray(times, float)
    if len(x) < 2 or (x <= 0).any() or (y <= 0).any() or not np.isfinite(y).all():
        return {"exponent": None, "verdict": None}
    # The verdict is taken from the exponent as reported, so the two never disagree.
    b = round(float(np.polyfit(np.log(x), np.log(y), 1)[0]), 3)
    verdict = "linear" if 0.85 <= b <= 1.15 else ("sub-linear" if b < 0.85 else "super-linear")
    return {"exponent": b, "verdict": verdict}


def _series(unit: str, sizes, seconds, **extra) -> dict:
    out = {"unit": unit, "sizes": list(sizes), "seconds": [round(float(s), 4) for s in seconds]}
    out.update(fit_exponent(sizes, seconds))
    out.update(extra)
    return out


def scale_ingest(frame_counts, voxel: float = 0.01) -> dict:

    path = sample_scene(KITCHEN)
    ingest(open_capture(path, stop=5), voxel_size=voxel)  # warm-up (imports, thread pool)
    secs, frames, points = [], [], []
    for n in frame_counts:
        res = ingest(open_capture(path, stop=n), voxel_size=voxel)
        frames.append(res.frames_read)
        secs.append(res.seconds)
        points.append(res.points_out)
    return _series("frames", frames, secs, points_out=points, voxel_m=voxel)


def scale_dataset(frame_counts) -> dict:

    capture = sample_scene(KITCHEN)
    enc = TextEncoder("minilm")  # loaded once: model loading is not the builder's cost
    own, total, frames, points = [], [], [], []
    with tempfile.TemporaryDirectory(prefix="cf-bench-scale-") as tmp:
        for i, n in enumerate(frame_counts):
            stride = max(1, KITCHEN_FRAMES // n)
            cfg = BuildConfig(**{**kitchen_config(quick=False), "stride": stride})
            res = build_dataset(capture, f"{tmp}/ds{i}", cfg, source=DepthBandSource(),
                                text_encoder=enc, overwrite=True, progress=False)  # fmt: skip
            s = res.summary
            t = s["seconds"]
            own.append(t["total"] - t["model_load"] - t["model"] - t["text_encoder"])
            total.append(t["total"])
            frames.append(s["frames"])
            points.append(s["points"])
    return _series("frames", frames, own, total_seconds=[round(x, 4) for x in total],
                   total_fit=fit_exponent(frames, total), points=points,
                   time="builder's own (total - model load - model - text encoder)")  # fmt: skip


def scale_query(point_counts, n_queries: int) -> dict:

    res = bench_text_query(point_counts, n_queries, _Encoder())
    rows = list(res.values())
    sizes = [r["points"] for r in rows]
    p50 = [r["p50_ms"] / 1e3 for r in rows]
    search = [max(r["search_p50_ms"], 1e-6) / 1e3 for r in rows]
    return _series("points", sizes, p50, time="p50 end to end (text encoding included)",
                   search=_series("points", sizes, search, time="p50 minus encoding"),
                   encode_p50_ms=[round(r["encode_p50_ms"], 2) for r in rows],
                   queries=n_queries)  # fmt: skip


def plot_scaling(res: dict, path: str | Path) -> Path:
    """Draw the ingest, dataset and query series (log-log, with each fit) as one PNG."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    panels = [
        ("ingest", [("ingest", res["ingest"])]),
        ("dataset build", [("builder's own", res["dataset"])]),
        ("text query", [("end to end", res["query"]), ("search only", res["query"]["search"])]),
    ]
    fig, axes = plt.subplots(1, 3, figsize=(12, 3.8), dpi=100)
    for ax, (title, series) in zip(axes, panels, strict=True):
        for name, s in series:
            x = np.asarray(s["sizes"], float)
            y = np.asarray(s["seconds"], float)
            (line,) = ax.loglog(x, y, "o-", label=f"{name}: exponent {s['exponent']} "
                                f"({s['verdict']})")  # fmt: skip
            if s["exponent"] is not None and (y > 0).all():
                a = np.polyfit(np.log(x), np.log(y), 1)[1]
                ax.loglog(x, np.exp(a) * x ** s["exponent"], ":", color=line.get_color(), lw=1)
        ax.set_xlabel(series[0][1]["unit"])
        ax.set_ylabel("seconds")
        ax.set_title(title)
        ax.grid(alpha=0.3, which="both")
        ax.legend(fontsize=7, loc="upper left")
    fig.suptitle("Scaling (dotted: least-squares log-log fit; linear = exponent in "
                 f"[{res['linear_band'][0]}, {res['linear_band'][1]}])", fontsize=9)  # fmt: skip
    return save_figure(fig, path)


def run(quick: bool = False, limits: dict | None = None, out_dir: str | Path | None = None):
    """Run the three series; returns a JSON-able dict (see the module docstring). With
    ``out_dir``, also writes ``scaling.png`` there (its path under ``"plot"``)."""
    frames = [25, 50, 100] if quick else [100, 300, 1000]
    points = [20_000, 50_000, 100_000] if quick else [50_000, 200_000, 1_000_000]
    t0 = time.perf_counter()
    out = {"load_avg_1min_at_start": round(os.getloadavg()[0], 2), "cores": os.cpu_count()}
    out["ingest"] = scale_ingest(frames)
    out["dataset"] = scale_dataset(frames)
    out["query"] = scale_query(points, 12 if quick else 40)
    out["linear_band"] = [0.85, 1.15]
    out["seconds"] = round(time.perf_counter() - t0, 1)
    if out_dir is not None:
        out["plot"] = str(plot_scaling(out, Path(out_dir) / "scaling.png"))
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m benchmarks.scaling", description=__doc__)
    ap.add_argument("--quick", action="store_true", help="small sizes")
    ap.add_argument("-o", "--out", default=None, help="folder for scaling.png")
    a = ap.parse_args(argv)
    r = run(quick=a.quick, out_dir=a.out)
    print(json.dumps(r, indent=2))
    for name in ("ingest", "dataset", "query"):
        s = r[name]
        b = s["exponent"]
        print(f"{name}: {s['sizes']} {s['unit']} -> {s['seconds']} s; exponent "
              f"{'n/a' if b is None or math.isnan(b) else b} ({s['verdict']})")  # fmt: skip
    return 0


if __name__ == "__main__":
    sys.exit(main())
