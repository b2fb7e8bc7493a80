"""The Open Inference Protocol (KServe v2 / Triton HTTP) for the completion models, as pure functions of bytes.

``POST /v2/models/{name}/infer`` takes the protocol's JSON request::

    {"id": "42", "parameters": {"num_points": 4096},
     "inputs": [{"name": "points", "datatype": "FP32", "shape": [N, 3], "data": [x0, y0, z0, x1, ...]},
                {"name": "box", "datatype": "FP32", "shape": [7], "data": [cx, cy, cz, l, w, h, yaw]}],
     "outputs": [{"name": "points", "parameters": {"binary_data": true}}]}

``points`` ([N, 3] or [1, N, 3]; FP32, FP64 or FP16) is required, ``box`` is optional and means what it means for
``POST /complete`` (with it the points and the answer are in the sensor frame, without it in the canonical frame).
``data`` may be flat or nested, row-major. With Triton's binary tensor data extension a tensor's bytes follow the
JSON instead (little-endian, row-major): its ``parameters`` give ``binary_data_size`` and the request header
``Inference-Header-Content-Length`` the length of the JSON part. The answer has one output, ``points`` (FP32,
[M, 3]), in JSON (``data`` flat) or, when asked for with ``binary_data`` (per output) or ``binary_data_output``
(per request), as bytes after the JSON, framed the same way; its ``parameters`` hold frame, input_points and
fidelity.

Errors come in the protocol's shape, ``{"error": "<message>", "code": "<the service's code>"}`` (service.errors),
with the service's statuses: a body that cannot be read as the protocol
(not JSON, a bad header length, binary sizes that do not add up) is ``MalformedInput`` (400); a request that reads
but names unknown tensors or parameters, or whose shapes, types or values are wrong, is ``InvalidInput`` (422);
more points than allowed is ``TooManyPoints`` (413).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, ValidationError

from model_core.geometry.boxes import Box3D
from model_core.pipelines.completion import OUTPUT_POINTS, CompletionResult
from service.codecs import JSON_TYPE_NAMES, Job, check_json_values, check_points, load_json
from service.errors import InvalidInput, MalformedInput, TooManyPoints, brief, validation_message
from service.schemas import Integer

HEADER_LENGTH = "Inference-Header-Content-Length"
EXTENSIONS = ("binary_tensor_data",)
DTYPES: dict[str, np.dtype] = {"FP16": np.dtype("<f2"), "FP32": np.dtype("<f4"), "FP64": np.dtype("<f8")}
INPUTS = ("points", "box")
OUTPUTS = ("points",)
REQUEST_PARAMETERS = ("num_points", "binary_data_output")


class TensorIn(BaseModel):
    """``$request_input``: a named tensor with its data inline or as ``binary_data_size`` bytes after the JSON."""

    model_config = ConfigDict(extra="forbid")

    name: str
    shape: list[Integer]
    datatype: str
    parameters: dict[str, Any] = Field(default_factory=dict)
    data: Any = None


class OutputIn(BaseModel):
    """``$request_output``: an output asked for by name, in binary when ``parameters.binary_data`` is true."""

    model_config = ConfigDict(extra="forbid")

    name: str
    parameters: dict[str, Any] = Field(default_factory=dict)


class InferRequest(BaseModel):
    """``$inference_request``."""

    model_config = ConfigDict(extra="forbid")

    id: str | None = None
    parameters: dict[str, Any] = Field(default_factory=dict)
    inputs: list[TensorIn]
    outputs: list[OutputIn] | None = None


@dataclass(frozen=True)
class Infer:
    """One decoded infer request: the completion job, the request id and which outputs go back in binary."""

    job: Job
    id: str | None
    binary_outputs: dict[str, bool]  # output name -> in binary


def split_body(body: bytes, header_length: str | None) -> tuple[bytes, bytes]:
    """(JSON part, binary part) of a request body; the whole body is JSON without the header."""
    if header_length is None:
        return body, b""
    text = header_length.strip()
    # ASCII digits only: str.isdigit() is also true of '²' (a latin-1 header byte), which int() then refuses
    if not (text.isascii() and text.isdigit()) or int(text) > len(body):
        raise MalformedInput(f"{HEADER_LENGTH}: expected the JSON part's length in bytes, an integer from 0 to the "
                             f"body's {len(body)}, got {brief(header_length)}")
    n = int(text)
    return body[:n], body[n:]


def _flat_numbers(data: Any, name: str) -> np.ndarray:
    """A JSON tensor's ``data`` (flat or nested lists of numbers) as a flat float64 array; InvalidInput when it
    holds anything else (numpy alone would read "1.5" and true as numbers)."""
    level = data if isinstance(data, list) else [data]
    while any(isinstance(v, list) for v in level):  # one nesting level per pass; the parser bounds the depth
        level = [w for v in level for w in (v if isinstance(v, list) else (v,))]
    kinds = {type(v) for v in level} - {int, float}
    if kinds:
        raise InvalidInput(f"{name}.data: expected numbers, got values of JSON type "
                           f"{', '.join(sorted(JSON_TYPE_NAMES.get(k, k.__name__) for k in kinds))}")
    try:
        with np.errstate(over="ignore"):
            return np.array(level, dtype=np.float64)
    except OverflowError as e:  # an integer beyond float64's range
        raise InvalidInput(f"{name}.data: a number beyond float64's range ({e})") from e


def _tensor_values(t: TensorIn, binary: bytes, offset: int) -> tuple[np.ndarray, int]:
    """The flat values of tensor ``t`` and the binary offset after it."""
    dtype = DTYPES[t.datatype]
    count = math.prod(t.shape)
    size = t.parameters.get("binary_data_size")
    if size is None:
        if t.data is None:
            raise InvalidInput(f"inputs.{t.name}: expected its values in 'data' or, in binary, a "
                               f"'binary_data_size' parameter; got neither")
        # the tensor holds values of its datatype, as its binary form does: JSON numbers are rounded to it (an FP16
        # tensor's 0.1 is float16's 0.0999755859375 either way); a finite number beyond its datatype's range is
        # refused here, by that datatype's name
        numbers = _flat_numbers(t.data, f"inputs.{t.name}")
        with np.errstate(over="ignore"):
            values = numbers.astype(dtype).astype(np.float64)
        beyond = np.isfinite(numbers) & ~np.isfinite(values)
        if beyond.any():
            i = int(np.flatnonzero(beyond)[0])
            raise InvalidInput(f"inputs.{t.name}.data: {numbers[i]:g} (value {i}) is beyond {t.datatype}'s range "
                               f"(+-{float(np.finfo(dtype).max):g})")
    else:
        if t.data is not None:
            raise InvalidInput(f"inputs.{t.name}: has both 'data' and 'binary_data_size'; give one")
        if not isinstance(size, int) or isinstance(size, bool) or size != count * dtype.itemsize:
            raise InvalidInput(f"inputs.{t.name}.parameters.binary_data_size: expected {count * dtype.itemsize} "
                               f"({count} {t.datatype} values of shape {brief(t.shape)}), got {brief(size)}")
        if offset + size > len(binary):
            raise MalformedInput(f"inputs.{t.name}: {size} bytes of binary data declared, but only "
                                 f"{len(binary) - offset} follow the JSON")
        values = np.frombuffer(binary, dtype=dtype, count=count, offset=offset).astype(np.float64)
        offset += size
    if values.size != count:
        raise InvalidInput(f"inputs.{t.name}: shape {brief(t.shape)} holds {count} values, 'data' has {values.size}")
    return values, offset


def _check_tensor(t: TensorIn, max_points: int) -> None:
    """Name, datatype, shape and parameters of one input, before its data is read."""
    if t.name not in INPUTS:
        raise InvalidInput(f"inputs: unknown tensor {brief(t.name)}; this model takes {list(INPUTS)}")
    if t.datatype not in DTYPES:
        raise InvalidInput(f"inputs.{t.name}.datatype: expected one of {list(DTYPES)}, got {brief(t.datatype)}")
    extra = sorted(set(t.parameters) - {"binary_data_size"})
    if extra:
        raise InvalidInput(f"inputs.{t.name}.parameters: unknown {', '.join(brief(k) for k in extra)}; "
                           f"only 'binary_data_size' is read")
    shape = t.shape
    if any(d < 0 for d in shape):
        raise InvalidInput(f"inputs.{t.name}.shape: expected sizes >= 0, got {brief(shape)}")
    if t.name == "points":
        if not (len(shape) == 2 or (len(shape) == 3 and shape[0] == 1)) or shape[-1] != 3:
            raise InvalidInput(f"inputs.points.shape: expected [N, 3] or [1, N, 3], got {brief(shape)}")
        if shape[-2] < 1:
            raise InvalidInput(f"inputs.points.shape: expected at least one point (N >= 1), got {brief(shape)}")
        if shape[-2] > max_points:
            raise TooManyPoints(f"inputs.points: {shape[-2]} points, at most {max_points} are accepted")
    elif shape not in ([7], [1, 7]):
        raise InvalidInput(f"inputs.box.shape: expected [7] (cx, cy, cz, l, w, h, yaw) or [1, 7], got {brief(shape)}")


def _flag(value: Any, name: str) -> bool:
    if not isinstance(value, bool):
        raise InvalidInput(f"{name}: expected true or false, got {brief(value)}")
    return value


def _outputs(req: InferRequest) -> dict[str, bool]:
    params = req.parameters
    default = _flag(params.get("binary_data_output", False), "parameters.binary_data_output")
    if not req.outputs:  # absent or empty: every output, as Triton and KServe answer an empty "outputs" list
        return dict.fromkeys(OUTPUTS, default)
    chosen: dict[str, bool] = {}
    for out in req.outputs:
        if out.name not in OUTPUTS:
            raise InvalidInput(f"outputs: unknown output {brief(out.name)}; this model gives {list(OUTPUTS)}")
        if out.name in chosen:
            raise InvalidInput(f"outputs: {out.name!r} asked for twice")
        extra = sorted(set(out.parameters) - {"binary_data"})
        if extra:
            raise InvalidInput(f"outputs.{out.name}.parameters: unknown {', '.join(brief(k) for k in extra)}; "
                               f"only 'binary_data' is read")
        chosen[out.name] = _flag(out.parameters.get("binary_data", default), f"outputs.{out.name}.binary_data")
    return chosen


def decode_infer(body: bytes, header_length: str | None, max_points: int, model: str,
                 default_points: int = OUTPUT_POINTS) -> Infer:
    """An infer request body (and its ``Inference-Header-Content-Length``, if any) -> Infer for ``model``."""
    head, binary = split_body(body, header_length)
    check_json_values(head, max_points)
    obj = load_json(head)
    if not isinstance(obj, dict):
        raise InvalidInput(f"body: expected a JSON object with 'inputs' (an inference request), got a "
                           f"{type(obj).__name__}")
    try:
        req = InferRequest.model_validate(obj)
    except ValidationError as e:
        raise InvalidInput(validation_message(list(e.errors()))) from e
    unknown = sorted(set(req.parameters) - set(REQUEST_PARAMETERS))
    if unknown:
        raise InvalidInput(f"parameters: unknown {', '.join(brief(k) for k in unknown)}; this server reads "
                           f"{list(REQUEST_PARAMETERS)}")
    num_points = req.parameters.get("num_points", default_points)
    if isinstance(num_points, float) and num_points.is_integer():  # 16.0, as /complete's JSON body takes it
        num_points = int(num_points)
    if not isinstance(num_points, int) or isinstance(num_points, bool) or num_points < 1:
        raise InvalidInput(f"parameters.num_points: expected an integer >= 1 (at most the model's dense output "
                           f"size), got {brief(num_points)}")
    names = [t.name for t in req.inputs]
    for t in req.inputs:
        _check_tensor(t, max_points)
        if names.count(t.name) > 1:
            raise InvalidInput(f"inputs: {t.name!r} given {names.count(t.name)} times")
    if "points" not in names:
        raise InvalidInput("inputs: the 'points' tensor ([N, 3]) is required")
    values: dict[str, np.ndarray] = {}
    offset = 0
    for t in req.inputs:  # binary tensors follow the JSON in the order the inputs list them
        values[t.name], offset = _tensor_values(t, binary, offset)
    if offset != len(binary):
        raise MalformedInput(f"body: {len(binary) - offset} bytes after the JSON and the declared binary tensors; "
                             f"expected exactly the sum of the inputs' binary_data_size")
    points = check_points(values["points"].reshape(-1, 3), max_points, "inputs.points")
    box = None
    if "box" in values:
        try:
            box = Box3D.from_array(values["box"])
        except ValueError as e:
            raise InvalidInput(f"inputs.box: {e}") from e
    return Infer(Job(points, box, model, num_points), req.id, _outputs(req))


def encode_infer(result: CompletionResult, infer: Infer) -> tuple[bytes, dict[str, str]]:
    """The answer body and its headers (``Inference-Header-Content-Length`` when binary data follows)."""
    import orjson

    points = np.ascontiguousarray(result.points, dtype="<f4")
    out: dict[str, Any] = {"name": "points", "datatype": "FP32", "shape": list(points.shape)}
    binary = infer.binary_outputs.get("points", False)
    if binary:
        out["parameters"] = {"binary_data_size": points.nbytes}
    else:
        out["data"] = points.reshape(-1)
    answer: dict[str, Any] = {"model_name": result.model, "model_version": result.version}
    if infer.id is not None:
        answer["id"] = infer.id
    answer["parameters"] = {"frame": result.frame, "input_points": result.input_points,
                            "fidelity": result.fidelity}
    answer["outputs"] = [out] if "points" in infer.binary_outputs else []
    head = orjson.dumps(answer, option=orjson.OPT_SERIALIZE_NUMPY)
    if not binary:
        return head, {"Content-Type": "application/json"}
    return head + points.tobytes(), {"Content-Type": "application/octet-stream", HEADER_LENGTH: str(len(head))}
