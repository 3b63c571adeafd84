"""The HTTP connection below the app: uvicorn's h11 protocol with the bounds of
:class:`~clipfields.server._limits.ConnectionLimits` (:func:`guarded_protocol`).

uvicorn 0.x has no deadline on a request's headers or body (its keep-alive timer runs only
between requests) and refuses requests over ``limit_concurrency`` with a warning logged for
each. This protocol adds, per connection:

- a **header deadline**: from the connection's start, or a kept-alive connection's next first
  byte, to the end of the request's headers (``header_timeout``); past it: 408, closed;
- a **body deadline**: from the end of the headers to the end of the body (``body_timeout``,
  the whole body); past it: 408 when nothing was answered yet (the app's ``receive`` then
  reports a disconnect), else the connection closed;
- a **cap**: a connection opened while ``max_connections`` are open answers its first request
  503 (JSON ``{detail}``, ``Retry-After: 1``) and is closed, without reaching the app, so the
  connections already open keep being served;
- refusals and timeouts **logged as counts**, at most one line per 10 s of each kind
  (``clipfields.server`` logger), never a line per connection.
"""

from __future__ import annotations

import json
import time

import h11
from uvicorn.protocols.http.h11_impl import H11Protocol

from clipfields.server._limits import ConnectionLimits
from clipfields.server._pools import log

#: Seconds between two log lines of the same kind (refusals, header / body timeouts).
LOG_EVERY_S = 10.0


def _raw_response(status: int, reason: str, detail: str, extra: str = "") -> bytes:
    body = json.dumps({"detail": detail}).encode()
    head = (f"HTTP/1.1 {status} {reason}\r\ncontent-type: application/json\r\n"
            f"content-length: {len(body)}\r\nconnection: close\r\n{extra}\r\n")  # fmt: skip
    return head.encode("latin-1") + body


class _Counter:
    """Events of one kind, logged as a count at most every :data:`LOG_EVERY_S` seconds."""

    def __init__(self, what: str):
        self.what = what
        self.total = 0
        self._unlogged = 0
        self._last = -float("inf")

    def add(self) -> None:
        self.total += 1
        self._unlogged += 1
        now = time.monotonic()
        if now - self._last >= LOG_EVERY_S:
            log.warning("%d %s (%d since the server started)", self._unlogged, self.what,
                        self.total)  # fmt: skip
            self._unlogged, self._last = 0, now


class _GuardedH11Protocol(H11Protocol):
    """:class:`H11Protocol` with read deadlines and a connection cap (``LIMITS``; see the
    module docstring). Subclassed with its limits by :func:`guarded_protocol`."""

    LIMITS: ConnectionLimits = ConnectionLimits()
    COUNTS: dict[str, _Counter] = {}

    def __init__(self, *args, **kwargs):
        super().__init__(*args, **kwargs)
        self.timeout_keep_alive = self.LIMITS.keep_alive_timeout
        self._deadline = None  # (kind, TimerHandle) of the running read deadline
        self._over_cap = False
        inner = self.app

        async def app(scope, receive, send):
            if self._over_cap:
                return await self._refuse(send)
            return await inner(scope, receive, send)

        self.app = app

    # ---------------------------------------------------------------- the cap

    def connection_made(self, transport) -> None:
        super().connection_made(transport)
        self._over_cap = len(self.connections) > self.LIMITS.max_connections
        self._arm("header")

    async def _refuse(self, send) -> None:
        self.COUNTS["refused"].add()
        n = self.LIMITS.max_connections
        body = json.dumps({"detail": f"server busy: {n} connections are open (the server's "
                                     "max_connections); retry later"}).encode()  # fmt: skip
        await send({"type": "http.response.start", "status": 503, "headers": [
            (b"content-type", b"application/json"), (b"content-length", str(len(body)).encode()),
            (b"retry-after", b"1"), (b"connection", b"close")]})  # fmt: skip
        await send({"type": "http.response.body", "body": body})

    # ---------------------------------------------------------------- the deadlines

    def _arm(self, kind: str) -> None:
        if self._deadline is not None:
            if self._deadline[0] == kind:
                return
            self._deadline[1].cancel()
        seconds = self.LIMITS.header_timeout if kind == "header" else self.LIMITS.body_timeout
        self._deadline = (kind, self.loop.call_later(seconds, self._expired, kind))

    def _disarm(self) -> None:
        if self._deadline is not None:
            self._deadline[1].cancel()
            self._deadline = None

    def _follow(self) -> None:
        """Set the deadline from where the request stands (h11's state of the client)."""
        state = self.conn.their_state
        if state is h11.IDLE:
            self._arm("header")
        elif state is h11.SEND_BODY:
            self._arm("body")
        else:
            self._disarm()

    def data_received(self, data: bytes) -> None:
        super().data_received(data)
        if not self.transport.is_closing():
            self._follow()

    def on_response_complete(self) -> None:
        super().on_response_complete()
        # the next request's header deadline starts at its first byte (the keep-alive timer
        # runs until then); a body still unread keeps its deadline
        if self.conn.their_state is h11.IDLE:
            self._disarm()
        elif not self.transport.is_closing():
            self._follow()

    def connection_lost(self, exc) -> None:
        self._disarm()
        super().connection_lost(exc)

    def _expired(self, kind: str) -> None:
        self._deadline = None
        if self.transport.is_closing():
            return
        limit = self.LIMITS.header_timeout if kind == "header" else self.LIMITS.body_timeout
        self.COUNTS[kind].add()
        cycle = self.cycle if kind == "body" else None
        if kind == "header" or (cycle is not None and not cycle.response_started):
            part = "headers" if kind == "header" else "body"
            field = f"{kind}_timeout"
            self.transport.write(_raw_response(
                408, "Request Timeout",
                f"the request's {part} did not arrive within {limit:g} s (the server's {field})",
            ))  # fmt: skip
        if cycle is not None:  # the app's receive() now reports a disconnect
            cycle.disconnected = True
            cycle.message_event.set()
        self.transport.close()


def guarded_protocol(limits: ConnectionLimits) -> type[H11Protocol]:
    """An h11 protocol class for ``uvicorn.Config(http=...)`` enforcing ``limits``."""
    limits.check()
    counts = {
        "refused": _Counter(f"connections refused with 503: over the limit of "
                            f"{limits.max_connections} open (max_connections)"),
        "header": _Counter(f"connections closed: headers not received within "
                           f"{limits.header_timeout:g} s (header_timeout)"),
        "body": _Counter(f"connections closed: body not received within "
                         f"{limits.body_timeout:g} s (body_timeout)"),
    }  # fmt: skip
    return type("GuardedH11Protocol", (_GuardedH11Protocol,), {"LIMITS": limits,
                                                               "COUNTS": counts})  # fmt: skip
