"""The web viewer: a three.js page, served by :mod:`clipfields.server`, that shows a run's
coloured scene cloud and colours it by a query's scores.

The page (``static/index.html`` + ``static/viewer.js``) loads a vendored, tree-shaken three.js
bundle (``static/three.bundle.min.js``, MIT, rebuilt by ``viewer/js/build.sh``) and talks to the
server's endpoints:

- ``GET /viewer/points``: the cloud, downsampled to a cap, in the compact binary layout of
  :func:`encode_points` (float32 xyz + uint8 rgb);
- ``POST /viewer/scores`` ``{text, mode}``: one float32 score per served point
  (:func:`encode_scores`), in the same order;
- ``GET /viewer/objects``: the scene's objects and what the latest update changed
  (:func:`object_list`), listed beside the cloud; a click frames and outlines one;
- ``POST /query`` and ``POST /goto`` for the best point, the best object (its label and 3D
  box, outlined) and the look-at goal it marks; a query the memory says is not in the scene is
  shown as "not found" and gets no goal.

With a bearer token, the page reads it from the URL fragment (``#token=...``, never sent to the
server or written to its logs) and sends it as an ``Authorization`` header. The static files
hold no run data and are served without the token.

``clipfields view RUN_DIR`` (:mod:`clipfields.commands.view`) starts the server and prints the
page's URL.
"""

from __future__ import annotations

import struct
from pathlib import Path

import numpy as np

from clipfields.viewer._objects import NEW_FRACTION, object_list

__all__ = [
    "DEFAULT_MAX_POINTS",
    "NEW_FRACTION",
    "STATIC_DIR",
    "decode_points",
    "decode_scores",
    "encode_points",
    "encode_scores",
    "object_list",
    "subsample_indices",
]

#: Folder of the page's files (HTML, JS, the three.js bundle and its licence).
STATIC_DIR = Path(__file__).resolve().parent / "static"

#: Default cap on the number of points sent to the page.
DEFAULT_MAX_POINTS = 200_000

#: Magic bytes that open :func:`encode_points` / :func:`encode_scores` payloads.
POINTS_MAGIC = b"CFPC"
SCORES_MAGIC = b"CFSC"
FORMAT_VERSION = 1
_HEADER = struct.Struct("<4sIII")  # magic, version, count, reserved


def subsample_indices(n: int, max_points: int, seed: int = 0) -> np.ndarray:
    """Indices of at most ``max_points`` of ``n`` points: all of them, or a fixed random subset.

    The subset is sorted and depends only on ``(n, max_points, seed)``, so the scores of a query
    (:func:`encode_scores`) line up with the points the page already holds.
    """
    if max_points < 1:
        raise ValueError(f"max_points must be >= 1, got {max_points}")
    if n <= max_points:
        return np.arange(n, dtype=np.int64)
    rng = np.random.default_rng(seed)
    return np.sort(rng.choice(n, size=max_points, replace=False)).astype(np.int64)


def encode_points(xyz: np.ndarray, rgb: np.ndarray) -> bytes:
    """Pack a coloured cloud for the page.

    Layout (little-endian): a 16-byte header ``b"CFPC", u32 version=1, u32 N, u32 0``, then
    ``N*3`` float32 positions (metres, world frame), then ``N*3`` uint8 colours. The float block
    starts at byte 16, so ``new Float32Array(buf, 16, 3*N)`` reads it without copying.
    """
    xyz = np.ascontiguousarray(xyz, dtype="<f4").reshape(-1, 3)
    rgb = np.ascontiguousarray(rgb, dtype=np.uint8).reshape(-1, 3)
    if len(xyz) != len(rgb):
        raise ValueError(f"{len(xyz)} positions but {len(rgb)} colours")
    header = _HEADER.pack(POINTS_MAGIC, FORMAT_VERSION, len(xyz), 0)
    return header + xyz.tobytes() + rgb.tobytes()


def decode_points(buf: bytes) -> tuple[np.ndarray, np.ndarray]:
    """Inverse of :func:`encode_points` (for tests and Python clients)."""
    magic, version, n, _ = _HEADER.unpack_from(buf, 0)
    if magic != POINTS_MAGIC or version != FORMAT_VERSION:
        raise ValueError(f"not a clipfields points payload (magic {magic!r}, version {version})")
    off = _HEADER.size
    xyz = np.frombuffer(buf, dtype="<f4", count=3 * n, offset=off).reshape(n, 3)
    rgb = np.frombuffer(buf, dtype=np.uint8, count=3 * n, offset=off + 12 * n).reshape(n, 3)
    return xyz, rgb


def encode_scores(scores: np.ndarray) -> bytes:
    """Pack per-point scores: header ``b"CFSC", u32 1, u32 N, u32 0`` then ``N`` float32.

    Non-finite scores are sent as NaN (the page draws them grey).
    """
    s = np.ascontiguousarray(scores, dtype="<f4").reshape(-1)
    s = np.where(np.isfinite(s), s, np.float32(np.nan)).astype("<f4")
    return _HEADER.pack(SCORES_MAGIC, FORMAT_VERSION, len(s), 0) + s.tobytes()


def decode_scores(buf: bytes) -> np.ndarray:
    """Inverse of :func:`encode_scores`."""
    magic, version, n, _ = _HEADER.unpack_from(buf, 0)
    if magic != SCORES_MAGIC or version != FORMAT_VERSION:
        raise ValueError(f"not a clipfields scores payload (magic {magic!r}, version {version})")
    return np.frombuffer(buf, dtype="<f4", count=n, offset=_HEADER.size)
