"""Dataset builder benchmark: ``python -m benchmarks.dataset [--quick]``.

Times :func:`clipfields.dataset.build_dataset` on the two real scenes, each build in a fresh
child process so its peak RSS is its own and nothing run before counts:

- the 1000-frame 7-Scenes kitchen (the top-level keys) with a cheap label source
  (:class:`DepthBandSource`: three masks per frame from depth bands, no neural model) and the
  small text encoder (minilm), CLIP off. Targets: builder throughput apart from model time
  >= 50 frames/s on 2 cores, peak RSS <= 2 GB. ``--quick``: every 10th frame.
- the 15-frame APC shelf scene (``apc.*``), all frames, mpnet text encoder, with
  ``gt`` ground-truth masks (``apc.gt``) and ``scores`` FCN confidence maps (``apc.scores``),
  CLIP off; and ``gt`` with a CLIP image encoder (``apc.gt_clip``: one view embedding per frame
  plus one region crop per object) of the ViT-B/32 architecture at its real size with RANDOM
  weights (none can be downloaded here): its model time is representative, its embeddings
  are meaningless. ``--quick`` uses a tiny random CLIP instead (a smoke test, not a timing).

Every entry reports ``frames``, ``points``, ``builder_frames_per_s`` = frames / (total - model
loading - model - text encoding) seconds, ``model_ms_per_frame`` = (model + text encoding)
seconds / frames, ``model_load_seconds`` (capture open + model loading), ``peak_rss_mb`` of its
own child process and ``load_average_1min`` at its end.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile

from benchmarks import child_env, eval_stage, inline_stages
from clipfields.dataset import BuildConfig, build_dataset
from clipfields.labels import LabelInstance, LabelSource
from clipfields.paths import sample_scene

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


def kitchen_config(quick: bool) -> dict:
    """The kitchen build's :class:`~clipfields.dataset.BuildConfig` fields (the published one)."""
    return dict(
        labels="depth-bands",
        stride=10 if quick else 1,
        text_encoder="minilm",
        clip="none",
        voxel_size=0.01,
        max_points_per_frame=20_000,
    )


def apc_config(labels: str, clip: str = "none") -> dict:
    """An APC build's config fields: all 15 frames, mpnet, 5 mm scene voxels (a shelf bin),
    the ``clipfields label`` defaults otherwise (up to 50k labelled points per frame)."""
    return dict(labels=labels, stride=1, text_encoder="mpnet", clip=clip, voxel_size=0.005)


def _child(capture: str, out: str, config: dict) -> dict:
    """Build one dataset in this process and return its numbers (run in a fresh interpreter:
    ``peak_rss_mb`` is this process's peak). ``config``: BuildConfig fields
    (:func:`kitchen_config`, :func:`apc_config`); ``labels="depth-bands"`` uses
    :class:`DepthBandSource`."""
    import resource

    cfg = BuildConfig(**config)
    source = DepthBandSource() if cfg.labels == "depth-bands" else None
    ru0 = resource.getrusage(resource.RUSAGE_SELF)
    res = build_dataset(capture, out, cfg, source=source, overwrite=True, progress=False)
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
        "views": s["views"],
        "model_ms_per_frame": round(1e3 * (t["model"] + t["text_encoder"]) / s["frames"], 2),
        "model_load_seconds": t["model_load"],
    }


def _in_child(call: str, what: str) -> dict:
    """Run ``call`` (a Python expression on ``benchmarks``'s modules returning a JSON-able
    value) in a fresh interpreter (in this process for a quick run:
    :func:`benchmarks.inline_stages`); returns its value."""
    if inline_stages():
        return eval_stage(call, ("dataset", "models"))
    code = (
        "import json; from benchmarks import dataset, models; "
        f"print('RESULT ' + json.dumps({call}))"
    )
    p = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, env=child_env()
    )
    if p.returncode != 0:
        raise RuntimeError(f"dataset bench child ({what}) failed:\n{p.stderr[-3000:]}")
    line = [ln for ln in p.stdout.splitlines() if ln.startswith("RESULT ")][-1]
    return json.loads(line[len("RESULT ") :])


def build_in_child(capture: str, out: str, config: dict) -> dict:
    """:func:`_child` in a fresh interpreter (its own peak RSS); adds ``scene`` and ``config``."""
    res = _in_child(f"dataset._child({str(capture)!r}, {str(out)!r}, config={config!r})", out)
    return {"scene": os.path.basename(str(capture).rstrip("/")), "config": config, **res}


def run_kitchen(quick: bool, tmp: str, capture: str | None = None) -> dict:
    """The kitchen build (``capture``: default the sample scene); the top-level numbers."""

    capture = str(capture or sample_scene("7scenes-redkitchen"))
    res = build_in_child(capture, os.path.join(tmp, "kitchen"), kitchen_config(quick))
    res.pop("config")
    res["target_frames_per_s"] = 50
    res["target_peak_rss_mb"] = 2048
    return res


def run_apc(quick: bool, tmp: str, capture: str | None = None) -> dict:
    """The three APC builds (``capture``: default the sample scene), in ``tmp``: ``gt``,
    ``scores`` and ``gt_clip`` (random CLIP, see the module docstring); the CLIP folder is made
    in its own child and deleted after."""
    import shutil

    capture = str(capture or sample_scene("apc-shelf-scene-0000"))
    out = {}
    for labels in ("gt", "scores"):
        res = build_in_child(capture, os.path.join(tmp, f"apc-{labels}"), apc_config(labels))
        out[labels] = res
    size = "tiny" if quick else "vit-b/32"
    clip_dir = os.path.join(tmp, "random-clip")
    try:
        clip = _in_child(f"models.random_clip({clip_dir!r}, {size!r})", "random CLIP")
        res = build_in_child(capture, os.path.join(tmp, "apc-gt-clip"), apc_config("gt", clip_dir))
    finally:
        shutil.rmtree(clip_dir, ignore_errors=True)
    res["config"]["clip"] = f"random {size} (temp folder)"
    out["gt_clip"] = {"clip": clip, **res}
    return out


def run(quick: bool = False) -> dict:
    """Run the benchmark (each build in its own child process); returns its numbers: the
    kitchen's at the top level, the APC builds under ``apc`` (see the module docstring)."""
    with tempfile.TemporaryDirectory(prefix="cf-bench-ds-") as tmp:
        res = run_kitchen(quick, tmp)
        res["apc"] = run_apc(quick, tmp)
    return res


def _line(name: str, r: dict) -> str:
    return (
        f"{name}: {r['frames']} frames, {r['points']} points, {r['builder_frames_per_s']} "
        f"frames/s apart from model time, model {r['model_ms_per_frame']} ms/frame "
        f"(+ {r['model_load_seconds']} s loading), peak RSS {r['peak_rss_mb']} MB, build CPU "
        f"time {r['build_cpu_seconds']} s, load average {r['load_average_1min']}"
    )


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(
        prog="python -m benchmarks.dataset",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    ap.add_argument(
        "--quick", action="store_true", help="every 10th kitchen frame, tiny random CLIP"
    )
    args = ap.parse_args(argv)
    res = run(quick=args.quick)
    print(json.dumps(res, indent=2))
    print(_line("kitchen (depth bands, minilm)", res) + " (targets >= 50 frames/s, <= 2048 MB)")
    apc = res["apc"]
    print(_line("APC gt (mpnet)", apc["gt"]))
    print(_line("APC scores (mpnet)", apc["scores"]))
    c = apc["gt_clip"]
    print(
        _line(f"APC gt + CLIP {c['clip']['size']} (mpnet)", c)
        + f"; {c['views']} CLIP views/regions. CLIP: {c['clip']['note']}"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
