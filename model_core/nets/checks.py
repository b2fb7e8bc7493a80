"""Argument checks for the networks' public forward passes: a bad shape or dtype fails at once with a ValueError
that names the argument, instead of a deep torch error (or, for a batch-size mismatch, a silent broadcast).

The checks read shapes and dtypes only, never tensor values, and are skipped while the network is being traced for
ONNX export (sizes are traced as tensors there; the exported graph declares its own input shapes), so they add
nothing to the graph and change nothing a network computes.
"""

from __future__ import annotations

import torch


def _tracing() -> bool:
    return torch.jit.is_tracing() or torch.onnx.is_in_onnx_export()


def check_cloud(name: str, x: object, width: int, dtype: torch.dtype, batch: int | None = None) -> None:
    """`x` must be a (B, N, width) tensor of `dtype` (the network's own) with N >= 1, and B = `batch` if given."""
    if _tracing():
        return
    if not isinstance(x, torch.Tensor):
        raise ValueError(f"{name}: expected a torch.Tensor, got {type(x).__name__}")
    if x.dim() != 3 or x.shape[2] != width or x.shape[1] < 1:
        raise ValueError(f"{name}: expected shape (B, N >= 1, {width}), got {tuple(x.shape)}")
    if batch is not None and x.shape[0] != batch:
        raise ValueError(f"{name}: expected batch size {batch} (as the other inputs), got {x.shape[0]}")
    if x.dtype != dtype:
        raise ValueError(f"{name}: expected dtype {dtype} (the network's weights), got {x.dtype}")


def check_rows(name: str, x: object, width: int, dtype: torch.dtype, batch: int) -> None:
    """`x` must be a (batch, width) tensor of `dtype` (one vector per sample)."""
    if _tracing():
        return
    if not isinstance(x, torch.Tensor):
        raise ValueError(f"{name}: expected a torch.Tensor, got {type(x).__name__}")
    if tuple(x.shape) != (batch, width):
        raise ValueError(f"{name}: expected shape ({batch}, {width}) (B as the points), got {tuple(x.shape)}")
    if x.dtype != dtype:
        raise ValueError(f"{name}: expected dtype {dtype} (the network's weights), got {x.dtype}")


def check_indices(name: str, x: object, shape: tuple[int, ...]) -> None:
    """`x` must be an int64 tensor of exactly `shape`."""
    if _tracing():
        return
    if not isinstance(x, torch.Tensor):
        raise ValueError(f"{name}: expected a torch.Tensor, got {type(x).__name__}")
    if tuple(x.shape) != shape:
        raise ValueError(f"{name}: expected shape {shape}, got {tuple(x.shape)}")
    if x.dtype != torch.int64:
        raise ValueError(f"{name}: expected dtype torch.int64, got {x.dtype}")
