"""The reader interface every capture format implements, and the checks they share."""

from __future__ import annotations

import abc
import math
import struct
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from clipfields.errors import CaptureError
from clipfields.frame import Frame
from clipfields.geometry import intrinsics_problem, pose_from_quaternion, rigid_problem


@dataclass
class CaptureOptions:
    """How to read a capture.

    Attributes:
        stride: keep every ``stride``-th frame.
        start: the first frame read (the range ``[start, stop)`` is taken before the stride).
        stop: stop before this frame (None: read to the end).
        depth_min: depth below this, metres, is set to 0.
        depth_max: depth above this, metres, is set to 0.
        confidence_min: where the format has depth confidence (Record3D: 0 low, 1 medium, 2
            high), pixels below it are set to 0.
        skip_bad_frames: skip frames that fail validation (recorded in ``Capture.skipped``)
            instead of raising.
        load_labels: also load per-pixel label maps (``Frame.labels``) where the format has them.
        format_options: options only one format understands, e.g. ``{"resolution": "depth"}``
            for ScanNet (see docs/formats.md); a reader rejects keys it does not know.
    """

    stride: int = 1
    start: int = 0
    stop: int | None = None
    depth_min: float = 0.0
    depth_max: float = math.inf
    confidence_min: int | None = None
    skip_bad_frames: bool = False
    load_labels: bool = False
    format_options: dict = field(default_factory=dict)

    def __post_init__(self):
        if self.stride < 1:
            raise CaptureError(f"CaptureOptions.stride must be >= 1, got {self.stride}")
        if self.start < 0 or (self.stop is not None and self.stop < self.start):
            raise CaptureError(f"bad frame range start={self.start} stop={self.stop}")
        if not (self.depth_min >= 0 and self.depth_max > self.depth_min):
            raise CaptureError(
                f"bad depth range [{self.depth_min}, {self.depth_max}]: need 0 <= min < max"
            )


@dataclass
class SkippedFrame:
    index: int
    reason: str


class Capture(abc.ABC):
    """A posed RGB-D capture on disk, read one frame at a time.

    Subclasses implement :meth:`_num_frames` and :meth:`_read` (which decodes frame ``i`` with
    no filtering); this class applies the frame range, validation, depth range and confidence
    filtering, so every format behaves the same. Frames are never all held in memory.

    Attributes:
        format: registry name of the format.
        path: the capture's root path.
        label_names: names for the ids of ``Frame.labels["semantic"]`` (id 0 = background), or
            empty when the capture has no semantic labels.
        score_names: class names of ``Frame.labels["scores"]`` channels, or empty.
        score_thresholds: per-class thresholds that turn scores into masks, if known.
        skipped: frames skipped by ``skip_bad_frames`` during iteration.
    """

    format: str = ""

    def __init__(self, path: str | Path, options: CaptureOptions | None = None):
        self.path = Path(path)
        self.options = options or CaptureOptions()
        self.label_names: list[str] = []
        self.score_names: list[str] = []
        self.score_thresholds: dict[str, float] = {}
        self.skipped: list[SkippedFrame] = []

    # --- to implement -------------------------------------------------------------------
    @abc.abstractmethod
    def _num_frames(self) -> int:
        """Number of frames in the capture, before range and stride."""

    @abc.abstractmethod
    def _read(self, i: int) -> Frame:
        """Decode frame ``i`` (0-based position in the capture), unfiltered."""

    # --- shared -------------------------------------------------------------------------
    @property
    def frame_ids(self) -> list[int]:
        """Frame positions this capture yields, after range and stride."""
        n = self._num_frames()
        stop = n if self.options.stop is None else min(self.options.stop, n)
        return list(range(self.options.start, stop, self.options.stride))

    def __len__(self) -> int:
        return len(self.frame_ids)

    def read(self, i: int) -> Frame:
        """Read, validate and filter frame ``i``. Raises :class:`CaptureError` on bad data."""
        n = self._num_frames()
        if not 0 <= i < n:
            raise CaptureError(f"frame {i} out of range (capture has {n} frames)", self.path)
        frame = self._read(i)
        validate_frame(frame)
        return self._filter(frame)

    def __iter__(self) -> Iterator[Frame]:
        self.skipped = []
        for i in self.frame_ids:
            try:
                yield self.read(i)
            except CaptureError as e:
                if not self.options.skip_bad_frames:
                    raise
                self.skipped.append(SkippedFrame(i, str(e)))

    def _filter(self, frame: Frame) -> Frame:
        o = self.options
        d = frame.depth
        bad = (d < o.depth_min) | (d > o.depth_max)
        if o.confidence_min is not None and frame.confidence is not None:
            bad |= frame.confidence < o.confidence_min
        if bad.any():
            d = d.copy()
            d[bad] = 0.0
            frame.depth = d
        return frame

    def describe(self) -> str:
        return f"{self.format} capture {self.path} ({len(self)} of {self._num_frames()} frames)"


def validate_frame(frame: Frame) -> None:
    """Raise :class:`CaptureError` naming the file and frame if ``frame`` is malformed."""

    def fail(msg):
        raise CaptureError(msg, frame.source or None, frame.index)

    rgb, depth = frame.rgb, frame.depth
    if rgb.ndim != 3 or rgb.shape[2] != 3 or rgb.dtype != np.uint8:
        fail(f"colour image must be uint8 [H,W,3], got {rgb.dtype} {list(rgb.shape)}")
    if depth.ndim != 2 or depth.dtype != np.float32:
        fail(f"depth must be float32 [H,W], got {depth.dtype} {list(depth.shape)}")
    if depth.shape != rgb.shape[:2]:
        fail(f"depth size {depth.shape[::-1]} differs from colour size {rgb.shape[1::-1]}")
    if not np.all(np.isfinite(depth)):
        fail(f"depth has {int((~np.isfinite(depth)).sum())} NaN or infinite pixels")
    if (depth < 0).any():
        fail("depth has negative values")
    p = intrinsics_problem(frame.K, frame.width, frame.height)
    if p:
        fail(p)
    p = rigid_problem(frame.pose)
    if p:
        fail(p)
    for name, m in frame.labels.items():
        if m.shape[-2:] != depth.shape:
            fail(f"label map {name!r} has size {m.shape[-2:][::-1]}, frame is {depth.shape[::-1]}")


# --- decoding helpers shared by readers --------------------------------------------------


#: The most pixels an image of a capture may have (8192 x 8192, 67 MP: beyond any RGB-D
#: camera's frames); a header claiming more is refused before any pixel is decoded (a 1 MB
#: PNG can claim 20000 x 20000 pixels, 1.2 GB decoded).
MAX_IMAGE_PIXELS = 1 << 26


def check_image_header(data, path, frame: int | None = None, what: str = "colour image",
                       size: tuple[int, int] | None = None) -> tuple[int, int] | None:  # fmt: skip
    """The ``(width, height)`` a PNG's or JPEG's header claims (Pillow's readers of the two
    formats parse the header alone, as the server's upload check does), refused with a :class:`CaptureError` naming the file and frame when it
    is over :data:`MAX_IMAGE_PIXELS` or is not ``size`` ``(width, height)``, where the caller
    knows the size its frames have. None for other formats (their decoder decides).

    Args:
        data: the encoded bytes (``bytes`` or a ``[N] uint8`` array).
    """
    import io

    from PIL import JpegImagePlugin, PngImagePlugin

    w = h = None
    # the formats' own classes: Image.open would add Pillow's bomb check (a warning over 89
    # MP, an error without the size over 179 MP) to ours
    for cls in (PngImagePlugin.PngImageFile, JpegImagePlugin.JpegImageFile):
        try:
            with cls(io.BytesIO(data)) as img:
                w, h = img.size
            break
        except (OSError, ValueError, SyntaxError, EOFError, struct.error):
            continue  # not this format, or a broken header: the decoder reports it
    if w is None:
        return None
    if w * h > MAX_IMAGE_PIXELS:
        raise CaptureError(
            f"{what} is {w}x{h}: more than {MAX_IMAGE_PIXELS} pixels (the most a capture's "
            "image may have)", path, frame,
        )  # fmt: skip
    if size is not None and (w, h) != tuple(size):
        raise CaptureError(f"{what} is {w}x{h}, the capture's are {size[0]}x{size[1]}", path, frame)
    return w, h


def read_image(path: Path, frame: int | None = None,
               size: tuple[int, int] | None = None) -> np.ndarray:  # fmt: skip
    """Decode a colour image to ``[H,W,3] uint8`` RGB, or raise a CaptureError naming it
    (its header checked first: :func:`check_image_header`)."""
    if not path.is_file():
        raise CaptureError("colour image is missing", path, frame)
    return decode_image(np.fromfile(path, dtype=np.uint8), path, frame, size)


def decode_image(data: np.ndarray, path, frame: int | None = None,
                 size: tuple[int, int] | None = None) -> np.ndarray:  # fmt: skip
    """Decode encoded image bytes (``[N] uint8``) to ``[H,W,3] uint8`` RGB, after checking the
    size its header claims (:func:`check_image_header`; ``size``: the ``(width, height)`` the
    capture's colour images have, where the caller knows it).

    A JPEG without its end-of-image marker is reported as truncated (libjpeg would otherwise
    return the missing part as grey with only a warning).
    """
    if len(data) >= 2 and data[0] == 0xFF and data[1] == 0xD8:  # JPEG
        tail = data[-32:].tobytes()
        if b"\xff\xd9" not in tail:
            raise CaptureError("colour image is a truncated JPEG (no end marker)", path, frame)
    check_image_header(data, path, frame, "colour image", size)
    img = _imdecode(data, cv2.IMREAD_COLOR)
    if img is None:
        raise CaptureError("colour image cannot be decoded (truncated or corrupt?)", path, frame)
    return cv2.cvtColor(img, cv2.COLOR_BGR2RGB)


def _imdecode(data: np.ndarray, flags: int):
    """``cv2.imdecode``, None where it cannot decode (OpenCV raises for some such files)."""
    if not len(data):
        return None
    try:
        return cv2.imdecode(data, flags)
    except cv2.error:
        return None


def read_png16(path: Path, frame: int | None = None, what: str = "depth image",
               size: tuple[int, int] | None = None) -> np.ndarray:  # fmt: skip
    """Decode a single-channel 16-bit (or 8-bit) PNG unchanged, or raise naming the file (its
    header checked first: :func:`check_image_header`)."""
    if not path.is_file():
        raise CaptureError(f"{what} is missing", path, frame)
    data = np.fromfile(path, dtype=np.uint8)
    check_image_header(data, path, frame, what, size)
    img = _imdecode(data, cv2.IMREAD_UNCHANGED)
    if img is None:
        raise CaptureError(f"{what} cannot be decoded (truncated or corrupt?)", path, frame)
    if img.ndim != 2:
        raise CaptureError(
            f"{what} must have one channel, got shape {list(img.shape)}", path, frame
        )
    return img


def read_matrix(path: Path, shape: tuple[int, int], frame: int | None = None) -> np.ndarray:
    """Read a whitespace-separated matrix text file of the given shape, as float64."""
    if not path.is_file():
        raise CaptureError("file is missing", path, frame)
    try:
        m = np.loadtxt(path, dtype=np.float64, ndmin=2)
    except ValueError as e:
        raise CaptureError(f"not a numeric matrix ({e})", path, frame) from None
    if m.shape != shape:
        raise CaptureError(f"expected a {shape[0]}x{shape[1]} matrix, got {m.shape}", path, frame)
    return m


def data_lines(path: Path, what: str = "file") -> list[tuple[int, list[str]]]:
    """``[(line number, fields)]`` of a text file of whitespace- or comma-separated fields
    (TUM lists, trajectories): 1-based line numbers, blank lines and ``#`` comments skipped.
    A missing file is a :class:`CaptureError` "``what`` is missing"."""
    if not path.is_file():
        raise CaptureError(f"{what} is missing", path)
    out = []
    for lineno, line in enumerate(path.read_text().splitlines(), 1):
        s = line.strip()
        if s and not s.startswith("#"):
            out.append((lineno, s.replace(",", " ").split()))
    return out


def index_frame_files(folder: Path, frame_id) -> dict[int, Path]:
    """``{frame id: file}`` for the files of ``folder`` that ``frame_id(path)`` maps to an
    int (None: not a frame file); two files with one id are a :class:`CaptureError` naming
    both."""
    out: dict[int, Path] = {}
    for p in folder.iterdir():
        i = frame_id(p)
        if i is None:
            continue
        if i in out:
            raise CaptureError(f"duplicate frame id {i}: {out[i].name} and {p.name}", folder)
        out[i] = p
    return out


def resample_nearest(img: np.ndarray, width: int, height: int) -> np.ndarray:
    """Resample ``[h,w,...]`` to ``[height,width,...]`` by nearest neighbour, pixel centres
    aligned (output pixel ``u`` takes source column ``floor((u + 0.5) * w / width)``), the
    same convention as :func:`clipfields.geometry.scale_intrinsics`. Never blends values."""
    h, w = img.shape[:2]
    if (h, w) == (height, width):
        return img
    rows = np.minimum(((np.arange(height) + 0.5) * (h / height)).astype(np.intp), h - 1)
    cols = np.minimum(((np.arange(width) + 0.5) * (w / width)).astype(np.intp), w - 1)
    return img[rows[:, None], cols[None, :]]


def take_format_options(options: CaptureOptions, fmt: str, allowed: dict) -> dict:
    """Validate ``options.format_options`` for format ``fmt``.

    Args:
        allowed: ``{name: (type, default)}``; values are converted with ``type``.

    Returns:
        ``{name: value}`` for every allowed name (defaults filled in).

    Raises:
        CaptureError: on an unknown name or a value that does not convert.
    """
    given = dict(options.format_options or {})
    unknown = sorted(set(given) - set(allowed))
    if unknown:
        known = ", ".join(sorted(allowed)) or "none"
        raise CaptureError(f"unknown {fmt} format option(s) {unknown}; known: {known}")
    out = {}
    for name, (typ, default) in allowed.items():
        if name in given and given[name] is not None:
            try:
                out[name] = typ(given[name])
            except (TypeError, ValueError):
                raise CaptureError(
                    f"{fmt} format option {name}={given[name]!r} is not a valid {typ.__name__}"
                ) from None
        else:
            out[name] = default
    return out


@dataclass
class FormatSpec:
    """A registered capture format: its name, reader class and how to recognise it."""

    name: str
    reader: type[Capture]
    detect: object  # Callable[[Path], bool]
    description: str = ""
    extensions: tuple[str, ...] = field(default_factory=tuple)


def quaternion_pose(q_xyzw, t, where, frame) -> np.ndarray:
    """``[4,4]`` pose from a quaternion and translation, or a CaptureError naming ``where``."""
    q = np.asarray(q_xyzw, dtype=np.float64)
    t = np.asarray(t, dtype=np.float64)
    if not (np.all(np.isfinite(q)) and np.all(np.isfinite(t))):
        raise CaptureError("pose has NaN or infinite entries", where, frame)
    norm = float(np.linalg.norm(q))
    if abs(norm - 1.0) > 1e-2:
        raise CaptureError(
            f"pose quaternion {q.tolist()} is not a unit quaternion (norm {norm:.4g})",
            where,
            frame,
        )
    return pose_from_quaternion(q / norm, t)
