"""Reports of experiment results: summaries over seeds, markdown tables, matplotlib plots.

Each experiment writes to its report folder ``EXPERIMENT.json`` (config, every per-seed row,
the summary), ``EXPERIMENT.md`` (tables: mean +- sample standard deviation over seeds, n) and
``EXPERIMENT-*.png`` plots.
"""

from __future__ import annotations

from collections import defaultdict
from pathlib import Path

import numpy as np

from clipfields.files import atomic_write_bytes, atomic_write_json

METHOD_ORDER = ("field", "voxelmap", "reprojection", "fcn")


def _methods(rows) -> list[str]:
    present = {r["method"] for r in rows}
    return [m for m in METHOD_ORDER if m in present] + sorted(present - set(METHOD_ORDER))


def summarize(rows: list[dict], keys: tuple[str, ...], metric: str) -> dict:
    """``{(key values..., method): {"mean", "std", "n", "values"}}`` of ``metric`` over rows
    (seeds); ``std`` is the sample standard deviation (0 for one value); None values skipped."""
    groups: dict = defaultdict(list)
    for r in rows:
        groups[(*(r[k] for k in keys), r["method"])].append(r.get(metric))
    out = {}
    for g, vals in groups.items():
        v = np.array([x for x in vals if x is not None], dtype=np.float64)
        out[g] = {
            "mean": float(v.mean()) if v.size else None,
            "std": float(v.std(ddof=1)) if v.size > 1 else (0.0 if v.size else None),
            "n": int(v.size),
            "values": v.tolist(),
        }
    return out


def _cell(s) -> str:
    if s is None or s["mean"] is None:
        return "n/a"
    if s["n"] > 1:
        return f"{s['mean']:.3f} ± {s['std']:.3f}"
    return f"{s['mean']:.3f}"


def table(rows, keys: tuple[str, ...], metrics: tuple[str, ...], labels=None) -> str:
    """A markdown table: one row per key values, one column per (metric, method)."""
    methods = _methods(rows)
    sums = {m: summarize(rows, keys, m) for m in metrics}
    keyvals = sorted({tuple(r[k] for k in keys) for r in rows})
    labels = labels or {}
    head = [*keys] + [f"{labels.get(m, m)} {meth}" for m in metrics for meth in methods]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for kv in keyvals:
        cells = [str(x) for x in kv]
        for m in metrics:
            for meth in methods:
                cells.append(_cell(sums[m].get((*kv, meth))))
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def per_class_table(rows, class_names, metric="iou", keys=("k",)) -> str:
    """Per-class mean of a list metric (``iou`` or ``ap``) per key and method."""
    methods = _methods(rows)
    keyvals = sorted({tuple(r[k] for k in keys) for r in rows})
    head = [*keys, "method", *class_names]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for kv in keyvals:
        for meth in methods:
            sel = [r for r in rows if tuple(r[k] for k in keys) == kv and r["method"] == meth]
            if not sel:
                continue
            cols = []
            for c in range(len(class_names)):
                v = [r[metric][c] for r in sel if r[metric][c] is not None]
                cols.append(f"{np.mean(v):.3f}" if v else "n/a")
            lines.append("| " + " | ".join([*map(str, kv), meth, *cols]) + " |")
    return "\n".join(lines)


def _plot_lines(rows, x, metric, path, title, ylabel, by=None):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    panels = sorted({r[by] for r in rows}) if by else [None]
    fig, axes = plt.subplots(1, len(panels), figsize=(4.5 * len(panels), 3.6), squeeze=False)
    for ax, pv in zip(axes[0], panels, strict=True):
        sel = [r for r in rows if by is None or r[by] == pv]
        s = summarize(sel, (x,), metric)
        for meth in _methods(sel):
            pts = sorted((k[0], v) for k, v in s.items() if k[1] == meth and v["mean"] is not None)
            if not pts:
                continue
            xs = [p[0] for p in pts]
            ax.errorbar(
                xs,
                [p[1]["mean"] for p in pts],
                yerr=[p[1]["std"] for p in pts],
                marker="o",
                capsize=3,
                label=meth,
            )
        ax.set_xlabel(x)
        ax.set_ylabel(ylabel)
        ax.set_title(title if by is None else f"{title}, {by}={pv}")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _plot_bars(rows, class_names, path, title):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    methods = _methods(rows)
    fig, ax = plt.subplots(figsize=(8, 3.8))
    w = 0.8 / max(len(methods), 1)
    xs = np.arange(len(class_names) + 1)
    for j, meth in enumerate(methods):
        sel = [r for r in rows if r["method"] == meth]
        vals = []
        for c in range(len(class_names)):
            v = [r["iou"][c] for r in sel if r["iou"][c] is not None]
            vals.append(np.mean(v) if v else 0.0)
        vals.append(np.mean([r["miou"] for r in sel if r["miou"] is not None] or [0.0]))
        ax.bar(xs + j * w, vals, w, label=meth)
    ax.set_xticks(xs + w * (len(methods) - 1) / 2)
    ax.set_xticklabels([*(n[:14] for n in class_names), "mIoU"], rotation=20, fontsize=8)
    ax.set_ylabel("IoU")
    ax.set_title(title)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def markdown(result: dict) -> str:
    """The markdown report of one experiment result (see :func:`write_report`)."""
    name, rows = result["experiment"], result["rows"]
    classes = result["scene"]["classes"]
    cfg = result["config"]
    out = [
        f"## {name}",
        "",
        f"Scene `{Path(result['scene']['path']).name}`, classes {', '.join(classes)}; "
        f"{cfg['seeds']} seed(s){' (quick mode)' if cfg['quick'] else ''}; "
        f"{result['seconds']:.0f} s. Cells: mean ± sample std over seeds.",
        "",
    ]
    lab = {"miou": "mIoU", "map": "mAP", "pixel_accuracy": "pixacc"}
    if name == "fewshot":
        out += [table(rows, ("k",), ("miou", "map", "pixel_accuracy"), lab), ""]
        out += ["Per-class IoU (mean over seeds):", "", per_class_table(rows, classes), ""]
    elif name == "instance":
        ilab = {"instance_ap": "AP", "instance_ap50": "AP50", "instance_ap_agnostic": "AP-agn",
                "instance_ap_top_score": "AP(top)", "instance_ap50_top_score": "AP50(top)"}  # fmt: skip
        keys = ("instance_ap", "instance_ap_top_score", "instance_ap50", "instance_ap50_top_score",
                "instance_ap_agnostic")  # fmt: skip
        out += [
            table(rows, ("k",), keys, ilab),
            "",
            "COCO mask AP@[.5:.95] over the held-out views (one image per view), against the "
            "capture's instance masks (APC: one object per class, so this measures how well "
            "each object's mask is recovered as a whole, with COCO's strict IoU thresholds, not "
            "telling apart instances of one class). AP-agn ignores the class when matching. "
            "Methods without an instance head turn their label map into one mask per predicted "
            "object. AP, AP50, AP-agn rank every method's masks by its ranking confidence (the "
            "field: mean instance probability; the baselines: mean vote margin); AP(top) and "
            "AP50(top) rank label-map masks by their mean top class score instead (the "
            "baselines' mean vote fraction, near 1 everywhere); instance maps are ranked the "
            "same both ways.",
            "",
        ]
    elif name == "fcn":
        lab = dict(lab, instance_ap="instAP", instance_ap_top_score="instAP(top)")
        met = ("miou", "map", "pixel_accuracy", "instance_ap", "instance_ap_top_score")
        out += [table(rows, ("k",), met, lab), ""]
        out += ["Per-class IoU:", "", per_class_table(rows, classes), ""]
    elif name == "noise":
        out += [table(rows, ("k", "noise"), ("miou",), lab), ""]
    return "\n".join(out)


def write_report(result: dict, out_dir: str | Path) -> list[Path]:
    """Write ``NAME.json``, ``NAME.md`` and the plots of one experiment; returns the paths."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    name, rows, classes = result["experiment"], result["rows"], result["scene"]["classes"]
    paths = [out / f"{name}.json", out / f"{name}.md"]
    metrics = ("miou", "map", "pixel_accuracy", "instance_ap", "instance_ap_top_score")
    summ = {
        m: {" ".join(map(str, k)): v for k, v in summarize(rows, _keys(name), m).items()}
        for m in (*metrics, "instance_ap_agnostic")
    }
    atomic_write_json(paths[0], dict(result, summary=summ))
    atomic_write_bytes(paths[1], (markdown(result) + "\n").encode())
    if name == "fewshot":
        p = out / "fewshot-miou.png"
        _plot_lines(rows, "k", "miou", p, "few-shot segmentation", "mIoU")
        q = out / "fewshot-map.png"
        _plot_lines(rows, "k", "map", q, "few-shot segmentation", "mAP")
        paths += [p, q]
    elif name == "instance":
        p = out / "instance-ap.png"
        _plot_lines(rows, "k", "instance_ap", p, "instance masks", "AP@[.5:.95]")
        paths.append(p)
    elif name == "fcn":
        p = out / "fcn-iou.png"
        _plot_bars(rows, classes, p, "learning from the FCN (no ground truth)")
        paths.append(p)
    elif name == "noise":
        p = out / "noise-miou.png"
        _plot_lines(rows, "noise", "miou", p, "label noise", "mIoU", by="k")
        paths.append(p)
    return paths


def _keys(name: str) -> tuple[str, ...]:
    return ("k", "noise") if name == "noise" else ("k",)
