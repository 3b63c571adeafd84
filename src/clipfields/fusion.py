"""Streaming voxel fusion of coloured points, and PLY export.

:class:`VoxelGrid` keeps one running mean (position and colour) per occupied voxel, so memory
grows with the scene's surface area, never with the number of frames.

How it stays fast (measured on the 7-Scenes kitchen, ~270k valid points per frame):

1. :func:`reduce_points` pre-reduces each batch (a frame) to per-voxel sums. Instead of
   ``np.unique`` (an argsort plus bookkeeping), it packs the voxel coordinates *relative to the
   batch's own bounding box* together with the point's position in the batch into one int64 and
   runs a single ``np.sort`` (SIMD-accelerated); the sorted positions and the run starts are
   then a 0/1 CSR matrix, and one sparse product per column gives the per-voxel float64 sums
   (each in the points' batch order, exactly what ``np.bincount`` gives, without building a
   per-point group id). A frame shrinks ~5-10x. It touches no shared state and releases the
   GIL in its heavy steps, so worker threads can run it in parallel. :func:`combine_rows` sums
   several reduced batches the same way (ingestion sums chunks of consecutive frames so the
   grid merges once per chunk).
2. :meth:`VoxelGrid.add_reduced` looks the batch's (sorted) keys up in the grid's sorted key
   arrays with ``np.searchsorted``: voxels seen before (most of them, since consecutive frames
   overlap) are updated in place; only new voxels are spliced into a small level of recent
   voxels, itself merged into the main level in one linear pass when it grows past a fraction
   of the grid. Each voxel's sums are one contiguous row (``[M, 7]``: x, y, z, r, g, b,
   count), so an update is one row gather/scatter.

The result is exact: the same sums as accumulating every point individually (up to float64
rounding).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from clipfields.files import atomic_write_bytes

# Voxel keys pack three signed 21-bit integer coordinates into one int64:
# key = (i + OFF) << 42 | (j + OFF) << 21 | (k + OFF). Sorting keys sorts voxels by (i, j, k).
_BITS = 21
_OFF = 1 << (_BITS - 1)
_MASK = (1 << _BITS) - 1


def _pack(ijk: np.ndarray) -> np.ndarray:
    """``[N,3]`` integer voxel coordinates -> ``[N] int64`` keys (raises when out of range)."""
    ijk = ijk.astype(np.int64) + _OFF
    if ijk.size and (ijk.min() < 0 or ijk.max() > _MASK):
        raise ValueError(
            "points lie too far from the origin for this voxel size "
            f"(|coordinate| must be < {1 << (_BITS - 1)} voxels)"
        )
    return (ijk[:, 0] << (2 * _BITS)) | (ijk[:, 1] << _BITS) | ijk[:, 2]


def voxel_keys(points: np.ndarray, voxel_size: float) -> np.ndarray:
    """``[N] int64`` voxel keys of ``[N,3]`` points (metres) at edge ``voxel_size`` (the
    module's key layout: equal keys, equal voxels; raises when out of range)."""
    return _pack(voxel_coords(points, voxel_size))


def voxel_coords(points: np.ndarray, voxel_size: float) -> np.ndarray:
    """``[N,3] int64`` integer voxel coordinates ``floor(p / voxel_size)`` of ``[N,3]`` points."""
    f = np.asarray(points, dtype=np.float32) * np.float32(1.0 / voxel_size)
    return np.floor(f, out=f).astype(np.int64)


def reduce_points(
    points: np.ndarray, rgb: np.ndarray | None, voxel_size: float
) -> tuple[np.ndarray, np.ndarray]:
    """Reduce a batch of points to per-voxel sums.

    Args:
        points: ``[N,3]`` float points, metres.
        rgb: ``[N,3] uint8`` colours, or None (black).
        voxel_size: voxel edge length, metres.

    Returns:
        ``(keys [U] int64, acc [7,U] float32)``: the sorted unique voxel keys of the batch and,
        per voxel, the sums of ``x, y, z`` (metres), of ``r, g, b`` and the number of points
        (row 6). Rows, not columns: each is contiguous, which keeps the merges cheap. The sums
        are accumulated in float64 and stored as float32 (relative error < 1e-7 per batch); the
        grid accumulates batches in float64.
    """
    points = np.asarray(points, dtype=np.float32)
    return reduce_columns(points[:, 0], points[:, 1], points[:, 2], rgb, voxel_size)


def reduce_columns(
    x: np.ndarray, y: np.ndarray, z: np.ndarray, rgb: np.ndarray | None, voxel_size: float
) -> tuple[np.ndarray, np.ndarray]:
    """:func:`reduce_points` for points given as three ``[N] float32`` coordinate columns
    (metres) and ``[N,3] uint8`` colours (or None); avoids building an ``[N,3]`` array."""
    keys, rows = reduce_rows(x, y, z, rgb, voxel_size)
    return keys, rows.T


def reduce_rows(
    x: np.ndarray, y: np.ndarray, z: np.ndarray, rgb: np.ndarray | None, voxel_size: float
) -> tuple[np.ndarray, np.ndarray]:
    """:func:`reduce_columns` with the sums as rows: ``(keys [U] int64, rows [U,7] float32)``,
    one C-contiguous row per voxel (the layout :meth:`VoxelGrid.add_rows` and
    :func:`combine_rows` take without a transpose)."""
    n = len(x)
    if n == 0:
        return np.zeros(0, np.int64), np.zeros((0, 7), np.float32)
    inv = np.float32(1.0 / voxel_size)
    fl = []
    for c in (x, y, z):
        f = np.multiply(c, inv, dtype=np.float32)
        fl.append(np.floor(f, out=f))
    lo = [int(f.min()) for f in fl]
    hi = [int(f.max()) for f in fl]
    if min(lo) + _OFF < 0 or max(hi) + _OFF > _MASK:
        raise ValueError(
            "points lie too far from the origin for this voxel size "
            f"(|coordinate| must be < {_OFF} voxels of {voxel_size:g} m)"
        )
    nb = max(max(h - lo_ for h, lo_ in zip(hi, lo, strict=True)).bit_length(), 1)
    pb = max((n - 1).bit_length(), 1)
    ii = [f.astype(np.int32) for f in fl]  # exact: |values| < 2**21
    del fl
    if 3 * nb + pb <= 63:
        order, skey = _packed_sort(ii, lo, nb, pb)
        del ii
        local = True
    else:  # a batch spanning a huge extent: fall back to an argsort of the global keys
        gk = np.add(ii[0], _OFF, dtype=np.int64) << (2 * _BITS)
        gk |= np.add(ii[1], _OFF, dtype=np.int64) << _BITS
        gk |= np.add(ii[2], _OFF, dtype=np.int64)
        del ii
        order = np.argsort(gk, kind="stable")
        skey = gk[order]
        local = False
    starts = _run_starts(skey)
    counts = np.diff(starts)
    u = len(counts)
    # per-voxel sums in float64, in one sparse product (each voxel's points in their batch
    # order): exact for the colours and counts, and the same float64 sums bincount gives
    cols = [x, y, z]
    packed = None
    if rgb is not None:
        rgb = np.asarray(rgb)
        s = (255 * int(counts.max())).bit_length()
        if 3 * s <= 53 and rgb.dtype == np.uint8:
            # r, g, b packed into one float64 with room for each channel's sum: still exact
            # (integers below 2**53)
            # (no matrix product here: BLAS threads would spin against the ingest workers)
            w = rgb[:, 0].astype(np.float64)
            w += rgb[:, 1] * np.float64(1 << s)
            w += rgb[:, 2] * np.float64(1 << (2 * s))
            cols.append(w)
            packed = s
        else:
            cols += [rgb[:, 0], rgb[:, 1], rgb[:, 2]]
    sums = _group_sums(order, starts, cols)  # [u, len(cols)] float64
    acc = np.empty((u, 7), np.float32)  # per-batch sums: float32 is ample, halves merge traffic
    acc[:, :3] = sums[:, :3]
    if packed is not None:
        p = sums[:, 3].astype(np.int64)
        m = (1 << packed) - 1
        acc[:, 3] = p & m
        acc[:, 4] = (p >> packed) & m
        acc[:, 5] = p >> (2 * packed)
    elif rgb is not None:
        acc[:, 3:6] = sums[:, 3:6]
    else:
        acc[:, 3:6] = 0.0
    acc[:, 6] = counts
    ukey = skey[starts[:-1]]
    if local:  # local key -> global key
        ukey = _global_keys(ukey, [lo_ + _OFF for lo_ in lo], nb)
    return ukey, acc


def _packed_sort(cols, lo, nb: int, pb: int) -> tuple[np.ndarray, np.ndarray]:
    """One plain sort of ``(local voxel key << pb | row index)``, cheaper than an argsort.

    ``cols``: three ``[N]`` integer voxel coordinates; ``lo``: their minima; ``nb``: bits of a
    local coordinate, ``pb``: bits of a row index (``3 * nb + pb <= 63``). Returns ``(order
    [N] int64, skey [N] int64)``: the rows in key order (ascending inside a voxel) and their
    sorted local keys (:func:`_global_keys` turns those back into grid keys)."""
    comb = np.subtract(cols[0], lo[0], dtype=np.int64)
    for c, lo_ in zip(cols[1:], lo[1:], strict=True):
        comb <<= nb
        comb |= np.subtract(c, lo_, dtype=np.int64)
    comb <<= pb
    comb |= np.arange(len(comb), dtype=np.int64)
    comb.sort()
    order = comb & ((1 << pb) - 1)
    comb >>= pb
    return order, comb


def _global_keys(local: np.ndarray, origin, nb: int) -> np.ndarray:
    """Local keys of :func:`_packed_sort` -> grid keys (``origin``: the grid coordinates of the
    local origin, per axis)."""
    m = (1 << nb) - 1
    i = (local >> (2 * nb)) + origin[0]
    j = ((local >> nb) & m) + origin[1]
    k = (local & m) + origin[2]
    return (i << (2 * _BITS)) | (j << _BITS) | k


def _run_starts(skey: np.ndarray) -> np.ndarray:
    """``[U+1] int64``: the positions where the sorted ``[N]`` keys change value, then ``N``
    (so ``np.diff`` gives the run lengths)."""
    n = len(skey)
    flags = np.empty(n + 1, bool)
    flags[0] = flags[n] = True
    np.not_equal(skey[1:], skey[:-1], out=flags[1:n])
    return np.flatnonzero(flags)


def _group_matrix(order: np.ndarray, starts: np.ndarray):
    """The ``[U, N]`` 0/1 CSR matrix whose row ``g`` picks the rows ``order[starts[g]:starts[g+1]]``
    (``order`` a permutation of ``N`` rows, ascending inside each group): multiplying by it sums
    each group (scipy's CSR products release the GIL and accumulate each row's sum in float64
    in index order, exactly like ``np.bincount`` with weights)."""
    import scipy.sparse as sp

    n = len(order)
    return sp.csr_array((_ones(n), order, starts), shape=(len(starts) - 1, n))


def _group_sums(order: np.ndarray, starts: np.ndarray, cols: list[np.ndarray]) -> np.ndarray:
    """``[U, C] float64`` sums of ``C`` columns ``[N]`` over the groups of
    :func:`_group_matrix`, one sparse product per column (no ``[N, C]`` copy)."""
    a = _group_matrix(order, starts)
    out = np.empty((len(starts) - 1, len(cols)), np.float64)
    for j, c in enumerate(cols):
        out[:, j] = a @ np.asarray(c, np.float64)
    return out


def _group_rows(order: np.ndarray, starts: np.ndarray, rows: np.ndarray) -> np.ndarray:
    """``[U, C] float64`` sums of the rows of ``rows [N, C]`` (any real dtype) over the groups
    of :func:`_group_matrix`, in one sparse product."""
    a = _group_matrix(order, starts)
    return np.asarray(a @ np.ascontiguousarray(rows, np.float64))


_ONES = np.ones(0)


def _ones(n: int) -> np.ndarray:
    """A read-only ``[n] float64`` array of ones (one cached buffer, grown as needed)."""
    global _ONES
    if len(_ONES) < n:
        o = np.ones(max(n, 2 * len(_ONES)))
        o.flags.writeable = False
        _ONES = o
    return _ONES[:n]


def combine_rows(batches: list[tuple[np.ndarray, np.ndarray]]) -> tuple[np.ndarray, np.ndarray]:
    """Sum several reduced batches (``(keys [U_i] sorted unique, rows [U_i,7])`` from
    :func:`reduce_rows`, of one voxel size) into one: ``(keys [U] int64 sorted unique, rows
    [U,7] float64)``.

    Each voxel's sums are added in float64 in the batches' order, so adding the result to a
    grid gives what adding the batches one by one does, up to float64 rounding of the order
    of additions: none in practice, since a voxel's per-batch sums are float32 values of
    similar magnitude whose float64 sums are exact (the ingest test pins the kitchen cloud
    bit for bit). Colours and counts are integers: always exact.
    """
    batches = [(k, a) for k, a in batches if len(k)]
    if not batches:
        return np.zeros(0, np.int64), np.zeros((0, 7), np.float64)
    if len(batches) == 1:
        k, a = batches[0]
        return k, np.asarray(a, np.float64)
    keys = np.concatenate([k for k, _ in batches])
    n = len(keys)
    # sort (key relative to the batches' minimum voxel << pb | position), like reduce_columns
    ijk = [keys >> (2 * _BITS), (keys >> _BITS) & _MASK, keys & _MASK]
    lo = [int(c.min()) for c in ijk]
    nb = max(max(int(c.max()) - lo_ for c, lo_ in zip(ijk, lo, strict=True)).bit_length(), 1)
    pb = max((n - 1).bit_length(), 1)
    if 3 * nb + pb <= 63:
        order, skey = _packed_sort(ijk, lo, nb, pb)
        del ijk
        starts = _run_starts(skey)
        ukey = _global_keys(skey[starts[:-1]], lo, nb)
    else:
        del ijk
        order = np.argsort(keys, kind="stable")  # stable: batch order inside each voxel
        skey = keys[order]
        starts = _run_starts(skey)
        ukey = skey[starts[:-1]]
    rows = np.concatenate([a for _, a in batches], axis=0)  # [n, 7]
    return ukey, _group_rows(order, starts, rows)


def _update_existing(keys, acc, bk, ba):
    """Add the entries of batch ``(bk [U], ba [U,7])`` whose key is in ``keys`` to ``acc
    [M,7]`` in place; return the other entries (still sorted)."""
    if len(keys) == 0 or len(bk) == 0:
        return bk, ba
    pos = np.searchsorted(keys, bk)
    np.minimum(pos, len(keys) - 1, out=pos)
    found = keys[pos] == bk
    fi = np.flatnonzero(found)
    if len(fi):
        fp = pos[fi]  # unique and increasing (bk is sorted and unique)
        cur = np.take(acc, fp, axis=0)  # np.take: faster than acc[fp] for row gathers
        cur += np.take(ba, fi, axis=0)
        acc[fp] = cur
    if len(fi) == len(bk):
        return bk[:0], ba[:0]
    ni = np.flatnonzero(~found)
    return bk[ni], np.take(ba, ni, axis=0)


def _splice(keys, acc, nk, na):
    """Merge two sorted key sets with no key in common (rows of ``acc [M,7]`` follow their
    keys) in one pass."""
    if len(nk) == 0:
        return keys, acc
    M, n_new = len(keys), len(nk)
    pos = np.searchsorted(keys, nk)
    # old entry k moves right by the number of new keys inserted before it
    shift = np.cumsum(np.bincount(pos, minlength=M + 1)[:M])
    dst_old = np.arange(M) + shift
    dst_new = pos + np.arange(n_new)
    out_k = np.empty(M + n_new, np.int64)
    out_k[dst_old] = keys
    out_k[dst_new] = nk
    out_a = np.empty((M + n_new, 7), np.float64)
    out_a[dst_old] = acc
    out_a[dst_new] = na
    return out_k, out_a


class VoxelGrid:
    """Accumulates points into voxels of ``voxel_size`` metres.

    Each voxel stores the sums of the positions and colours of the points that fell into it
    (float64) and their count; :meth:`points` returns the means. Coordinates must lie within
    ``+- voxel_size * 2**20`` of the origin (about +-10 km at 1 cm). Voxel coordinates are
    computed in float32 (``floor(p / voxel_size)``), so a point closer to a voxel face than
    float32 resolution may be binned either side.

    Storage is two sorted levels (keys ``[M] int64``, sums ``[M, 7] float64``): a large main
    level and a small level of recently created voxels. A batch first updates the voxels it
    finds in either level in place (binary search; consecutive frames mostly revisit voxels),
    and only its new voxels are spliced into the small level, which is merged into the main
    level when it outgrows ``max(merge_every, M / 16)``.

    Args:
        voxel_size: voxel edge length, metres (> 0).
        merge_every: size of the small level that triggers a merge into the main level.
    """

    def __init__(self, voxel_size: float, merge_every: int = 1 << 17):
        if not voxel_size > 0:
            raise ValueError(f"voxel size must be > 0, got {voxel_size}")
        self.voxel_size = float(voxel_size)
        self.merge_every = int(merge_every)
        self._keys = np.zeros(0, np.int64)  # main level: sorted, unique
        self._acc = np.zeros((0, 7), np.float64)  # sums of x, y, z, r, g, b; count
        self._skeys = np.zeros(0, np.int64)  # small level of recent voxels
        self._sacc = np.zeros((0, 7), np.float64)

    def keys(self, points: np.ndarray) -> np.ndarray:
        """``[N] int64`` voxel keys of ``[N,3]`` points (see the module's key layout)."""
        return voxel_keys(points, self.voxel_size)

    def add(self, points: np.ndarray, rgb: np.ndarray | None = None) -> None:
        """Add ``[N,3]`` float points (metres) with optional ``[N,3] uint8`` colours."""
        if len(points) == 0:
            return
        self.add_reduced(*reduce_points(points, rgb, self.voxel_size))

    def add_reduced(self, keys: np.ndarray, acc: np.ndarray) -> None:
        """Add a batch already reduced by :func:`reduce_points` / :func:`reduce_columns` with
        this grid's voxel size (``keys [U]`` sorted unique, ``acc [7,U]``)."""
        self.add_rows(keys, np.asarray(acc).T)

    def add_rows(self, keys: np.ndarray, rows: np.ndarray) -> None:
        """:meth:`add_reduced` with the sums as rows (``rows [U,7]``, e.g. from
        :func:`reduce_rows` or :func:`combine_rows`)."""
        if len(keys) == 0:
            return
        acc = np.ascontiguousarray(rows)  # [U, 7]: one row per voxel
        rk, ra = _update_existing(self._keys, self._acc, keys, acc)
        rk, ra = _update_existing(self._skeys, self._sacc, rk, ra)
        if len(rk):
            self._skeys, self._sacc = _splice(self._skeys, self._sacc, rk, ra)
            if len(self._skeys) > max(self.merge_every, len(self._keys) // 16):
                self._merge()

    def _merge(self) -> None:
        if len(self._skeys):
            self._keys, self._acc = _splice(self._keys, self._acc, self._skeys, self._sacc)
            self._skeys = np.zeros(0, np.int64)
            self._sacc = np.zeros((0, 7), np.float64)

    def __len__(self) -> int:
        self._merge()
        return len(self._keys)

    def points(self) -> tuple[np.ndarray, np.ndarray]:
        """``(xyz [M,3] float32, rgb [M,3] uint8)``: one mean point per occupied voxel, in
        voxel-key order (sorted by voxel ``(i, j, k)``)."""
        self._merge()
        inv = 1.0 / np.maximum(self._acc[:, 6:7], 1.0)
        xyz = (self._acc[:, :3] * inv).astype(np.float32)
        rgb = np.clip(np.rint(self._acc[:, 3:6] * inv), 0, 255).astype(np.uint8)
        return xyz, rgb

    def sums(self) -> tuple[np.ndarray, np.ndarray]:
        """``(keys [M] int64, acc [7,M] float64)``: the grid's sorted voxel keys and running
        sums (x, y, z, r, g, b, count), in the layout :meth:`add_reduced` takes, so a grid saved
        in parts (a resumable build) merges into exactly the grid one pass would give."""
        self._merge()
        return self._keys.copy(), np.ascontiguousarray(self._acc.T)

    def counts(self) -> np.ndarray:
        """``[M] int64`` number of points that fell into each voxel (order of :meth:`points`)."""
        self._merge()
        return np.rint(self._acc[:, 6]).astype(np.int64)


def ply_bytes(
    xyz: np.ndarray, rgb: np.ndarray | None = None, extra: dict[str, np.ndarray] | None = None
) -> bytes:
    """Binary little-endian PLY of ``[N,3]`` float32 points with optional uint8 colours and
    extra per-vertex float32 scalar properties (e.g. ``{"score": s}``)."""
    n = len(xyz)
    fields = [("x", "<f4"), ("y", "<f4"), ("z", "<f4")]
    if rgb is not None:
        fields += [("red", "u1"), ("green", "u1"), ("blue", "u1")]
    extra = extra or {}
    fields += [(name, "<f4") for name in extra]
    arr = np.empty(n, dtype=fields)
    arr["x"], arr["y"], arr["z"] = (xyz[:, i].astype(np.float32) for i in range(3))
    if rgb is not None:
        arr["red"], arr["green"], arr["blue"] = (rgb[:, i] for i in range(3))
    for name, v in extra.items():
        arr[name] = v.astype(np.float32)
    ply_types = {"<f4": "float", "u1": "uchar"}
    header = ["ply", "format binary_little_endian 1.0", f"element vertex {n}"]
    header += [f"property {ply_types[t]} {name}" for name, t in fields]
    header.append("end_header")
    return ("\n".join(header) + "\n").encode() + arr.tobytes()


def write_ply(path: str | Path, xyz, rgb=None, extra=None) -> None:
    """Write a binary PLY atomically (see :func:`ply_bytes`)."""
    atomic_write_bytes(Path(path), ply_bytes(xyz, rgb, extra))


def read_ply(path: str | Path) -> dict[str, np.ndarray]:
    """Read a binary little-endian PLY written by :func:`write_ply` (vertex properties only)."""
    data = Path(path).read_bytes()
    end = data.index(b"end_header\n") + len(b"end_header\n")
    header = data[:end].decode().splitlines()
    if "format binary_little_endian 1.0" not in header:
        raise ValueError(f"{path}: only binary little-endian PLY is supported")
    n = 0
    fields = []
    types = {"float": "<f4", "uchar": "u1", "double": "<f8", "int": "<i4"}
    for line in header:
        parts = line.split()
        if parts[:2] == ["element", "vertex"]:
            n = int(parts[2])
        elif parts[:1] == ["property"]:
            fields.append((parts[2], types[parts[1]]))
    arr = np.frombuffer(data, dtype=fields, count=n, offset=end)
    return {name: arr[name].copy() for name, _ in fields}
