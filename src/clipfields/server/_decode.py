"""Decoding and checking request bodies: uploaded images and 16-bit depth PNGs (pixel limits
read from the header, before any pixel is decoded), depth maps posted as JSON (checked with
numpy), multipart form fields holding JSON, and pydantic errors turned into one
``invalid request: ...`` message. Every problem is an :class:`HTTPException` with a 4xx."""

from __future__ import annotations

import io
import json

import numpy as np
from fastapi import HTTPException

from clipfields.server._limits import MAX_DEPTH_M, MAX_JSON_SIDE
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


def _validation_detail(errors) -> tuple[str, list[dict]]:
    """pydantic errors -> (``"invalid request: loc: msg; ..."``, ``[{loc, msg}]``)."""
    out = []
    for er in errors:
        loc = ".".join(str(p) for p in er.get("loc", ()) if p != "body")
        out.append({"loc": loc, "msg": er.get("msg", "")})
    summary = "; ".join(f"{e['loc']}: {e['msg']}" if e["loc"] else e["msg"] for e in out)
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
        raise HTTPException(422, _validation_detail(e.errors())[0]) from e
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
        msgs = "; ".join(
            f"{'.'.join(map(str, er['loc'])) or what}: {er['msg']}" for er in e.errors()
        )
        raise HTTPException(422, f"{what}: {msgs}") from e


def _http_text(s: str, what: str) -> str:
    try:
        return _clean_text(s)
    except ValueError as e:
        raise HTTPException(422, f"{what}: {e}") from e
