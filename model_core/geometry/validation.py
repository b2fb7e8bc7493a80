"""Input validation shared by the public geometry functions.

Every public function validates its arguments once, at the boundary, and raises ``ValueError`` naming the
argument and what was expected, e.g. ``points: expected an (N, 3) array with N >= 1, got shape (0, 3)``.
Internals trust their inputs.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

__all__ = [
    "as_array",
    "as_points",
    "as_metric_points",
    "MAX_COORDINATE",
    "as_vector",
    "as_matrix",
    "as_rng",
    "check_finite",
    "check_positive",
    "check_nonnegative",
    "check_count",
    "check_within",
    "check_instance",
    "check_invertible",
]


def as_array(value: Any, name: str) -> np.ndarray:
    """``np.asarray(value)``, with ragged nested lists a ValueError naming ``name`` (numpy's own says only
    "setting an array element with a sequence")."""
    try:
        return np.asarray(value)
    except (ValueError, TypeError) as e:
        raise ValueError(f"{name}: expected a numeric array, got {type(value).__name__} ({e})") from e


# |coordinate| bound of clouds whose distances are computed (as_metric_points): far beyond any scene (float32 ends
# at 3.4e38), and small enough that squared distances cannot overflow float64
MAX_COORDINATE = 1e150


def _as_numeric(value: Any, name: str, dtype: type) -> np.ndarray:
    arr = as_array(value, name)
    if not np.issubdtype(arr.dtype, np.number) or arr.dtype.kind in "mM":  # (timedelta64 counts as a number)
        raise ValueError(f"{name}: expected a numeric array, got dtype {arr.dtype}")
    if np.issubdtype(arr.dtype, np.complexfloating):
        raise ValueError(f"{name}: expected a real-valued array, got dtype {arr.dtype}")
    return arr.astype(dtype, copy=False)


def _check_finite(arr: np.ndarray, name: str) -> None:
    if arr.size and not np.isfinite(arr).all():
        bad = int((~np.isfinite(arr)).any(axis=-1).sum()) if arr.ndim > 1 else int((~np.isfinite(arr)).sum())
        raise ValueError(f"{name}: expected finite values, got {bad} row(s) with NaN or Inf")


def as_points(
    points: Any, name: str = "points", min_points: int = 1, dims: int = 3, dtype: type = np.float64
) -> np.ndarray:
    """Validate a point cloud and return it as a ``(N, dims)`` array of ``dtype``.

    Raises ``ValueError`` naming ``name`` for non-numeric input, a wrong number of dimensions or columns,
    fewer than ``min_points`` rows, or NaN/Inf values. No copy is made when the input already fits.
    """
    arr = _as_numeric(points, name, dtype)
    expected = f"an (N, {dims}) array with N >= {min_points}"
    if arr.ndim != 2 or arr.shape[1] != dims:
        raise ValueError(f"{name}: expected {expected}, got shape {arr.shape}")
    if arr.shape[0] < min_points:
        raise ValueError(f"{name}: expected {expected}, got shape {arr.shape}")
    _check_finite(arr, name)
    return arr


def as_metric_points(points: Any, name: str = "points", min_points: int = 1) -> np.ndarray:
    """:func:`as_points` for clouds whose distances are computed (kd-trees, Chamfer, EMD costs): also refuses a
    coordinate beyond ``MAX_COORDINATE``, where squared distances overflow (a kd-tree then answers index N, out of
    range, for a nearest neighbour)."""
    arr = as_points(points, name, min_points)
    check_within(arr, name, MAX_COORDINATE, "finite coordinates whose squared distances stay finite")
    return arr


def check_within(points: np.ndarray, name: str, limit: float, expected: str) -> None:
    """Raise ``ValueError`` naming ``name`` when a coordinate of ``points`` (N, D) exceeds ``limit`` in magnitude.

    ``expected`` says what the coordinates should be, e.g. "room-scale coordinates in metres".
    """
    if points.size == 0:
        return
    far = (np.abs(points) > limit).any(axis=-1)
    if far.any():
        raise ValueError(
            f"{name}: expected {expected} (|coordinate| <= {limit:g}), got {int(far.sum())} point(s) beyond it "
            f"(largest |coordinate| {float(np.abs(points).max()):.9g})"
        )


def as_vector(value: Any, name: str, size: int, dtype: type = np.float64) -> np.ndarray:
    """Validate a finite 1-D vector of length ``size``; returns a ``(size,)`` array."""
    arr = _as_numeric(value, name, dtype)
    if arr.shape != (size,):
        raise ValueError(f"{name}: expected a ({size},) array, got shape {arr.shape}")
    _check_finite(arr, name)
    return arr


def as_matrix(value: Any, name: str, shape: tuple[int, int], dtype: type = np.float64) -> np.ndarray:
    """Validate a finite matrix of exactly ``shape``; returns it as a ``dtype`` array."""
    arr = _as_numeric(value, name, dtype)
    if arr.shape != tuple(shape):
        raise ValueError(f"{name}: expected a {tuple(shape)} array, got shape {arr.shape}")
    _check_finite(arr, name)
    return arr


def _as_float(value: Any, name: str) -> float:
    if isinstance(value, bool):
        raise ValueError(f"{name}: expected a number, got bool")
    if isinstance(value, str | bytes | np.ndarray):  # a numpy scalar is fine; text and arrays are not
        shown = f"an array of shape {value.shape}" if isinstance(value, np.ndarray) else repr(value)[:80]
        raise ValueError(f"{name}: expected a number, got {shown}")
    try:
        out = float(value)
    except (TypeError, ValueError, OverflowError) as e:  # OverflowError: an int beyond float's range
        raise ValueError(f"{name}: expected a finite number, got {str(value)[:80]}") from e
    if not math.isfinite(out):
        raise ValueError(f"{name}: expected a finite number, got {out}")
    return out


def check_finite(value: Any, name: str) -> float:
    """Return ``value`` as a float, raising ``ValueError`` unless it is a finite number."""
    return _as_float(value, name)


def check_positive(value: Any, name: str) -> float:
    """Return ``value`` as a float, raising ``ValueError`` unless it is finite and > 0."""
    out = _as_float(value, name)
    if out <= 0:
        raise ValueError(f"{name}: expected a positive number, got {out}")
    return out


def check_nonnegative(value: Any, name: str) -> float:
    """Return ``value`` as a float, raising ``ValueError`` unless it is finite and >= 0."""
    out = _as_float(value, name)
    if out < 0:
        raise ValueError(f"{name}: expected a non-negative number, got {out}")
    return out


def check_count(value: Any, name: str, minimum: int = 1, maximum: int | None = None) -> int:
    """Return ``value`` as an int, raising ``ValueError`` unless it is an integer >= ``minimum`` and, unless
    ``maximum`` is None, <= ``maximum``."""
    expected = f"an integer >= {minimum}" + ("" if maximum is None else f" and <= {maximum}")
    if isinstance(value, bool) or not isinstance(value, int | np.integer):
        raise ValueError(f"{name}: expected {expected}, got {value!r}")
    if value < minimum or (maximum is not None and value > maximum):
        raise ValueError(f"{name}: expected {expected}, got {value}")
    return int(value)


def check_instance(value: Any, name: str, cls: type) -> None:
    """Raise ``ValueError`` naming ``name`` unless ``value`` is an instance of ``cls``."""
    if not isinstance(value, cls):
        raise ValueError(f"{name}: expected a {cls.__name__}, got {type(value).__name__}")


def check_invertible(matrix: np.ndarray, name: str, max_cond: float = 1e12) -> None:
    """Raise ``ValueError`` naming ``name`` unless the finite square ``matrix`` is safely invertible.

    The test is the condition number (``<= max_cond``), not ``np.linalg.inv`` failing: a matrix that is singular
    only up to rounding (e.g. ``[[1, 2, 3], [4, 5, 6], [7, 8, 9]]``) is "inverted" into garbage without an error.
    """
    with np.errstate(divide="ignore", invalid="ignore"):  # the zero matrix: 0 / 0
        cond = float(np.linalg.cond(matrix))
    if not cond <= max_cond:
        raise ValueError(
            f"{name}: expected an invertible matrix (condition number <= {max_cond:g}), got condition number {cond:.3g}"
        )


def as_rng(seed: int | np.random.Generator | None, name: str = "seed") -> np.random.Generator:
    """Turn an int seed (or an existing Generator) into a ``np.random.Generator``.

    ``None`` is accepted and gives fresh OS entropy; library code should pass an explicit seed.
    """
    if isinstance(seed, np.random.Generator):
        return seed
    if seed is None or (isinstance(seed, int | np.integer) and not isinstance(seed, bool) and seed >= 0):
        return np.random.default_rng(seed)
    raise ValueError(f"{name}: expected a non-negative int, a numpy Generator or None, got {seed!r}")
