"""Rigid transforms: rotations about z, 4x4 homogeneous matrices, pose errors.

Conventions: points are row vectors in ``(N, 3)`` arrays; a rigid transform ``T (4, 4)`` maps
``p -> R p + t``, applied as ``points @ R.T + t``. Angles in radians unless the name says ``_deg``.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from model_core.geometry.validation import (
    as_array,
    as_matrix,
    as_points,
    as_rng,
    as_vector,
    check_finite,
    check_invertible,
)

__all__ = [
    "rotation_z",
    "rigid",
    "apply_rigid",
    "invert_rigid",
    "random_rotation",
    "rotation_error_deg",
    "translation_error",
]


def wrap_angle(angle: float) -> float:
    """``angle`` (radians) wrapped into [-pi, pi); an angle already there comes back unchanged."""
    angle = check_finite(angle, "angle")  # float() let NaN through and gave inf a "math domain error"
    if -math.pi <= angle < math.pi:
        return angle
    wrapped = math.fmod(angle + math.pi, 2 * math.pi)
    out = (wrapped + 2 * math.pi if wrapped < 0 else wrapped) - math.pi
    return -math.pi if out >= math.pi else out  # a hair below -pi rounds up to pi itself


def rotation_z(yaw: float) -> np.ndarray:
    """``(3, 3)`` rotation by ``yaw`` radians about +z (counter-clockwise seen from above)."""
    yaw = check_finite(yaw, "yaw")
    c, s = math.cos(yaw), math.sin(yaw)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def rigid(R: np.ndarray, t: np.ndarray) -> np.ndarray:
    """``(4, 4)`` homogeneous matrix from a ``(3, 3)`` rotation ``R`` and a ``(3,)`` translation ``t``.

    ``R`` is not required to be orthonormal (a reflection or a scale works too, see ``frames``).
    """
    R = as_matrix(R, "R", (3, 3))
    t = as_vector(t, "t", 3)
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = t
    return T


def _as_transform(T, name: str = "T") -> np.ndarray:
    T = as_matrix(T, name, (4, 4))
    if not np.allclose(T[3], [0.0, 0.0, 0.0, 1.0]):
        raise ValueError(f"{name}: expected a (4, 4) matrix with last row [0, 0, 0, 1], got {T[3]}")
    return T


def finite_result(out: np.ndarray | np.floating, what: str) -> Any:
    """``out`` unless the arithmetic overflowed: finite inputs far beyond any scene (1e200 scales) give inf."""
    if not np.isfinite(out).all():
        raise ValueError(f"{what}: expected values whose result stays finite, got an overflow to inf or NaN")
    return out


def apply_rigid(T: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Apply ``T (4, 4)`` to ``points (N, 3)``; returns ``(N, 3)`` float64. ``N = 0`` is allowed."""
    T = _as_transform(T)
    pts = as_points(points, "points", min_points=0)
    with np.errstate(over="ignore", invalid="ignore"):
        return finite_result(pts @ T[:3, :3].T + T[:3, 3], "T, points")


def invert_rigid(T: np.ndarray) -> np.ndarray:
    """Inverse of ``T (4, 4)``: ``[R^-1, -R^-1 t]``. Uses the transpose when ``R`` is orthonormal (``|R R^T - I|``
    at most 1e-12 in every entry, with no relative slack: a scale of 1 + 4e-6 is not orthonormal).

    A singular (or numerically singular) ``R`` raises ``ValueError``.
    """
    T = _as_transform(T)
    R, t = T[:3, :3], T[:3, 3]
    # rtol=0: np.allclose's default rtol (1e-5) let the diagonal of R R^T be 1 +- 1e-5, so a near-unit scale
    # (e.g. canonical_transform of a box 1.000004 long) was "inverted" by its transpose, wrong by ~1e-5
    if np.allclose(R @ R.T, np.eye(3), rtol=0.0, atol=1e-12):
        R_inv = R.T
    else:
        check_invertible(R, "T")
        R_inv = np.linalg.inv(R)
    out = np.eye(4)
    out[:3, :3] = R_inv
    with np.errstate(over="ignore", invalid="ignore"):
        out[:3, 3] = -R_inv @ t
    return finite_result(out, "T")


def random_rotation(rng: int | np.random.Generator | None) -> np.ndarray:
    """Uniformly distributed ``(3, 3)`` rotation (Haar measure on SO(3)), from a normalised Gaussian
    quaternion."""
    q = as_rng(rng, "rng").standard_normal(4)
    w, x, y, z = q / np.linalg.norm(q)
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
        ]
    )


_ROTATION_ATOL = 1e-6  # max |R R^T - I| of a matrix accepted as a rotation (float32 round-off is ~1e-7)


def _as_rotation(value, name: str) -> np.ndarray:
    """A ``(3, 3)`` rotation, or the rotation block of a ``(4, 4)`` rigid transform: orthonormal, det +1."""
    arr = as_array(value, name)
    R = _as_transform(arr, name)[:3, :3] if arr.shape == (4, 4) else as_matrix(arr, name, (3, 3))
    deviation = float(np.abs(R @ R.T - np.eye(3)).max())
    det = float(np.linalg.det(R))
    if not (deviation <= _ROTATION_ATOL and det > 0):
        raise ValueError(
            f"{name}: expected a rotation (orthonormal within {_ROTATION_ATOL:g}, det +1), "
            f"got max |R R^T - I| = {deviation:.3g}, det = {det:.3g}"
        )
    return R


def rotation_error_deg(R_est: np.ndarray, R_gt: np.ndarray) -> float:
    """Geodesic rotation error in degrees: ``degrees(arccos(clip((tr(R_est R_gt^T) - 1) / 2, -1, 1)))``.

    Accepts ``(3, 3)`` rotations or ``(4, 4)`` rigid transforms (their rotation block is used); a matrix that is
    not a rotation (``max |R R^T - I| > 1e-6`` or a reflection) raises ``ValueError``.
    """
    a = _as_rotation(R_est, "R_est")
    b = _as_rotation(R_gt, "R_gt")
    cos = np.clip((np.trace(a @ b.T) - 1.0) / 2.0, -1.0, 1.0)
    return float(np.degrees(np.arccos(cos)))


def translation_error(t_est: np.ndarray, t_gt: np.ndarray) -> float:
    """Euclidean distance ``|t_est - t_gt|`` between ``(3,)`` translations (or the translations of ``(4,
    4)``)."""
    a = as_array(t_est, "t_est")
    b = as_array(t_gt, "t_gt")
    a = _as_transform(a, "t_est")[:3, 3] if a.shape == (4, 4) else as_vector(a, "t_est", 3)
    b = _as_transform(b, "t_gt")[:3, 3] if b.shape == (4, 4) else as_vector(b, "t_gt", 3)
    with np.errstate(over="ignore", invalid="ignore"):
        return float(finite_result(np.linalg.norm(a - b), "t_est, t_gt"))
