"""PLY point clouds and meshes (ASCII, binary little and big endian), read and written with plyfile.

``read_ply`` returns the vertices of any PLY (faces are ignored); ``read_ply_mesh`` also returns the faces
of mesh files such as ScanNet's ``*_vh_clean_2.ply``. Colours are the ``red green blue`` vertex properties
(uint8, or floats in [0, 1] scaled to 0-255); every other vertex property is returned in ``extra`` under its
own name.

plyfile reads binary elements value by value from a byte stream and only memory-maps real files, and reads ASCII
value by value always: 2 s for a 200,000-point upload, 45 s for a 57 MiB one with 60 properties a vertex. So binary
bytes are read through an in-memory file that it can map (``_mappable``; fixed-length triangle lists map too), and
an ASCII file whose vertex element comes first without list properties has its vertex rows parsed by numpy
(``_ascii_vertices``) when only the vertices are wanted. Any other layout takes plyfile's general path.
"""

from __future__ import annotations

import io
import os
import re
import tempfile
from typing import BinaryIO

import numpy as np
import plyfile

from model_core.data.cloud import (
    PointCloud,
    Source,
    check_cloud,
    check_line_lengths,
    finite_colours,
    open_sink,
    read_source,
    writable_colors,
    writable_extra,
    writable_points,
)

_COLOR_NAMES = (("red", "green", "blue"), ("r", "g", "b"), ("diffuse_red", "diffuse_green", "diffuse_blue"))


_TRIANGLE_LISTS = {"face": {"vertex_indices": 3, "vertex_index": 3}}  # plyfile maps lists of known length
# header lines end in \n, \r\n or \r (plyfile reads all three); a line starts after any of them
_LINE_START = rb"(?:^|(?<=\r))"
_HEADER_END = re.compile(_LINE_START + rb"[ \t]*end_header[ \t]*(?:\r\n|\r|\n)", re.M)
# an element line and its count, read as plyfile reads header lines (stripped, split on whitespace)
_ELEMENT = re.compile(_LINE_START + rb"([ \t]*element[ \t]+(\S+)[ \t]+)(\S+)", re.M)


def _header_end(data: bytes) -> int | None:
    """Where the data starts, after the first end_header line (a header may be any length: comments count);
    None when there is none."""
    end = _HEADER_END.search(data)
    return end.end() if end else None


def _element_counts(header: bytes) -> list[tuple[str, int]]:
    """(name, count) of each element line of a PLY header. plyfile takes any count Python's int() reads ('+5',
    '1_000', ' -0'); this takes decimal digits only, so the counts checked here are the ones plyfile uses."""
    counts = []
    for match in _ELEMENT.finditer(header):
        name, count = match.group(2).decode(errors="replace"), match.group(3)
        if not count.isdigit():
            got = count.decode(errors="replace")
            raise ValueError(f"element {name!r}: expected a count in decimal digits, got {got!r}")
        counts.append((name, int(count)))
    return counts


def declared_vertices(data: bytes) -> int | None:
    """The vertex count a PLY header declares, read from the header alone (None without a readable one): lets a
    caller refuse a file that is too large before any of it is parsed."""
    end = _header_end(data) if data.startswith(b"ply") else None
    try:
        counts = dict(_element_counts(data[:end])) if end else {}
    except ValueError:  # the reader refuses such a header
        return None
    return counts.get("vertex")


def _mappable(data: bytes) -> BinaryIO:
    """``data`` as a real file that numpy can memory-map: an anonymous in-memory file on Linux, a temporary one
    elsewhere."""
    f = os.fdopen(os.memfd_create("ply", os.MFD_CLOEXEC), "w+b") if hasattr(os, "memfd_create") \
        else tempfile.TemporaryFile()  # noqa: SIM115 (closed by the caller)
    f.write(data)
    f.seek(0)
    return f


def _read_binary(data: bytes) -> plyfile.PlyData:
    with _mappable(data) as f:
        try:
            ply = plyfile.PlyData.read(f, mmap="c", known_list_len=_TRIANGLE_LISTS)
        except plyfile.PlyElementParseError:  # e.g. polygons other than triangles: not mappable
            f.seek(0)
            ply = plyfile.PlyData.read(f, mmap=False)
        for element in ply.elements:
            element.data = np.array(element.data)  # out of the map before the file closes
    return ply


# what plyfile's header parser also splits words on (str.split), beside spaces and tabs: a line written with one
# of them would be read by plyfile and missed by _ELEMENT, its count never checked
_OTHER_BLANKS = re.compile(rb"[\x0b\x0c\x1c-\x1f]")


def _layout(data: bytes) -> tuple[plyfile.PlyData, list[int], int] | None:
    """(the header's elements and properties, each element's declared count, where the data starts), read from the
    header alone (its counts set to 0 for plyfile); None when there is no end_header line."""
    end = _header_end(data)
    if end is None:
        return None
    header = data[:end]
    blank = _OTHER_BLANKS.search(header)
    if blank:
        raise ValueError(f"the header holds the control character {blank.group()!r} at byte {blank.start()}; "
                         "expected words separated by spaces or tabs")
    counts = [n for _name, n in _element_counts(header)]
    layout = plyfile.PlyData.read(io.BytesIO(_ELEMENT.sub(rb"\g<1>0", header)))
    if len(counts) != len(layout.elements):  # an element line the pattern does not see
        raise ValueError(f"the header has {len(layout.elements)} elements, {len(counts)} of them read")
    return layout, counts, end


def _ascii_vertices(data: bytes, layout: plyfile.PlyData, counts: list[int], end: int) -> plyfile.PlyData | None:
    """The vertex element of an ASCII PLY, rows parsed by numpy, when it is the first element and has no list
    properties; None otherwise (or when numpy cannot parse the rows: plyfile then names the bad row)."""
    if not layout.text or not layout.elements or layout.elements[0].name != "vertex":
        return None
    vertex = layout.elements[0]
    if any(isinstance(prop, plyfile.PlyListProperty) for prop in vertex.properties):
        return None
    try:
        rows = np.loadtxt(io.BytesIO(data[end:]), dtype=vertex.dtype(), max_rows=counts[0], comments=None, ndmin=1)
    except (ValueError, OverflowError):  # OverflowError: a value out of its type's range (300 for a uchar)
        return None
    if len(rows) != counts[0]:
        return None
    return plyfile.PlyData([plyfile.PlyElement.describe(rows, "vertex")], text=True)


def _check_counts(data: bytes, layout: plyfile.PlyData, counts: list[int], end: int, label: str) -> None:
    """plyfile allocates every element's declared rows before it reads them (an 'element face 10000000000' line
    asks for ~100 GB): refuse a header whose counts need more bytes than the file has after it. A binary row takes
    at least its scalars' sizes and its lists' length fields; an ASCII row two characters per value. A row of an
    element without properties is counted as one byte, not none: plyfile's general path still visits each row (a
    260-byte file declaring 10^12 of them would take it hours)."""
    need = 0
    for element, count in zip(layout.elements, counts, strict=True):
        if layout.text:
            row = 2 * len(element.properties)
        else:
            row = sum(np.dtype(p.len_dtype if isinstance(p, plyfile.PlyListProperty) else p.val_dtype).itemsize
                      for p in element.properties)
        need += count * max(row, 1)
    if need > len(data) - end + 1:  # + 1: the last ASCII row may lack its newline
        declared = ", ".join(f"{n} {e.name}" for e, n in zip(layout.elements, counts, strict=True))
        raise ValueError(f"{label}: malformed PLY: the header declares {declared} rows, at least {need} bytes, and "
                         f"the file holds {len(data) - end} after the header (truncated?)")


def _parse(data: bytes, label: str, vertices_only: bool = False) -> plyfile.PlyData:
    if not data.startswith(b"ply"):
        raise ValueError(f"{label}: not a PLY file (it does not start with 'ply')")
    errors = (plyfile.PlyParseError, ValueError, TypeError, IndexError, EOFError, OverflowError)
    try:
        header = _layout(data)
    except errors as err:
        raise ValueError(f"{label}: malformed PLY: {err}") from err
    if header is None:  # never handed to plyfile: its counts could not be checked against the file's size
        raise ValueError(f"{label}: malformed PLY: no end_header line")
    _check_counts(data, *header, label)
    if header[0].text:  # one element row a line, split into one object a value
        check_line_lengths(data, f"{label}: malformed PLY", header[2])
    try:
        if not header[0].text:
            return _read_binary(data)
        fast = _ascii_vertices(data, *header) if vertices_only else None
        return fast if fast is not None else plyfile.PlyData.read(io.BytesIO(data))
    except errors as err:
        raise ValueError(f"{label}: malformed PLY: {err}") from err


def _to_uint8_colors(channels: list[np.ndarray], points: np.ndarray, label: str) -> np.ndarray:
    rgb = np.stack(channels, axis=1)
    if np.issubdtype(rgb.dtype, np.floating):
        rgb = finite_colours(rgb, points, label)
        # Float colours are 0-1 by convention; values above 1 are taken as already 0-255.
        scale = 255.0 if rgb.size == 0 or rgb.max() <= 1.0 else 1.0
        rgb = np.rint(rgb * scale)
    elif rgb.dtype in (np.uint16, np.int32, np.uint32) and rgb.size and rgb.max() > 255:
        rgb = np.rint(rgb / 257.0)  # 16-bit colours (0-65535, as some scanners write): 65535 -> 255, not clipped
    return np.clip(rgb, 0, 255).astype(np.uint8)


def _vertex_cloud(ply: plyfile.PlyData, label: str) -> PointCloud:
    if "vertex" not in ply:
        raise ValueError(f"{label}: PLY has no 'vertex' element (elements: {[e.name for e in ply.elements]})")
    vertex = ply["vertex"].data
    names = vertex.dtype.names or ()
    missing = [axis for axis in "xyz" if axis not in names]
    if missing:
        raise ValueError(f"{label}: PLY vertex element lacks properties {missing} (has {list(names)})")
    for prop in names:
        if vertex.dtype[prop].kind == "O":
            raise ValueError(f"{label}: list property {prop!r} on vertices is not supported")
    points = np.stack([vertex[axis] for axis in "xyz"], axis=1).astype(np.float32)  # (N, 3)
    used = {"x", "y", "z"}
    colors = None
    for triple in _COLOR_NAMES:
        if all(channel in names for channel in triple):
            colors = _to_uint8_colors([vertex[channel] for channel in triple], points, label)
            used.update(triple)
            break
    extra = {}
    for prop in names:
        if prop in used:
            continue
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
    return check_cloud(_vertex_cloud(_parse(data, label, vertices_only=True), label), label, nonfinite)


def _triangles(ply: plyfile.PlyData, n_vertices: int, label: str) -> np.ndarray:
    if "face" not in ply:
        return np.zeros((0, 3), dtype=np.int64)
    face = ply["face"].data
    key = next((k for k in ("vertex_indices", "vertex_index") if k in (face.dtype.names or ())), None)
    if key is None:
        raise ValueError(f"{label}: PLY face element has no 'vertex_indices' list")
    # plyfile gives a list property as an object array, or as fixed (F, 3) rows when it maps triangles
    if face.dtype[key].kind != "O" and face.dtype[key].shape != (3,):
        raise ValueError(f"{label}: PLY face property {key!r} is a {face.dtype[key]}; expected a list of vertex "
                         "indices ('property list uchar int ...')")
    polygons = face[key]
    if len(polygons) == 0:
        return np.zeros((0, 3), dtype=np.int64)
    index_type = np.asarray(polygons[0]).dtype  # one list type for every face
    if index_type.kind not in "iu":
        raise ValueError(f"{label}: PLY face indices are of type {index_type}; expected integers")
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


_PLY_TYPES = ("i1", "u1", "i2", "u2", "i4", "u4", "f4", "f8")  # PLY's scalar types, as numpy kind and size


def _ply_column(key: str, value: np.ndarray) -> np.ndarray:
    """``extra[key]`` in a PLY type: 64-bit integers (numpy's default int) become 32-bit ones when they fit."""
    if value.dtype.kind in "iu" and value.dtype.itemsize == 8:
        narrow = np.iinfo(f"{value.dtype.kind}4")
        if value.size and (value.min() < narrow.min or value.max() > narrow.max):
            raise ValueError(f"extra[{key!r}]: values outside [{narrow.min}, {narrow.max}] cannot be stored in a PLY "
                             f"(it has no 64-bit integers), got {value.min()}..{value.max()}")
        value = value.astype(narrow.dtype)
    if f"{value.dtype.kind}{value.dtype.itemsize}" not in _PLY_TYPES:
        raise ValueError(f"extra[{key!r}]: dtype {value.dtype} cannot be stored in a PLY; expected one of {_PLY_TYPES}")
    return value


def _vertex_array(
    points: np.ndarray, colors: np.ndarray | None, extra: dict[str, np.ndarray] | None
) -> np.ndarray:
    points = writable_points(points)
    n = points.shape[0]
    colors = writable_colors(colors, n)
    dtype_fields: list[tuple[str, str]] = [("x", "<f4"), ("y", "<f4"), ("z", "<f4")]
    columns: dict[str, np.ndarray] = {axis: points[:, i] for i, axis in enumerate("xyz")}
    if colors is not None:
        for i, channel in enumerate(("red", "green", "blue")):
            dtype_fields.append((channel, "u1"))
            columns[channel] = colors[:, i]
    for key, value in (extra or {}).items():
        value = _ply_column(key, writable_extra(key, value, n, columns))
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
    vertex = _vertex_array(points, colors, extra)
    elements = [plyfile.PlyElement.describe(vertex, "vertex")]
    if faces is not None:
        faces = np.asarray(faces)
        if faces.ndim != 2 or faces.shape[1] != 3 or faces.dtype.kind not in "iu":
            raise ValueError(f"faces: expected an (F, 3) integer array, got {faces.dtype} of shape {faces.shape}")
        if faces.size and (faces.min() < 0 or faces.max() >= len(vertex)):
            raise ValueError(f"faces: vertex indices must lie in [0, {len(vertex)}), got {faces.min()}..{faces.max()}")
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
