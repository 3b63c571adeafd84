"""Decoding and checking request bodies: uploaded images and 16-bit depth PNGs (pixel limits
read from the header, before any pixel is decoded), depth maps posted as JSON (checked with
numpy), multipart form fields holding JSON, and pydantic errors turned into one
``invalid request: ...`` message. Every problem is an :class:`HTTPException` with a 4xx."""

from __future__ import annotations

import io
import json
from itertools import islice

import numpy as np
from fastapi import HTTPException

from clipfields.server._limits import (
    MAX_DEPTH_M,
    MAX_ERROR_CHARS,
    MAX_ERRORS_REPORTED,
    MAX_JSON_SIDE,
    MAX_OBSERVE_LABELS,
    MAX_TEXT_CHARS,
)
from clipfields.server._schemas import _clean_text, _SegmentView


def _decode_image(data: bytes, what: str, max_pixels: int, formats=("PNG", "JPEG")):
    """Open an uploaded image with Pillow, refusing non-images and oversized ones (4xx).

    The size is read from the header (``Image.open`` decodes nothing) and checked against
    ``max_pixels`` before any pixel is decoded; a header claiming more pixels than Pillow's
    own decompression-bomb limit is a 413 too.
    """
    from PIL import Image, UnidentifiedImageError

    if not data:
        raise HTTPException(422, f"{what} is empty")
    try:
        img = Image.open(io.BytesIO(data), formats=list(formats))
    except Image.DecompressionBombError as e:
        raise HTTPException(
            413, f"{what} claims more pixels than the limit of {max_pixels} ({e})"
        ) from e
    except (UnidentifiedImageError, OSError, ValueError, SyntaxError) as e:
        raise HTTPException(422, f"{what} is not a PNG/JPEG image Pillow can read ({e})") from e
    w, h = img.size
    if w < 1 or h < 1:
        raise HTTPException(422, f"{what} has size {w}x{h}")
    if w * h > max_pixels:
        raise HTTPException(
            413,
            f"{what} is {w}x{h}: more than the limit of {max_pixels} pixels (the server's "
            "max_pixels)",
        )
    try:
        img.load()
    except Exception as e:  # a truncated or corrupt file fails here, with many exception types
        raise HTTPException(422, f"{what} is truncated or corrupt ({type(e).__name__}: {e})") from e
    return img


def _depth_from_png(data: bytes, max_pixels: int) -> np.ndarray:
    img = _decode_image(data, "depth PNG", max_pixels, formats=("PNG", "JPEG"))
    if img.format != "PNG":
        raise HTTPException(422, f"depth must be a 16-bit PNG in millimetres, got {img.format}")
    if img.mode not in ("I;16", "I;16B", "I;16L", "I"):
        raise HTTPException(
            422, f"depth PNG must be 16-bit single-channel (millimetres), got mode {img.mode}"
        )
    arr = np.asarray(img)
    if arr.ndim != 2:
        raise HTTPException(422, f"depth PNG has shape {arr.shape}, expected [H, W]")
    if arr.dtype != np.uint16 and (arr.min() < 0 or arr.max() > 65535):
        raise HTTPException(422, "depth PNG values are outside the 16-bit range")
    return arr.astype(np.float32) / 1000.0


def _depth_from_json(value, max_pixels: int) -> np.ndarray:
    """``[H,W] float32`` metres from a request's parsed ``depth`` (nested lists), checked with
    numpy rather than value by value (a 4 MB body holds up to a million numbers)."""
    if not isinstance(value, list) or not value or not isinstance(value[0], list) or not value[0]:
        raise HTTPException(
            422, "invalid request: depth: must be a non-empty [H][W] list of numbers (metres)"
        )
    h, w = len(value), len(value[0])
    if h > MAX_JSON_SIDE or w > MAX_JSON_SIDE:
        raise HTTPException(
            422, f"invalid request: depth: {w}x{h} has a side over {MAX_JSON_SIDE} values"
        )
    if h * w > max_pixels:
        raise HTTPException(
            413,
            f"depth is {w}x{h}: more than the limit of {max_pixels} pixels (the server's "
            "max_pixels)",
        )
    for i, row in enumerate(value):
        if not isinstance(row, list) or len(row) != w:
            n = len(row) if isinstance(row, list) else "no list of"
            raise HTTPException(
                422,
                f"invalid request: depth: depth is not rectangular: row 0 has {w} values, "
                f"row {i} {n}",
            )
    try:
        with np.errstate(over="ignore", invalid="ignore"):
            arr = np.array(value, dtype=np.float32)
    except (ValueError, TypeError) as e:
        raise HTTPException(
            422, f"invalid request: depth: must hold only numbers (metres) ({e})"
        ) from e
    if arr.shape != (h, w):
        raise HTTPException(422, "invalid request: depth: must be [H][W] numbers, not deeper")
    if not np.isfinite(arr).all():
        raise HTTPException(422, "invalid request: depth: has NaN or infinite values")
    if arr.min() < 0 or arr.max() > MAX_DEPTH_M:
        raise HTTPException(
            422, f"invalid request: depth: values must be in [0, {MAX_DEPTH_M:g}] metres"
        )
    return arr


def _cut(text: str, limit: int = MAX_ERROR_CHARS) -> str:
    return text if len(text) <= limit else text[: limit - 3] + "..."


def _validation_detail(errors, what: str | None = None) -> tuple[str, list[dict]]:
    """pydantic errors -> (``"invalid request: loc: msg; ..."``, ``[{loc, msg}]``), bounded:
    at most :data:`MAX_ERRORS_REPORTED` errors (then ``"... and K more errors"``), each
    location and message cut to :data:`MAX_ERROR_CHARS` characters, so the answer stays a few
    kB and costs O(1) to build whatever the body held. ``what``: the name of a location-less
    error (default none)."""
    out = []
    for er in islice(errors, MAX_ERRORS_REPORTED):
        loc = ".".join(str(p) for p in er.get("loc", ()) if p != "body") or (what or "")
        out.append({"loc": _cut(loc, 100), "msg": _cut(str(er.get("msg", "")))})
    summary = "; ".join(f"{e['loc']}: {e['msg']}" if e["loc"] else e["msg"] for e in out)
    more = len(errors) - len(out)
    if more > 0:
        summary += f"; and {more} more errors"
    return f"invalid request: {summary}", out


def _parse_segment_body(body: bytes, max_pixels: int):
    """``(depth [H,W] f32, pose, K, labels)`` from a ``/segment`` JSON body (4xx if invalid)."""
    from pydantic import ValidationError

    try:
        value = json.loads(body)
    except (ValueError, RecursionError) as e:  # JSONDecodeError, UnicodeDecodeError
        raise HTTPException(422, f"invalid request: the body is not valid JSON ({e})") from e
    if not isinstance(value, dict):
        raise HTTPException(
            422, "invalid request: the body must be a JSON object {depth, pose, intrinsics}"
        )
    if "depth" not in value:
        raise HTTPException(422, "invalid request: depth: Field required")
    depth = value.pop("depth")
    try:
        view = _SegmentView.model_validate(value)
    except ValidationError as e:
        raise HTTPException(
            422, _validation_detail(e.errors(include_input=False, include_url=False))[0]
        ) from e
    return _depth_from_json(depth, max_pixels), view.pose, view.intrinsics, view.labels


def _parse_json_field(raw: str, what: str, model):
    """Parse a multipart form field holding JSON through a pydantic type adapter (4xx on error)."""
    import json

    from pydantic import TypeAdapter, ValidationError

    try:
        value = json.loads(raw)
    except (ValueError, RecursionError) as e:
        raise HTTPException(422, f"{what} is not valid JSON ({e})") from e
    try:
        return TypeAdapter(model).validate_python(value)
    except ValidationError as e:
        msgs = _validation_detail(e.errors(include_input=False, include_url=False), what)[0]
        raise HTTPException(422, f"{what}: {msgs.removeprefix('invalid request: ')}") from e


def _http_text(s: str, what: str) -> str:
    try:
        return _clean_text(s)
    except ValueError as e:
        raise HTTPException(422, f"{what}: {e}") from e


#: The arrays of a ``/observe`` upload (:func:`_parse_observe_npz`).
OBSERVE_ARRAYS = ("rgb", "depth", "K", "pose", "labels", "label_names")
#: What the messages of a ``/observe`` upload call it.
OBSERVE_NAME = "frames.npz"


def _observe_error(status: int, problem: str) -> HTTPException:
    return HTTPException(status, f"{OBSERVE_NAME}: {problem}")


def _npz_member(zf, info, what: str, check) -> np.ndarray:
    """One ``.npy`` member of an upload's zip: its header read first and handed to
    ``check(shape, dtype)`` (which raises to refuse it; objects are always refused), then
    exactly its data's bytes, however much the zip claims to hold (a zip bomb reads no more
    than the checked header promises)."""
    fmt = np.lib.format
    try:
        with zf.open(info) as fh:
            version = fmt.read_magic(fh)
            read = fmt.read_array_header_1_0 if version == (1, 0) else fmt.read_array_header_2_0
            shape, fortran, dtype = read(fh, max_header_size=10_000)
            if dtype.hasobject:
                raise _observe_error(422, f"{what} holds Python objects; only numeric and "
                                          "string arrays are read")  # fmt: skip
            check(tuple(shape), dtype)
            nbytes = int(np.prod(shape, dtype=np.int64)) * dtype.itemsize
            buf = fh.read(nbytes)
    except HTTPException:
        raise
    except Exception as e:  # noqa: BLE001 - not an .npy member, a bad header, a corrupt zip
        raise _observe_error(422, f"{what} is not a readable .npy array "
                                  f"({type(e).__name__}: {e})") from None  # fmt: skip
    if len(buf) != nbytes:
        raise _observe_error(422, f"{what} is truncated ({len(buf)} of {nbytes} bytes)")
    arr = np.frombuffer(buf, dtype=dtype)
    return arr.reshape(shape[::-1]).T if fortran else arr.reshape(shape)


def _parse_observe_npz(data: bytes, max_frames: int, max_pixels: int, max_total_pixels: int):
    """``(frames, label_names)`` from a ``/observe`` upload: an ``.npz`` archive
    (``numpy.savez`` / ``savez_compressed``; nothing is unpickled) of

    - ``rgb [N,H,W,3] uint8``; ``depth [N,H,W]`` float metres (0 invalid) or ``uint16``
      millimetres; ``K [3,3]`` pinhole intrinsics (pixels) of all frames; ``pose [N,4,4]``
      camera-to-world (metres, OpenCV camera axes);
    - ``labels [N,H,W]`` integer ids into ``label_names [L]`` (strings; id 0 is the
      everything-else class, whatever its name).

    Limits, checked on the arrays' headers before their data is read (413): at most
    ``max_frames`` frames, ``max_pixels`` pixels a frame, ``max_total_pixels`` pixels in all.
    Every frame is checked (:func:`clipfields.io.validate_frame`, label ids in range) with a
    422 naming it. Returns :class:`~clipfields.frame.Frame` objects (``source`` ``frames.npz``,
    ``index`` their position in the upload).
    """
    import zipfile

    from clipfields.errors import CaptureError
    from clipfields.frame import Frame
    from clipfields.io import validate_frame

    if not data:
        raise _observe_error(422, "the upload is empty")
    try:
        zf = zipfile.ZipFile(io.BytesIO(data))
        infos = {i.filename.removesuffix(".npy"): i for i in zf.infolist()}
    except (zipfile.BadZipFile, OSError, ValueError, EOFError) as e:
        raise _observe_error(422, f"not an .npz (zip) archive ({e})") from None
    missing = [k for k in OBSERVE_ARRAYS if k not in infos]
    unknown = sorted(set(infos) - set(OBSERVE_ARRAYS))
    if missing or unknown:
        raise _observe_error(422, "; ".join(
            ([f"missing arrays {missing}"] if missing else [])
            + ([f"unknown arrays {unknown}"] if unknown else [])
        ) + f" (an upload holds {list(OBSERVE_ARRAYS)})")  # fmt: skip
    size: dict = {}

    def want(shape, dtype, expect, kinds, what, text):
        if len(shape) != len(expect) or any(e is not None and s != e
                                            for s, e in zip(shape, expect, strict=True)) or (
            dtype.kind not in kinds
        ):  # fmt: skip
            raise _observe_error(422, f"{what} is {list(shape)} {dtype}, expected {text}")

    def pose_ok(shape, dtype):
        want(shape, dtype, (None, 4, 4), "fiu", "pose", "[N,4,4] camera-to-world (N frames)")
        if shape[0] < 1:
            raise _observe_error(422, "no frames (pose is [0,4,4])")
        if shape[0] > max_frames:
            raise _observe_error(413, f"{shape[0]} frames: more than the limit of {max_frames} "
                                      "an upload (the server's max_observe_frames)")  # fmt: skip
        size["n"] = shape[0]

    def rgb_ok(shape, dtype):
        n = size["n"]
        want(shape, dtype, (n, None, None, 3), "u", "rgb",
             f"[{n},H,W,3] uint8 (one image a pose)")  # fmt: skip
        if dtype != np.uint8:
            raise _observe_error(422, f"rgb is {dtype}, expected uint8")
        h, w = shape[1:3]
        if h < 1 or w < 1:
            raise _observe_error(422, f"frames of {w}x{h} pixels")
        if h * w > max_pixels:
            raise _observe_error(413, f"frames of {w}x{h}: more than the limit of {max_pixels} "
                                      "pixels a frame (the server's max_pixels)")  # fmt: skip
        if n * h * w > max_total_pixels:
            raise _observe_error(413, f"{n} frames of {w}x{h}: more than the limit of "
                                      f"{max_total_pixels} pixels an upload (the server's "
                                      "max_observe_pixels)")  # fmt: skip
        size["hw"] = (h, w)

    def image_ok(what, kinds, text):
        def check(shape, dtype):
            n, (h, w) = size["n"], size["hw"]
            want(shape, dtype, (n, h, w), kinds, what, f"[{n},{h},{w}] {text}")
            if what == "depth" and dtype.kind == "u" and dtype != np.uint16:
                raise _observe_error(422, f"depth is {dtype}: give float metres or uint16 "
                                          "millimetres")  # fmt: skip

        return check

    def names_ok(shape, dtype):
        want(shape, dtype, (None,), "U", "label_names", "[L] strings")
        if not 1 <= shape[0] <= MAX_OBSERVE_LABELS:
            raise _observe_error(422, f"label_names has {shape[0]} names; give 1 to "
                                      f"{MAX_OBSERVE_LABELS}")  # fmt: skip
        if dtype.itemsize > 4 * MAX_TEXT_CHARS:
            raise _observe_error(422, f"label_names holds names longer than {MAX_TEXT_CHARS} "
                                      "characters")  # fmt: skip

    checks = {
        "pose": pose_ok,
        "rgb": rgb_ok,
        "depth": image_ok("depth", "fu", "float metres or uint16 millimetres"),
        "labels": image_ok("labels", "iu", "integer ids into label_names"),
        "K": lambda s, d: want(s, d, (3, 3), "fiu", "K", "one [3,3] pinhole matrix (pixels)"),
        "label_names": names_ok,
    }
    with zf:
        arrays = {k: _npz_member(zf, infos[k], k, checks[k]) for k in checks}  # in this order
    clean = []
    for i, s in enumerate(arrays["label_names"].tolist()):
        try:
            clean.append(_clean_text(s))
        except ValueError as e:
            raise _observe_error(422, f"label_names[{i}]: {e}") from None
    K = arrays["K"].astype(np.float64)
    frames = []
    try:
        for i in range(size["n"]):
            d, lab = arrays["depth"][i], arrays["labels"][i]
            with np.errstate(invalid="ignore", over="ignore"):
                d = d.astype(np.float32) / 1000.0 if d.dtype == np.uint16 else d.astype(np.float32)
            if lab.size and (int(lab.min()) < 0 or int(lab.max()) >= len(clean)):
                raise CaptureError(f"labels hold ids {int(lab.min())}..{int(lab.max())}, but "
                                   f"label_names names {len(clean)}", OBSERVE_NAME, i)  # fmt: skip
            pose = arrays["pose"][i].astype(np.float64)
            if not (np.isfinite(pose).all() and np.isfinite(K).all()):
                raise CaptureError("its pose or K has NaN or infinite values", OBSERVE_NAME, i)
            f = Frame(index=i, rgb=np.ascontiguousarray(arrays["rgb"][i]), depth=d, K=K,
                      pose=pose, labels={"semantic": lab.astype(np.int32)},
                      source=OBSERVE_NAME)  # fmt: skip
            validate_frame(f)
            frames.append(f)
    except CaptureError as e:
        raise HTTPException(422, str(e)) from None
    return frames, clean
