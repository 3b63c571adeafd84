"""The query table: natural-language queries over a scene, for the field and the baselines.

``python -m clipfields.eval.queries [--scene apc | --capture DIR --label-frames I,J --test-frames
K,L --queries FILE]`` trains a field on the scene's label frames (the demo's settings,
:data:`clipfields.eval.apc.DEMO_TRAIN`, with the ``gt`` label source and its background class), then
answers every query of a query file (JSON: ``{"queries": [{"text", "kind", "expect",
"split"}]}``; ``expect`` is the capture label, or a list of labels, a correct answer lies on, or
``"absent"``; ``split`` is ``"calibration"`` or ``"test"``) with three methods:

- **field**: :meth:`clipfields.memory.Memory.query` (semantic mode): ``best`` is the best point
  inside the best object, ``found`` the memory's rule (:class:`clipfields.objects.FoundRule`);
- **voxelmap** (:class:`clipfields.eval.baselines.VoxelMap` over the label frames' pixels, the
  same labels as the field, background included): the query picks the scene label whose text
  embedding is closest to it; the answer is the point nearest the centroid of the largest
  voxel-connected part of that label's voxels; ``found`` is the same rule with the text cosine
  to that label as the object score;
- **reprojection** (:class:`clipfields.eval.baselines.Reprojection`, 2D): the same label
  choice, answered in each test frame that shows the expected object (at least
  ``min_view_pixels`` ground-truth pixels): the pixel nearest the centroid of the largest
  connected region given that label. It has no notion of "absent" beyond the voxel map's text
  rule, so it is not scored on absent queries.

A present query is a **hit** when the answer point's nearest ground-truth-labelled 3D point (every
frame's labels back-projected with its depth, background included; :func:`gt_label_cloud`) lies
within ``hit_radius`` (2 cm) and carries an expected label (2D: the ground truth at the answer
pixel is an expected label). An absent query is a hit when ``found`` is false. ``found`` recall
is the fraction of present queries found, its false-positive rate the fraction of absent queries
found.

``--calibrate`` runs the calibration split and chooses the found rule's ``near`` and ``margin``
(the pair maximising recall minus false-positive rate, the margin at the middle of the best
interval) and compares the prompt templates of :data:`clipfields.text.TEMPLATES`. ``--select``
trains the candidate field settings of :data:`FIELD_CANDIDATES` and scores them on the scene's
*validation* frames (neither label nor test frames) and the calibration queries. Neither ever
looks at the test queries or test frames.

Scenes are registered in :data:`SCENES` (``register_scene``): the APC shelf now; a room-scale
scene plugs in with its capture, frames and query file.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from clipfields.dataset import BuildConfig, build_dataset, load_dataset
from clipfields.errors import ClipFieldsError
from clipfields.eval.apc import (
    DEMO_TRAIN,
    HELDOUT_FRAMES,
    LABEL_FRAMES,
    SCENE,
    demo_field_config,
    heldout_scores,
)
from clipfields.eval.baselines import Reprojection, VoxelMap
from clipfields.eval.field_method import EVAL_GRID, EVAL_HIDDEN
from clipfields.field import FieldConfig, HashGridConfig
from clipfields.geometry import unproject
from clipfields.io import open_capture
from clipfields.memory import load
from clipfields.objects import FoundRule, connected_components
from clipfields.sample_data import get_sample_scene
from clipfields.text import TEMPLATES, normalize_text
from clipfields.train import TrainConfig, train

KINDS = ("literal", "synonym", "descriptive", "functional", "absent")
SPLITS = ("calibration", "test")
METHOD_NAMES = ("field", "voxelmap", "reprojection")


# ----------------------------------------------------------------------------- scenes, queries


@dataclass
class QueryScene:
    """A capture with ground truth and what the query evaluation does with it.

    Attributes:
        name: short name. capture: the capture folder/file (any format with semantic labels).
        label_frames: frames whose ground truth labels the field and the baselines.
        test_frames: held-out frames (reprojection's 2D answers; the demo's held-out views).
        queries: the query file.
        validation_frames: frames ``--select`` scores candidate settings on (default: every
            frame that is neither a label nor a test frame).
        background: the name the everything-else class (ground-truth id 0) gets.
        format: capture format (None: detect).
        voxel_size: m, the scene cloud's query resolution (``BuildConfig.voxel_size``; the
            shelf bin's 5 mm, what the settings were chosen with).
        hit_radius: m; gt_stride: pixel stride of the ground-truth cloud.
        min_view_pixels: a test frame shows an object when it has this many ground-truth pixels.
    """

    name: str
    capture: Path
    label_frames: list[int]
    test_frames: list[int]
    queries: Path
    validation_frames: list[int] | None = None
    background: str = "background"
    format: str | None = None
    voxel_size: float = 0.005
    hit_radius: float = 0.02
    gt_stride: int = 2
    min_view_pixels: int = 200


def apc_scene() -> QueryScene:
    """The APC shelf sample scene with the demo's label and held-out frames."""

    return QueryScene(
        name="apc",
        capture=get_sample_scene(SCENE, log=lambda *a: None),
        label_frames=list(LABEL_FRAMES),
        test_frames=list(HELDOUT_FRAMES),
        queries=Path(__file__).resolve().parents[1] / "data" / f"queries-{SCENE}.json",
    )


#: Scene factories by name; a room-scale scene registers itself with :func:`register_scene`.
SCENES: dict[str, Callable[[], QueryScene]] = {"apc": apc_scene}


def register_scene(name: str, factory: Callable[[], QueryScene]) -> None:
    """Make ``--scene NAME`` evaluate the scene ``factory()`` returns."""
    SCENES[name] = factory


@dataclass
class Query:
    """One query: ``text``, ``kind`` (:data:`KINDS`), ``expect`` (label names, empty when
    absent), ``split``."""

    text: str
    kind: str
    expect: tuple[str, ...]
    split: str

    @property
    def absent(self) -> bool:
        return not self.expect


def load_queries(path, split: str | None = None) -> list[Query]:
    """Read a query file (see the module docstring); ``split`` keeps one split.

    Raises:
        ClipFieldsError: unreadable file, or an entry without text, with an unknown kind or
            split, or without ``expect``, naming the file and the entry.
    """
    p = Path(path)
    try:
        doc = json.loads(p.read_text(encoding="utf-8"))
    except (OSError, ValueError) as e:
        raise ClipFieldsError(f"{p}: cannot read the query file ({e})") from None
    items = doc.get("queries") if isinstance(doc, dict) else None
    if not isinstance(items, list) or not items:
        raise ClipFieldsError(f"{p}: no 'queries' list")
    out = []
    for n, q in enumerate(items):
        where = f"{p}: query {n}"
        if not isinstance(q, dict) or not isinstance(q.get("text"), str) or not q["text"].strip():
            raise ClipFieldsError(f"{where}: needs a non-empty 'text'")
        if q.get("kind") not in KINDS:
            raise ClipFieldsError(f"{where}: 'kind' must be one of {', '.join(KINDS)}")
        if q.get("split") not in SPLITS:
            raise ClipFieldsError(f"{where}: 'split' must be one of {', '.join(SPLITS)}")
        e = q.get("expect")
        if e == "absent":
            exp: tuple[str, ...] = ()
        elif isinstance(e, str) and e.strip():
            exp = (e,)
        elif isinstance(e, list) and e and all(isinstance(x, str) and x.strip() for x in e):
            exp = tuple(e)
        else:
            raise ClipFieldsError(
                f"{where}: 'expect' must be a label, a list of labels or 'absent'"
            )
        if (q["kind"] == "absent") != (not exp):
            raise ClipFieldsError(f"{where}: kind 'absent' goes with expect 'absent' and only so")
        out.append(Query(q["text"].strip(), q["kind"], exp, q["split"]))
    if split is not None:
        out = [q for q in out if q.split == split]
    return out


# ----------------------------------------------------------------------------- ground truth


def gt_label_cloud(capture, frames=None, stride: int = 2) -> tuple[np.ndarray, np.ndarray]:
    """Ground-truth labelled 3D points, background included: ``(xyz [N,3] f32, label [N]
    int32)``, labels indexing ``capture.label_names`` (0 = background), from every
    ``stride``-th pixel with depth of the ``frames`` (default all) back-projected."""

    xs, ls = [], []
    for i in frames if frames is not None else capture.frame_ids:
        f = capture.read(i)
        sem = f.labels.get("semantic")
        if sem is None:
            raise ClipFieldsError(f"{f.source}: frame {i} has no ground-truth segmentation")
        mask = np.zeros(sem.shape, bool)
        mask[::stride, ::stride] = True
        pts, flat = unproject(f.depth, f.K, f.pose, mask=mask)
        xs.append(pts)
        ls.append(sem.ravel()[flat].astype(np.int32))
    return np.concatenate(xs), np.concatenate(ls)


class Judge:
    """Scores answers against the ground truth cloud (see the module docstring)."""

    def __init__(self, capture, background: str, radius: float, stride: int):
        from scipy.spatial import cKDTree

        self.names = [background if i == 0 else n for i, n in enumerate(capture.label_names)]
        self.xyz, self.label = gt_label_cloud(capture, stride=stride)
        self.tree = cKDTree(self.xyz)
        self.radius = float(radius)

    def object_at(self, point) -> tuple[str, float]:
        """Label of the nearest ground-truth point to ``point [3]`` and its distance (m)."""
        d, j = self.tree.query(np.asarray(point, np.float64).reshape(3))
        return self.names[int(self.label[j])], float(d)

    def hit(self, point, expect) -> tuple[bool, str, float]:
        """``(hit, object, distance)`` of a 3D answer for a present query."""
        obj, d = self.object_at(point)
        want = {normalize_text(e) for e in expect}
        return (d <= self.radius and normalize_text(obj) in want), obj, d


# ----------------------------------------------------------------------------- the field


#: The field settings ``--select`` compares (the demo uses the chosen one).
FIELD_CANDIDATES = {
    "compact-lr1e-3-150": {"grid": "compact", "lr": 1e-3, "steps": 150},
    "compact-lr1e-2-150": {"grid": "compact", "lr": 1e-2, "steps": 150},
    "compact-lr1e-2-300": {"grid": "compact", "lr": 1e-2, "steps": 300},
    "eval-lr1e-2-150": {"grid": "eval", "lr": 1e-2, "steps": 150},
}


def field_config(kind: str, text_dim: int, clip_dim: int | None = None):
    """``"compact"``: :func:`clipfields.eval.apc.demo_field_config`; ``"eval"``: the evaluation's
    field (:data:`clipfields.eval.field_method.EVAL_GRID`, heads of 256)."""

    if kind == "compact":
        return demo_field_config(clip_dim, text_dim)
    if kind == "eval":
        return FieldConfig(grid=HashGridConfig(**EVAL_GRID), hidden=EVAL_HIDDEN,
                           text_dim=text_dim, clip_dim=clip_dim)  # fmt: skip
    raise ClipFieldsError(f"unknown field kind {kind!r}")


def build_dataset_for(scene: QueryScene, out: Path, progress: bool = False) -> Path:
    """The ``gt`` dataset of the scene's label frames (CLIP off), built once into ``out``."""

    bc = BuildConfig(labels="gt", label_frames=list(scene.label_frames), clip="none",
                     background=scene.background, format=scene.format,
                     voxel_size=scene.voxel_size)  # fmt: skip
    return build_dataset(scene.capture, out, bc, progress=progress).path


def train_run(dataset: Path, out: Path, settings: dict, progress: bool = False) -> Path:
    """Train a field with ``settings`` (``grid``, ``lr``, ``steps``) into ``out``."""

    ds = load_dataset(dataset)
    fc = field_config(settings["grid"], int(ds.text_embeddings.shape[1]))
    tc = TrainConfig(steps=int(settings["steps"]), batch_size=int(settings.get("batch", 2048)),
                     lr=float(settings["lr"]), checkpoint_every=0,
                     seed=int(settings.get("seed", 0)))  # fmt: skip
    train(dataset, out, tc, fc, progress=progress, dataset=ds)
    return out


# ----------------------------------------------------------------------------- baselines


def _vocab_ids(capture, vocabulary: list[str], background: str) -> np.ndarray:
    """Lookup ``capture id -> vocabulary index`` (-1: not in the vocabulary)."""
    lut = np.full(len(capture.label_names), -1, np.int32)
    for i, n in enumerate(capture.label_names):
        name = background if i == 0 else n
        if name in vocabulary:
            lut[i] = vocabulary.index(name)
    return lut


@dataclass
class Answer:
    """One method's answer to one query: ``label`` chosen, ``point`` ``[3]`` (3D methods),
    ``found`` and the rule's ``evidence``."""

    label: str | None
    point: np.ndarray | None
    found: bool | None
    evidence: dict | None = None
    extra: dict = field(default_factory=dict)


class Baselines:
    """The voxel map and reprojection fitted on the label frames' ground truth, answering
    queries by the scene label closest in text (see the module docstring)."""

    def __init__(self, scene: QueryScene, capture, mem):

        self.vocab = list(mem.vocabulary)
        self.lut = _vocab_ids(capture, self.vocab, scene.background)
        C = len(self.vocab)
        self.vm = VoxelMap(C)
        self.rp = Reprojection(C)
        for i in scene.label_frames:
            f = capture.read(i)
            lab = self.lut[f.labels["semantic"]]
            self.vm.add_view(f.depth, f.K, f.pose, lab)
            self.rp.add_view(f.depth, f.K, f.pose, lab)
        self.vm.build()
        vlab = np.argmax(self.vm.votes, axis=1)
        self.present = sorted(set(vlab.tolist()))
        self.parts = {}
        cell = 2.5 * self.vm.voxel_size
        for j in self.present:
            c = self.vm.centres[vlab == j]
            comp = connected_components(c, cell)
            big = c[comp == 0]
            self.parts[j] = big[np.argmin(np.linalg.norm(big - big.mean(0), axis=1))]
        self.mem = mem
        E_ref = mem._reference()[0]
        L = mem.label_embeddings[self.present]
        self.ref_near = (E_ref @ L.T).max(axis=1) >= mem.found_rule.near
        self.E_ref = E_ref
        self.capture = capture
        self.scene = scene
        self._views = {}

    def choose(self, text: str) -> tuple[int, float, np.ndarray]:
        q = self.mem.query_embedding(text)[0]
        cos = self.mem.label_embeddings[self.present] @ q
        k = int(np.argmax(cos))
        return self.present[k], float(cos[k]), q

    def voxelmap(self, text: str) -> Answer:
        j, c, q = self.choose(text)
        found, ev = self.mem.found_rule.decide(c, self.E_ref @ q, self.ref_near)
        return Answer(self.vocab[j], self.parts[j], found, ev)

    def view(self, i: int):
        if i not in self._views:
            f = self.capture.read(i)
            lab, _ = self.rp.segment(f.depth, f.K, f.pose)
            self._views[i] = (lab, f.labels["semantic"], f.depth > 0)
        return self._views[i]

    def reprojection(self, text: str, expect) -> list[dict]:
        """Per test frame that shows an expected object: ``{"frame", "hit", "object"}``."""
        from scipy import ndimage

        j, _, _ = self.choose(text)
        want = {normalize_text(e) for e in expect}
        names = [self.scene.background if i == 0 else n for i, n in
                 enumerate(self.capture.label_names)]  # fmt: skip
        ids = [i for i, n in enumerate(names) if normalize_text(n) in want]
        out = []
        for i in self.scene.test_frames:
            lab, gt, valid = self.view(i)
            if np.isin(gt[valid], ids).sum() < self.scene.min_view_pixels:
                continue
            m = (lab == j) & valid
            if not m.any():
                out.append({"frame": i, "hit": False, "object": None})
                continue
            cc, n = ndimage.label(m)
            big = cc == (1 + int(np.argmax(np.bincount(cc[m])[1:])))
            ys, xs = np.nonzero(big)
            k = int(np.argmin((ys - ys.mean()) ** 2 + (xs - xs.mean()) ** 2))
            g = int(gt[ys[k], xs[k]])
            out.append({"frame": i, "hit": g in ids, "object": names[g]})
        return out


# ----------------------------------------------------------------------------- evaluation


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


# ----------------------------------------------------------------------------- calibration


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


# ----------------------------------------------------------------------------- selection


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


# ----------------------------------------------------------------------------- command line


def _ints(s: str) -> list[int]:
    try:
        return [int(x) for x in s.split(",") if x.strip()]
    except ValueError:
        raise ClipFieldsError(f"expected comma-separated frame numbers, got {s!r}") from None


def scene_from_args(args) -> QueryScene:
    if args.capture:
        if not (args.label_frames and args.test_frames and args.queries):
            raise ClipFieldsError("--capture needs --label-frames, --test-frames and --queries")
        return QueryScene(name=Path(args.capture).name, capture=Path(args.capture),
                          label_frames=_ints(args.label_frames),
                          test_frames=_ints(args.test_frames), queries=Path(args.queries),
                          background=args.background, format=args.format)  # fmt: skip
    if args.scene not in SCENES:
        raise ClipFieldsError(f"unknown scene {args.scene!r}; choose from {', '.join(SCENES)}")
    scene = SCENES[args.scene]()
    if args.queries:
        scene.queries = Path(args.queries)
    return scene


def main(argv=None, log=print) -> int:
    p = argparse.ArgumentParser(prog="python -m clipfields.eval.queries",
                                description=__doc__.split("\n\n")[0])  # fmt: skip
    p.add_argument("--scene", default="apc", help=f"a registered scene ({', '.join(SCENES)})")
    p.add_argument("--capture", help="any capture with ground truth instead of --scene")
    p.add_argument("--label-frames", help="with --capture: frames that give labels")
    p.add_argument("--test-frames", help="with --capture: held-out frames (2D answers)")
    p.add_argument("--queries", help="query file (default: the scene's)")
    p.add_argument("--background", default="background", help="with --capture: id 0's name")
    p.add_argument("--format", default=None, help="with --capture: capture format")
    p.add_argument("--split", choices=SPLITS, default="test", help="which queries (default test)")
    p.add_argument("--run", help="a trained run of this scene's label frames (default: train)")
    p.add_argument("--calibrate", action="store_true",
                   help="choose the found rule and compare prompt templates (calibration split)")  # fmt: skip
    p.add_argument("--select", action="store_true",
                   help="compare the candidate field settings (validation frames)")  # fmt: skip
    p.add_argument("--template", choices=list(TEMPLATES),
                   help="answer with this query template (default: the memory's)")  # fmt: skip
    p.add_argument("--near", type=float, help="the found rule's near (default: the calibrated)")
    p.add_argument("--margin", type=float,
                   help="the found rule's margin (default: the calibrated)")  # fmt: skip
    p.add_argument("--work-dir", help="keep the dataset and runs here (default: a temp folder)")
    p.add_argument("-o", "--output", help="write the rows and summary as JSON here")
    args = p.parse_args(argv)
    try:
        return _main(args, log)
    except ClipFieldsError as e:
        print(f"error: {' '.join(str(e).split())}", file=sys.stderr)
        return e.exit_code


def _main(args, log) -> int:

    scene = scene_from_args(args)
    tmp = None
    if args.work_dir:
        work = Path(args.work_dir)
        work.mkdir(parents=True, exist_ok=True)
    else:
        tmp = tempfile.TemporaryDirectory(prefix="cf-queries-")
        work = Path(tmp.name)
    result: dict = {"scene": scene.name, "capture": str(scene.capture),
                    "label_frames": scene.label_frames, "test_frames": scene.test_frames,
                    "queries": str(scene.queries)}  # fmt: skip
    try:
        if args.select:
            log(f"field settings on validation frames of {scene.name} (calibration queries):")
            result["select"] = select_field(scene, work, log)
        else:
            if args.run:
                run = Path(args.run)
            else:
                t0 = time.perf_counter()
                ds = build_dataset_for(scene, work / "dataset")
                run = train_run(ds, work / "run", DEMO_TRAIN)
                log(f"trained the field ({DEMO_TRAIN}) in {time.perf_counter() - t0:.0f} s")
            mem = load(run, progress=False)
            if args.template:  # e.g. what --calibrate chose on this scene's calibration queries
                mem.prompt_template = args.template
            if args.near is not None or args.margin is not None:
                mem.found_rule = FoundRule(
                    margin=mem.found_rule.margin if args.margin is None else args.margin,
                    near=mem.found_rule.near if args.near is None else args.near,
                )
            if args.calibrate:
                result["calibration"] = calibrate(scene, mem, log)
            else:
                qs = load_queries(scene.queries, args.split)
                rows = evaluate(scene, mem, qs)
                s = summarise(rows)
                result.update(rows=rows, summary=s, split=args.split,
                              found_rule={"margin": mem.found_rule.margin,
                                          "near": mem.found_rule.near},
                              template=mem.prompt_template)  # fmt: skip
                log(f"{len(qs)} {args.split} queries on {scene.name} (label frames "
                    f"{scene.label_frames}, 2D test frames {scene.test_frames}; template "
                    f"{mem.prompt_template!r}, found rule near {mem.found_rule.near:g}, margin "
                    f"{mem.found_rule.margin:+g}):\n")  # fmt: skip
                log(table(rows, s))
        if args.output:
            Path(args.output).write_text(json.dumps(result, indent=1, default=float))
    finally:
        if tmp is not None:
            tmp.cleanup()
    return 0


if __name__ == "__main__":
    sys.exit(main())
