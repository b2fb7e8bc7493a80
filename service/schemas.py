"""Request and answer models of the HTTP API (pydantic), with the examples shown at ``/docs``.

Points travel as ``[[x, y, z], ...]``; their shape and finiteness are checked with numpy in ``service.codecs``
(one clear message instead of one pydantic error per row).
"""

from __future__ import annotations

from typing import Annotated, Any

from pydantic import BaseModel, BeforeValidator, ConfigDict, Field

from model_core.pipelines.completion import OUTPUT_POINTS


def _json_number(value: Any) -> Any:
    # pydantic's lax mode would read true as 1 and "4.2" as 4.2; a JSON number (16.0 for an integer too) stays valid
    if isinstance(value, bool | str):
        raise ValueError(f"expected a JSON number, got the {'boolean' if isinstance(value, bool) else 'string'} "
                         f"{value!r}")
    return value


Number = Annotated[float, BeforeValidator(_json_number)]
Integer = Annotated[int, BeforeValidator(_json_number)]

EXAMPLE_POINTS: Any = [[10.2, 3.1, -0.9], [10.4, 2.6, -0.7], [11.1, 3.3, -1.2], [9.9, 2.9, -0.4], [10.8, 2.4, -1.0]]
EXAMPLE_BOX: Any = {"center": [10.5, 3.0, -0.8], "size": [4.2, 1.8, 1.5], "yaw": 0.3}


class BoxIn(BaseModel):
    """An oriented box in the sensor frame (x forward, y left, z up, metres)."""

    model_config = ConfigDict(extra="forbid", json_schema_extra={"examples": [EXAMPLE_BOX]})

    center: tuple[Number, Number, Number] = Field(description="geometric centre (not KITTI's bottom centre)")
    size: tuple[Number, Number, Number] = Field(description="(l, w, h) > 0: along the heading, to its left, up")
    yaw: Number = Field(0.0, description="heading about +z, radians; 0 faces +x")


class CompleteOptions(BaseModel):
    """Everything of a completion request but the points."""

    model_config = ConfigDict(extra="forbid", protected_namespaces=())

    box: BoxIn | None = Field(None, description="with a box the points (and the answer) are in the sensor frame; "
                                                "without one they are in the canonical object frame")
    model: str | None = Field(
        None, description="'s2unet' (the default unless the server's PCS_DEFAULT_MODEL says otherwise), "
                          "'s2unet_int8' (the same network quantised to int8, faster) or 'pcn'"
    )
    num_points: Integer = Field(OUTPUT_POINTS, ge=1,
                                description="points in the answer (at most the model's dense output)")


class CompleteRequest(CompleteOptions):
    """``POST /complete`` JSON body; only ``points`` is required."""

    model_config = ConfigDict(
        extra="forbid",
        protected_namespaces=(),
        json_schema_extra={"examples": [{"points": EXAMPLE_POINTS, "box": EXAMPLE_BOX, "num_points": 2048}]},
    )

    points: list[list[float]] = Field(description="(N, 3) x y z, N >= 1", min_length=1)


class BatchRequest(BaseModel):
    """``POST /complete/batch`` body: the clouds are completed in order."""

    model_config = ConfigDict(
        extra="forbid",
        json_schema_extra={"examples": [{"items": [{"points": EXAMPLE_POINTS, "box": EXAMPLE_BOX, "num_points": 512},
                                                   {"points": [[0.1, 0.0, 0.05], [-0.2, 0.1, 0.0]],
                                                    "num_points": 512}]}]},
    )

    items: list[CompleteRequest] = Field(min_length=1)


class ModelRef(BaseModel):
    name: str
    version: str


class Quality(BaseModel):
    input_points: int = Field(description="points received")
    fidelity: float = Field(description="mean squared distance of the input points to the answer, canonical frame")


class CompleteResponse(BaseModel):
    """The JSON answer of ``POST /complete`` (binary answers carry the same facts in ``X-*`` headers)."""

    model_config = ConfigDict(protected_namespaces=())

    points: list[list[float]] = Field(description="(M, 3) completion, in the frame named by `frame`")
    num_points: int
    frame: str = Field(description="'sensor' when a box was given, else 'canonical'")
    model: ModelRef
    quality: Quality
    timing_ms: dict[str, float]


class BatchResponse(BaseModel):
    items: list[CompleteResponse]


class KittiObjectOut(BaseModel):
    id: int = Field(description="index in `objects`; the `object_id` of the PLY answer")
    label_index: int = Field(description="line of the object in label_2 (0-based)")
    type: str
    box: BoxIn = Field(description="the object's box in the velodyne frame")
    input_points: int
    num_points: int
    fidelity: float | None
    points: list[list[float]] | None = Field(description="(M, 3) completion in the velodyne frame; null when skipped")
    skipped: str | None = Field(None, description="why the object was not completed (too few points)")


class KittiResponse(BaseModel):
    model_config = ConfigDict(protected_namespaces=())

    frame: str = "velodyne"
    model: ModelRef
    objects: list[KittiObjectOut]
    timing_ms: dict[str, float]


class TensorMetadata(BaseModel):
    """``$metadata_tensor`` of the Open Inference Protocol; -1 marks a dimension of any size."""

    name: str
    datatype: str
    shape: list[int]


class ModelInfo(BaseModel):
    """``GET /v2/models/{name}``: the Open Inference Protocol's model metadata (name, versions, platform, inputs,
    outputs), then the service's own fields from the manifest. For a completion model ``inputs`` / ``outputs`` are
    the tensors of ``POST /v2/models/{name}/infer`` (``box`` optional); ``graph`` has the ONNX file's own."""

    model_config = ConfigDict(protected_namespaces=())

    name: str
    versions: list[str]
    platform: str = "onnxruntime_onnx"
    inputs: list[TensorMetadata]
    outputs: list[TensorMetadata]
    version: str
    task: str
    arch: str | None = None
    file: str
    sha256: str
    graph: dict[str, Any] = Field(description="the ONNX graph's inputs and outputs, as in models/manifest.json")
    frame: str | None = None
    max_input_points: int | None = None
    default_output_points: int | None = None
    training_data: str | None = None
    metrics: dict[str, Any] = Field(default_factory=dict)
    ready: bool = True


class ModelList(BaseModel):
    models: list[ModelInfo]


class Health(BaseModel):
    status: str
    ready: bool | None = None


class ServerMetadata(BaseModel):
    """``GET /v2``, the Open Inference Protocol's server metadata."""

    name: str
    version: str
    extensions: list[str]


class ModelReady(BaseModel):
    name: str
    ready: bool


class TensorOut(BaseModel):
    name: str
    datatype: str
    shape: list[int]
    data: list[float] | None = Field(None, description="row-major, flat; absent when the tensor is sent in binary")
    parameters: dict[str, Any] | None = Field(None, description="`binary_data_size` when the tensor follows the JSON")


class InferResponse(BaseModel):
    """``POST /v2/models/{name}/infer``'s answer (the Open Inference Protocol's ``$inference_response``)."""

    model_config = ConfigDict(protected_namespaces=())

    model_name: str
    model_version: str
    id: str | None = None
    parameters: dict[str, Any] = Field(description="frame ('sensor' with a box, else 'canonical'), input_points, "
                                                   "fidelity")
    outputs: list[TensorOut]
