"""The room-scale apartment generator, read back through ``clipfields.io`` (ScanNet layout):
the fixed layout 0 and the generated homes (layouts 1-7) with their queries."""

from __future__ import annotations

import hashlib
import json

import numpy as np
import pytest

from clipfields.eval.queries import load_queries
from clipfields.geometry import unproject
from clipfields.io import detect_format, open_capture
from clipfields.labels.masks import GroundTruthSource
from scenes.apartment import (
    ALL_CLASSES,
    ALL_OBJECT_CLASSES,
    APARTMENT_CLASSES,
    CALIBRATION_LAYOUTS,
    DISTRACTORS,
    LOOK_ALIKES,
    OBJECT_CLASSES,
    STRUCTURE,
    TEST_LAYOUTS,
    build_apartment,
    home_queries,
    instance_visibility,
    load_home_bank,
    main,
    make_K,
    render_view,
    trajectory,
    write_apartment,
    write_home_queries,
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


# --- layout 0 stays what it was; the generated homes (layouts 1-7) -------------------------

LAYOUTS = (*CALIBRATION_LAYOUTS, *TEST_LAYOUTS)
#: What build_apartment(0) and its renders were before the generated layouts came: sha256 of the
#: arrays, the layout's JSON and the raw renders (pose, depth, class, instance, colour) of the
#: 6-frame 48 x 36 walk with seed 5 (computed on the code before the change).
LAYOUT0_DIGEST = "4616f20361f4a3d932354cddd296bf721bceb42d4b3a36e0aa610cd84a881eea"
#: The generated homes the query results are reported on; a change here changes every home, so
#: numbers from before and after are not comparable (regenerate on purpose, and say so).
LAYOUT_DIGESTS = {1: "e3d188330aafa4a1", 2: "082e60dfd2c43cd5", 3: "3d0c953296afd291",
                  4: "85787c0bdeea7a19", 5: "0cf5aa1ec12be908", 6: "9cc1b5e01da890d9",
                  7: "0a6970cb82f26c75"}  # fmt: skip
#: Every instance covers at least this many pixels of some 192 x 144 view of the 120-frame walk.
MIN_VIEW_PIXELS = 100


@pytest.fixture(scope="module")
def homes():
    return {k: build_apartment(k) for k in LAYOUTS}


def _layout_digest(apt):
    h = hashlib.sha256()
    for x in (apt.lo, apt.hi, apt.cls, apt.inst):
        h.update(np.ascontiguousarray(x).tobytes())
    h.update(json.dumps([apt.objects, apt.rooms, list(apt.size)]).encode())
    return h.hexdigest()[:16]


def _bounds(o):
    return np.min([b[0] for b in o["boxes"]], 0), np.max([b[1] for b in o["boxes"]], 0)


def test_layout_zero_is_unchanged():
    apt = build_apartment(0)
    h = hashlib.sha256()
    for x in (apt.lo, apt.hi, apt.cls, apt.inst):
        h.update(np.ascontiguousarray(x).tobytes())
    h.update(json.dumps(apt.to_json(), sort_keys=True).encode())
    K = make_K(48, 36)
    for T in trajectory(6, seed=5):
        h.update(T.tobytes())
        for a in render_view(apt, K, T, 48, 36):
            h.update(np.ascontiguousarray(a).tobytes())
    assert h.hexdigest() == LAYOUT0_DIGEST
    assert apt.classes == APARTMENT_CLASSES and apt.layout == 0
    assert "layout" not in apt.to_json()  # its apartment.json is byte for byte the old one
    np.testing.assert_array_equal(build_apartment().lo, apt.lo)
    for T0, T1 in zip(trajectory(10, 2), trajectory(10, 2, apt), strict=True):
        np.testing.assert_array_equal(T0, T1)


def test_generated_layouts_are_deterministic_and_differ(homes):
    got = {k: _layout_digest(a) for k, a in homes.items()}
    assert got == LAYOUT_DIGESTS
    again = build_apartment(4)
    np.testing.assert_array_equal(again.lo, homes[4].lo)
    assert again.objects == homes[4].objects
    sets = [frozenset(a.object_classes) for a in homes.values()]
    assert len(set(sets)) == len(sets), "two layouts have the same classes"
    sizes = {a.size for a in homes.values()}
    assert len(sizes) == len(homes)
    for a in homes.values():
        W, D, H = a.size
        assert 7 <= W <= 10 and 5 <= D <= 8 and 2.5 <= H <= 2.8
    # over the layouts every class is somewhere and most are missing somewhere
    assert set().union(*sets) == set(ALL_OBJECT_CLASSES)
    assert sum(any(c not in s for s in sets) for c in ALL_OBJECT_CLASSES) >= 15
    with pytest.raises(ValueError):
        build_apartment(-1)


@pytest.mark.parametrize("k", LAYOUTS)
def test_generated_layout_is_well_formed(homes, k):
    apt = homes[k]
    assert apt.classes == ALL_CLASSES and apt.classes[: len(APARTMENT_CLASSES)] == APARTMENT_CLASSES
    assert [o["instance"] for o in apt.objects] == list(range(1, len(apt.objects) + 1))
    structure = np.isin(apt.cls, [ALL_CLASSES.index(s) for s in STRUCTURE])
    assert (apt.inst[structure] == 0).all() and (apt.inst[~structure] > 0).all()
    for o in apt.objects:  # the arrays and the objects list agree
        sel = apt.inst == o["instance"]
        assert (apt.cls[sel] == ALL_CLASSES.index(o["class"])).all()
        np.testing.assert_array_equal(apt.lo[sel], [b[0] for b in o["boxes"]])
    # boxes of different instances share no volume, nor do objects and walls
    obj = ~structure
    ov = np.minimum(apt.hi[:, None], apt.hi[None]) - np.maximum(apt.lo[:, None], apt.lo[None])
    vol = np.clip(ov, 0, None).prod(-1) > 1e-9
    other = apt.inst[:, None] != apt.inst[None]
    assert not (vol & other & obj[:, None] & obj[None]).any()
    assert not (vol & obj[:, None] & structure[None]).any()
    # each object inside one room, on the floor side of the ceiling; every room furnished
    per_room = {n: 0 for n, _, _ in apt.rooms}
    for o in apt.objects:
        lo, hi = _bounds(o)
        rooms = [n for n, rlo, rhi in apt.rooms
                 if (lo[:2] >= np.array(rlo[:2]) - 1e-9).all()
                 and (hi[:2] <= np.array(rhi[:2]) + 1e-9).all()]  # fmt: skip
        assert len(rooms) == 1, f"{o['class']} {o['instance']} lies in rooms {rooms}"
        assert lo[2] >= 0 and hi[2] < apt.size[2]
        per_room[rooms[0]] += 1
    assert min(per_room.values()) >= 2, per_room
    names = [o["class"] for o in apt.objects]
    assert max(names.count(n) for n in set(names)) >= 2  # some class has several instances
    assert len(set(names) & set(DISTRACTORS)) >= 3
    # the walk never enters a box
    for T in trajectory(200, seed=1, apt=apt):
        c = T[:3, 3]
        inside = ((apt.lo - 0.05 <= c) & (c <= apt.hi + 0.05)).all(1)
        assert not inside.any(), f"camera at {c} is inside box {np.flatnonzero(inside)}"
    # lookups: the centre of every object's first box is that object
    centres = np.array([(np.add(*o["boxes"][0]) / 2) for o in apt.objects])
    assert apt.instance_at(centres).tolist() == [o["instance"] for o in apt.objects]
    assert apt.class_at(centres).tolist() == [ALL_CLASSES.index(n) for n in names]
    assert apt.instance_at(np.array([[apt.size[0] / 2, apt.size[1] / 2, -0.05]])).tolist() == [0]
    assert apt.instance_at(np.array([[-5.0, -5.0, 1.0]])).tolist() == [-1]
    for name in set(ALL_OBJECT_CLASSES) - set(names):
        assert apt.objects_of_class(name) == []
        assert np.isinf(apt.distance_to_class(centres[:2], name)).all()
    for name in set(names):
        assert len(apt.objects_of_class(name)) == names.count(name)


def test_distractors_look_like_their_classes():
    assert ALL_CLASSES[len(APARTMENT_CLASSES) :] == DISTRACTORS and 5 <= len(DISTRACTORS) <= 8
    assert all(set(v) <= set(OBJECT_CLASSES) | set(DISTRACTORS) for v in LOOK_ALIKES.values())


@pytest.mark.parametrize("k", LAYOUTS)
def test_every_instance_is_seen_by_the_walk(homes, k):
    """At 96 x 72 (the 192 x 144 views at half resolution, to keep this fast): each instance
    covers a quarter of MIN_VIEW_PIXELS in some view; the slow test checks the full size."""
    vis = instance_visibility(homes[k], frames=120, width=96, height=72)
    low = {i: n for i, n in vis.items() if n < MIN_VIEW_PIXELS / 4}
    assert not low, f"layout {k}: instances barely seen (pixels): {low}"


@pytest.mark.slow
def test_every_instance_is_seen_at_full_size(homes):
    for k, apt in homes.items():
        vis = instance_visibility(apt, frames=120, width=192, height=144)
        low = {i: n for i, n in vis.items() if n < MIN_VIEW_PIXELS}
        assert not low, f"layout {k}: instances barely seen (pixels): {low}"


def test_generated_layout_reads_back_through_clipfields_io(tmp_path):
    root = tmp_path / "home"
    apt = write_apartment(root, frames=8, width=64, height=48, seed=1, color_format="png", layout=2)
    meta = json.loads((root / "apartment.json").read_text())
    assert meta["layout"] == 2 and meta["classes"] == ALL_CLASSES
    assert meta["objects"] == apt.objects and meta["size_m"] == list(apt.size)
    assert [r["name"] for r in meta["rooms"]] == ["living room", "kitchen", "bedroom", "bathroom"]
    cap = open_capture(root, load_labels=True)
    assert len(cap) == 8 and cap.label_names == ALL_CLASSES
    klass = {o["instance"]: ALL_CLASSES.index(o["class"]) for o in apt.objects}
    for f in cap:
        sem, inst = f.labels["semantic"], f.labels["instance"]
        assert (f.depth > 0).all()
        pts, flat = unproject(f.depth, f.K, f.pose)
        lab = sem.ravel()[flat]
        for c in np.unique(lab):
            d = apt.distance_to_class(pts[lab == c], ALL_CLASSES[c])
            assert d.max() < 0.01, f"frame {f.index}: {ALL_CLASSES[c]} {d.max():.4f} m"
        for i in np.unique(inst[inst > 0]):  # an instance's pixels carry its class
            assert (sem[inst == i] == klass[int(i)]).all()


def test_queries_of_the_generated_layouts(homes, tmp_path):
    bank = load_home_bank()
    # the bank: every object class, 1-2 literal and synonym, 1 descriptive and functional
    assert list(bank["classes"]) == ALL_OBJECT_CLASSES
    for name, qs in bank["classes"].items():
        assert 1 <= len(qs["literal"]) <= 2 and 1 <= len(qs["synonym"]) <= 2, name
        assert len(qs["descriptive"]) == 1 and len(qs["functional"]) == 1, name
    assert 15 <= len(bank["absent"]) <= 30
    texts = [t for qs in bank["classes"].values() for ts in qs.values() for t in ts]
    texts += bank["absent"]
    assert len({t.lower() for t in texts}) == len(texts)
    class_text = {t: n for n, qs in bank["classes"].items() for ts in qs.values() for t in ts}
    for k, apt in homes.items():
        have = set(apt.object_classes)
        qs = home_queries(apt)
        split = "calibration" if k in CALIBRATION_LAYOUTS else "test"
        assert {q["split"] for q in qs} == {split}
        for q in qs:
            if q["kind"] == "absent":
                assert q["expect"] == "absent"
                assert q["text"] in bank["absent"] or class_text[q["text"]] not in have
            else:
                assert q["expect"] in have and class_text[q["text"]] == q["expect"]
        assert {q["expect"] for q in qs if q["kind"] != "absent"} == have
        assert sum(q["kind"] == "absent" for q in qs) > len(bank["absent"])
        loaded = load_queries(write_home_queries(tmp_path / f"q{k}.json", apt))
        assert len(loaded) == len(qs)
        assert all(set(q.expect) <= have for q in loaded)
    with pytest.raises(ValueError):
        home_queries(build_apartment(0))


def test_cli_writes_a_layout_and_its_queries(tmp_path, capsys):
    out, q = tmp_path / "h3", tmp_path / "h3.json"
    argv = [str(out), "--layout", "3", "--frames", "4", "--width", "32", "--height", "24"]
    assert main([*argv, "--queries", str(q)]) == 0
    assert len(list((out / "color").iterdir())) == 4
    assert json.loads((out / "apartment.json").read_text())["layout"] == 3
    assert load_queries(q, split="calibration")
