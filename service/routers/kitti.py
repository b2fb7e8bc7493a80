"""``POST /complete/kitti``: every Car (and optionally Van) of one KITTI frame, completed in the velodyne frame."""

from __future__ import annotations

import time
from collections.abc import Iterator
from typing import Annotated

import numpy as np
from fastapi import APIRouter, Query, Request
from fastapi.concurrency import run_in_threadpool
from starlette.responses import JSONResponse, Response

from model_core.data.cloud import count_lines
from model_core.data.kitti import kitti_frame_objects, read_kitti_calib, read_kitti_labels, read_velodyne_bin
from model_core.geometry.transforms import wrap_angle
from model_core.pipelines.completion import OUTPUT_POINTS, CompletionResult, check_box
from service import codecs
from service.codecs import JSON, MULTIPART, PLY, Job
from service.deps import ApiKey, JsonOrPly, KnownQuery, ModelQuery, RuntimeDep, SettingsDep
from service.errors import (
    BODY_ROUTE_ERRORS,
    InvalidInput,
    MalformedInput,
    TooManyPoints,
    UnsupportedMediaType,
    responses,
)
from service.schemas import KittiResponse

router = APIRouter(tags=["completion"], dependencies=[ApiKey, KnownQuery])

_BODY = {"requestBody": {"required": True, "content": {MULTIPART: {"schema": {
    "type": "object",
    "required": ["velodyne", "label", "calib"],
    "properties": {
        "velodyne": {"type": "string", "format": "binary", "description": "velodyne/XXXXXX.bin (float32 x y z r)"},
        "label": {"type": "string", "format": "binary", "description": "label_2/XXXXXX.txt"},
        "calib": {"type": "string", "format": "binary", "description": "calib/XXXXXX.txt"},
    },
}}}}}


# A KITTI label_2 file lists a frame's few dozen objects; more lines than this is not a label file
MAX_LABEL_LINES = 1024


def _decode_frame(velodyne: bytes, label: bytes, calib: bytes, max_points: int, classes: tuple[str, ...],
                  max_objects: int):
    lines = count_lines(label)  # every line break read_kitti_labels splits on, \r alone included
    if lines > MAX_LABEL_LINES:
        raise InvalidInput(f"label: {lines} lines, a KITTI label file has at most {MAX_LABEL_LINES}")
    if len(velodyne) % 16:
        raise MalformedInput(f"velodyne: {len(velodyne)} bytes is not a whole number of float32 x y z r rows")
    if len(velodyne) // 16 > max_points:
        raise TooManyPoints(f"velodyne: {len(velodyne) // 16} points, at most {max_points} are accepted")
    try:
        scan = read_velodyne_bin(velodyne, name="velodyne")
    except ValueError as e:  # the size is right, so the values are not finite
        raise InvalidInput(str(e)) from e
    try:
        labels = read_kitti_labels(label, name="label")
        calibration = read_kitti_calib(calib, name="calib")
    except ValueError as e:
        raise MalformedInput(str(e)) from e
    wanted = sum(obj.type in classes for obj in labels)
    if wanted > max_objects:  # each is a completion: bound the work one request can ask for, like a batch
        raise InvalidInput(f"label: {wanted} {' or '.join(classes)} objects, at most {max_objects} are completed "
                           "in one request")
    try:
        objects = kitti_frame_objects(scan, labels, calibration, classes)
    except ValueError as e:  # a label box the geometry refuses (non-positive size)
        raise InvalidInput(f"label: {e}") from e
    index = {id(obj): j for j, obj in enumerate(labels)}  # each object's entry in the label file (label_index)
    for obj, box, _ in objects:  # every box the answer holds, skipped objects' too, is one /complete takes
        try:
            check_box(box)
        except ValueError as e:
            raise InvalidInput(f"label: object {index[id(obj)]} ({obj.type}): {e}") from e
    return index, objects


@router.post("/complete/kitti", summary="Complete every car of a KITTI frame", openapi_extra=_BODY,
             response_model=KittiResponse, response_class=JSONResponse,
             responses={200: {"content": {PLY: {"schema": {"type": "string", "format": "binary"}}},
                              "description": "JSON, or one PLY with an `object_id` vertex property"},
                        **responses(*BODY_ROUTE_ERRORS)})
async def complete_kitti(
    request: Request, runtime: RuntimeDep, settings: SettingsDep, answer: JsonOrPly, model: ModelQuery = None,
    include_van: Annotated[bool, Query(description="also complete the Van objects")] = False,
    num_points: Annotated[int, Query(ge=1, description="points per completed object")] = OUTPUT_POINTS,
    min_points: Annotated[int, Query(ge=1, description="objects with fewer points in their box are skipped")] = 1,
) -> Response:
    """Multipart with a KITTI `velodyne` .bin, its `label` (label_2 .txt) and `calib` .txt. Each Car (and Van with
    `include_van=true`) is cropped by its box, completed and returned in the velodyne frame. `Accept:
    application/x-ply` gives one PLY of all completions with a per-point `object_id` (the `id` in the JSON)."""
    kind = codecs.media_type(request.headers.get("content-type"))
    if kind != MULTIPART:
        raise UnsupportedMediaType(f"Content-Type: {kind or 'none'} is not read here; send {MULTIPART}")
    classes = ("Car", "Van") if include_van else ("Car",)
    name = runtime.check_options(model, num_points)
    async with runtime.queue.admit(request.is_disconnected) as ticket:
        velodyne, label, calib = await _read_frame_files(request)
        index, objects = await run_in_threadpool(_decode_frame, velodyne, label, calib, settings.max_points, classes,
                                                  settings.max_batch_items)
        kept = [(obj, box, pts) for obj, box, pts in objects if len(pts) >= min_points]
        jobs = [Job(np.ascontiguousarray(pts, dtype=np.float32), box, model, num_points) for _, box, pts in kept]
        await run_in_threadpool(runtime.check_jobs, jobs,
                                lambda i: f"label: object {index[id(kept[i][0])]} ({kept[i][0].type}): ")
        t0 = time.perf_counter()
        results = await ticket.run(lambda: runtime.complete_many(jobs, ticket.expired))
        infer_ms = (time.perf_counter() - t0) * 1e3
    out = _object_entries(objects, iter(results), index, min_points)
    version = runtime.pipeline.models[name].version
    if answer == PLY:
        return await run_in_threadpool(_ply_answer, out, name, version)
    assert answer == JSON
    timing = {"queue": ticket.wait_ms, "inference": infer_ms}
    return await run_in_threadpool(_json_answer, out, name, version, timing)


async def _read_frame_files(request: Request) -> tuple[bytes, bytes, bytes]:
    """The form's three files (velodyne, label, calib), and no other field."""
    form = await codecs.read_form(request, max_files=3)
    try:
        codecs.check_form_fields(form, ("velodyne", "label", "calib"))
        velodyne, label, calib = [await codecs.form_file(form, f).read() for f in ("velodyne", "label", "calib")]
    finally:  # free the spooled uploads now
        await form.close()
    return velodyne, label, calib


def _object_entries(objects: list, results: Iterator[CompletionResult], index: dict[int, int],
                    min_points: int) -> list[tuple[dict, CompletionResult | None]]:
    """One answer entry per object of the frame, in label order, with its completion (None for one skipped for
    having fewer than ``min_points`` points in its box; ``results`` holds the others' completions in order)."""
    out: list[tuple[dict, CompletionResult | None]] = []
    for i, (obj, box, pts) in enumerate(objects):
        result = next(results) if len(pts) >= min_points else None
        entry = {"id": i, "label_index": index[id(obj)], "type": obj.type,
                 "box": {"center": box.center.tolist(), "size": box.size.tolist(), "yaw": wrap_angle(box.yaw)},
                 "input_points": len(pts), "num_points": 0 if result is None else len(result.points),
                 "fidelity": None if result is None else result.fidelity, "points": None,
                 "skipped": None if result is not None else f"{len(pts)} points in the box, fewer than {min_points}"}
        out.append((entry, result))
    return out


def _ply_answer(out: list[tuple[dict, CompletionResult | None]], name: str, version: str) -> Response:
    """All completions in one PLY, each point's ``object_id`` the ``id`` of its entry."""
    done = [(e["id"], r.points) for e, r in out if r is not None]
    points = np.concatenate([p for _, p in done]) if done else np.zeros((0, 3), np.float32)
    ids = np.concatenate([np.full(len(p), i, np.int32) for i, p in done]) if done else np.zeros(0, np.int32)
    return Response(codecs.array_bytes(points, PLY, {"object_id": ids}), media_type=PLY,
                    headers={"X-Frame": "velodyne", "X-Model": name, "X-Model-Version": version,
                             "X-Objects": str(len(done))})


def _json_answer(out: list[tuple[dict, CompletionResult | None]], name: str, version: str,
                 timing: dict[str, float]) -> JSONResponse:
    for entry, result in out:
        if result is not None:
            entry["points"] = codecs.rounded(result.points).tolist()
    return JSONResponse({"frame": "velodyne", "model": {"name": name, "version": version},
                         "objects": [e for e, _ in out], "timing_ms": timing})
