"""``POST /reconstruct-scene``: an indoor scan in, every detected object with its label, box and mesh out."""

from __future__ import annotations

import time
from typing import Annotated

import numpy as np
from fastapi import APIRouter, Depends, Query, Request
from fastapi.concurrency import run_in_threadpool
from starlette.responses import JSONResponse, Response

from service import codecs, scene_io
from service.codecs import JSON, MULTIPART, NPY, PLY
from service.deps import ApiKey, KnownQuery, RuntimeDep, SettingsDep, accepting
from service.errors import BODY_ROUTE_ERRORS, InvalidInput, UnsupportedMediaType, responses
from service.scene_io import GLB, SCENE_ANSWER_TYPES, SceneOptions

router = APIRouter(tags=["scene reconstruction"], dependencies=[ApiKey, KnownQuery])

SceneAnswer = Annotated[str, Depends(accepting(*SCENE_ANSWER_TYPES))]
_BINARY = codecs.BINARY_SCHEMA
_BODY = {
    "requestBody": {
        "required": True,
        "description": "One indoor scan (z up, metres). JSON, or a binary body with the options in the query string.",
        "content": {
            JSON: {"schema": {"$ref": "#/components/schemas/SceneRequest"}},
            **codecs.BINARY_BODY_DOCS,
            NPY: {**_BINARY, "description": "a .npy file of an (N, 3) or (N, 6) x y z r g b array (no pickles; "
                  "colours are ignored)"},
            PLY: {**_BINARY, "description": "a PLY file, ascii or binary (vertices; colours are ignored)"},
            MULTIPART: {"schema": {"type": "object", "required": ["file"], "properties": {
                "file": {"type": "string", "format": "binary", "description": "the scan; the extension picks the "
                         "reader: .ply .npy .pcd .xyz .txt .csv .bin"}}}},
        },
    }
}
_ANSWERS = {
    200: {"description": "The objects. JSON; `model/gltf-binary`: one node `<label>_<i>` per object with extras "
                         "{label, score, box, mesh_source}; `application/x-ply`: one mesh with per-vertex object_id "
                         "and label.",
          "content": {GLB: _BINARY, PLY: _BINARY}},
    **responses(404, *BODY_ROUTE_ERRORS),
}


async def _read(request: Request, kind: str, max_points: int, query: dict) -> tuple[np.ndarray, SceneOptions]:
    if kind == JSON:
        if any(v is not None for v in query.values()):
            raise InvalidInput(f"{', '.join(k for k, v in query.items() if v is not None)}: with a JSON body put "
                               "the options in the body, not the query string")
        return await run_in_threadpool(scene_io.decode_scene_json, await request.body(), max_points)
    options = scene_io.options_from({k: v for k, v in query.items() if v is not None}, "query")
    points, _ = await codecs.read_points_body(request, kind, max_points, npy_columns=(3, 6))  # as the JSON body
    return points, options


@router.post("/reconstruct-scene", summary="Detect and mesh the objects of an indoor scan", openapi_extra=_BODY,
             responses=_ANSWERS, response_class=JSONResponse)
async def reconstruct_scene(
    request: Request,
    runtime: RuntimeDep,
    settings: SettingsDep,
    answer: SceneAnswer,
    score_threshold: Annotated[float | None, Query(description="for non-JSON bodies (default 0.5)")] = None,
    max_objects: Annotated[int | None, Query(description="for non-JSON bodies (default 64)")] = None,
    mesh_resolution: Annotated[int | None, Query(description="for non-JSON bodies (default 32)")] = None,
) -> Response:
    """Detect tables, chairs, bookshelves, sofas, trash bins, cabinets, displays and bathtubs in one scan and
    mesh each one with the shape prior.

    Points are in the scan's frame, z up, metres; boxes and meshes come back in the same frame (box `center`,
    `size` = (forward, left, up), `heading` about +z in radians). Scans of up to `PCS_MAX_SCENE_POINTS`
    (default 500,000) points are accepted; the detector sees a random subset of the size its manifest entry names
    (32,768 for the shipped detector, 4x the 8,192 it was trained on; `detector_points` in the answer), each mesh is
    fitted to 512 points drawn from the full scan's points within 1 m of its box's centre.
    """
    scene = runtime.require_scene()
    kind = codecs.media_type(request.headers.get("content-type"))
    if kind not in codecs.BODY_TYPES:
        raise UnsupportedMediaType(f"Content-Type: {kind or 'none'} is not read here; "
                                   f"send one of {', '.join(codecs.BODY_TYPES)}")
    query = {"score_threshold": score_threshold, "max_objects": max_objects, "mesh_resolution": mesh_resolution}
    async with runtime.queue.admit(request.is_disconnected) as ticket:
        t0 = time.perf_counter()
        points, options = await _read(request, kind, settings.max_scene_points, query)
        await run_in_threadpool(runtime.validate_scene, points)  # a 422 now, not after waiting for a slot
        decode_ms = (time.perf_counter() - t0) * 1e3
        result = await ticket.run(lambda: runtime.reconstruct(points, options, ticket.expired))
    timing = {"decode": decode_ms, "queue": ticket.wait_ms}
    return await run_in_threadpool(scene_io.encode_scene, result, answer, scene.classes, timing)
