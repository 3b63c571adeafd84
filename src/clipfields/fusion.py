"""Streaming voxel fusion of coloured points, and PLY export.

:class:`VoxelGrid` keeps one running mean (position and colour) per occupied voxel, so memory
grows with the scene's surface area, never with the number of frames.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from clipfields.dataset import atomic_write_bytes

# Voxel keys pack three signed 21-bit integer coordinates into one int64.
_BITS = 21
_OFF = 1 << (_BITS - 1)
_MASK = (1 << _BITS) - 1


class VoxelGrid:
    """Accumulates points into voxels of ``voxel_size`` metres.

    Each voxel stores the mean position (float64 sums) and mean colour of the points that fell
    into it. Coordinates must lie within ``+- voxel_size * 2**20`` of the origin.
    """

    def __init__(self, voxel_size: float):
        if not voxel_size > 0:
            raise ValueError(f"voxel size must be > 0, got {voxel_size}")
        self.voxel_size = float(voxel_size)
        self._keys = np.zeros(0, np.int64)
        self._sum = np.zeros((0, 6), np.float64)  # x, y, z, r, g, b
        self._count = np.zeros(0, np.int64)
        self._pending: list[tuple[np.ndarray, np.ndarray]] = []
        self._pending_n = 0

    def keys(self, points: np.ndarray) -> np.ndarray:
        """``[N] int64`` voxel keys of ``[N,3]`` points."""
        ijk = np.floor(points / self.voxel_size).astype(np.int64) + _OFF
        if ijk.size and (ijk.min() < 0 or ijk.max() > _MASK):
            raise ValueError("points lie too far from the origin for this voxel size")
        return (ijk[:, 0] << (2 * _BITS)) | (ijk[:, 1] << _BITS) | ijk[:, 2]

    def add(self, points: np.ndarray, rgb: np.ndarray | None = None) -> None:
        """Add ``[N,3]`` float points (metres) with optional ``[N,3] uint8`` colours."""
        if len(points) == 0:
            return
        if rgb is None:
            rgb = np.zeros((len(points), 3), np.uint8)
        # Reduce each batch to per-voxel sums first (cheap), merge into the grid in bulk.
        k = self.keys(points)
        uk, inv, cnt = np.unique(k, return_inverse=True, return_counts=True)
        s = np.zeros((len(uk), 6), np.float64)
        np.add.at(s, inv, np.concatenate([points, rgb], axis=1).astype(np.float64))
        self._pending.append((uk, s, cnt))
        self._pending_n += len(uk)
        if self._pending_n > max(1 << 20, len(self._keys)):
            self._merge()

    def _merge(self) -> None:
        if not self._pending:
            return
        keys = np.concatenate([self._keys] + [p[0] for p in self._pending])
        sums = np.concatenate([self._sum] + [p[1] for p in self._pending])
        cnts = np.concatenate([self._count] + [p[2] for p in self._pending])
        uk, inv = np.unique(keys, return_inverse=True)
        s = np.zeros((len(uk), 6), np.float64)
        c = np.zeros(len(uk), np.int64)
        for j in range(6):
            s[:, j] = np.bincount(inv, weights=sums[:, j], minlength=len(uk))
        c[:] = np.bincount(inv, weights=cnts, minlength=len(uk)).astype(np.int64)
        self._keys, self._sum, self._count = uk, s, c
        self._pending, self._pending_n = [], 0

    def __len__(self) -> int:
        self._merge()
        return len(self._keys)

    def points(self) -> tuple[np.ndarray, np.ndarray]:
        """``(xyz [M,3] float32, rgb [M,3] uint8)``: one mean point per occupied voxel."""
        self._merge()
        mean = self._sum / np.maximum(self._count, 1)[:, None]
        xyz = mean[:, :3].astype(np.float32)
        rgb = np.clip(np.rint(mean[:, 3:]), 0, 255).astype(np.uint8)
        return xyz, rgb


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
