"""``POST /complete`` (one cloud, any body format) and ``POST /complete/batch`` (JSON, several clouds)."""

from __future__ import annotations

import time

from fastapi import APIRouter, Request
from fastapi.concurrency import run_in_threadpool
from starlette.responses import JSONResponse, Response

from model_core.geometry.boxes import Box3D
from model_core.pipelines.completion import OUTPUT_POINTS
from service import codecs
from service.codecs import JSON, MULTIPART, NPY, OCTET, PLY, Job
from service.deps import (
    AnswerType,
    ApiKey,
    BoxQuery,
    JsonOnly,
    KnownQuery,
    ModelQuery,
    NumPointsQuery,
    RuntimeDep,
    SettingsDep,
)
from service.errors import BODY_ROUTE_ERRORS, InvalidInput, UnsupportedMediaType, responses
from service.schemas import EXAMPLE_BOX, EXAMPLE_POINTS, BatchResponse, CompleteResponse

router = APIRouter(tags=["completion"], dependencies=[ApiKey, KnownQuery])

_BINARY = codecs.BINARY_SCHEMA
_COMPLETE_BODY = {
    "requestBody": {
        "required": True,
        "description": "One partial cloud. JSON, or a binary body with the options in the query string.",
        "content": {
            JSON: {
                "schema": {"$ref": "#/components/schemas/CompleteRequest"},
                "examples": {
                    "sensor frame with a box": {"value": {"points": EXAMPLE_POINTS, "box": EXAMPLE_BOX,
                                                          "num_points": 2048}},
                    "canonical frame, PCN": {"value": {"points": [[0.1, 0.0, 0.05], [-0.2, 0.1, 0.0],
                                                                  [0.3, -0.05, 0.1]],
                                                       "model": "pcn", "num_points": 1024}},
                },
            },
            **codecs.BINARY_BODY_DOCS,
            MULTIPART: {
                "schema": {
                    "type": "object",
                    "required": ["file"],
                    "properties": {
                        "file": {"type": "string", "format": "binary",
                                 "description": "point cloud; the extension picks the reader: .ply .npy .pcd "
                                                ".xyz .txt .csv .bin (KITTI float32 x y z r)"},
                        "box": {"type": "string", "description": "the box as the JSON object of the JSON body",
                                "example": '{"center": [10.5, 3.0, -0.8], "size": [4.2, 1.8, 1.5], "yaw": 0.3}'},
                    },
                }
            },
        },
    }
}
_ANSWERS = {
    200: {
        "model": CompleteResponse,
        "description": "The completion; binary answers carry num_points, frame, model and fidelity in X-* headers.",
        "content": {OCTET: _BINARY, NPY: _BINARY, PLY: _BINARY},
    },
    **responses(*BODY_ROUTE_ERRORS),
}


def _pick(name: str, form_value: Box3D | None, query_value: Box3D | None) -> Box3D | None:
    if form_value is not None and query_value is not None:
        raise InvalidInput(f"{name}: given both as a form field and in the query string; give it once")
    return form_value if form_value is not None else query_value


async def _job_from_request(request: Request, kind: str, max_points: int, box: str | None, model: str | None,
                            num_points: int | None) -> Job:
    if kind == JSON:
        if box is not None or model is not None or num_points is not None:
            raise InvalidInput("box, model, num_points: with a JSON body put them in the body, not the query string")
        return await run_in_threadpool(codecs.decode_json, await request.body(), max_points)
    points, form = await codecs.read_points_body(request, kind, max_points, ("file", "box"),
                                                 "model and num_points go in the query string")
    form_box = None
    if form is not None:
        raw = form.get("box")
        if raw is not None and not isinstance(raw, str):
            raise InvalidInput("box: expected a text field holding the box JSON, got a file")
        form_box = codecs.parse_box_json(raw) if raw is not None else None
    query_box = codecs.parse_box_query(box) if box is not None else None
    return Job(points, _pick("box", form_box, query_box), model, num_points or OUTPUT_POINTS)


@router.post("/complete", summary="Complete one partial point cloud", openapi_extra=_COMPLETE_BODY,
             responses=_ANSWERS, response_class=JSONResponse)
async def complete(request: Request, runtime: RuntimeDep, settings: SettingsDep, answer: AnswerType,
                   box: BoxQuery = None, model: ModelQuery = None, num_points: NumPointsQuery = None) -> Response:
    """Complete a partial scan of one vehicle.

    With a box the points are in the sensor frame (x forward, y left, z up, metres; the box centre is its geometric
    centre) and so is the answer; without one both are in the canonical object frame. The answer format follows
    `Accept`: JSON (default), `application/octet-stream` (float32 M x 3), `application/x-npy`, `application/x-ply`.
    """
    kind = codecs.media_type(request.headers.get("content-type"))
    if kind not in codecs.BODY_TYPES:
        raise UnsupportedMediaType(f"Content-Type: {kind or 'none'} is not read here; "
                                   f"send one of {', '.join(codecs.BODY_TYPES)}")
    async with runtime.queue.admit(request.is_disconnected) as ticket:
        t0 = time.perf_counter()
        job = await _job_from_request(request, kind, settings.max_points, box, model, num_points)
        await run_in_threadpool(runtime.validate, job)
        decode_ms = (time.perf_counter() - t0) * 1e3
        result = await ticket.run(lambda: runtime.complete_one(job))
    timing = {"decode": decode_ms, "queue": ticket.wait_ms}
    return await run_in_threadpool(codecs.encode_result, result, answer, timing)


@router.post("/complete/batch", summary="Complete several clouds in one request", response_model=BatchResponse,
             response_class=JSONResponse, responses=responses(*BODY_ROUTE_ERRORS),
             openapi_extra={"requestBody": {"required": True, "content": {JSON: {
                 "schema": {"$ref": "#/components/schemas/BatchRequest"}}}}})
async def complete_batch(request: Request, runtime: RuntimeDep, settings: SettingsDep, answer: JsonOnly) -> Response:
    """`{"items": [{"points": ..., "box": ..., "model": ..., "num_points": ...}, ...]}` -> `{"items": [...]}` in
    order; each item is a `/complete` JSON body and each answer a `/complete` JSON answer. The batch takes one
    place in the queue and runs its items one after the other."""
    kind = codecs.media_type(request.headers.get("content-type"))
    if kind != JSON:
        raise UnsupportedMediaType(f"Content-Type: {kind or 'none'} is not read here; send {JSON}")
    async with runtime.queue.admit(request.is_disconnected) as ticket:
        jobs = await run_in_threadpool(codecs.decode_batch, await request.body(), settings.max_points,
                                       settings.max_batch_items)
        await run_in_threadpool(runtime.check_jobs, jobs, lambda i: f"items.{i}.")
        results = await ticket.run(lambda: runtime.complete_many(jobs, ticket.expired))

    def encode() -> JSONResponse:
        return codecs.FastJSONResponse({"items": [codecs.result_json(r, {"queue": ticket.wait_ms}) for r in results]})

    return await run_in_threadpool(encode)
