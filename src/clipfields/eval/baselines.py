"""Training-free baselines that see exactly the field's inputs (labelled posed RGB-D views).

- :class:`VoxelMap` (the OK-Robot VoxelMap idea): the labelled views' points go into a voxel
  grid holding weighted label votes; a query point takes the vote distribution of its nearest
  labelled voxel (``scipy.spatial.cKDTree``), or is *unknown* beyond ``max_distance``.
- :class:`Reprojection` (2D label transfer): each labelled view's points are projected into the
  test view with a z-buffer (nearest point per pixel wins); a splatted label is kept where its
  depth agrees with the test view's depth (occlusion test); the views' surviving labels vote
  (weights summed); small holes are filled from the nearest voted pixel within
  ``fill_radius`` pixels; what is still empty is *unknown*.

Unknown pixels are predicted as ``background`` (label 0) with uniform class scores ``1/C``:
the label set is closed (background is the catch-all class), and uniform scores rank them
between confident hits and confident misses for average precision.

Both return, for a test view, ``labels [H,W] int32`` and ``scores [C,H,W] float32``
(per-class vote fractions), the same outputs the field's ``segment`` gives; with
``return_confidence=True`` also ``confidence [H,W] float32``: the **vote margin**, the summed
weight of the winning label's votes minus that of the runner-up (0 where unknown). The vote
fraction of the winner is near 1 almost everywhere (most pixels see one label only), so as a
detection score it ranks masks almost at random; the margin counts how much labelled evidence
(points in the voxel; agreeing views) backs the label, and ranks. The evaluation harness scores
the baselines' instance masks both ways (:func:`experiments.evaluate`). The
margin was chosen before any scoring, as the simplest support count that also drops where labels
disagree; no alternative was tried on the scored views.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree

from clipfields.geometry import project, unproject

BACKGROUND = 0


def labelled_points(
    depth: np.ndarray,
    K: np.ndarray,
    pose: np.ndarray,
    labels: np.ndarray,
    weights: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """World points of a view's pixels that have depth and a label ``>= 0``.

    Returns ``(xyz [N,3] f32, label [N] int32, weight [N] f32)``.
    """
    lab = np.asarray(labels)
    xyz, idx = unproject(depth, K, pose, mask=lab >= 0)
    w = np.ones(len(idx), np.float32) if weights is None else np.asarray(weights).ravel()[idx]
    return xyz, lab.ravel()[idx].astype(np.int32), w.astype(np.float32)


def vote_margin(votes: np.ndarray) -> np.ndarray:
    """``[N,C]`` summed vote weights -> ``[N]`` float32: the top weight minus the second (the
    top weight itself when C is 1; 0 for a row without votes)."""
    v = np.asarray(votes, np.float64)
    if v.shape[1] < 2:
        return v[:, 0].astype(np.float32) if v.shape[1] else np.zeros(len(v), np.float32)
    top2 = -np.partition(-v, 1, axis=1)[:, :2]
    return (top2[:, 0] - top2[:, 1]).astype(np.float32)


def _finish(votes: np.ndarray, known: np.ndarray, num_classes: int):
    """Votes ``[N,C]`` + known mask -> labels ``[N]``, normalised scores ``[N,C]`` and the
    vote margin ``[N]`` (0 where unknown)."""
    n = votes.shape[0]
    scores = np.full((n, num_classes), 1.0 / num_classes, np.float32)
    labels = np.full(n, BACKGROUND, np.int32)
    margin = np.zeros(n, np.float32)
    tot = votes[known].sum(1, keepdims=True)
    good = np.zeros(n, bool)
    good[np.flatnonzero(known)[tot[:, 0] > 0]] = True
    scores[good] = votes[good] / votes[good].sum(1, keepdims=True)
    labels[good] = np.argmax(votes[good], axis=1)
    margin[good] = vote_margin(votes[good])
    return labels, scores, margin


class VoxelMap:
    """Labelled voxel map queried by nearest labelled voxel (no training).

    Args:
        num_classes: C (label ids ``0..C-1``).
        voxel_size: voxel edge, metres.
        max_distance: a query farther than this from every labelled voxel centre is unknown.
    """

    def __init__(self, num_classes: int, voxel_size: float = 0.01, max_distance: float = 0.05):
        if voxel_size <= 0 or max_distance <= 0:
            raise ValueError("voxel_size and max_distance must be > 0")
        self.num_classes = num_classes
        self.voxel_size = float(voxel_size)
        self.max_distance = float(max_distance)
        self._xyz: list[np.ndarray] = []
        self._lab: list[np.ndarray] = []
        self._w: list[np.ndarray] = []
        self._tree = None

    def add_points(self, xyz: np.ndarray, labels: np.ndarray, weights=None) -> None:
        """Add labelled world points (labels ``< 0`` are dropped)."""
        labels = np.asarray(labels)
        keep = labels >= 0
        if np.any(labels[keep] >= self.num_classes):
            raise ValueError(f"labels must lie in 0..{self.num_classes - 1}")
        w = np.ones(len(labels), np.float32) if weights is None else np.asarray(weights)
        self._xyz.append(np.asarray(xyz, np.float64)[keep])
        self._lab.append(labels[keep].astype(np.int64))
        self._w.append(w[keep].astype(np.float64))
        self._tree = None

    def add_view(self, depth, K, pose, labels, weights=None) -> None:
        """Add a labelled view (pixels with depth and a label ``>= 0``)."""
        xyz, lab, w = labelled_points(depth, K, pose, labels, weights)
        self.add_points(xyz, lab, w)

    def build(self) -> None:
        """Voxelise the points: one centre (mean position) and one vote vector per voxel."""
        xyz = np.concatenate(self._xyz) if self._xyz else np.zeros((0, 3))
        lab = np.concatenate(self._lab) if self._lab else np.zeros(0, np.int64)
        w = np.concatenate(self._w) if self._w else np.zeros(0)
        if len(xyz) == 0:
            raise ValueError("voxel map has no labelled points")
        ijk = np.floor(xyz / self.voxel_size).astype(np.int64)
        _, inv = np.unique(ijk, axis=0, return_inverse=True)
        inv = inv.ravel()
        m = int(inv.max()) + 1
        cnt = np.bincount(inv, minlength=m).astype(np.float64)
        centres = np.stack([np.bincount(inv, xyz[:, j], m) for j in range(3)], 1) / cnt[:, None]
        votes = np.zeros((m, self.num_classes))
        np.add.at(votes, (inv, lab), w)
        self.centres, self.votes = centres, votes
        self._tree = cKDTree(centres)

    def __len__(self) -> int:
        if self._tree is None:
            self.build()
        return len(self.centres)

    def predict_points(self, xyz: np.ndarray, return_confidence: bool = False):
        """``xyz [N,3]`` world -> ``(labels [N] int32, scores [N,C] f32)``, plus the vote
        margin ``[N] f32`` (weighted points of the voxel) with ``return_confidence``."""
        if self._tree is None:
            self.build()
        d, i = self._tree.query(np.asarray(xyz, np.float64), k=1)
        known = d <= self.max_distance
        votes = np.zeros((len(i), self.num_classes))
        votes[known] = self.votes[i[known]]
        labels, scores, margin = _finish(votes, known, self.num_classes)
        return (labels, scores, margin) if return_confidence else (labels, scores)

    def segment(self, depth, K, pose, return_confidence: bool = False):
        """Per-pixel ``(labels [H,W] int32, scores [C,H,W] f32)`` of a view, plus the vote
        margin ``[H,W] f32`` with ``return_confidence``; pixels without depth get background,
        uniform scores and margin 0 (the harness never scores them)."""
        h, w = depth.shape
        labels = np.full(h * w, BACKGROUND, np.int32)
        scores = np.full((self.num_classes, h * w), 1.0 / self.num_classes, np.float32)
        margin = np.zeros(h * w, np.float32)
        xyz, idx = unproject(depth, K, pose)
        if len(idx):
            lab, sc, mg = self.predict_points(xyz, return_confidence=True)
            labels[idx] = lab
            scores[:, idx] = sc.T
            margin[idx] = mg
        out = labels.reshape(h, w), scores.reshape(self.num_classes, h, w)
        return (*out, margin.reshape(h, w)) if return_confidence else out


class Reprojection:
    """2D label transfer from labelled views into a test view through depth and pose.

    Args:
        num_classes: C.
        depth_tolerance: a splatted label is kept only where ``|z - depth_test| <=`` this
            (metres), which discards labels of surfaces hidden in the test view.
        fill_radius: holes (test pixels with depth but no surviving label) take the votes of
            the nearest voted pixel within this many pixels; 0 disables filling.
    """

    def __init__(self, num_classes: int, depth_tolerance: float = 0.02, fill_radius: float = 4.0):
        self.num_classes = num_classes
        self.depth_tolerance = float(depth_tolerance)
        self.fill_radius = float(fill_radius)
        self._views: list[tuple[np.ndarray, np.ndarray, np.ndarray]] = []

    def add_view(self, depth, K, pose, labels, weights=None) -> None:
        """Add a labelled view (pixels with depth and a label ``>= 0``)."""
        xyz, lab, w = labelled_points(depth, K, pose, labels, weights)
        if np.any(lab >= self.num_classes):
            raise ValueError(f"labels must lie in 0..{self.num_classes - 1}")
        self._views.append((xyz, lab, w))

    def splat(self, xyz, lab, w, depth, K, pose) -> np.ndarray:
        """Votes ``[H*W, C]`` of one labelled view's points in the test view (z-buffered)."""
        h, wd = depth.shape
        votes = np.zeros((h * wd, self.num_classes), np.float32)
        uv, z = project(xyz, K, pose)
        u = np.rint(uv[:, 0]).astype(np.int64)
        v = np.rint(uv[:, 1]).astype(np.int64)
        ok = (z > 0) & (u >= 0) & (u < wd) & (v >= 0) & (v < h)
        pix = v[ok] * wd + u[ok]
        z, lab, w = z[ok], lab[ok], w[ok]
        order = np.lexsort((z, pix))  # by pixel, nearest first
        pix, z, lab, w = pix[order], z[order], lab[order], w[order]
        if len(pix) == 0:  # (in a room, most labelled views see nothing of a test view)
            return votes
        first = np.r_[True, pix[1:] != pix[:-1]]  # z-buffer: nearest point per pixel
        pix, z, lab, w = pix[first], z[first], lab[first], w[first]
        d = depth.ravel()[pix]
        agree = (d > 0) & (np.abs(z - d) <= self.depth_tolerance)
        votes[pix[agree], lab[agree]] += w[agree]
        return votes

    def segment(self, depth, K, pose, return_confidence: bool = False):
        """Per-pixel ``(labels [H,W] int32, scores [C,H,W] f32)`` of a test view, plus the
        vote margin ``[H,W] f32`` (summed weights of agreeing views; a filled hole takes its
        source pixel's) with ``return_confidence``."""
        if not self._views:
            raise ValueError("reprojection has no labelled views")
        h, wd = depth.shape
        votes = np.zeros((h * wd, self.num_classes), np.float32)
        for xyz, lab, w in self._views:
            votes += self.splat(xyz, lab, w, depth, K, pose)
        has_depth = depth.ravel() > 0
        voted = votes.sum(1) > 0
        known = voted & has_depth
        holes = has_depth & ~voted
        if self.fill_radius > 0 and holes.any() and known.any():
            src = np.flatnonzero(known)
            dst = np.flatnonzero(holes)
            tree = cKDTree(np.stack([src // wd, src % wd], 1))
            dist, j = tree.query(
                np.stack([dst // wd, dst % wd], 1),
                k=1,
                distance_upper_bound=self.fill_radius + 1e-6,
            )
            hit = np.isfinite(dist)
            votes[dst[hit]] = votes[src[j[hit]]]
            known[dst[hit]] = True
        labels, scores, margin = _finish(votes, known, self.num_classes)
        out = labels.reshape(h, wd), scores.T.reshape(self.num_classes, h, wd)
        return (*out, margin.reshape(h, wd)) if return_confidence else out
