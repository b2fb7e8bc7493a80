"""Dependencies of the routers, as ``Annotated`` aliases; all ``async``: they only read the request, and FastAPI
runs a plain ``def`` dependency in its thread pool, a hop per dependency per request."""

from __future__ import annotations

import hmac
import re
import types
from collections import Counter
from collections.abc import Awaitable, Callable
from typing import Annotated, Any, Union, get_args, get_origin

from fastapi import Depends, Header, Query, Request
from fastapi.dependencies.utils import get_flat_dependant

from service.codecs import ANSWER_TYPES, JSON, PLY, negotiate
from service.errors import InvalidInput, NotReady, Unauthorized, brief
from service.runtime import Runtime
from service.settings import Settings


async def get_settings(request: Request) -> Settings:
    return request.app.state.settings


async def get_runtime(request: Request) -> Runtime:
    runtime: Runtime | None = getattr(request.app.state, "runtime", None)
    if runtime is None:  # the Retry-After of PCS_RETRY_AFTER_S, as once loaded (it said 1 whatever the setting)
        retry = str(request.app.state.settings.retry_after_s)
        raise NotReady("models are not loaded yet (or the server is shutting down)", headers={"Retry-After": retry})
    runtime.check_ready()
    return runtime


SettingsDep = Annotated[Settings, Depends(get_settings)]
RuntimeDep = Annotated[Runtime, Depends(get_runtime)]


async def require_api_key(
    settings: SettingsDep,
    x_api_key: Annotated[str | None, Header(description="the API key, when the server has one")] = None,
    authorization: Annotated[str | None, Header(description="or `Bearer <key>`")] = None,
) -> None:
    """401 unless the configured key comes as ``X-API-Key`` or ``Authorization: Bearer``; no-op without a key."""
    if settings.api_key is None:
        return
    expected = settings.api_key.get_secret_value().encode()
    given = x_api_key
    if given is None and authorization and authorization.lower().startswith("bearer "):
        given = authorization[7:].strip()
    if given is None or not hmac.compare_digest(given.encode(), expected):
        raise Unauthorized("api key: missing or wrong (send it as X-API-Key or Authorization: Bearer)",
                           headers={"WWW-Authenticate": "Bearer"})


ApiKey = Depends(require_api_key)


# a plain decimal number in a query string; pydantic's lax parsing of a string would also take "1_000" (1000),
# "0_5" (5), "+64" and " 64"
_PLAIN_NUMBER = re.compile(r"-?[0-9]+(\.[0-9]+)?([eE][+-]?[0-9]+)?")


def _is_numeric(annotation: Any) -> bool:
    """int or float, alone or in an optional (``int | None``); bool is not a number here."""
    if get_origin(annotation) in (Union, types.UnionType):
        return any(_is_numeric(a) for a in get_args(annotation) if a is not type(None))
    return annotation in (int, float)


async def known_query_only(request: Request) -> None:
    """422 for a query parameter the route does not take: a typo (``?num_point=``) would otherwise be ignored; for
    one given twice (``?num_points=8&num_points=9`` would be read as 9), as for a form field; and for a number
    not written as a plain decimal number (``?score_threshold=0_5`` was read as 5)."""
    route = request.scope.get("route")
    params = get_flat_dependant(route.dependant).query_params if route is not None else []
    known = {p.alias for p in params}
    unknown = sorted(set(request.query_params) - known)
    if unknown:
        raise InvalidInput(f"query string: unknown parameter(s) {unknown}; this route takes {sorted(known)}")
    counts = Counter(key for key, _ in request.query_params.multi_items())  # one pass: a long query costs O(n)
    twice = sorted(key for key, n in counts.items() if n > 1)
    if twice:
        raise InvalidInput(f"query string: parameter(s) {twice} given more than once; expected each at most once")
    for p in params:
        value = request.query_params.get(p.alias)
        if value is not None and _is_numeric(p.field_info.annotation) and not _PLAIN_NUMBER.fullmatch(value):
            raise InvalidInput(f"query.{p.alias}: expected a plain decimal number (digits, an optional fraction "
                               f"and exponent; no spaces, '+' or '_'), got {brief(value)}")


KnownQuery = Depends(known_query_only)


def accepting(*offered: str) -> Callable[[str | None], Awaitable[str]]:
    """A dependency that negotiates ``Accept`` among ``offered`` (406 otherwise)."""

    async def negotiated(accept: Annotated[str | None, Header()] = None) -> str:
        return negotiate(accept, offered)

    return negotiated


AnswerType = Annotated[str, Depends(accepting(*ANSWER_TYPES))]
JsonOnly = Annotated[str, Depends(accepting(JSON))]
JsonOrPly = Annotated[str, Depends(accepting(JSON, PLY))]

BoxQuery = Annotated[str | None, Query(
    description="for non-JSON bodies: the box as `cx,cy,cz,l,w,h,yaw` (sensor frame, geometric centre)",
    examples=["10.5,3.0,-0.8,4.2,1.8,1.5,0.3"])]
ModelQuery = Annotated[
    str | None, Query(description="for non-JSON bodies: 's2unet' (the default unless PCS_DEFAULT_MODEL says "
                                  "otherwise), 's2unet_int8' or 'pcn'")
]
NumPointsQuery = Annotated[int | None, Query(ge=1, description="for non-JSON bodies: points in the answer "
                                                               "(default 16384)")]
