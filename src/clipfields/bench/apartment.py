"""A room-scale labelled scene: a ray-cast four-room apartment in the ScanNet export layout.

The apartment (8 x 6 m, walls 2.6 m high, z up, metres) has a living room, a kitchen, a
bedroom and a bathroom joined by doorways, and 22 object classes besides ``wall``, ``floor``
and ``ceiling``; ``chair`` has four instances, ``nightstand`` and ``armchair`` two. Every object
is a union of axis-aligned boxes, so every pixel's depth, class and instance are exact: each
pixel's ray is intersected with every box (slab test), the nearest hit wins.

:func:`write_apartment` writes ``frames`` views at ``width x height`` along a walk through the
rooms (deterministic for a ``seed``)::

    color/N.jpg (or .png)        colour (class colour x face shading x a world-space texture)
    depth/N.png                  uint16 millimetres (camera z), same size and K as colour
    pose/N.txt                   4x4 camera-to-world, OpenCV axes
    intrinsic/intrinsic_{color,depth}.txt
    label-filt/N.png             uint16 class ids (index of APARTMENT_CLASSES; 0 unused)
    instance-filt/N.png          uint16 instance ids (0 = walls, floor, ceiling)
    scannetv2-labels.combined.tsv  id -> category (the reader's label_names)
    apartment.json               the layout: classes, objects (class, instance, boxes), rooms

It lives in the package (not only in the tests) because the room-scale benchmark
(:mod:`clipfields.bench.room`) builds it too; ``tests/scenes/apartment.py`` re-exports it.

CLI: ``python -m clipfields.bench.apartment OUT [--frames N] [--width W] [--height H] [--seed
S] [--color-format jpg|png]``.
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
}  # fmt: skip


@dataclass
class Apartment:
    """The layout: boxes ``lo/hi [B,3]`` (metres, world, z up), their class id ``cls [B]`` and
    instance id ``inst [B]`` (0 for structure), one entry per object instance in ``objects``
    (``{"class", "instance", "boxes": [[lo, hi], ...]}``) and the rooms (name, lo, hi)."""

    lo: np.ndarray
    hi: np.ndarray
    cls: np.ndarray
    inst: np.ndarray
    objects: list[dict]
    rooms: list[tuple[str, list[float], list[float]]]
    classes: list[str] = field(default_factory=lambda: list(APARTMENT_CLASSES))

    def to_json(self) -> dict:
        return {"classes": self.classes, "objects": self.objects,
                "rooms": [{"name": n, "lo": lo, "hi": hi} for n, lo, hi in self.rooms],
                "size_m": [WIDTH_M, DEPTH_M, HEIGHT_M]}  # fmt: skip

    def distance_to_class(self, xyz: np.ndarray, name: str) -> np.ndarray:
        """``[N]`` distance (m) from ``[N,3]`` points to the nearest box of class ``name``."""
        sel = self.cls == self.classes.index(name)
        p = np.asarray(xyz, np.float64)[:, None, :]
        d = np.maximum(np.maximum(self.lo[sel] - p, p - self.hi[sel]), 0.0)
        return np.sqrt((d * d).sum(-1)).min(1)

    def class_at(self, xyz: np.ndarray, tol: float = 0.03) -> np.ndarray:
        """``[N]`` class id of the nearest box to each point (-1 when none lies within ``tol``
        metres); structure loses to an object box at the same distance."""
        p = np.asarray(xyz, np.float64)[:, None, :]
        d = np.maximum(np.maximum(self.lo - p, p - self.hi), 0.0)
        d = np.sqrt((d * d).sum(-1))
        structure = np.isin(self.cls, [self.classes.index(s) for s in STRUCTURE])
        d = d + 1e-4 * structure  # on a shared face the object wins
        j = d.argmin(1)
        out = self.cls[j].astype(np.int64)
        out[d[np.arange(len(j)), j] > tol] = -1
        return out


def build_apartment() -> Apartment:
    """The fixed layout (see the module docstring). Rooms: living x 0-4.5, y 0-3.5; kitchen
    x 4.5-8, y 0-3.5; bedroom x 0-4.5, y 3.5-6; bathroom x 4.5-8, y 3.5-6."""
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


def trajectory(frames: int, seed: int = 0) -> list[np.ndarray]:
    """``frames`` camera-to-world poses: a loop through each room in turn (frames split by
    room area), looking across the room with a sway, at 1.2-1.6 m, pitched 10-35 degrees down."""
    rng = np.random.default_rng(seed)
    apt = build_apartment()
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


def write_apartment(
    out: str | Path,
    frames: int = 40,
    width: int = 160,
    height: int = 120,
    seed: int = 0,
    color_format: str = "jpg",
) -> Apartment:
    """Write the apartment's capture to ``out`` (see the module docstring); returns the layout.

    Args:
        frames: views along the walk (split over the four rooms by area).
        width, height: image size in pixels (colour, depth and labels alike).
        seed: seeds the walk's jitter (same seed, same files).
        color_format: ``"jpg"`` (quality 95) or ``"png"`` (lossless).
    """
    out = Path(out)
    apt = build_apartment()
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
    for i, T in enumerate(trajectory(frames, seed)):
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


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("out", help="folder to write the capture to")
    ap.add_argument("--frames", type=int, default=40)
    ap.add_argument("--width", type=int, default=160)
    ap.add_argument("--height", type=int, default=120)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--color-format", choices=("jpg", "png"), default="jpg")
    a = ap.parse_args(argv)
    write_apartment(a.out, a.frames, a.width, a.height, a.seed, a.color_format)
    print(f"wrote {a.frames} frames ({a.width}x{a.height}) to {a.out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
