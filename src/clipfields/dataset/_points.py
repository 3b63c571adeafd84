"""The builder's point stage: which labelled pixels of a frame become points (seeded per
frame), and their world positions, distances and per-point fields.

Pure functions of one frame and its label instances; the builder (:mod:`._build`) appends
their rows to the chunk it is writing.
"""

from __future__ import annotations

import numpy as np


def _sample_pixels(depth, insts, config, i: int) -> tuple[np.ndarray, np.ndarray]:
    """The kept labelled pixels of frame ``i``: flat pixel indices ``[n] int64`` and the index
    of the instance each belongs to ``[n] int32``, in instance order.

    A pixel is a candidate where its instance's mask holds and the depth is valid (> 0); each
    is kept with probability ``config.subsample``, then a uniform random subset of at most
    ``config.max_points_per_frame`` stays (seeded by ``(config.seed, i)``).
    """
    valid = depth.ravel() > 0
    cand_flat, cand_inst = [], []
    for k, it in enumerate(insts):
        f_ = np.flatnonzero(it.mask.ravel() & valid)
        cand_flat.append(f_)
        cand_inst.append(np.full(len(f_), k, np.int32))
    if insts:
        cflat = np.concatenate(cand_flat)
        cinst = np.concatenate(cand_inst)
    else:
        cflat = np.zeros(0, np.int64)
        cinst = np.zeros(0, np.int32)
    rng = np.random.default_rng([config.seed, i])
    if config.subsample < 1.0 and len(cflat):
        keep = rng.random(len(cflat)) < config.subsample
        cflat, cinst = cflat[keep], cinst[keep]
    if len(cflat) > config.max_points_per_frame:
        keep = np.sort(rng.choice(len(cflat), config.max_points_per_frame, replace=False))
        cflat, cinst = cflat[keep], cinst[keep]
    return cflat, cinst


def _pixels_to_world(depth, K, pose, flat):
    """World xyz ``[n,3] f32`` and camera distance ``[n] f32`` of flat pixel indices."""
    h, w = depth.shape
    z = depth.ravel()[flat].astype(np.float64)
    u = (flat % w).astype(np.float64)
    v = (flat // w).astype(np.float64)
    fx, fy, cx, cy, s = K[0, 0], K[1, 1], K[0, 2], K[1, 2], K[0, 1]
    y = (v - cy) / fy * z
    x = ((u - cx) - s * (v - cy) / fy) / fx * z
    cam = np.stack([x, y, z], axis=1)
    dist = np.sqrt((cam * cam).sum(1)).astype(np.float32)
    world = cam @ np.asarray(pose, np.float64)[:3, :3].T + np.asarray(pose, np.float64)[:3, 3]
    return world.astype(np.float32), dist


def _point_rows(frame, i, insts, cflat, cinst, region_rows, vocab, vindex) -> dict:
    """The :data:`~clipfields.dataset.POINT_FIELDS` arrays of frame ``i``'s kept pixels
    (``cflat``, ``cinst`` from :func:`_sample_pixels`; ``region_rows[k]``: the view row of
    instance k). Labels not yet in ``vocab`` are appended to it (and ``vindex``), in instance
    order."""
    xyz, dist = _pixels_to_world(frame.depth, frame.K, frame.pose, cflat)
    lab = np.empty(len(insts), np.int32)
    for k, it in enumerate(insts):
        if it.label not in vindex:
            vindex[it.label] = len(vocab)
            vocab.append(it.label)
        lab[k] = vindex[it.label]
    conf = np.empty(len(cflat), np.float32)
    for k, it in enumerate(insts):
        sel = cinst == k
        c = it.confidence
        conf[sel] = c.ravel()[cflat[sel]] if isinstance(c, np.ndarray) else c
    inst_id = np.array(
        [-1 if it.instance_id is None else int(it.instance_id) for it in insts],
        np.int32,
    )
    return {
        "xyz": xyz,
        "label": lab[cinst],
        "confidence": conf,
        "instance": inst_id[cinst],
        "frame": np.full(len(cflat), i, np.int32),
        "distance": dist,
        "view": np.asarray(region_rows, np.int32)[cinst],
        "rgb": frame.rgb.reshape(-1, 3)[cflat],
    }
