"""Bodies and answers of ``POST /reconstruct-scene``, as pure functions of bytes and results.

Request: JSON ``{"points": [[x, y, z] or [x, y, z, r, g, b], ...], "score_threshold": 0.5, "max_objects": 64,
"mesh_resolution": 32}`` (only ``points`` required), or an octet-stream / npy / PLY / multipart body as for
``/complete`` with the options in the query string. The detector reads xyz only (it was trained without colour),
so colours are checked and then dropped.

Answers, by ``Accept``: JSON (objects with label, score, box and mesh), ``model/gltf-binary`` (a GLB scene, one node
``<label>_<i>`` per object with ``extras`` {label, score, box, mesh_source}) or ``application/x-ply`` (all meshes in
one, with a per-vertex ``object_id`` and ``label`` id). Errors follow ``service.codecs``: undecodable 400, unusable
422, too many points 413.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, ValidationError
from starlette.responses import Response

from model_core.geometry.transforms import wrap_angle
from model_core.pipelines.scene import MAX_MESH_RESOLUTION, MAX_OBJECTS, MIN_MESH_RESOLUTION, SceneResult
from service.codecs import JSON, PLY, FastJSONResponse, check_json_values, check_points, load_json, rounded
from service.errors import InvalidInput, validation_message
from service.schemas import Integer, Number

GLB = "model/gltf-binary"
SCENE_ANSWER_TYPES = (JSON, GLB, PLY)


class SceneOptions(BaseModel):
    """Everything of a scene request but the points; every field bounded, so no request asks for unbounded work."""

    model_config = ConfigDict(extra="forbid")

    score_threshold: Number = Field(
        0.5, ge=0.0, le=1.0, allow_inf_nan=False,
        description="detection score (objectness x class probability) to keep an object")
    max_objects: Integer = Field(64, ge=1, le=MAX_OBJECTS, description="most objects in the answer, by score")
    mesh_resolution: Integer = Field(32, ge=MIN_MESH_RESOLUTION, le=MAX_MESH_RESOLUTION,
                                 description="marching-cubes grid per object (R^3 decoder queries)")


class SceneRequest(SceneOptions):
    """``POST /reconstruct-scene`` JSON body; only ``points`` is required."""

    model_config = ConfigDict(extra="forbid", json_schema_extra={"examples": [
        {"points": [[0.1, 0.2, 0.0], [0.5, 0.1, 0.4], [1.2, -0.3, 0.8]], "score_threshold": 0.5}]})

    points: list[list[float]] = Field(description="(N, 3) x y z or (N, 6) x y z r g b; z up, metres", min_length=1)


def check_scene_points(values: Any, max_points: int, name: str = "points") -> np.ndarray:
    """(N, 3) float32 xyz from an (N, 3) or (N, 6) array; InvalidInput (422) or TooManyPoints (413) otherwise."""
    return check_points(values, max_points, name, columns=(3, 6),
                        shape="(N, 3) x y z or (N, 6) x y z r g b")[:, :3]


def options_from(values: dict[str, Any], where: str = "body") -> SceneOptions:
    try:
        return SceneOptions.model_validate(values)
    except ValidationError as e:
        raise InvalidInput(validation_message(list(e.errors()), where)) from e


def decode_scene_json(body: bytes, max_points: int) -> tuple[np.ndarray, SceneOptions]:
    check_json_values(body, max_points, per_point=6)  # xyz, or xyz + rgb
    obj = load_json(body)
    if not isinstance(obj, dict):
        raise InvalidInput(f"body: expected a JSON object with 'points', got {type(obj).__name__}")
    if "points" not in obj:
        raise InvalidInput("body.points: field required")
    options = options_from({k: v for k, v in obj.items() if k != "points"})
    return check_scene_points(obj["points"], max_points, "body.points"), options


# ------------------------------------------------------------------------------------------------ answers


_HEADING_LIMIT = math.floor(math.pi * 1e6) / 1e6  # the largest 6-decimal number below pi


def _box_json(box: np.ndarray) -> dict[str, Any]:
    """Centre, size and heading to 6 decimals; the heading wrapped to [-pi, pi) and kept there after rounding
    (round(-pi, 6) = -3.141593 is below -pi, and a decoded heading can be pi itself, by float rounding)."""
    b = np.asarray(box, dtype=np.float64)
    heading = round(wrap_angle(b[6]), 6)
    return {"center": np.round(b[:3], 6).tolist(), "size": np.round(b[3:6], 6).tolist(),
            "heading": min(max(heading, -_HEADING_LIMIT), _HEADING_LIMIT)}


def scene_json(result: SceneResult, extra_timing: dict[str, float] | None = None) -> dict[str, Any]:
    return {
        "objects": [{"id": i, "label": o.label, "score": round(o.score, 6), "class_prob": round(o.class_prob, 6),
                     "box": _box_json(o.box), "mesh_source": o.mesh_source,
                     "mesh": {"vertices": rounded(o.mesh.vertices),
                              "faces": np.asarray(o.mesh.faces, dtype=np.int64)}}
                    for i, o in enumerate(result.objects)],
        "num_points": result.num_points,
        "detector_points": result.detector_points,
        "model": result.model,
        "timing_ms": {**result.timing_ms, **(extra_timing or {})},
    }


def scene_glb(result: SceneResult) -> bytes:
    """A GLB scene: one node ``<label>_<i>`` per object, its mesh in the scan frame, ``extras``
    {label, score, box, mesh_source}."""
    import trimesh

    if not result.objects:  # trimesh refuses to export an empty scene; an empty answer is still a valid GLB
        return _empty_glb({"model": result.model})
    scene = trimesh.Scene()
    for i, o in enumerate(result.objects):
        name = f"{o.label}_{i}"
        scene.add_geometry(o.mesh.copy(), node_name=name, geom_name=name,
                           metadata={"label": o.label, "score": round(o.score, 6), "box": _box_json(o.box),
                                     "mesh_source": o.mesh_source})
    scene.metadata["model"] = result.model
    return scene.export(file_type="glb")


def _empty_glb(extras: dict[str, Any]) -> bytes:
    """A valid glTF 2.0 binary with one empty scene (header + a space-padded JSON chunk, no buffers). The scene
    has no ``nodes`` key: the schema wants at least one node where the key is present."""
    import json
    import struct

    doc = json.dumps({"asset": {"version": "2.0", "generator": "pointcloud-service"}, "scene": 0,
                      "scenes": [{"extras": extras}]}, separators=(",", ":")).encode()
    doc += b" " * (-len(doc) % 4)
    return struct.pack("<4sII", b"glTF", 2, 12 + 8 + len(doc)) + struct.pack("<I4s", len(doc), b"JSON") + doc


_PLY_VERTEX = np.dtype([("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("object_id", "<i4"), ("label", "u1")])
_PLY_FACE = np.dtype([("count", "u1"), ("vertex_indices", "<i4", (3,))])  # packed: a PLY list of 3 ints a row


def scene_ply(result: SceneResult, class_names: list[str]) -> bytes:
    """All meshes in one binary PLY: vertices with ``object_id`` and ``label`` (class id), and their faces.

    The header comment lists ``label`` ids with their class names. Written with numpy in one pass (plyfile writes
    list properties row by row, and the face rows went through Python lists: ~30 s and ~1.3 GB for the largest
    answer, 128 objects at 64^3, after the request's queue slot and deadline were over).
    """
    meshes = [(np.asarray(o.mesh.vertices), np.asarray(o.mesh.faces)) for o in result.objects]
    vertex = np.empty(sum(len(v) for v, _ in meshes), dtype=_PLY_VERTEX)
    face = np.empty(sum(len(f) for _, f in meshes), dtype=_PLY_FACE)
    face["count"] = 3
    nv = nf = 0
    for i, (o, (v, f)) in enumerate(zip(result.objects, meshes, strict=True)):
        rows = vertex[nv : nv + len(v)]
        rows["x"], rows["y"], rows["z"] = v[:, 0], v[:, 1], v[:, 2]
        rows["object_id"], rows["label"] = i, o.label_id
        face["vertex_indices"][nf : nf + len(f)] = f + nv
        nv, nf = nv + len(v), nf + len(f)
    labels = " ".join(f"{k}={c}" for k, c in enumerate(class_names))
    header = ("ply\nformat binary_little_endian 1.0\n"
              f"comment labels: {labels}\n"
              f"element vertex {len(vertex)}\n"
              "property float x\nproperty float y\nproperty float z\nproperty int object_id\nproperty uchar label\n"
              f"element face {len(face)}\n"
              "property list uchar int vertex_indices\nend_header\n")
    # one copy of the rows
    return b"".join([header.encode("ascii"), vertex.view(np.uint8).data, face.view(np.uint8).data])


def encode_scene(result: SceneResult, kind: str, class_names: list[str],
                 extra_timing: dict[str, float] | None = None) -> Response:
    headers = {"X-Num-Objects": str(len(result.objects)), "X-Num-Points": str(result.num_points)}
    if kind == JSON:
        return FastJSONResponse(scene_json(result, extra_timing), headers=headers)
    if kind == GLB:
        return Response(scene_glb(result), media_type=GLB, headers=headers)
    if kind == PLY:
        return Response(scene_ply(result, class_names), media_type=PLY, headers=headers)
    raise ValueError(f"kind: expected one of {SCENE_ANSWER_TYPES}, got {kind!r}")
