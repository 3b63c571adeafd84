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
from clipfields.eval.queries._methods import FIELD_CANDIDATES, build_dataset_for, field_memory
from clipfields.eval.queries._scenes import Judge, Query, QueryScene, load_queries
from clipfields.eval.queries._score import answer_field
from clipfields.io import open_capture
from clipfields.objects import reference_near
from clipfields.text import TEMPLATES


def _best_margin(d: np.ndarray, y: np.ndarray) -> dict:
    """The margin interval maximising recall - FPR of ``found = d >= margin``.

    With ``c_0 < ... < c_{n-1}`` the distinct values of ``d``, a margin in ``(c_{k-1}, c_k]``
    finds exactly the queries with ``d >= c_k``; consecutive intervals that are equally good
    are merged, the widest best run wins, and the margin is its middle (an open end is
    closed 0.05 beyond the last value).
    """
    m = _best_joint_margin([d], [y])
    return m | {"recall": m["scenes"][0]["recall"], "fpr": m["scenes"][0]["fpr"]}


def _best_joint_margin(ds: list[np.ndarray], ys: list[np.ndarray]) -> dict:
    """The margin interval that is best over several scenes at once: ``found = d_s >= margin``
    in scene ``s``; the best margin maximises the smallest recall - FPR of the scenes (ties: the
    larger mean over the scenes); runs of equally good intervals are merged as in
    :func:`_best_margin` and the widest run's middle is the margin."""
    c = np.unique(np.concatenate([np.asarray(d, np.float64) for d in ds]))

    def rates(t):
        return [(float(np.mean(d[y] >= t)) if y.any() else 1.0,
                 float(np.mean(d[~y] >= t)) if (~y).any() else 0.0)
                for d, y in zip(ds, ys, strict=True)]  # fmt: skip

    def score(t):
        js = [r - f for r, f in rates(t)]
        return (round(min(js), 9), round(float(np.mean(js)), 9))

    ts = list(c) + [np.inf]
    sc = [score(t) for t in ts]
    best = max(sc)
    lo_edge = np.concatenate([[c[0] - 0.05], c])  # interval k is (lo_edge[k], hi_edge[k]]
    hi_edge = np.concatenate([c, [c[-1] + 0.05]])
    runs, k = [], 0
    while k < len(sc):
        if sc[k] == best:
            k2 = k
            while k2 + 1 < len(sc) and sc[k2 + 1] == best:
                k2 += 1
            runs.append((float(lo_edge[k]), float(hi_edge[k2]), k))
            k = k2 + 1
        else:
            k += 1
    lo, hi, k = max(runs, key=lambda r: r[1] - r[0])
    per = [{"recall": r, "fpr": f} for r, f in rates(ts[k])]
    return {"j": best[0], "j_mean": best[1], "margin_low": lo, "margin_high": hi,
            "margin": (lo + hi) / 2, "scenes": per}  # fmt: skip


def found_inputs(mem, queries: list[Query]) -> dict:
    """What the found rule sees for each query: ``r`` (best object relative score), ``cq``
    ``[n,R]`` text cosines to the reference names, ``close`` ``[R]`` each name's best cosine
    to a label of the run's vocabulary (``inf`` for a name that is a label), ``present``
    ``[n] bool``."""
    names = list(mem.found_rule.names())
    E = mem.embed_kept(names)
    close = (E @ mem.label_embeddings.T).max(axis=1)
    close[reference_near(E, mem.label_embeddings[:0], names, mem.vocabulary, 2.0)] = np.inf
    r, cq = [], []
    for q in queries:
        res = mem.query(q.text, top_k=1)
        sc = res.found_rule["score"]
        r.append(-9.0 if sc is None else sc)
        cq.append(E @ mem.query_embedding(q.text)[0])
    return {"r": np.array(r), "cq": np.array(cq), "close": close,
            "present": np.array([not q.absent for q in queries], bool)}  # fmt: skip


NEAR_GRID = tuple(round(x, 2) for x in np.arange(0.3, 1.001, 0.05))


def calibrate_found(mem, queries: list[Query], nears=None) -> dict:
    """Choose the found rule's ``near`` and ``margin`` on ``queries`` (calibration split) of
    one scene: :func:`calibrate_found_joint` over that scene alone."""
    return calibrate_found_joint([found_inputs(mem, queries)], nears)


def calibrate_found_joint(inputs: list[dict], nears=None, names=None) -> dict:
    """Choose ONE ``near`` and ``margin`` for several scenes at once (each scene's
    :func:`found_inputs` on its calibration queries).

    For each ``near`` of the grid (:data:`NEAR_GRID`, 0.30 to 1.00) the best joint margin
    interval is found (:func:`_best_joint_margin`: the smallest per-scene recall - FPR is
    maximised, then the mean); the ``near`` with the best of these wins (ties: the widest
    margin interval, then the larger ``near``: references are excluded only as near-synonyms).
    Returns the grid (with each scene's recall and FPR) and the choice.
    """
    nears = list(nears) if nears is not None else list(NEAR_GRID)
    grid = []
    for near in nears:
        ds, ys = [], []
        for x in inputs:
            far = x["close"] < near
            c = (np.where(far[None], x["cq"], -1.0).max(axis=1) if far.any()
                 else np.full(len(x["r"]), -1.0))  # fmt: skip
            ds.append(x["r"] - c)
            ys.append(x["present"])
        m = _best_joint_margin(ds, ys)
        if names is not None:
            for s, n in zip(m["scenes"], names, strict=True):
                s["scene"] = n
        if len(inputs) == 1:
            m |= {"recall": m["scenes"][0]["recall"], "fpr": m["scenes"][0]["fpr"]}
        grid.append({"near": near, **m})
    top = max((g["j"], g["j_mean"]) for g in grid)
    choice = max((g for g in grid if (g["j"], g["j_mean"]) == top),
                 key=lambda g: (round(g["margin_high"] - g["margin_low"], 6), g["near"]))  # fmt: skip
    return {"grid": grid, "near": choice["near"], "margin": choice["margin"], "j": top[0],
            "scenes": choice["scenes"],
            "queries": [int(len(x["r"])) for x in inputs],
            "present": [int(x["present"].sum()) for x in inputs],
            "absent": [int((~x["present"]).sum()) for x in inputs]}  # fmt: skip


def calibrate(scene, mem, log=print, templates=None) -> dict:
    """``--calibrate``: for each prompt template, the field's hit rate on the present
    calibration queries and the found rule chosen for it (:func:`calibrate_found_joint`), over
    one scene (``scene``, ``mem``) or several (lists of both: one set of constants for all);
    the template with the best mean hit rate wins (ties: the better joint recall - FPR, then
    the wider interval of equally good margins, i.e. the decision least sensitive to the
    margin, then the fewer prompts); ``templates``: only these (default all of
    :data:`clipfields.text.TEMPLATES`). Returns the chosen template and rule, with each scene's
    recall and FPR under it."""

    scenes = list(scene) if isinstance(scene, list | tuple) else [scene]
    mems = list(mem) if isinstance(mem, list | tuple) else [mem]
    names = [s.name for s in scenes]
    qss, judges = [], []
    for sc in scenes:
        qs = load_queries(sc.queries, "calibration")
        cap = open_capture(sc.capture, sc.format, load_labels=True)
        judges.append(Judge(cap, sc.background, sc.hit_radius, sc.gt_stride))
        qss.append(qs)
        n_pres = sum(not q.absent for q in qs)
        log(f"calibration: {len(qs)} queries ({n_pres} present, {len(qs) - n_pres} absent) on "
            f"{sc.name}")  # fmt: skip
    per = {}
    keep = [(m.prompt_template, m.found_rule.near, m.found_rule.margin) for m in mems]
    for k, name in enumerate(templates or TEMPLATES):
        hit_rates, inputs = [], []
        for m, qs, judge in zip(mems, qss, judges, strict=True):
            m.prompt_template = name
            hits = [judge.hit(answer_field(m, q.text).point, q.expect)[0]
                    for q in qs if not q.absent]  # fmt: skip
            hit_rates.append(float(np.mean(hits)))
            inputs.append(found_inputs(m, qs))
        cal = calibrate_found_joint(inputs, names=names)
        best = next(g for g in cal["grid"] if g["near"] == cal["near"])
        per[name] = {"hit_rate": float(np.mean(hit_rates)), "hit_rates": hit_rates, "order": k,
                     "prompts": len(TEMPLATES[name]),
                     "width": best["margin_high"] - best["margin_low"], **cal}  # fmt: skip
        each = ", ".join(f"{n} hit rate {h:.2f} recall {s['recall']:.2f} FPR {s['fpr']:.2f}"
                         for n, h, s in zip(names, hit_rates, cal["scenes"], strict=True))  # fmt: skip
        log(f"  template {name:9s} near {cal['near']:.2f}, margin {cal['margin']:+.3f} (best "
            f"interval ({best['margin_low']:+.3f}, {best['margin_high']:+.3f}]) -> {each}; "
            f"min recall-FPR {cal['j']:.3f}")  # fmt: skip
    for m, (t, near, margin) in zip(mems, keep, strict=True):
        m.prompt_template, m.found_rule.near, m.found_rule.margin = t, near, margin
    name = max(per, key=lambda n: (round(per[n]["hit_rate"], 6), round(per[n]["j"], 6),
                                   round(per[n]["width"], 6), -per[n]["prompts"],
                                   -per[n]["order"]))  # fmt: skip
    c = per[name]
    log(f"chosen: template {name!r}, near {c['near']:.2f}, margin {c['margin']:+.3f}")
    for n, h, s in zip(names, c["hit_rates"], c["scenes"], strict=True):
        log(f"  {n}: hit rate {h:.2f}, found recall {s['recall']:.2f}, FPR {s['fpr']:.2f}")
    log(f"  found-rule grid for {name!r} (near: smallest per-scene recall-FPR, its margin "
        "interval, each scene's recall/FPR):")  # fmt: skip
    for g in c["grid"]:
        each = " ".join(f"{n} {s['recall']:.2f}/{s['fpr']:.2f}"
                        for n, s in zip(names, g["scenes"], strict=True))  # fmt: skip
        log(f"    near {g['near']:.2f}: {g['j']:.3f} for margins in ({g['margin_low']:+.3f}, "
            f"{g['margin_high']:+.3f}] ({each})")  # fmt: skip
    return {"templates": per, "template": name, "near": c["near"], "margin": c["margin"],
            "scenes": dict(zip(names, c["scenes"], strict=True))}  # fmt: skip


def validation_frames(scene: QueryScene, capture) -> list[int]:
    if scene.validation_frames is not None:
        return list(scene.validation_frames)
    used = set(scene.label_frames) | set(scene.test_frames)
    return [i for i in capture.frame_ids if i not in used]


def select_field(scene: QueryScene, work: Path, log=print, keep: bool = False) -> list[dict]:
    """Train each of :data:`FIELD_CANDIDATES` and score it on the validation frames (mIoU and
    pixel accuracy over all pixels with depth, background included) and on the calibration
    queries (field hit rate on present ones). The dataset is built into ``work``; the fields
    stay in memory, or with ``keep`` their runs go to ``work / "run-<candidate>"``."""

    cap = open_capture(scene.capture, scene.format, load_labels=True)
    frames = validation_frames(scene, cap)
    ds = build_dataset_for(scene, work / "dataset")
    judge = Judge(cap, scene.background, scene.hit_radius, scene.gt_stride)
    queries = [q for q in load_queries(scene.queries, "calibration") if not q.absent]
    rows = []
    for name, st in FIELD_CANDIDATES.items():
        t0 = time.perf_counter()
        mem = field_memory(ds, st, work / f"run-{name}" if keep else None)
        secs = time.perf_counter() - t0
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
