"""Dataset builder benchmark: ``python -m clipfields.bench.dataset [--quick]``.

Builds a labelled point dataset from the 1000-frame 7-Scenes kitchen with a cheap label source
(:class:`DepthBandSource`: three masks per frame from depth bands, no neural model) and the
small text encoder (minilm), CLIP off. Reports the builder's own throughput apart from model
time (frames / (total - model loading - model - text encoding) seconds; target >= 50 frames/s
on 2 cores) and the build process's peak RSS (target <= 2 GB), measured in a fresh child
process so nothing else run before counts.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile

from clipfields.labels import LabelInstance, LabelSource

BANDS = (("near", 0.0, 1.2), ("middle", 1.2, 2.0), ("far", 2.0, 100.0))


class DepthBandSource(LabelSource):
    """Ground-truth-like masks without a model: one mask per depth band (metres) present."""

    name = "depth-bands"

    def describe(self) -> dict:
        return {"name": self.name, "bands": BANDS}

    def __call__(self, frame):
        d = frame.depth
        out = []
        for name, lo, hi in BANDS:
            m = (d > lo) & (d <= hi)
            if m.any():
                out.append(LabelInstance(label=name, mask=m, confidence=1.0))
        return out


def _child(capture: str, out: str, quick: bool) -> dict:
    import resource

    from clipfields.dataset import BuildConfig, build_dataset

    cfg = BuildConfig(
        labels="depth-bands",
        stride=10 if quick else 1,
        text_encoder="minilm",
        clip="none",
        voxel_size=0.01,
        max_points_per_frame=20_000,
    )
    ru0 = resource.getrusage(resource.RUSAGE_SELF)
    res = build_dataset(capture, out, cfg, source=DepthBandSource(), overwrite=True, progress=False)
    ru1 = resource.getrusage(resource.RUSAGE_SELF)
    cpu = (ru1.ru_utime - ru0.ru_utime) + (ru1.ru_stime - ru0.ru_stime)
    s = res.summary
    t = s["seconds"]
    own = t["total"] - t["model_load"] - t["model"] - t["text_encoder"]
    return {
        "frames": s["frames"],
        "points": s["points"],
        "scene_points": s["scene_points"],
        "labels": s["labels"],
        "seconds": t,
        "builder_seconds": round(own, 3),
        "builder_frames_per_s": round(s["frames"] / own, 1),
        "build_cpu_seconds": round(cpu, 2),
        "scene_pixel_stride": s["scene_pixel_stride"],
        "load_average_1min": round(os.getloadavg()[0], 2),
        "peak_rss_mb": round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024, 1),
    }


def run(quick: bool = False) -> dict:
    """Run the benchmark in a child process; returns its numbers (see module docstring)."""
    from clipfields.paths import sample_scene

    capture = str(sample_scene("7scenes-redkitchen"))
    with tempfile.TemporaryDirectory(prefix="cf-bench-ds-") as tmp:
        code = (
            "import json,sys; from clipfields.bench.dataset import _child; "
            f"print('RESULT ' + json.dumps(_child({capture!r}, {tmp + '/ds'!r}, {quick!r})))"
        )
        p = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    if p.returncode != 0:
        raise RuntimeError(f"dataset bench child failed:\n{p.stderr[-3000:]}")
    line = [ln for ln in p.stdout.splitlines() if ln.startswith("RESULT ")][-1]
    res = json.loads(line[len("RESULT ") :])
    res["target_frames_per_s"] = 50
    res["target_peak_rss_mb"] = 2048
    return res


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m clipfields.bench.dataset", description=__doc__)
    ap.add_argument("--quick", action="store_true", help="every 10th frame only")
    args = ap.parse_args(argv)
    res = run(quick=args.quick)
    print(json.dumps(res, indent=2))
    fps, rss = res["builder_frames_per_s"], res["peak_rss_mb"]
    print(
        f"builder: {res['frames']} frames, {res['points']} points, {fps} frames/s apart from "
        f"model time (target >= 50), peak RSS {rss} MB (target <= 2048); build CPU time "
        f"{res['build_cpu_seconds']} s, load average {res['load_average_1min']}"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
