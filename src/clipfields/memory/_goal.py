"""Navigation goals: where a mobile robot should stand to look at what a query names.

The body of :meth:`~clipfields.memory.Memory.look_at` as a function of the memory (``mem``):
the query is answered, refused when the found rule says it is not in the scene, and its best
object (or point) handed to :func:`clipfields.navigation.plan_look_at` over the scene cloud.
"""

from __future__ import annotations

import numpy as np

from clipfields.errors import ClipFieldsError
from clipfields.memory._result import not_found_reason
from clipfields.navigation import check_plan_options, plan_look_at


def look_at(mem, target, *, up, mode, require_found, **kwargs) -> dict:
    """:meth:`~clipfields.memory.Memory.look_at` over ``mem`` (arguments as there)."""
    check_plan_options(**kwargs)  # bad options are reported before the query is answered
    extra = {}
    box = None
    if isinstance(target, str):
        res = mem.query(target, mode=mode, top_k=1)
        if require_found and not res.found:
            raise ClipFieldsError(f"{res.query!r} is not in this scene: {not_found_reason(res)}")
        obj = res.object
        if obj is not None:
            xyz, box = obj.centroid, (obj.box_min, obj.box_max)
        else:
            xyz = res.best
        extra = {"query": res.query, "mode": mode, "score": res.score, "found": res.found,
                 "object": None if obj is None else obj.to_json()}  # fmt: skip
    else:
        xyz = np.asarray(target, dtype=np.float64).reshape(-1)
    goal = plan_look_at(mem.xyz, xyz, frame=mem.floor(up), tree=mem.tree, box=box, **kwargs)
    return {**extra, **goal}
