"""The canonical object frame: PCN's KITTI normalisation (also PoinTr's ``NormalizeObjectPose``).

Given the 8 PCN-ordered corners ``c`` of a box (``docs/conventions.md``, REFERENCES.md §1):

1. centre = mean of the 8 corners; 2. yaw = ``atan2(c3.y - c0.y, c3.x - c0.x)``; 3. rotate by ``-yaw`` about
z; 4. divide by the box length ``l = |c3 - c0|``; 5. swap y and z.

``canonical = swap_yz(R_z(-yaw) (p - centre) / l)``: x forward (car length 1), y up, z = the sensor's left.
The swap is a reflection (determinant -1), so the canonical frame is PCN's ShapeNet "y up" frame, not a
rotation of the sensor frame. A car is about 1 long, 0.4 wide, 0.4 high there. Sanity check (not a test):
PCN's demo input ``real-data/misc-cars/pcn_demo_car.pcd`` is already in this frame: x spans [-0.48, 0.50], y
(up) 0.24 and z (width) 0.46, i.e. length 1 along x and the smaller extent on y.
"""

from __future__ import annotations

import math

import numpy as np

from model_core.geometry.boxes import Box3D, _box_from_corners
from model_core.geometry.transforms import finite_result, rotation_z
from model_core.geometry.validation import as_points

__all__ = ["canonical_params", "to_canonical", "from_canonical", "canonical_transform"]

_SWAP_YZ = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, 1.0, 0.0]])


def canonical_params(box: Box3D | np.ndarray) -> tuple[np.ndarray, float, float]:
    """``(centre (3,), yaw, length)`` of the normalisation, computed from the corners as PCN does.

    ``box`` is a :class:`Box3D` or its ``(8, 3)`` corners in PCN order (e.g. a ``bboxes/*.txt`` file as read);
    corners that are not a box in that order raise ``ValueError`` (the check of :func:`box_from_corners`).
    """
    if isinstance(box, Box3D):
        c = box.corners()
    else:
        c = as_points(box, "box", min_points=8)
        if len(c) != 8:
            raise ValueError(f"box: expected a Box3D or (8, 3) corners, got shape {c.shape}")
    d = c[3] - c[0]
    length = float(np.linalg.norm(d))
    if not length > 0:
        raise ValueError("box: expected corners with |c3 - c0| > 0, got 0")
    if not isinstance(box, Box3D):
        _box_from_corners(c, "box")  # else a wrong corner order silently gives a wrong yaw and length
    return c.mean(axis=0), math.atan2(d[1], d[0]), length


def canonical_transform(box: Box3D | np.ndarray) -> np.ndarray:
    """``(4, 4)`` sensor -> canonical matrix ``[S R_z(-yaw) / l | -S R_z(-yaw) centre / l]``, ``S`` = swap y,
    z.

    Not a rigid transform: it scales by ``1/l`` and reflects (determinant ``-1 / l^3``). Its inverse
    (``np.linalg.inv`` or :func:`model_core.geometry.transforms.invert_rigid`) is ``from_canonical``.
    """
    centre, yaw, length = canonical_params(box)
    A = _SWAP_YZ @ rotation_z(-yaw) / length
    T = np.eye(4)
    T[:3, :3] = A
    T[:3, 3] = -A @ centre
    return T


def to_canonical(points: np.ndarray, box: Box3D | np.ndarray) -> np.ndarray:
    """Sensor-frame ``(N, 3)`` points -> canonical ``(N, 3)`` float64 (``N = 0`` allowed)."""
    pts = as_points(points, "points", min_points=0)
    centre, yaw, length = canonical_params(box)
    with np.errstate(over="ignore", invalid="ignore"):  # far points in a tiny box overflow: a ValueError
        # rows: p @ R_z(-yaw).T == R_z(-yaw) p
        local = finite_result((pts - centre) @ rotation_z(-yaw).T / length, "points, box")
    return local[:, [0, 2, 1]]


def from_canonical(points: np.ndarray, box: Box3D | np.ndarray) -> np.ndarray:
    """Canonical ``(N, 3)`` points -> sensor frame ``(N, 3)``: the exact inverse of :func:`to_canonical`."""
    pts = as_points(points, "points", min_points=0)
    centre, yaw, length = canonical_params(box)
    with np.errstate(over="ignore", invalid="ignore"):
        return finite_result((pts[:, [0, 2, 1]] * length) @ rotation_z(yaw).T + centre, "points, box")
