"""Health probes, Open Inference Protocol style (``/v2/health/*``) with ``/healthz`` and ``/readyz`` aliases."""

from __future__ import annotations

from fastapi import APIRouter, Request

from service.errors import NotReady, responses
from service.schemas import Health

router = APIRouter(tags=["operations"])


@router.get("/v2/health/live", response_model=Health, summary="Liveness: the process answers")
@router.get("/healthz", response_model=Health, include_in_schema=False)
def live() -> Health:
    return Health(status="live")


@router.get("/v2/health/ready", response_model=Health, responses=responses(503),
            summary="Readiness: models loaded and warmed up")
@router.get("/readyz", response_model=Health, include_in_schema=False)
def ready(request: Request) -> Health:
    runtime = getattr(request.app.state, "runtime", None)
    if runtime is None or not runtime.ready:
        retry = str(request.app.state.settings.retry_after_s)  # PCS_RETRY_AFTER_S, as every other 503 says
        raise NotReady("models are not loaded yet (or the server is shutting down)", headers={"Retry-After": retry})
    return Health(status="ready", ready=True)
