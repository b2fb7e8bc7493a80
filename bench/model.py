"""The model alone: ONNX Runtime vs PyTorch eager on the same S2U-Net weights, and the full CompletionPipeline.

The torch module is rebuilt from the manifest entry's `config` with `model_core.train.completion.build_model`.
Its weights come from the training checkpoint when that checkpoint is the one that was exported (outputs agree
with ONNX Runtime to `PARITY_TOL`), otherwise from the ONNX file's own initializers, copied back by name; either
way the two runtimes are checked to agree to `PARITY_TOL` before anything is timed.
"""

from __future__ import annotations

import json
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from bench.stats import summarize
from model_core.nets.onnx_weights import state_dict_from_onnx

PARITY_TOL = 1e-4
CHECKPOINTS = ("runs/s2unet_v4/last.pt", "runs/s2unet_v3/last.pt", "runs/s2unet_v2/last.pt",
               "runs/s2unet/last.pt")  # stage 4, 3, 2, 1


def time_runs(fn: Callable[[], Any], runs: int, warmup: int = 2) -> list[float]:
    """Wall times (ms) of `runs` calls of `fn` after `warmup` untimed calls."""
    return time_interleaved({"fn": fn}, runs, warmup)["fn"]


def _ort_session(path: Path, threads: int):
    import onnxruntime as ort

    opts = ort.SessionOptions()
    opts.intra_op_num_threads = threads
    opts.inter_op_num_threads = 1
    return ort.InferenceSession(str(path), opts, providers=["CPUExecutionProvider"])


def _max_diff(a: list[np.ndarray], b: list[np.ndarray]) -> float:
    return max(float(np.abs(x - y).max()) for x, y in zip(a, b, strict=True))


def torch_module(entry: dict, onnx_path: Path, session, x: np.ndarray, root: Path):
    """(module, weights source, max |ORT - torch|) for the manifest `entry`, weights checked against ONNX."""
    import torch

    from model_core.train.completion import build_model

    ref = session.run(["coarse", "dense"], {"points": x})
    tried = []
    for rel in CHECKPOINTS:
        path = root / rel
        if not path.exists():
            continue
        try:
            ckpt = torch.load(path, map_location="cpu", weights_only=True)
            net = build_model(entry["arch"], entry["config"])
            net.load_state_dict(ckpt["model"])
        except Exception as e:  # a checkpoint of another config: fall back
            tried.append(f"{rel}: {type(e).__name__}: {e}")
            continue
        with torch.inference_mode():
            diff = _max_diff(ref, [t.numpy() for t in net.eval()(torch.from_numpy(x))])
        if diff <= PARITY_TOL:
            return net.eval(), f"checkpoint {rel}", diff
        tried.append(f"{rel}: outputs differ from {onnx_path.name} by {diff:.2e} (not the exported weights)")
    net = build_model(entry["arch"], entry["config"])
    weights = state_dict_from_onnx(onnx_path, net.state_dict())
    net.load_state_dict({k: torch.from_numpy(np.array(v)) for k, v in weights.items()})
    with torch.inference_mode():
        diff = _max_diff(ref, [t.numpy() for t in net.eval()(torch.from_numpy(x))])
    if diff > PARITY_TOL:
        raise RuntimeError(f"parity: torch rebuilt from {onnx_path.name} differs from ONNX Runtime by {diff:.2e}")
    source = f"ONNX initializers of {onnx_path.name}" + (f" ({'; '.join(tried)})" if tried else "")
    return net, source, diff


def time_interleaved(fns: dict[str, Callable[[], Any]], runs: int, warmup: int = 2) -> dict[str, list[float]]:
    """Wall times (ms) of each function, called in turn `runs` times (after `warmup` untimed rounds), so that a
    drift in the machine's load hits every function alike. Round i starts at the i-th function (a rotation), so
    over len(fns) rounds each one takes every position in the round equally often. With two functions each also
    follows the other equally often; with more, within a round a function always follows the same one (the one
    before it in `fns`, cyclically), so what that one leaves behind (e.g. the cache) is not shared out evenly."""
    if runs < 1:
        raise ValueError(f"runs: expected >= 1, got {runs}")
    for _ in range(warmup):
        for fn in fns.values():
            fn()
    keys = list(fns)
    out: dict[str, list[float]] = {k: [] for k in keys}
    for i in range(runs):
        for k in keys[i % len(keys):] + keys[:i % len(keys)]:
            t0 = time.perf_counter()
            fns[k]()
            out[k].append((time.perf_counter() - t0) * 1e3)
    return out


def ort_vs_eager(models_dir: Path, root: Path, points: np.ndarray, threads: int, runs: int,
                 name: str = "s2unet") -> dict:
    """Median ONNX Runtime and PyTorch eager times of one forward pass on `points` (N, 3), same threads, timed in
    turn; with the int8 quantisation of the same model (`<name>_int8`, export/quantize.py) when it is shipped."""
    import torch

    entries = json.loads((models_dir / "manifest.json").read_text())["models"]
    entry = entries[name]
    path = models_dir / entry["file"]
    x = points[None].astype(np.float32)  # (1, N, 3)
    torch.set_num_threads(threads)
    session = _ort_session(path, threads)
    net, source, diff = torch_module(entry, path, session, x, root)
    tx = torch.from_numpy(x)

    def eager() -> None:
        with torch.inference_mode():
            net(tx)

    fns = {"ort_ms": lambda: session.run(["coarse", "dense"], {"points": x}), "eager_ms": eager}
    int8 = entries.get(f"{name}_int8")
    out: dict[str, Any] = {}
    if int8 is not None and int8.get("quantized_from", {}).get("sha256") == entry["sha256"]:
        quant = _ort_session(models_dir / int8["file"], threads)
        fns["ort_int8_ms"] = lambda: quant.run(["coarse", "dense"], {"points": x})
        dense = session.run(["dense"], {"points": x})[0]
        out["int8"] = {"model": f"{name}_int8", "file": int8["file"],
                       "mean_abs_diff": float(np.abs(quant.run(["dense"], {"points": x})[0] - dense).mean())}
    times = time_interleaved(fns, runs)
    return {"model": name, "version": entry.get("version"), "input_points": int(len(points)), "threads": threads,
            "runs": runs, "weights": source, "max_abs_diff": diff, "torch_threads": torch.get_num_threads(),
            **{k: summarize(v) for k, v in times.items()}, **out}


def load_pipeline(models_dir: Path, threads: int, name: str = "s2unet"):
    """A warmed-up CompletionPipeline with only model `name`, `threads` ONNX Runtime threads (as the server)."""
    from model_core.pipelines.completion import CompletionPipeline

    pipe = CompletionPipeline(models_dir, threads=threads, names=(name,))
    pipe.warmup()
    return pipe


def time_pipeline(pipe, points: np.ndarray, runs: int, num_points: int = 16384, name: str = "s2unet") -> dict:
    """Summary (ms) of CompletionPipeline.complete on `points` (N, 3): input FPS cap, ONNX Runtime, FPS to
    `num_points`, fidelity; the model-only reference of the end-to-end ratios."""
    return summarize(time_runs(lambda: pipe.complete(points, model=name, num_points=num_points), runs))
