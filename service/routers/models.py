"""``GET /v2/models`` and ``GET /v2/models/{name}[/versions/{version}]``: what is loaded, from
``models/manifest.json``. A model's answer is the Open Inference Protocol's model metadata (what a Triton or KServe
client's ``get_model_metadata`` reads) with the manifest's fields beside it."""

from __future__ import annotations

from typing import Any

from fastapi import APIRouter, Request

from service.deps import ApiKey, RuntimeDep
from service.errors import NotFound, ProtocolErrorResponse, brief, responses
from service.schemas import ModelInfo, ModelList, TensorMetadata

router = APIRouter(tags=["models"], dependencies=[ApiKey])

DATATYPES = {"float16": "FP16", "float32": "FP32", "float64": "FP64", "int32": "INT32", "int64": "INT64",
             "uint8": "UINT8", "bool": "BOOL"}
# what POST /v2/models/{name}/infer takes and gives for a completion model (service.oip); box is optional
INFER_INPUTS = [TensorMetadata(name="points", datatype="FP32", shape=[-1, 3]),
                TensorMetadata(name="box", datatype="FP32", shape=[7])]
INFER_OUTPUTS = [TensorMetadata(name="points", datatype="FP32", shape=[-1, 3])]


def graph_tensors(spec: dict[str, Any]) -> list[TensorMetadata]:
    """The manifest's ``{name: {"dtype", "shape"}}`` as protocol tensors: a named dimension ("N") becomes -1."""
    return [TensorMetadata(name=name, datatype=DATATYPES.get(str(t.get("dtype")), str(t.get("dtype")).upper()),
                           shape=[d if isinstance(d, int) else -1 for d in t.get("shape", [])])
            for name, t in spec.items()]


def _info(name: str, entry: dict[str, Any]) -> ModelInfo:
    version = str(entry.get("version", "0"))
    if entry.get("task") == "completion":  # served through the protocol: its infer route's tensors
        inputs, outputs = INFER_INPUTS, INFER_OUTPUTS
    else:  # a scene model, used inside /reconstruct-scene: its graph's tensors
        inputs, outputs = graph_tensors(entry.get("inputs", {})), graph_tensors(entry.get("outputs", {}))
    fields: dict[str, Any] = {k: entry.get(k) for k in ("task", "arch", "file", "sha256", "frame", "max_input_points",
                                                        "default_output_points", "training_data")}
    return ModelInfo(name=name, versions=[version], inputs=inputs, outputs=outputs, version=version,
                     graph={"inputs": entry.get("inputs", {}), "outputs": entry.get("outputs", {})},
                     metrics=entry.get("metrics") or {}, **fields)


@router.get("/v2/models", response_model=ModelList, responses=responses(401, 503), summary="The loaded models")
def list_models(runtime: RuntimeDep) -> ModelList:
    return ModelList(models=[_info(n, runtime.model_entry(n)) for n in runtime.model_names()])


# its errors come in the protocol's shape (service.errors._OIP_ROUTE), as the ready and infer routes' do
_ERRORS = responses(401, 404, 503, model=ProtocolErrorResponse)


@router.get("/v2/models/{name}", response_model=ModelInfo, responses=_ERRORS,
            summary="One model: the protocol's metadata, then version, sha256, graph, frame, metrics")
@router.get("/v2/models/{name}/versions/{version}", response_model=ModelInfo, include_in_schema=False,
            responses=_ERRORS)
def get_model(name: str, request: Request, runtime: RuntimeDep) -> ModelInfo:
    info = _info(name, runtime.model_entry(name))
    version = request.path_params.get("version")
    if version is not None and version != info.version:
        raise NotFound(f"model {name!r}: no version {brief(version)}; the loaded version is {info.version!r}")
    return info
