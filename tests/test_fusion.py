"""Voxel fusion: exact against a naive reference, and the kitchen fuses into one consistent
cloud (overlapping frames agree to under 1 cm)."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial import cKDTree

from clipfields.fusion import (
    VoxelGrid,
    combine_rows,
    ply_bytes,
    read_ply,
    reduce_columns,
    reduce_points,
    reduce_rows,
    write_ply,
)
from clipfields.geometry import unproject
from clipfields.ingest import frame_columns, frame_points, ingest, pixel_stride_for
from clipfields.io import open_capture


def naive_voxel_means(points, rgb, vs):
    """Reference: group by floor(p / vs) (float32, like the grid) with np.unique."""
    ijk = np.floor(points.astype(np.float32) * np.float32(1 / vs)).astype(np.int64)
    u, inv, cnt = np.unique(ijk, axis=0, return_inverse=True, return_counts=True)
    s = np.zeros((len(u), 6))
    np.add.at(s, inv.ravel(), np.c_[points.astype(np.float64), rgb.astype(np.float64)])
    order = np.lexsort((u[:, 2], u[:, 1], u[:, 0]))
    return (s / cnt[:, None])[order], cnt[order]


@pytest.mark.parametrize("merge_every", [50, 1000, 1 << 21])
def test_grid_matches_naive_reference(merge_every):
    rng = np.random.default_rng(0)
    batches = []
    for _ in range(25):
        n = int(rng.integers(0, 3000))
        p = (rng.normal(size=(n, 3)) * [2, 1, 0.5] - [1, 0, 3]).astype(np.float32)
        c = rng.integers(0, 256, (n, 3), dtype=np.uint8)
        batches.append((p, c))
    g = VoxelGrid(0.1, merge_every=merge_every)
    for p, c in batches:
        g.add(p, c)
    xyz, rgb = g.points()
    P = np.concatenate([b[0] for b in batches])
    C = np.concatenate([b[1] for b in batches])
    ref, cnt = naive_voxel_means(P, C, 0.1)
    assert len(g) == len(ref) == len(xyz)
    np.testing.assert_allclose(xyz, ref[:, :3], atol=1e-5)
    np.testing.assert_array_equal(rgb, np.clip(np.rint(ref[:, 3:]), 0, 255).astype(np.uint8))
    np.testing.assert_array_equal(g.counts(), cnt)
    assert g.counts().sum() == len(P)


def naive_reduce(points, rgb, vs):
    """Reference per-batch reduction: ``np.unique`` on the packed voxel keys, float64 sums with
    ``np.add.at`` in point order, stored as float32 (what :func:`reduce_points` promises)."""
    keys = VoxelGrid(vs).keys(points)
    u, inv = np.unique(keys, return_inverse=True)
    s = np.zeros((len(u), 7))
    cols = [points.astype(np.float64)]
    cols.append(np.zeros((len(points), 3)) if rgb is None else rgb.astype(np.float64))
    np.add.at(s, inv.ravel(), np.c_[cols[0], cols[1], np.ones(len(points))])
    return u, s.astype(np.float32).T


def _assert_same_batch(got, ref):
    np.testing.assert_array_equal(got[0], ref[0])
    assert got[1].shape == ref[1].shape and got[1].dtype == np.float32
    np.testing.assert_array_equal(got[1], ref[1])  # bit for bit, not to a tolerance


def test_reduce_points_equals_the_naive_reduction_bit_for_bit():
    rng = np.random.default_rng(3)
    for n, scale in ((1, 1.0), (5000, 2.0), (20000, 0.3)):
        p = (rng.normal(size=(n, 3)) * scale + [0.5, -1, 2]).astype(np.float32)
        c = rng.integers(0, 256, (n, 3), dtype=np.uint8)
        _assert_same_batch(reduce_points(p, c, 0.05), naive_reduce(p, c, 0.05))
        _assert_same_batch(reduce_points(p, None, 0.05), naive_reduce(p, None, 0.05))
    # many points in one voxel: the colour sums outgrow the packed float64 and are summed apart
    p = np.full((70000, 3), 0.25, np.float32)
    c = np.full((70000, 3), 255, np.uint8)
    _assert_same_batch(reduce_points(p, c, 1.0), naive_reduce(p, c, 1.0))


def test_kitchen_frame_reduction_equals_the_naive_reduction_bit_for_bit(kitchen_path):
    f = open_capture(kitchen_path).read(7)
    x, y, z, rgb = frame_columns(f)
    got = reduce_columns(x, y, z, rgb, 0.01)
    _assert_same_batch(got, naive_reduce(np.stack([x, y, z], 1), rgb, 0.01))
    keys, rows = reduce_rows(x, y, z, rgb, 0.01)
    assert rows.shape == (len(keys), 7) and rows.flags.c_contiguous


def test_combined_batches_add_like_the_batches_one_by_one():
    """combine_rows then one add gives the grid of adding each batch: bit for bit here, as on
    the kitchen (see :func:`clipfields.fusion.combine_rows` for when float64 could round)."""
    rng = np.random.default_rng(4)
    batches = []
    for _ in range(6):
        n = int(rng.integers(1, 4000))
        p = (rng.normal(size=(n, 3)) * 0.5 + [3, 2, 1]).astype(np.float32)
        batches.append(reduce_rows(*p.T, rng.integers(0, 256, (n, 3), dtype=np.uint8), 0.1))
    one = VoxelGrid(0.1)
    for k, r in batches:
        one.add_rows(k, r)
    keys, rows = combine_rows(batches)
    assert np.all(np.diff(keys) > 0) and rows.dtype == np.float64
    combined = VoxelGrid(0.1)
    combined.add_rows(keys, rows)
    for a, b in zip(one.sums(), combined.sums(), strict=True):
        np.testing.assert_array_equal(a, b)
    assert combine_rows([])[0].shape == (0,) and combine_rows(batches[:1])[0] is batches[0][0]


def test_grid_without_colour_and_empty():
    g = VoxelGrid(0.5)
    g.add(np.zeros((0, 3), np.float32))
    assert len(g) == 0
    xyz, rgb = g.points()
    assert xyz.shape == (0, 3) and rgb.shape == (0, 3)
    g.add(np.array([[0.1, 0.1, 0.1], [0.2, 0.2, 0.2], [1.1, 0, 0]], np.float32))
    xyz, rgb = g.points()
    assert len(g) == 2 and (rgb == 0).all()
    np.testing.assert_allclose(xyz[0], [0.15, 0.15, 0.15], atol=1e-6)


def test_reduce_points_wide_extent_fallback():
    # a batch spanning more voxels per axis than the packed local sort allows
    p = np.array([[-9000.0, 0, 0], [9000.0, 0, 0], [9000.004, 0, 0], [0, 5, -7000]], np.float32)
    keys, acc = reduce_points(p, None, 0.01)
    assert len(keys) == 3 and np.all(np.diff(keys) > 0)
    assert acc[6].sum() == 4


def test_out_of_range_points_raise():
    with pytest.raises(ValueError, match="too far from the origin"):
        VoxelGrid(0.001).add(np.array([[5000.0, 0, 0]], np.float32))
    with pytest.raises(ValueError):
        VoxelGrid(0)


def test_ply_round_trip(tmp_path):
    rng = np.random.default_rng(1)
    xyz = rng.normal(size=(100, 3)).astype(np.float32)
    rgb = rng.integers(0, 256, (100, 3), dtype=np.uint8)
    write_ply(tmp_path / "a.ply", xyz, rgb, {"score": rng.random(100)})
    d = read_ply(tmp_path / "a.ply")
    np.testing.assert_array_equal(np.stack([d["x"], d["y"], d["z"]], 1), xyz)
    np.testing.assert_array_equal(np.stack([d["red"], d["green"], d["blue"]], 1), rgb)
    assert d["score"].shape == (100,)
    assert ply_bytes(xyz).startswith(b"ply\nformat binary_little_endian 1.0\nelement vertex 100")


def test_frame_points_equals_unproject(kitchen_path):
    f = open_capture(kitchen_path).read(7)
    a, _ = unproject(f.depth, f.K, f.pose)
    b, rgb = frame_points(f)
    np.testing.assert_allclose(a, b, atol=1e-5)
    assert rgb.shape == b.shape and rgb.dtype == np.uint8


def median_nn(a: np.ndarray, b: np.ndarray | None, gate: float = 0.05,
              tree: cKDTree | None = None) -> tuple[float, float]:  # fmt: skip
    """Median distance from points of ``a`` to the nearest point of ``b`` (within ``gate``),
    and the fraction of ``a`` within the gate. ``tree``: ``cKDTree(b)``, built already."""
    d, _ = (tree if tree is not None else cKDTree(b)).query(a, distance_upper_bound=gate)
    ok = np.isfinite(d)
    return float(np.median(d[ok])), float(ok.mean())


def _pair(cap, i, j):
    a, _ = unproject(*(lambda f: (f.depth, f.K, f.pose))(cap.read(i)))
    b, _ = unproject(*(lambda f: (f.depth, f.K, f.pose))(cap.read(j)))
    return median_nn(b[::2], a)


@pytest.mark.parametrize("i", [0, 330, 660, 960])
def test_kitchen_overlapping_frames_agree(kitchen_path, i):
    cap = open_capture(kitchen_path)
    med, frac = _pair(cap, i, i + 20)
    assert frac > 0.3, f"frames {i} and {i + 20} barely overlap ({frac:.0%})"
    assert med < 0.01, f"frames {i}, {i + 20}: median distance {med * 1000:.1f} mm"


@pytest.mark.parametrize("workers", [1, 2])
def test_ingest_equals_adding_frame_by_frame(kitchen_path, workers):
    """The ingest pipeline (chunks of frames summed in worker threads, then merged) writes the
    cloud of the plain loop: every frame's points added to one grid in order. Bit for bit."""
    cap = open_capture(kitchen_path, stop=200, stride=10)  # 20 frames: chunks of 8, 8, 4
    ref = VoxelGrid(0.02)
    for i in cap.frame_ids:
        ref.add(*frame_points(cap.read(i)))
    res = ingest(cap, voxel_size=0.02, workers=workers)
    xyz, rgb = ref.points()
    assert res.frames_read == 20 and res.points_in == ref.counts().sum()
    np.testing.assert_array_equal(res.xyz, xyz)
    np.testing.assert_array_equal(res.rgb, rgb)


def test_kitchen_fused_cloud_is_consistent_quick(kitchen_path):
    """Frames 0, 4, ..., 96 fused at 1 cm: frames in between (never fused) lie on the cloud."""
    cap = open_capture(kitchen_path, stop=100, stride=4)
    res = ingest(cap, voxel_size=0.01)
    assert res.frames_read == 25 and not res.skipped
    assert res.points_out > 100_000
    for i in (2, 50, 94):
        f = cap.read(i)
        p, _ = unproject(f.depth, f.K, f.pose)
        med, frac = median_nn(p[::4], res.xyz)
        assert med < 0.01 and frac > 0.95, (i, med, frac)


@pytest.mark.slow
def test_kitchen_full_sequence_consistency(kitchen_path):
    """The whole sequence. Measured on this copy (median over pairs / worst pair): frames
    (i, i+10) for i = 0, 20, ..., 980: 4.5 / 9.6 mm, all 50 under 1 cm; (i, i+20): 5.6 /
    11.1 mm, 48 of 49 under 1 cm, the exception (440, 460) overlapping only 62%. Then every
    50th frame must lie on the cloud fused from all 1000 frames."""
    cap = open_capture(kitchen_path)
    # The pairs of _pair(cap, i, i + gap), each frame read and each tree of frame i built once
    # (both gaps in one pass over i; frame i + 20 is the next i).
    clouds: dict[int, np.ndarray] = {}

    def cloud(i):
        if i not in clouds:
            f = cap.read(i)
            clouds[i] = unproject(f.depth, f.K, f.pose)[0]
        return clouds[i]

    meds: dict[int, list] = {10: [], 20: []}
    for i in range(0, 1000 - 10, 20):
        tree = cKDTree(cloud(i))
        for gap in (10, 20):
            if i + gap < 1000:
                med, frac = median_nn(cloud(i + gap)[::2], None, tree=tree)
                assert frac > 0.3, (i, gap, frac)
                meds[gap].append(med)
        for k in [k for k in clouds if k <= i + 10]:
            del clouds[k]
    assert len(meds[10]) == 50 and len(meds[20]) == 49
    for gap, m in meds.items():
        m = np.array(m)
        assert np.median(m) < 0.007, (gap, np.median(m))
        assert m.max() < (0.01 if gap == 10 else 0.0125), (gap, m.max())
        assert (m < 0.01).mean() >= (1.0 if gap == 10 else 0.95), (gap, m)
    # every 2nd pixel each way: denser than the one sample a voxel that `clipfields build`
    # fuses its scene at (pixel_stride_for: 3 on this capture at 1 cm)
    assert pixel_stride_for(cap.read(0), 0.01) >= 2
    res = ingest(cap, voxel_size=0.01, pixel_stride=2)
    assert res.frames_read == 1000
    fused = cKDTree(res.xyz)  # once, not once per checked frame
    for i in range(0, 1000, 50):
        f = cap.read(i)
        p, _ = unproject(f.depth, f.K, f.pose)
        med, frac = median_nn(p[::4], None, tree=fused)
        assert med < 0.01 and frac > 0.9, (i, med, frac)


def test_strided_frame_points_are_the_strided_pixels(kitchen_path):
    f = open_capture(kitchen_path).read(7)
    a, rgb_a = frame_points(f)
    b, rgb_b = frame_points(f, stride=3)
    valid = f.depth.reshape(-1) > 0
    grid = np.zeros(f.depth.shape, bool)
    grid[::3, ::3] = True
    pick = grid.reshape(-1)[valid]  # the strided pixels among the valid ones, in order
    np.testing.assert_array_equal(b, a[pick])
    np.testing.assert_array_equal(rgb_b, rgb_a[pick])


def test_grid_sums_merge_into_the_one_pass_grid():
    """A grid saved as sums in parts and merged gives the grid of one pass (resumable builds)."""
    rng = np.random.default_rng(2)
    batches = [(rng.normal(size=(2000, 3)).astype(np.float32),
                rng.integers(0, 256, (2000, 3), dtype=np.uint8)) for _ in range(6)]  # fmt: skip
    one = VoxelGrid(0.05)
    parts = [VoxelGrid(0.05), VoxelGrid(0.05)]
    for k, (p, c) in enumerate(batches):
        one.add(p, c)
        parts[k // 3].add(p, c)
    merged = VoxelGrid(0.05)
    for g in parts:
        keys, acc = g.sums()
        assert acc.shape == (7, len(keys)) and acc.dtype == np.float64
        merged.add_reduced(keys, acc)
    np.testing.assert_allclose(merged.points()[0], one.points()[0], rtol=0, atol=1e-6)
    np.testing.assert_array_equal(merged.points()[1], one.points()[1])
    np.testing.assert_array_equal(merged.counts(), one.counts())


@pytest.mark.slow
def test_kitchen_at_the_default_query_resolution_is_a_few_hundred_thousand_points(kitchen_path):
    """All 1000 kitchen frames at the room-scale resolution (2 cm; the builder's automatic
    voxel gives this kitchen 1 cm) and its pixel stride: measured 229,179 points (7.6 M pixels
    in)."""
    from clipfields.ingest import pixel_stride_for

    cap = open_capture(kitchen_path)
    vs = 0.02
    res = ingest(cap, voxel_size=vs, pixel_stride=pixel_stride_for(cap.read(0), vs))
    assert res.frames_read == 1000
    assert 100_000 < res.points_out < 600_000, res.points_out
