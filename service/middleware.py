"""ASGI middlewares: request id + access log + HTTP metrics, and the request-body size limit.

Both are plain ASGI (no ``BaseHTTPMiddleware``) so bodies stream through untouched. The body limit counts the
bytes actually received, so a chunked upload without Content-Length is cut off as soon as it passes the limit, and
bounds the time the rest of a body may take once the route starts reading it: a route reads its body after it has
taken a place in the inference queue, so a client that stops sending would otherwise hold that place for good.
"""

from __future__ import annotations

import asyncio
import logging
import re
import time
import uuid
from collections.abc import MutableMapping
from typing import Any

from starlette.routing import Match
from starlette.types import ASGIApp, Message, Receive, Scope, Send

from service.errors import BodyTimeout, BodyTooLarge, NotReady, UnsupportedMediaType, internal_error, response_for
from service.logs import request_id
from service.metrics import Metrics

log = logging.getLogger("service.access")
_VALID_ID = re.compile(r"[A-Za-z0-9._:\-]{1,128}")


class BodyLimitMiddleware:
    """413 past ``max_body_bytes``; 408 when the body is not complete ``body_timeout_s`` after the first read; 415
    for a compressed body (``Content-Encoding`` other than identity), which no route decodes (its gzip bytes were
    read as JSON, or as float32 points)."""

    def __init__(self, app: ASGIApp, max_body_bytes: int, body_timeout_s: float) -> None:
        self.app = app
        self.max_body_bytes = max_body_bytes
        self.body_timeout_s = body_timeout_s

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        limit = self.max_body_bytes
        headers = dict(scope.get("headers") or [])
        coding = headers.get(b"content-encoding", b"identity").decode("latin-1").strip().lower()
        if coding not in ("", "identity"):
            refused = UnsupportedMediaType(f"Content-Encoding: {coding[:40]} is not decoded here; send the body "
                                           "uncompressed (identity)")
            await response_for(refused, scope.get("path", ""))(scope, receive, send)
            return
        declared = headers.get(b"content-length")
        if declared is not None and declared.isdigit() and int(declared) > limit:
            # Connection: close, as for the 408: else uvicorn keeps reading (and discarding) the whole upload
            exc = BodyTooLarge(f"body: Content-Length {int(declared)} is over the {limit}-byte limit",
                               headers={"Connection": "close"})
            await response_for(exc, scope.get("path", ""))(scope, receive, send)
            return
        received = 0
        deadline: float | None = None  # set at the route's first read
        complete = False

        async def limited() -> Message:
            nonlocal received, deadline, complete
            if complete:  # after the body only http.disconnect comes, whenever the client leaves
                return await receive()
            if deadline is None:
                deadline = asyncio.get_running_loop().time() + self.body_timeout_s
            try:
                async with asyncio.timeout_at(deadline):
                    message = await receive()
            except TimeoutError:
                raise BodyTimeout(f"body: {received} bytes arrived, and not the rest within the "
                                  f"{self.body_timeout_s:g} s limit; send the whole body without pausing",
                                  headers={"Connection": "close"}) from None
            if message["type"] == "http.request":
                received += len(message.get("body", b""))
                if received > limit:
                    raise BodyTooLarge(f"body: more than the {limit}-byte limit was sent",
                                       headers={"Connection": "close"})
                complete = not message.get("more_body", False)
            return message

        await self.app(scope, limited, send)


class RequestContextMiddleware:
    """Request id (``X-Request-ID`` in, or a new one; echoed back), one JSON access-log line, HTTP metrics."""

    def __init__(self, app: ASGIApp, metrics: Metrics, retry_after_s: int = 1) -> None:
        self.app = app
        self.metrics = metrics
        self.retry_after = str(retry_after_s)  # PCS_RETRY_AFTER_S, as every other not_ready answer says

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        incoming = dict(scope.get("headers") or []).get(b"x-request-id", b"").decode("latin-1")
        # fullmatch: ``$`` of ``match`` also matches before a final newline, so ``abc\n`` was taken and echoed,
        # a line break, into the answer's header
        rid = incoming if _VALID_ID.fullmatch(incoming) else uuid.uuid4().hex
        token = request_id.set(rid)
        status = 500
        t0 = time.perf_counter()

        started = False

        async def send_with_id(message: Message) -> None:
            nonlocal status, started
            if message["type"] == "http.response.start":
                status, started = message["status"], True
                message["headers"] = [*message.get("headers", []), (b"x-request-id", rid.encode("latin-1"))]
            await send(message)

        self.metrics.http_in_flight.inc()
        try:
            try:
                await self.app(scope, receive, send_with_id)
            except Exception as exc:  # no handler knew it: the 500 is answered here, inside the request's
                if started:  # context, so it carries the request id and so does the traceback's log record
                    raise
                await internal_error(exc, scope.get("path", ""))(scope, receive, send_with_id)
            except asyncio.CancelledError:  # only the server cancels a request's task: uvicorn, when its
                if not started:  # graceful-shutdown timeout runs out. Its own answer would be a plain-text 500
                    gone = NotReady("the server shut down before this request finished; send it again",
                                    headers={"Connection": "close", "Retry-After": self.retry_after})
                    await response_for(gone, scope.get("path", ""))(scope, receive, send_with_id)
                raise
        finally:
            elapsed = time.perf_counter() - t0
            self.metrics.http_in_flight.dec()
            route = _route_of(scope)
            method = scope["method"] if scope["method"] in _METHODS else "other"  # a few label values only
            self.metrics.requests.labels(route, method, str(status)).inc()
            self.metrics.latency.labels(route).observe(elapsed)
            if route != "/metrics" and not route.startswith(("/v2/health", "/healthz", "/readyz")):
                log.info("request", extra={"method": scope["method"], "path": scope["path"], "route": route,
                                           "status": status, "duration_ms": round(elapsed * 1e3, 2),
                                           "client": (scope.get("client") or ("", 0))[0]})
            request_id.reset(token)


_METHODS = frozenset({"GET", "HEAD", "POST", "PUT", "PATCH", "DELETE", "OPTIONS", "TRACE", "CONNECT"})


def _route_of(scope: MutableMapping[str, Any]) -> str:
    """The route template (``/v2/models/{name}``), never the raw path, so metric labels stay few. A request
    answered before routing (the body limit's 413) and the plain Starlette routes (``/docs``) leave no route in
    the scope: the app's routes are matched against the path for them."""
    route = scope.get("route")
    if route is None:
        app = scope.get("app")
        for candidate in getattr(getattr(app, "router", None), "routes", ()):
            if candidate.matches(scope)[0] != Match.NONE:  # PARTIAL: the path, with another method
                route = candidate
                break
    path = getattr(route, "path_format", None) or getattr(route, "path", None)
    return path if isinstance(path, str) else "unmatched"
