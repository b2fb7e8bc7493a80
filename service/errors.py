"""Domain exceptions of the service and their HTTP mapping, in this one place.

Every error answer has the shape ``{"error": {"code": "...", "message": "..."}}`` (the Open Inference Protocol's
routes: ``{"error": "...", "code": "..."}``, the protocol's own shape). Routers, codecs and the runtime
raise the exceptions below (or ``ValueError`` from ``model_core``, which means invalid input); ``install`` registers
the handlers that turn them, pydantic validation errors and Starlette's own HTTP errors into that shape.
"""

from __future__ import annotations

import logging
import re
from collections.abc import Mapping, Sequence
from http import HTTPStatus
from typing import Any

from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse
from pydantic import BaseModel, ValidationError
from starlette.exceptions import HTTPException as StarletteHTTPException
from starlette.requests import ClientDisconnect

log = logging.getLogger("service.errors")


class ServiceError(Exception):
    """Base of the service's domain errors; ``headers`` go out with the answer."""

    def __init__(self, message: str, headers: dict[str, str] | None = None) -> None:
        super().__init__(message)
        self.message = message
        self.headers = headers or {}


class MalformedInput(ServiceError):
    """The body or an uploaded file cannot be decoded at all (bad JSON, truncated binary, not a PLY)."""


class Unauthorized(ServiceError):
    """An API key is configured and the request has a wrong one or none."""


class NotFound(ServiceError):
    """An unknown model name."""


class NotAcceptable(ServiceError):
    """No answer format the client accepts."""


class BodyTooLarge(ServiceError):
    """The request body is over ``max_body_bytes``."""


class BodyTimeout(ServiceError):
    """The request body did not arrive in full within ``body_timeout_s`` (a stalled or too slow upload)."""


class TooManyPoints(ServiceError):
    """A cloud has more than ``max_points`` points."""


class UnsupportedMediaType(ServiceError):
    """The Content-Type (or an uploaded file's extension) is not one the route reads."""


class InvalidInput(ServiceError):
    """Decoded fine but not acceptable: empty cloud, NaN/Inf, wrong shape, bad box, bad option."""


class Overloaded(ServiceError):
    """The in-app queue is full."""


class NotReady(ServiceError):
    """The models are not loaded (start-up or shutdown)."""


class InferenceTimeout(ServiceError):
    """The per-request deadline passed."""


class ClientGone(ServiceError):
    """The client closed the connection while its request waited for, or ran on, the queue."""


# The mapping: exception class -> (HTTP status, error code). Subclasses are looked up along the MRO.
STATUS: dict[type[Exception], tuple[int, str]] = {
    MalformedInput: (400, "malformed_input"),
    Unauthorized: (401, "unauthorized"),
    NotFound: (404, "not_found"),
    NotAcceptable: (406, "not_acceptable"),
    BodyTimeout: (408, "body_timeout"),
    BodyTooLarge: (413, "body_too_large"),
    TooManyPoints: (413, "too_many_points"),
    UnsupportedMediaType: (415, "unsupported_media_type"),
    InvalidInput: (422, "invalid_input"),
    ValueError: (422, "invalid_input"),  # model_core validates its arguments with ValueError
    Overloaded: (503, "overloaded"),
    NotReady: (503, "not_ready"),
    InferenceTimeout: (504, "timeout"),
    ClientGone: (499, "client_closed_request"),  # nginx's code, as for a body cut off (CLIENT_CLOSED below)
}


def brief(value: object, limit: int = 80) -> str:
    """``repr(value)`` cut to ``limit`` characters: what error messages echo of the client's input, so that a
    20 MiB model name or field name does not come back as a 20 MiB error."""
    try:
        text = repr(value)
    except RecursionError:  # a JSON value nested ~1000 deep (the parser took it; repr cannot)
        return f"<a {type(value).__name__} nested too deeply to show>"
    return text if len(text) <= limit else f"{text[:limit]}... ({len(text)} characters)"


class ErrorBody(BaseModel):
    code: str
    message: str


class ErrorResponse(BaseModel):
    """The one error shape of the service."""

    error: ErrorBody


class ProtocolErrorResponse(BaseModel):
    """The error shape of the Open Inference Protocol's routes: the protocol's ``{"error": "<message>"}`` and the
    service's error code."""

    error: str
    code: str


# The Open Inference Protocol's own per-model routes (infer, ready, model metadata) answer errors in its shape,
# ``{"error": "<message>"}``, which Triton and KServe clients read (tritonclient fails on an object there), with the
# same ``code`` beside it; every other route, ``/v2/health`` and the ``/v2/models`` list included, answers the
# service's shape.
_OIP_ROUTE = re.compile(r"/v2/models/[^/]*(/versions/[^/]*)?(/infer|/ready)?$")  # after any root_path prefix


def error_response(status: int, code: str, message: str, headers: dict[str, str] | None = None,
                   path: str = "") -> JSONResponse:
    """The error answer; ``path`` (the request's) picks the Open Inference Protocol's shape on its routes."""
    body: dict[str, Any] = ({"error": message, "code": code} if _OIP_ROUTE.search(path)
                            else {"error": {"code": code, "message": message}})
    return JSONResponse(body, status_code=status, headers=headers)


def status_of(exc: BaseException) -> tuple[int, str]:
    for cls in type(exc).__mro__:
        if cls in STATUS:
            return STATUS[cls]
    return 500, "internal"


def response_for(exc: Exception, path: str = "") -> JSONResponse:
    """The error answer for a domain exception (also used by the ASGI middlewares, outside the handlers) to a
    request for ``path``."""
    status, code = status_of(exc)
    headers = exc.headers if isinstance(exc, ServiceError) else None
    message = exc.message if isinstance(exc, ServiceError) else str(exc)
    return error_response(status, code, message, headers, path)


def validation_message(errors: Sequence[Mapping[str, Any]], prefix: str = "", limit: int = 3) -> str:
    """``'prefix.loc: msg; ...'`` for pydantic's ``errors`` (each location part cut to 80 characters: field names
    come from the client)."""
    parts = []
    for err in errors[:limit]:
        loc = ".".join(str(p)[:80] for p in err.get("loc", ()) if p != "body")
        where = ".".join(x for x in (prefix, loc) if x) or "body"
        parts.append(f"{where}: {err.get('msg', 'invalid')}")
    more = len(errors) - limit
    return "; ".join(parts) + (f" (and {more} more)" if more > 0 else "")


async def _on_service_error(request: Request, exc: Exception) -> JSONResponse:
    return response_for(exc, request.url.path)


async def _on_request_validation(request: Request, exc: Exception) -> JSONResponse:
    assert isinstance(exc, RequestValidationError | ValidationError)
    errors = list(exc.errors())
    if any(e.get("type") == "json_invalid" for e in errors):
        return error_response(400, "malformed_input", "body: " + validation_message(errors), path=request.url.path)
    return error_response(422, "invalid_input", validation_message(errors), path=request.url.path)


async def _on_http_error(request: Request, exc: Exception) -> JSONResponse:
    assert isinstance(exc, StarletteHTTPException)
    code = HTTPStatus(exc.status_code).phrase.lower().replace(" ", "_").replace("-", "_")
    return error_response(exc.status_code, code, str(exc.detail), dict(exc.headers or {}), request.url.path)


# nginx's code for a request whose client closed the connection before the answer: no client reads it, but the
# access log and the metrics count it as the client's doing, not as a server error
CLIENT_CLOSED = 499


async def _on_client_disconnect(request: Request, exc: Exception) -> JSONResponse:
    log.info("client disconnected before its request body arrived in full")
    return error_response(CLIENT_CLOSED, "client_closed_request", "the client closed the connection",
                          path=request.url.path)


def internal_error(exc: BaseException, path: str) -> JSONResponse:
    """The 500 for an exception no handler knows, its traceback logged (call it inside the request's context,
    so that the log record has the request id)."""
    log.error("unhandled error", exc_info=exc, extra={"error_type": type(exc).__name__})
    return error_response(500, "internal", "internal server error", path=path)


async def _on_unexpected(request: Request, exc: Exception) -> JSONResponse:
    # reached only without RequestContextMiddleware, which answers these itself (with the request id)
    return internal_error(exc, request.url.path)


def install(app: FastAPI) -> None:
    """Register every handler on ``app``."""
    app.add_exception_handler(ServiceError, _on_service_error)
    app.add_exception_handler(ValueError, _on_service_error)
    app.add_exception_handler(RequestValidationError, _on_request_validation)
    app.add_exception_handler(ValidationError, _on_request_validation)
    app.add_exception_handler(StarletteHTTPException, _on_http_error)
    app.add_exception_handler(ClientDisconnect, _on_client_disconnect)
    app.add_exception_handler(Exception, _on_unexpected)


# The errors every route that reads a point-cloud body can answer with (the body limits apply to all of them)
BODY_ROUTE_ERRORS = (400, 401, 406, 408, 413, 415, 422, 503, 504)


# For the OpenAPI ``responses=`` of the routes.
def responses(*statuses: int, model: type[BaseModel] = ErrorResponse) -> dict[int | str, dict[str, Any]]:
    descriptions = {s: c for s, c in STATUS.values()}
    return {s: {"model": model, "description": descriptions.get(s, HTTPStatus(s).phrase)} for s in statuses}
