"""Labelling on Ray benchmark: ``python -m benchmarks.ray_label [--frames N] [--quick]``.

Labels a subset of the 7-Scenes kitchen (``--frames`` frames, every ``1000 // N``-th; default
200) with a label source that costs nothing (LabelMe rectangles, written to a temp folder, on
every 4th frame of the subset: two regions each) and:

- a CLIP image encoder of the ViT-B/32 architecture at its real size with RANDOM weights (none
  can be downloaded here; :func:`benchmarks.models.random_clip`): one view embedding per frame
  and one region crop per labelled region, so every frame costs real model time. Built in this
  process (``local``: torch on every core) and on a local Ray cluster of 2 one-CPU workers
  (``ray2``); the frames/s of each, after the models are loaded.
- no CLIP (``near_free``: the model costs nothing), 2 frames a chunk so that there are many
  chunks, built in this process and on ONE Ray worker: the difference per chunk is Ray's
  overhead per chunk (sending the job, the result through the object store, the wait), and
  the builder's own time per chunk written (``driver_write_ms_per_chunk``: the part that stays
  serial on any cluster, measured by timing the builder's chunk writer).

The Ray cluster is started once (``ray.init(num_cpus=2)``, timed: ``cluster_start_s``); each
Ray build's worker start and model loading is its ``model_load_s``. A warm-up build of 8 frames in
this process comes first (untimed). ``--quick``: 20 frames, a
tiny random CLIP (a smoke test, not a timing).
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

from benchmarks.models import random_clip
from clipfields.cli import set_threading_policy
from clipfields.dataset import BuildConfig, RayConfig, build_dataset
from clipfields.paths import sample_scene

KITCHEN_FRAMES = 1000
W, H = 640, 480


def write_labelme(folder: Path, frame_ids) -> Path:
    """A LabelMe JSON per frame of ``frame_ids``: two rectangles, the left and right halves
    of the 640x480 image (``left``, ``right``)."""
    folder.mkdir(parents=True, exist_ok=True)
    for i in frame_ids:
        shapes = [
            {"label": "left", "shape_type": "rectangle", "points": [[0, 0], [W / 2 - 1, H - 1]]},
            {"label": "right", "shape_type": "rectangle", "points": [[W / 2, 0], [W - 1, H - 1]]},
        ]
        doc = {"imageWidth": W, "imageHeight": H, "shapes": shapes}
        (folder / f"frame-{i:06d}.json").write_text(json.dumps(doc))
    return folder


class _WriteTimer:
    """Times the builder's chunk writer (files, then the ledger record): the serial part of a
    build that Ray does not spread."""

    def __init__(self):
        from clipfields.dataset import _build  # the builder's own stage, timed from outside

        self._build = _build
        self.seconds = 0.0
        self.chunks = 0

    def __enter__(self):
        self._orig = self._build._write_chunk

        def timed(*a, **kw):
            t0 = time.perf_counter()
            try:
                return self._orig(*a, **kw)
            finally:
                self.seconds += time.perf_counter() - t0
                self.chunks += 1

        self._build._write_chunk = timed
        return self

    def __exit__(self, *exc):
        self._build._write_chunk = self._orig


def one_build(capture, out, cfg: BuildConfig, ray: RayConfig | None) -> dict:
    """Build once; its numbers: ``frames``, ``chunks``, ``points``, ``views``,
    ``model_load_s`` (capture open, model loading; on Ray the workers' start), ``label_s``
    (the rest: labelling, writing, finalising), ``frames_per_s`` = frames / label_s,
    ``wall_s``, ``driver_write_ms_per_chunk``, ``load_average_1min`` at its end (the machine
    is shared: other work slows every figure)."""
    t0 = time.perf_counter()
    with _WriteTimer() as wt:
        res = build_dataset(capture, out, cfg, overwrite=True, progress=False, ray=ray)
    wall = time.perf_counter() - t0
    s = res.summary
    label_s = s["seconds"]["total"] - s["seconds"]["model_load"]
    chunks = -(-s["frames"] // cfg.frames_per_shard)
    shutil.rmtree(out, ignore_errors=True)
    return {
        "frames": s["frames"],
        "chunks": chunks,
        "points": s["points"],
        "views": s["views"],
        "model_load_s": round(s["seconds"]["model_load"], 2),
        "label_s": round(label_s, 3),
        "frames_per_s": round(s["frames"] / label_s, 2),
        "wall_s": round(wall, 2),
        "driver_write_ms_per_chunk": round(1e3 * wt.seconds / max(wt.chunks, 1), 2),
        "ray": s.get("ray"),
        "load_average_1min": round(os.getloadavg()[0], 2),
    }


def estimate(frame_s: float, chunk_overhead_s: float, write_s: float, frames_per_chunk: int,
             workers) -> list[dict]:  # fmt: skip
    """Amdahl-style frames/s of a cluster of ``workers`` one-CPU workers, after start-up: a
    chunk costs a worker ``frames_per_chunk * frame_s + chunk_overhead_s`` seconds (spread over
    the workers) and the builder ``write_s`` (serial, one process): ``min(N F / (F c + o),
    F / w)``."""
    f = frames_per_chunk
    out = []
    for n in workers:
        spread = n * f / (f * frame_s + chunk_overhead_s)
        serial = f / write_s if write_s > 0 else float("inf")
        out.append({"workers": n, "frames_per_s": round(min(spread, serial), 1),
                    "bound": "workers" if spread < serial else "builder"})  # fmt: skip
    return out


def run(frames: int = 200, quick: bool = False) -> dict:
    """The benchmark (see the module docstring); its numbers."""
    import ray

    capture = str(sample_scene("7scenes-redkitchen"))
    if quick:
        frames = 20
    stride = max(1, KITCHEN_FRAMES // frames)
    ids = list(range(0, KITCHEN_FRAMES, stride))
    with tempfile.TemporaryDirectory(prefix="cf-bench-ray-") as tmp:
        tmp = Path(tmp)
        labelme = write_labelme(tmp / "labelme", ids[::4])
        clip_dir = tmp / "clip"
        clip = random_clip(clip_dir, "tiny" if quick else "vit-b/32")
        base = dict(labels=f"labelme:{labelme}", stride=stride, text_encoder="minilm",
                    voxel_size=0.02, max_points_per_frame=5000)  # fmt: skip
        heavy = BuildConfig(**base, clip=str(clip_dir), frames_per_shard=5 if quick else 10)
        cheap = BuildConfig(**base, clip="none", frames_per_shard=2)
        res: dict = {"cpu": _cpu_model(), "cores": os.cpu_count(), "stride": stride,
                     "clip": {k: clip[k] for k in ("size", "note", "parameters")}}  # fmt: skip
        # warm-up in this process (first calls, lazy imports), not timed: 8 frames
        warm = BuildConfig(**{**base, "stride": KITCHEN_FRAMES // 8}, clip=str(clip_dir))
        one_build(capture, tmp / "w", warm, None)
        res["clip_local"] = one_build(capture, tmp / "a", heavy, None)
        res["near_free_local"] = one_build(capture, tmp / "b", cheap, None)
        os.environ.setdefault("RAY_DEDUP_LOGS", "0")
        t0 = time.perf_counter()
        ray.init(num_cpus=2, include_dashboard=False, logging_level="WARNING")
        res["cluster_start_s"] = round(time.perf_counter() - t0, 2)
        try:
            res["clip_ray2"] = one_build(capture, tmp / "c", heavy, RayConfig(workers=2))
            res["near_free_ray1"] = one_build(capture, tmp / "d", cheap, RayConfig(workers=1))
        finally:
            ray.shutdown()
    a, b = res["near_free_local"], res["near_free_ray1"]
    res["overhead_ms_per_chunk"] = round(1e3 * (b["label_s"] - a["label_s"]) / b["chunks"], 2)
    r2 = res["clip_ray2"]
    res["speedup_ray2_vs_local"] = round(r2["frames_per_s"] / res["clip_local"]["frames_per_s"], 2)
    # one worker's seconds per frame with CLIP, both workers busy (its chunks' overhead in it)
    frame_s = 2 * r2["label_s"] / r2["frames"]
    res["worker_s_per_frame"] = round(frame_s, 4)
    res["estimate"] = estimate(frame_s, 0.0, r2["driver_write_ms_per_chunk"] / 1e3,
                               heavy.frames_per_shard, (1, 2, 4, 8, 16, 32, 64))  # fmt: skip
    return res


def _cpu_model() -> str:
    from clipfields import cpu

    return cpu.cpu_info().model


def _line(name: str, r: dict) -> str:
    return (f"{name}: {r['frames']} frames in {r['chunks']} chunks, {r['frames_per_s']} "
            f"frames/s after loading ({r['label_s']} s; loading {r['model_load_s']} s; wall "
            f"{r['wall_s']} s), builder write {r['driver_write_ms_per_chunk']} ms/chunk, "
            f"{r['points']} points, {r['views']} views, load average {r['load_average_1min']}")  # fmt: skip


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(
        prog="python -m benchmarks.ray_label",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    ap.add_argument("--frames", type=int, default=200, help="kitchen frames (every 1000//N-th)")
    ap.add_argument("--quick", action="store_true", help="20 frames, tiny random CLIP")
    args = ap.parse_args(argv)
    set_threading_policy()  # the CLI's (passive OpenMP waiting); the Ray workers inherit it
    if not 1 <= args.frames <= KITCHEN_FRAMES:
        print(f"error: --frames must be in [1, {KITCHEN_FRAMES}]", file=sys.stderr)
        return 2
    res = run(args.frames, quick=args.quick)
    print(json.dumps(res, indent=2))
    print(f"CPU: {res['cpu']} ({res['cores']} cores); CLIP: {res['clip']['size']}, "
          f"{res['clip']['note']}")  # fmt: skip
    print(_line("CLIP, local (one process)", res["clip_local"]))
    print(_line("CLIP, Ray 2 workers", res["clip_ray2"])
          + f"; x{res['speedup_ray2_vs_local']} vs local")  # fmt: skip
    print(_line("near-free, local", res["near_free_local"]))
    print(_line("near-free, Ray 1 worker", res["near_free_ray1"]))
    print(
        f"Ray: cluster start {res['cluster_start_s']} s; overhead "
        f"{res['overhead_ms_per_chunk']} ms per chunk (near-free, Ray 1 worker - local)"
    )
    print("estimate (after start-up): " + ", ".join(
        f"{e['workers']} workers {e['frames_per_s']} frames/s ({e['bound']})"
        for e in res["estimate"]))  # fmt: skip
    return 0


if __name__ == "__main__":
    sys.exit(main())
