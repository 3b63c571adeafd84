"""``python -m experiments.found_rule``: can any text-only "not here" rule reach issue 25's
target (found recall >= 0.9 and false-positive rate <= 0.1 on both the APC shelf's and the
apartment's *test* queries, with one pair of constants)?

The shipped rule (:class:`clipfields.objects.FoundRule`) compares two text cosines: ``r``, the
query's cosine to the label of the best object, and ``c``, its best cosine to a reference name
that is not near a label of the scene. With objects ranked by their label's cosine to the query
(the semantic mode's ranking), ``r`` is the query's best cosine to a non-structure label of the
vocabulary as long as the grouping keeps one object per label, so the whole decision can be
computed from text embeddings alone, without training a field: this script does that (its
shipped-rule numbers equal the ones ``python -m clipfields.eval.queries --calibrate`` printed on
trained fields, docs/results.md). It evaluates rule families around the shipped one:

- ``shipped``: ``r - c >= margin``, ``c`` the best reference not near (cosine >= ``near``) a label;
- ``kth``: ``c`` the k-th best such reference (k = 2, 3, 5): one odd reference no longer decides;
- ``z``: ``(r - c)`` divided by the spread of the query's 20 best reference cosines (descriptive
  queries have compressed cosines);
- ``soft``: every reference competes, discounted by ``beta`` times its cosine to the scene's
  nearest label (no hard ``near`` cut);
- ``contain``: ``shipped``, and a reference whose words all occur in one label (``book`` in
  "laugh out loud joke book") counts as near;

each with every prompt template. For each family and template the constants are chosen as the
shipped ones are (the margin interval maximising the smallest per-scene recall - FPR over the
*calibration* queries of APC, the apartment and homes 1-3, then the best ``near``/parameter),
and reported on the test queries (APC, apartment, homes 4-7). Then an **oracle**: whether any
constants of the family, chosen on the test queries themselves, meet the target on APC and the
apartment; this says whether the target is reachable by tuning at all. Needs the mpnet text
model (installed with ``make setup``); the apartment and homes are generated
(:mod:`benchmarks.apartment`, no capture written). Prints a table; ``--json PATH`` writes it.
"""

from __future__ import annotations

import argparse
import itertools
import json
import sys
from pathlib import Path

import numpy as np

from benchmarks.apartment import (
    APARTMENT_CLASSES,
    CALIBRATION_LAYOUTS,
    TEST_LAYOUTS,
    build_apartment,
    home_queries,
)
from clipfields.errors import ClipFieldsError
from clipfields.eval.apc import LABEL_FRAMES, SCENE
from clipfields.eval.queries._tune import _best_joint_margin
from clipfields.io import open_capture
from clipfields.objects import FOUND_NEAR, REFERENCE_NAMES, is_structure
from clipfields.paths import sample_scene
from clipfields.text import TEMPLATES, normalize_text

DATA = Path(__file__).resolve().parents[1] / "src" / "clipfields" / "data"  # the query files
TARGET_RECALL, TARGET_FPR = 0.9, 0.1


def scenes() -> dict[str, tuple[list[str], list[dict]]]:
    """``{scene: (vocabulary, queries)}``: APC (the labels of its label frames), the apartment
    (layout 0) and the generated homes, each with its query list (``split`` kept)."""
    cap = open_capture(sample_scene(SCENE), None, load_labels=True)
    ids = set()
    for i in LABEL_FRAMES:
        ids |= set(np.unique(cap.read(i).labels["semantic"]).tolist())
    out = {
        "apc": ([cap.label_names[i] for i in sorted(ids)],
                json.loads((DATA / "queries-apc-shelf-scene-0000.json").read_text())["queries"]),
        "apartment": (APARTMENT_CLASSES[1:],
                      json.loads((DATA / "queries-apartment.json").read_text())["queries"]),
    }  # fmt: skip
    for k in (*CALIBRATION_LAYOUTS, *TEST_LAYOUTS):
        apt = build_apartment(k)
        out[f"home{k}"] = (["wall", "floor", "ceiling", *apt.object_classes], home_queries(apt))
    return out


class Texts:
    """Every text embedded once (mpnet, unit rows)."""

    def __init__(self, texts):
        from clipfields.encoders import TextEncoder

        self.names = sorted(set(texts))
        e = TextEncoder("mpnet").encode(self.names)
        self.E = e / np.linalg.norm(e, axis=1, keepdims=True)
        self.row = {t: i for i, t in enumerate(self.names)}

    def __call__(self, texts) -> np.ndarray:
        return self.E[[self.row[t] for t in texts]]


def prompts(text: str, template: str) -> list[str]:
    return [t.replace("{}", normalize_text(text)) for t in TEMPLATES[template]]


def inputs(sc, texts: Texts, template: str) -> dict:
    """What a rule sees per scene and split: ``r [n]``, ``cq [n,R]`` (cosines to the reference
    names), ``close [R]`` (each reference's best cosine to a label; inf: a label itself),
    ``contained [R]``, ``present [n]``."""
    refs = list(REFERENCE_NAMES)
    ER = texts(refs)
    out = {}
    for name, (vocab, queries) in sc.items():
        V = list(dict.fromkeys([normalize_text(v) for v in vocab] + ["background"]))
        objects = [v for v in V if not is_structure(v) and v != "background"]
        close = (ER @ texts(V).T).max(axis=1)
        close[[r in set(V) for r in refs]] = np.inf
        words = [set(v.split()) for v in V]
        contained = np.array([any(set(r.split()) <= w for w in words) for r in refs])
        for split in ("calibration", "test"):
            qs = [q for q in queries if q["split"] == split]
            if not qs:
                continue
            Q = np.stack([texts(prompts(q["text"], template)).mean(axis=0) for q in qs])
            Q /= np.linalg.norm(Q, axis=1, keepdims=True)
            out[name, split] = {"r": (Q @ texts(objects).T).max(axis=1), "cq": Q @ ER.T,
                                "close": close, "contained": contained,
                                "present": np.array([q["expect"] != "absent" for q in qs])}  # fmt: skip
    return out


def score(x: dict, family: str, p: float) -> np.ndarray:
    """``[n]`` the value ``found = value >= margin`` thresholds, for ``family`` with parameter
    ``p`` (``near`` for shipped/kth/z/contain; ``beta`` for soft; k is in the family name)."""
    if family == "soft":
        close = np.where(np.isinf(x["close"]), np.nan, x["close"])
        pen = np.where(np.isnan(close)[None], -9.0, x["cq"] - p * np.nan_to_num(close)[None])
        return x["r"] - pen.max(axis=1)
    far = x["close"] < p
    if family == "contain":
        far &= ~x["contained"]
    cq = np.sort(np.where(far[None], x["cq"], -1.0), axis=1)[:, ::-1]
    k = int(family[3:]) if family.startswith("kth") else 1
    d = x["r"] - cq[:, k - 1]
    if family == "z":
        d = d / np.maximum(cq[:, :20].std(axis=1), 1e-6)
    return d


FAMILIES = {
    "shipped": np.round(np.arange(0.30, 1.051, 0.05), 2),
    "kth2": np.round(np.arange(0.30, 1.051, 0.05), 2),
    "kth3": np.round(np.arange(0.30, 1.051, 0.05), 2),
    "kth5": np.round(np.arange(0.30, 1.051, 0.05), 2),
    "z": np.round(np.arange(0.30, 1.051, 0.05), 2),
    "soft": np.round(np.arange(0.0, 1.01, 0.1), 2),
    "contain": np.round(np.arange(0.30, 1.051, 0.05), 2),
}


def rates(x, family, p, margin) -> tuple[float, float]:
    f = score(x, family, p) >= margin
    y = x["present"]
    return float(f[y].mean()), float(f[~y].mean())


def evaluate(data: dict, cal: list[str], test: list[str]) -> list[dict]:
    rows = []
    for (template, x), family in itertools.product(data.items(), FAMILIES):
        best = None
        for p in FAMILIES[family]:
            m = _best_joint_margin([score(x[s, "calibration"], family, p) for s in cal],
                                   [x[s, "calibration"]["present"] for s in cal])  # fmt: skip
            if best is None or (m["j"], m["j_mean"]) > (best[0]["j"], best[0]["j_mean"]):
                best = (m, p)
        m, p = best
        got = {s: rates(x[s, "test"], family, p, m["margin"]) for s in test}
        # the oracle: any constants at all (chosen on the test queries) meeting the target
        reach = 0
        for q in FAMILIES[family]:
            vals = np.unique(np.concatenate([score(x[s, "test"], family, q) for s in test[:2]]))
            for t in np.concatenate([vals, [np.inf]]):
                if all(r >= TARGET_RECALL and f <= TARGET_FPR
                       for r, f in (rates(x[s, "test"], family, q, t) for s in test[:2])):  # fmt: skip
                    reach += 1
        rows.append({"template": template, "family": family, "param": float(p),
                     "margin": float(m["margin"]), "calibration_j": float(m["j"]),
                     "test": {s: {"recall": r, "fpr": f} for s, (r, f) in got.items()},
                     "oracle_settings_meeting_target": reach})  # fmt: skip
    return rows


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(
        prog="python -m experiments.found_rule", description=__doc__.split("\n\n")[0]
    )
    ap.add_argument("--json", help="write the rows to this file too")
    args = ap.parse_args(argv)
    try:
        sc = scenes()
        texts = Texts(list(REFERENCE_NAMES)
                      + [normalize_text(v) for vocab, _ in sc.values() for v in vocab]
                      + ["background"]
                      + [p for _, qs in sc.values() for q in qs for t in TEMPLATES
                         for p in prompts(q["text"], t)])  # fmt: skip
    except ClipFieldsError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    data = {t: inputs(sc, texts, t) for t in TEMPLATES}
    cal = ["apc", "apartment", *(f"home{k}" for k in CALIBRATION_LAYOUTS)]
    test = ["apc", "apartment", *(f"home{k}" for k in TEST_LAYOUTS)]
    rows = evaluate(data, cal, test)
    print(f"text-only found rules: constants chosen on the calibration queries of {', '.join(cal)}"
          f"; test recall/FPR on {', '.join(test)}; oracle: settings of the family meeting recall"
          f" >= {TARGET_RECALL} and FPR <= {TARGET_FPR} on the apc and apartment test queries")  # fmt: skip
    print(
        "| template | family | param | margin | cal. min(recall-FPR) | "
        + " | ".join(test)
        + " | oracle |"
    )
    print("|" + "---|" * (6 + len(test)))
    for r in sorted(rows, key=lambda r: -r["calibration_j"]):
        cells = " | ".join(f"{r['test'][s]['recall']:.2f}/{r['test'][s]['fpr']:.2f}" for s in test)
        print(
            f"| {r['template']} | {r['family']} | {r['param']:g} | {r['margin']:+.3f} | "
            f"{r['calibration_j']:.3f} | {cells} | {r['oracle_settings_meeting_target']} |"
        )
    refs = list(REFERENCE_NAMES)
    for s in ("apc", "apartment"):  # the shipped rule's view of each test query
        x = data["plain"][s, "test"]
        far = x["close"] < FOUND_NEAR
        cq = np.where(far[None], x["cq"], -1.0)
        d = x["r"] - cq.max(axis=1)
        qs = [q for q in sc[s][1] if q["split"] == "test"]
        print(f"{s} test queries under the shipped rule (template plain, near {FOUND_NEAR}), "
              "by r - c: present (P) or absent (-), r, c and its reference name")  # fmt: skip
        for i in np.argsort(d):
            print(f"  {d[i]:+.3f} {'P' if x['present'][i] else '-'} {qs[i]['text']!r}: r "
                  f"{x['r'][i]:.3f}, c {cq[i].max():.3f} ({refs[int(cq[i].argmax())]})")  # fmt: skip
    n = sum(r["oracle_settings_meeting_target"] > 0 for r in rows)
    print(
        f"families x templates where some constants meet the target on apc and apartment: "
        f"{n} of {len(rows)}"
    )
    if args.json:
        from clipfields.files import atomic_write_json

        atomic_write_json(args.json, rows)
    return 0


if __name__ == "__main__":
    sys.exit(main())
