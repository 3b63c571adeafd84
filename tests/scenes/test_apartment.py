"""The room-scale apartment generator, read back through ``clipfields.io`` (ScanNet layout)."""

from __future__ import annotations

import hashlib

import numpy as np
import pytest

from clipfields.geometry import unproject
from clipfields.io import detect_format, open_capture
from clipfields.labels.masks import GroundTruthSource
from scenes.apartment import (
    APARTMENT_CLASSES,
    OBJECT_CLASSES,
    build_apartment,
    trajectory,
    write_apartment,
)


@pytest.fixture(scope="module")
def small(tmp_path_factory):
    root = tmp_path_factory.mktemp("apt") / "apartment"
    apt = write_apartment(root, frames=24, width=96, height=72, seed=3, color_format="png")
    return root, apt


def test_layout_is_room_scale_with_many_classes_and_instances():
    apt = build_apartment()
    assert len(OBJECT_CLASSES) >= 15
    names = [o["class"] for o in apt.objects]
    assert set(names) == set(OBJECT_CLASSES)
    assert names.count("chair") == 4 and names.count("nightstand") == 2
    assert len({o["instance"] for o in apt.objects}) == len(apt.objects)
    assert len(apt.rooms) == 4
    # the walk never enters a box (a camera inside furniture or a wall would see nothing)
    for T in trajectory(200, seed=1):
        c = T[:3, 3]
        inside = ((apt.lo - 0.05 <= c) & (c <= apt.hi + 0.05)).all(1)
        assert not inside.any(), f"camera at {c} is inside box {np.flatnonzero(inside)}"


def test_reads_back_through_clipfields_io(small):
    root, apt = small
    assert detect_format(root) == "scannet"
    cap = open_capture(root, load_labels=True)
    assert len(cap) == 24
    assert cap.label_names == APARTMENT_CLASSES
    seen, seen_inst = set(), {}
    for f in cap:
        assert f.rgb.shape == (72, 96, 3) and f.depth.shape == (72, 96)
        sem, inst = f.labels["semantic"], f.labels["instance"]
        assert sem.shape == inst.shape == (72, 96)
        assert (f.depth > 0).all()  # a closed apartment: every ray hits something
        pts, flat = unproject(f.depth, f.K, f.pose)
        lab = sem.ravel()[flat]
        # every pixel's point lies on a box of its own class (mm depth quantisation)
        for c in np.unique(lab):
            d = apt.distance_to_class(pts[lab == c], APARTMENT_CLASSES[c])
            assert d.max() < 0.01, f"frame {f.index}: {APARTMENT_CLASSES[c]} {d.max():.4f} m"
        seen |= {APARTMENT_CLASSES[c] for c in np.unique(sem)}
        for c, i in zip(sem.ravel(), inst.ravel(), strict=True):
            if i:
                seen_inst.setdefault(APARTMENT_CLASSES[c], set()).add(int(i))
    assert set(OBJECT_CLASSES) <= seen
    assert len(seen_inst["chair"]) >= 2  # two instances of one class, told apart
    # the label source turns the maps into per-instance masks
    f = cap.read(0)
    insts = GroundTruthSource(cap)(f)
    objs = [x for x in insts if x.label not in ("wall", "floor", "ceiling")]
    assert objs and all(x.instance_id is not None for x in objs)
    assert all(x.instance_id is None for x in insts if x.label == "wall")


def test_deterministic_and_sized_by_parameters(tmp_path):
    def digest(root):
        h = hashlib.sha256()
        for p in sorted(root.rglob("*")):
            if p.is_file():
                h.update(p.relative_to(root).as_posix().encode() + p.read_bytes())
        return h.hexdigest()

    a = tmp_path / "a"
    b = tmp_path / "b"
    write_apartment(a, frames=6, width=48, height=36, seed=5)
    write_apartment(b, frames=6, width=48, height=36, seed=5)
    assert digest(a) == digest(b)
    write_apartment(tmp_path / "c", frames=8, width=64, height=48, seed=6)
    cap = open_capture(tmp_path / "c")
    assert len(cap) == 8 and cap.read(7).rgb.shape == (48, 64, 3)
    assert not np.allclose(cap.read(0).pose, open_capture(a).read(0).pose)
