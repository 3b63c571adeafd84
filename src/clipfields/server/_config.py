"""``ServerConfig``: the options of a query server (:func:`clipfields.server.serve`) in one
place, with their defaults and checks (issue 26): what ``clipfields serve`` and
``clipfields view`` take."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

from clipfields.errors import ClipFieldsError
from clipfields.server._limits import (
    DEFAULT_MAX_BODY_BYTES,
    DEFAULT_MAX_JSON_BYTES,
    DEFAULT_MAX_PIXELS,
    DEFAULT_MAX_QUEUED,
    DEFAULT_QUEUE_TIMEOUT_S,
    DEFAULT_REQUEST_TIMEOUT_S,
    ConnectionLimits,
)
from clipfields.viewer import DEFAULT_MAX_POINTS

_MIB = 2**20


@dataclass
class ServerConfig:
    """How a run is served over HTTP (:func:`clipfields.server.serve`).

    Attributes:
        host: address to bind (127.0.0.1: loopback only; set a token before exposing it).
        port: TCP port (0: any free port).
        token: bearer token every endpoint but /health requires (default: the
            ``CLIPFIELDS_TOKEN`` environment variable, else none).
        workers: threads for text queries, goals and viewer scores (default: number of cores,
            at most 8).
        heavy_workers: threads for image requests (segment, segment/upload, localize), a
            separate pool so uploads never hold the query threads (default: half of
            ``workers``, at least 1).
        max_queued: requests that may wait for a thread of each pool; more get 429 (with
            ``batch_queries`` text queries wait in batches of up to 64, so 64 times as many of
            them).
        batch_queries: answer concurrent text queries in batches (one pass over the store
            each; more queries/s under load).
        max_body_mb: largest upload body accepted, MiB; larger get 413.
        max_json_mb: largest JSON body accepted, MiB; larger get 413.
        max_pixels: most pixels of an uploaded or posted image or depth map (default
            4194304 = 2048x2048), checked on the image header before decoding; larger get 413.
        request_timeout: seconds of work one request may take once a thread starts it (0: no
            limit); past it the request is abandoned with 503.
        max_viewer_points: cap on the points sent to the web viewer.
        log_level: uvicorn's log level.
        queue_timeout: seconds a request may wait for a thread of its pool (0: no limit);
            past it 503 with Retry-After.
        header_timeout: seconds a connection may take to send a request's headers; past it
            408 and the connection closed.
        body_timeout: seconds a request's whole body may take to arrive after its headers;
            past it 408 and the connection closed.
        keep_alive_timeout: seconds an idle kept-alive connection stays open.
        max_connections: open connections served at once; a new one over it gets 503 (the
            open-file limit is raised to fit them).
    """

    host: str = "127.0.0.1"
    port: int = 8000
    token: str | None = None
    workers: int | None = None
    heavy_workers: int | None = None
    max_queued: int = DEFAULT_MAX_QUEUED
    batch_queries: bool = False
    max_body_mb: float = DEFAULT_MAX_BODY_BYTES / _MIB
    max_json_mb: float = DEFAULT_MAX_JSON_BYTES / _MIB
    max_pixels: int = DEFAULT_MAX_PIXELS
    request_timeout: float = DEFAULT_REQUEST_TIMEOUT_S
    max_viewer_points: int = DEFAULT_MAX_POINTS
    log_level: Literal["critical", "error", "warning", "info", "debug"] = "info"
    queue_timeout: float = DEFAULT_QUEUE_TIMEOUT_S
    header_timeout: float = ConnectionLimits.header_timeout
    body_timeout: float = ConnectionLimits.body_timeout
    keep_alive_timeout: float = ConnectionLimits.keep_alive_timeout
    max_connections: int = ConnectionLimits.max_connections

    def connections(self) -> ConnectionLimits:
        """The :class:`~clipfields.server._limits.ConnectionLimits` these options set."""
        return ConnectionLimits(self.header_timeout, self.body_timeout,
                                self.keep_alive_timeout, self.max_connections)  # fmt: skip

    def check(self) -> None:
        """One :class:`~clipfields.errors.ClipFieldsError` naming the field of a value out of
        range, before anything is loaded or bound."""
        if not 0 <= self.port <= 65535:
            raise ClipFieldsError(f"ServerConfig.port must be in 0..65535, got {self.port}")
        for name in ("workers", "heavy_workers"):
            v = getattr(self, name)
            if v is not None and not 1 <= v <= 256:
                raise ClipFieldsError(f"ServerConfig.{name} must be in 1..256, got {v}")
        if not 0 <= self.max_queued <= 1 << 16:
            raise ClipFieldsError(
                f"ServerConfig.max_queued must be in 0..65536, got {self.max_queued}"
            )
        for name in ("max_body_mb", "max_json_mb"):
            v = getattr(self, name)
            if not 0 < v <= 1 << 14:  # NaN fails too
                raise ClipFieldsError(f"ServerConfig.{name} must be in (0, 16384], got {v}")
        if not 1 <= self.max_pixels <= 1 << 30:
            raise ClipFieldsError(
                f"ServerConfig.max_pixels must be in 1..{1 << 30}, got {self.max_pixels}"
            )
        if not 0 <= self.request_timeout <= 86400:
            raise ClipFieldsError(
                "ServerConfig.request_timeout must be in [0, 86400] seconds, got "
                f"{self.request_timeout}"
            )
        if not 0 <= self.queue_timeout <= 86400:
            raise ClipFieldsError(
                "ServerConfig.queue_timeout must be in [0, 86400] seconds, got "
                f"{self.queue_timeout}"
            )
        try:
            self.connections().check()
        except ClipFieldsError as e:
            raise ClipFieldsError(str(e).replace("ConnectionLimits.", "ServerConfig.")) from None
        if self.max_viewer_points < 1:
            raise ClipFieldsError(
                f"ServerConfig.max_viewer_points must be >= 1, got {self.max_viewer_points}"
            )

    def serve_kwargs(self) -> dict:
        """The keyword arguments of :func:`clipfields.server.serve` these options set (sizes
        in bytes; ``request_timeout`` None for no limit)."""
        return {
            "host": self.host,
            "port": self.port,
            "token": self.token,
            "workers": self.workers,
            "max_body_bytes": int(self.max_body_mb * _MIB),
            "max_json_bytes": int(self.max_json_mb * _MIB),
            "max_pixels": self.max_pixels,
            "heavy_workers": self.heavy_workers,
            "max_queued": self.max_queued,
            "batch_queries": self.batch_queries,
            "request_timeout": self.request_timeout or None,
            "max_viewer_points": self.max_viewer_points,
            "log_level": self.log_level,
            "queue_timeout": self.queue_timeout or None,
            "connections": self.connections(),
        }
