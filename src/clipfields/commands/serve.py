"""``clipfields serve RUN_DIR``: answer queries about a trained run over HTTP (see
:mod:`clipfields.server`)."""

from __future__ import annotations

HELP = "serve a trained run over HTTP (query, goto, segment, localize; web viewer at /viewer/)"


def add_arguments(p) -> None:
    """Arguments shared by ``serve`` and ``view``."""
    from clipfields.server import DEFAULT_MAX_BODY_BYTES, TOKEN_ENV
    from clipfields.viewer import DEFAULT_MAX_POINTS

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
        help="threads doing CPU work concurrently (default: number of cores, at most 8)",
    )
    p.add_argument(
        "--max-body-mb",
        type=float,
        default=DEFAULT_MAX_BODY_BYTES / 2**20,
        help="largest request body accepted, MiB (default %(default)g); larger get 413",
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
    from clipfields.errors import ClipFieldsError

    if not 0 <= args.port <= 65535:
        raise ClipFieldsError(f"--port must be in 0..65535, got {args.port}")
    if args.workers is not None and not 1 <= args.workers <= 256:
        raise ClipFieldsError(f"--workers must be in 1..256, got {args.workers}")
    if not args.max_body_mb > 0:
        raise ClipFieldsError(f"--max-body-mb must be positive, got {args.max_body_mb}")
    if args.max_viewer_points < 1:
        raise ClipFieldsError(f"--max-viewer-points must be >= 1, got {args.max_viewer_points}")


def start(args, announce) -> int:
    """Validate the arguments and serve until interrupted; ``announce(url)`` once listening."""
    from clipfields.server import serve

    _check(args)
    serve(
        args.run_dir,
        host=args.host,
        port=args.port,
        token=args.token,
        workers=args.workers,
        max_body_bytes=int(args.max_body_mb * 2**20),
        max_viewer_points=args.max_viewer_points,
        log_level=args.log_level,
        announce=announce,
    )
    return 0


def run(args) -> int:
    """Serve ``args.run_dir``; prints the base URL (one line) once listening."""
    return start(args, lambda url: print(f"clipfields: serving on {url}", flush=True))
