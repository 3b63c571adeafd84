"""Segmentation: per-pixel labels of a posed depth view.

:func:`check_view` validates a posed depth view (shape, a rigid pose, intrinsics that fit the
image, plausible geometry) and :func:`segment` is the body of
:meth:`~clipfields.memory.Memory.segment` as a function of the memory (``mem``): each pixel
with depth is back-projected to a world point and labelled from the cached features of the
nearest scene point, or by the field itself where no scene point is near.
"""

from __future__ import annotations

import numpy as np

from clipfields.errors import ClipFieldsError
from clipfields.geometry import intrinsics_problem, rigid_problem, unproject
from clipfields.memory._result import SegmentResult

#: :func:`check_view`'s plausibility limits: the largest ``|pixel offset| / focal length`` and
#: the largest pose translation / back-projected coordinate (metres).
MAX_RAY_SLOPE = 1e4
MAX_COORD_M = 1e6


def check_view(depth, pose, K) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Validate a posed depth view; returns ``(depth [H,W] f32, pose [4,4] f64, K [3,3] f64)``.

    Raises:
        ClipFieldsError: depth not ``[H,W]``; a non-rigid pose; intrinsics that are not a
            pinhole matrix, or whose principal point lies outside the image or more than 25% of
            the image size from its centre (intrinsics of another resolution).
    """
    depth = np.asarray(depth)
    if depth.ndim != 2 or depth.size == 0:
        raise ClipFieldsError(f"depth must be a [H,W] image, got shape {depth.shape}")
    depth = depth.astype(np.float32)
    if not np.all(np.isfinite(depth)):
        depth = np.where(np.isfinite(depth), depth, 0.0).astype(np.float32)
    h, w = depth.shape
    prob = rigid_problem(pose)
    if prob:
        raise ClipFieldsError(prob)
    K = np.asarray(K, dtype=np.float64)
    prob = intrinsics_problem(K, w, h)
    if prob:
        raise ClipFieldsError(f"intrinsics do not fit the {w}x{h} depth image: {prob}")
    cx, cy = K[0, 2], K[1, 2]
    # rays steeper than this (a field of view over ~179.99 degrees) are a broken K, and would
    # back-project to points far beyond float32 (fx = 1e-300: infinite points)
    for f, half, name in (
        (K[0, 0], max(cx, w - 1 - cx), "fx"),
        (K[1, 1], max(cy, h - 1 - cy), "fy"),
    ):
        if half / f > MAX_RAY_SLOPE:
            raise ClipFieldsError(
                f"intrinsics do not fit the {w}x{h} depth image: {name}={f:g} pixels is "
                f"implausibly small (rays up to {half / f:.3g} times wider than deep)"
            )
    t = np.asarray(pose, dtype=np.float64)[:3, 3]
    if np.abs(t).max() > MAX_COORD_M:
        raise ClipFieldsError(
            f"pose translation {t.tolist()} is implausibly far (over {MAX_COORD_M:g} m from the "
            "origin)"
        )
    if abs(cx - (w - 1) / 2) > 0.25 * w or abs(cy - (h - 1) / 2) > 0.25 * h:
        raise ClipFieldsError(
            f"intrinsics do not fit the {w}x{h} depth image: principal point ({cx:g}, {cy:g}) "
            f"is far from the image centre ({(w - 1) / 2:g}, {(h - 1) / 2:g}); are they for "
            "another resolution?"
        )
    return depth, np.asarray(pose, dtype=np.float64), K


def segment(mem, depth, pose, K, *, labels, method, radius, chunk, unknown) -> SegmentResult:
    """:meth:`~clipfields.memory.Memory.segment` over ``mem`` (arguments as there)."""
    if unknown is not None and not 0.0 < float(unknown) <= 1.0:
        raise ClipFieldsError(f"unknown must be a fraction in (0, 1], got {unknown}")
    depth, pose, K = check_view(depth, pose, K)
    if method not in ("auto", "field", "nearest"):
        raise ClipFieldsError(f"unknown segmentation method {method!r}")
    names, E = mem._label_set(labels)
    h, w = depth.shape
    with np.errstate(over="ignore", invalid="ignore"):  # overflow is refused just below
        pts, flat = unproject(depth, K, pose)
        n_bad = int((~(np.abs(pts) <= MAX_COORD_M)).any(axis=1).sum())  # NaN counts too
    if n_bad:
        raise ClipFieldsError(
            f"{n_bad} pixels back-project to points over {MAX_COORD_M:g} m away or not finite "
            "(absurd depth values for these intrinsics and pose)"
        )
    lab = np.full(h * w, -1, np.int32)
    sc = np.full(h * w, np.nan, np.float32)
    inst = None if mem.instance is None else np.full(h * w, -1, np.int32)
    n = len(pts)
    use_field = np.zeros(n, bool)
    if method == "field":
        if not mem.has_field:
            raise ClipFieldsError("this memory has no field to evaluate")
        use_field[:] = True
    else:
        r = radius if radius is not None else max(2.5 * mem.point_spacing, 0.01)
        if n:
            d, nn = mem.tree.query(pts, k=1, distance_upper_bound=r)
        else:  # a view that sees nothing: every pixel stays -1
            d, nn = np.zeros(0), np.zeros(0, np.int64)
        near = np.isfinite(d)
        ids, best = mem.label_scene(None) if labels is None else mem.label_scene(names)
        lab[flat[near]] = ids[nn[near]]
        sc[flat[near]] = best[nn[near]]
        if inst is not None:
            inst[flat[near]] = mem.instance[nn[near]]
        if method == "auto" and mem.has_field:
            use_field = ~near
    nf = int(use_field.sum())
    if nf:  # the field itself: torch (a segment from the store alone needs none)
        import torch  # lazy: the field itself runs here

        Et = torch.from_numpy(E)
        p = torch.from_numpy(pts[use_field])
        fi = flat[use_field]
        heads = ["semantic"] + (["instance"] if inst is not None else [])
        # streamed, not ClipField.predict: each chunk's [chunk, D] outputs are reduced to
        # labels before the next is computed (a 2048x2048 view far from the cloud would
        # otherwise hold 4M x 768 floats), and every chunk is one call of the field, which
        # the server's abandonment check wraps
        with torch.inference_mode():
            for s in range(0, nf, chunk):
                out = mem.field(p[s : s + chunk], heads=heads)
                f = torch.nn.functional.normalize(out["semantic"].float(), dim=-1)
                v, i = (f @ Et.T).max(dim=1)
                lab[fi[s : s + chunk]] = i.numpy().astype(np.int32)
                sc[fi[s : s + chunk]] = v.numpy()
                if inst is not None:
                    inst[fi[s : s + chunk]] = out["instance"].argmax(dim=1).numpy() - 1
    used = "field" if method == "field" else ("nearest+field" if nf else "nearest")
    names = list(names)
    if unknown is not None:
        ids_s, best_s = mem.label_scene(None if labels is None else names)
        med = np.full(len(names), np.inf, np.float32)
        for j in np.unique(ids_s):
            med[j] = np.median(best_s[ids_s == j])
        has = lab >= 0
        low = np.zeros_like(has)
        low[has] = sc[has] < float(unknown) * med[lab[has]]
        lab[low] = len(names)
        names.append("unknown")
    return SegmentResult(
        labels=lab.reshape(h, w),
        scores=sc.reshape(h, w),
        label_names=names,
        instance=None if inst is None else inst.reshape(h, w),
        method=used,
        field_pixels=nf,
    )
