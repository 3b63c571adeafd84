"""Authentication and body limits: the :class:`Guard` ASGI middleware (bearer token and body
size checked before a body is read; :data:`BodySizeLimit` is its old name), the paths it treats
as public, upload or heavy, and the FastAPI dependency :func:`require_token` that documents
the token in the OpenAPI schema."""

from __future__ import annotations

import hmac
import json
from typing import Annotated

import anyio
from fastapi import Depends, HTTPException, Request
from fastapi.security import HTTPAuthorizationCredentials, HTTPBearer

from clipfields.server._pools import _malloc_trim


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
UPLOAD_PATHS = frozenset({"/segment/upload", "/localize", "/observe"})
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
