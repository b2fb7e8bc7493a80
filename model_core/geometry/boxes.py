"""Oriented 3D boxes in the sensor frame (x forward, y left, z up): KITTI labels, points-in-box, 3D IoU.

``Box3D.center`` is the **geometric** centre, ``size = (l, w, h)`` (along the heading, to its left, up) and
``yaw`` the heading about +z (``yaw = 0`` faces +x). Corners follow PCN's order (``docs/conventions.md``):
relative to the bottom centre, ``x = [-l/2,-l/2,l/2,l/2]x2, y = [w/2,-w/2,-w/2,w/2]x2, z = [0]*4+[h]*4``,
rotated by yaw; corners 0-3 are the bottom face (counter-clockwise seen from above), 4-7 the top.
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass
from pathlib import Path
from typing import NamedTuple

import numpy as np

from model_core.geometry.transforms import rotation_z
from model_core.geometry.validation import (
    as_matrix,
    as_points,
    as_vector,
    check_finite,
    check_instance,
    check_invertible,
    check_positive,
)

__all__ = [
    "Box3D",
    "box_from_corners",
    "KittiCalib",
    "KittiLabel",
    "velo_to_cam",
    "cam_to_velo",
    "box_from_kitti_label",
    "box_to_kitti_label",
    "points_in_box",
    "box_iou_3d",
]

_UNIT_X = np.array([-0.5, -0.5, 0.5, 0.5] * 2)
_UNIT_Y = np.array([0.5, -0.5, -0.5, 0.5] * 2)
_UNIT_Z = np.array([0.0] * 4 + [1.0] * 4)


@dataclass(frozen=True, eq=False)
class Box3D:
    """Oriented box: ``center (3,)`` geometric centre, ``size (3,) = (l, w, h) > 0``, ``yaw`` about +z (rad).

    The volume ``l * w * h`` must be a finite positive float64 (so sizes around 1e-120 or 1e120 are rejected).

    Arrays are stored as read-only float64. ``eq=False``: compare boxes with
    ``np.allclose(a.to_array(), b.to_array())``.
    """

    center: np.ndarray
    size: np.ndarray
    yaw: float

    def __post_init__(self) -> None:
        center = as_vector(self.center, "center", 3).copy()
        size = as_vector(self.size, "size", 3).copy()
        if (size <= 0).any():
            raise ValueError(f"size: expected (l, w, h) > 0, got {size.tolist()}")
        with np.errstate(over="ignore"):
            volume = np.prod(size)
        if not 0 < volume < np.inf:
            raise ValueError(f"size: expected (l, w, h) with a finite positive volume l * w * h, got {size.tolist()}")
        yaw = check_finite(self.yaw, "yaw")
        center.flags.writeable = False
        size.flags.writeable = False
        object.__setattr__(self, "center", center)
        object.__setattr__(self, "size", size)
        object.__setattr__(self, "yaw", yaw)

    @property
    def bottom_center(self) -> np.ndarray:
        """``(3,)`` centre of the bottom face (KITTI's ``location``, in the sensor frame)."""
        return self.center - np.array([0.0, 0.0, self.size[2] / 2.0])

    @property
    def rotation(self) -> np.ndarray:
        """``(3, 3)`` box-to-sensor rotation ``R_z(yaw)``."""
        return rotation_z(self.yaw)

    def corners(self) -> np.ndarray:
        """``(8, 3)`` corners in PCN order (see the module docstring)."""
        l, w, h = self.size
        local = np.stack([_UNIT_X * l, _UNIT_Y * w, _UNIT_Z * h], axis=1)  # (8, 3), from the bottom centre
        return local @ self.rotation.T + self.bottom_center

    def to_array(self) -> np.ndarray:
        """``(7,)`` ``[cx, cy, cz, l, w, h, yaw]``."""
        return np.concatenate([self.center, self.size, [self.yaw]])

    @classmethod
    def from_array(cls, array: np.ndarray) -> Box3D:
        """Inverse of :meth:`to_array`: ``(7,)`` ``[cx, cy, cz, l, w, h, yaw]``."""
        a = as_vector(array, "array", 7)
        return cls(center=a[:3], size=a[3:6], yaw=float(a[6]))


_CORNERS_RTOL = 1e-4


def box_from_corners(corners: np.ndarray, rtol: float = _CORNERS_RTOL) -> Box3D:
    """Inverse of :meth:`Box3D.corners` for ``(8, 3)`` corners in PCN order.

    ``centre = mean``, ``yaw = atan2(c3.y - c0.y, c3.x - c0.x)``, ``l = |c3 - c0|``, ``w = |c1 - c0|``,
    ``h = |c4 - c0|``. Raises ``ValueError`` when the corners are not such a box (wrong order, skew, tilt)
    within ``rtol`` (a finite number > 0) times the box diagonal.
    """
    c = as_points(corners, "corners", min_points=8)
    if len(c) != 8:
        raise ValueError(f"corners: expected an (8, 3) array, got shape {c.shape}")
    return _box_from_corners(c, "corners", check_positive(rtol, "rtol"))


def _box_from_corners(c: np.ndarray, name: str, rtol: float = _CORNERS_RTOL) -> Box3D:
    """:func:`box_from_corners` on already validated ``(8, 3)`` corners; errors name ``name``."""
    size = np.array([np.linalg.norm(c[3] - c[0]), np.linalg.norm(c[1] - c[0]), np.linalg.norm(c[4] - c[0])])
    if (size <= 0).any():
        raise ValueError(f"{name}: expected a box with positive extent, got edge lengths {size.tolist()}")
    yaw = math.atan2(c[3, 1] - c[0, 1], c[3, 0] - c[0, 0])
    box = Box3D(center=c.mean(axis=0), size=size, yaw=yaw)
    err = np.abs(box.corners() - c).max()
    if err > rtol * np.linalg.norm(size):
        raise ValueError(f"{name}: expected 8 box corners in PCN order, max deviation {err:.3g} from a box")
    return box


ROTATION_TOLERANCE = 1e-3  # real KITTI calibrations are rotations to ~1e-7 (the 16 frames in ../shared/real-data)


@dataclass(frozen=True, eq=False)
class KittiCalib:
    """KITTI object calibration: ``R0_rect (3, 3)`` and ``Tr_velo_to_cam (3, 4)`` (velodyne -> camera 0)."""

    R0_rect: np.ndarray
    Tr_velo_to_cam: np.ndarray

    def __post_init__(self) -> None:
        r0 = as_matrix(self.R0_rect, "R0_rect", (3, 3)).copy()
        tr = as_matrix(self.Tr_velo_to_cam, "Tr_velo_to_cam", (3, 4)).copy()
        check_invertible(r0, "R0_rect")
        check_invertible(tr[:, :3], "Tr_velo_to_cam")  # cam_to_velo inverts both
        for name, R in (("R0_rect", r0), ("Tr_velo_to_cam", tr[:, :3])):
            # both are rigid: a scaled matrix is invertible but would place the car 1e300 m away
            err, det = float(np.abs(R @ R.T - np.eye(3)).max()), float(np.linalg.det(R))
            if err > ROTATION_TOLERANCE or det < 0:
                raise ValueError(f"{name}: expected a rotation (R R^T = I to {ROTATION_TOLERANCE:g}, det +1), got "
                                 f"|R R^T - I| up to {err:.3g} and det {det:.3g}")
        object.__setattr__(self, "R0_rect", r0)
        object.__setattr__(self, "Tr_velo_to_cam", tr)

    @property
    def velo_to_rect(self) -> np.ndarray:
        """``(4, 4)`` velodyne -> rectified camera: ``[R0_rect | 0] @ [Tr_velo_to_cam]``."""
        r0, tr = np.eye(4), np.eye(4)
        r0[:3, :3] = self.R0_rect
        tr[:3, :] = self.Tr_velo_to_cam
        return r0 @ tr

    @classmethod
    def from_file(cls, path: str | Path) -> KittiCalib:
        """Read ``calib/<frame>.txt`` (``key: v1 v2 ...`` lines; ``R0_rect`` / ``Tr_velo_to_cam``).

        A missing file raises ``FileNotFoundError`` (its message names the path); a malformed one ``ValueError``
        naming the file and the entry.
        """
        if not isinstance(path, str | os.PathLike):
            raise ValueError(f"path: expected a str or Path, got {type(path).__name__}")
        try:
            text = Path(path).read_text()
        except UnicodeDecodeError as e:
            raise ValueError(f"path: expected a text calib file, {path} is not ({e})") from e
        entries: dict[str, list[str]] = {}
        for line in text.splitlines():
            key, sep, rest = line.partition(":")
            if sep and rest.strip():
                entries[key.strip()] = rest.split()
        matrices = []
        for keys, shape in ((("R0_rect", "R_rect"), (3, 3)), (("Tr_velo_to_cam", "Tr_velo_cam"), (3, 4))):
            found = next((k for k in keys if k in entries), None)
            if found is None:
                raise ValueError(f"path: expected R0_rect and Tr_velo_to_cam entries in {path}")
            try:
                matrices.append(np.array(entries[found], dtype=np.float64).reshape(shape))
            except ValueError as e:
                raise ValueError(f"path: expected {found} to be {shape[0] * shape[1]} numbers in {path} ({e})") from e
        try:
            return cls(R0_rect=matrices[0], Tr_velo_to_cam=matrices[1])
        except ValueError as e:
            raise ValueError(f"path: bad calibration in {path}: {e}") from e


class KittiLabel(NamedTuple):
    """The box part of a KITTI ``label_2`` line, rectified camera frame."""

    location: np.ndarray  # (3,) bottom centre
    dims_hwl: np.ndarray  # (3,) h, w, l
    rotation_y: float


def velo_to_cam(points: np.ndarray, calib: KittiCalib) -> np.ndarray:
    """Velodyne ``(N, 3)`` -> rectified camera ``(N, 3)``."""
    pts = as_points(points, "points", min_points=0)
    check_instance(calib, "calib", KittiCalib)
    T = calib.velo_to_rect
    return pts @ T[:3, :3].T + T[:3, 3]


def cam_to_velo(points: np.ndarray, calib: KittiCalib) -> np.ndarray:
    """Rectified camera ``(N, 3)`` -> velodyne ``(N, 3)`` (exact inverse of :func:`velo_to_cam`)."""
    pts = as_points(points, "points", min_points=0)
    check_instance(calib, "calib", KittiCalib)
    T = np.linalg.inv(calib.velo_to_rect)  # invertible: KittiCalib checks both factors
    return pts @ T[:3, :3].T + T[:3, 3]


def box_from_kitti_label(
    location_cam: np.ndarray, dims_hwl: np.ndarray, rotation_y: float, calib: KittiCalib
) -> Box3D:
    """Sensor-frame box from a KITTI label (OpenPCDet's convention, which the PCN ``bboxes`` files follow).

    ``location_cam (3,)`` is the bottom centre in the rectified camera frame, ``dims_hwl (3,)`` = h, w, l. The
    bottom centre is mapped to velodyne and raised by ``h/2`` along velodyne z; yaw = ``-rotation_y - pi/2``
    (the calibration's ~0.5 degree tilt is ignored, as in OpenPCDet: boxes stay upright in the sensor frame).
    """
    loc = as_vector(location_cam, "location_cam", 3)
    hwl = as_vector(dims_hwl, "dims_hwl", 3)
    h, w, l = (check_positive(x, "dims_hwl") for x in hwl)
    ry = check_finite(rotation_y, "rotation_y")
    check_instance(calib, "calib", KittiCalib)
    bottom = cam_to_velo(loc[None], calib)[0]
    center = bottom + np.array([0.0, 0.0, h / 2.0])
    return Box3D(center=center, size=np.array([l, w, h]), yaw=-ry - math.pi / 2)


def box_to_kitti_label(box: Box3D, calib: KittiCalib) -> KittiLabel:
    """Inverse of :func:`box_from_kitti_label` (``rotation_y = -yaw - pi/2``, not wrapped)."""
    check_instance(box, "box", Box3D)
    check_instance(calib, "calib", KittiCalib)
    location = velo_to_cam(box.bottom_center[None], calib)[0]
    l, w, h = box.size
    return KittiLabel(location=location, dims_hwl=np.array([h, w, l]), rotation_y=-box.yaw - math.pi / 2)


def points_in_box(points: np.ndarray, box: Box3D, scale: float = 1.0) -> np.ndarray:
    """``(N,)`` bool mask of ``points (N, 3)`` inside ``box`` enlarged by ``scale`` about its centre.

    Points on the boundary count as inside."""
    pts = as_points(points, "points", min_points=0)
    check_instance(box, "box", Box3D)
    scale = check_positive(scale, "scale")
    local = (pts - box.center) @ box.rotation  # (N, 3) in the box frame: R^T (p - c)
    return (np.abs(local) <= box.size * scale / 2.0).all(axis=1)


def _footprint(box: Box3D, origin: np.ndarray, scale: float) -> np.ndarray:
    """``(4, 2)`` bottom corners of ``box`` seen from above (counter-clockwise), relative to ``origin[:2]``, in
    units of ``scale`` metres."""
    local = np.stack([_UNIT_X[:4] * (box.size[0] / scale), _UNIT_Y[:4] * (box.size[1] / scale)], axis=1)
    return local @ box.rotation[:2, :2].T + (box.center[:2] - origin[:2]) / scale


def _clip_polygon(subject: np.ndarray, clip: np.ndarray) -> np.ndarray:
    """Sutherland-Hodgman: ``subject (P, 2)`` clipped by the convex counter-clockwise ``clip (4, 2)``."""
    out = subject
    for i in range(len(clip)):
        if len(out) == 0:
            break
        a, b = clip[i], clip[(i + 1) % len(clip)]
        edge = b - a
        side = edge[0] * (out[:, 1] - a[1]) - edge[1] * (out[:, 0] - a[0])  # >= 0: inside (left of a->b)
        nxt = np.roll(out, -1, axis=0)
        side_nxt = np.roll(side, -1)
        kept = []
        for p, q, sp, sq in zip(out, nxt, side, side_nxt, strict=True):
            if sp >= 0:
                kept.append(p)
            if (sp >= 0) != (sq >= 0):
                kept.append(p + (q - p) * (sp / (sp - sq)))
        out = np.array(kept).reshape(-1, 2)
    return out


def _polygon_area(poly: np.ndarray) -> float:
    if len(poly) < 3:
        return 0.0
    x, y = poly[:, 0], poly[:, 1]
    return float(abs(np.dot(x, np.roll(y, -1)) - np.dot(y, np.roll(x, -1))) / 2.0)


def box_iou_3d(a: Box3D, b: Box3D) -> float:
    """3D IoU of two yawed boxes: BEV polygon intersection (Sutherland-Hodgman) times the z overlap."""
    check_instance(a, "a", Box3D)
    check_instance(b, "b", Box3D)
    if np.hypot(*(b.center[:2] - a.center[:2])) > (np.hypot(*a.size[:2]) + np.hypot(*b.size[:2])) / 2:
        return 0.0  # footprints' circumcircles apart (also spares the clipping coordinates far beyond the boxes)
    # IoU does not change when x and y are scaled together and z on its own: measure x-y in units of the larger
    # footprint side and z in units of the taller box, relative to a's centre. The clipping and the areas keep
    # their precision far from the origin, and boxes of 1e150 m or 1e-150 m neither overflow nor underflow.
    s_xy = float(max(a.size[:2].max(), b.size[:2].max()))
    s_z = float(max(a.size[2], b.size[2]))
    inter_bev = _polygon_area(_clip_polygon(_footprint(a, a.center, s_xy), _footprint(b, a.center, s_xy)))
    za, zb = 0.0, (b.center[2] - a.center[2]) / s_z
    ha, hb = a.size[2] / (2.0 * s_z), b.size[2] / (2.0 * s_z)
    dz = max(0.0, min(za + ha, zb + hb) - max(za - ha, zb - hb))
    inter = inter_bev * dz
    units = np.array([s_xy, s_xy, s_z])
    union = float(np.prod(a.size / units) + np.prod(b.size / units)) - inter
    if not union > 0:  # both volumes underflowed in those units: a footprint 1e-200 wide and 1e200 long
        raise ValueError(f"a, b: footprints of sides {a.size[:2].tolist()} and {b.size[:2].tolist()} are too thin "
                         "against their length to measure in float64; expected side ratios under about 1e300")
    return float(np.clip(inter / union, 0.0, 1.0))
