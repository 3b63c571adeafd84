"""A generated room in two captures, for the memory that follows a changing home (issue 27:
``tests/test_update.py``, ``tests/test_server_observe.py``).

Between :data:`BEFORE` and :data:`AFTER` the chair moves across the room, the potted plant is
taken away and a lamp appears; the bookshelf stands where the second capture (its yaws
:data:`SECOND_YAWS`) never looks. :func:`two_captures` writes both as ScanNet-layout captures
with ground-truth labels (:func:`scenes.apartment.write_apartment`).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from scenes.apartment import APARTMENT_CLASSES, Apartment, look_pose, write_apartment

W, D, H = 5.0, 4.0, 2.5  # the room, metres
WALL = 0.1

BEFORE = {
    "sofa": ([0.3, 2.8, 0], [2.3, 3.7, 0.8]),
    "coffee table": ([1.0, 2.2, 0], [1.8, 2.6, 0.45]),
    "chair": ([3.8, 0.4, 0], [4.3, 0.9, 0.9]),
    "potted plant": ([0.4, 0.4, 0], [0.8, 0.8, 1.0]),
    "bookshelf": ([4.55, 2.6, 0], [4.95, 3.8, 1.8]),
}
AFTER = {
    **{k: v for k, v in BEFORE.items() if k not in ("chair", "potted plant")},
    "chair": ([2.4, 3.1, 0], [2.9, 3.6, 0.9]),  # moved across the room
    "lamp": ([0.4, 1.8, 0], [0.7, 2.1, 1.5]),  # new
}

# the second capture never turns towards the bookshelf (in view at yaws 340-80 degrees)
FIRST_YAWS = range(0, 360, 20)
SECOND_YAWS = range(90, 330, 20)


def room(objects: dict[str, tuple]) -> Apartment:
    """One ``W x D x H`` room (floor, ceiling, four walls) with ``objects``: ``{class:
    (lo, hi)}`` boxes (metres, world frame, z up), one instance each."""
    boxes = [([-WALL, -WALL, -WALL], [W + WALL, D + WALL, 0.0], "floor", 0),
             ([-WALL, -WALL, H], [W + WALL, D + WALL, H + WALL], "ceiling", 0),
             ([-WALL, -WALL, 0], [0, D + WALL, H], "wall", 0),
             ([W, -WALL, 0], [W + WALL, D + WALL, H], "wall", 0),
             ([0, -WALL, 0], [W, 0, H], "wall", 0),
             ([0, D, 0], [W, D + WALL, H], "wall", 0)]  # fmt: skip
    objs = []
    for i, (name, (lo, hi)) in enumerate(objects.items(), 1):
        boxes.append((lo, hi, name, i))
        objs.append({"class": name, "instance": i, "boxes": [[lo, hi]]})
    cls = APARTMENT_CLASSES
    return Apartment(
        lo=np.array([b[0] for b in boxes], np.float64),
        hi=np.array([b[1] for b in boxes], np.float64),
        cls=np.array([cls.index(b[2]) for b in boxes], np.int32),
        inst=np.array([b[3] for b in boxes], np.int32),
        objects=objs,
        rooms=[("living room", [0.0, 0.0, 0.0], [W, D, H])],
        size=(W, D, H),
    )


def poses(yaws_deg) -> list[np.ndarray]:
    """``[4,4]`` camera-to-world poses from the room's centre at two heights, looking outwards
    at each yaw (degrees), pitched down."""
    out = []
    for z, pitch in ((1.5, -30), (1.1, -15)):
        for y in yaws_deg:
            out.append(look_pose([W / 2, D / 2, z], np.deg2rad(y), np.deg2rad(pitch)))
    return out


def two_captures(root: Path, width: int = 128, height: int = 96, after: dict | None = None,
                 yaws=(FIRST_YAWS, SECOND_YAWS)) -> tuple[Apartment, Apartment]:  # fmt: skip
    """Write ``root/cap1`` (:data:`BEFORE`) and ``root/cap2`` (``after``, default
    :data:`AFTER`) at ``width x height`` pixels, from the poses of ``yaws`` (first, second);
    returns the two layouts."""
    a, b = room(BEFORE), room(AFTER if after is None else after)
    write_apartment(root / "cap1", width=width, height=height, apt=a, poses=poses(yaws[0]))
    write_apartment(root / "cap2", width=width, height=height, apt=b, poses=poses(yaws[1]))
    return a, b


def first_run(root: Path) -> tuple[Apartment, Apartment]:
    """The room's two captures at 128x96 (``root/cap1``, ``root/cap2``) and a run of the first
    with ``clipfields build``'s settings (``root/run``: ground-truth labels, no CLIP,
    ``TrainConfig()``); made once (``root/done`` marks it finished: a stopped one starts over).
    Returns the two layouts. The tests update copies of the run, never the run itself."""
    import shutil

    from clipfields.dataset import BuildConfig, build_dataset
    from clipfields.train import TrainConfig, train

    if not (root / "done").is_file():
        shutil.rmtree(root, ignore_errors=True)
        root.mkdir(parents=True)
        two_captures(root)
        ds = build_dataset(root / "cap1", root / "run" / "dataset",
                           BuildConfig(labels="gt", clip="none"), progress=False)  # fmt: skip
        train(ds.path, root / "run", TrainConfig(), None, progress=False)
        (root / "done").write_text("ok\n")
    return room(BEFORE), room(AFTER)
