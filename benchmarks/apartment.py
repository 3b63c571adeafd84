"""A room-scale labelled scene: ray-cast four-room homes in the ScanNet export layout.

**Layout 0** (:func:`build_apartment` with no argument) is the fixed apartment (8 x 6 m, walls
2.6 m high, z up, metres): a living room, a kitchen, a bedroom and a bathroom joined by
doorways, and 22 object classes besides ``wall``, ``floor`` and ``ceiling``; ``chair`` has four
instances, ``nightstand`` and ``armchair`` two. **Layouts k >= 1** are generated homes, the same
four rooms furnished at random, deterministically from ``k`` (``numpy.random.default_rng(k)``):
jittered size (7-10 x 5-8 m, 2.5-2.8 m high), interior walls and doorways, a random subset of
the classes per room at random non-overlapping places (against walls where natural, tall pieces
clear of the camera walk, doorways kept free), several instances of some classes (chairs round
the dining table, two nightstands or pillows, sometimes two armchairs, lamps or plants) and
look-alike distractors (:data:`DISTRACTORS`: a stool beside the chairs, a dresser beside the
nightstands, ...; label ids after the layout-0 classes, see :data:`ALL_CLASSES`). Layouts
:data:`CALIBRATION_LAYOUTS` choose settings, :data:`TEST_LAYOUTS` report them
(:func:`home_queries`). Every object is a union of axis-aligned boxes, so every pixel's depth,
class and instance are exact: each pixel's ray is intersected with every box (slab test), the
nearest hit wins.

:func:`write_apartment` writes ``frames`` views at ``width x height`` along a walk through the
rooms (deterministic for a ``seed``)::

    color/N.jpg (or .png)        colour (class colour x face shading x a world-space texture)
    depth/N.png                  uint16 millimetres (camera z), same size and K as colour
    pose/N.txt                   4x4 camera-to-world, OpenCV axes
    intrinsic/intrinsic_{color,depth}.txt
    label-filt/N.png             uint16 class ids (index of the layout's classes; 0 unused)
    instance-filt/N.png          uint16 instance ids (0 = walls, floor, ceiling)
    scannetv2-labels.combined.tsv  id -> category (the reader's label_names)
    apartment.json               the layout: classes, objects (class, instance, boxes), rooms,
                                 size_m, layout (written for layouts >= 1; absent means 0, so
                                 layout 0's files stay byte for byte what they were)

It lives in the package (not only in the tests) because the room-scale benchmark
(:mod:`benchmarks.room`) builds it too; ``tests/scenes/apartment.py`` re-exports it.

CLI: ``python -m benchmarks.apartment OUT [--layout K] [--frames N] [--width W] [--height
H] [--seed S] [--color-format jpg|png] [--queries FILE]``.
"""

from __future__ import annotations

import argparse
import json
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

#: Class names; the index is the label id written to ``label-filt`` (0 = unannotated).
APARTMENT_CLASSES = [
    "unannotated", "wall", "floor", "ceiling",
    "sofa", "coffee table", "television", "tv stand", "armchair", "bookshelf", "potted plant",
    "refrigerator", "stove", "kitchen counter", "microwave", "dining table", "chair",
    "bed", "pillow", "nightstand", "wardrobe", "desk", "lamp",
    "toilet", "bathtub", "washbasin",
]  # fmt: skip
STRUCTURE = ("wall", "floor", "ceiling")
OBJECT_CLASSES = [c for c in APARTMENT_CLASSES[1:] if c not in STRUCTURE]

#: Look-alike distractor classes of the generated layouts, each with the classes it resembles
#: in shape and size (its colour is its own).
LOOK_ALIKES = {
    "stool": ("chair",), "dresser": ("nightstand", "wardrobe"),
    "side table": ("nightstand", "coffee table"), "bench": ("coffee table", "sofa"),
    "shelf": ("bookshelf",), "oven": ("stove", "microwave"), "ottoman": ("armchair", "stool"),
}  # fmt: skip
DISTRACTORS = list(LOOK_ALIKES)
#: The generated layouts' class list: layout 0's classes (same ids) then the distractors.
ALL_CLASSES = APARTMENT_CLASSES + DISTRACTORS
ALL_OBJECT_CLASSES = [c for c in ALL_CLASSES[1:] if c not in STRUCTURE]
#: Generated layouts whose queries choose settings, and the held-out ones results report.
CALIBRATION_LAYOUTS = (1, 2, 3)
TEST_LAYOUTS = (4, 5, 6, 7)


def calibration_only(layouts, flag: str = "--layouts") -> list[int]:
    """``layouts`` as a list, refused (one :class:`~clipfields.errors.ClipFieldsError` naming
    ``flag``) when one is not a calibration layout: what chooses a setting never sees a test
    layout."""
    from clipfields.errors import ClipFieldsError

    bad = [k for k in layouts if k not in CALIBRATION_LAYOUTS]
    if bad:
        raise ClipFieldsError(f"{flag}: {bad} are not calibration layouts {CALIBRATION_LAYOUTS}")
    return list(layouts)


#: The fixed query bank :func:`home_queries` draws from.
HOMES_QUERY_BANK = Path(__file__).resolve().parent / "data" / "queries-homes.json"

WIDTH_M, DEPTH_M, HEIGHT_M = 8.0, 6.0, 2.6
WALL = 0.1  # wall thickness, metres

# Distinct base colours per class (RGB), fixed so renders are reproducible.
_COLOURS = {
    "wall": (225, 220, 205), "floor": (150, 110, 75), "ceiling": (245, 245, 245),
    "sofa": (40, 70, 150), "coffee table": (120, 80, 40), "television": (25, 25, 30),
    "tv stand": (90, 60, 50), "armchair": (150, 40, 45), "bookshelf": (160, 120, 70),
    "potted plant": (40, 140, 50), "refrigerator": (210, 215, 220), "stove": (60, 60, 65),
    "kitchen counter": (190, 180, 160), "microwave": (130, 130, 140),
    "dining table": (170, 120, 70), "chair": (200, 160, 60), "bed": (230, 225, 240),
    "pillow": (240, 200, 210), "nightstand": (110, 70, 40), "wardrobe": (140, 100, 60),
    "desk": (80, 90, 100), "lamp": (250, 230, 120), "toilet": (250, 250, 250),
    "bathtub": (200, 230, 240), "washbasin": (230, 240, 245),
    "stool": (60, 160, 170), "dresser": (105, 120, 45), "side table": (220, 110, 170),
    "bench": (110, 70, 150), "shelf": (225, 125, 30), "oven": (120, 45, 100),
    "ottoman": (80, 25, 75),
}  # fmt: skip


@dataclass
class Apartment:
    """The layout: boxes ``lo/hi [B,3]`` (metres, world, z up), their class id ``cls [B]`` and
    instance id ``inst [B]`` (0 for structure), one entry per object instance in ``objects``
    (``{"class", "instance", "boxes": [[lo, hi], ...]}``), the rooms (name, lo, hi: xy on the
    walls' centre lines, z floor to ceiling), ``classes`` (label id = index), the overall
    ``size`` (width x, depth y, height z; metres) and the ``layout`` number."""

    lo: np.ndarray
    hi: np.ndarray
    cls: np.ndarray
    inst: np.ndarray
    objects: list[dict]
    rooms: list[tuple[str, list[float], list[float]]]
    classes: list[str] = field(default_factory=lambda: list(APARTMENT_CLASSES))
    size: tuple[float, float, float] = (WIDTH_M, DEPTH_M, HEIGHT_M)
    layout: int = 0

    def to_json(self) -> dict:
        out = {"classes": self.classes, "objects": self.objects,
               "rooms": [{"name": n, "lo": lo, "hi": hi} for n, lo, hi in self.rooms],
               "size_m": list(self.size)}  # fmt: skip
        if self.layout:  # layout 0 keeps the file it always had
            out["layout"] = self.layout
        return out

    @property
    def object_classes(self) -> list[str]:
        """The object classes this layout has (no structure), in label-id order."""
        have = {o["class"] for o in self.objects}
        return [c for c in self.classes if c in have]

    def objects_of_class(self, name: str) -> list[dict]:
        """The ``objects`` entries of class ``name`` (empty when the layout has none)."""
        return [o for o in self.objects if o["class"] == name]

    def distance_to_class(self, xyz: np.ndarray, name: str) -> np.ndarray:
        """``[N]`` distance (m) from ``[N,3]`` points to the nearest box of class ``name``
        (``inf`` when the layout has none)."""
        sel = self.cls == self.classes.index(name)
        p = np.asarray(xyz, np.float64)[:, None, :]
        if not sel.any():
            return np.full(len(p), np.inf)
        d = np.maximum(np.maximum(self.lo[sel] - p, p - self.hi[sel]), 0.0)
        return np.sqrt((d * d).sum(-1)).min(1)

    def _nearest(self, xyz: np.ndarray, tol: float) -> tuple[np.ndarray, np.ndarray]:
        p = np.asarray(xyz, np.float64)[:, None, :]
        d = np.maximum(np.maximum(self.lo - p, p - self.hi), 0.0)
        d = np.sqrt((d * d).sum(-1))
        structure = np.isin(self.cls, [self.classes.index(s) for s in STRUCTURE])
        d = d + 1e-4 * structure  # on a shared face the object wins
        j = d.argmin(1)
        return j, d[np.arange(len(j)), j] > tol

    def class_at(self, xyz: np.ndarray, tol: float = 0.03) -> np.ndarray:
        """``[N]`` class id of the nearest box to each point (-1 when none lies within ``tol``
        metres); structure loses to an object box at the same distance."""
        j, far = self._nearest(xyz, tol)
        out = self.cls[j].astype(np.int64)
        out[far] = -1
        return out

    def instance_at(self, xyz: np.ndarray, tol: float = 0.03) -> np.ndarray:
        """``[N]`` instance id (``objects[i]["instance"]``) of the nearest box to each ``[N,3]``
        point: 0 when that box is structure (wall, floor, ceiling; an object box wins a tie),
        -1 when no box lies within ``tol`` metres. Agrees with :meth:`class_at`."""
        j, far = self._nearest(xyz, tol)
        out = self.inst[j].astype(np.int64)
        out[far] = -1
        return out


def _fixed_apartment() -> Apartment:
    """Layout 0, the fixed apartment (see the module docstring). Rooms: living x 0-4.5,
    y 0-3.5; kitchen x 4.5-8, y 0-3.5; bedroom x 0-4.5, y 3.5-6; bathroom x 4.5-8, y 3.5-6."""
    boxes: list[tuple[list, list, str, int]] = []
    objects: list[dict] = []
    H = HEIGHT_M

    def structure(lo, hi, name):
        boxes.append((lo, hi, name, 0))

    def obj(name, *parts):
        inst = len(objects) + 1
        objects.append({"class": name, "instance": inst, "boxes": [[list(map(float, lo)),
                        list(map(float, hi))] for lo, hi in parts]})  # fmt: skip
        for lo, hi in parts:
            boxes.append((lo, hi, name, inst))

    # floor, ceiling, outer walls
    structure([-WALL, -WALL, -WALL], [WIDTH_M + WALL, DEPTH_M + WALL, 0.0], "floor")
    structure([-WALL, -WALL, H], [WIDTH_M + WALL, DEPTH_M + WALL, H + WALL], "ceiling")
    structure([-WALL, -WALL, 0], [0, DEPTH_M + WALL, H], "wall")
    structure([WIDTH_M, -WALL, 0], [WIDTH_M + WALL, DEPTH_M + WALL, H], "wall")
    structure([0, -WALL, 0], [WIDTH_M, 0, H], "wall")
    structure([0, DEPTH_M, 0], [WIDTH_M, DEPTH_M + WALL, H], "wall")
    # interior walls with 1 m doorways (2.1 m high, lintel above)
    h2 = WALL / 2
    xw, yw = 4.5, 3.5
    for y0, y1 in ((0.0, 1.2), (2.2, 3.5 - h2), (3.5 + h2, 4.3), (5.3, DEPTH_M)):
        structure([xw - h2, y0, 0], [xw + h2, y1, H], "wall")
    for y0, y1 in ((1.2, 2.2), (4.3, 5.3)):
        structure([xw - h2, y0, 2.1], [xw + h2, y1, H], "wall")
    for x0, x1 in ((0.0, 1.5), (2.5, xw - h2), (xw + h2, 6.0), (7.0, WIDTH_M)):
        structure([x0, yw - h2, 0], [x1, yw + h2, H], "wall")
    for x0, x1 in ((1.5, 2.5), (6.0, 7.0)):
        structure([x0, yw - h2, 2.1], [x1, yw + h2, H], "wall")

    # living room (x 0-4.5, y 0-3.5)
    obj("sofa", ([0.8, 0.0, 0.0], [3.0, 0.9, 0.45]), ([0.8, 0.0, 0.45], [3.0, 0.25, 0.9]))
    obj("coffee table", ([1.4, 1.3, 0.0], [2.4, 1.9, 0.42]))
    obj("tv stand", ([1.2, 3.0, 0.0], [2.8, 3.45, 0.5]))
    obj("television", ([1.4, 3.25, 0.5], [2.6, 3.4, 1.2]))
    obj("armchair", ([0.05, 1.3, 0.0], [0.85, 2.1, 0.45]), ([0.05, 1.3, 0.45], [0.25, 2.1, 0.95]))
    obj("armchair", ([3.6, 1.3, 0.0], [4.4, 2.1, 0.45]), ([4.2, 1.3, 0.45], [4.4, 2.1, 0.95]))
    obj("lamp", ([3.3, 0.25, 0.0], [3.36, 0.31, 1.45]), ([3.1, 0.05, 1.45], [3.56, 0.51, 1.8]))
    obj("bookshelf", ([3.4, 2.95, 0.0], [4.4, 3.45, 1.9]))
    obj("potted plant", ([0.15, 2.9, 0.0], [0.55, 3.3, 0.4]), ([0.05, 2.8, 0.4], [0.65, 3.4, 1.2]))
    # kitchen (x 4.5-8, y 0-3.5)
    obj("refrigerator", ([7.2, 0.05, 0.0], [7.95, 0.8, 1.85]))
    obj("kitchen counter", ([5.2, 0.0, 0.0], [7.15, 0.6, 0.9]))
    obj("stove", ([5.4, 0.05, 0.9], [6.0, 0.55, 0.95]))
    obj("microwave", ([6.5, 0.1, 0.9], [7.0, 0.5, 1.2]))
    tx0, ty0, tx1, ty1 = 5.6, 1.9, 6.8, 2.7  # dining table top
    legs = [([x, y, 0.0], [x + 0.06, y + 0.06, 0.72]) for x in (tx0, tx1 - 0.06)
            for y in (ty0, ty1 - 0.06)]  # fmt: skip
    obj("dining table", ([tx0, ty0, 0.72], [tx1, ty1, 0.76]), *legs)
    for cx, cy, back in ((5.9, 1.55, "s"), (6.5, 1.55, "s"), (5.9, 3.05, "n"), (6.5, 3.05, "n")):
        seat = ([cx - 0.2, cy - 0.2, 0.0], [cx + 0.2, cy + 0.2, 0.45])
        by = (cy - 0.2, cy - 0.15) if back == "s" else (cy + 0.15, cy + 0.2)
        obj("chair", seat, ([cx - 0.2, by[0], 0.45], [cx + 0.2, by[1], 0.9]))
    # bedroom (x 0-4.5, y 3.5-6)
    obj("bed", ([0.9, 4.0, 0.0], [2.5, 6.0, 0.5]), ([0.9, 5.9, 0.5], [2.5, 6.0, 1.0]))
    obj("pillow", ([1.1, 5.35, 0.5], [2.3, 5.85, 0.62]))
    obj("nightstand", ([0.3, 5.5, 0.0], [0.8, 5.95, 0.55]))
    obj("nightstand", ([2.6, 5.5, 0.0], [3.1, 5.95, 0.55]))
    obj("wardrobe", ([3.7, 4.7, 0.0], [4.4, 5.95, 2.1]))
    obj("desk", ([0.05, 3.65, 0.72], [0.7, 4.85, 0.76]), ([0.05, 3.65, 0.0], [0.7, 3.7, 0.72]),
        ([0.05, 4.8, 0.0], [0.7, 4.85, 0.72]))  # fmt: skip
    # bathroom (x 4.5-8, y 3.5-6)
    obj("bathtub", ([6.3, 5.2, 0.0], [7.95, 5.95, 0.55]))
    obj("washbasin", ([4.95, 5.6, 0.0], [5.45, 5.95, 0.85]))
    obj("toilet", ([7.35, 3.7, 0.0], [7.85, 4.2, 0.42]), ([7.7, 3.7, 0.42], [7.85, 4.2, 0.85]))

    lo = np.array([b[0] for b in boxes], np.float64)
    hi = np.array([b[1] for b in boxes], np.float64)
    assert (hi > lo).all()
    cls = np.array([APARTMENT_CLASSES.index(b[2]) for b in boxes], np.int32)
    inst = np.array([b[3] for b in boxes], np.int32)
    rooms = [("living room", [0.0, 0.0, 0.0], [4.5, 3.5, H]),
             ("kitchen", [4.5, 0.0, 0.0], [8.0, 3.5, H]),
             ("bedroom", [0.0, 3.5, 0.0], [4.5, 6.0, H]),
             ("bathroom", [4.5, 3.5, 0.0], [8.0, 6.0, H])]  # fmt: skip
    return Apartment(lo, hi, cls, inst, objects, rooms)


# --- generated homes (layouts >= 1) ----------------------------------------------------------

_TALL = 1.0  # m: a box reaching higher than this stays clear of the camera walk
_GAP = 0.03  # m between a piece and the wall it stands against
_CLEAR = 0.1  # m between two pieces of furniture
_DOOR = 1.0  # m, doorway width (2.1 m high)


def _B(u0, v0, z0, u1, v1, z1):
    """A box in a piece's local frame: u along the wall, v away from it, z up (metres)."""
    return ([u0, v0, z0], [u1, v1, z1])


def _r(rng, a: float, b: float) -> float:
    """A size drawn uniformly in ``[a, b]`` metres, to the centimetre."""
    return round(float(rng.uniform(a, b)), 2)


def _chance(rng, q: float = 0.5) -> bool:
    """True with probability ``q``."""
    return bool(rng.random() < q)


class _Room:
    """A room while it is furnished: nominal bounds ``lo/hi`` (xy, on the walls' centre
    lines), the free interior ``ilo/ihi`` (between wall faces), the doorways' clear zones and
    the camera walk's keep-out rectangle (tall boxes stay out); ``taken`` holds the footprints
    (xy rectangles) of what is placed."""

    def __init__(self, name, lo, hi, ilo, ihi):
        self.name, self.lo, self.hi = name, np.array(lo, float), np.array(hi, float)
        self.ilo, self.ihi = np.array(ilo, float), np.array(ihi, float)
        self.doors: list[tuple[np.ndarray, np.ndarray]] = []
        c, half = (self.lo + self.hi) / 2, (self.hi - self.lo) / 2
        # the walk (trajectory) circles within 0.3 x half of the centre
        self.keep = (c - 0.3 * half - 0.35, c + 0.3 * half + 0.35)
        self.taken: list[tuple[np.ndarray, np.ndarray]] = []

    def lengths(self, side: int) -> tuple[float, float]:
        """(along the wall, across the room), metres, of wall ``side`` (0: y low, 1: y high,
        2: x low, 3: x high)."""
        ext = self.ihi - self.ilo
        return (float(ext[0]), float(ext[1])) if side < 2 else (float(ext[1]), float(ext[0]))

    def to_world(self, parts, side: int, a: float, b: float):
        """``parts`` (local frame) standing ``a`` along and ``b`` off wall ``side``: the same
        list with world boxes ``(lo [3], hi [3])``."""
        (x0, y0), (x1, y1) = self.ilo, self.ihi
        org, du, dv = {0: ((x0 + a, y0 + b), (1, 0), (0, 1)),
                       1: ((x1 - a, y1 - b), (-1, 0), (0, -1)),
                       2: ((x0 + b, y1 - a), (0, -1), (1, 0)),
                       3: ((x1 - b, y0 + a), (0, 1), (-1, 0))}[side]  # fmt: skip
        org, du, dv = np.array(org), np.array(du, float), np.array(dv, float)
        out = []
        for c, bs in parts:
            wb = []
            for lo, hi in bs:
                p = np.array(
                    [org + u * du + v * dv for u in (lo[0], hi[0]) for v in (lo[1], hi[1])]
                )
                wb.append((np.round([*p.min(0), lo[2]], 4), np.round([*p.max(0), hi[2]], 4)))
            out.append((c, wb))
        return out

    def fits(self, placed) -> bool:
        """Inside the interior, ``_CLEAR`` from what is placed, off the doorways, and (boxes
        higher than ``_TALL``) off the camera walk."""
        eps = 1e-6
        klo, khi = self.keep
        for _, bs in placed:
            for lo, hi in bs:
                a, b = lo[:2], hi[:2]
                if (a < self.ilo - eps).any() or (b > self.ihi + eps).any():
                    return False
                if any(
                    (a < t1 + _CLEAR).all() and (t0 < b + _CLEAR).all() for t0, t1 in self.taken
                ):
                    return False
                if any((a < d1).all() and (d0 < b).all() for d0, d1 in self.doors):
                    return False
                if hi[2] > _TALL and (a < khi).all() and (klo < b).all():
                    return False
        return True

    def place(self, rng, parts, mode: str, tries: int = 100):
        """Put the piece ``parts`` (``[(class, [(lo, hi), ...]), ...]``, local frame) where it
        fits: ``"wall"`` (its v = 0 side against a wall), ``"corner"`` (also its u = 0 end
        against the next wall) or ``"free"`` (at least 0.45 m off the walls). Returns the
        world boxes, or None when no try fits."""
        lo = np.array([b[0] for _, bs in parts for b in bs], float)
        hi = np.array([b[1] for _, bs in parts for b in bs], float)
        s = np.array([lo[:, 0].min(), lo[:, 1].min(), 0.0])
        parts = [(c, [(np.array(a) - s, np.array(b) - s) for a, b in bs]) for c, bs in parts]
        w, d = hi[:, 0].max() - s[0], hi[:, 1].max() - s[1]
        for _ in range(tries):
            side = int(rng.integers(4))
            L, across = self.lengths(side)
            if mode == "free":
                a_hi, b_hi = L - w - 0.45, across - d - 0.45
                if a_hi < 0.45 or b_hi < 0.45:
                    continue
                a, b = rng.uniform(0.45, a_hi), rng.uniform(0.45, b_hi)
            elif w + 2 * _GAP > L or d + _GAP > across:
                continue
            elif mode == "corner":
                a, b = _GAP, _GAP
            else:
                a, b = rng.uniform(_GAP, L - w - _GAP), _GAP
            placed = self.to_world(parts, side, round(float(a), 2), round(float(b), 2))
            if self.fits(placed):
                self.taken += [(lo[:2], hi[:2]) for _, bs in placed for lo, hi in bs]
                return placed
        return None


def _chair(u, v, back):
    """A chair's boxes: seat 0.4 x 0.4 x 0.45 m with its corner at ``(u, v)``, back (0.9 m
    high) on side ``back`` of the seat: ``"v0"``, ``"v1"``, ``"u0"`` or ``"u1"``."""
    seat = _B(u, v, 0, u + 0.4, v + 0.4, 0.45)
    backs = {"v0": _B(u, v, 0.45, u + 0.4, v + 0.05, 0.9),
             "v1": _B(u, v + 0.35, 0.45, u + 0.4, v + 0.4, 0.9),
             "u0": _B(u, v, 0.45, u + 0.05, v + 0.4, 0.9),
             "u1": _B(u + 0.35, v, 0.45, u + 0.4, v + 0.4, 0.9)}  # fmt: skip
    return [seat, backs[back]]


def _stool(u, v):
    """A bar stool (the chair's look-alike): a 0.36 m seat at 0.6-0.65 m on a post."""
    return [_B(u, v, 0.6, u + 0.36, v + 0.36, 0.65),
            _B(u + 0.13, v + 0.13, 0, u + 0.23, v + 0.23, 0.6)]  # fmt: skip


def _bench(w, u=0.0, v=0.0):
    """A bench ``w`` m long (the coffee table's look-alike): a 0.38 m deep slab on two ends."""
    d = 0.38
    return [_B(u, v, 0.4, u + w, v + d, 0.45), _B(u, v, 0, u + 0.05, v + d, 0.4),
            _B(u + w - 0.05, v, 0, u + w, v + d, 0.4)]  # fmt: skip


def _floor_lamp(rng):
    pole = _r(rng, 1.3, 1.5)
    return [_B(0.2, 0.2, 0, 0.26, 0.26, pole), _B(0, 0, pole, 0.46, 0.46, pole + 0.35)]


def _plant(rng):
    return [_B(0.1, 0.1, 0, 0.5, 0.5, 0.4), _B(0, 0, 0.4, 0.6, 0.6, _r(rng, 1.0, 1.3))]


def _box(rng, name, w, d, h):
    """A one-box piece of class ``name``, sizes ``(lo, hi)`` ranges in metres."""
    return [(name, [_B(0, 0, 0, _r(rng, *w), _r(rng, *d), _r(rng, *h))])]


def _choose(rng) -> dict[str, list[str]]:
    """What each room gets: a list of tokens per room (class names, repeated per instance,
    and ``"table lamp"``, ``"foot bench"``, ``"desk chair"``, ``"floor lamp"``)."""
    p = rng.random
    liv: list[str] = []
    kit: list[str] = []
    bed: list[str] = []
    bath: list[str] = []
    for name, q in (("sofa", 0.85), ("coffee table", 0.7), ("tv stand", 0.75)):
        if p() < q:
            liv.append(name)
    if "tv stand" in liv and p() < 0.85:
        liv.append("television")
    if p() < 0.7:
        liv += ["armchair"] * (2 if p() < 0.45 else 1)
    if p() < 0.6:
        liv.append("bookshelf")
    if p() < 0.7:
        liv += ["lamp"] * (2 if p() < 0.4 else 1)
    if p() < 0.6:
        liv.append("potted plant")
    kitchen = (("kitchen counter", 0.95), ("stove", 0.8), ("microwave", 0.6),
               ("refrigerator", 0.85), ("dining table", 0.85), ("potted plant", 0.3))  # fmt: skip
    for name, q in kitchen:
        if p() < q:
            kit.append(name)
    if p() < 0.95:
        bed.append("bed")
        bed += ["pillow"] * int(rng.choice(3, p=[0.1, 0.45, 0.45]))
        bed += ["nightstand"] * int(rng.choice(3, p=[0.15, 0.25, 0.6]))
        if "nightstand" in bed and p() < 0.4:
            bed.append("table lamp")
    for name, q in (("wardrobe", 0.7), ("desk", 0.6), ("floor lamp", 0.2), ("potted plant", 0.2)):
        if p() < q:
            bed.append(name)
    if "desk" in bed and p() < 0.5:
        bed.append("desk chair")
    for name, q in (("bathtub", 0.7), ("toilet", 0.9), ("washbasin", 0.85)):
        if p() < q:
            bath.append(name)
    # the look-alikes: each with even odds, at least three
    dis = [d for d in DISTRACTORS if p() < 0.5]
    rest = [d for d in DISTRACTORS if d not in dis]
    while len(dis) < 3:
        dis.append(rest.pop(int(rng.integers(len(rest)))))
    for d in DISTRACTORS:
        if d not in dis:
            continue
        if d == "stool":
            kit += ["stool"] * int(rng.integers(1, 4))
        elif d == "oven":
            kit.append("oven")
        elif d in ("side table", "ottoman"):
            liv.append(d)
        elif d == "dresser":
            bed.append(d)
        elif d == "bench":
            if "bed" in bed and p() < 0.6:
                bed.append("foot bench")
            else:
                (bed if p() < 0.5 else liv).append("bench")
        elif d == "shelf":
            [liv, kit, bath][int(rng.choice(3, p=[0.5, 0.25, 0.25]))].append("shelf")
    return {"living room": liv, "kitchen": kit, "bedroom": bed, "bathroom": bath}


def _furnish_living(rng, want, put):
    if "sofa" in want:
        w, d = _r(rng, 1.8, 2.4), _r(rng, 0.85, 0.95)
        parts = [("sofa", [_B(0, 0, 0, w, d, 0.45), _B(0, 0, 0.45, w, 0.25, 0.9)])]
        if "coffee table" in want:  # in front of the sofa
            cw, cd = _r(rng, 0.9, 1.2), _r(rng, 0.5, 0.7)
            u0, v0 = round((w - cw) / 2, 2), d + _r(rng, 0.35, 0.5)
            parts.append(("coffee table", [_B(u0, v0, 0, u0 + cw, v0 + cd, 0.42)]))
        if "side table" in want:  # beside it
            s, h = _r(rng, 0.45, 0.55), _r(rng, 0.5, 0.6)
            u0 = w + 0.1 if _chance(rng) else -0.1 - s
            parts.append(("side table", [_B(u0, 0, 0, u0 + s, s, h)]))
        if not put(parts, "wall"):
            put(parts[:1], "wall")
    else:
        if "coffee table" in want:
            put(_box(rng, "coffee table", (0.9, 1.2), (0.5, 0.7), (0.42, 0.42)), "free")
        if "side table" in want:
            put(_box(rng, "side table", (0.45, 0.55), (0.45, 0.55), (0.5, 0.6)), "wall")
    if "tv stand" in want:
        w, d = _r(rng, 1.2, 1.8), _r(rng, 0.4, 0.5)
        parts = [("tv stand", [_B(0, 0, 0, w, d, 0.5)])]
        if "television" in want:
            m, th = _r(rng, 0.1, 0.25), _r(rng, 0.55, 0.75)
            parts.append(("television", [_B(m, 0.05, 0.5, w - m, 0.2, 0.5 + th)]))
        put(parts, "wall")
    for _ in range(want.count("armchair")):
        arm = [("armchair", [_B(0, 0, 0, 0.8, 0.8, 0.45), _B(0, 0, 0.45, 0.8, 0.2, 0.95)])]
        put(arm, "wall" if _chance(rng, 0.6) else "free")
    if "ottoman" in want:
        s = _r(rng, 0.55, 0.65)
        put([("ottoman", [_B(0, 0, 0, s, s, 0.42)])], "free")
    if "bookshelf" in want:
        put(_box(rng, "bookshelf", (0.8, 1.2), (0.35, 0.45), (1.8, 2.0)), "wall")
    for _ in range(want.count("lamp")):
        put([("lamp", _floor_lamp(rng))], "corner" if _chance(rng) else "wall")
    for _ in range(want.count("potted plant")):
        put([("potted plant", _plant(rng))], "corner" if _chance(rng, 0.6) else "wall")
    if "bench" in want:
        put([("bench", _bench(_r(rng, 1.1, 1.5)))], "wall")
    if "shelf" in want:
        put(_box(rng, "shelf", (0.8, 1.1), (0.3, 0.35), (1.2, 1.5)), "wall")


def _furnish_kitchen(rng, want, put):
    stools = want.count("stool")
    if "kitchen counter" in want:
        w, ell = _r(rng, 1.6, 2.6), _chance(rng, 0.4)
        parts = [("kitchen counter", [_B(0, 0, 0, w, 0.6, 0.9)])]
        if ell:  # an L: a second run along the next wall, from the corner
            parts[0][1].append(_B(0, 0.6, 0, 0.6, 0.6 + _r(rng, 0.6, 1.2), 0.9))
        u_lo, u_hi = (0.7 if ell else 0.1), w - 0.1
        on = [c for c in ("stove", "microwave") if c in want]
        rng.shuffle(on)
        size = {"stove": 0.6, "microwave": 0.5}
        while on and sum(size[c] for c in on) + 0.1 * (len(on) - 1) > u_hi - u_lo:
            on.pop()
        slack = u_hi - u_lo - sum(size[c] for c in on) - 0.1 * max(len(on) - 1, 0)
        u = u_lo
        for c, g in zip(on, rng.dirichlet(np.ones(len(on) + 1))[: len(on)], strict=True):
            u = round(u + slack * g, 2)
            if c == "stove":
                parts.append(("stove", [_B(u, 0.05, 0.9, u + 0.6, 0.55, 0.95)]))
            else:
                parts.append(("microwave", [_B(u, 0.1, 0.9, u + 0.5, 0.5, 1.2)]))
            u += size[c] + 0.1
        for i in range(stools):  # bar stools along the counter's front
            us = u_lo + 0.05 + 0.55 * i
            if us + 0.36 <= w:
                parts.append(("stool", _stool(us, 0.8)))
        stools = 0 if any(c == "stool" for c, _ in parts) else stools
        if not put(parts, "corner" if ell else "wall"):
            put(parts[:1], "wall")
    for _ in range(stools):
        put([("stool", _stool(0, 0))], "wall")
    if "refrigerator" in want:
        put(_box(rng, "refrigerator", (0.7, 0.8), (0.7, 0.7), (1.8, 1.9)),
            "corner" if _chance(rng, 0.6) else "wall")  # fmt: skip
    if "oven" in want:  # a free-standing oven: the stove's and the microwave's look-alike
        put([("oven", [_B(0, 0, 0, 0.6, 0.6, 0.85), _B(0.05, 0.6, 0.1, 0.55, 0.63, 0.75)])],
            "wall")  # fmt: skip
    if "dining table" in want:
        tw, td, top = _r(rng, 1.0, 1.4), _r(rng, 0.7, 0.9), _r(rng, 0.72, 0.76)
        t0 = tv = 0.55  # the table's corner in the piece's frame (room for chairs round it)
        legs = [_B(t0 + x, tv + y, 0, t0 + x + 0.06, tv + y + 0.06, top - 0.04)
                for x in (0, round(tw - 0.06, 2)) for y in (0, round(td - 0.06, 2))]  # fmt: skip
        parts = [("dining table", [_B(t0, tv, top - 0.04, t0 + tw, tv + td, top), *legs])]
        per = 2 if tw >= 1.15 and _chance(rng, 0.7) else 1
        us = [t0 + tw / 2 - 0.2] if per == 1 else [t0 + tw / 4 - 0.2, t0 + 3 * tw / 4 - 0.2]
        us = [round(u, 2) for u in us]
        near = [("chair", _chair(u, tv - 0.55, "v0")) for u in us]
        far = [("chair", _chair(u, tv + td + 0.15, "v1")) for u in us] if _chance(rng, 0.8) else []
        mid = round(tv + td / 2 - 0.2, 2)
        ends = [("chair", _chair(t0 - 0.55, mid, "u0"))] if _chance(rng, 0.3) else []
        if _chance(rng, 0.3):
            ends.append(("chair", _chair(t0 + tw + 0.15, mid, "u1")))
        # the whole group in the open; else fewer chairs; else against a wall with chairs on
        # one long side only (a piece stands on its own v = 0 edge, whatever that is)
        tries = [(near + far + ends, "free"), (near + far, "free"), (far or near, "free"),
                 (far or near, "wall"), ([], "free"), ([], "wall")]  # fmt: skip
        for chairs, mode in tries:
            if put(parts + chairs, mode):
                break
    for _ in range(want.count("potted plant")):
        put([("potted plant", _plant(rng))], "corner")
    if "shelf" in want:
        put(_box(rng, "shelf", (0.8, 1.1), (0.3, 0.35), (1.2, 1.5)), "wall")


def _furnish_bedroom(rng, want, put):
    if "bed" in want:
        w, L = _r(rng, 1.4, 1.8), _r(rng, 1.9, 2.1)
        parts = [("bed", [_B(0, 0, 0, w, L, 0.5), _B(0, 0, 0.5, w, 0.1, 1.0)])]
        n = want.count("pillow")
        if n == 1:
            parts.append(("pillow", [_B(0.15, 0.15, 0.5, w - 0.15, 0.6, 0.62)]))
        elif n == 2:
            h = round((w - 0.4) / 2, 2)
            parts += [("pillow", [_B(0.15, 0.15, 0.5, 0.15 + h, 0.6, 0.62)]),
                      ("pillow", [_B(w - 0.15 - h, 0.15, 0.5, w - 0.15, 0.6, 0.62)])]  # fmt: skip
        sides = [-0.6, w + 0.1][: want.count("nightstand")]
        if len(sides) == 1 and _chance(rng):
            sides = [w + 0.1]
        lamp = "table lamp" in want
        for u in sides:
            parts.append(("nightstand", [_B(u, 0.05, 0, u + 0.5, 0.5, 0.55)]))
            if lamp:  # a table lamp on the first nightstand
                c, lamp = u + 0.25, False
                stem = _B(c - 0.02, 0.25, 0.55, c + 0.02, 0.29, 0.82)
                parts.append(("lamp", [stem, _B(c - 0.14, 0.13, 0.82, c + 0.14, 0.41, 1.07)]))
        if "foot bench" in want:
            parts.append(("bench", _bench(round(w - 0.3, 2), 0.15, L + 0.15)))
        if not put(parts, "wall"):
            if not put([q for q in parts if q[0] != "bench"], "wall"):
                put(parts[:1], "wall")
    if "wardrobe" in want:
        put(_box(rng, "wardrobe", (1.0, 1.4), (0.6, 0.6), (2.0, 2.2)),
            "corner" if _chance(rng) else "wall")  # fmt: skip
    if "dresser" in want:  # a wide chest of drawers: the nightstand's and wardrobe's look-alike
        dw, dd, dh = _r(rng, 1.0, 1.3), _r(rng, 0.45, 0.5), _r(rng, 0.8, 0.95)
        put([("dresser", [_B(0.02, 0, 0, dw - 0.02, dd, dh - 0.03),
                          _B(0, 0, dh - 0.03, dw, dd + 0.02, dh)])], "wall")  # fmt: skip
    if "desk" in want:
        dw, dd = _r(rng, 1.0, 1.4), 0.6
        parts = [("desk", [_B(0, 0, 0.72, dw, dd, 0.76), _B(0, 0, 0, 0.05, dd, 0.72),
                           _B(dw - 0.05, 0, 0, dw, dd, 0.72)])]  # fmt: skip
        if "desk chair" in want:
            parts.append(("chair", _chair(round(dw / 2 - 0.2, 2), dd + 0.1, "v1")))
        if not put(parts, "wall"):
            put(parts[:1], "wall")
    if "bench" in want:
        put([("bench", _bench(_r(rng, 1.1, 1.5)))], "wall")
    if "floor lamp" in want:
        put([("lamp", _floor_lamp(rng))], "corner")
    for _ in range(want.count("potted plant")):
        put([("potted plant", _plant(rng))], "corner")


def _furnish_bathroom(rng, want, put):
    if "bathtub" in want:
        put(_box(rng, "bathtub", (1.5, 1.7), (0.7, 0.75), (0.55, 0.55)), "corner")
    if "toilet" in want:
        tw, td = _r(rng, 0.45, 0.5), _r(rng, 0.5, 0.6)
        put([("toilet", [_B(0, 0, 0, tw, td, 0.42), _B(0, 0, 0.42, tw, 0.15, 0.85)])], "wall")
    if "washbasin" in want:
        bw, bd = _r(rng, 0.5, 0.6), _r(rng, 0.35, 0.45)
        c = round(bw / 2, 2)
        put([("washbasin", [_B(c - 0.1, 0, 0, c + 0.1, 0.2, 0.7), _B(0, 0, 0.7, bw, bd, 0.85)])],
            "wall")  # fmt: skip
    if "shelf" in want:
        put(_box(rng, "shelf", (0.8, 1.1), (0.3, 0.35), (1.2, 1.5)), "wall")


_FURNISH = {"living room": _furnish_living, "kitchen": _furnish_kitchen,
            "bedroom": _furnish_bedroom, "bathroom": _furnish_bathroom}  # fmt: skip


def _wall_run(boxes, along: int, pos: float, t0: float, t1: float, doors, H: float) -> None:
    """Wall boxes (structure) along axis ``along`` (0: x, 1: y) at ``pos`` on the other axis,
    from ``t0`` to ``t1`` m, with 1 m doorways starting at ``doors`` (2.1 m high, lintel
    above)."""
    h2 = WALL / 2

    def box(a, b, z0):
        lo, hi = [0.0, 0.0, z0], [0.0, 0.0, H]
        lo[along], hi[along] = a, b
        lo[1 - along], hi[1 - along] = pos - h2, pos + h2
        boxes.append((lo, hi, "wall", 0))

    cuts = sorted(doors)
    a = t0
    for d in cuts:
        box(a, d, 0.0)
        box(d, d + _DOOR, 2.1)
        a = d + _DOOR
    box(a, t1, 0.0)


def _home(rng, layout: int) -> Apartment | None:
    """One try at generated layout ``layout``: None when it misses what every layout has (each
    room 2+ objects, 3+ distractor classes, a class with 2+ instances)."""
    W, D, H = _r(rng, 7.0, 10.0), _r(rng, 5.0, 8.0), _r(rng, 2.5, 2.8)
    xw = round(W * float(rng.uniform(0.5, 0.6)), 2)  # living | kitchen
    xw2 = round(W * float(rng.uniform(0.55, 0.7)), 2)  # bedroom | bathroom
    yw = round(D * float(rng.uniform(0.5, 0.6)), 2)  # front | back
    h2 = WALL / 2
    boxes: list[tuple[list, list, str, int]] = [
        ([-WALL, -WALL, -WALL], [W + WALL, D + WALL, 0.0], "floor", 0),
        ([-WALL, -WALL, H], [W + WALL, D + WALL, H + WALL], "ceiling", 0),
        ([-WALL, -WALL, 0], [0, D + WALL, H], "wall", 0),
        ([W, -WALL, 0], [W + WALL, D + WALL, H], "wall", 0),
        ([0, -WALL, 0], [W, 0, H], "wall", 0),
        ([0, D, 0], [W, D + WALL, H], "wall", 0),
    ]
    ya = _r(rng, 0.3, yw - h2 - 0.3 - _DOOR)  # living | kitchen
    yb = _r(rng, yw + h2 + 0.3, D - 0.3 - _DOOR)  # bedroom | bathroom
    xa = _r(rng, 0.3, min(xw, xw2) - h2 - 0.3 - _DOOR)  # living | bedroom
    xc = [_r(rng, max(xw, xw2) + h2 + 0.3, W - 0.3 - _DOOR)] if _chance(rng) else []
    _wall_run(boxes, 1, xw, 0.0, yw - h2, [ya], H)
    _wall_run(boxes, 1, xw2, yw + h2, D, [yb], H)
    _wall_run(boxes, 0, yw, 0.0, W, [xa, *xc], H)
    # doorway clear zones, 0.9 m deep on both sides, 0.15 m wider than the door
    zones = [
        (np.array([xw - h2 - 0.9, ya - 0.15]), np.array([xw + h2 + 0.9, ya + _DOOR + 0.15])),
        (np.array([xw2 - h2 - 0.9, yb - 0.15]), np.array([xw2 + h2 + 0.9, yb + _DOOR + 0.15])),
    ]
    zones += [(np.array([x - 0.15, yw - h2 - 0.9]), np.array([x + _DOOR + 0.15, yw + h2 + 0.9]))
              for x in (xa, *xc)]  # fmt: skip
    rooms = [_Room("living room", (0, 0), (xw, yw), (0, 0), (xw - h2, yw - h2)),
             _Room("kitchen", (xw, 0), (W, yw), (xw + h2, 0), (W, yw - h2)),
             _Room("bedroom", (0, yw), (xw2, D), (0, yw + h2), (xw2 - h2, D)),
             _Room("bathroom", (xw2, yw), (W, D), (xw2 + h2, yw + h2), (W, D))]  # fmt: skip
    want = _choose(rng)
    objects: list[dict] = []
    per_room = []
    for room in rooms:
        room.doors = zones
        n0 = len(objects)

        def put(parts, mode, room=room):
            placed = room.place(rng, parts, mode)
            if placed is None:
                return False
            for name, bs in placed:
                inst = len(objects) + 1
                wb = [[lo.tolist(), hi.tolist()] for lo, hi in bs]
                objects.append({"class": name, "instance": inst, "boxes": wb})
                boxes.extend((lo.tolist(), hi.tolist(), name, inst) for lo, hi in bs)
            return True

        _FURNISH[room.name](rng, want[room.name], put)
        per_room.append(len(objects) - n0)
    names = [o["class"] for o in objects]
    if (min(per_room) < 2 or len({n for n in names if n in DISTRACTORS}) < 3
            or max(names.count(n) for n in set(names)) < 2):  # fmt: skip
        return None
    # mirror the plan at random, so that the living room is not always at the origin
    flip = np.array([_chance(rng), _chance(rng), False])
    S = np.array([W, D, 0.0])

    def mirror(lo, hi):
        lo, hi = np.asarray(lo, float), np.asarray(hi, float)
        return (np.round(np.where(flip, S - hi, lo), 4).tolist(),
                np.round(np.where(flip, S - lo, hi), 4).tolist())  # fmt: skip

    boxes = [(*mirror(lo, hi), name, inst) for lo, hi, name, inst in boxes]
    for o in objects:
        o["boxes"] = [list(mirror(lo, hi)) for lo, hi in o["boxes"]]
    room_list = []
    for room in rooms:
        lo, hi = mirror([*room.lo, 0.0], [*room.hi, H])
        room_list.append((room.name, lo, hi))
    lo = np.array([b[0] for b in boxes], np.float64)
    hi = np.array([b[1] for b in boxes], np.float64)
    assert (hi > lo).all()
    cls = np.array([ALL_CLASSES.index(b[2]) for b in boxes], np.int32)
    inst = np.array([b[3] for b in boxes], np.int32)
    return Apartment(lo, hi, cls, inst, objects, room_list, list(ALL_CLASSES), (W, D, H), layout)


def build_apartment(layout: int = 0) -> Apartment:
    """The home of number ``layout``: 0 is the fixed apartment (its arrays never change), k >= 1
    a generated home, the same for the same k on every machine (see the module docstring)."""
    if layout == 0:
        return _fixed_apartment()
    if layout < 0:
        raise ValueError(f"layout must be >= 0, got {layout}")
    rng = np.random.default_rng(layout)
    for _ in range(500):
        apt = _home(rng, layout)
        if apt is not None:
            return apt
    raise RuntimeError(f"layout {layout}: no try gave a complete home")  # pragma: no cover


def rearranged(apt: Apartment, seed: int = 0, clearance: float = 0.15
               ) -> tuple[Apartment, dict[str, dict]]:  # fmt: skip
    """``apt`` after someone tidied up: one object **moved** (slid across the floor of its room
    to a free place), one **gone** and one **new** (a copy of an object of another class,
    set down at a free place of another room), chosen at random from ``seed`` among the
    objects that stand on the floor and are small enough to carry (footprint <= 1 m^2, at
    most 1.3 m high). A free place keeps ``clearance`` metres from every other object's boxes
    and from its room's walls, and stays out of the camera walk's ring around the room's
    centre (:func:`trajectory`). Returns ``(after, changes)``: ``changes["moved"|"gone"|
    "new"]`` = ``{"class", "instance", "before": [lo, hi] | None, "after": [lo, hi] |
    None}`` (the object's bounding box, metres, world frame). The new object's instance id
    is one past the largest."""
    rng = np.random.default_rng([apt.layout, seed, 0x7D1])

    def extent(o):
        b = np.asarray(o["boxes"], np.float64)
        return b[:, 0].min(0), b[:, 1].max(0)

    def room_of(lo, hi):
        c = (lo + hi) / 2
        for r in apt.rooms:
            if r[1][0] <= c[0] <= r[2][0] and r[1][1] <= c[1] <= r[2][1]:
                return r
        return None

    def small(o):
        lo, hi = extent(o)
        d = hi - lo
        return abs(lo[2]) < 1e-6 and d[0] * d[1] <= 1.0 and d[2] <= 1.3 and room_of(lo, hi)

    movable = [o for o in apt.objects if small(o)]
    if len(movable) < 3:
        raise ValueError(f"layout {apt.layout}: fewer than 3 objects to rearrange")
    for _ in range(20):  # a triple whose moved and new objects find a free place
        i_move, i_gone, i_copy = rng.choice(len(movable), 3, replace=False)
        try:
            return _rearrange(apt, rng, movable[i_move], movable[i_gone], movable[i_copy],
                              clearance, extent, room_of)  # fmt: skip
        except ValueError:
            continue
    raise ValueError(f"layout {apt.layout}: no free places to rearrange it")


def _rearrange(apt, rng, moved, gone, copied, clearance, extent, room_of):
    """:func:`rearranged` with its three objects chosen (ValueError: no free place)."""
    keep = ~np.isin(apt.inst, [gone["instance"]])
    lo_b, hi_b, cls, inst = apt.lo[keep], apt.hi[keep], apt.cls[keep], apt.inst[keep]
    objects = [dict(o) for o in apt.objects if o["instance"] != gone["instance"]]
    structure = np.isin(cls, [apt.classes.index(c) for c in STRUCTURE])

    def place(o, room, ignore: int):
        """A shift (dx, dy) putting object ``o`` at a free place of ``room``, or None."""
        lo, hi = extent(o)
        size = hi - lo
        (_, rlo, rhi) = room
        rlo, rhi = np.asarray(rlo, float), np.asarray(rhi, float)
        c, half = (rlo[:2] + rhi[:2]) / 2, (rhi[:2] - rlo[:2]) / 2
        others = ~structure & (inst != ignore)
        for _ in range(400):
            at = rng.uniform(rlo[:2] + clearance + 0.1, rhi[:2] - clearance - 0.1 - size[:2])
            nlo, nhi = np.r_[at, 0.0], np.r_[at + size[:2], size[2]]
            if np.all(np.abs((nlo[:2] + nhi[:2]) / 2 - c) < 0.45 * half + size[:2] / 2):
                continue  # the camera walks a ring of 0.3 x the half-extent round the centre
            hits = np.all((lo_b[others] < nhi + clearance) & (hi_b[others] > nlo - clearance),
                          axis=1)  # fmt: skip
            if not hits.any():
                return nlo[:2] - lo[:2]
        return None

    shift = place(moved, room_of(*extent(moved)), moved["instance"])
    if shift is None:
        raise ValueError(f"layout {apt.layout}: no free place to move a {moved['class']} to")
    sel = inst == moved["instance"]
    d3 = np.r_[shift, 0.0]
    lo_b, hi_b = lo_b.copy(), hi_b.copy()
    lo_b[sel] += d3
    hi_b[sel] += d3
    for o in objects:
        if o["instance"] == moved["instance"]:
            o["boxes"] = [[list(np.asarray(a) + d3), list(np.asarray(b) + d3)]
                          for a, b in o["boxes"]]  # fmt: skip
    other_rooms = [r for r in apt.rooms if r is not room_of(*extent(copied))] or apt.rooms
    new_id = int(apt.inst.max()) + 1
    shift2 = None
    for r in rng.permutation(len(other_rooms)):
        shift2 = place(copied, other_rooms[r], -1)
        if shift2 is not None:
            break
    if shift2 is None:
        raise ValueError(f"layout {apt.layout}: no free place for a new {copied['class']}")
    d3b = np.r_[shift2, 0.0]
    src = apt.inst == copied["instance"]
    lo_b = np.concatenate([lo_b, apt.lo[src] + d3b])
    hi_b = np.concatenate([hi_b, apt.hi[src] + d3b])
    cls = np.concatenate([cls, apt.cls[src]])
    inst = np.concatenate([inst, np.full(src.sum(), new_id, inst.dtype)])
    objects.append({"class": copied["class"], "instance": new_id,
                    "boxes": [[list(np.asarray(a) + d3b), list(np.asarray(b) + d3b)]
                              for a, b in copied["boxes"]]})  # fmt: skip
    after = Apartment(lo=lo_b, hi=hi_b, cls=cls, inst=inst, objects=objects, rooms=apt.rooms,
                      classes=apt.classes, size=apt.size, layout=apt.layout)  # fmt: skip

    def box(o, d=None):
        lo, hi = extent(o)
        d = np.zeros(3) if d is None else d
        return [(lo + d).tolist(), (hi + d).tolist()]

    changes = {
        "moved": {"class": moved["class"], "instance": moved["instance"],
                  "before": box(moved), "after": box(moved, d3)},
        "gone": {"class": gone["class"], "instance": gone["instance"], "before": box(gone),
                 "after": None},
        "new": {"class": copied["class"], "instance": new_id, "before": None,
                "after": box(copied, d3b)},
    }  # fmt: skip
    return after, changes


def make_K(width: int, height: int) -> np.ndarray:
    """Pinhole intrinsics with a ~70 degree horizontal field of view (pixels)."""
    f = 0.7 * width
    return np.array([[f, 0, (width - 1) / 2], [0, f, (height - 1) / 2], [0, 0, 1.0]])


def look_pose(position, yaw: float, pitch: float) -> np.ndarray:
    """Camera-to-world ``[4,4]`` (OpenCV axes) at ``position`` looking along ``yaw`` (radians
    from +x towards +y) and ``pitch`` (radians, negative = down), world z up."""
    f = np.array([np.cos(yaw) * np.cos(pitch), np.sin(yaw) * np.cos(pitch), np.sin(pitch)])
    r = np.cross(f, [0.0, 0.0, 1.0])
    r /= np.linalg.norm(r)
    d = np.cross(f, r)
    T = np.eye(4)
    T[:3, :3] = np.stack([r, d, f], axis=1)
    T[:3, 3] = position
    return T


def trajectory(frames: int, seed: int = 0, apt: Apartment | None = None) -> list[np.ndarray]:
    """``frames`` camera-to-world ``[4,4]`` poses through the rooms of ``apt`` (default: layout
    0): a loop through each room in turn (frames split by room area), looking across the room
    with a sway, at 1.2-1.6 m, pitched 10-35 degrees down."""
    rng = np.random.default_rng(seed)
    apt = build_apartment() if apt is None else apt
    areas = np.array([(hi[0] - lo[0]) * (hi[1] - lo[1]) for _, lo, hi in apt.rooms])
    counts = np.floor(frames * areas / areas.sum()).astype(int)
    counts[: frames - counts.sum()] += 1
    poses = []
    for (_, lo, hi), n in zip(apt.rooms, counts, strict=True):
        c = (np.array(lo[:2]) + np.array(hi[:2])) / 2
        half = (np.array(hi[:2]) - np.array(lo[:2])) / 2
        phase = rng.uniform(0, 2 * np.pi)
        for k in range(n):
            th = phase + 2 * np.pi * k / max(n, 1)
            pos = np.array([*(c + 0.3 * half * [np.cos(th), np.sin(th)]),
                            1.4 + 0.2 * np.sin(3 * th) + 0.02 * rng.standard_normal()])  # fmt: skip
            yaw = th + np.pi + 0.7 * np.sin(2 * th + 0.5) + 0.05 * rng.standard_normal()
            pitch = -np.deg2rad(22 + 12 * np.sin(5 * th))
            poses.append(look_pose(pos, yaw, pitch))
    return poses


def render_view(apt: Apartment, K: np.ndarray, pose: np.ndarray, width: int, height: int):
    """Ray-cast one view.

    Returns:
        ``(depth [H,W] float64 metres (camera z; 0 = no hit), cls [H,W] int32, inst [H,W]
        int32, rgb [H,W,3] uint8)``.
    """
    v, u = np.mgrid[0:height, 0:width].astype(np.float64)
    dc = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones_like(u)], -1)
    R, o = pose[:3, :3], pose[:3, 3]
    dw = dc @ R.T  # world direction with camera z = 1, so the hit parameter t is the depth
    with np.errstate(divide="ignore"):
        inv = [1.0 / dw[..., a] for a in range(3)]
    best = np.full((height, width), np.inf)
    hit = np.full((height, width), -1, np.int64)
    axis = np.zeros((height, width), np.int8)
    near = 0.05
    corners = np.array([[i, j, k] for i in (0, 1) for j in (0, 1) for k in (0, 1)], float)
    for b in range(len(apt.lo)):
        lo, hi = apt.lo[b], apt.hi[b]
        # screen-space bounds of the box when it lies wholly in front of the camera
        cw = lo + corners * (hi - lo)
        cc = (cw - o) @ R
        if (cc[:, 2] <= 0).all():
            continue
        r0, r1, c0, c1 = 0, height, 0, width
        if (cc[:, 2] > near).all():
            px = cc[:, 0] / cc[:, 2] * K[0, 0] + K[0, 2]
            py = cc[:, 1] / cc[:, 2] * K[1, 1] + K[1, 2]
            c0, c1 = max(0, int(np.floor(px.min()))), min(width, int(np.ceil(px.max())) + 1)
            r0, r1 = max(0, int(np.floor(py.min()))), min(height, int(np.ceil(py.max())) + 1)
            if c0 >= c1 or r0 >= r1:
                continue
        tn = tf = ax = None
        for a in range(3):
            ia = inv[a][r0:r1, c0:c1]
            t1 = (lo[a] - o[a]) * ia
            t2 = (hi[a] - o[a]) * ia
            n_, f_ = np.minimum(t1, t2), np.maximum(t1, t2)
            if tn is None:
                tn, tf, ax = n_, f_, np.zeros(n_.shape, np.int8)
            else:
                ax[n_ > tn] = a
                tn, tf = np.maximum(tn, n_), np.minimum(tf, f_)
        sub = best[r0:r1, c0:c1]
        ok = (tf >= tn) & (tn > near) & (tn < sub)
        sub[ok] = tn[ok]
        hit[r0:r1, c0:c1][ok] = b
        axis[r0:r1, c0:c1][ok] = ax[ok]
    found = hit >= 0
    depth = np.where(found, best, 0.0)
    cls = np.where(found, apt.cls[np.maximum(hit, 0)], 0).astype(np.int32)
    inst = np.where(found, apt.inst[np.maximum(hit, 0)], 0).astype(np.int32)
    pts = o + depth[..., None] * dw
    base = np.array([_COLOURS.get(n, (128, 128, 128)) for n in apt.classes], np.float64)
    col = base[cls]
    shade = np.array([0.78, 0.9, 1.0])[axis]  # faces facing x, y, z are lit differently
    tex = 1.0 + 0.12 * np.sin(2 * np.pi * (pts[..., 0] + 0.7 * pts[..., 1]) / 0.3) * np.cos(
        2 * np.pi * (pts[..., 2] - 0.4 * pts[..., 1]) / 0.45
    )
    tint = 1.0 + 0.06 * np.sin(1.7 * inst)  # instances of one class differ a little
    rgb = np.clip(col * (shade * tex * tint)[..., None], 0, 255)
    rgb[~found] = 0
    return depth, cls, inst, rgb.astype(np.uint8)


def _write_png(path: Path, img: np.ndarray) -> None:
    if img.ndim == 3:
        img = cv2.cvtColor(img, cv2.COLOR_RGB2BGR)
    if not cv2.imwrite(str(path), img):
        raise OSError(f"cannot write {path}")


def instance_visibility(
    apt: Apartment, frames: int = 120, width: int = 192, height: int = 144, seed: int = 0
) -> dict[int, int]:
    """``{instance: pixels}``: for every object instance of ``apt``, the most pixels it covers
    in any one view of the walk ``trajectory(frames, seed, apt)`` at ``width x height`` (0:
    never seen)."""
    K = make_K(width, height)
    best = {o["instance"]: 0 for o in apt.objects}
    for T in trajectory(frames, seed, apt):
        inst = render_view(apt, K, T, width, height)[2]
        ids, n = np.unique(inst[inst > 0], return_counts=True)
        for i, c in zip(ids.tolist(), n.tolist(), strict=True):
            best[i] = max(best[i], c)
    return best


def write_apartment(
    out: str | Path,
    frames: int = 40,
    width: int = 160,
    height: int = 120,
    seed: int = 0,
    color_format: str = "jpg",
    layout: int = 0,
    *,
    apt: Apartment | None = None,
    poses: list[np.ndarray] | None = None,
) -> Apartment:
    """Write a home's capture to ``out`` (see the module docstring); returns the layout.

    Args:
        frames: views along the walk (split over the four rooms by area).
        width, height: image size in pixels (colour, depth and labels alike).
        seed: seeds the walk's jitter (same seed, same files).
        color_format: ``"jpg"`` (quality 95) or ``"png"`` (lossless).
        layout: which home (:func:`build_apartment`): 0 the fixed apartment, k >= 1 generated.
        apt: a home of the caller's instead of ``layout``'s (e.g. one changed between two
            captures).
        poses: the camera-to-world ``[4,4]`` poses instead of :func:`trajectory`'s walk
            (``frames`` is then their number).
    """
    out = Path(out)
    apt = build_apartment(layout) if apt is None else apt
    poses = trajectory(frames, seed, apt) if poses is None else list(poses)
    frames = len(poses)
    K = make_K(width, height)
    for d in ("color", "depth", "pose", "intrinsic", "label-filt", "instance-filt"):
        (out / d).mkdir(parents=True, exist_ok=True)
    M = np.eye(4)
    M[:3, :3] = K
    for name in ("intrinsic_color.txt", "intrinsic_depth.txt"):
        np.savetxt(out / "intrinsic" / name, M)
    rows = ["id\traw_category\tcategory"]
    rows += [f"{i}\t{n}\t{n}" for i, n in enumerate(apt.classes) if i > 0]
    (out / "scannetv2-labels.combined.tsv").write_text("\n".join(rows) + "\n")
    for i, T in enumerate(poses):
        depth, cls, inst, rgb = render_view(apt, K, T, width, height)
        if color_format == "jpg":
            bgr = cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR)
            if not cv2.imwrite(str(out / "color" / f"{i}.jpg"), bgr,
                               [cv2.IMWRITE_JPEG_QUALITY, 95]):  # fmt: skip
                raise OSError(f"cannot write {out / 'color'}")
        else:
            _write_png(out / "color" / f"{i}.png", rgb)
        mm = np.clip(np.rint(depth * 1000), 0, 65535).astype(np.uint16)
        _write_png(out / "depth" / f"{i}.png", mm)
        np.savetxt(out / "pose" / f"{i}.txt", T)
        _write_png(out / "label-filt" / f"{i}.png", cls.astype(np.uint16))
        _write_png(out / "instance-filt" / f"{i}.png", inst.astype(np.uint16))
    meta = apt.to_json() | {"frames": frames, "width": width, "height": height, "seed": seed}
    (out / "apartment.json").write_text(json.dumps(meta, indent=1))
    return apt


# --- queries for the generated homes -----------------------------------------------------------

_BANK_KINDS = ("literal", "synonym", "descriptive", "functional")


def load_home_bank(path: str | Path | None = None) -> dict:
    """The query bank (default :data:`HOMES_QUERY_BANK`): ``{"classes": {class: {kind:
    [text, ...]}}, "absent": [text, ...]}``, kinds :data:`_BANK_KINDS`.

    Raises:
        ValueError: a class the homes do not have, an unknown kind, or an absent thing that is
            one of the classes.
    """
    p = Path(path) if path is not None else HOMES_QUERY_BANK
    bank = json.loads(p.read_text(encoding="utf-8"))
    for name, qs in bank["classes"].items():
        if name not in ALL_OBJECT_CLASSES:
            raise ValueError(f"{p}: {name!r} is no object class of the homes")
        if set(qs) - set(_BANK_KINDS):
            raise ValueError(f"{p}: {name!r}: kinds must be among {', '.join(_BANK_KINDS)}")
    bad = [t for t in bank["absent"] if t.removeprefix("a ").removeprefix("an ") in ALL_CLASSES]
    if bad:
        raise ValueError(f"{p}: absent things that are classes: {bad}")
    return bank


def home_split(layout: int) -> str:
    """``"calibration"`` for :data:`CALIBRATION_LAYOUTS`, ``"test"`` for every other generated
    layout (:data:`TEST_LAYOUTS` and any later one: held out, never used to choose)."""
    if layout < 1:
        raise ValueError("layout 0's queries are their own file, data/queries-apartment.json")
    return "calibration" if layout in CALIBRATION_LAYOUTS else "test"


def home_queries(apt: Apartment, bank: dict | str | Path | None = None) -> list[dict]:
    """The query list of a generated home, entries ``{"text", "kind", "expect", "split"}`` as
    :func:`clipfields.eval.queries.load_queries` reads them, drawn from the fixed ``bank``
    (:func:`load_home_bank`; chosen in advance, never tuned on results).

    Present queries: every bank query of each class the layout has (``expect`` = the class),
    by kind; then absent ones (``kind`` and ``expect`` ``"absent"``): the bank's absent things,
    then every query of each bank class the layout lacks. ``split``: :func:`home_split`.

    Raises:
        ValueError: layout 0 (its queries are ``data/queries-apartment.json``).
    """
    split = home_split(apt.layout)
    bank = bank if isinstance(bank, dict) else load_home_bank(bank)
    have = set(apt.object_classes)
    present, missing = [], []
    for kind in _BANK_KINDS:
        for name, qs in bank["classes"].items():
            for text in qs.get(kind, []):
                if name in have:
                    present.append({"text": text, "kind": kind, "expect": name, "split": split})
                else:
                    missing.append(text)
    absent = [*bank["absent"], *missing]
    return present + [{"text": t, "kind": "absent", "expect": "absent", "split": split}
                      for t in absent]  # fmt: skip


def write_home_queries(path: str | Path, apt: Apartment, bank=None) -> Path:
    """Write :func:`home_queries` of ``apt`` as a query file (``{"scene", "layout", "about",
    "queries"}``) to ``path``; returns the path."""
    path = Path(path)
    doc = {
        "scene": f"home-{apt.layout}",
        "layout": apt.layout,
        "about": f"Queries for generated home layout {apt.layout} (benchmarks.apartment), "
        "drawn from data/queries-homes.json by home_queries: the bank's queries of the classes "
        "the layout has, and as 'absent' its absent things and the queries of the classes it "
        f"lacks. Split '{home_split(apt.layout)}': layouts {list(CALIBRATION_LAYOUTS)} choose "
        f"settings, {list(TEST_LAYOUTS)} are reported and never used to choose anything.",
        "queries": home_queries(apt, bank),
    }
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(doc, indent=1) + "\n", encoding="utf-8")
    return path


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("out", help="folder to write the capture to")
    ap.add_argument("--layout", type=int, default=0,
                    help="0: the fixed apartment; k >= 1: generated home k")  # fmt: skip
    ap.add_argument("--frames", type=int, default=40)
    ap.add_argument("--width", type=int, default=160)
    ap.add_argument("--height", type=int, default=120)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--color-format", choices=("jpg", "png"), default="jpg")
    ap.add_argument("--queries", metavar="FILE", default=None,
                    help="also write the layout's query file (layouts >= 1)")  # fmt: skip
    a = ap.parse_args(argv)
    if a.layout < 0:
        ap.error("--layout must be >= 0")
    if a.queries and a.layout == 0:
        ap.error("--queries: layout 0's queries are data/queries-apartment.json")
    apt = write_apartment(a.out, a.frames, a.width, a.height, a.seed, a.color_format, a.layout)
    print(f"wrote layout {a.layout} ({len(apt.objects)} objects of {len(apt.object_classes)} "
          f"classes), {a.frames} frames ({a.width}x{a.height}) to {a.out}")  # fmt: skip
    if a.queries:
        write_home_queries(a.queries, apt)
        print(f"wrote {len(home_queries(apt))} queries to {a.queries}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
