"""KITTI object-benchmark files (velodyne ``.bin``, ``label_2``, ``calib``, ``planes``) and other
raw float32 scans.

- velodyne ``.bin``: float32 (N, 4) x y z reflectance, velodyne frame (x forward, y left, z up, metres).
- nuScenes ``.pcd.bin``: float32 (N, 5) x y z intensity ring; SUN RGB-D ``.bin``: float32 (N, 6) x y z r g b.
- ``label_2``: one object per line, camera-rectified frame: type truncated occluded alpha bbox2d(4) h w l
  x y z (bottom centre) rotation_y [score].
- ``calib``: ``P0..P3`` (3 x 4), ``R0_rect`` (3 x 3), ``Tr_velo_to_cam`` (3 x 4), ``Tr_imu_to_velo`` (3 x 4).

Box conversion and point cropping live in ``model_core.geometry.boxes``; this module reads and ties
them up.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from model_core.data.cloud import Source, nonfinite_points, read_source, source_label
from model_core.geometry.boxes import Box3D, KittiCalib, box_from_kitti_label, points_in_box
from model_core.geometry.validation import as_array, as_points


class KittiObject(NamedTuple):
    """One ``label_2`` line. Arrays are float64; ``score`` is None in ground-truth files."""

    type: str
    truncated: float
    occluded: int
    alpha: float
    bbox2d: np.ndarray  # (4,) left top right bottom, pixels
    dims_hwl: np.ndarray  # (3,) height width length, metres
    location: np.ndarray  # (3,) bottom centre, camera-rectified frame, metres
    rotation_y: float
    score: float | None = None


def _text(source: Source, name: str | None) -> tuple[str, str]:
    data, label = read_source(source, name)
    try:
        return data.decode("utf-8"), label
    except UnicodeDecodeError as err:
        raise ValueError(f"{label}: not a text file ({err})") from err


MAX_BIN_COLUMNS = 1024  # values a row of a headerless scan may have (KITTI 4, nuScenes 5)


def read_float32_bin(
    path_or_bytes: Source, columns: int, *, name: str | None = None, finite: bool = True
) -> np.ndarray:
    """Read a headerless little-endian float32 scan as an (N, columns) array.

    Raises ValueError naming the file when its size is not a multiple of 4 * columns bytes or, unless
    ``finite=False`` (NaN/inf are then left for the caller), a row's x, y, z (its first three values) are not
    finite (NonFiniteError). The other columns are returned as the file has them, as every reader carries them.
    """
    if isinstance(columns, bool | np.bool_) or not isinstance(columns, int | np.integer) \
            or not 3 <= columns <= MAX_BIN_COLUMNS:
        raise ValueError(f"columns: expected an int in [3, {MAX_BIN_COLUMNS}], got {columns!r}")
    columns = int(columns)  # a numpy integer, as the geometry helpers take
    data, label = read_source(path_or_bytes, name)
    row = 4 * columns
    if len(data) % row:
        raise ValueError(
            f"{label}: {len(data)} bytes is not a whole number of float32 rows of {columns} values "
            f"({row} bytes); "
            "truncated, or another column count"
        )
    values = np.frombuffer(data, dtype="<f4").reshape(-1, columns).astype(np.float32)  # (N, columns)
    if finite:
        ok = np.isfinite(values[:, :3]).all(axis=1)
        if not ok.all():
            raise nonfinite_points(label, ok)
    return values


def read_velodyne_bin(path_or_bytes: Source, *, name: str | None = None) -> np.ndarray:
    """KITTI velodyne scan: (N, 4) float32 x y z reflectance (velodyne frame, metres)."""
    return read_float32_bin(path_or_bytes, 4, name=name)


def read_nuscenes_bin(path_or_bytes: Source, *, name: str | None = None) -> np.ndarray:
    """nuScenes LIDAR_TOP ``.pcd.bin``: (N, 5) float32 x y z intensity ring (lidar frame, metres)."""
    return read_float32_bin(path_or_bytes, 5, name=name)


def _floats(tokens: list[str], label: str, where: str) -> np.ndarray:
    try:
        values = np.array([float(t) for t in tokens], dtype=np.float64)
    except ValueError as err:
        raise ValueError(f"{label}: {where}: {err}") from err
    if not np.isfinite(values).all():
        raise ValueError(f"{label}: {where}: non-finite value")
    return values


def read_kitti_labels(path_or_bytes: Source, *, name: str | None = None) -> list[KittiObject]:
    """Read a KITTI ``label_2`` file (15 values a line, 16 with a detection score); blank lines are skipped.

    Returns one KittiObject per non-blank line in file order (its index in this list is the ``label_index`` of
    the PCN car crops and of ``/complete/kitti``'s answer), DontCare entries included.
    """
    text, label = _text(path_or_bytes, name)
    objects = []
    for number, line in enumerate(text.splitlines(), start=1):
        tokens = line.split()
        if not tokens:
            continue
        if len(tokens) not in (15, 16):
            raise ValueError(f"{label}: line {number}: expected 15 or 16 values, got {len(tokens)}")
        values = _floats(tokens[1:], label, f"line {number}")
        if values[1] != int(values[1]):
            raise ValueError(f"{label}: line {number}: occluded must be an integer, got {tokens[2]}")
        objects.append(
            KittiObject(
                type=tokens[0],
                truncated=float(values[0]),
                occluded=int(values[1]),
                alpha=float(values[2]),
                bbox2d=values[3:7],
                dims_hwl=values[7:10],
                location=values[10:13],
                rotation_y=float(values[13]),
                score=float(values[14]) if len(values) == 15 else None,
            )
        )
    return objects


_CALIB_ALIASES = {"R_rect": "R0_rect", "Tr_velo_cam": "Tr_velo_to_cam", "Tr_imu_velo": "Tr_imu_to_velo"}
_CALIB_SHAPES = {"R0_rect": (3, 3), "Tr_velo_to_cam": (3, 4), "Tr_imu_to_velo": (3, 4)}


def read_kitti_calib_matrices(path_or_bytes: Source, *, name: str | None = None) -> dict[str, np.ndarray]:
    """Every matrix of a KITTI calib file, by name: ``P0``-``P3`` (3, 4), ``R0_rect`` (3, 3),
    ``Tr_velo_to_cam`` and ``Tr_imu_to_velo`` (3, 4); other keys as flat float64 arrays.
    The tracking-benchmark names ``R_rect`` and ``Tr_velo_cam`` are accepted as aliases."""
    text, label = _text(path_or_bytes, name)
    matrices: dict[str, np.ndarray] = {}
    for number, line in enumerate(text.splitlines(), start=1):
        if not line.strip():
            continue
        key, sep, rest = line.partition(":")
        if not sep:
            key, _, rest = line.strip().partition(" ")
        key = _CALIB_ALIASES.get(key.strip(), key.strip())
        values = _floats(rest.split(), label, f"line {number} ({key})")
        shape = (3, 4) if key.startswith("P") and len(key) == 2 else _CALIB_SHAPES.get(key)
        if shape is not None:
            if values.size != shape[0] * shape[1]:
                raise ValueError(f"{label}: {key}: expected {shape[0] * shape[1]} values, got {values.size}")
            values = values.reshape(shape)
        matrices[key] = values
    return matrices


def read_kitti_calib(path_or_bytes: Source, *, name: str | None = None) -> KittiCalib:
    """The KittiCalib (``R0_rect`` (3, 3), ``Tr_velo_to_cam`` (3, 4)) of a KITTI calib file.

    Raises ValueError naming the file when either matrix is missing or malformed. The camera projections
    (``P2`` ...) are in ``read_kitti_calib_matrices``.
    """
    matrices = read_kitti_calib_matrices(path_or_bytes, name=name)
    label = source_label(path_or_bytes, name)
    for key in ("R0_rect", "Tr_velo_to_cam"):
        if key not in matrices:
            raise ValueError(f"{label}: calib has no {key} (keys: {sorted(matrices)})")
    try:
        return KittiCalib(R0_rect=matrices["R0_rect"], Tr_velo_to_cam=matrices["Tr_velo_to_cam"])
    except ValueError as e:  # e.g. a singular R0_rect
        raise ValueError(f"{label}: {e}") from e


def read_kitti_plane(path_or_bytes: Source, *, name: str | None = None) -> np.ndarray:
    """The ground plane of a KITTI ``planes`` file: (4,) float64 (a, b, c, d) with a x + b y + c z + d = 0
    in the camera-rectified frame (y down, so b is close to -1)."""
    text, label = _text(path_or_bytes, name)
    rows = [line.split() for line in text.splitlines() if line.strip() and not line.lstrip().startswith("#")]
    rows = [r for r in rows if r[0].upper() not in ("WIDTH", "HEIGHT")]
    if len(rows) != 1 or len(rows[0]) != 4:
        raise ValueError(f"{label}: expected one line of 4 plane coefficients, got {rows}")
    plane = _floats(rows[0], label, "plane")
    if not np.any(plane[:3]):
        raise ValueError(f"{label}: the plane's normal (a, b, c) is zero; expected a plane, got {plane.tolist()}")
    return plane


def kitti_frame_objects(
    velodyne: np.ndarray,
    labels: list[KittiObject],
    calib: KittiCalib,
    classes: str | tuple[str, ...] | list[str] | set[str] | None = ("Car",),
) -> list[tuple[KittiObject, Box3D, np.ndarray]]:
    """The labelled objects of one frame with their velodyne boxes and the points inside them.

    velodyne: (N, C >= 3) scan, velodyne frame; labels: the frame's ``read_kitti_labels``; calib: its
    ``read_kitti_calib``; classes: the label types to keep, compared whole: a tuple, list or set of names, or one
    name as a str (never its substrings: "Car" does not keep "Ca"); None keeps all but DontCare.
    Returns [(object, Box3D in the velodyne frame, points (n, 3) float32 inside the box)] in label order.
    """
    velodyne = as_array(velodyne, "velodyne")
    if velodyne.ndim != 2 or velodyne.shape[1] < 3:
        raise ValueError(f"velodyne: expected an (N, C >= 3) array, got shape {velodyne.shape}")
    xyz = as_points(velodyne[:, :3], "velodyne", min_points=0)  # (N, 3) float64; refuses non-numeric, NaN, inf
    if not isinstance(labels, list | tuple) or not all(isinstance(obj, KittiObject) for obj in labels):
        raise ValueError(f"labels: expected a list of KittiObject (read_kitti_labels), got {type(labels).__name__}")
    if not isinstance(calib, KittiCalib):
        raise ValueError(f"calib: expected a KittiCalib (read_kitti_calib), got {type(calib).__name__}")
    if isinstance(classes, str):
        classes = (classes,)
    if classes is not None and (not isinstance(classes, tuple | list | set | frozenset)
                                or not all(isinstance(c, str) for c in classes)):
        raise ValueError(f"classes: expected label type names (a tuple, list or set of str, or a str) or None, got "
                         f"{classes!r}")
    result = []
    for index, obj in enumerate(labels):
        if obj.type == "DontCare" or (classes is not None and obj.type not in classes):
            continue
        try:
            box = box_from_kitti_label(obj.location, obj.dims_hwl, obj.rotation_y, calib)
        except ValueError as e:  # which label entry (its label_index) the geometry refused
            raise ValueError(f"object {index} ({obj.type}): {e}") from e
        inside = points_in_box(xyz, box)
        result.append((obj, box, np.ascontiguousarray(xyz[inside], dtype=np.float32)))
    return result
