"""Baselines on synthetic posed views with known answers."""

from __future__ import annotations

import numpy as np
import pytest

from clipfields.eval.baselines import Reprojection, VoxelMap
from clipfields.geometry import unproject

H, W = 40, 60
K = np.array([[50.0, 0, 29.5], [0, 50.0, 19.5], [0, 0, 1]])


def _pose(tx=0.0):
    T = np.eye(4)
    T[0, 3] = tx
    return T


def _plane_view(tx=0.0, z=1.0):
    """A fronto-parallel plane at depth z; label 1 where world x < 0, else 2."""
    depth = np.full((H, W), z, np.float32)
    xyz, idx = unproject(depth, K, _pose(tx))
    lab = np.where(xyz[:, 0] < 0, 1, 2).reshape(H, W).astype(np.int32)
    return depth, lab


def test_voxelmap_nearest_and_cutoff():
    vm = VoxelMap(3, voxel_size=0.1, max_distance=0.2)
    pts = np.array([[0.01, 0, 0], [0.02, 0, 0], [0.03, 0, 0], [1.0, 0, 0]])
    vm.add_points(pts, np.array([1, 1, 2, 2]))
    assert len(vm) == 2
    lab, sc = vm.predict_points(np.array([[0.05, 0.05, 0], [1.1, 0, 0], [5, 5, 5]]))
    assert lab.tolist() == [1, 2, 0]  # majority 1 (2 votes of 3); nearest; far -> background
    np.testing.assert_allclose(sc[0], [0, 2 / 3, 1 / 3], atol=1e-6)
    np.testing.assert_allclose(sc[2], [1 / 3] * 3, atol=1e-6)  # unknown: uniform


def test_voxelmap_weights_decide_the_vote():
    vm = VoxelMap(3, voxel_size=1.0, max_distance=1.0)
    vm.add_points(np.zeros((3, 3)), np.array([1, 1, 2]), weights=np.array([0.1, 0.1, 0.9]))
    lab, _ = vm.predict_points(np.zeros((1, 3)))
    assert lab[0] == 2


def test_voxelmap_segments_a_second_view_of_a_plane():
    vm = VoxelMap(3, voxel_size=0.01, max_distance=0.03)
    d0, lab0 = _plane_view(0.0)
    vm.add_view(d0, K, _pose(0.0), lab0)
    d1, lab1 = _plane_view(0.1)
    pred, scores = vm.segment(d1, K, _pose(0.1))
    x = unproject(d1, K, _pose(0.1))[0][:, 0].reshape(H, W)  # world x; view 0 saw x <= 0.61
    seen, far = x < 0.6, x > 0.61 + 0.03
    assert far.any() and (pred[seen] == lab1[seen]).mean() > 0.97
    assert (pred[far] == 0).all()  # beyond the cut-off: background
    assert scores.shape == (3, H, W)


def test_reprojection_transfers_labels_exactly_on_a_plane():
    rp = Reprojection(3, depth_tolerance=0.02, fill_radius=1)
    d0, lab0 = _plane_view(0.0)
    rp.add_view(d0, K, _pose(0.0), lab0)
    d1, lab1 = _plane_view(0.04)
    pred, scores = rp.segment(d1, K, _pose(0.04))
    # view 1 is shifted by 0.04 m = 2 px at z=1: the last 2 columns are not seen by view 0
    assert (pred[:, :-2] == lab1[:, :-2]).all()
    assert (pred[:, -2] == lab1[:, -2]).all()  # filled from 1 px away
    assert (pred[:, -1] == 0).all()  # 2 px from any label: unknown
    np.testing.assert_allclose(scores[:, 0, -1], [1 / 3] * 3, atol=1e-6)


def test_reprojection_of_a_view_that_sees_none_of_a_labelled_view():
    """In a room most labelled views see nothing of a given test view: no votes, no error."""
    rp = Reprojection(3, depth_tolerance=0.02, fill_radius=0)
    d0, lab0 = _plane_view(0.0)
    rp.add_view(d0, K, _pose(0.0), lab0)  # the plane at z=1 in front of the camera
    turned = _pose(0.0)
    turned[:3, :3] = np.diag([-1.0, 1.0, -1.0])  # the test camera looks the other way
    pred, scores = rp.segment(d0, K, turned)
    assert (pred == 0).all() and np.allclose(scores, 1 / 3)


def test_reprojection_drops_occluded_labels():
    rp = Reprojection(3, depth_tolerance=0.02, fill_radius=0)
    d0, lab0 = _plane_view(0.0, z=2.0)  # labelled wall at z=2
    rp.add_view(d0, K, _pose(0.0), lab0)
    d1 = np.full((H, W), 1.0, np.float32)  # the test view sees an occluder at z=1
    pred, scores = rp.segment(d1, K, _pose(0.0))
    assert (pred == 0).all() and np.allclose(scores, 1 / 3)


def test_reprojection_zbuffer_keeps_nearest():
    rp = Reprojection(3, depth_tolerance=0.05, fill_radius=0)
    # one view: a near point (label 1) and a far point (label 2) on the same ray
    depth = np.zeros((H, W), np.float32)
    depth[10, 10] = 1.0
    lab = np.full((H, W), -1, np.int32)
    lab[10, 10] = 1
    rp.add_view(depth, K, _pose(), lab)
    depth2 = np.zeros((H, W), np.float32)
    depth2[10, 10] = 2.0
    lab2 = np.full((H, W), -1, np.int32)
    lab2[10, 10] = 2
    xyz_far, lab_far, w_far = (
        unproject(depth2, K, _pose())[0],
        np.array([2], np.int32),
        np.ones(1, np.float32),
    )
    xyz, l1, w1 = rp._views[0]
    rp._views[0] = (np.concatenate([xyz_far, xyz]), np.r_[lab_far, l1], np.r_[w_far, w1])
    test = np.zeros((H, W), np.float32)
    test[10, 10] = 1.0
    pred, _ = rp.segment(test, K, _pose())
    assert pred[10, 10] == 1


def test_baselines_reject_bad_labels():
    with pytest.raises(ValueError):
        VoxelMap(2).add_points(np.zeros((1, 3)), np.array([5]))
    with pytest.raises(ValueError):
        VoxelMap(2).build()
    with pytest.raises(ValueError):
        Reprojection(2).segment(np.ones((2, 2), np.float32), K, _pose())


def test_vote_margin_is_top_minus_second_weight():
    from clipfields.eval.baselines import vote_margin

    v = np.array([[0.0, 3.0, 1.0], [0.0, 0.0, 0.0], [2.0, 2.0, 0.5], [0.0, 0.0, 0.25]])
    np.testing.assert_allclose(vote_margin(v), [2.0, 0.0, 0.0, 0.25])
    np.testing.assert_allclose(vote_margin(np.array([[4.0]])), [4.0])


def test_voxelmap_margin_counts_the_evidence_behind_the_label():
    vm = VoxelMap(3, voxel_size=0.1, max_distance=0.2)
    # voxel A: 3 votes for 1, 1 for 2 (margin 2); voxel B: one vote for 2 (margin 1)
    pts = np.array([[0.01, 0, 0]] * 4 + [[1.01, 0, 0]])
    vm.add_points(pts, np.array([1, 1, 1, 2, 2]))
    lab, sc, mg = vm.predict_points(np.array([[0.0, 0, 0], [1.0, 0, 0], [9, 9, 9]]), True)
    assert lab.tolist() == [1, 2, 0]
    np.testing.assert_allclose(mg, [2.0, 1.0, 0.0])  # unknown: 0
    # the vote fraction would rank B (1.0) above A (0.75); the margin ranks A first
    assert sc[1, 2] > sc[0, 1] and mg[0] > mg[1]
    d, _ = _plane_view(0.0)
    lab2, sc2, mg2 = vm.segment(d, K, _pose(0.0), return_confidence=True)
    assert mg2.shape == (H, W) and mg2.dtype == np.float32
    np.testing.assert_array_equal(vm.segment(d, K, _pose(0.0))[0], lab2)


def test_reprojection_margin_is_the_number_of_agreeing_views():
    rp = Reprojection(3, depth_tolerance=0.02, fill_radius=0)
    d0, lab0 = _plane_view(0.0)
    for _ in range(3):
        rp.add_view(d0, K, _pose(0.0), lab0)
    bad = np.where(lab0 >= 0, 3 - lab0, -1).astype(np.int32)  # one view with the other labels
    rp.add_view(d0, K, _pose(0.0), bad)
    pred, scores, mg = rp.segment(d0, K, _pose(0.0), return_confidence=True)
    assert (pred == lab0).all()
    np.testing.assert_allclose(mg, 2.0)  # 3 agreeing views minus 1 dissenting
    np.testing.assert_allclose(scores.max(0), 0.75, atol=1e-6)
