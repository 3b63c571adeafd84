"""The query table's scenes and queries: :class:`QueryScene` (a capture with ground truth,
its label, test and validation frames and query file), the registry :data:`SCENES`, the query
file (:class:`Query`, :func:`load_queries`), and the ground truth answers are judged against
(:func:`gt_label_cloud`, :class:`Judge`). The protocol is in the :mod:`clipfields.eval.queries`
docstring.
"""

from __future__ import annotations

import json
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from clipfields.errors import ClipFieldsError
from clipfields.eval.apc import (
    HELDOUT_FRAMES,
    LABEL_FRAMES,
    SCENE,
)
from clipfields.geometry import unproject
from clipfields.sample_data import get_sample_scene
from clipfields.text import normalize_text

KINDS = ("literal", "synonym", "descriptive", "functional", "absent")
SPLITS = ("calibration", "test")
METHOD_NAMES = ("field", "voxelmap", "reprojection")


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
        train: the scene's hand-picked training settings (:func:`~clipfields.eval.queries.
            train_run`; None: the demo's, :data:`clipfields.eval.apc.DEMO_TRAIN`).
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
    train: dict | None = None


def apc_scene() -> QueryScene:
    """The APC shelf sample scene with the demo's label and held-out frames."""

    return QueryScene(
        name="apc",
        capture=get_sample_scene(SCENE, log=lambda *a: None),
        label_frames=list(LABEL_FRAMES),
        test_frames=list(HELDOUT_FRAMES),
        queries=Path(__file__).resolve().parents[2] / "data" / f"queries-{SCENE}.json",
    )


#: The apartment's training settings (docs/results.md "Room scale": the room-scale test's
#: field, 400 steps of the fast preset), as they were, not tuned on its queries.
APARTMENT_TRAIN = {"preset": "fast", "steps": 400, "seed": 0, "hidden": 128,
                   "grid": {"levels": 12, "features": 4, "log2_table_size": 18}}  # fmt: skip


def apartment_scene() -> QueryScene:
    """The synthetic apartment (:mod:`benchmarks.apartment`, the fixed layout 0): 120
    views at 192x144, labels from every fourth; the capture is ``$CLIPFIELDS_APARTMENT``
    (default ``cache_dir()/data/apartment-0-120-192x144``), written beforehand with
    ``python -m benchmarks.apartment DIR --frames 120 --width 192 --height 144 --seed 0``
    (the evaluation does not import the benchmarks)."""
    import os

    from clipfields.paths import cache_dir

    env = os.environ.get("CLIPFIELDS_APARTMENT")
    cap = Path(env) if env else cache_dir() / "data" / "apartment-0-120-192x144"
    if not (cap / "apartment.json").is_file():
        raise ClipFieldsError(
            f"{cap}: no apartment capture; write it with python -m benchmarks.apartment "
            f"{cap} --frames 120 --width 192 --height 144 --seed 0 (or set CLIPFIELDS_APARTMENT)"
        )
    return QueryScene(
        name="apartment",
        capture=cap,
        label_frames=list(range(0, 120, 4)),
        test_frames=[2, 26, 50, 74, 98, 118],
        queries=Path(__file__).resolve().parents[2] / "data" / "queries-apartment.json",
        voxel_size=0.02,
        train=APARTMENT_TRAIN,
    )


#: The generated homes' capture settings (:func:`home_scene`): 60 views at 192x144, labels from
#: every third, the 2D test frames among the others.
HOME_FRAMES, HOME_SIZE = 60, (192, 144)


def home_scene(layout: int) -> QueryScene:
    """Generated home ``layout`` (:func:`benchmarks.apartment.build_apartment`; layouts
    1-3 calibrate, 4-7 are held out): 60 views at 192x144, labels from every third view, its
    query file (``home_queries``) beside the capture as ``queries.json``. The capture is
    ``$CLIPFIELDS_HOMES/home-K`` (default ``cache_dir()/data/home-K-60-192x144``), written
    beforehand with ``python -m benchmarks.apartment DIR --layout K --frames 60 --width
    192 --height 144 --queries DIR/queries.json``."""
    import os

    from clipfields.paths import cache_dir

    env = os.environ.get("CLIPFIELDS_HOMES")
    w, h = HOME_SIZE
    cap = (Path(env) / f"home-{layout}" if env
           else cache_dir() / "data" / f"home-{layout}-{HOME_FRAMES}-{w}x{h}")  # fmt: skip
    if not (cap / "apartment.json").is_file() or not (cap / "queries.json").is_file():
        raise ClipFieldsError(
            f"{cap}: no home capture with its queries; write it with python -m "
            f"benchmarks.apartment {cap} --layout {layout} --frames {HOME_FRAMES} --width "
            f"{w} --height {h} --queries {cap / 'queries.json'} (or set CLIPFIELDS_HOMES)"
        )
    return QueryScene(
        name=f"home{layout}",
        capture=cap,
        label_frames=list(range(0, HOME_FRAMES, 3)),
        test_frames=[1, 13, 25, 37, 49, 58],
        queries=cap / "queries.json",
        voxel_size=0.02,
    )


#: Scene factories by name; a room-scale scene registers itself with :func:`register_scene`.
SCENES: dict[str, Callable[[], QueryScene]] = {
    "apc": apc_scene,
    "apartment": apartment_scene,
    **{f"home{k}": (lambda k=k: home_scene(k)) for k in range(1, 8)},
}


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
