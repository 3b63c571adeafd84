"""The server's limits and constants: default request limits (bytes, pixels, seconds, queue
lengths), the largest texts, ``top_k``, label lists and JSON depth maps accepted, the query
modes and the loopback host names. Each is re-exported by :mod:`clipfields.server`."""

from __future__ import annotations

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
