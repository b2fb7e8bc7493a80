"""The models folder: its ``manifest.json`` (every shipped model's file, sha256, task and input/output spec), the
files' checksums and the ONNX Runtime sessions opened from them. Used by both pipelines, the exporters, the
trainers (a warm start from an exported file), the CLI and the service."""

from __future__ import annotations

import hashlib
import json
from pathlib import Path
from typing import Any

MANIFEST = "manifest.json"
# what an entry's "task" may be: a completion network, or one of the scene pipeline's three (in its order)
SCENE_TASKS = ("scene-detector", "scene-encoder", "scene-decoder")
TASKS = ("completion", *SCENE_TASKS)


class ModelLoadError(RuntimeError):
    """A shipped model is missing, corrupt or does not match its manifest entry."""


def sha256_file(path: str | Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


MANIFEST_SHAPE = '{"models": {name: {"task": ..., "file": ..., "sha256": ...}}}'


def read_manifest(models_dir: str | Path) -> dict[str, Any]:
    """The manifest of ``models_dir``, its structure checked: ModelLoadError naming what is wrong (no file, not
    JSON, no "models" object, an entry without its "file" and "sha256" strings)."""
    path = Path(models_dir) / MANIFEST
    if not path.is_file():
        raise ModelLoadError(f"models: no {MANIFEST} in {Path(models_dir).resolve()}")
    try:
        data = json.loads(path.read_bytes().decode("utf-8"))
    except UnicodeDecodeError as e:
        raise ModelLoadError(f"models: {path} is not UTF-8 text ({e.reason} at byte {e.start}); expected JSON") from e
    except json.JSONDecodeError as e:
        raise ModelLoadError(f"models: {path} is not valid JSON ({e})") from e
    models = data.get("models") if isinstance(data, dict) else None
    if not isinstance(models, dict):
        raise ModelLoadError(f"models: {path} has no \"models\" object; expected {MANIFEST_SHAPE}")
    for name, entry in models.items():
        named = isinstance(entry, dict) and all(isinstance(entry.get(k), str) and entry[k] for k in ("file", "sha256"))
        if not named:
            raise ModelLoadError(f"models: {path}: model {name!r} is not an object with \"file\" and \"sha256\" "
                                 f"strings; expected {MANIFEST_SHAPE}")
        if entry.get("task") not in TASKS:  # a missing or misspelled task left the model out without a word
            raise ModelLoadError(f"models: {path}: model {name!r} has task {entry.get('task')!r}; expected one of "
                                 f"{list(TASKS)}")
        if entry["task"] in SCENE_TASKS and not isinstance(entry.get("config"), dict):
            raise ModelLoadError(f"models: {path}: scene model {name!r} has no \"config\" object (its network's "
                                 "sizes, which the scene pipeline reads)")
        if entry["task"] == "completion":
            try:
                sizes = int(entry["outputs"]["dense"]["shape"][1]), int(entry.get("max_input_points", 4096))
            except (KeyError, IndexError, TypeError, ValueError):
                sizes = (0, 0)
            if min(sizes) < 1:
                raise ModelLoadError(f"models: {path}: completion model {name!r} needs outputs.dense.shape [1, M, 3] "
                                     "and a max_input_points, both >= 1")
    return data


def open_session(name: str, entry: dict[str, Any], models_dir: str | Path, threads: int = 2) -> Any:
    """An ONNX Runtime CPU session of manifest entry ``name``; ModelLoadError when its file is missing, does not
    match the manifest's sha256, or onnxruntime cannot load it."""
    import onnxruntime as ort

    path = Path(models_dir) / entry["file"]
    if not path.exists():
        raise ModelLoadError(f"model {name!r}: file {path} is missing")
    if not path.is_file():
        raise ModelLoadError(f"model {name!r}: {path} is not a file; expected the model's ONNX file")
    try:
        digest = sha256_file(path)
    except OSError as e:
        raise ModelLoadError(f"model {name!r}: cannot read {path} ({e.strerror or e})") from e
    if digest != entry.get("sha256"):
        raise ModelLoadError(f"model {name!r}: sha256 of {path} is {digest}, manifest says {entry.get('sha256')}")
    opts = ort.SessionOptions()
    opts.intra_op_num_threads = threads
    opts.inter_op_num_threads = 1
    try:
        return ort.InferenceSession(str(path), opts, providers=["CPUExecutionProvider"])
    except Exception as e:  # onnxruntime raises its own exception types for corrupt files
        raise ModelLoadError(f"model {name!r}: onnxruntime cannot load {path}: {e}") from e


def run_session(name: str, session: Any, outputs: list[str] | None, feeds: dict[str, Any]) -> list[Any]:
    """``session.run(outputs, feeds)`` of model ``name``, its inputs already checked by the pipeline: whatever
    onnxruntime raises then (a graph that is not the manifest's, an input it lacks; also its ValueError) is the
    model's fault, a RuntimeError naming it (a 500 in the service, not the caller's 422)."""
    try:
        return session.run(outputs, feeds)
    except Exception as e:  # onnxruntime's own exception types, and ValueError for a missing or unknown input
        raise RuntimeError(f"model {name!r}: onnxruntime failed on a checked input ({type(e).__name__}: {e})") from e
