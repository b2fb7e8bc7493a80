"""``GET /v2/models`` and ``GET /v2/models/{name}``: what is loaded, from ``models/manifest.json``."""

from __future__ import annotations

from typing import Any

from fastapi import APIRouter

from service.deps import ApiKey, RuntimeDep
from service.errors import responses
from service.schemas import ModelInfo, ModelList

router = APIRouter(tags=["models"], dependencies=[ApiKey])


def _info(name: str, entry: dict[str, Any]) -> ModelInfo:
    fields: dict[str, Any] = {k: entry.get(k) for k in ("task", "arch", "file", "sha256", "inputs", "outputs",
                                                        "frame", "max_input_points", "default_output_points",
                                                        "training_data")}
    return ModelInfo(name=name, version=str(entry.get("version", "0")), metrics=entry.get("metrics") or {}, **fields)


@router.get("/v2/models", response_model=ModelList, responses=responses(401, 503), summary="The loaded models")
def list_models(runtime: RuntimeDep) -> ModelList:
    return ModelList(models=[_info(n, runtime.model_entry(n)) for n in runtime.model_names()])


@router.get("/v2/models/{name}", response_model=ModelInfo, responses=responses(401, 404, 503),
            summary="One model: version, sha256, inputs, outputs, frame, metrics")
def get_model(name: str, runtime: RuntimeDep) -> ModelInfo:
    return _info(name, runtime.model_entry(name))
