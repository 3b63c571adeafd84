"""Ingest benchmark: decode + unproject + voxel-fuse the 7-Scenes kitchen.

``python -m benchmarks.ingest [--quick] [--workers N] [--voxel M]``: all 1000 frames
(``--quick``: the first 100) at 1 cm voxels. Reports frames/s (wall clock), the process's CPU
time per frame (user + system, all threads: a load-independent cost), the machine's load
average at the start (other processes share the cores), peak RSS (``resource.getrusage``,
the whole process, so including the Python runtime and libraries) and the points out.

Beside it, the **decode floor**: the frames/s of only reading and decoding the same frames'
colour (JPEG) and depth (16-bit PNG) images with the reader's own decoders
(:func:`clipfields.io.base.read_image`, :func:`~clipfields.io.base.read_png16`) in the same
number of worker threads, measured in the same process just before; ``ratio_to_decode_floor``
is measured / floor (1.0: ingestion costs nothing beyond decoding).

Targets: >= 150 frames/s on 2 cores (issue 19), peak RSS <= 1.5 GB (issue 2).
"""

from __future__ import annotations

import argparse
import os
import resource
import sys
import time
from concurrent.futures import ThreadPoolExecutor

from clipfields.errors import ClipFieldsError
from clipfields.ingest import ingest
from clipfields.io import open_capture
from clipfields.io.base import read_image, read_png16
from clipfields.paths import sample_scene

TARGET_FRAMES_PER_S = 150
TARGET_PEAK_RSS_MB = 1500


def _peak_rss_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0  # Linux: KiB


def decode_floor(cap, workers: int) -> dict:
    """Frames/s and CPU ms a frame of only decoding the colour and depth images of a 7-Scenes
    capture's frames (its range and stride) in ``workers`` threads, as its reader decodes them."""

    def decode(i: int) -> None:
        stem = cap._stems[i]
        read_image(cap._colour_path(stem), i)
        read_png16(cap.path / f"{stem}.depth.png", i)

    ids = cap.frame_ids
    c0, t0 = time.process_time(), time.perf_counter()
    with ThreadPoolExecutor(max_workers=workers, thread_name_prefix="decode") as pool:
        for _ in pool.map(decode, ids):
            pass
    wall, cpu = time.perf_counter() - t0, time.process_time() - c0
    return {
        "decode_floor_frames_per_s": round(len(ids) / wall, 1),
        "decode_floor_cpu_ms_per_frame": round(1000 * cpu / max(len(ids), 1), 1),
    }


def run(quick: bool = False, workers: int | None = None, voxel: float = 0.01) -> dict:
    """Ingest the kitchen and return the measurements (and the decode floor) as a flat dict."""

    path = sample_scene("7scenes-redkitchen")
    cap = open_capture(path, stop=100 if quick else None)
    nw = workers or max(1, min(4, os.cpu_count() or 1))
    load_floor = os.getloadavg()[0]
    floor = decode_floor(cap, nw)
    load = os.getloadavg()[0]
    rss0 = _peak_rss_mb()
    c0 = time.process_time()
    res = ingest(cap, voxel_size=voxel, workers=workers)
    cpu = time.process_time() - c0
    fps = res.frames_per_second
    return {
        "frames": res.frames_read,
        "skipped": len(res.skipped),
        "workers": nw,
        "cores": os.cpu_count(),
        "load_avg_1min_at_start": round(load, 2),
        "wall_s": round(res.seconds, 2),
        "frames_per_s": round(fps, 1),
        "cpu_ms_per_frame": round(1000 * cpu / max(res.frames_read, 1), 1),
        **floor,
        "load_avg_1min_at_decode_floor": round(load_floor, 2),
        "ratio_to_decode_floor": round(fps / floor["decode_floor_frames_per_s"], 3),
        "points_in": res.points_in,
        "points_out": res.points_out,
        "voxel_m": voxel,
        "peak_rss_mb_before": round(rss0, 1),
        "peak_rss_mb": round(_peak_rss_mb(), 1),
        "target_frames_per_s": TARGET_FRAMES_PER_S,
        "target_peak_rss_mb": TARGET_PEAK_RSS_MB,
    }


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m benchmarks.ingest", description=__doc__)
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
