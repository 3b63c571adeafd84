"""Capture -> fused, voxel-downsampled coloured point cloud (the ``clipfields ingest`` job).

Pipeline: a small thread pool takes the frames in chunks of consecutive frames
(:data:`CHUNK_FRAMES`); a worker decodes each frame of its chunk (``cv2`` and numpy release the
GIL), unprojects its valid depth pixels to world points, reduces them to per-voxel sums
(:func:`clipfields.fusion.reduce_rows`, exactly the per-frame sums the dataset builder adds) and
sums the chunk's frames into one batch (:func:`clipfields.fusion.combine_rows`: consecutive
frames mostly see the same voxels, so a chunk of 8 is ~4x smaller than its frames together).
The calling thread merges the chunks into one :class:`~clipfields.fusion.VoxelGrid`, in frame
order; merging is the only serial step, so it runs once per chunk, not once per frame. At most
``2 * workers`` chunks are in flight at any time, so memory does not grow with the capture's
length.
"""

from __future__ import annotations

import os
import threading
import time
from collections import deque
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field

import numpy as np

from clipfields.errors import CaptureError, ClipFieldsError
from clipfields.frame import Frame
from clipfields.fusion import VoxelGrid, combine_rows, reduce_rows
from clipfields.io.base import Capture, SkippedFrame

CHUNK_FRAMES = 8
"""Consecutive frames a worker sums into one batch before the grid merges it (8: the merge
work per frame falls ~4x on the kitchen, while the chunks in flight stay a few MB)."""


@dataclass
class IngestConfig:
    """How :func:`ingest` fuses a capture (which frames, and their depth filters, are the
    capture's :class:`~clipfields.io.CaptureOptions`).

    Attributes:
        voxel_size: the voxel edge the fused cloud is downsampled to, metres.
        workers: decoding threads (None: ``min(4, os.cpu_count())``).
        pixel_stride: use every n-th pixel in each image direction (1: all; see
            :func:`pixel_stride_for` for the stride that gives one sample per voxel).
    """

    voxel_size: float = 0.01
    workers: int | None = None
    pixel_stride: int = 1

    def check(self) -> None:
        """One :class:`~clipfields.errors.ClipFieldsError` naming the field of a value that
        cannot work."""
        v = self.voxel_size
        if isinstance(v, bool) or not isinstance(v, int | float) or not v > 0:  # NaN fails too
            raise ClipFieldsError(f"IngestConfig.voxel_size must be > 0 m, got {v}")
        w = self.workers
        if w is not None and (isinstance(w, bool) or not isinstance(w, int) or w < 1):
            raise ClipFieldsError(f"IngestConfig.workers must be >= 1, got {w}")
        s = self.pixel_stride
        if isinstance(s, bool) or not isinstance(s, int) or s < 1:
            raise ClipFieldsError(f"IngestConfig.pixel_stride must be >= 1, got {s}")


@dataclass
class IngestResult:
    """What :func:`ingest` produced.

    Attributes:
        xyz: ``[M,3] float32`` voxel-mean points, metres, world frame.
        rgb: ``[M,3] uint8`` voxel-mean colours.
        frames_read: frames fused.
        skipped: frames skipped as bad (``CaptureOptions.skip_bad_frames``), with reasons.
        points_in: valid depth points unprojected, before voxelisation.
        bounds: ``(min [3], max [3])`` of ``xyz`` in metres, or None when empty.
        seconds: wall-clock time of the whole run.
        voxel_size: metres.
        description: the capture's one-line description.
    """

    xyz: np.ndarray
    rgb: np.ndarray
    frames_read: int
    skipped: list[SkippedFrame] = field(default_factory=list)
    points_in: int = 0
    bounds: tuple[np.ndarray, np.ndarray] | None = None
    seconds: float = 0.0
    voxel_size: float = 0.01
    description: str = ""

    @property
    def points_out(self) -> int:
        return len(self.xyz)

    @property
    def frames_per_second(self) -> float:
        return self.frames_read / self.seconds if self.seconds > 0 else float("nan")

    def summary(self) -> str:
        """A multi-line human-readable summary."""
        lines = [
            self.description,
            f"frames read: {self.frames_read}, skipped: {len(self.skipped)}",
        ]
        for s in self.skipped[:20]:
            lines.append(f"  skipped frame {s.index}: {s.reason}")
        if len(self.skipped) > 20:
            lines.append(f"  ... and {len(self.skipped) - 20} more")
        lines.append(
            f"points: {self.points_in} unprojected -> {self.points_out} voxels of "
            f"{self.voxel_size:g} m"
        )
        if self.bounds is not None:
            lo, hi = self.bounds
            fmt = ", ".join
            lines.append(
                f"bounds (m): min [{fmt(f'{v:.3f}' for v in lo)}], "
                f"max [{fmt(f'{v:.3f}' for v in hi)}]"
            )
        lines.append(f"time: {self.seconds:.1f} s ({self.frames_per_second:.1f} frames/s)")
        return "\n".join(lines)


class RayCache:
    """Cache of per-pixel camera rays ``(u - cx)/fx - skew term, (v - cy)/fy`` for one K, image
    size and pixel stride, as two ``[n] float32`` arrays over the pixels ``[::stride,
    ::stride]`` in row-major order (the ray is ``[rx, ry, 1]``)."""

    def __init__(self):
        self._key = None
        self._rays = None

    def get(self, K: np.ndarray, h: int, w: int, stride: int = 1) -> tuple[np.ndarray, np.ndarray]:
        K = np.asarray(K, np.float64)
        key = (h, w, stride, K.tobytes())
        if key != self._key:
            fx, fy, cx, cy, s = K[0, 0], K[1, 1], K[0, 2], K[1, 2], K[0, 1]
            v, u = np.mgrid[0:h:stride, 0:w:stride].astype(np.float64)
            ry = (v - cy) / fy
            rx = ((u - cx) - s * ry) / fx
            self._rays = (rx.astype(np.float32).ravel(), ry.astype(np.float32).ravel())
            self._key = key
        return self._rays


def frame_columns(frame: Frame, rays: tuple[np.ndarray, np.ndarray] | None = None, stride: int = 1):
    """World coordinates and colours of a frame's valid depth pixels, as columns.

    Args:
        frame: a validated, filtered :class:`Frame`.
        rays: optional cached camera rays for ``frame.K``, its size and ``stride`` (``RayCache``).
        stride: use every ``stride``-th pixel in each image direction (1: every pixel).

    Returns:
        ``(x [N], y [N], z [N], rgb [N,3] uint8)``: float32 metres, world frame, for the pixels
        ``[::stride, ::stride]`` with depth > 0 in row-major order. Same points as
        :func:`clipfields.geometry.unproject` with the frame's pose.
    """
    h, w = frame.depth.shape
    if rays is None:
        rays = RayCache().get(frame.K, h, w, stride)
    depth = frame.depth if stride == 1 else frame.depth[::stride, ::stride]
    d = depth.reshape(-1)
    idx = np.flatnonzero(d > 0)
    zc = np.take(d, idx)
    xc = np.take(rays[0], idx)
    xc *= zc
    yc = np.take(rays[1], idx)
    yc *= zc
    T = np.asarray(frame.pose, np.float64)
    out = []
    tmp = np.empty_like(zc)
    for r in range(3):  # a = x T[r,0] + y T[r,1] + z T[r,2] + T[r,3], in float32, left to right
        a = np.multiply(xc, np.float32(T[r, 0]))
        a += np.multiply(yc, np.float32(T[r, 1]), out=tmp)
        a += np.multiply(zc, np.float32(T[r, 2]), out=tmp)
        a += np.float32(T[r, 3])
        out.append(a)
    rgb = frame.rgb if stride == 1 else frame.rgb[::stride, ::stride]
    return out[0], out[1], out[2], np.take(rgb.reshape(-1, 3), idx, axis=0)


def frame_points(frame: Frame, rays=None, stride: int = 1) -> tuple[np.ndarray, np.ndarray]:
    """``(points [N,3] float32 metres world frame, rgb [N,3] uint8)`` of a frame's valid depth
    pixels (see :func:`frame_columns`)."""
    x, y, z, rgb = frame_columns(frame, rays, stride)
    return np.stack([x, y, z], axis=1), rgb


def pixel_stride_for(frame: Frame, voxel_size: float) -> int:
    """The pixel stride that gives about one sample per voxel on a surface facing the camera:
    ``max(1, floor(voxel_size * fx / z))`` with ``z`` the frame's median valid depth (metres;
    1 m when it has none). Denser samples would only average into the same voxels."""
    z = frame.depth[frame.depth > 0]
    med = float(np.median(z)) if z.size else 1.0
    return max(1, int(voxel_size * float(frame.K[0, 0]) / med))


def reduce_frame(
    frame: Frame, voxel_size: float, stride: int = 1, rays: RayCache | None = None
) -> tuple[np.ndarray, np.ndarray, int]:
    """One frame's valid depth pixels (every ``stride``-th) reduced to per-voxel sums: what a
    :class:`~clipfields.fusion.VoxelGrid` of ``voxel_size`` metres adds with
    :meth:`~clipfields.fusion.VoxelGrid.add_reduced`.

    Returns:
        ``(keys [U] int64, acc [7,U] float32, points)`` (see
        :func:`clipfields.fusion.reduce_points`); ``points`` is how many pixels went in.

    Raises:
        CaptureError: naming the frame, when its points lie too far from the origin for the
            voxel size.
    """
    keys, rows, n = reduce_frame_rows(frame, voxel_size, stride, rays)
    return keys, rows.T, n


def reduce_frame_rows(
    frame: Frame, voxel_size: float, stride: int = 1, rays: RayCache | None = None
) -> tuple[np.ndarray, np.ndarray, int]:
    """:func:`reduce_frame` with the sums as rows: ``(keys [U] int64, rows [U,7] float32,
    points)`` (see :func:`clipfields.fusion.reduce_rows`)."""
    h, w = frame.depth.shape
    r = (rays or RayCache()).get(frame.K, h, w, stride)
    x, y, z, rgb = frame_columns(frame, r, stride)
    try:
        keys, rows = reduce_rows(x, y, z, rgb, voxel_size)
    except ValueError as e:
        raise CaptureError(str(e), frame.source or None, frame.index) from None
    return keys, rows, len(x)


def ingest(
    capture: Capture,
    voxel_size: float = IngestConfig.voxel_size,
    workers: int | None = IngestConfig.workers,
    progress: bool = False,
    pixel_stride: int = IngestConfig.pixel_stride,
) -> IngestResult:
    """Fuse every frame of ``capture`` into one voxel-downsampled coloured cloud.

    Args:
        capture: an opened capture (range, stride, depth filters and ``skip_bad_frames`` come
            from its options).
        voxel_size: voxel edge length, metres.
        workers: decoding threads; default ``min(4, os.cpu_count())``.
        progress: show a tqdm progress bar on stderr.
        pixel_stride: use every n-th pixel in each image direction (1: all; see
            :func:`pixel_stride_for` for the stride that gives one sample per voxel).

    Returns:
        An :class:`IngestResult`.

    Raises:
        CaptureError: on the first bad frame, unless the capture skips bad frames.
    """
    t0 = time.perf_counter()
    if not voxel_size > 0:
        raise CaptureError(f"voxel size must be > 0 m, got {voxel_size}")
    if int(pixel_stride) < 1:
        raise CaptureError(f"pixel stride must be >= 1, got {pixel_stride}")
    workers = workers or max(1, min(4, os.cpu_count() or 1))
    grid = VoxelGrid(voxel_size)
    ids = capture.frame_ids
    skip = capture.options.skip_bad_frames
    skipped: list[SkippedFrame] = []
    rays_cache: dict[int, RayCache] = {}

    def work(chunk: list[int]):
        """Read and reduce the frames of ``chunk``; ``(skipped, (keys, rows), frames, points)``."""
        rc = rays_cache.setdefault(threading.get_ident(), RayCache())
        bad: list[SkippedFrame] = []
        batches = []
        points = 0
        for i in chunk:
            try:
                frame = capture.read(i)
                keys, rows, n = reduce_frame_rows(frame, voxel_size, pixel_stride, rc)
            except CaptureError as e:
                if not skip:
                    raise
                bad.append(SkippedFrame(i, str(e)))
                continue
            batches.append((keys, rows))
            points += n
        return bad, combine_rows(batches), len(batches), points

    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=len(ids), unit="frame", desc="ingest", disable=None)
    frames_read = 0
    points_in = 0
    window: deque = deque()
    chunks = iter([ids[k : k + CHUNK_FRAMES] for k in range(0, len(ids), CHUNK_FRAMES)])
    with ThreadPoolExecutor(max_workers=workers, thread_name_prefix="ingest") as pool:
        try:
            for c in chunks:
                window.append((len(c), pool.submit(work, c)))
                if len(window) >= 2 * workers:
                    break
            while window:
                size, fut = window.popleft()
                bad, red, n_frames, n_points = fut.result()
                nxt = next(chunks, None)
                if nxt is not None:
                    window.append((len(nxt), pool.submit(work, nxt)))
                skipped += bad
                grid.add_rows(*red)
                frames_read += n_frames
                points_in += n_points
                if bar is not None:
                    bar.update(size)
        except BaseException:
            for _, f in window:
                f.cancel()
            raise
        finally:
            if bar is not None:
                bar.close()
    capture.skipped = skipped
    xyz, rgb = grid.points()
    bounds = None
    if len(xyz):
        bounds = (xyz.min(axis=0).astype(np.float64), xyz.max(axis=0).astype(np.float64))
    return IngestResult(
        xyz=xyz,
        rgb=rgb,
        frames_read=frames_read,
        skipped=skipped,
        points_in=points_in,
        bounds=bounds,
        seconds=time.perf_counter() - t0,
        voxel_size=voxel_size,
        description=capture.describe(),
    )
