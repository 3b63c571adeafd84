"""Objects, not points: grouping a labelled cloud into objects, ranking them for a query, the
"found" rule; on synthetic clouds with known objects."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from clipfields.errors import ClipFieldsError
from clipfields.objects import (
    FoundRule,
    ObjectConfig,
    confident_points,
    connected_components,
    group_objects,
    instances_are_real,
    is_structure,
    mean_operator,
    names_structure,
    object_index,
    object_means,
    point_spacing,
    rank_objects,
    reference_near,
    remains_of_gone,
)


def slab(x0, x1, y0, y1, z=0.0, step=0.005):
    """A flat rectangle of points at height z, ``step`` m apart."""
    x, y = np.meshgrid(np.arange(x0, x1, step), np.arange(y0, y1, step))
    return np.stack([x.ravel(), y.ravel(), np.full(x.size, z)], 1).astype(np.float32)


def test_connected_components_splits_at_gaps_wider_than_a_voxel():
    a = slab(0.0, 0.1, 0.0, 0.1)
    b = slab(0.2, 0.25, 0.0, 0.1)  # 10 cm gap
    c = slab(0.1 + 0.005, 0.15, 0.0, 0.1)  # touches a (one step apart)
    comp = connected_components(np.concatenate([a, b, c]), cell=0.0125)
    ca, cb, cc = comp[: len(a)], comp[len(a) : len(a) + len(b)], comp[len(a) + len(b) :]
    assert len(set(ca)) == 1 and len(set(cb)) == 1 and len(set(cc)) == 1
    assert ca[0] == cc[0] != cb[0]
    # numbered by decreasing size: a+c is the larger part
    assert ca[0] == 0 and cb[0] == 1
    # diagonal neighbours (corner-touching voxels) connect: 26-connectivity
    d = np.array([[0, 0, 0], [0.011, 0.011, 0.011]], np.float32)
    assert len(set(connected_components(d, 0.01))) == 1
    assert len(set(connected_components(d * 2.5, 0.01))) == 2
    assert connected_components(np.zeros((0, 3)), 0.01).shape == (0,)


def test_confident_points_is_relative_to_each_labels_median():
    ids = np.array([0, 0, 0, 0, 1, 1, 1, 1])
    best = np.array([0.8, 0.8, 0.8, 0.5, 0.2, 0.2, 0.2, 0.1])  # label 1: a weak field
    ok = confident_points(ids, best, 0.9)
    assert ok.tolist() == [True, True, True, False, True, True, True, False]


def two_books_and_a_box(gap=0.1):
    """Two 'book' slabs ``gap`` m apart, a 'box' slab, and a 'background' floor below them."""
    b1 = slab(0.0, 0.1, 0.0, 0.15, z=0.1)
    b2 = slab(0.1 + gap, 0.2 + gap, 0.0, 0.15, z=0.1)
    box = slab(0.0, 0.1, 0.3, 0.4, z=0.1)
    floor = slab(-0.1, 0.5, -0.1, 0.5, z=0.0, step=0.01)
    xyz = np.concatenate([b1, b2, box, floor])
    ids = np.concatenate([np.zeros(len(b1)), np.zeros(len(b2)), np.ones(len(box)),
                          np.full(len(floor), 2)]).astype(np.int64)  # fmt: skip
    parts = np.concatenate([np.full(len(b1), 0), np.full(len(b2), 1), np.full(len(box), 2),
                            np.full(len(floor), -1)])  # fmt: skip
    return xyz, ids, np.full(len(xyz), 0.8, np.float32), parts


VOCAB = ["book", "box", "background"]


def test_two_same_class_instances_are_two_objects_by_clustering():
    xyz, ids, best, parts = two_books_and_a_box(gap=0.1)
    objs = group_objects(xyz, ids, best, VOCAB, background={"background"}, point_spacing=0.005)
    books = [o for o in objs if o.label == "book"]
    assert len(books) == 2
    for o, k in zip(sorted(books, key=lambda o: o.centroid[0]), (0, 1), strict=True):
        want = xyz[parts == k]
        assert o.point_count == len(want) and not o.background and o.source == "cluster"
        np.testing.assert_allclose(o.centroid, want.mean(0), atol=1e-5)
        np.testing.assert_allclose(o.box_min, want.min(0), atol=1e-6)
        np.testing.assert_allclose(o.box_max, want.max(0), atol=1e-6)
    assert [o.label for o in objs].count("box") == 1
    bg = [o for o in objs if o.label == "background"]
    assert len(bg) == 1 and bg[0].background
    assert [o.id for o in objs] == list(range(len(objs)))
    j = books[0].to_json()
    assert set(j) >= {"id", "label", "score", "centroid", "box", "point_count"}
    assert set(j["box"]) == {"min", "max"}


def twin_layers(xyz, gap=0.001):
    """``xyz`` and its twin ``gap`` m above: a surface on a voxel boundary, fused into the
    voxel layers on both sides (each layer's mean points a millimetre apart)."""
    return np.concatenate([xyz, xyz + np.float32([0.0, 0.0, gap])])


@pytest.mark.parametrize("step", [0.005, 0.02])
def test_point_spacing_is_the_spacing_along_a_surface_with_or_without_twin_layers(step):
    from scipy.spatial import cKDTree

    grid = slab(0.0, 1.0, 0.0, 1.0, step=step)
    assert point_spacing(grid) == pytest.approx(step, rel=1e-3)
    twins = twin_layers(grid)
    # the premise: each point's nearest neighbour is its twin, 1 mm away
    d, _ = cKDTree(twins).query(twins[:500], k=2)
    np.testing.assert_allclose(d[:, 1], 0.001, rtol=1e-3)
    assert point_spacing(twins) == pytest.approx(step, rel=1e-3)
    assert point_spacing(twins[:2]) == 0.01  # too few points to say


def test_objects_on_twin_voxel_layers_are_whole_objects():
    """Two books 10 cm apart on a 2 cm grid, each in two voxel layers 1 mm apart (a dense
    capture of surfaces on a voxel boundary): grouping at the cloud's own spacing gives two
    whole books, not crumbs under the sliver floors."""
    books = [slab(0.0, 0.2, 0.0, 0.3, step=0.02), slab(0.3, 0.5, 0.0, 0.3, step=0.02)]
    xyz = np.concatenate([twin_layers(b) for b in books])
    part = np.concatenate([np.full(2 * len(b), k) for k, b in enumerate(books)])
    ids = np.zeros(len(xyz), np.int64)
    best = np.ones(len(xyz), np.float32)
    objs = group_objects(xyz, ids, best, ["book"], point_spacing=point_spacing(xyz))
    assert len(objs) == 2
    for o, k in zip(sorted(objs, key=lambda o: o.centroid[0]), (0, 1), strict=True):
        assert o.point_count == int((part == k).sum())


def test_touching_instances_need_the_instance_head():
    xyz, ids, best, parts = two_books_and_a_box(gap=0.0)  # the two books touch
    merged = group_objects(xyz, ids, best, VOCAB, background={"background"}, point_spacing=0.005)
    assert [o.label for o in merged].count("book") == 1
    inst = np.where(parts >= 0, parts, -1)
    split = group_objects(xyz, ids, best, VOCAB, background={"background"}, instance=inst,
                          point_spacing=0.005)  # fmt: skip
    books = [o for o in split if o.label == "book"]
    assert len(books) == 2 and all(o.source == "instance" for o in books)
    assert sorted(o.point_count for o in books) == sorted(
        [int((parts == 0).sum()), int((parts == 1).sum())]
    )
    # speckle far from an instance is dropped, not kept as part of it
    inst2 = inst.copy()
    far = np.flatnonzero(ids == 2)[:5]  # five floor points claimed by instance 0...
    ids2 = ids.copy()
    ids2[far] = 0  # ... and labelled book
    objs = group_objects(xyz, ids2, best, VOCAB, background={"background"},
                         instance=np.where(np.isin(np.arange(len(xyz)), far), 0, inst2),
                         point_spacing=0.005)  # fmt: skip
    first = int(np.flatnonzero(parts == 0)[0])
    b0 = [o for o in objs if o.source == "instance" and first in o.indices]
    assert len(b0) == 1 and b0[0].point_count == (parts == 0).sum()
    assert not np.isin(far, b0[0].indices).any()


def test_one_instance_id_over_two_labels_is_two_objects():
    """The instance head may put a box and the book touching it under one id; the semantic
    head's labels still split them (a room-scale run put a desk under its chair's id)."""
    xyz, ids, best, parts = two_books_and_a_box(gap=0.1)
    inst = np.where(parts >= 0, parts, -1)
    inst[parts == 2] = 0  # the box shares the first book's instance id
    objs = group_objects(xyz, ids, best, VOCAB, background={"background"}, instance=inst,
                         point_spacing=0.005)  # fmt: skip
    by_label = {lab: [o for o in objs if o.label == lab] for lab in ("book", "box")}
    assert len(by_label["book"]) == 2 and len(by_label["box"]) == 1
    assert by_label["box"][0].point_count == int((parts == 2).sum())
    assert by_label["box"][0].source == "instance"
    # a label with fewer than min_points points under an id goes to the clustering instead
    inst2 = np.where(parts == 0, 0, -1)
    inst2[np.flatnonzero(parts == 2)[:5]] = 0  # 5 box points under the first book's id
    objs = group_objects(xyz, ids, best, VOCAB, background={"background"}, instance=inst2,
                         point_spacing=0.005)  # fmt: skip
    box = [o for o in objs if o.label == "box"]
    assert len(box) == 1 and box[0].source == "cluster"
    assert box[0].point_count == int((parts == 2).sum())


def test_small_parts_are_dropped():
    xyz, ids, best, _ = two_books_and_a_box()
    lone = np.array([[2.0, 2.0, 2.0]], np.float32)
    objs = group_objects(np.concatenate([xyz, lone]), np.concatenate([ids, [1]]),
                         np.concatenate([best, [0.8]]), VOCAB, point_spacing=0.005)  # fmt: skip
    assert all(o.point_count >= ObjectConfig().min_points for o in objs)
    assert [o.label for o in objs].count("box") == 1


def test_rank_objects_by_relative_score_and_ties_by_size():
    xyz, ids, best, parts = two_books_and_a_box(gap=0.1)
    objs = group_objects(xyz, ids, best, VOCAB, background={"background"}, point_spacing=0.005)
    owner = object_index(objs, len(xyz))
    s = np.where(ids == 0, 0.6, np.where(ids == 1, 0.2, 0.0)).astype(np.float32)
    ans = rank_objects(objs, owner, s, s)
    top2 = [objs[i].label for i in ans.order[:2]]
    assert top2 == ["book", "book"]  # both instances before the box
    assert objs[ans.order[0]].point_count >= objs[ans.order[1]].point_count
    np.testing.assert_allclose(ans.relative[ans.order[0]], 0.6 / 0.8, rtol=1e-6)
    assert ans.best_relative == pytest.approx(0.75)
    empty = rank_objects([], np.full(len(xyz), -1), s, s)
    assert len(empty.order) == 0 and np.isnan(empty.best_relative)


def test_rank_by_label_puts_the_querys_nearest_label_first_and_its_objects_by_score():
    """The semantic ranking (``rank_by="label"``): objects of the label whose text is nearest
    the query come first, whatever the field's per-point scores say; among them the relative
    score times support decides (the larger book first at equal scores); the found rule then
    judges that label's text cosine."""
    xyz, ids, best, parts = two_books_and_a_box(gap=0.1)
    objs = group_objects(xyz, ids, best, VOCAB, background={"background"}, point_spacing=0.005)
    owner = object_index(objs, len(xyz))
    s = np.where(ids == 1, 0.6, np.where(ids == 0, 0.2, 0.0)).astype(np.float32)  # box best
    label_scores = np.zeros(len(VOCAB))
    label_scores[VOCAB.index("book")], label_scores[VOCAB.index("box")] = 0.8, 0.5
    ans = rank_objects(objs, owner, s, s, rank_by="label", label_scores=label_scores)
    labels = [objs[i].label for i in ans.order]
    assert labels[:2] == ["book", "book"] and "box" in labels[2:]
    assert objs[ans.order[0]].point_count >= objs[ans.order[1]].point_count
    assert ans.best_relative == pytest.approx(0.8)
    np.testing.assert_allclose(ans.label[ans.order[:2]], 0.8)
    # the relative scores are still reported (and rank the other modes)
    assert ans.relative[ans.order[-1]] > ans.relative[ans.order[0]]
    with pytest.raises(ValueError, match="label_scores"):
        rank_objects(objs, owner, s, s, rank_by="label")


def test_found_rule_compares_with_references_not_near_the_scene():
    rule = FoundRule(margin=-0.1, near=0.5, reference=("bicycle", "lamp", "tissue box"))
    near = np.array([False, False, True])  # "tissue box" is near a scene label: not a reference
    ok, ev = rule.decide(0.8, np.array([0.1, 0.2, 0.9]), near)
    assert ok and ev["reference"] == "lamp" and ev["reference_score"] == pytest.approx(0.2)
    ok, ev = rule.decide(0.2, np.array([0.7, 0.1, 0.3]), near)  # closer to "bicycle"
    assert not ok and ev["reference"] == "bicycle"
    assert rule.decide(float("nan"), np.zeros(3), near)[0] is False  # no objects: not found
    assert rule.decide(0.2, np.zeros(3), np.ones(3, bool))[0] is True  # no reference left


def test_object_config_errors_name_the_field():
    with pytest.raises(ClipFieldsError, match="ObjectConfig.min_relative"):
        ObjectConfig(min_relative=2.0).check()
    with pytest.raises(ClipFieldsError, match="ObjectConfig.cell"):
        ObjectConfig(cell=0.0).check()
    with pytest.raises(ClipFieldsError, match="ObjectConfig.min_points"):
        ObjectConfig(min_points=0).check()


def test_instances_are_real_unless_the_run_says_they_are_classes():
    assert instances_are_real({}) and instances_are_real({"instance_ids": "source"})
    assert not instances_are_real({"instance_ids": "class"})


@settings(max_examples=50, deadline=None)
@given(
    owner=st.lists(st.integers(-1, 5), min_size=1, max_size=200),
    seed=st.integers(0, 2**31 - 1),
)
def test_object_means_is_the_mean_over_each_objects_points(owner, seed):
    owner = np.asarray(owner, np.int64)
    n = 7  # objects 6 and any id absent from owner have no points: mean 0
    scores = np.random.default_rng(seed).standard_normal(len(owner)).astype(np.float32)
    want = np.array([scores[owner == o].mean() if (owner == o).any() else 0.0 for o in range(n)])
    op = mean_operator(owner, n)
    np.testing.assert_allclose(object_means(scores, owner, n), want, rtol=1e-6, atol=1e-7)
    np.testing.assert_allclose(object_means(scores, owner, n, op), want, rtol=1e-6, atol=1e-7)


def fridge_and_sliver():
    """A large 'refrigerator' slab (confident), a 40-point sliver labelled refrigerator too but
    with low confidence (a piece of wall), a 'box' slab and a 'wall' slab."""
    big = slab(0.0, 0.3, 0.0, 0.3, z=0.5)  # 3600 points
    sliver = slab(1.0, 1.04, 0.0, 0.05, z=0.5)  # 8 x 10 = 80 points... keep 40 of them
    sliver = sliver[:40]
    box = slab(0.0, 0.1, 0.6, 0.7, z=0.2)
    wall = slab(-0.5, 1.5, 1.0, 1.5, z=0.0, step=0.01)
    xyz = np.concatenate([big, sliver, box, wall])
    ids = np.concatenate([np.zeros(len(big)), np.zeros(len(sliver)), np.ones(len(box)),
                          np.full(len(wall), 2)]).astype(np.int64)  # fmt: skip
    best = np.concatenate([np.full(len(big), 0.8), np.full(len(sliver), 0.75),
                           np.full(len(box), 0.8), np.full(len(wall), 0.8)]).astype(np.float32)  # fmt: skip
    part = np.concatenate([np.full(len(big), 0), np.full(len(sliver), 1), np.full(len(box), 2),
                           np.full(len(wall), 3)])  # fmt: skip
    return xyz, ids, best, part


FRIDGE_VOCAB = ["refrigerator", "box", "wall"]


def test_slivers_are_dropped_relative_to_their_labels_largest_object():
    xyz, ids, best, part = fridge_and_sliver()
    objs = group_objects(xyz, ids, best, FRIDGE_VOCAB, point_spacing=0.005)
    fridges = [o for o in objs if o.label == "refrigerator"]
    assert len(fridges) == 1 and fridges[0].point_count == int((part == 0).sum())
    # an absolute floor alone keeps it (40 >= 30 points)
    loose = ObjectConfig(min_label_fraction=0.0, min_scene_fraction=0.0)
    objs = group_objects(xyz, ids, best, FRIDGE_VOCAB, config=loose, point_spacing=0.005)
    assert [o.label for o in objs].count("refrigerator") == 2
    # the confidence floor, relative to the label's largest object's score
    strict = ObjectConfig(min_label_fraction=0.0, min_scene_fraction=0.0, min_label_score=0.95)
    objs = group_objects(xyz, ids, best, FRIDGE_VOCAB, config=strict, point_spacing=0.005)
    assert [o.label for o in objs].count("refrigerator") == 1
    # the scene floor: a label whose only object is tiny beside the scene's objects
    ids2 = ids.copy()
    ids2[part == 1] = 1  # the sliver is now a 'box' part far from the box: 40 of 400 points
    cfg = ObjectConfig(min_label_fraction=0.0, min_scene_fraction=0.05)
    objs = group_objects(xyz, ids2, best, FRIDGE_VOCAB, config=cfg, point_spacing=0.005)
    assert all(o.point_count >= 0.05 * 400 for o in objs)


def test_a_low_confidence_sliver_does_not_outrank_the_large_object_of_its_label():
    xyz, ids, best, part = fridge_and_sliver()
    loose = ObjectConfig(min_label_fraction=0.0, min_scene_fraction=0.0)
    # the sliver's own cosine (0.75) is lower than the real refrigerator's (0.8), its query
    # score a little below the refrigerator's
    objs = group_objects(xyz, ids, best, FRIDGE_VOCAB, config=loose, point_spacing=0.005)
    owner = object_index(objs, len(xyz))
    s = np.select([part == 0, part == 1], [0.7, 0.68], 0.0).astype(np.float32)
    ans = rank_objects(objs, owner, s, s)
    top = objs[int(ans.order[0])]
    assert top.label == "refrigerator" and top.point_count == int((part == 0).sum())
    # the old relative score (mean over the object's own score) put the sliver first
    sliver = next(o for o in objs if o.point_count == 40)
    assert 0.68 / sliver.score > 0.7 / top.score
    # support: of two equally scored objects the larger comes first, a small one weighs less
    assert ans.support[sliver.id] < ans.support[top.id] <= 1.0


def test_structure_objects_answer_only_a_query_that_names_them():
    xyz, ids, best, part = fridge_and_sliver()
    objs = group_objects(xyz, ids, best, FRIDGE_VOCAB, point_spacing=0.005)
    wall = next(o for o in objs if o.label == "wall")
    assert wall.structure and wall.to_json()["structure"] is True
    assert not any(o.structure for o in objs if o.label != "wall")
    owner = object_index(objs, len(xyz))
    s = np.where(part == 3, 0.9, np.where(part == 0, 0.3, 0.1)).astype(np.float32)
    ans = rank_objects(objs, owner, s, s)  # the wall scores best but is not asked for
    assert wall.id not in ans.order and objs[int(ans.order[0])].label == "refrigerator"
    named = rank_objects(objs, owner, s, s, structure_label=FRIDGE_VOCAB.index("wall"))
    assert objs[int(named.order[0])].label == "wall"
    # which label a query names: the nearest vocabulary label, a structure one, close enough
    structure = np.array([False, False, True])
    assert names_structure(np.array([0.3, 0.2, 0.85]), structure) == 2
    assert names_structure(np.array([0.3, 0.2, 0.55]), structure) is None  # "a screen on the wall"
    assert names_structure(np.array([0.9, 0.2, 0.8]), structure) is None  # nearer a fridge
    assert is_structure("Floor") and is_structure("shelf", {"shelf"}) and not is_structure("sofa")


def test_a_labels_own_name_is_never_its_reference():
    names = ["lamp", "bicycle", "tissue box"]
    E = np.eye(3, dtype=np.float32)
    L = np.array([[0.0, 0.0, 1.0]], np.float32)  # the vocabulary: "Lamp" (far in text) ...
    near = reference_near(E, L[:0], names, ["Lamp"], near=0.99)
    assert near.tolist() == [True, False, False]  # ... is no reference, even with no objects
    assert reference_near(E, L, names, ["kleenex tissue box"], 0.9).tolist() == [False, False, True]


def test_the_base_of_a_carved_object_is_its_remains_and_a_new_one_there_is_not():
    """A plant carved away in capture 1 leaves its foot (depth cannot tell it from the floor):
    that foot, seen first in capture 0, is remains; a plant seen first in capture 1 at the same
    place is not, nor a plant elsewhere, nor a chair at the foot, nor an object larger than
    what was carved."""
    vocab = ["floor", "plant", "chair"]
    # the carved plant: its four sides from 5 cm up to 1 m, 2 cm apart
    g = np.arange(0.0, 0.41, 0.02)
    zs = np.arange(0.05, 1.0, 0.02)
    sides = [np.stack(np.meshgrid(g, [y], zs), -1).reshape(-1, 3) for y in (0.0, 0.4)]
    sides += [np.stack(np.meshgrid([x], g, zs), -1).reshape(-1, 3) for x in (0.0, 0.4)]
    gone_xyz = np.concatenate(sides).astype(np.float32)
    gone_label = np.full(len(gone_xyz), 1)
    gone_in = np.full(len(gone_xyz), 1)
    foot = slab(0.0, 0.4, 0.0, 0.1, z=0.03, step=0.02)  # 100 points
    far = slab(3.0, 3.4, 0.0, 0.1, z=0.03, step=0.02)
    chair = slab(0.0, 0.4, 0.2, 0.3, z=0.03, step=0.02)
    xyz = np.concatenate([foot, far, chair])
    ids = np.repeat([1, 1, 2], [len(foot), len(far), len(chair)])
    objs = group_objects(xyz, ids, np.ones(len(xyz), np.float32), vocab, point_spacing=0.02)
    assert sorted((o.label, o.point_count) for o in objs) == [("chair", 100), ("plant", 100),
                                                              ("plant", 100)]  # fmt: skip
    assert len(gone_xyz) > 100
    first = np.zeros(len(xyz), np.int64)
    gone = remains_of_gone(objs, first, gone_xyz, gone_label, gone_in, cell=0.05)
    at_foot = {o.id for o in objs if o.label == "plant" and o.centroid[0] < 1}
    assert {o.id for o, g in zip(objs, gone, strict=True) if g} == at_foot
    # seen first when the plant was carved (a new plant in its place): not remains
    first[: len(foot)] = 1
    assert not remains_of_gone(objs, first, gone_xyz, gone_label, gone_in, cell=0.05).any()
    # fewer carved points than the object has (a low ring around it: 84), or none: not remains
    first[:] = 0
    ring = gone_xyz[:, 2] < 0.06
    assert ring.sum() == 84
    assert not remains_of_gone(objs, first, gone_xyz[ring], gone_label[ring], gone_in[ring],
                               cell=0.05).any()  # fmt: skip
    two = gone_xyz[:, 2] < 0.08  # two rings: 168 points, more than the foot's 100
    rem = remains_of_gone(objs, first, gone_xyz[two], gone_label[two], gone_in[two], 0.05)
    assert rem.sum() == 1
    none = np.zeros(0, np.int64)
    assert not remains_of_gone(objs, first, gone_xyz[:0], none, none, cell=0.05).any()
