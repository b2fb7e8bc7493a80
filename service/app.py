"""The ASGI app: ``uvicorn service.app:app``.

``create_app(settings)`` builds an app; models are loaded (sha256-checked) and warmed up in the lifespan, so the
server either starts ready or does not start at all (a bad model folder raises ``ModelLoadError`` with the file
and the reason). Importing this module reads the settings but loads nothing, and never imports torch.
"""

from __future__ import annotations

import logging
from collections.abc import AsyncIterator, Callable
from contextlib import asynccontextmanager
from typing import Any

from fastapi import FastAPI
from fastapi.concurrency import run_in_threadpool
from fastapi.openapi.utils import get_openapi
from pydantic.json_schema import models_json_schema

from model_core.pipelines.completion import CompletionPipeline
from model_core.pipelines.manifest import ModelLoadError
from model_core.pipelines.scene import ScenePipeline
from service import errors, logs
from service.metrics import Metrics
from service.middleware import BodyLimitMiddleware, RequestContextMiddleware
from service.oip import InferRequest
from service.routers import complete, health, infer, kitti, metrics, models, scene
from service.runtime import Runtime
from service.scene_io import SceneRequest
from service.schemas import BatchRequest, CompleteRequest
from service.settings import Settings, from_env, unknown_variables

log = logging.getLogger("service.app")

DESCRIPTION = """Sparse LiDAR vehicle completion (S2U-Net, PCN) and indoor scene reconstruction (VoteNet + a
weakly-supervised shape prior) over ONNX Runtime.

Send the points of one vehicle (JSON, float32 octet-stream, .npy, PLY or a multipart upload), with its box in the
sensor frame (x forward, y left, z up, metres) or already in the canonical object frame; get back a dense completion
in the same frame. Errors are `{"error": {"code": ..., "message": ...}}`; the Open Inference Protocol routes
(`/v2/models/{name}`, `/infer`, `/ready`) answer the protocol's `{"error": "...", "code": ...}`.
"""


def _openapi(app: FastAPI) -> Callable[[], dict[str, Any]]:
    """The generated schema plus the request models that routes read by hand (they read raw bodies)."""

    def build() -> dict[str, Any]:
        if app.openapi_schema is None:
            schema = get_openapi(title=app.title, version=app.version, description=app.description,
                                 routes=app.routes)
            _, defs = models_json_schema([(CompleteRequest, "validation"), (BatchRequest, "validation"),
                                          (SceneRequest, "validation"), (InferRequest, "validation")],
                                         ref_template="#/components/schemas/{model}")
            schema.setdefault("components", {}).setdefault("schemas", {}).update(defs.get("$defs", {}))
            app.openapi_schema = schema
        return app.openapi_schema

    return build


def create_app(settings: Settings | None = None,
               pipeline_factory: Callable[[Settings], CompletionPipeline] | None = None,
               scene_factory: Callable[[Settings], ScenePipeline | None] | None = None) -> FastAPI:
    """An app for ``settings`` (default: from the environment). ``pipeline_factory`` builds the completion
    pipeline (default: ``CompletionPipeline(settings.model_dir, settings.threads)``), ``scene_factory`` the scene
    pipeline (default: a ``ScenePipeline`` when the manifest has scene models, else None)."""
    settings = settings or from_env()  # SettingsError naming each bad PCS_* variable
    logs.configure(settings.log_level)
    for message in unknown_variables():  # a misspelt variable: its default is used, and the log says so
        log.warning(message)
    app_metrics = Metrics()

    @asynccontextmanager
    async def lifespan(app: FastAPI) -> AsyncIterator[None]:
        try:
            runtime = await run_in_threadpool(Runtime.load, settings, app_metrics, pipeline_factory,
                                             scene_factory)
        except ModelLoadError as e:
            log.critical("start-up failed: %s", e, extra={"model_dir": str(settings.model_dir)})
            raise
        except Exception as e:  # a warm-up that fails, a pipeline that cannot be built: the same one clear line
            log.critical("start-up failed: %s: %s", type(e).__name__, e, exc_info=e,
                         extra={"model_dir": str(settings.model_dir)})
            raise
        app.state.runtime = runtime
        runtime.ready = True
        app_metrics.ready.set(1)
        log.info("ready", extra={"models": runtime.model_names(), "max_concurrency": settings.max_concurrency,
                                 "queue_size": settings.queue_size})
        try:
            yield
        finally:
            runtime.ready = False
            app_metrics.ready.set(0)
            log.info("stopping: waiting for running inferences")
            # off the event loop: a timed-out inference's thread may run for a minute yet, and the loop must go on
            # answering meanwhile (the probes, with 503; requests still on their way out)
            await run_in_threadpool(runtime.close)
            log.info("stopped")

    app = FastAPI(title="Point-cloud completion service", version="0.1.0", description=DESCRIPTION,
                  lifespan=lifespan)
    app.state.settings = settings
    app.state.metrics = app_metrics
    app.state.runtime = None
    errors.install(app)
    for router in (complete.router, kitti.router, scene.router, models.router, infer.router, health.router,
                   metrics.router):
        app.include_router(router)
    app.add_middleware(BodyLimitMiddleware, max_body_bytes=settings.max_body_bytes,
                       body_timeout_s=settings.body_timeout_s)
    app.add_middleware(RequestContextMiddleware, metrics=app_metrics, retry_after_s=settings.retry_after_s)
    app.openapi = _openapi(app)  # type: ignore[method-assign]
    return app


app = create_app()
