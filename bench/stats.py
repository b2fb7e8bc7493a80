"""Latency statistics: percentiles and summaries of samples in milliseconds (pure functions)."""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

QUANTILES = (50, 95, 99)


def percentile(values: Sequence[float], q: float) -> float:
    """The q-th percentile (0..100) of `values` (K,), linear interpolation between order statistics."""
    arr = np.asarray(values, dtype=np.float64).ravel()
    if arr.size == 0:
        raise ValueError("values: expected at least one sample, got none")
    if not np.isfinite(arr).all():
        raise ValueError("values: expected finite samples, got NaN or Inf")
    if not 0.0 <= q <= 100.0:
        raise ValueError(f"q: expected a percentile in [0, 100], got {q!r}")
    return float(np.percentile(arr, q))


def summarize(values: Sequence[float]) -> dict[str, float | int | None]:
    """{n, p50, p95, p99, mean, min, max} of `values` (K,); the statistics are None when K == 0."""
    arr = np.asarray(values, dtype=np.float64).ravel()
    if arr.size == 0:
        return {"n": 0, "p50": None, "p95": None, "p99": None, "mean": None, "min": None, "max": None}
    out: dict[str, float | int | None] = {"n": int(arr.size)}
    for q in QUANTILES:
        out[f"p{q}"] = percentile(arr, q)
    out.update(mean=float(arr.mean()), min=float(arr.min()), max=float(arr.max()))
    return out


def throughput(completed: int, wall_s: float) -> float:
    """Completed requests per second over a wall-clock window of `wall_s` seconds."""
    if completed < 0:
        raise ValueError(f"completed: expected a count >= 0, got {completed}")
    if not (math.isfinite(wall_s) and wall_s > 0):
        raise ValueError(f"wall_s: expected a positive duration, got {wall_s!r}")
    return completed / wall_s
