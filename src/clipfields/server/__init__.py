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
``POST /observe``  new posed, labelled frames (one ``.npz`` upload) folded into the served run
                  (:meth:`Memory.update`), then the updated memory served -> the update's
                  counts; one at a time (409 while one runs; 409 for an exported memory)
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
``max_body_bytes`` (32 MiB)   upload bodies (``/segment/upload``, ``/localize``,
                              ``/observe``): 413
``max_json_bytes`` (4 MiB)    JSON bodies: 413 (JSON parsing holds the interpreter lock, so
                              this bounds how long one request can stall the others)
``max_pixels`` (2048x2048)    pixels of an image or depth map: 413, read from the image
                              header before any pixel is decoded (a decompression bomb, e.g.
                              a 118-byte PNG header claiming 20000x20000, costs nothing)
``max_observe_frames`` (256)  frames of one ``/observe`` upload: 413
``max_observe_pixels`` (16.8M) pixels of all frames of one ``/observe`` upload: 413 (read
                              from the arrays' headers before their data)
``request_timeout`` (60 s)    seconds of work once a worker starts a request, checked
                              between stages and before every chunk of network evaluation:
                              503
``queue_timeout`` (30 s)      seconds a request may wait for a worker of its pool: 503,
                              with ``Retry-After``
``max_queued`` (32)           requests waiting for a worker of each pool: 429, with
                              ``Retry-After``; with ``batch_queries`` text queries wait in
                              batches of up to 64
                              (:class:`~clipfields.server._batch.QueryBatcher`), so up to
                              ``max_queued`` x 64 of them
============================  =============================================================

Each connection (:class:`ConnectionLimits`, ``serve(connections=...)``, enforced below the
app by :func:`guarded_protocol`): its request's headers must arrive within ``header_timeout``
(10 s) and its body within ``body_timeout`` (60 s) of them, else 408 and the connection
closed; an idle kept-alive connection closes after ``keep_alive_timeout`` (30 s); a connection
opened while ``max_connections`` (1000) are open gets 503 and is closed (the open-file limit
is raised to fit them). Refusals and timeouts are logged as counts, one line per 10 s at most.

A request whose client disconnects is abandoned: while queued it leaves the queue; while
running it stops at its next check (:func:`checkpoint`).

Concurrency: the endpoints are ``async``; CPU work runs in worker threads of two separate
pools (:class:`WorkPool`): ``light`` (``workers`` threads, default the number of CPU cores, at
most 8: text queries, in batches of the queries waiting with ``batch_queries``, goals, viewer
scores) and ``heavy`` (``heavy_workers``, default half of
``workers``: parsing posted depth maps, decoding uploads, segmentation, localize), so uploads
never take the threads small queries need, and ``/health`` (answered on the event loop,
reporting both pools' load) needs neither. Torch, Pillow's decoders and scipy's KD-tree release
the interpreter lock, so workers run in parallel; :func:`configure_torch_threads` gives each
worker ``cores // workers`` intra-op threads (1 on a small machine) so concurrent queries do not
oversubscribe the cores. Big responses (per-pixel ids) are encoded with numpy
(:func:`json_int_matrix`), not value by value, and freed heap memory is returned to the OS
after each heavy request, so the server's memory goes back down after a burst of uploads.

The package's private modules, each re-exported here (import from ``clipfields.server``):
``_limits`` (constants and default limits), ``_schemas`` (the pydantic request and response
models), ``_encode`` (JSON encoding of results), ``_pools`` (worker pools, time limits,
abandonment), ``_guard`` (token and body limits before a body is read), ``_protocol`` (each
connection's read deadlines and the cap on connections), ``_decode`` (images,
depth maps and JSON fields from requests), ``_adapter`` (what the server reads from a memory),
``_app`` (:func:`create_app` and its routes) and ``_serve`` (sockets, :class:`ServerThread`,
:func:`serve`).
"""

from __future__ import annotations

from clipfields.server._adapter import (
    SerialEncoder,
    prepare_memory,
)
from clipfields.server._app import (
    create_app,
)
from clipfields.server._encode import (
    json_int_matrix,
    plain,
)
from clipfields.server._guard import (
    HEAVY_PATHS,
    PUBLIC_PATHS,
    PUBLIC_PREFIXES,
    UPLOAD_PATHS,
    BodySizeLimit,
    Guard,
    require_token,
)
from clipfields.server._limits import (
    DEFAULT_MAX_BODY_BYTES,
    DEFAULT_MAX_JSON_BYTES,
    DEFAULT_MAX_OBSERVE_FRAMES,
    DEFAULT_MAX_OBSERVE_PIXELS,
    DEFAULT_MAX_PIXELS,
    DEFAULT_MAX_QUEUED,
    DEFAULT_QUEUE_TIMEOUT_S,
    DEFAULT_REQUEST_TIMEOUT_S,
    LOOPBACK_HOSTS,
    MAX_DEPTH_M,
    MAX_ERROR_CHARS,
    MAX_ERRORS_REPORTED,
    MAX_JSON_SIDE,
    MAX_LABELS,
    MAX_OBSERVE_LABELS,
    MAX_TEXT_CHARS,
    MAX_TOP_K,
    MODES,
    TOKEN_ENV,
    UNKNOWN_FIELDS_NAMED,
    ConnectionLimits,
)
from clipfields.server._pools import (
    CheckedField,
    RequestAbandoned,
    WorkPool,
    checkpoint,
    configure_torch_threads,
    default_workers,
    log,
)
from clipfields.server._protocol import (
    guarded_protocol,
)
from clipfields.server._schemas import (
    DepthValue,
    GotoRequest,
    InfoResponse,
    Intrinsics,
    Label,
    Labels,
    ObjectBox,
    ObserveResponse,
    PointScore,
    Pose,
    QueryObject,
    QueryRequest,
    QueryResponse,
    QueryText,
    Row3,
    Row4,
    ScoresRequest,
    SegmentRequest,
    SegmentResponse,
)
from clipfields.server._serve import (
    FD_RESERVE,
    ServerThread,
    bind_socket,
    fit_open_files,
    load_memory,
    resolve_token,
    serve,
    url_of,
    uvicorn_config,
)

__all__ = [
    "BodySizeLimit",
    "CheckedField",
    "ConnectionLimits",
    "DEFAULT_MAX_BODY_BYTES",
    "DEFAULT_MAX_JSON_BYTES",
    "DEFAULT_MAX_OBSERVE_FRAMES",
    "DEFAULT_MAX_OBSERVE_PIXELS",
    "DEFAULT_MAX_PIXELS",
    "DEFAULT_MAX_QUEUED",
    "DEFAULT_QUEUE_TIMEOUT_S",
    "DEFAULT_REQUEST_TIMEOUT_S",
    "DepthValue",
    "FD_RESERVE",
    "GotoRequest",
    "Guard",
    "HEAVY_PATHS",
    "InfoResponse",
    "Intrinsics",
    "LOOPBACK_HOSTS",
    "Label",
    "Labels",
    "MAX_DEPTH_M",
    "MAX_ERRORS_REPORTED",
    "MAX_ERROR_CHARS",
    "MAX_JSON_SIDE",
    "MAX_LABELS",
    "MAX_OBSERVE_LABELS",
    "MAX_TEXT_CHARS",
    "MAX_TOP_K",
    "MODES",
    "ObjectBox",
    "ObserveResponse",
    "PUBLIC_PATHS",
    "PUBLIC_PREFIXES",
    "PointScore",
    "Pose",
    "QueryObject",
    "QueryRequest",
    "QueryResponse",
    "QueryText",
    "RequestAbandoned",
    "Row3",
    "Row4",
    "ScoresRequest",
    "SegmentRequest",
    "SegmentResponse",
    "SerialEncoder",
    "ServerThread",
    "TOKEN_ENV",
    "UNKNOWN_FIELDS_NAMED",
    "UPLOAD_PATHS",
    "WorkPool",
    "bind_socket",
    "checkpoint",
    "configure_torch_threads",
    "create_app",
    "default_workers",
    "fit_open_files",
    "guarded_protocol",
    "json_int_matrix",
    "load_memory",
    "log",
    "plain",
    "prepare_memory",
    "require_token",
    "resolve_token",
    "serve",
    "url_of",
    "uvicorn_config",
]
