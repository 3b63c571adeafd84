"""Choosing the query table's settings, on calibration queries and validation frames only:
the found rule's ``near`` and ``margin`` and the prompt template (:func:`calibrate`,
:func:`calibrate_found`), and the field settings (:func:`select_field`).
"""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np

from clipfields.eval.apc import (
    heldout_scores,
)
from clipfields.eval.queries._methods import FIELD_CANDIDATES, build_dataset_for, train_run
from clipfields.eval.queries._scenes import Judge, Query, QueryScene, load_queries
from clipfields.eval.queries._score import answer_field
from clipfields.io import open_capture
from clipfields.memory import load
from clipfields.text import TEMPLATES


def _best_margin(d: np.ndarray, y: np.ndarray) -> dict:
    """The margin interval maximising recall - FPR of ``found = d >= margin``.

    With ``c_0 < ... < c_{n-1}`` the distinct values of ``d``, a margin in ``(c_{k-1}, c_k]``
    finds exactly the queries with ``d >= c_k``; consecutive intervals that are equally good
    are merged, the widest best run wins, and the margin is its middle (an open end is
    closed 0.05 beyond the last value).
    """
    c = np.unique(d)
    js = [float(np.mean(d[y] >= t)) - float(np.mean(d[~y] >= t)) for t in c] + [0.0]
    best = max(js)
    lo_edge = np.concatenate([[c[0] - 0.05], c])  # interval k is (lo_edge[k], hi_edge[k]]
    hi_edge = np.concatenate([c, [c[-1] + 0.05]])
    runs, k = [], 0
    while k < len(js):
        if js[k] == best:
            k2 = k
            while k2 + 1 < len(js) and js[k2 + 1] == best:
                k2 += 1
            runs.append((float(lo_edge[k]), float(hi_edge[k2]), k))
            k = k2 + 1
        else:
            k += 1
    lo, hi, k = max(runs, key=lambda r: r[1] - r[0])
    t = c[k] if k < len(c) else np.inf
    return {"j": best, "margin_low": lo, "margin_high": hi, "margin": (lo + hi) / 2,
            "recall": float(np.mean(d[y] >= t)), "fpr": float(np.mean(d[~y] >= t))}  # fmt: skip


def found_inputs(mem, queries: list[Query]) -> dict:
    """What the found rule sees for each query: ``r`` (best object relative score), ``cq``
    ``[n,R]`` text cosines to the reference names, ``close`` ``[R]`` each name's best cosine
    to a scene object's label, ``present`` ``[n] bool``."""
    objs, _ = mem.objects()
    labels = sorted({o.label_index for o in objs})
    E = mem.embed_text(list(mem.found_rule.names()))
    close = (E @ mem.label_embeddings[labels].T).max(axis=1)
    r, cq = [], []
    for q in queries:
        res = mem.query(q.text, top_k=1)
        sc = res.found_rule["score"]
        r.append(-9.0 if sc is None else sc)
        cq.append(E @ mem.query_embedding(q.text)[0])
    return {"r": np.array(r), "cq": np.array(cq), "close": close,
            "present": np.array([not q.absent for q in queries], bool)}  # fmt: skip


def calibrate_found(mem, queries: list[Query], nears=None) -> dict:
    """Choose the found rule's ``near`` and ``margin`` on ``queries`` (calibration split).

    For each ``near`` of the grid (0.30, 0.35, ..., 0.80) the best margin interval is found
    (:func:`_best_margin`); the ``near`` with the largest recall - FPR wins (ties: the widest
    margin interval, then the smaller ``near``). Returns the grid and the choice.
    """
    nears = nears if nears is not None else [round(x, 2) for x in np.arange(0.3, 0.81, 0.05)]
    x = found_inputs(mem, queries)
    y = x["present"]
    grid = []
    for near in nears:
        far = x["close"] < near
        c = np.where(far[None], x["cq"], -1.0).max(axis=1) if far.any() else np.full(len(y), -1.0)
        grid.append({"near": near, **_best_margin(x["r"] - c, y)})
    top = max(g["j"] for g in grid)
    choice = max((g for g in grid if g["j"] == top),
                 key=lambda g: (round(g["margin_high"] - g["margin_low"], 6), -g["near"]))  # fmt: skip
    return {"grid": grid, "near": choice["near"], "margin": choice["margin"], "j": top,
            "queries": len(queries), "present": int(y.sum()), "absent": int((~y).sum())}  # fmt: skip


def calibrate(scene: QueryScene, mem, log=print) -> dict:
    """``--calibrate``: for each prompt template, the field's hit rate on the present
    calibration queries and the found rule chosen for it (:func:`calibrate_found`); the template
    with the best hit rate wins (ties: the better recall - FPR, then the wider interval of
    equally good margins, i.e. the decision least sensitive to the margin, then the fewer
    prompts). Returns the chosen template and rule."""

    qs = load_queries(scene.queries, "calibration")
    cap = open_capture(scene.capture, scene.format, load_labels=True)
    judge = Judge(cap, scene.background, scene.hit_radius, scene.gt_stride)
    present = [q for q in qs if not q.absent]
    n_abs = len(qs) - len(present)
    log(f"calibration: {len(qs)} queries ({len(present)} present, {n_abs} absent) on "
        f"{scene.name}")  # fmt: skip
    per = {}
    keep = mem.prompt_template, mem.found_rule.near, mem.found_rule.margin
    for k, name in enumerate(TEMPLATES):
        mem.prompt_template = name
        hits = [judge.hit(answer_field(mem, q.text).point, q.expect)[0] for q in present]
        cal = calibrate_found(mem, qs)
        best = next(g for g in cal["grid"] if g["near"] == cal["near"])
        per[name] = {"hit_rate": float(np.mean(hits)), "order": k,
                     "prompts": len(TEMPLATES[name]),
                     "width": best["margin_high"] - best["margin_low"], **cal}  # fmt: skip
        log(f"  template {name:9s} hit rate {per[name]['hit_rate']:.2f}  found rule: near "
            f"{cal['near']:.2f}, margin {cal['margin']:+.3f} (best interval "
            f"({best['margin_low']:+.3f}, {best['margin_high']:+.3f}]) -> recall "
            f"{best['recall']:.2f}, FPR {best['fpr']:.2f}, recall-FPR {cal['j']:.3f}")  # fmt: skip
    mem.prompt_template, mem.found_rule.near, mem.found_rule.margin = keep
    name = max(per, key=lambda n: (round(per[n]["hit_rate"], 6), round(per[n]["j"], 6),
                                   round(per[n]["width"], 6), -per[n]["prompts"],
                                   -per[n]["order"]))  # fmt: skip
    c = per[name]
    log(f"chosen: template {name!r}, near {c['near']:.2f}, margin {c['margin']:+.3f}")
    log(f"  found-rule grid for {name!r} (near: best recall-FPR, its margin interval):")
    for g in c["grid"]:
        log(f"    near {g['near']:.2f}: {g['j']:.3f} for margins in ({g['margin_low']:+.3f}, "
            f"{g['margin_high']:+.3f}] (recall {g['recall']:.2f}, FPR {g['fpr']:.2f})")  # fmt: skip
    return {"templates": per, "template": name, "near": c["near"], "margin": c["margin"]}


def validation_frames(scene: QueryScene, capture) -> list[int]:
    if scene.validation_frames is not None:
        return list(scene.validation_frames)
    used = set(scene.label_frames) | set(scene.test_frames)
    return [i for i in capture.frame_ids if i not in used]


def select_field(scene: QueryScene, work: Path, log=print) -> list[dict]:
    """Train each of :data:`FIELD_CANDIDATES` and score it on the validation frames (mIoU and
    pixel accuracy over all pixels with depth, background included) and on the calibration
    queries (field hit rate on present ones)."""

    cap = open_capture(scene.capture, scene.format, load_labels=True)
    frames = validation_frames(scene, cap)
    ds = build_dataset_for(scene, work / "dataset")
    judge = Judge(cap, scene.background, scene.hit_radius, scene.gt_stride)
    queries = [q for q in load_queries(scene.queries, "calibration") if not q.absent]
    rows = []
    for name, st in FIELD_CANDIDATES.items():
        t0 = time.perf_counter()
        run = train_run(ds, work / f"run-{name}", st)
        secs = time.perf_counter() - t0
        mem = load(run, progress=False)
        hs = heldout_scores(mem, cap, frames, background=scene.background)
        hits = [judge.hit(answer_field(mem, q.text).point, q.expect)[0] for q in queries]
        row = {"candidate": name, **st, "validation_frames": frames, "miou": hs["miou"],
               "pixel_accuracy": hs["pixel_accuracy"],
               "calibration_hit_rate": float(np.mean(hits)), "train_seconds": secs}  # fmt: skip
        log(f"  {name:22s} validation mIoU {hs['miou']:.3f}  pixel acc "
            f"{hs['pixel_accuracy']:.3f}  calibration hits {row['calibration_hit_rate']:.2f}  "
            f"({secs:.0f} s training)")  # fmt: skip
        rows.append(row)
    best = max(rows, key=lambda r: (round(r["miou"], 3), r["calibration_hit_rate"],
                                    -r["train_seconds"]))  # fmt: skip
    log(f"chosen (highest validation mIoU to 3 decimals, then calibration hit rate, then the "
        f"faster): {best['candidate']}")  # fmt: skip
    for r in rows:
        r["chosen"] = r is best
    return rows
