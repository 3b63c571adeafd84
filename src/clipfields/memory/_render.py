"""Heatmap images of a query's scores over the scene cloud.

The body of :meth:`~clipfields.memory.Memory.render_png` as a function of the memory (``mem``):
a camera (given, or a bird's-eye view along the scene's up), the scores as colours splatted
with a z-buffer (:mod:`clipfields.render`), the top answers marked and the query as caption.
"""

from __future__ import annotations

import numpy as np

from clipfields import render
from clipfields.errors import ClipFieldsError
from clipfields.memory._result import QueryResult


def render_png(mem, path, result, *, pose, K, width, height, up, cmap) -> np.ndarray:
    """:meth:`~clipfields.memory.Memory.render_png` over ``mem`` (arguments as there)."""
    scores = result.scores if isinstance(result, QueryResult) else np.asarray(result)
    if pose is None:
        if up is None:
            up = mem.floor().up
        pose, K = render.birds_eye_camera(mem.xyz, up, width, height)
    elif K is None:
        raise ClipFieldsError("render_png needs K with pose")
    colors = render.heat_colors(scores, mem.rgb, cmap=cmap)
    img, _ = render.render_points(
        mem.xyz, colors, pose, K, width, height, point_size=1.2 * mem.point_spacing
    )
    if isinstance(result, QueryResult):
        pts = np.array([t["xyz"] for t in result.top_k])
        img = render.draw_markers(img, pts, pose, K)
        img = render.add_caption(img, f"{result.query} [{result.mode}]")
    if path is not None:
        render.save_png(path, img)
    return img
