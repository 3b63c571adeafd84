"""The server's limits and constants: default request limits (bytes, pixels, seconds, queue
lengths), the largest texts, ``top_k``, label lists and JSON depth maps accepted, the query
modes and the loopback host names. Each is re-exported by :mod:`clipfields.server`."""

from __future__ import annotations

import math
from dataclasses import dataclass

from clipfields.errors import ClipFieldsError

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
#: Default limit on the frames of one ``/observe`` upload.
DEFAULT_MAX_OBSERVE_FRAMES = 256
#: Default limit on the pixels of all frames of one ``/observe`` upload together (16.8 M: 546
#: frames of 160 x 120, 54 of 640 x 480; about 15 bytes a pixel decoded, so ~250 MB).
DEFAULT_MAX_OBSERVE_PIXELS = 1 << 24
#: Most label names one ``/observe`` upload may carry.
MAX_OBSERVE_LABELS = 4096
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
#: Deepest depth accepted in a JSON depth map (metres); 16-bit PNGs top out at 65.535 m.
MAX_DEPTH_M = 1000.0
#: Most validation errors one 4xx answer lists (the rest are counted: "... and K more").
MAX_ERRORS_REPORTED = 20
#: Longest message (characters) of one reported validation error; longer ones are cut.
MAX_ERROR_CHARS = 300
#: Unknown fields a refused request body's error names (the rest are counted).
UNKNOWN_FIELDS_NAMED = 5
#: Default seconds a request may wait for a worker of its pool (more: 503, ``Retry-After``).
DEFAULT_QUEUE_TIMEOUT_S = 30.0


@dataclass(frozen=True)
class ConnectionLimits:
    """Bounds on each HTTP connection, enforced below the app
    (:mod:`clipfields.server._protocol`), so a client that never finishes a request holds a
    socket for a bounded time, whatever it sends.

    Attributes:
        header_timeout: seconds from a connection's start (or a request's first byte on a
            kept-alive one) to the end of the request's headers; past it the connection gets
            408 and is closed.
        body_timeout: seconds from the end of a request's headers to the end of its body
            (the whole body, not between chunks: a body trickled a byte at a time is bounded
            too); past it: 408 (or, when the answer already started, the connection closed).
            The default lets a 32 MiB upload arrive at 0.5 MiB/s.
        keep_alive_timeout: seconds an idle kept-alive connection stays open after an answer.
        max_connections: open connections served at once; a connection opened while this
            many are open gets 503 (JSON, ``Retry-After``) to its first request and is closed.
            :func:`clipfields.server.serve` raises the process's open-file limit to fit it
            (or lowers it to fit the limit, with a warning).
    """

    header_timeout: float = 10.0
    body_timeout: float = 60.0
    keep_alive_timeout: float = 30.0
    max_connections: int = 1000

    def check(self) -> ConnectionLimits:
        """Raise :class:`~clipfields.errors.ClipFieldsError` naming the field that is out of
        range; returns ``self``."""
        for name in ("header_timeout", "body_timeout", "keep_alive_timeout"):
            v = getattr(self, name)
            if (
                isinstance(v, bool)
                or not isinstance(v, int | float)
                or not (0 < v <= 86400 and math.isfinite(v))
            ):
                raise ClipFieldsError(f"ConnectionLimits.{name} must be in (0, 86400] seconds, "
                                 f"got {v!r}")  # fmt: skip
        m = self.max_connections
        if isinstance(m, bool) or not isinstance(m, int) or not 1 <= m <= 1 << 20:
            raise ClipFieldsError(f"ConnectionLimits.max_connections must be in 1..{1 << 20}, "
                             f"got {m!r}")  # fmt: skip
        return self
