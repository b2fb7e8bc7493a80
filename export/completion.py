"""Checkpoint -> ONNX for the completion networks, with an ONNX Runtime vs PyTorch parity check and a manifest entry.

The graph takes `points` (1, N, 3) float32 with N dynamic (any N >= 1) and returns `coarse` (1, P, 3) and `dense`
(1, M_dense, 3); farthest point sampling to the requested output size is done by the pipeline, outside the graph.
"""

from __future__ import annotations

import json
import os
import shutil
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

from model_core.pipelines.manifest import MANIFEST, sha256_file

PARITY_SIZES = (1, 37, 2048, 10000)


def export_onnx(model: nn.Module, path: str | Path, opset: int = 17) -> Path:
    """Write `model` (eval mode) to ONNX with a dynamic number of input points.

    Constant folding is left to ONNX Runtime (it folds at session start, so the runtime graph and its speed are the
    same): the file then holds every parameter once, under its `state_dict` name and shape, and the torch module
    can be rebuilt from the ONNX file alone (model_core.nets.onnx_weights.state_dict_from_onnx), e.g. where the training
    checkpoint is not at hand. Folded by the exporter, weights that the forward pass slices or reshapes (the split
    first layers, the (1 x r) down-feature kernel) would be stored only in their derived forms.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    example = torch.randn(1, 64, 3) * 0.2
    torch.onnx.export(
        model.eval(),
        (example,),
        str(path),
        input_names=["points"],
        output_names=["coarse", "dense"],
        dynamic_axes={"points": {1: "N"}},
        opset_version=opset,
        dynamo=False,
        do_constant_folding=False,
    )
    return path


def parity(
    model: nn.Module, path: str | Path, sizes: tuple[int, ...] = PARITY_SIZES, seed: int = 0
) -> dict[int, float]:
    """Max abs difference between ONNX Runtime and PyTorch outputs, per input size."""
    import onnxruntime as ort

    session = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    rng = np.random.default_rng(seed)
    diffs = {}
    for n in sizes:
        x = (rng.normal(size=(1, n, 3)) * [0.25, 0.1, 0.1]).astype(np.float32)
        ort_out = session.run(["coarse", "dense"], {"points": x})
        with torch.no_grad():
            torch_out = model.eval()(torch.from_numpy(x))
        diffs[n] = max(float(np.abs(a - b.numpy()).max()) for a, b in zip(ort_out, torch_out, strict=True))
    return diffs


def manifest_entry(
    name: str,
    model: nn.Module,
    onnx_path: Path,
    ckpt: dict,
    version: str,
    metrics: dict | None,
    parity_diffs: dict[int, float],
) -> dict[str, Any]:
    cfg = model.config_dict()
    num_dense = cfg["num_coarse"] * (cfg["up_ratio"] if cfg["arch"] == "s2unet" else cfg["grid_size"] ** 2)
    return {
        "task": "completion",
        "arch": cfg["arch"],
        "version": version,
        "file": onnx_path.name,
        "sha256": sha256_file(onnx_path),
        "bytes": onnx_path.stat().st_size,
        "config": cfg,
        "inputs": {"points": {"dtype": "float32", "shape": [1, "N", 3], "frame": "canonical"}},
        "outputs": {
            "coarse": {"dtype": "float32", "shape": [1, cfg["num_coarse"], 3]},
            "dense": {"dtype": "float32", "shape": [1, num_dense, 3]},
        },
        "frame": "canonical object frame (PCN KITTI normalisation, docs/conventions.md)",
        "max_input_points": 4096,
        "default_output_points": 16384,
        "training_data": (ckpt.get("data") or {}).get("version", "unknown"),
        "training": {"steps": ckpt.get("step"), "config": ckpt.get("train_config")},
        "parity_max_abs_diff": {str(k): v for k, v in parity_diffs.items()},
        "metrics": metrics or {},
    }


def metrics_for(result: dict[str, Any], name: str, source: str = "docs/results/completion.json") -> dict[str, Any]:
    """The headline numbers of one model from an evaluation JSON (`python -m model_core.evaluate completion`),
    read from the file `source`."""
    if not isinstance(result, dict):
        raise ValueError(f"metrics: {source} holds a {type(result).__name__}; expected the JSON object written by "
                         "`python -m model_core.evaluate completion`")
    out: dict[str, Any] = {"source": source}
    syn = result.get("synthetic", {}).get("summary", {}).get(name)
    if syn:
        out["synthetic_test"] = syn["all"]
    real = result.get("real", {}).get("summary", {}).get(name)
    if real:
        out["real"] = real
    reg = {noise: r["summary"][name] for noise, r in result.get("registration", {}).items() if name in r["summary"]}
    if reg:
        out["registration"] = reg
    return out


def check_target(models_dir: Path, name: str, file: str, task: str, arch: str | None = None) -> None:
    """Raise ``ValueError`` before an export when writing ``file`` as entry ``name`` of ``models_dir``'s manifest would
    mix models: the file belongs to another entry, or entry ``name`` is another task's (or, when ``arch`` is given,
    another architecture's)."""
    path = models_dir / MANIFEST
    if not path.exists():
        return
    from model_core.train.checks import read_json

    manifest = read_json(path, "manifest")
    entries = manifest.get("models", {}) if isinstance(manifest, dict) else None
    if not isinstance(entries, dict):
        raise ValueError(f"models: {path} is not a manifest (expected a JSON object whose \"models\" is an object of "
                         "entries); fix or move it before exporting into that folder")
    owners = sorted(k for k, e in entries.items() if k != name and isinstance(e, dict) and e.get("file") == file)
    if owners:
        raise ValueError(f"out: {models_dir / file} is the file of manifest entry {owners[0]!r}; expected a file of "
                         f"its own for {name!r} (e.g. --out {models_dir / (name + '.onnx')})")
    old = entries.get(name)
    if isinstance(old, dict) and (old.get("task") != task or (arch and old.get("arch") != arch)):
        want = f"a {task} entry of arch {arch!r}" if arch else f"a {task} entry"
        raise ValueError(f"name: manifest entry {name!r} is a {old.get('task')} model (arch {old.get('arch')!r}); "
                         f"expected {want} to replace (or another name or models folder)")


def update_manifest(models_dir: Path, name: str, entry: dict[str, Any]) -> Path:
    """Set entry ``name`` of ``models_dir``'s manifest.json, written beside it and renamed into place: a write that
    fails (a full disk) or is interrupted leaves the old manifest, whose other entries the service still loads."""
    return set_entries(models_dir, {name: entry})


def set_entries(models_dir: Path, entries: dict[str, dict[str, Any]]) -> Path:
    """Set several entries of ``models_dir``'s manifest.json in one atomic write (see :func:`update_manifest`).
    The read-modify-write holds an exclusive lock on the folder, so two exports into one folder at once both keep
    their entries (without it, the later write dropped the earlier one's)."""
    import fcntl

    from model_core.cli import write_atomic

    path = models_dir / MANIFEST
    fd = os.open(models_dir, os.O_RDONLY)  # the folder's own lock: no lock file left among the models
    try:
        fcntl.flock(fd, fcntl.LOCK_EX)
        manifest = json.loads(path.read_text()) if path.exists() else {"models": {}}
        manifest.setdefault("models", {}).update(entries)
        write_atomic(path, json.dumps(manifest, indent=2) + "\n")
    finally:
        os.close(fd)  # (closing releases the lock)
    return path


@contextmanager
def installing(moves: list[tuple[Path, Path]]) -> Iterator[None]:
    """Move each staged file ``(source, target)`` onto its target, then run the block (which writes the manifest
    entries); when a move or the block fails, every target is put back as it was (its previous file, or none), so
    a models folder's files never disagree with the sha256 of its manifest."""
    done: list[tuple[Path, Path | None]] = []
    try:
        for source, target in moves:
            backup = None
            if target.exists():
                backup = target.with_name(f".{target.name}.{os.getpid()}.bak")
                try:
                    os.link(target, backup)  # the previous file, kept under a second name
                except OSError:  # a filesystem without hard links
                    shutil.copy2(target, backup)
            done.append((target, backup))
            os.replace(source, target)
        yield
    except BaseException:
        for target, backup in reversed(done):
            if backup is None:
                target.unlink(missing_ok=True)
            else:
                os.replace(backup, target)
        raise
    finally:
        for _, backup in done:
            if backup is not None:
                backup.unlink(missing_ok=True)


def export_completion(
    checkpoint: str | Path,
    out: str | Path,
    name: str | None = None,
    version: str = "1",
    metrics_file: str | Path | None = None,
) -> dict[str, Any]:
    """Export one checkpoint to `out` (an .onnx path inside the models folder) and record it in the manifest.

    Everything is checked before the file is written (the checkpoint, `out`, the metrics file, the manifest entry),
    and the graph is written beside `out` and moved over it only once its parity check has passed, so a failed
    export leaves the models folder and its manifest as they were."""
    from model_core.train.checks import read_json
    from model_core.train.completion import load_checkpoint

    out = Path(out)
    if out.suffix != ".onnx":
        raise ValueError(f"out: expected a path ending in .onnx, got {out}")
    if out.is_dir():
        raise ValueError(f"out: {out} is a folder; expected a path ending in .onnx")
    model, ckpt = load_checkpoint(checkpoint)
    arch = model.config_dict()["arch"]
    name = name or arch
    result = read_json(metrics_file, "metrics") if metrics_file else None
    metrics = metrics_for(result, name, str(metrics_file)) if metrics_file else None
    check_target(out.parent, name, out.name, "completion", arch)
    tmp = out.with_name(f".{out.stem}.tmp.onnx")
    try:
        export_onnx(model, tmp)
        diffs = parity(model, tmp)
        worst = max(diffs.values())
        if worst > 1e-4:
            raise RuntimeError(f"parity: ONNX Runtime and PyTorch differ by {worst:.2e} (> 1e-4): {diffs}")
        with installing([(tmp, out)]):  # the old file comes back if the manifest cannot be written
            entry = manifest_entry(name, model, out, ckpt, version, metrics, diffs)
            update_manifest(out.parent, name, entry)
    finally:
        tmp.unlink(missing_ok=True)
    return entry
