"""The query table's scoring harness: every method answers every query and each answer is
judged (:func:`evaluate`), then summarised as hit rates per query kind and ``found`` recall /
false-positive rate (:func:`summarise`) and printed (:func:`table`).
"""

from __future__ import annotations

import numpy as np

from clipfields.eval.queries._methods import Answer, Baselines
from clipfields.eval.queries._scenes import KINDS, METHOD_NAMES, Judge, Query, QueryScene
from clipfields.io import open_capture


def answer_field(mem, text: str) -> Answer:
    r = mem.query(text, top_k=5)
    return Answer(r.object.label if r.object is not None else None, r.best, r.found,
                  r.found_rule, {"objects": [o["label"] for o in r.objects]})  # fmt: skip


def evaluate(scene: QueryScene, mem, queries: list[Query], capture=None, judge=None,
             baselines: Baselines | None = None, methods=METHOD_NAMES) -> list[dict]:  # fmt: skip
    """Answer ``queries`` with each method and judge them; one JSON-able row per query."""

    cap = capture or open_capture(scene.capture, scene.format, load_labels=True)
    judge = judge or Judge(cap, scene.background, scene.hit_radius, scene.gt_stride)
    if baselines is None and ("voxelmap" in methods or "reprojection" in methods):
        baselines = Baselines(scene, cap, mem)
    rows = []
    for q in queries:
        row = {"text": q.text, "kind": q.kind, "expect": list(q.expect) or "absent",
               "split": q.split}  # fmt: skip
        for m in ("field", "voxelmap"):
            if m not in methods:
                continue
            a = answer_field(mem, q.text) if m == "field" else baselines.voxelmap(q.text)
            r = {"label": a.label, "found": a.found, "evidence": a.evidence}
            if a.point is not None:
                r["best"] = [float(v) for v in a.point]
            if q.absent:
                r["hit"] = not a.found
            else:
                h, obj, d = judge.hit(a.point, q.expect)
                r.update(hit=bool(h), object=obj, distance_m=d)
            row[m] = r | a.extra
        if "reprojection" in methods and not q.absent:
            views = baselines.reprojection(q.text, q.expect)
            row["reprojection"] = {"views": views, "hits": sum(v["hit"] for v in views)}
        rows.append(row)
    return rows


def summarise(rows: list[dict]) -> dict:
    """Hit rates per kind and method, and ``found`` recall / false-positive rate."""
    out: dict = {"kinds": {}, "found": {}}
    for kind in KINDS:
        rs = [r for r in rows if r["kind"] == kind]
        if not rs:
            continue
        k = {"n": len(rs)}
        for m in ("field", "voxelmap"):
            if all(m in r for r in rs):
                k[m] = float(np.mean([r[m]["hit"] for r in rs]))
                if kind != "absent":
                    k[m + "_hit_found"] = float(np.mean([r[m]["hit"] and r[m]["found"]
                                                         for r in rs]))  # fmt: skip
        if kind != "absent" and all("reprojection" in r for r in rs):
            v = [x["hit"] for r in rs for x in r["reprojection"]["views"]]
            k["reprojection"] = float(np.mean(v)) if v else None
            k["reprojection_views"] = len(v)
        out["kinds"][kind] = k
    for m in ("field", "voxelmap"):
        pres = [r[m]["found"] for r in rows if r["kind"] != "absent" and m in r]
        absn = [r[m]["found"] for r in rows if r["kind"] == "absent" and m in r]
        out["found"][m] = {
            "recall": float(np.mean(pres)) if pres else None,
            "false_positive_rate": float(np.mean(absn)) if absn else None,
            "present": len(pres),
            "absent": len(absn),
        }
    pres = [r for r in rows if r["kind"] != "absent"]
    for m in ("field", "voxelmap"):
        if pres and all(m in r for r in pres):
            out.setdefault("present", {})[m] = float(np.mean([r[m]["hit"] for r in pres]))
    v = [x["hit"] for r in pres if "reprojection" in r for x in r["reprojection"]["views"]]
    if v:
        out.setdefault("present", {})["reprojection"] = float(np.mean(v))
    return out


def _pct(x) -> str:
    return "n/a" if x is None else f"{x:.2f}"


def table(rows: list[dict], summary: dict | None = None) -> str:
    """The markdown query table (per kind) and the per-query listing."""
    s = summary or summarise(rows)
    lines = [
        "| kind | queries | field hit | field hit & found | voxel map hit | "
        "reprojection hit (2D, views) |",
        "|---|---|---|---|---|---|",
    ]
    for kind, k in s["kinds"].items():
        rp = (
            "n/a"
            if kind == "absent"
            else f"{_pct(k.get('reprojection'))} ({k.get('reprojection_views', 0)})"
        )
        hf = "n/a" if kind == "absent" else _pct(k.get("field_hit_found"))
        lines.append(f"| {kind} | {k['n']} | {_pct(k.get('field'))} | {hf} | "
                     f"{_pct(k.get('voxelmap'))} | {rp} |")  # fmt: skip
    lines += ["", "Absent rows: the hit is `found: false`. `found` over all queries of the list:", "",
              "| method | recall (present found) | false-positive rate (absent found) |",
              "|---|---|---|"]  # fmt: skip
    for m, f in s["found"].items():
        if f["present"] or f["absent"]:
            lines.append(f"| {m} | {_pct(f['recall'])} ({f['present']}) | "
                         f"{_pct(f['false_positive_rate'])} ({f['absent']}) |")  # fmt: skip
    lines += ["", "| query | kind | expect | field: object, hit, found | voxel map: label, hit, "
              "found | reprojection hits |", "|---|---|---|---|---|---|"]  # fmt: skip
    for r in rows:
        exp = r["expect"] if isinstance(r["expect"], str) else "/".join(r["expect"])
        cells = []
        for m in ("field", "voxelmap"):
            a = r.get(m)
            if a is None:
                cells.append("n/a")
                continue
            what = a.get("object") if r["kind"] != "absent" else a.get("label")
            cells.append(f"{what}, {'hit' if a['hit'] else 'miss'}, "
                         f"{'found' if a['found'] else 'not found'}")  # fmt: skip
        rp = r.get("reprojection")
        rps = "n/a" if rp is None else f"{rp['hits']}/{len(rp['views'])}"
        lines.append(f"| {r['text']} | {r['kind']} | {exp} | {cells[0]} | {cells[1]} | {rps} |")
    return "\n".join(lines)
