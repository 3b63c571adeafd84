"""The viewer's object list (``GET /viewer/objects``): a memory's objects with what its latest
update (:mod:`clipfields.update`) changed about them.

An update numbered ``K`` (captures are numbered 0 for the run's own, ``k`` for its ``k``-th
update: :class:`clipfields.runs.Observations`) marks:

- **new**: an object most of whose scene points (:data:`NEW_FRACTION`) capture ``K`` first saw;
- **moved**: a new object of a label whose points capture ``K`` also carved away elsewhere (its
  old place is the nearest such carved group's centroid);
- **gone**: a group of carved points (26-connected at the memory's object cell, at least
  :attr:`~clipfields.objects.ObjectConfig.min_points` of them, labelled, not structure) that
  no moved object explains: it is listed with its last place and the capture it was last seen
  in, though it is no longer in the scene.

A memory with no history (a run never updated, an exported memory) lists its objects with no
marks.
"""

from __future__ import annotations

import numpy as np

from clipfields.objects import carved_parts, grouping_cell, is_structure

#: An object is new in the latest update when at least this fraction of its points were first
#: seen in it (a few floor points under a moved object's legs, which the field also labels as
#: the object, were seen before).
NEW_FRACTION = 0.5


def _box(xyz: np.ndarray) -> dict:
    return {"min": [float(v) for v in xyz.min(0)], "max": [float(v) for v in xyz.max(0)]}


def _gone_groups(memory, obs, k: int) -> list[dict]:
    """The carved groups of capture ``k`` (module docstring), largest first."""
    cfg = memory.object_config
    cell = grouping_cell(cfg, memory.point_spacing)
    bg = set(memory.background)
    out = []
    for lab, _, part in carved_parts(obs.gone_xyz, obs.gone_label, obs.gone_in, cell, capture=k):
        name = memory.vocabulary[lab]
        if is_structure(name, bg) or len(part) < cfg.min_points:
            continue
        xyz = obs.gone_xyz[part].astype(np.float64)
        out.append({
            "label": name,
            "point_count": int(len(part)),
            "centroid": [float(v) for v in xyz.mean(0)],
            "box": _box(xyz),
            "last_seen": int(obs.gone_last_seen[part].max()),
            "gone_in": k,
        })  # fmt: skip
    return sorted(out, key=lambda g: -g["point_count"])


def object_list(memory) -> dict:
    """The memory's objects for the viewer, with the latest update's marks.

    Returns:
        ``{"update": K (0: no update), "captures": [{"number", "time"}] (ISO 8601 UTC or
        None; no paths: a server never reveals its file system), "objects": [...], "gone":
        [...]}``; each object is :meth:`~clipfields.objects.SceneObject.to_json` plus
        ``"change"`` (``"new"``, ``"moved"`` or None) and, for a moved one, ``"moved_from"``
        (``[3]`` metres, world frame: the centroid of its label's carved group); each gone entry
        is ``{"label", "point_count", "centroid" [3], "box" {"min", "max"}, "last_seen",
        "gone_in"}`` (metres, world frame; capture numbers).
    """
    objects, _ = memory.objects()
    obs = getattr(memory, "observations", None)
    rows = [{**o.to_json(), "change": None} for o in objects]
    if obs is None:
        return {"update": 0, "captures": [], "objects": rows, "gone": []}
    k = len(obs.captures) - 1 if obs.captures else int(max(obs.last_seen.max(initial=0),
                                                           obs.gone_in.max(initial=0)))  # fmt: skip
    captures = [{"number": i, "time": (c or {}).get("time")} for i, c in enumerate(obs.captures)]
    gone = _gone_groups(memory, obs, k) if k > 0 else []
    for o, row in zip(objects, rows, strict=True):
        if k == 0 or o.structure or np.mean(obs.first_seen[o.indices] == k) < NEW_FRACTION:
            continue
        same = [g for g in gone if g["label"] == o.label]
        if not same:
            row["change"] = "new"
            continue
        g = min(same, key=lambda g: float(np.linalg.norm(np.subtract(g["centroid"], o.centroid))))
        row["change"], row["moved_from"] = "moved", g["centroid"]
        gone.remove(g)
    return {"update": k, "captures": captures, "objects": rows, "gone": gone}
