"""``clipfields demo``: the whole pipeline on the APC shelf sample scene, with a report.

1. **labels** from 3 ground-truth views (frames 0, 5, 10 of the 15; ``segm/`` masks) into a
   labelled point dataset (Sentence-BERT all-mpnet-base-v2; CLIP off unless ``clip`` names a
   local CLIP model: no weights can be downloaded here);
2. **training** a compact field (:func:`demo_field_config`; 150 steps, about a minute of CPU
   on 2 cores; the paper's config is ``clipfields train`` 's default);
3. **held-out segmentation**: frames 2, 7 and 12 segmented with the run's vocabulary and
   compared with their ground truth on the pixels that show an object (``segm > 0`` with depth):
   per-class IoU, mIoU and pixel accuracy;
4. **queries**: literal ("tissue box"), descriptive ("a book with a bunny on the cover"),
   functional ("something to blow my nose"), ...: each answer's 3D point and the object it falls
   on — the label of the nearest ground-truth-labelled 3D point (every frame's ``segm`` mask
   back-projected with its depth), with that distance;
5. **report**: heatmap PNGs rendered from a held-out camera, the held-out segmentation PNG, and
   ``index.html`` + ``summary.json`` in the output folder, named at the end.
"""

from __future__ import annotations

import html
import shutil
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from clipfields.errors import ClipFieldsError

SCENE = "apc-shelf-scene-0000"
LABEL_FRAMES = [0, 5, 10]
HELDOUT_FRAMES = [2, 7, 12]
QUERIES = [
    ("literal", "tissue box"),
    ("descriptive", "a book with a bunny on the cover"),
    ("functional", "something to blow my nose"),
    ("descriptive", "a book of jokes"),
    ("functional", "fuzzy wires for a craft project"),
]


@dataclass
class DemoConfig:
    """Demo settings.

    Attributes:
        out_dir: output folder (created; must not already hold a demo run).
        quick: 40 training steps unless ``steps`` is given (a smoke test; it still answers
            the literal query on this scene).
        steps, minutes: training length (the first reached stops it); ``steps`` None means
            150 (40 with ``quick``); ``minutes`` is ignored with ``quick``.
        clip: ``"none"`` or a local CLIP model folder.
        text_encoder: ``mpnet`` (the paper's) or ``minilm``.
    """

    out_dir: Path
    quick: bool = False
    steps: int | None = None
    minutes: float | None = 6.0
    clip: str = "none"
    text_encoder: str = "mpnet"
    queries: list = field(default_factory=lambda: list(QUERIES))


def demo_field_config(clip_dim: int | None, text_dim: int):
    """The demo's compact field: 6 levels x 2 features, 2**14 rows, 64-wide heads.

    Chosen by measurement on this scene (3 labelled views, 4 objects, unlabelled shelf points):
    150 steps give held-out mIoU 0.99 and every demo query lands on the right object, where a
    larger field (12 levels x 4, 2**17 rows, 256-wide heads, 311 steps) also reaches mIoU 0.99
    but answers two of the five queries on shelf points next to the wrong object: its features
    at points no label covers are less smooth. The paper's config is ``clipfields train``'s
    default.
    """
    from clipfields.field import FieldConfig, HashGridConfig

    grid = HashGridConfig(levels=6, features=2, log2_table_size=14, base_resolution=16,
                          per_level_scale=1.6)  # fmt: skip
    return FieldConfig(grid=grid, hidden=64, text_dim=text_dim, clip_dim=clip_dim)


# ----------------------------------------------------------------------------- ground truth


def gt_label_cloud(capture, frames=None, stride: int = 2) -> tuple[np.ndarray, np.ndarray]:
    """Ground-truth labelled 3D points: ``(xyz [N,3] f32, label [N] int32)`` with labels indexing
    ``capture.label_names`` (0 background excluded), from every ``stride``-th pixel of the
    ``segm`` masks of ``frames`` (default all) back-projected with their depth."""
    from clipfields.geometry import unproject

    xs, ls = [], []
    for i in frames if frames is not None else capture.frame_ids:
        f = capture.read(i)
        sem = f.labels.get("semantic")
        if sem is None:
            raise ClipFieldsError(f"frame {i} has no ground-truth segmentation")
        mask = np.zeros(sem.shape, bool)
        mask[::stride, ::stride] = True
        pts, flat = unproject(f.depth, f.K, f.pose, mask=mask & (sem > 0))
        xs.append(pts)
        ls.append(sem.ravel()[flat].astype(np.int32))
    return np.concatenate(xs), np.concatenate(ls)


def object_at(point, gt_xyz, gt_label, names, tree=None) -> tuple[str, float]:
    """Name of the nearest ground-truth-labelled point to ``point [3]`` and its distance (m)."""
    if tree is None:
        from scipy.spatial import cKDTree

        tree = cKDTree(gt_xyz)
    d, j = tree.query(np.asarray(point, np.float64).reshape(3))
    return names[int(gt_label[j])], float(d)


def heldout_scores(mem, capture, frames, run_vocab) -> dict:
    """Segment held-out frames and compare with ground truth on object pixels with depth.

    Returns:
        ``{"miou", "pixel_accuracy", "per_class_iou": {name: iou}, "frames": [...],
        "seconds_per_view"}``; classes are the run's vocabulary (names must be capture labels).
    """
    names = capture.label_names
    idx = {n: names.index(n) for n in run_vocab if n in names}
    if len(idx) != len(run_vocab):
        raise ClipFieldsError("the run's vocabulary is not the capture's label names")
    to_gt = np.array([idx[n] for n in run_vocab])
    inter = np.zeros(len(run_vocab))
    union = np.zeros(len(run_vocab))
    correct = total = 0
    secs = []
    segs = {}
    for i in frames:
        f = capture.read(i)
        t0 = time.perf_counter()
        seg = mem.segment(f.depth, f.pose, f.K)
        secs.append(time.perf_counter() - t0)
        segs[i] = (seg, f)
        gt = f.labels["semantic"]
        valid = (gt > 0) & (seg.labels >= 0)
        pred = np.where(seg.labels >= 0, to_gt[np.maximum(seg.labels, 0)], -1)
        for c, g in enumerate(to_gt):
            p, t = (pred == g) & valid, (gt == g) & valid
            inter[c] += (p & t).sum()
            union[c] += (p | t).sum()
        correct += int((pred == gt)[valid].sum())
        total += int(valid.sum())
    present = union > 0
    iou = np.where(present, inter / np.maximum(union, 1), np.nan)
    return {
        "miou": float(np.nanmean(iou)) if present.any() else float("nan"),
        "pixel_accuracy": correct / max(total, 1),
        "per_class_iou": {
            n: (None if np.isnan(v) else float(v)) for n, v in zip(run_vocab, iou, strict=True)
        },
        "frames": list(frames),
        "pixels": total,
        "seconds_per_view": float(np.median(secs)),
        "_segs": segs,
    }


# ----------------------------------------------------------------------------- the demo


def run_demo(config: DemoConfig, progress: bool = True, log=print) -> dict:
    """Run the demo (see the module docstring); returns the summary written to
    ``summary.json``."""
    from clipfields.dataset import BuildConfig, atomic_write_bytes, atomic_write_json, build_dataset
    from clipfields.io import open_capture
    from clipfields.memory import load
    from clipfields.render import (
        add_caption,
        heat_colors,
        render_points,
        save_png,
        segmentation_image,
    )
    from clipfields.sample_data import get_sample_scene
    from clipfields.train import TrainConfig, train

    scene = get_sample_scene(SCENE, log=log)  # local copy, else a verified download
    out = Path(config.out_dir)
    rerun = (out / "run" / "config.json").exists()
    if rerun:  # only a folder an earlier demo wrote (it holds the demo's run)
        log(f"replacing the previous demo in {out}")
        shutil.rmtree(out / "run")
    out.mkdir(parents=True, exist_ok=True)
    t_all = time.perf_counter()
    summary: dict = {"scene": str(scene), "label_frames": LABEL_FRAMES,
                     "heldout_frames": HELDOUT_FRAMES, "quick": config.quick}  # fmt: skip

    log(f"[1/5] labels from ground-truth frames {LABEL_FRAMES} of {scene.name}")
    bc = BuildConfig(labels="gt", label_frames=LABEL_FRAMES, clip=config.clip,
                     text_encoder=config.text_encoder)  # fmt: skip
    t0 = time.perf_counter()
    ds = build_dataset(scene, out / "dataset", bc, progress=progress, overwrite=rerun)
    summary["dataset"] = {k: ds.summary[k] for k in ("points", "labels", "scene_points")}
    summary["dataset"]["seconds"] = time.perf_counter() - t0
    from clipfields.dataset import load_dataset

    dset = load_dataset(out / "dataset")
    clip_dim = None if dset.view_embeddings is None else int(dset.view_embeddings.shape[1])
    text_dim = int(dset.text_embeddings.shape[1])

    steps = config.steps if config.steps is not None else (40 if config.quick else 150)
    minutes = None if config.quick else config.minutes
    fc = demo_field_config(clip_dim, text_dim)
    log(f"[2/5] training ({steps} steps" + (f", at most {minutes:g} min" if minutes else "") + ")")
    tc = TrainConfig(steps=steps, minutes=minutes, batch_size=2048, lr=1e-3, checkpoint_every=0)
    tr = train(out / "dataset", out / "run", tc, fc, progress=progress, dataset=dset)
    summary["training"] = {"steps": tr.step, "seconds": tr.seconds, "final_loss": tr.final_loss,
                           "train_accuracy": tr.train_accuracy, "finished": tr.finished,
                           "field": fc.to_dict()}  # fmt: skip

    mem = load(out / "run", progress=progress)
    cap = open_capture(scene, load_labels=True)
    log(f"[3/5] held-out segmentation of frames {HELDOUT_FRAMES}")
    hs = heldout_scores(mem, cap, HELDOUT_FRAMES, mem.vocabulary)
    segs = hs.pop("_segs")
    summary["heldout"] = hs
    log(f"      mIoU {hs['miou']:.3f}, pixel accuracy {hs['pixel_accuracy']:.3f} "
        f"({hs['seconds_per_view']:.2f} s per view)")  # fmt: skip
    for name, v in hs["per_class_iou"].items():
        log(f"      {name:32s} IoU {'n/a' if v is None else f'{v:.3f}'}")
    images = []
    seg0, f0 = segs[HELDOUT_FRAMES[0]]
    p = out / f"segment-frame{HELDOUT_FRAMES[0]:02d}.png"
    save_png(p, segmentation_image(seg0.labels, seg0.label_names, f0.rgb))
    images.append((f"held-out frame {HELDOUT_FRAMES[0]}: predicted labels", p.name))
    gt0 = np.where(f0.labels["semantic"] > 0, f0.labels["semantic"], -1)
    p = out / f"groundtruth-frame{HELDOUT_FRAMES[0]:02d}.png"
    save_png(p, segmentation_image(gt0, cap.label_names, f0.rgb))
    images.append((f"held-out frame {HELDOUT_FRAMES[0]}: ground truth", p.name))

    log("[4/5] natural-language queries")
    gxyz, glab = gt_label_cloud(cap)
    from scipy.spatial import cKDTree

    gtree = cKDTree(gxyz)
    answers = []
    for kind, text in config.queries:
        modes = ["semantic"] + (["visual"] if mem.has_visual else [])
        for mode in modes:
            res = mem.query(text, mode=mode, top_k=5)
            obj, dist = object_at(res.best, gxyz, glab, cap.label_names, gtree)
            a = {"kind": kind, "query": text, "mode": mode, "best": res.best.tolist(),
                 "score": res.score, "object": obj, "object_distance_m": dist}  # fmt: skip
            answers.append(a)
            x, y, z = res.best
            log(f"      [{kind}] {text!r} ({mode}): ({x:.3f}, {y:.3f}, {z:.3f}) m -> {obj} "
                f"({100 * dist:.1f} cm)")  # fmt: skip
            colors = heat_colors(res.scores, mem.rgb)
            img, _ = render_points(mem.xyz, colors, f0.pose, f0.K, f0.width, f0.height,
                                   point_size=1.2 * mem.point_spacing)  # fmt: skip
            from clipfields.render import draw_markers

            img = draw_markers(img, np.array([t["xyz"] for t in res.top_k]), f0.pose, f0.K)
            img = add_caption(img, f"{text} [{mode}] -> {obj}")
            slug = "".join(c if c.isalnum() else "-" for c in text.lower()).strip("-")[:40]
            p = out / f"query-{slug}-{mode}.png"
            save_png(p, img)
            a["image"] = p.name
            images.append((f"{text!r} ({mode}) -> {obj}", p.name))
    summary["queries"] = answers
    summary["seconds"] = time.perf_counter() - t_all

    log("[5/5] report")
    atomic_write_json(out / "summary.json", summary)
    atomic_write_bytes(out / "index.html", _html(summary, images).encode())
    summary["output"] = str(out)
    log(f"wrote the report to {out / 'index.html'} (output folder: {out})")
    return summary


def _html(s: dict, images) -> str:
    e = html.escape
    rows = "".join(
        f"<tr><td>{e(a['kind'])}</td><td>{e(a['query'])}</td><td>{e(a['mode'])}</td>"
        f"<td>({', '.join(f'{v:.3f}' for v in a['best'])})</td><td>{a['score']:.3f}</td>"
        f"<td><b>{e(a['object'])}</b></td><td>{100 * a['object_distance_m']:.1f} cm</td></tr>"
        for a in s["queries"]
    )
    ious = "".join(
        f"<tr><td>{e(k)}</td><td>{'n/a' if v is None else f'{v:.3f}'}</td></tr>"
        for k, v in s["heldout"]["per_class_iou"].items()
    )
    figs = "".join(
        f'<figure><img src="{e(src)}" width="480"><figcaption>{e(cap)}</figcaption></figure>'
        for cap, src in images
    )
    h = s["heldout"]
    t = s["training"]
    return f"""<!doctype html><html><head><meta charset="utf-8"><title>clipfields demo</title>
<style>body{{font-family:sans-serif;margin:2em;max-width:1100px}}table{{border-collapse:collapse}}
td,th{{border:1px solid #ccc;padding:4px 8px}}figure{{display:inline-block;margin:8px}}</style>
</head><body><h1>CLIP-Fields demo: APC shelf scene</h1>
<p>Scene {e(Path(s["scene"]).name)}; labels from ground-truth frames {s["label_frames"]};
{s["dataset"]["points"]} labelled points, {s["dataset"]["scene_points"]} scene points.
Training: {t["steps"]} steps in {t["seconds"]:.0f} s (final loss {t["final_loss"]:.3f}).</p>
<h2>Held-out segmentation (frames {h["frames"]})</h2>
<p>mIoU <b>{h["miou"]:.3f}</b>, pixel accuracy {h["pixel_accuracy"]:.3f} over {h["pixels"]}
object pixels with depth.</p><table><tr><th>object</th><th>IoU</th></tr>{ious}</table>
<h2>Queries</h2><p>"object" is the label of the nearest ground-truth-labelled 3D point.</p>
<table><tr><th>kind</th><th>query</th><th>mode</th><th>best point (m)</th><th>score</th>
<th>object</th><th>distance</th></tr>{rows}</table><h2>Images</h2>{figs}
<p>Total time {s["seconds"]:.0f} s.</p></body></html>
"""
