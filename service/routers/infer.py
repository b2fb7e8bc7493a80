"""The Open Inference Protocol's (KServe v2 / Triton) server metadata, model readiness and inference routes, so
that a Triton or KServe client (``tritonclient.http``) can call the completion models; formats in ``service.oip``."""

from __future__ import annotations

import time

from fastapi import APIRouter, Request
from fastapi.concurrency import run_in_threadpool
from starlette.responses import Response

from model_core.pipelines.completion import OUTPUT_POINTS
from service import codecs, oip
from service.codecs import JSON, OCTET
from service.deps import ApiKey, KnownQuery, RuntimeDep, SettingsDep
from service.errors import BODY_ROUTE_ERRORS, NotFound, ProtocolErrorResponse, UnsupportedMediaType, brief, responses
from service.runtime import Runtime
from service.schemas import InferResponse, ModelReady, ServerMetadata

router = APIRouter(tags=["open inference protocol"])

SERVER_NAME = "pointcloud-service"

_INFER_BODY = {
    "requestBody": {
        "required": True,
        "description": "An Open Inference Protocol request; with the binary tensor data extension the tensors' "
                       f"bytes follow the JSON and `{oip.HEADER_LENGTH}` gives the JSON's length.",
        "content": {
            JSON: {"schema": {"$ref": "#/components/schemas/InferRequest"}, "examples": {
                "canonical frame": {"value": {"id": "1", "parameters": {"num_points": 2048}, "inputs": [
                    {"name": "points", "datatype": "FP32", "shape": [3, 3],
                     "data": [0.1, 0.0, 0.05, -0.2, 0.1, 0.0, 0.3, -0.05, 0.1]}]}},
                "sensor frame with a box": {"value": {"inputs": [
                    {"name": "points", "datatype": "FP32", "shape": [2, 3], "data": [[10.2, 3.1, -0.9],
                                                                                   [10.4, 2.6, -0.7]]},
                    {"name": "box", "datatype": "FP32", "shape": [7], "data": [10.5, 3.0, -0.8, 4.2, 1.8, 1.5, 0.3]}],
                    "parameters": {"num_points": 1024}}},
            }},
            OCTET: {**codecs.BINARY_SCHEMA, "description": "the JSON request followed by the binary tensors"},
        },
    }
}


@router.get("/v2", response_model=ServerMetadata, summary="Server metadata: name, version, protocol extensions")
def server_metadata(request: Request) -> ServerMetadata:
    return ServerMetadata(name=SERVER_NAME, version=request.app.version, extensions=list(oip.EXTENSIONS))


def _entry(runtime: Runtime, request: Request, name: str) -> dict:
    """The manifest entry of ``name``; NotFound for an unknown name, or a ``/versions/{version}`` path naming
    another version than the loaded one (one version of each model is loaded)."""
    entry = runtime.model_entry(name)
    version = request.path_params.get("version")
    have = str(entry.get("version", "0"))
    if version is not None and version != have:
        raise NotFound(f"model {name!r}: no version {brief(version)}; the loaded version is {have!r}")
    return entry


@router.get("/v2/models/{name}/ready", response_model=ModelReady, dependencies=[ApiKey, KnownQuery],
            responses=responses(401, 404, 503, model=ProtocolErrorResponse), summary="Model readiness")
@router.get("/v2/models/{name}/versions/{version}/ready", response_model=ModelReady, include_in_schema=False,
            dependencies=[ApiKey, KnownQuery])
def model_ready(name: str, request: Request, runtime: RuntimeDep) -> ModelReady:
    _entry(runtime, request, name)
    return ModelReady(name=name, ready=True)


@router.post("/v2/models/{name}/infer", response_model=InferResponse, openapi_extra=_INFER_BODY,
             responses=responses(*BODY_ROUTE_ERRORS, 404, model=ProtocolErrorResponse),
             dependencies=[ApiKey, KnownQuery], summary="Complete one cloud through the Open Inference Protocol")
@router.post("/v2/models/{name}/versions/{version}/infer", response_model=InferResponse,
             include_in_schema=False, dependencies=[ApiKey, KnownQuery])
async def infer(name: str, request: Request, runtime: RuntimeDep, settings: SettingsDep) -> Response:
    """Input `points` (FP32/FP64/FP16, [N, 3]) and optionally `box` ([7]: cx, cy, cz, l, w, h, yaw; with it the
    points and the answer are in the sensor frame); parameter `num_points` (default 16384); output `points`
    (FP32, [M, 3]), in JSON or, with `binary_data`, as bytes after the JSON. `Accept` is not read: the protocol's
    parameters choose the format."""
    entry = _entry(runtime, request, name)
    if entry.get("task") != "completion":
        raise NotFound(f"model {name!r}: a {entry.get('task')} model; infer serves the completion models "
                       f"{sorted(runtime.pipeline.models)} (scenes go to POST /reconstruct-scene)")
    kind = codecs.media_type(request.headers.get("content-type"))
    if kind not in ("", JSON, OCTET):
        raise UnsupportedMediaType(f"Content-Type: {kind} is not read here; send {JSON} (or {OCTET} with "
                                   f"{oip.HEADER_LENGTH}), or none")
    async with runtime.queue.admit(request.is_disconnected) as ticket:
        t0 = time.perf_counter()
        body = await request.body()
        req = await run_in_threadpool(oip.decode_infer, body, request.headers.get(oip.HEADER_LENGTH),
                                      settings.max_points, name, int(entry.get("default_output_points", OUTPUT_POINTS)))
        await run_in_threadpool(runtime.validate, req.job)
        decode_ms = (time.perf_counter() - t0) * 1e3
        result = await ticket.run(lambda: runtime.complete_one(req.job))
    content, headers = await run_in_threadpool(oip.encode_infer, result, req)
    timing = {**result.timing_ms, "decode": decode_ms, "queue": ticket.wait_ms}
    return Response(content, headers={**headers, "Server-Timing": codecs.server_timing(timing)})
