"""PLY point clouds and meshes (ASCII, binary little and big endian), read and written with plyfile.

``read_ply`` returns the vertices of any PLY (faces are ignored); ``read_ply_mesh`` also returns the faces
of mesh files such as ScanNet's ``*_vh_clean_2.ply``. Colours are the ``red green blue`` vertex properties
(uint8, or floats in [0, 1] scaled to 0-255); every other vertex property is returned in ``extra`` under its
own name.
"""

from __future__ import annotations

import io
import os
from typing import BinaryIO

import numpy as np
import plyfile

from model_core.data.cloud import PointCloud, Source, check_cloud, open_sink, read_source

_COLOR_NAMES = (("red", "green", "blue"), ("r", "g", "b"), ("diffuse_red", "diffuse_green", "diffuse_blue"))


def _parse(data: bytes, label: str) -> plyfile.PlyData:
    if not data.startswith(b"ply"):
        raise ValueError(f"{label}: not a PLY file (it does not start with 'ply')")
    try:
        return plyfile.PlyData.read(io.BytesIO(data))
    except (plyfile.PlyParseError, ValueError, TypeError, IndexError, EOFError) as err:
        raise ValueError(f"{label}: malformed PLY: {err}") from err


def _to_uint8_colors(channels: list[np.ndarray], label: str) -> np.ndarray:
    rgb = np.stack(channels, axis=1)
    if np.issubdtype(rgb.dtype, np.floating):
        if not np.isfinite(rgb).all():
            raise ValueError(f"{label}: colours contain NaN or inf")
        # Float colours are 0-1 by convention; values above 1 are taken as already 0-255.
        scale = 255.0 if rgb.size == 0 or rgb.max() <= 1.0 else 1.0
        rgb = np.rint(rgb * scale)
    return np.clip(rgb, 0, 255).astype(np.uint8)


def _vertex_cloud(ply: plyfile.PlyData, label: str) -> PointCloud:
    if "vertex" not in ply:
        raise ValueError(f"{label}: PLY has no 'vertex' element (elements: {[e.name for e in ply.elements]})")
    vertex = ply["vertex"].data
    names = vertex.dtype.names or ()
    missing = [axis for axis in "xyz" if axis not in names]
    if missing:
        raise ValueError(f"{label}: PLY vertex element lacks properties {missing} (has {list(names)})")
    points = np.stack([vertex[axis] for axis in "xyz"], axis=1).astype(np.float32)  # (N, 3)
    used = {"x", "y", "z"}
    colors = None
    for triple in _COLOR_NAMES:
        if all(channel in names for channel in triple):
            colors = _to_uint8_colors([vertex[channel] for channel in triple], label)
            used.update(triple)
            break
    extra = {}
    for prop in names:
        if prop in used:
            continue
        if vertex.dtype[prop].kind == "O":
            raise ValueError(f"{label}: list property {prop!r} on vertices is not supported")
        extra[prop] = np.ascontiguousarray(vertex[prop])
    return PointCloud(points, colors, extra)


def read_ply(path_or_bytes: Source, *, name: str | None = None, nonfinite: str = "raise") -> PointCloud:
    """Read the vertices of a PLY file as a point cloud.

    path_or_bytes: a path, the file's bytes or a binary stream; name: the file's name for error messages.
    nonfinite: 'raise' (default) rejects NaN/inf coordinates; 'drop' removes those points.
    Returns PointCloud(points (N, 3) float32, colors (N, 3) uint8 | None, extra {name: (N,)}).
    Raises ValueError naming the file when it is not a valid PLY or has no x y z vertices.
    """
    data, label = read_source(path_or_bytes, name)
    return check_cloud(_vertex_cloud(_parse(data, label), label), label, nonfinite)


def _triangles(ply: plyfile.PlyData, n_vertices: int, label: str) -> np.ndarray:
    if "face" not in ply:
        return np.zeros((0, 3), dtype=np.int64)
    face = ply["face"].data
    key = next((k for k in ("vertex_indices", "vertex_index") if k in (face.dtype.names or ())), None)
    if key is None:
        raise ValueError(f"{label}: PLY face element has no 'vertex_indices' list")
    polygons = face[key]
    if len(polygons) == 0:
        return np.zeros((0, 3), dtype=np.int64)
    lengths = np.fromiter((len(p) for p in polygons), dtype=np.int64, count=len(polygons))
    if (lengths < 3).any():
        raise ValueError(f"{label}: PLY face {int(np.flatnonzero(lengths < 3)[0])} has fewer than 3 vertices")
    if (lengths == 3).all():
        faces = np.vstack(polygons).astype(np.int64)  # (F, 3)
    else:  # fan-triangulate polygons: (v0, vi, vi+1)
        faces = np.array(
            [(p[0], p[i], p[i + 1]) for p in polygons for i in range(1, len(p) - 1)], dtype=np.int64
        )
    if faces.size and (faces.min() < 0 or faces.max() >= n_vertices):
        raise ValueError(f"{label}: PLY face indices outside [0, {n_vertices})")
    return faces


def read_ply_mesh(path_or_bytes: Source, *, name: str | None = None) -> tuple[PointCloud, np.ndarray]:
    """Read a PLY mesh: (vertices as a PointCloud, faces (F, 3) int64).

    Polygons with more than 3 corners are fan-triangulated; a PLY without faces gives (0, 3) faces.
    Non-finite vertex coordinates raise ValueError (faces refer to vertices by index, so none is dropped).
    """
    data, label = read_source(path_or_bytes, name)
    ply = _parse(data, label)
    vertices = check_cloud(_vertex_cloud(ply, label), label, "raise")
    return vertices, _triangles(ply, len(vertices.points), label)


def _vertex_array(
    points: np.ndarray, colors: np.ndarray | None, extra: dict[str, np.ndarray] | None
) -> np.ndarray:
    points = np.asarray(points)
    if points.ndim != 2 or points.shape[1] != 3 or not np.issubdtype(points.dtype, np.number):
        raise ValueError(f"points: expected an (N, 3) numeric array, got shape {points.shape}")
    n = points.shape[0]
    dtype_fields: list[tuple[str, str]] = [("x", "<f4"), ("y", "<f4"), ("z", "<f4")]
    columns: dict[str, np.ndarray] = {axis: points[:, i] for i, axis in enumerate("xyz")}
    if colors is not None:
        colors = np.asarray(colors)
        if colors.shape != (n, 3):
            raise ValueError(f"colors: expected an ({n}, 3) array, got shape {colors.shape}")
        if np.issubdtype(colors.dtype, np.floating):
            raise ValueError("colors: expected integer rgb in 0-255 (uint8), got floats")
        if colors.size and (colors.min() < 0 or colors.max() > 255):
            raise ValueError("colors: values must lie in 0-255")
        for i, channel in enumerate(("red", "green", "blue")):
            dtype_fields.append((channel, "u1"))
            columns[channel] = colors[:, i]
    for key, value in (extra or {}).items():
        value = np.asarray(value)
        if key in columns or value.shape != (n,):
            raise ValueError(f"extra[{key!r}]: expected a new ({n},) attribute, got shape {value.shape}")
        dtype_fields.append((key, value.dtype.newbyteorder("<").str))
        columns[key] = value
    vertex = np.empty(n, dtype=dtype_fields)
    for key, value in columns.items():
        vertex[key] = value
    return vertex


def write_ply(
    path_or_buffer: str | os.PathLike[str] | BinaryIO,
    points: np.ndarray,
    colors: np.ndarray | None = None,
    binary: bool = True,
    extra: dict[str, np.ndarray] | None = None,
    faces: np.ndarray | None = None,
    byte_order: str = "<",
) -> None:
    """Write points (N, 3) (stored as float32), optional colors (N, 3) uint8, extra {name: (N,)} and
    optional triangle faces (F, 3) as a PLY file: binary (``byte_order`` '<' little or '>' big endian) or
    ASCII with ``binary=False``."""
    if byte_order not in ("<", ">"):
        raise ValueError(f"byte_order: expected '<' or '>', got {byte_order!r}")
    elements = [plyfile.PlyElement.describe(_vertex_array(points, colors, extra), "vertex")]
    if faces is not None:
        faces = np.asarray(faces)
        if faces.ndim != 2 or faces.shape[1] != 3:
            raise ValueError(f"faces: expected an (F, 3) integer array, got shape {faces.shape}")
        face = np.empty(len(faces), dtype=[("vertex_indices", "O")])
        face["vertex_indices"] = list(faces.astype(np.int32))
        elements.append(plyfile.PlyElement.describe(face, "face", val_types={"vertex_indices": "i4"}))
    stream, owned = open_sink(path_or_buffer)
    try:
        plyfile.PlyData(elements, text=not binary, byte_order=byte_order).write(stream)
    finally:
        if owned:
            stream.close()


def ply_bytes(
    points: np.ndarray,
    colors: np.ndarray | None = None,
    binary: bool = True,
    extra: dict[str, np.ndarray] | None = None,
) -> bytes:
    """The bytes of the PLY file that ``write_ply`` would write."""
    buffer = io.BytesIO()
    write_ply(buffer, points, colors=colors, binary=binary, extra=extra)
    return buffer.getvalue()
