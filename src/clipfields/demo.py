"""``clipfields demo``: the whole pipeline on the APC shelf sample scene, with a report.

1. **labels** from 3 ground-truth views (frames 0, 5, 10 of the 15; ``segm/`` masks, id 0 kept
   as the ``background`` class: the shelf) into a labelled point dataset (Sentence-BERT
   all-mpnet-base-v2; CLIP off unless ``clip`` names a local CLIP model: no weights can be
   downloaded here);
2. **training** a compact field (:func:`demo_field_config`, :data:`DEMO_TRAIN`);
3. **held-out segmentation**: frames 2, 7 and 12 segmented with the run's vocabulary and
   compared with their ground truth on *every pixel with depth*, background included:
   per-class IoU, mIoU and pixel accuracy;
4. **queries** (:data:`QUERIES`): literal, descriptive, functional and absent ones; every
   answer is printed: ``found``, the best object's label, the best point inside it, and the
   ground-truth object at that point (the nearest ground-truth-labelled 3D point of any frame,
   background included; :class:`clipfields.eval.queries.Judge`) with that distance, hit or miss
   (a hit: an absent query not found; a present one found, with its best point within 2 cm of
   the expected object);
5. **report**: heatmap PNGs rendered from a held-out camera, the held-out segmentation PNG, and
   ``index.html`` + ``summary.json`` in the output folder, named at the end.

How the settings were chosen (none on the demo's held-out frames 2, 7, 12 or its queries):
the field size and training (:data:`DEMO_TRAIN`) by ``python -m clipfields.eval.queries
--select``, which trains each candidate of :data:`clipfields.eval.queries.FIELD_CANDIDATES` on
the label frames and scores it on the *validation* frames (the 9 frames that are neither label
nor held-out frames) and on the calibration queries; the "found" rule by ``python -m
clipfields.eval.queries --calibrate`` on the calibration queries (:mod:`clipfields.objects`).
See docs/results.md.
"""

from __future__ import annotations

import html
import shutil
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from clipfields.dataset import BuildConfig, build_dataset, load_dataset
from clipfields.eval.apc import (
    DEMO_TRAIN,
    HELDOUT_FRAMES,
    LABEL_FRAMES,
    SCENE,
    demo_field_config,
    heldout_scores,
)
from clipfields.eval.queries import Judge
from clipfields.files import atomic_write_bytes, atomic_write_json
from clipfields.io import open_capture
from clipfields.memory import load
from clipfields.render import (
    add_caption,
    draw_markers,
    heat_colors,
    render_points,
    save_png,
    segmentation_image,
)
from clipfields.runs import RunFolder
from clipfields.sample_data import get_sample_scene
from clipfields.train import TrainConfig, train

#: (kind, text, expected object or None for absent); all are test queries of the query table.
QUERIES = [
    ("literal", "tissue box", "kleenex_tissue_box"),
    ("descriptive", "a book with a bunny on the cover", "i_am_a_bunny_book"),
    ("functional", "something to blow my nose", "kleenex_tissue_box"),
    ("descriptive", "a book of jokes", "laugh_out_loud_joke_book"),
    ("functional", "fuzzy wires for a craft project", "creativity_chenille_stems"),
    ("absent", "a red bicycle", None),
]


@dataclass
class DemoConfig:
    """Demo settings.

    Attributes:
        out_dir: output folder (created; must not already hold a demo run).
        quick: 40 training steps unless ``steps`` is given (a smoke test).
        steps: training steps (None: :data:`DEMO_TRAIN`'s, 40 with ``quick``); training
            stops at the first of ``steps`` and ``minutes`` reached.
        minutes: training time budget, minutes (ignored with ``quick``).
        clip: ``"none"`` or a local CLIP model folder.
        text_encoder: ``mpnet`` (the paper's) or ``minilm``.
        queries: ``(kind, text, expected label or None)`` triples.
    """

    out_dir: Path
    quick: bool = False
    steps: int | None = None
    minutes: float | None = 6.0
    clip: str = "none"
    text_encoder: str = "mpnet"
    queries: list = field(default_factory=lambda: list(QUERIES))


# ----------------------------------------------------------------------------- the demo


def run_demo(config: DemoConfig, progress: bool = True, log=print) -> dict:
    """Run the demo (see the module docstring); returns the summary written to
    ``summary.json``."""

    scene = get_sample_scene(SCENE, log=log)  # local copy, else a verified download
    out = Path(config.out_dir)
    rerun = RunFolder(out / "run").config.exists()
    if rerun:  # only a folder an earlier demo wrote (it holds the demo's run)
        log(f"replacing the previous demo in {out}")
        shutil.rmtree(out / "run")
    out.mkdir(parents=True, exist_ok=True)
    t_all = time.perf_counter()
    summary: dict = {"scene": str(scene), "label_frames": LABEL_FRAMES,
                     "heldout_frames": HELDOUT_FRAMES, "quick": config.quick,
                     "settings": "field and training chosen by `python -m clipfields.eval.queries "
                     "--select` on the validation frames and calibration queries; the found rule "
                     "by `python -m clipfields.eval.queries --calibrate` on the calibration "
                     "queries; none on the held-out frames "
                     "or the demo's queries"}  # fmt: skip

    log(f"[1/5] labels from ground-truth frames {LABEL_FRAMES} of {scene.name} (id 0 as "
        "'background')")  # fmt: skip
    # a shelf bin: a table-top query resolution (5 mm), not the room-scale default
    bc = BuildConfig(labels="gt", label_frames=LABEL_FRAMES, clip=config.clip,
                     text_encoder=config.text_encoder, background="background",
                     voxel_size=0.005)  # fmt: skip
    t0 = time.perf_counter()
    ds = build_dataset(scene, out / "dataset", bc, progress=progress, overwrite=rerun)
    summary["dataset"] = {k: ds.summary[k] for k in ("points", "labels", "scene_points")}
    summary["dataset"]["seconds"] = time.perf_counter() - t0

    dset = load_dataset(out / "dataset")
    clip_dim = None if dset.view_embeddings is None else int(dset.view_embeddings.shape[1])
    text_dim = int(dset.text_embeddings.shape[1])

    default_steps = 40 if config.quick else DEMO_TRAIN["steps"]
    steps = config.steps if config.steps is not None else default_steps
    minutes = None if config.quick else config.minutes
    fc = demo_field_config(clip_dim, text_dim)
    log(f"[2/5] training ({steps} steps, lr {DEMO_TRAIN['lr']:g}"
        + (f", at most {minutes:g} min" if minutes else "") + ")")  # fmt: skip
    tc = TrainConfig(steps=steps, minutes=minutes, batch_size=DEMO_TRAIN["batch"],
                     lr=DEMO_TRAIN["lr"], checkpoint_every=0, stop="steps")  # fmt: skip
    tr = train(out / "dataset", out / "run", tc, fc, progress=progress, dataset=dset)
    summary["training"] = {"steps": tr.step, "seconds": tr.seconds, "final_loss": tr.final_loss,
                           "train_accuracy": tr.train_accuracy, "finished": tr.finished,
                           "lr": DEMO_TRAIN["lr"], "field": fc.to_dict()}  # fmt: skip

    mem = load(out / "run", progress=progress)
    cap = open_capture(scene, load_labels=True)
    log(f"[3/5] held-out segmentation of frames {HELDOUT_FRAMES} (every pixel with depth, "
        "background included)")  # fmt: skip
    hs = heldout_scores(mem, cap, HELDOUT_FRAMES)
    segs = hs.pop("_segs")
    summary["heldout"] = hs
    log(f"      mIoU {hs['miou']:.3f}, pixel accuracy {hs['pixel_accuracy']:.3f} over "
        f"{hs['pixels']} pixels ({hs['seconds_per_view']:.2f} s per view)")  # fmt: skip
    for name, v in hs["per_class_iou"].items():
        log(f"      {name:32s} IoU {'n/a' if v is None else f'{v:.3f}'}")
    images = []
    seg0, f0 = segs[HELDOUT_FRAMES[0]]
    p = out / f"segment-frame{HELDOUT_FRAMES[0]:02d}.png"
    save_png(p, segmentation_image(seg0.labels, seg0.label_names, f0.rgb))
    images.append((f"held-out frame {HELDOUT_FRAMES[0]}: predicted labels", p.name))
    gt_names = ["background", *cap.label_names[1:]]
    gt0 = np.where(f0.depth > 0, f0.labels["semantic"], -1)
    p = out / f"groundtruth-frame{HELDOUT_FRAMES[0]:02d}.png"
    save_png(p, segmentation_image(gt0, gt_names, f0.rgb))
    images.append((f"held-out frame {HELDOUT_FRAMES[0]}: ground truth", p.name))

    log("[4/5] natural-language queries")
    judge = Judge(cap, "background", radius=0.02, stride=2)
    answers = []
    for kind, text, expect in config.queries:
        modes = ["semantic"] + (["visual"] if mem.has_visual else [])
        for mode in modes:
            res = mem.query(text, mode=mode, top_k=5)
            at, dist = judge.object_at(res.best)
            label = res.object.label if res.object is not None else None
            # right = says "not here" for an absent thing; for a present one, says it is
            # there and points at it (a located answer the memory calls "not found" is a miss:
            # a robot would not act on it)
            located = None if expect is None else bool(judge.hit(res.best, [expect])[0])
            hit = (not res.found) if expect is None else (located and bool(res.found))
            a = {"kind": kind, "query": text, "mode": mode, "expect": expect or "absent",
                 "found": res.found, "found_rule": res.found_rule, "object": label,
                 "objects": [o["label"] for o in res.objects], "best": res.best.tolist(),
                 "score": res.score, "ground_truth_at_best": at, "distance_m": dist,
                 "located": located, "hit": bool(hit)}  # fmt: skip
            answers.append(a)
            x, y, z = res.best
            verdict = "HIT" if hit else ("MISS (located, but not found)" if located else "MISS")
            log(f"      [{kind}] {text!r} ({mode}): found={res.found}, object {label}, best "
                f"({x:.3f}, {y:.3f}, {z:.3f}) m on {at} ({100 * dist:.1f} cm); expected "
                f"{expect or 'absent'}: {verdict}")  # fmt: skip
            colors = heat_colors(res.scores, mem.rgb)
            img, _ = render_points(mem.xyz, colors, f0.pose, f0.K, f0.width, f0.height,
                                   point_size=1.2 * mem.point_spacing)  # fmt: skip
            img = draw_markers(img, np.array([t["xyz"] for t in res.top_k]), f0.pose, f0.K)
            shown = label if res.found else "not found"
            img = add_caption(img, f"{text} [{mode}] -> {shown}")
            slug = "".join(c if c.isalnum() else "-" for c in text.lower()).strip("-")[:40]
            p = out / f"query-{slug}-{mode}.png"
            save_png(p, img)
            a["image"] = p.name
            images.append((f"{text!r} ({mode}) -> {shown} ({'hit' if hit else 'miss'})", p.name))
    summary["queries"] = answers
    summary["query_hits"] = sum(a["hit"] for a in answers)
    log(f"      {summary['query_hits']} of {len(answers)} answers right")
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
        f"<td>{'yes' if a['found'] else 'no'}</td><td>{e(str(a['object']))}</td>"
        f"<td>({', '.join(f'{v:.3f}' for v in a['best'])})</td><td>{a['score']:.3f}</td>"
        f"<td>{e(a['ground_truth_at_best'])}</td><td>{100 * a['distance_m']:.1f} cm</td>"
        f"<td>{e(a['expect'])}</td><td><b>{'hit' if a['hit'] else 'miss'}</b></td></tr>"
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
<p>Scene {e(Path(s["scene"]).name)}; labels from ground-truth frames {s["label_frames"]}
(the shelf as "background"); {s["dataset"]["points"]} labelled points,
{s["dataset"]["scene_points"]} scene points. Training: {t["steps"]} steps in
{t["seconds"]:.0f} s (final loss {t["final_loss"]:.3f}).</p>
<p>Settings: {e(s["settings"])}.</p>
<h2>Held-out segmentation (frames {h["frames"]})</h2>
<p>mIoU <b>{h["miou"]:.3f}</b>, pixel accuracy {h["pixel_accuracy"]:.3f} over all
{h["pixels"]} pixels with depth, background included.</p>
<table><tr><th>class</th><th>IoU</th></tr>{ious}</table>
<h2>Queries ({s["query_hits"]} of {len(s["queries"])} right)</h2>
<p>"object" is the best object's label; "at best point" the ground-truth label of the nearest
ground-truth-labelled 3D point (any frame, background included). A present query is a hit when
it is found and that label is the expected one within 2 cm; an absent one when it is not
found.</p>
<table><tr><th>kind</th><th>query</th><th>mode</th><th>found</th><th>object</th>
<th>best point (m)</th><th>score</th><th>at best point</th><th>distance</th><th>expected</th>
<th>result</th></tr>{rows}</table><h2>Images</h2>{figs}
<p>Total time {s["seconds"]:.0f} s.</p></body></html>
"""
