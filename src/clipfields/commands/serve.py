"""``clipfields serve RUN_DIR``: answer queries about a trained run over HTTP (see
:mod:`clipfields.server`)."""

from __future__ import annotations

import argparse

from clipfields import server
from clipfields.commands import _flags
from clipfields.server._config import ServerConfig

HELP = "serve a trained run over HTTP (query, goto, segment, localize; web viewer at /viewer/)"


def _options(p) -> dict[str, str]:
    """A flag for each :class:`~clipfields.server._config.ServerConfig` field; their
    :func:`clipfields.cli.translate` table."""
    return _flags.add_config_flags(
        p,
        ServerConfig,
        metavar={"max_body_mb": "MB", "max_json_mb": "MB", "request_timeout": "S"},
        # the port's default is the command's (serve 8000, view 8080): none shown
        help={"port": "TCP port (0: any free port)"},
    )


#: The library's names for what the options set (:func:`clipfields.cli.translate`).
FLAGS = _options(argparse.ArgumentParser(add_help=False))


def add_arguments(p) -> None:
    """Arguments shared by ``serve`` and ``view``."""

    p.add_argument("run_dir", metavar="RUN_DIR", help="a run folder made by `clipfields train`")
    _options(p)


def config_from_args(args) -> ServerConfig:
    """The :class:`~clipfields.server._config.ServerConfig` of the parsed options, checked."""
    cfg = _flags.config_from_args(ServerConfig, args)
    cfg.check()
    return cfg


def start(args, announce) -> int:
    """Validate the arguments and serve until interrupted; ``announce(url)`` once listening."""

    cfg = config_from_args(args)
    server.serve(  # looked up at call time (tests replace it)
        args.run_dir, **cfg.serve_kwargs(), announce=announce
    )
    return 0


def run(args) -> int:
    """Serve ``args.run_dir``; prints the base URL (one line) once listening."""
    return start(args, lambda url: print(f"clipfields: serving on {url}", flush=True))
