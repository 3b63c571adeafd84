"""HTTP query server: a trained run as a memory a robot can call over the network.

``clipfields serve RUN_DIR`` loads the run once (:func:`clipfields.load`) and serves it with
FastAPI + uvicorn. Endpoints (JSON; the OpenAPI schema is at ``/openapi.json``, docs at
``/docs``):

================  ==========================================================================
``GET /health``   liveness; never needs the token
``GET /info``     run metadata: vocabulary, encoders, bounds, point count, what is enabled
``POST /query``   ``{text, mode, top_k}`` -> best point, its score, the top-k points, the
                  ranked objects and ``found``
``POST /goto``    ``{text}`` -> the look-at goal of :meth:`Memory.look_at` (the best object;
                  422 when the query is not found)
``POST /segment`` JSON: depth ``[H][W]`` in metres, pose ``[4][4]``, intrinsics ``[3][3]``,
                  optional labels -> label ids ``[H][W]`` (nested list) and their names
``POST /segment/upload``  the same with the depth as a 16-bit PNG in millimetres (multipart)
``POST /localize``  an image upload -> the best matching points (needs a run with CLIP)
``GET /viewer/``  the web viewer (:mod:`clipfields.viewer`), with ``/viewer/points`` and
                  ``/viewer/scores`` serving it binary float32/uint8 data
================  ==========================================================================

Safety:

- binds to loopback (127.0.0.1) unless told otherwise;
- an optional bearer token (``token`` or ``$CLIPFIELDS_TOKEN``) is required by every
  endpoint that touches the run (all but ``/health``, the schema/docs and the viewer's static
  files, which hold no run data); compared in constant time, by :class:`Guard` *before the
  body is read*: an unauthenticated request gets 401 and its body is discarded unparsed;
- malformed input gets a 4xx with a message (422 for validation, 409 for something the run
  cannot do, e.g. a visual query without CLIP), never a 500; a
  :class:`~clipfields.errors.ClipFieldsError` from the memory becomes a 422 with its message
  (non-finite or absurd geometry included: see :func:`clipfields.memory.check_view`); a view
  with no valid depth is a valid request whose every pixel is -1;
- no request names a file: the only files served are the packaged viewer's, through
  Starlette's ``StaticFiles`` (which refuses paths outside its folder); nothing from a request
  is unpickled (JSON, PNG/JPEG only).

Limits (:func:`create_app` arguments; ``clipfields serve`` sets them from its options), each
refused with a message that names it:

============================  =============================================================
``max_body_bytes`` (32 MiB)   upload bodies (``/segment/upload``, ``/localize``): 413
``max_json_bytes`` (4 MiB)    JSON bodies: 413 (JSON parsing holds the interpreter lock, so
                              this bounds how long one request can stall the others)
``max_pixels`` (2048x2048)    pixels of an image or depth map: 413, read from the image
                              header before any pixel is decoded (a decompression bomb, e.g.
                              a 118-byte PNG header claiming 20000x20000, costs nothing)
``request_timeout`` (60 s)    seconds of work once a worker starts a request, checked
                              between stages and before every chunk of network evaluation:
                              503
``max_queued`` (32)           requests waiting for a worker of each pool: 429, with
                              ``Retry-After``
============================  =============================================================

A request whose client disconnects is abandoned: while queued it leaves the queue; while
running it stops at its next check (:func:`checkpoint`).

Concurrency: the endpoints are ``async``; CPU work runs in worker threads of two separate
pools (:class:`WorkPool`): ``light`` (``workers`` threads, default the number of CPU cores, at
most 8: text queries, goals, viewer scores) and ``heavy`` (``heavy_workers``, default half of
``workers``: parsing posted depth maps, decoding uploads, segmentation, localize), so uploads
never take the threads small queries need, and ``/health`` (answered on the event loop,
reporting both pools' load) needs neither. Torch, Pillow's decoders and scipy's KD-tree release
the interpreter lock, so workers run in parallel; :func:`configure_torch_threads` gives each
worker ``cores // workers`` intra-op threads (1 on a small machine) so concurrent queries do not
oversubscribe the cores. Big responses (per-pixel ids) are encoded with numpy
(:func:`json_int_matrix`), not value by value, and freed heap memory is returned to the OS
after each heavy request, so the server's memory goes back down after a burst of uploads.
"""

from __future__ import annotations

import functools
import hmac
import io
import json
import logging
import math
import os
import socket
import sys
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Annotated, Any, Literal

import anyio
import numpy as np
from fastapi import Depends, FastAPI, File, Form, HTTPException, Request, UploadFile
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse, RedirectResponse, Response
from fastapi.security import HTTPAuthorizationCredentials, HTTPBearer
from fastapi.staticfiles import StaticFiles
from pydantic import BaseModel, ConfigDict, Field, FiniteFloat, field_validator, model_validator

import clipfields
from clipfields._version import __version__
from clipfields.errors import ClipFieldsError
from clipfields.viewer import (
    DEFAULT_MAX_POINTS,
    STATIC_DIR,
    encode_points,
    encode_scores,
    subsample_indices,
)

log = logging.getLogger("clipfields.server")

#: Environment variable holding the bearer token when no ``token`` is given.
TOKEN_ENV = "CLIPFIELDS_TOKEN"
#: Default limit on a request body (bytes).
DEFAULT_MAX_BODY_BYTES = 32 * 1024 * 1024
#: Default limit on a JSON request body (bytes): parsing JSON holds the interpreter lock
#: (~25 ms per MB here), so this bounds how long one request can stall the others. A VGA depth
#: map in millimetre precision is ~2 MB of JSON; larger frames belong in ``/segment/upload``.
DEFAULT_MAX_JSON_BYTES = 4 * 1024 * 1024
#: Default limit on the pixels of an uploaded or posted image / depth map (2048 x 2048, above
#: common depth cameras' resolutions); checked on the image header, before decoding.
DEFAULT_MAX_PIXELS = 2048 * 2048
#: Default seconds of work a request may take once a worker starts it.
DEFAULT_REQUEST_TIMEOUT_S = 60.0
#: Default number of requests that may wait for a worker of each pool (more get 429).
DEFAULT_MAX_QUEUED = 32
#: Longest query text accepted (characters).
MAX_TEXT_CHARS = 500
#: Largest ``top_k`` accepted.
MAX_TOP_K = 1000
#: Most labels one segmentation request may name.
MAX_LABELS = 256
#: Largest side of a depth map posted as JSON.
MAX_JSON_SIDE = 4096
MODES = ("semantic", "visual", "both")
LOOPBACK_HOSTS = ("127.0.0.1", "localhost", "::1")


# --------------------------------------------------------------------------- request models


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid")


QueryText = Annotated[
    str,
    Field(
        min_length=1,
        max_length=MAX_TEXT_CHARS,
        description="What to look for, e.g. 'tissue box'.",
        examples=["tissue box"],
    ),
]


def _clean_text(v: str) -> str:
    v = v.strip()
    if not v:
        raise ValueError("text is empty (or only whitespace)")
    if "\x00" in v:
        raise ValueError("text contains a NUL character")
    return v


class QueryRequest(_Strict):
    """A "where is X" query."""

    text: QueryText
    mode: Literal["semantic", "visual", "both"] = Field(
        "semantic",
        description="semantic: the Sentence-BERT head; visual: the CLIP head; both: their sum.",
    )
    top_k: int = Field(5, ge=1, le=MAX_TOP_K, description="How many top points to return.")

    _text = field_validator("text")(_clean_text)


class ScoresRequest(_Strict):
    """A query whose per-point scores the viewer draws."""

    text: QueryText
    mode: Literal["semantic", "visual", "both"] = "semantic"

    _text = field_validator("text")(_clean_text)


class GotoRequest(_Strict):
    """Where should the robot go to look at ``text`` (or at the point ``xyz``)?"""

    text: QueryText | None = None
    xyz: Annotated[list[FiniteFloat], Field(min_length=3, max_length=3)] | None = Field(
        None, description="A world point [x, y, z] in metres, instead of a text."
    )
    mode: Literal["semantic", "visual", "both"] = Field(
        "semantic", description="How a text target is queried."
    )
    up: Annotated[list[FiniteFloat], Field(min_length=3, max_length=3)] | None = Field(
        None, description="The world's up vector; default: estimated from the scene."
    )

    @field_validator("text")
    @classmethod
    def _t(cls, v):
        return None if v is None else _clean_text(v)

    @model_validator(mode="after")
    def _one(self):
        if (self.text is None) == (self.xyz is None):
            raise ValueError("give exactly one of 'text' or 'xyz'")
        return self


Row4 = Annotated[list[FiniteFloat], Field(min_length=4, max_length=4)]
Row3 = Annotated[list[FiniteFloat], Field(min_length=3, max_length=3)]
Pose = Annotated[
    list[Row4],
    Field(
        min_length=4,
        max_length=4,
        description="Camera-to-world [4][4], OpenCV axes (x right, y down, z forward).",
    ),
]
Intrinsics = Annotated[
    list[Row3], Field(min_length=3, max_length=3, description="Pinhole [3][3] in pixels.")
]
Label = Annotated[str, Field(min_length=1, max_length=MAX_TEXT_CHARS)]
Labels = Annotated[list[Label], Field(min_length=1, max_length=MAX_LABELS)] | None
#: Deepest depth accepted in a JSON depth map (metres); 16-bit PNGs top out at 65.535 m.
MAX_DEPTH_M = 1000.0
DepthValue = Annotated[float, Field(ge=0.0, le=MAX_DEPTH_M, allow_inf_nan=False)]


class SegmentRequest(_Strict):
    """Segment a depth frame: which label does each pixel's 3D point get?"""

    depth: Annotated[
        list[Annotated[list[DepthValue], Field(min_length=1, max_length=MAX_JSON_SIDE)]],
        Field(
            min_length=1,
            max_length=MAX_JSON_SIDE,
            description="Depth [H][W] in metres; 0 marks an invalid pixel.",
        ),
    ]
    pose: Pose
    intrinsics: Intrinsics
    labels: Labels = Field(
        None, description="Labels to choose from (default: the run's vocabulary)."
    )

    @field_validator("depth")
    @classmethod
    def _rect(cls, v):
        w = len(v[0])
        for i, row in enumerate(v):
            if len(row) != w:
                raise ValueError(
                    f"depth is not rectangular: row 0 has {w} values, row {i} {len(row)}"
                )
        return v

    @field_validator("labels")
    @classmethod
    def _labels(cls, v):
        return None if v is None else [_clean_text(s) for s in v]


# --------------------------------------------------------------------------- response models


class PointScore(BaseModel):
    """One scored world point: position (m, world frame), score, row in the scene cloud."""

    xyz: list[float]
    score: float | None
    index: int


class ObjectBox(BaseModel):
    """An axis-aligned 3D box (metres, world frame)."""

    min: list[float]
    max: list[float]


class QueryObject(BaseModel):
    """One scene object ranked for a query (:mod:`clipfields.objects`)."""

    model_config = ConfigDict(extra="allow")
    id: int
    label: str
    score: float | None = Field(description="Mean cosine of its points to its label.")
    centroid: list[float] = Field(description="[x, y, z] in metres, world frame.")
    box: ObjectBox
    point_count: int
    background: bool = False
    query_score: float | None = Field(None, description="Mean query score of its points.")
    relative_score: float | None = Field(
        None, description="Mean semantic query score / the object's own score."
    )
    best_point: PointScore | None = Field(None, description="Its best-scoring point.")


class QueryResponse(BaseModel):
    """The answer to ``/query``: the best point and the top ``k``."""

    model_config = ConfigDict(extra="allow")
    query: str
    mode: str
    best: list[float] = Field(
        description="[x, y, z] in metres, world frame: the best point inside the best object."
    )
    score: float | None
    top_k: list[PointScore] = Field(description="Spatially distinct answers, best first.")
    found: bool | None = Field(
        None, description="Whether what the query asks for is in the scene (calibrated rule)."
    )
    found_rule: dict[str, Any] | None = Field(None, description="The found rule's evidence.")
    objects: list[QueryObject] = Field(
        default_factory=list, description="Distinct scene objects, best first."
    )


class InfoResponse(BaseModel):
    """Run metadata (``/info``)."""

    model_config = ConfigDict(extra="allow")
    version: str
    run: str
    vocabulary: list[str]
    encoders: dict[str, Any]
    visual: bool
    modes: list[str]
    bounds: list[list[float]] | None
    point_count: int
    viewer_point_count: int


class SegmentResponse(BaseModel):
    """Per-pixel label ids (``ids[v][u]`` indexes ``labels``) of a segmented frame."""

    model_config = ConfigDict(extra="allow")
    labels: list[str] = Field(description="The label names the ids index.")
    ids: list[list[int]] = Field(description="[H][W] label ids; -1 where a pixel has no depth.")
    height: int
    width: int
    method: str | None = None
    instance: list[list[int]] | None = Field(
        None, description="[H][W] instance ids (-1 none) when the run has an instance head."
    )


# --------------------------------------------------------------------------- helpers


def plain(obj):
    """``obj`` with numpy arrays/scalars turned into Python lists/numbers, for JSON.

    Non-finite floats become None (JSON has no NaN).
    """
    if isinstance(obj, dict):
        return {str(k): plain(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [plain(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return plain(obj.tolist())
    if isinstance(obj, np.generic):
        return plain(obj.item())
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    if isinstance(obj, Path):
        return obj.name
    return obj


def _to_json(result):
    if hasattr(result, "to_json"):
        result = result.to_json()
    return plain(result)


def configure_torch_threads(workers: int) -> int:
    """Give each of ``workers`` concurrent worker threads ``cores // workers`` torch threads.

    Returns the per-call intra-op thread count set (at least 1).
    """
    import torch

    cores = os.cpu_count() or 1
    n = max(1, cores // max(1, workers))
    torch.set_num_threads(n)
    try:
        torch.set_num_interop_threads(1)
    except RuntimeError:  # already set, or inter-op work already started: keep it
        pass
    return n


def default_workers() -> int:
    """Worker threads for CPU work: the number of cores, between 1 and 8."""
    return max(1, min(8, os.cpu_count() or 1))


class _BodyTooLarge(HTTPException):
    def __init__(self, limit: int):
        super().__init__(413, f"request body exceeds the limit of {limit} bytes")


#: Paths anyone may fetch without the token: liveness, the schema and docs, and the viewer's
#: static page and files (which hold no run data).
PUBLIC_PATHS = frozenset(
    {"/health", "/openapi.json", "/docs", "/docs/oauth2-redirect", "/redoc", "/", "/viewer",
     "/viewer/"}
)  # fmt: skip
PUBLIC_PREFIXES = ("/viewer/static/",)
#: Endpoints whose bodies are multipart uploads (limit ``max_body_bytes``); every other body is
#: JSON (limit ``max_json_bytes``).
UPLOAD_PATHS = frozenset({"/segment/upload", "/localize"})
#: Endpoints whose work grows with the request (image-sized arrays and responses).
HEAVY_PATHS = UPLOAD_PATHS | {"/segment"}


def _bearer_problem(headers, token: str) -> str | None:
    """Why ``headers`` do not carry ``Authorization: Bearer <token>`` (None if they do)."""
    value = None
    for name, v in headers:
        if name == b"authorization":
            value = v.decode("latin-1")
            break
    scheme, _, cred = (value or "").partition(" ")
    if value is None or scheme.lower() != "bearer" or not cred.strip():
        return "this server needs a bearer token"
    if not hmac.compare_digest(cred.strip().encode("utf-8", "surrogateescape"), token.encode()):
        return "wrong token"
    return None


class Guard:
    """ASGI middleware run before anything reads a request's body.

    - **Token**: with a token set, a request to any non-public path (:data:`PUBLIC_PATHS`)
      without ``Authorization: Bearer <token>`` gets 401 at once, its body never read (uvicorn
      discards it unparsed), so an unauthenticated client can make the server neither parse
      nor hold its upload; malformed JSON without the token is a 401 too, not a 422.
    - **Body size**: 413 for a body over ``max_bytes`` (uploads, :data:`UPLOAD_PATHS`) or
      ``max_json_bytes`` (every JSON body: parsing JSON holds the interpreter lock, so its size
      bounds how long it can stall other requests). Refused up front on ``Content-Length``; a
      body streamed without one (chunked) is counted as it arrives and refused as soon as it
      passes the limit.
    """

    def __init__(self, app, max_bytes: int, max_json_bytes: int | None = None, token=None):
        self.app = app
        self.max_bytes = int(max_bytes)
        self.max_json_bytes = int(max_json_bytes if max_json_bytes is not None else max_bytes)
        self.token = token

    async def __call__(self, scope, receive, send):
        if scope["type"] != "http":
            return await self.app(scope, receive, send)
        path = scope.get("path", "")
        headers = scope.get("headers", [])
        if self.token is not None and not (
            path in PUBLIC_PATHS or path.startswith(PUBLIC_PREFIXES)
        ):
            problem = _bearer_problem(headers, self.token)
            if problem:
                return await _send_json(send, 401, problem, [(b"www-authenticate", b"Bearer")])
        limit = self.max_bytes if path in UPLOAD_PATHS else self.max_json_bytes
        for name, value in headers:
            if name == b"content-length":
                try:
                    length = int(value)
                except ValueError:
                    return await _send_json(send, 400, "Content-Length is not a number")
                if length > limit:
                    return await _send_json(
                        send, 413, f"request body exceeds the limit of {limit} bytes"
                    )
        seen = 0
        started = False

        async def limited_receive():
            nonlocal seen
            msg = await receive()
            if msg["type"] == "http.request":
                seen += len(msg.get("body", b""))
                if seen > limit:
                    raise _BodyTooLarge(limit)
            return msg

        async def tracking_send(msg):
            nonlocal started
            if msg["type"] == "http.response.start":
                started = True
            await send(msg)

        try:
            await self.app(scope, limited_receive, tracking_send)
        except _BodyTooLarge as e:
            if not started:
                await _send_json(send, 413, e.detail)
        finally:
            if path in HEAVY_PATHS:  # its body, arrays and response are freed by now
                await anyio.to_thread.run_sync(_malloc_trim)


#: The old name of :class:`Guard` (body limit only, no token).
BodySizeLimit = Guard


async def _send_json(send, status: int, detail: str, headers=()):
    body = json.dumps({"detail": detail}).encode()
    await send(
        {
            "type": "http.response.start",
            "status": status,
            "headers": [
                (b"content-type", b"application/json"),
                (b"content-length", str(len(body)).encode()),
                *headers,
            ],
        }
    )
    await send({"type": "http.response.body", "body": body})


# --------------------------------------------------------------------------- bounded work


class RequestAbandoned(Exception):
    """Raised inside a worker thread at a :func:`checkpoint` when its request was given up:
    ``reason`` is ``"disconnected"`` (the client went away) or ``"timeout"``."""

    def __init__(self, reason: str, limit: float | None = None):
        super().__init__(reason)
        self.reason, self.limit = reason, limit


class _Work:
    """One request's unit of CPU work: its time limit (counted from when a worker starts it)
    and whether it was abandoned."""

    def __init__(self, timeout: float | None):
        self.timeout = timeout
        self.deadline = math.inf
        self.started = False
        self.reason: str | None = None

    def start(self) -> None:
        self.started = True
        if self.timeout is not None:
            self.deadline = time.monotonic() + self.timeout

    def check(self) -> None:
        if self.reason is None and time.monotonic() > self.deadline:
            self.reason = "timeout"
        if self.reason is not None:
            raise RequestAbandoned(self.reason, self.timeout)


_current = threading.local()


def checkpoint() -> None:
    """In a server worker thread: raise :class:`RequestAbandoned` if the request being worked
    on was abandoned (client gone, time limit passed). A no-op anywhere else."""
    work = getattr(_current, "work", None)
    if work is not None:
        work.check()


class CheckedField:
    """Wraps a memory's field so every forward pass (one chunk of at most ``chunk`` points in
    :meth:`~clipfields.memory.Memory.segment`) first calls :func:`checkpoint`: a view far from
    the scene cloud, whose every pixel needs the network, stops within one chunk of being
    abandoned. Everything else is the field's own."""

    def __init__(self, field):
        self._field = field

    def __call__(self, *args, **kwargs):
        checkpoint()
        return self._field(*args, **kwargs)

    def __getattr__(self, name):
        return getattr(self._field, name)


def _malloc_trim() -> None:
    """Give freed heap memory back to the OS (glibc ``malloc_trim``; a no-op elsewhere): the
    big transient arrays of an image request otherwise stay in the process's RSS."""
    fn = _LIBC_TRIM[0]
    if fn is None:
        try:
            import ctypes

            fn = ctypes.CDLL("libc.so.6").malloc_trim
        except (OSError, AttributeError):
            fn = False
        _LIBC_TRIM[0] = fn
    if fn:
        fn(0)


_LIBC_TRIM: list = [None]


class WorkPool:
    """``threads`` worker threads for one kind of request, with at most ``max_queued``
    requests waiting for one (more get 429 at once, with ``Retry-After``).

    The server has two: ``light`` (text queries, goals, viewer scores: work bounded by the
    scene) and ``heavy`` (image decoding and segmentation: work grows with the upload), so
    uploads can never take the threads small queries need; ``/health`` runs on the event loop
    and needs neither.
    """

    def __init__(self, name: str, threads: int, max_queued: int, trim: str | None = None):
        """``trim``: when freed heap goes back to the OS (:func:`_malloc_trim`): ``"each"``
        after every request (uploads: big transient arrays), ``"idle"`` when the pool's last
        running request ends (small requests: no cost under load, a steady RSS after it),
        None never."""
        if trim not in (None, "each", "idle"):
            raise ValueError(f"WorkPool trim must be None, 'each' or 'idle', got {trim!r}")
        self.name = name
        self.threads = int(threads)
        self.max_queued = int(max_queued)
        self.limiter = anyio.CapacityLimiter(self.threads)
        self.trim = trim
        self._active = 0
        self._active_lock = threading.Lock()
        self.stats = {"done": 0, "abandoned": 0, "timed_out": 0, "refused_busy": 0}

    def snapshot(self) -> dict:
        st = self.limiter.statistics()
        return {
            "threads": self.threads,
            "running": st.borrowed_tokens,
            "queued": st.tasks_waiting,
            "max_queued": self.max_queued,
            **self.stats,
        }

    async def run(self, request: Request | None, fn: Callable, timeout: float | None,
                  poll: float = 0.1):  # fmt: skip
        """``fn()`` in a worker thread (under ``torch.inference_mode``), abandoned when the
        client disconnects (polled every ``poll`` s) or after ``timeout`` s of work.

        Raises:
            HTTPException: 429 when the queue is full; 503 when the time limit passed.
            RequestAbandoned: the client disconnected (nobody is left to answer).
        """
        st = self.limiter.statistics()
        if st.borrowed_tokens >= st.total_tokens and st.tasks_waiting >= self.max_queued:
            self.stats["refused_busy"] += 1
            raise HTTPException(
                429,
                f"server busy: {st.tasks_waiting} {self.name} requests are already waiting "
                f"(the limit); retry later",
                headers={"Retry-After": "1"},
            )
        work = _Work(timeout)

        def call():
            import torch

            work.start()
            _current.work = work
            with self._active_lock:
                self._active += 1
            try:
                work.check()
                with torch.inference_mode():
                    return fn()
            finally:
                _current.work = None
                with self._active_lock:
                    self._active -= 1
                    idle = self._active == 0
                if self.trim == "each" or (self.trim == "idle" and idle):
                    _malloc_trim()

        outcome: dict = {}

        async def watch(scope):
            while request is not None:
                await anyio.sleep(poll)
                if await request.is_disconnected():
                    work.reason = work.reason or "disconnected"
                    if not work.started:  # still queued: stop waiting now
                        scope.cancel()
                    return

        async with anyio.create_task_group() as tg:
            tg.start_soon(watch, tg.cancel_scope)
            try:
                outcome["value"] = await anyio.to_thread.run_sync(call, limiter=self.limiter)
            except Exception as e:  # noqa: BLE001 - re-raised below, outside the task group
                outcome["error"] = e
            tg.cancel_scope.cancel()
        err = outcome.get("error")
        if "value" not in outcome and err is None:  # cancelled while queued: client gone
            err = RequestAbandoned("disconnected")
        if isinstance(err, RequestAbandoned):
            if err.reason == "timeout":
                self.stats["timed_out"] += 1
                raise HTTPException(
                    503,
                    f"the request needed more than the limit of {timeout:g} s of work "
                    "(the server's request_timeout); send a smaller image, or one closer to the "
                    "scene",
                ) from err
            self.stats["abandoned"] += 1
            log.info("%s request abandoned: the client disconnected", self.name)
            raise err
        if err is not None:
            raise err
        self.stats["done"] += 1
        return outcome["value"]


# --------------------------------------------------------------------------- decoding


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


class _SegmentView(_Strict):
    """:class:`SegmentRequest` without its depth (checked with numpy instead)."""

    pose: Pose
    intrinsics: Intrinsics
    labels: Labels = None

    _labels = field_validator("labels")(
        lambda v: None if v is None else [_clean_text(s) for s in v]
    )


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


def json_int_matrix(a) -> bytes:
    """JSON of an ``[H,W]`` integer array as nested lists, ``[[r0c0,r0c1,...],[...]]``, built
    with numpy: each value right-aligned to the widest one's width (JSON allows the spaces),
    so it is one table lookup per value. Stdlib json takes ~0.4-0.8 s for a 2048 x 2048 frame
    here, all of it holding the interpreter lock: no other request, ``/health`` included, is
    answered meanwhile."""
    a = np.asarray(a)
    if a.ndim != 2 or a.size == 0 or a.dtype.kind not in "iu":
        return json.dumps(a.tolist(), separators=(",", ":")).encode()
    h, w = a.shape
    lo, hi = int(a.min()), int(a.max())
    if hi - lo >= 1 << 16:  # a wide range: a lookup table would not pay
        return json.dumps(a.tolist(), separators=(",", ":")).encode()
    words = [str(v) for v in range(lo, hi + 1)]
    width = max(map(len, words))
    # each value as `width` right-aligned characters and a comma
    table = np.frombuffer("".join(x.rjust(width) + "," for x in words).encode(), np.uint8)
    table = table.reshape(len(words), width + 1)
    rows = np.empty((h, w * (width + 1) + 2), np.uint8)
    rows[:, 0] = ord("[")
    rows[:, 1:-1] = table[(a - lo).astype(np.intp)].reshape(h, -1)
    rows[:, -2] = ord("]")  # the last value's comma
    rows[:, -1] = ord(",")  # between rows
    return b"[" + rows.tobytes()[:-1] + b"]"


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


# --------------------------------------------------------------------------- memory adapter


class _RunView:
    """What the server needs from a :class:`~clipfields.memory.Memory`, read once at start-up:
    the viewer's downsampled cloud (already encoded) and the ``/info`` payload."""

    def __init__(self, memory, max_viewer_points: int, run_name: str | None):
        self.memory = memory
        xyz = np.asarray(memory.xyz, dtype=np.float32).reshape(-1, 3)
        rgb = np.asarray(memory.rgb, dtype=np.uint8).reshape(-1, 3)
        self.point_count = len(xyz)
        self.viewer_index = subsample_indices(len(xyz), max_viewer_points)
        self.viewer_payload = encode_points(xyz[self.viewer_index], rgb[self.viewer_index])
        self.visual = bool(memory.has_visual)
        self.info = self._info(memory, xyz, run_name)

    def _info(self, memory, xyz, run_name) -> dict:
        base = dict(memory.info())
        run_dir = base.pop("run_dir", None)  # a server never reveals its file system layout
        field = getattr(memory, "field", None)
        lo, hi = getattr(field, "bounds_min", None), getattr(field, "bounds_max", None)
        if lo is not None and hi is not None:
            bounds = [np.asarray(lo, float).reshape(3), np.asarray(hi, float).reshape(3)]
        else:
            bounds = [xyz.min(axis=0), xyz.max(axis=0)]
        try:
            up = memory.floor().up  # the estimated gravity direction, for the viewer's camera
        except ClipFieldsError:
            up = None
        return plain(
            {
                **base,
                "version": __version__,
                "run": run_name or (Path(run_dir).name if run_dir else "run"),
                "vocabulary": list(memory.vocabulary),
                "encoders": base.get("encoders") or {},
                "visual": self.visual,
                "visual_disabled_reason": None if self.visual else memory.clip_reason,
                "modes": list(MODES) if self.visual else ["semantic"],
                "bounds": bounds,
                "up": up,
                "point_count": self.point_count,
                "viewer_point_count": len(self.viewer_index),
            }
        )


class SerialEncoder:
    """Wraps a text/CLIP encoder (or a zero-argument factory of one) so calls are serialised.

    Hugging Face fast tokenizers are not safe to call from several threads at once ("Already
    borrowed"), and a lazily built encoder would otherwise be built once per racing thread.
    Encoding a short query is a small part of a query's cost; the score matrix product after it
    still runs concurrently.
    """

    def __init__(self, encoder_or_factory):
        self._enc = encoder_or_factory
        self._built = hasattr(encoder_or_factory, "encode") or hasattr(
            encoder_or_factory, "encode_text"
        )
        self._lock = threading.Lock()

    def _get(self):
        if not self._built:
            self._enc = self._enc()
            self._built = True
        return self._enc

    def encode(self, texts, *args, **kwargs):
        with self._lock:
            return self._get().encode(texts, *args, **kwargs)

    def encode_text(self, texts, *args, **kwargs):
        with self._lock:
            return self._get().encode_text(texts, *args, **kwargs)

    def encode_images(self, images, *args, **kwargs):
        with self._lock:
            return self._get().encode_images(images, *args, **kwargs)


def prepare_memory(memory, warm: bool = True):
    """Make a loaded memory ready to serve: serialise its encoders (:class:`SerialEncoder`) and,
    with ``warm``, load the text encoder and the KD-tree now rather than on the first request."""
    for attr in ("_text", "_clip"):
        enc = getattr(memory, attr, None)
        if enc is not None and not isinstance(enc, SerialEncoder):
            setattr(memory, attr, SerialEncoder(enc))
    if warm:
        memory.embed_text([memory.vocabulary[0] if memory.vocabulary else "object"], "text")
        _ = memory.tree
    return memory


_bearer = HTTPBearer(auto_error=False, description="The server's token (or $CLIPFIELDS_TOKEN).")


def require_token(
    request: Request,
    creds: Annotated[HTTPAuthorizationCredentials | None, Depends(_bearer)] = None,
) -> None:
    """FastAPI dependency: 401 unless the request carries the app's bearer token (if any)."""
    token = request.app.state.token
    if token is None:
        return
    if creds is None:
        raise HTTPException(
            401, "this server needs a bearer token", headers={"WWW-Authenticate": "Bearer"}
        )
    if not hmac.compare_digest(creds.credentials.encode(), token.encode()):
        raise HTTPException(401, "wrong token", headers={"WWW-Authenticate": "Bearer"})


# --------------------------------------------------------------------------- the app


def create_app(
    memory,
    *,
    token: str | None = None,
    max_body_bytes: int = DEFAULT_MAX_BODY_BYTES,
    max_json_bytes: int = DEFAULT_MAX_JSON_BYTES,
    max_pixels: int = DEFAULT_MAX_PIXELS,
    workers: int | None = None,
    heavy_workers: int | None = None,
    max_queued: int = DEFAULT_MAX_QUEUED,
    request_timeout: float | None = DEFAULT_REQUEST_TIMEOUT_S,
    max_viewer_points: int = DEFAULT_MAX_POINTS,
    run_name: str | None = None,
):
    """The ASGI app serving ``memory`` (a :class:`clipfields.memory.Memory` or look-alike).

    Args:
        memory: the loaded memory; shared by all requests (read-only).
        token: bearer token every endpoint but ``/health`` (and the static viewer files,
            schema and docs) requires; None for none. Checked before the body is read.
        max_body_bytes: upload bodies (``/segment/upload``, ``/localize``) over this get 413.
        max_json_bytes: JSON bodies over this get 413.
        max_pixels: images/depth maps with more pixels get 413 (checked on the image header,
            before decoding).
        workers: worker threads for text queries, goals and viewer scores (default
            :func:`default_workers`).
        heavy_workers: worker threads for image requests (decoding, segmentation, localize);
            default ``max(1, workers // 2)``. A separate pool: uploads never hold the threads
            small queries need.
        max_queued: requests that may wait for a worker of each pool; more get 429.
        request_timeout: seconds of work a request may take once a worker starts it (checked
            between chunks of work); past it the request is abandoned with 503. None: no limit.
        max_viewer_points: cap on the points sent to the viewer.
        run_name: the run's name shown in ``/info`` and the viewer.

    Returns:
        The app, wrapped in :class:`Guard` (token and body-size checks before the body is read;
        an ASGI callable with ``.fastapi`` holding the FastAPI app and ``.state`` its state).
    """
    if token is not None and not token.strip():
        raise ClipFieldsError("the bearer token is empty: give a non-empty token or none")
    workers = workers or default_workers()
    heavy_workers = heavy_workers or max(1, workers // 2)
    light = WorkPool("light", workers, max_queued, trim="idle")
    heavy = WorkPool("heavy", heavy_workers, max_queued, trim="each")
    run = _RunView(memory, max_viewer_points, run_name)
    if hasattr(memory, "wrap_field"):  # every forward pass checks for abandonment (lazily)
        memory.wrap_field(lambda f: f if isinstance(f, CheckedField) else CheckedField(f))

    app = FastAPI(
        title="clipfields",
        version=__version__,
        description=(
            "A CLIP-Fields semantic spatial memory: ask where things are, get 3D points "
            "(metres, world frame). Errors are JSON `{detail}` with a 4xx status (503 when a "
            "request passed the server's time limit)."
        ),
    )
    app.state.memory = memory
    app.state.run = run
    app.state.token = token
    app.state.pools = {"light": light, "heavy": heavy}
    app.state.limits = {
        "max_body_bytes": int(max_body_bytes),
        "max_json_bytes": int(max_json_bytes),
        "max_pixels": int(max_pixels),
        "request_timeout_s": request_timeout,
    }

    auth = [Depends(require_token)]

    async def cpu(request: Request, fn: Callable, *args, pool: WorkPool = light, **kwargs):
        """``fn(*args, **kwargs)`` on a worker of ``pool``; abandoned on disconnect/timeout."""
        try:
            return await pool.run(request, functools.partial(fn, *args, **kwargs), request_timeout)
        except RequestAbandoned:
            raise _ClientGone() from None

    def need_visual(mode: str):
        if mode != "semantic" and not run.visual:
            reason = run.info.get("visual_disabled_reason")
            raise HTTPException(
                409,
                f"mode {mode!r} needs CLIP, but this run has no visual head"
                + (f" ({reason})" if reason else "")
                + "; use mode 'semantic'",
            )

    @app.exception_handler(ClipFieldsError)
    async def _user_error(request: Request, exc: ClipFieldsError):
        return JSONResponse({"detail": str(exc)}, status_code=422)

    @app.exception_handler(_ClientGone)
    async def _gone(request: Request, exc: _ClientGone):
        return Response(status_code=499)  # nobody reads it: the client left

    @app.exception_handler(RequestValidationError)
    async def _validation_error(request: Request, exc: RequestValidationError):
        detail, errors = _validation_detail(exc.errors())
        return JSONResponse({"detail": detail, "errors": errors}, status_code=422)

    @app.get("/health", tags=["meta"])
    async def health() -> dict:
        """Liveness probe (no token needed): ``status``, and per worker pool its threads,
        running and queued requests, and counts of finished / abandoned (client gone) /
        timed-out / refused (queue full) requests."""
        return {"status": "ok", "pools": {k: p.snapshot() for k, p in app.state.pools.items()}}

    @app.get("/info", tags=["meta"], dependencies=auth, response_model=InfoResponse)
    async def info():
        """Run metadata: vocabulary, encoders, bounds, point count, available modes."""
        return {**run.info, "limits": app.state.limits}

    @app.post("/query", tags=["memory"], dependencies=auth, response_model=QueryResponse)
    async def query(req: QueryRequest, request: Request):
        """Where is ``text``? The best point (metres, world frame), its score and the top k."""
        need_visual(req.mode)
        result = await cpu(request, memory.query, req.text, mode=req.mode, top_k=req.top_k)
        return _to_json(result)

    @app.post("/goto", tags=["memory"], dependencies=auth)
    async def goto(req: GotoRequest, request: Request) -> dict:
        """Where to stand to look at ``text`` (or ``xyz``): the memory's look-at goal."""
        target = req.text if req.text is not None else np.asarray(req.xyz, dtype=np.float64)
        if req.text is not None:
            need_visual(req.mode)
        up = None if req.up is None else np.asarray(req.up, dtype=np.float64)
        return _to_json(await cpu(request, memory.look_at, target, up=up, mode=req.mode))

    def _segment_work(depth_fn, pose, K, labels) -> bytes:
        """Decode, segment and encode in one worker call; checkpoints between the stages."""
        depth = depth_fn()
        checkpoint()
        result = memory.segment(
            depth,
            np.asarray(pose, dtype=np.float64),
            np.asarray(K, dtype=np.float64),
            labels=None if labels is None else list(labels),
        )  # the memory validates the view (rigid pose, pinhole K that fits the image): 422
        checkpoint()
        return _segment_bytes(result)

    segment_schema = {
        "requestBody": {
            "required": True,
            "content": {"application/json": {"schema": SegmentRequest.model_json_schema()}},
        }
    }

    @app.post(
        "/segment",
        tags=["memory"],
        dependencies=auth,
        response_model=SegmentResponse,
        openapi_extra=segment_schema,
    )
    async def segment(request: Request):
        """Label every pixel of a depth frame (body: :class:`SegmentRequest`, depth in metres
        as a JSON array). Parsed and checked in a worker thread, not on the event loop."""
        body = await request.body()

        def work():
            d, p, k, lab = _parse_segment_body(body, max_pixels)
            return _segment_work(lambda: d, p, k, lab)

        return Response(await cpu(request, work, pool=heavy), media_type="application/json")

    @app.post("/segment/upload", tags=["memory"], dependencies=auth, response_model=SegmentResponse)
    async def segment_upload(
        request: Request,
        depth: Annotated[UploadFile, File(description="16-bit PNG, millimetres (0 invalid).")],
        pose: Annotated[str, Form(description="JSON [4][4] camera-to-world.")],
        intrinsics: Annotated[str, Form(description="JSON [3][3] pinhole, pixels.")],
        labels: Annotated[str | None, Form(description="JSON list of labels (optional).")] = None,
    ):
        """Label every pixel of a depth frame uploaded as a 16-bit PNG (millimetres)."""
        p = _parse_json_field(pose, "pose", Pose)
        k = _parse_json_field(intrinsics, "intrinsics", Intrinsics)
        lab = None
        if labels is not None and labels.strip():
            lab = _parse_json_field(labels, "labels", Labels)
            lab = None if lab is None else [_http_text(s, "labels") for s in lab]
        data = await depth.read()
        body = await cpu(
            request,
            _segment_work,
            lambda: _depth_from_png(data, max_pixels),
            p,
            k,
            lab,
            pool=heavy,
        )
        return Response(body, media_type="application/json")

    @app.post("/localize", tags=["memory"], dependencies=auth)
    async def localize(
        request: Request,
        image: Annotated[UploadFile, File(description="An RGB image (PNG or JPEG).")],
        top_k: Annotated[int, Form(ge=1, le=MAX_TOP_K)] = 5,
    ) -> dict:
        """Where was this picture taken / what does it show? Best matching points (needs CLIP)."""
        need_visual("visual")
        data = await image.read()

        def work():
            rgb = np.asarray(_decode_image(data, "image", max_pixels).convert("RGB"))
            checkpoint()
            return _to_json(memory.localize(rgb, top_k=top_k))

        return await cpu(request, work, pool=heavy)

    # ---- the viewer
    @app.get("/", include_in_schema=False)
    async def root():
        return RedirectResponse("/viewer/")

    @app.get("/viewer", include_in_schema=False)
    async def viewer_slash():
        return RedirectResponse("/viewer/")

    @app.get("/viewer/", include_in_schema=False)
    async def viewer_page():
        return Response((STATIC_DIR / "index.html").read_bytes(), media_type="text/html")

    @app.get(
        "/viewer/points",
        tags=["viewer"],
        dependencies=auth,
        response_class=Response,
        responses={200: {"content": {"application/octet-stream": {}}}},
    )
    async def viewer_points():
        """The scene cloud for the viewer (binary; see :func:`clipfields.viewer.encode_points`)."""
        return Response(run.viewer_payload, media_type="application/octet-stream")

    @app.post(
        "/viewer/scores",
        tags=["viewer"],
        dependencies=auth,
        response_class=Response,
        responses={200: {"content": {"application/octet-stream": {}}}},
    )
    async def viewer_scores(req: ScoresRequest, request: Request):
        """Per-point scores of a query for the viewer's points (binary float32)."""
        need_visual(req.mode)

        def work():
            result = memory.query(req.text, mode=req.mode, top_k=1)
            return encode_scores(np.asarray(result.scores)[run.viewer_index])

        return Response(await cpu(request, work), media_type="application/octet-stream")

    app.mount("/viewer/static", StaticFiles(directory=STATIC_DIR), name="viewer-static")

    wrapped = Guard(app, max_body_bytes, max_json_bytes, token=token)
    wrapped.fastapi = app
    wrapped.state = app.state
    return wrapped


class _ClientGone(Exception):
    """The client of a request disconnected while its work waited or ran."""


def _http_text(s: str, what: str) -> str:
    try:
        return _clean_text(s)
    except ValueError as e:
        raise HTTPException(422, f"{what}: {e}") from e


def _segment_bytes(result) -> bytes:
    """A :class:`~clipfields.memory.SegmentResult` as :class:`SegmentResponse` JSON bytes
    (the id matrices through :func:`json_int_matrix`)."""
    ids = np.asarray(result.labels, dtype=np.int64)
    inst = getattr(result, "instance", None)
    head = json.dumps(
        {
            "labels": list(result.label_names),
            "height": int(ids.shape[0]),
            "width": int(ids.shape[1]),
            "method": getattr(result, "method", None),
        }
    ).encode()
    parts = [head[:-1], b', "ids": ', json_int_matrix(ids), b', "instance": ']
    parts.append(b"null" if inst is None else json_int_matrix(np.asarray(inst, dtype=np.int64)))
    return b"".join(parts) + b"}"


# --------------------------------------------------------------------------- running it


def resolve_token(token: str | None) -> str | None:
    """``token``, else ``$CLIPFIELDS_TOKEN``, else None (an empty value counts as unset)."""
    if token is None:
        token = os.environ.get(TOKEN_ENV) or None
    return token


def bind_socket(host: str = "127.0.0.1", port: int = 8000) -> socket.socket:
    """A listening TCP socket on ``host:port`` (port 0: a free one, see ``getsockname()``)."""
    family = socket.AF_INET6 if ":" in host else socket.AF_INET
    sock = socket.socket(family, socket.SOCK_STREAM)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    try:
        sock.bind((host, port))
    except OSError as e:
        sock.close()
        raise ClipFieldsError(f"cannot listen on {host}:{port}: {e.strerror or e}") from e
    except (socket.gaierror, UnicodeError) as e:
        sock.close()
        raise ClipFieldsError(f"cannot listen on {host}:{port}: {e}") from e
    sock.listen(2048)
    sock.set_inheritable(True)
    return sock


def url_of(sock: socket.socket, path: str = "/") -> str:
    """``http://host:port/path`` for a bound socket."""
    host, port = sock.getsockname()[:2]
    if ":" in host:
        host = f"[{host}]"
    return f"http://{host}:{port}{path}"


class ServerThread:
    """A uvicorn server on an already-bound socket, in a background thread.

    Used by ``clipfields view``, the tests and the load benchmark::

        with ServerThread(app, bind_socket("127.0.0.1", 0)) as srv:
            httpx.get(srv.url + "health")
    """

    def __init__(self, app, sock: socket.socket, log_level: str = "warning"):
        import uvicorn

        self.sock = sock
        self.url = url_of(sock)
        config = uvicorn.Config(app, log_level=log_level, lifespan="off", timeout_keep_alive=30)
        self.server = uvicorn.Server(config)
        self.thread = threading.Thread(target=self._run, name="clipfields-server", daemon=True)
        self.error: BaseException | None = None

    def _run(self):
        try:
            self.server.run(sockets=[self.sock])
        except BaseException as e:  # noqa: BLE001 - reported by start()
            self.error = e

    def start(self, timeout: float = 30.0) -> ServerThread:
        """Start serving; returns once the server accepts requests."""
        self.thread.start()
        deadline = time.monotonic() + timeout
        while not self.server.started:
            if self.error is not None or not self.thread.is_alive():
                raise RuntimeError(f"server failed to start: {self.error!r}")
            if time.monotonic() > deadline:
                raise RuntimeError(f"server did not start within {timeout} s")
            time.sleep(0.02)
        return self

    def stop(self, timeout: float = 10.0) -> None:
        """Ask uvicorn to exit and wait for the thread."""
        self.server.should_exit = True
        self.thread.join(timeout)
        self.sock.close()

    def __enter__(self):
        return self.start()

    def __exit__(self, *exc):
        self.stop()


def load_memory(run_dir: str | Path):
    """``clipfields.load(run_dir)``, with a clear error for a path that is not a folder."""

    p = Path(run_dir)
    if not p.is_dir():
        raise ClipFieldsError(f"{p}: run folder not found")
    return clipfields.load(p)


def serve(
    run_dir: str | Path,
    host: str = "127.0.0.1",
    port: int = 8000,
    token: str | None = None,
    *,
    workers: int | None = None,
    max_body_bytes: int = DEFAULT_MAX_BODY_BYTES,
    max_viewer_points: int = DEFAULT_MAX_POINTS,
    log_level: str = "info",
    announce: Callable[[str], None] | None = None,
    **limits,
) -> None:
    """Load ``run_dir`` once (:func:`prepare_memory`: encoders serialised and warmed) and serve
    it until interrupted (blocking).

    Binds the socket first (a busy port fails before the slow load); once the run is loaded,
    announces ``"http://host:port/"`` through ``announce`` (default: print to stdout), so
    ``port=0`` gives a free port that callers can read. ``limits``: the other keyword
    arguments of :func:`create_app` (``max_json_bytes``, ``max_pixels``, ``heavy_workers``,
    ``max_queued``, ``request_timeout``).
    """
    token = resolve_token(token)
    workers = workers or default_workers()
    configure_torch_threads(workers)
    sock = bind_socket(host, port)  # fail fast on a busy port, before the slow load
    try:
        memory = prepare_memory(load_memory(run_dir))
        app = create_app(
            memory,
            token=token,
            workers=workers,
            max_body_bytes=max_body_bytes,
            max_viewer_points=max_viewer_points,
            run_name=Path(run_dir).resolve().name,
            **limits,
        )
    except BaseException:
        sock.close()
        raise
    if host not in LOOPBACK_HOSTS and token is None:
        print(
            f"warning: serving on {host} without a token: anyone who can reach it can query "
            f"the memory (give it a token, or set ${TOKEN_ENV})",
            file=sys.stderr,
        )
    (announce or functools.partial(print, flush=True))(url_of(sock))
    import uvicorn

    config = uvicorn.Config(app, log_level=log_level, lifespan="off", timeout_keep_alive=30)
    try:
        uvicorn.Server(config).run(sockets=[sock])
    finally:
        sock.close()
