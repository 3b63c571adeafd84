"""The memory answers with objects: ranked distinct objects, the best point inside the best one,
``found`` for absent things, the JSON keeping today's keys, look-at goals on the object; on a
synthetic shelf whose features are real Sentence-BERT (MiniLM) embeddings of its labels."""

from __future__ import annotations

import json

import numpy as np
import pytest

from clipfields.memory import Memory
from clipfields.text import normalize_text

VOCAB = ["background", "tissue box", "book"]


@pytest.fixture(scope="module")
def minilm():
    from clipfields.encoders import TextEncoder

    return TextEncoder("minilm")


def slab(x0, x1, y0, y1, z, step=0.01):
    x, y = np.meshgrid(np.arange(x0, x1, step), np.arange(y0, y1, step))
    return np.stack([x.ravel(), y.ravel(), np.full(x.size, z)], 1)


def shelf():
    """A floor (background), a tissue box top, two books 0.3 m apart (one class, two
    instances); returns ``(xyz, label ids, part ids)``."""
    parts = [
        (slab(-0.5, 1.0, -0.5, 0.5, 0.0, 0.02), 0),
        (slab(0.0, 0.2, 0.0, 0.1, 0.12), 1),
        (slab(0.4, 0.55, 0.0, 0.2, 0.05), 2),
        (slab(0.85, 1.0, 0.0, 0.2, 0.05), 2),
    ]
    xyz = np.concatenate([p for p, _ in parts]).astype(np.float32)
    lab = np.concatenate([np.full(len(p), k) for p, k in parts])
    part = np.concatenate([np.full(len(p), j) for j, (p, _) in enumerate(parts)])
    return xyz, lab, part


def make_memory(enc, instances=None, config=None, seed=0):
    xyz, lab, _ = shelf()
    E = enc.encode(VOCAB)
    rng = np.random.default_rng(seed)
    sem = E[lab] + 0.02 * rng.normal(size=(len(xyz), E.shape[1]))
    feats = {"semantic": sem.astype(np.float32)}
    if instances is not None:
        feats["instance"] = instances
    return Memory(xyz, None, feats, VOCAB, E, text_encoder=enc, config=config or {})


def test_absent_object_is_not_found_and_present_ones_are(minilm):
    mem = make_memory(minilm)
    bike = mem.query("a red bicycle")
    assert bike.found is False
    ev = bike.found_rule
    assert ev["reference"] == "bicycle" and ev["score"] - ev["reference_score"] < ev["margin"]
    for text in ("tissue box", "a book"):
        r = mem.query(text)
        assert r.found is True, (text, r.found_rule)
    # and the JSON says so
    assert json.loads(json.dumps(bike.to_json()))["found"] is False


def test_a_new_found_rule_recomputes_its_references(minilm):
    from clipfields.objects import FoundRule

    mem = make_memory(minilm)
    assert mem.query("a red bicycle").found is False
    # near = -1: every reference name counts as near the scene, none is left to compare with
    mem.found_rule = FoundRule(near=-1.0)
    r = mem.query("a red bicycle")
    assert r.found_rule["reference"] is None and r.found is True, r.found_rule
    mem.found_rule = FoundRule()
    assert mem.query("a red bicycle").found is False


def test_two_same_class_instances_come_back_as_two_objects(minilm):
    mem = make_memory(minilm)
    xyz, lab, part = shelf()
    r = mem.query("book", top_k=5)
    assert [o["label"] for o in r.objects[:2]] == ["book", "book"]
    cents = sorted(o["centroid"][0] for o in r.objects[:2])
    np.testing.assert_allclose(cents, [xyz[part == 2, 0].mean(), xyz[part == 3, 0].mean()],
                               atol=1e-4)  # fmt: skip
    assert {o["point_count"] for o in r.objects[:2]} == {int((part == 2).sum())}
    # distinct objects: no two share a point; the best point lies inside the best object
    best = r.objects[0]
    assert r.object is not None and r.object.id == best["id"]
    assert r.best_index in set(r.object.indices.tolist())
    assert best["best_point"]["index"] == r.best_index
    lo, hi = np.array(best["box"]["min"]), np.array(best["box"]["max"])
    assert np.all(r.best >= lo - 1e-6) and np.all(r.best <= hi + 1e-6)
    assert r.score == pytest.approx(r.scores[r.best_index])
    ids = [set(mem.objects()[0][o["id"]].indices.tolist()) for o in r.objects]
    assert all(not (a & b) for i, a in enumerate(ids) for b in ids[i + 1 :])


def test_touching_instances_stay_apart_with_a_real_instance_head(minilm):
    xyz, lab, part = shelf()
    # move the second book next to the first (they touch) and give real instance ids
    inst = np.where(part == 2, 0, np.where(part == 3, 1, -1)).astype(np.int32)
    mem = make_memory(minilm, instances=inst)
    mem.xyz[part == 3, 0] -= 0.30
    assert len([o for o in mem.objects()[0] if o.label == "book"]) == 2
    same = make_memory(minilm, instances=inst, config={"instance_ids": "class"})
    same.xyz[part == 3, 0] -= 0.30
    assert len([o for o in same.objects()[0] if o.label == "book"]) == 1


def test_json_keeps_todays_keys_and_adds_objects(minilm):
    mem = make_memory(minilm)
    out = json.loads(json.dumps(mem.query("tissue box", top_k=3).to_json()))
    today = {"query", "mode", "best", "score", "top_k", "nms_radius"}
    assert today <= set(out) and {"objects", "found", "found_rule"} <= set(out)
    assert len(out["best"]) == 3 and len(out["top_k"]) == 3
    assert set(out["top_k"][0]) == {"xyz", "score", "index"}
    o = out["objects"][0]
    assert o["label"] == "tissue box" and set(o["box"]) == {"min", "max"}
    assert {"id", "score", "centroid", "point_count", "relative_score", "best_point"} <= set(o)


def test_query_text_is_normalised_like_label_names(minilm):
    mem = make_memory(minilm)
    a = mem.query("tissue_box")
    b = mem.query("  Tissue   Box ")
    np.testing.assert_array_equal(a.scores, b.scores)
    assert normalize_text("Kleenex_Tissue  box ") == "kleenex tissue box"
    # the label texts of segment go through the same rule
    assert (
        mem.label_scene(["Tissue_Box", "book"])[0].tolist()
        == mem.label_scene(["tissue box", "book"])[0].tolist()
    )


def test_prompt_templates_average_their_prompts(minilm):
    mem = make_memory(minilm)
    mem.prompt_template = "ensemble"
    e = mem.query_embedding("book")
    from clipfields.text import TEMPLATES

    want = minilm.encode([t.replace("{}", "book") for t in TEMPLATES["ensemble"]]).mean(0)
    np.testing.assert_allclose(e[0], want / np.linalg.norm(want), atol=1e-5)


def test_look_at_an_object_looks_at_its_centroid_and_refuses_absent_ones(minilm):
    from clipfields.errors import ClipFieldsError

    mem = make_memory(minilm)
    obj = mem.query("tissue box").object
    goal = mem.look_at("tissue box", up=[0, 0, 1], min_distance=0.3, max_distance=1.2,
                       camera_height=0.5, robot_radius=0.05, cell=0.04)  # fmt: skip
    np.testing.assert_allclose(goal["target"], obj.centroid, atol=1e-9)
    assert goal["object"]["label"] == "tissue box" and goal["found"] is True
    assert goal["box"]["min"] == pytest.approx(obj.box_min.tolist())
    with pytest.raises(ClipFieldsError, match="'a red bicycle' is not in this scene.*bicycle"):
        mem.look_at("a red bicycle", up=[0, 0, 1])
    guess = mem.look_at("a red bicycle", up=[0, 0, 1], require_found=False, min_distance=0.3,
                        max_distance=1.2, camera_height=0.5, robot_radius=0.05, cell=0.04)  # fmt: skip
    assert guess["found"] is False


def test_segment_answers_unknown_where_no_label_is_likely(minilm):
    # A plane z=2 seen by an identity camera: 80% of it is book or background, a strip on the
    # right shows something the field never learned (its features: "a guitar").
    g = np.arange(-0.6, 0.6, 0.02)
    x, y = np.meshgrid(g, g)
    xyz = np.stack([x.ravel(), y.ravel(), np.full(x.size, 2.0)], 1).astype(np.float32)
    E = minilm.encode(["background", "book", "a guitar"])
    part = np.where(xyz[:, 0] < -0.1, 1, np.where(xyz[:, 0] < 0.35, 0, 2))
    sem = E[part] + 0.02 * np.random.default_rng(0).normal(size=(len(xyz), E.shape[1]))
    mem = Memory(xyz, None, {"semantic": sem.astype(np.float32)}, ["background", "book"], E[:2],
                 text_encoder=minilm)  # fmt: skip
    K = np.array([[50.0, 0, 31.5], [0, 50.0, 23.5], [0, 0, 1]])
    depth = np.full((48, 64), 2.0, np.float32)
    seg = mem.segment(depth, np.eye(4), K, unknown=0.9, method="nearest")
    assert seg.label_names == ["background", "book", "unknown"]
    u = np.arange(64)[None, :].repeat(48, 0)
    X = (u - 31.5) / 50.0 * 2.0  # world x of each pixel
    v = np.arange(48)[:, None].repeat(64, 1)
    on = np.abs((v - 23.5) / 50.0 * 2.0) < 0.58  # rows that see the plane
    strip = on & (X > 0.4) & (X < 0.58)
    rest = on & (X < 0.3) & (X > -0.58)
    assert strip.sum() > 50 and (seg.labels[strip] == 2).mean() > 0.95
    assert (seg.labels[rest] == 2).mean() < 0.05 and (seg.labels[rest] >= 0).all()
    plain = mem.segment(depth, np.eye(4), K, method="nearest")
    assert plain.label_names == ["background", "book"] and (plain.labels < 2).all()
    from clipfields.errors import ClipFieldsError

    with pytest.raises(ClipFieldsError, match="fraction in"):
        mem.segment(depth, np.eye(4), K, unknown=1.5)


def test_structure_answers_only_the_query_that_names_it(minilm):
    vocab = ["wall", "tissue box", "book"]  # the floor slab of the shelf, labelled wall
    xyz, lab, _ = shelf()
    E = minilm.encode(vocab)
    sem = E[lab] + 0.02 * np.random.default_rng(0).normal(size=(len(xyz), E.shape[1]))
    mem = Memory(xyz, None, {"semantic": sem.astype(np.float32)}, vocab, E, text_encoder=minilm)
    assert [o.label for o in mem.objects()[0] if o.structure] == ["wall"]
    r = mem.query("the wall")
    assert r.objects[0]["label"] == "wall" and r.objects[0]["structure"] is True
    for text in ("a book", "a black screen on the wall", "a red bicycle"):
        r = mem.query(text)
        assert all(o["label"] != "wall" for o in r.objects), (text, r.objects)


def test_a_label_whose_object_grouping_lost_is_not_its_own_reference(minilm):
    vocab = VOCAB + ["lamp"]  # a label with no points: grouping has no lamp object
    xyz, lab, _ = shelf()
    E = minilm.encode(vocab)
    sem = E[lab] + 0.02 * np.random.default_rng(0).normal(size=(len(xyz), E.shape[1]))
    mem = Memory(xyz, None, {"semantic": sem.astype(np.float32)}, vocab, E, text_encoder=minilm)
    assert "lamp" not in {o.label for o in mem.objects()[0]}
    ref = mem.query("lamp").found_rule["reference"]
    assert ref != "lamp"
    names = list(mem.found_rule.names())
    assert mem._reference()[1][names.index("lamp")]  # near: taken to be in the scene
