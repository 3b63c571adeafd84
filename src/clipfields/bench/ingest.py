"""Ingest benchmark: decode + unproject + voxel-fuse the 7-Scenes kitchen.

``python -m clipfields.bench.ingest [--quick] [--workers N] [--voxel M]``: all 1000 frames
(``--quick``: the first 100) at 1 cm voxels. Reports frames/s (wall clock), the process's CPU
time per frame (user + system, all threads: a load-independent cost), the machine's load
average at the start (other processes share the cores), peak RSS (``resource.getrusage``,
the whole process, so including the Python runtime and libraries) and the points out.
Targets (issue 2): >= 30 frames/s on 2 cores, peak RSS <= 1.5 GB.
"""

from __future__ import annotations

import argparse
import os
import resource
import sys
import time

from clipfields.errors import ClipFieldsError
from clipfields.ingest import ingest
from clipfields.io import open_capture
from clipfields.paths import sample_scene


def _peak_rss_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0  # Linux: KiB


def run(quick: bool = False, workers: int | None = None, voxel: float = 0.01) -> dict:
    """Ingest the kitchen and return the measurements as a flat dict."""

    path = sample_scene("7scenes-redkitchen")
    cap = open_capture(path, stop=100 if quick else None)
    load = os.getloadavg()[0]
    rss0 = _peak_rss_mb()
    c0 = time.process_time()
    res = ingest(cap, voxel_size=voxel, workers=workers)
    cpu = time.process_time() - c0
    return {
        "frames": res.frames_read,
        "skipped": len(res.skipped),
        "workers": workers or max(1, min(4, os.cpu_count() or 1)),
        "cores": os.cpu_count(),
        "load_avg_1min_at_start": round(load, 2),
        "wall_s": round(res.seconds, 2),
        "frames_per_s": round(res.frames_per_second, 1),
        "cpu_ms_per_frame": round(1000 * cpu / max(res.frames_read, 1), 1),
        "points_in": res.points_in,
        "points_out": res.points_out,
        "voxel_m": voxel,
        "peak_rss_mb_before": round(rss0, 1),
        "peak_rss_mb": round(_peak_rss_mb(), 1),
        "target_frames_per_s": 30,
        "target_peak_rss_mb": 1500,
    }


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m clipfields.bench.ingest", description=__doc__)
    ap.add_argument("--quick", action="store_true", help="100 frames instead of 1000")
    ap.add_argument("--workers", type=int, default=None, help="decoding threads")
    ap.add_argument("--voxel", type=float, default=0.01, help="voxel size, m")
    a = ap.parse_args(argv)

    try:
        r = run(quick=a.quick, workers=a.workers, voxel=a.voxel)
    except ClipFieldsError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    w = max(len(k) for k in r)
    print(f"{'metric':<{w}}  value")
    for k, v in r.items():
        print(f"{k:<{w}}  {v}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
