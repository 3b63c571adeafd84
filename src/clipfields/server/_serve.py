"""Running the server: the bearer token from ``$CLIPFIELDS_TOKEN``, binding the socket,
:class:`ServerThread` (uvicorn in a background thread, for ``clipfields view``, the tests and the
load benchmark), loading a run folder and :func:`serve` (``clipfields serve``)."""

from __future__ import annotations

import functools
import os
import socket
import sys
import threading
import time
from collections.abc import Callable
from pathlib import Path

import clipfields
from clipfields.errors import ClipFieldsError
from clipfields.server._adapter import prepare_memory
from clipfields.server._app import create_app
from clipfields.server._limits import (
    DEFAULT_MAX_BODY_BYTES,
    LOOPBACK_HOSTS,
    TOKEN_ENV,
    ConnectionLimits,
)
from clipfields.server._pools import configure_torch_threads, default_workers
from clipfields.server._protocol import guarded_protocol
from clipfields.viewer import DEFAULT_MAX_POINTS

#: Open files kept free beside the connections (the run's files, libraries, threads' pipes).
FD_RESERVE = 256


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
    # Accepted connections inherit it: uvicorn writes a response's headers and body apart,
    # and with Nagle's algorithm the body then waits for the client's delayed ACK (~40 ms a
    # request on Linux loopback, for a client asking one question at a time).
    sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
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


def uvicorn_config(app, log_level: str, connections: ConnectionLimits | None = None):
    """The ``uvicorn.Config`` serving ``app``: the h11 protocol with ``connections``' read
    deadlines and cap (:func:`~clipfields.server._protocol.guarded_protocol`; default
    :class:`ConnectionLimits`)."""
    import uvicorn

    connections = (connections or ConnectionLimits()).check()
    return uvicorn.Config(app, log_level=log_level, lifespan="off",
                          http=guarded_protocol(connections),
                          timeout_keep_alive=connections.keep_alive_timeout)  # fmt: skip


def fit_open_files(connections: ConnectionLimits) -> ConnectionLimits:
    """Raise this process's soft open-file limit (``RLIMIT_NOFILE``) so that
    ``connections.max_connections`` sockets fit beside :data:`FD_RESERVE` other files, up to
    the hard limit; where even that is too small, the limits with ``max_connections`` lowered
    to fit (and a warning on stderr). Returns the limits to serve with."""
    import dataclasses

    try:
        import resource
    except ImportError:  # not POSIX
        return connections
    soft, hard = resource.getrlimit(resource.RLIMIT_NOFILE)
    want = connections.max_connections + FD_RESERVE
    if soft != resource.RLIM_INFINITY and soft < want:
        new = want if hard == resource.RLIM_INFINITY else min(want, hard)
        try:
            resource.setrlimit(resource.RLIMIT_NOFILE, (new, hard))
            soft = new
        except (ValueError, OSError):
            pass
    if soft != resource.RLIM_INFINITY and soft < want:
        fit = max(1, soft - FD_RESERVE)
        print(f"warning: the open-file limit is {soft}: serving at most {fit} connections "
              f"at once, not ConnectionLimits.max_connections = {connections.max_connections} "
              "(raise it with ulimit -n)", file=sys.stderr)  # fmt: skip
        return dataclasses.replace(connections, max_connections=fit)
    return connections


class ServerThread:
    """A uvicorn server on an already-bound socket, in a background thread.

    Used by ``clipfields view``, the tests and the load benchmark::

        with ServerThread(app, bind_socket("127.0.0.1", 0)) as srv:
            httpx.get(srv.url + "health")
    """

    def __init__(self, app, sock: socket.socket, log_level: str = "warning",
                 connections: ConnectionLimits | None = None):  # fmt: skip
        import uvicorn

        self.sock = sock
        self.url = url_of(sock)
        self.server = uvicorn.Server(uvicorn_config(app, log_level, connections))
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
    connections: ConnectionLimits | None = None,
    **limits,
) -> None:
    """Load ``run_dir`` once (:func:`prepare_memory`: encoders serialised and warmed) and serve
    it until interrupted (blocking).

    Binds the socket first (a busy port fails before the slow load); once the run is loaded,
    announces ``"http://host:port/"`` through ``announce`` (default: print to stdout), so
    ``port=0`` gives a free port that callers can read. ``limits``: the other keyword
    arguments of :func:`create_app` (``max_json_bytes``, ``max_pixels``, ``heavy_workers``,
    ``max_queued``, ``request_timeout``, ``queue_timeout``). ``connections``: each
    connection's read deadlines and the cap on open connections (default
    :class:`ConnectionLimits`; the open-file limit is raised to fit them,
    :func:`fit_open_files`).
    """
    token = resolve_token(token)
    connections = fit_open_files((connections or ConnectionLimits()).check())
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
            watch_folder=Path(run_dir),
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

    config = uvicorn_config(app, log_level, connections)
    try:
        uvicorn.Server(config).run(sockets=[sock])
    finally:
        sock.close()
