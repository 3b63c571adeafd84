"""``clipfields serve RUN_DIR``: answer queries about a trained run over HTTP (see
:mod:`clipfields.server`)."""

from __future__ import annotations

from clipfields import server
from clipfields.errors import ClipFieldsError
from clipfields.server import (
    DEFAULT_MAX_BODY_BYTES,
    DEFAULT_MAX_JSON_BYTES,
    DEFAULT_MAX_PIXELS,
    DEFAULT_MAX_QUEUED,
    DEFAULT_REQUEST_TIMEOUT_S,
    TOKEN_ENV,
)
from clipfields.viewer import DEFAULT_MAX_POINTS

HELP = "serve a trained run over HTTP (query, goto, segment, localize; web viewer at /viewer/)"


def add_arguments(p) -> None:
    """Arguments shared by ``serve`` and ``view``."""

    p.add_argument("run_dir", metavar="RUN_DIR", help="a run folder made by `clipfields train`")
    p.add_argument(
        "--host",
        default="127.0.0.1",
        help="address to bind (default 127.0.0.1, loopback only; give a token before exposing it)",
    )
    p.add_argument("--port", type=int, default=8000, help="TCP port (0: any free port)")
    p.add_argument(
        "--token",
        default=None,
        help=f"bearer token every endpoint but /health requires (default: ${TOKEN_ENV}, else none)",
    )
    p.add_argument(
        "--workers",
        type=int,
        default=None,
        help="threads for text queries, goals and viewer scores (default: number of cores, "
        "at most 8)",
    )
    p.add_argument(
        "--heavy-workers",
        type=int,
        default=None,
        help="threads for image requests (segment, segment/upload, localize), a separate pool "
        "so uploads never hold the query threads (default: half of --workers, at least 1)",
    )
    p.add_argument(
        "--max-queued",
        type=int,
        default=DEFAULT_MAX_QUEUED,
        help="requests that may wait for a thread of each pool (default %(default)d; with "
        "--batch-queries text queries wait in batches of up to 64, so 64 times as many of them); "
        "more get 429",
    )
    p.add_argument(
        "--batch-queries",
        action="store_true",
        help="answer concurrent text queries in batches (one pass over the store each; "
        "more queries/s under load)",
    )
    p.add_argument(
        "--max-body-mb",
        type=float,
        default=DEFAULT_MAX_BODY_BYTES / 2**20,
        help="largest upload body accepted, MiB (default %(default)g); larger get 413",
    )
    p.add_argument(
        "--max-json-mb",
        type=float,
        default=DEFAULT_MAX_JSON_BYTES / 2**20,
        help="largest JSON body accepted, MiB (default %(default)g); larger get 413",
    )
    p.add_argument(
        "--max-pixels",
        type=int,
        default=DEFAULT_MAX_PIXELS,
        help="most pixels of an uploaded or posted image/depth map (default %(default)d = "
        "2048x2048), checked on the image header before decoding; larger get 413",
    )
    p.add_argument(
        "--request-timeout",
        type=float,
        default=DEFAULT_REQUEST_TIMEOUT_S,
        help="seconds of work one request may take once a thread starts it (default "
        "%(default)g; 0: no limit); past it the request is abandoned with 503",
    )
    p.add_argument(
        "--max-viewer-points",
        type=int,
        default=DEFAULT_MAX_POINTS,
        help="cap on the points sent to the web viewer (default %(default)d)",
    )
    p.add_argument(
        "--log-level",
        default="info",
        choices=["critical", "error", "warning", "info", "debug"],
        help="uvicorn log level",
    )


def _check(args) -> None:

    if not 0 <= args.port <= 65535:
        raise ClipFieldsError(f"--port must be in 0..65535, got {args.port}")
    if args.workers is not None and not 1 <= args.workers <= 256:
        raise ClipFieldsError(f"--workers must be in 1..256, got {args.workers}")
    if args.heavy_workers is not None and not 1 <= args.heavy_workers <= 256:
        raise ClipFieldsError(f"--heavy-workers must be in 1..256, got {args.heavy_workers}")
    if not 0 <= args.max_queued <= 1 << 16:
        raise ClipFieldsError(f"--max-queued must be in 0..65536, got {args.max_queued}")
    for flag, v in (("--max-body-mb", args.max_body_mb), ("--max-json-mb", args.max_json_mb)):
        if not 0 < v <= 1 << 14:  # NaN fails too
            raise ClipFieldsError(f"{flag} must be in (0, 16384], got {v}")
    if not 1 <= args.max_pixels <= 1 << 30:
        raise ClipFieldsError(f"--max-pixels must be in 1..{1 << 30}, got {args.max_pixels}")
    if not 0 <= args.request_timeout <= 86400:
        raise ClipFieldsError(
            f"--request-timeout must be in [0, 86400] seconds, got {args.request_timeout}"
        )
    if args.max_viewer_points < 1:
        raise ClipFieldsError(f"--max-viewer-points must be >= 1, got {args.max_viewer_points}")


def start(args, announce) -> int:
    """Validate the arguments and serve until interrupted; ``announce(url)`` once listening."""

    _check(args)
    server.serve(  # looked up at call time (tests replace it)
        args.run_dir,
        host=args.host,
        port=args.port,
        token=args.token,
        workers=args.workers,
        max_body_bytes=int(args.max_body_mb * 2**20),
        max_json_bytes=int(args.max_json_mb * 2**20),
        max_pixels=args.max_pixels,
        heavy_workers=args.heavy_workers,
        max_queued=args.max_queued,
        batch_queries=args.batch_queries,
        request_timeout=args.request_timeout or None,
        max_viewer_points=args.max_viewer_points,
        log_level=args.log_level,
        announce=announce,
    )
    return 0


def run(args) -> int:
    """Serve ``args.run_dir``; prints the base URL (one line) once listening."""
    return start(args, lambda url: print(f"clipfields: serving on {url}", flush=True))
