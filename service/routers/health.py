"""Health probes, Open Inference Protocol style (``/v2/health/*``) with ``/healthz`` and ``/readyz`` aliases."""

from __future__ import annotations

from fastapi import APIRouter, Request

from service.deps import get_runtime
from service.errors import responses
from service.schemas import Health

router = APIRouter(tags=["operations"])


@router.get("/v2/health/live", response_model=Health, summary="Liveness: the process answers")
@router.get("/healthz", response_model=Health, include_in_schema=False)
def live() -> Health:
    return Health(status="live")


@router.get("/v2/health/ready", response_model=Health, responses=responses(503),
            summary="Readiness: models loaded and warmed up")
@router.get("/readyz", response_model=Health, include_in_schema=False)
async def ready(request: Request) -> Health:
    await get_runtime(request)  # NotReady (503, PCS_RETRY_AFTER_S) before start-up ends and once shutdown begins
    return Health(status="ready", ready=True)
