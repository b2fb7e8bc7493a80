"""One entry point for every point-cloud file format: ``load_points`` picks the reader from a file name or a
format name. Size limits are the caller's job (the service checks upload sizes before calling this).

Formats: ``ply``, ``pcd``, ``bin`` (headerless float32, ``columns`` per point), ``npy`` (an (N, C >= 3)
array, no pickles), ``xyz`` / ``txt`` / ``csv`` (one point a line, whitespace or comma separated). Columns
beyond x y z are interpreted by count: 4 = intensity (KITTI), 5 = intensity, ring (nuScenes), 6 = r g b
(0-255, or 0-1 floats scaled to 0-255; VoteNet and SUN RGB-D); any other count gives ``extra['features']``.
"""

from __future__ import annotations

import io
import os
import re
from array import array
from collections.abc import Iterator
from pathlib import PurePath

import numpy as np

from model_core.data.cloud import (
    PointCloud,
    Source,
    check_cloud,
    check_line_lengths,
    finite_colours,
    read_source,
    source_label,
)
from model_core.data.kitti import read_float32_bin
from model_core.data.npy import read_npy
from model_core.data.pcd import read_pcd
from model_core.data.ply import read_ply

FORMATS = ("ply", "pcd", "bin", "npy", "xyz", "txt", "csv")


def _format_of(source: Source, filename_or_format: str | None) -> tuple[str, str]:
    """(format, the lower-cased file name it came from or '')."""
    if filename_or_format is None:
        if not isinstance(source, str | os.PathLike):
            raise ValueError("filename_or_format: required when the input is bytes or a stream")
        filename_or_format = str(source)
    if not isinstance(filename_or_format, str):
        raise ValueError(f"filename_or_format: expected a file name or one of {FORMATS}, got "
                         f"{type(filename_or_format).__name__}")
    text = filename_or_format.strip().lower().lstrip(".")
    if text in FORMATS:
        return text, ""
    suffix = PurePath(text).suffix.lstrip(".")
    if suffix not in FORMATS:
        raise ValueError(
            f"filename_or_format: unsupported format {filename_or_format!r}; expected one of {FORMATS}"
        )
    return suffix, text


def cloud_from_columns(values: np.ndarray, label: str) -> PointCloud:
    """A PointCloud from an (N, C >= 3) table whose first three columns are x y z (module docstring)."""
    if values.ndim != 2 or values.shape[1] < 3:
        raise ValueError(f"{label}: expected an (N, C >= 3) table of points, got shape {values.shape}")
    if values.dtype.kind not in "fiu":
        raise ValueError(f"{label}: expected numeric values, got dtype {values.dtype}")
    # beyond float32's range becomes Inf: check_cloud refuses it in a point, the other columns carry it as it is
    with np.errstate(over="ignore"):
        points = values[:, :3].astype(np.float32)  # (N, 3)
        rest = values[:, 3:]  # (N, C - 3)
        colors = None
        extra: dict[str, np.ndarray] = {}
        if rest.shape[1] == 1:
            extra["intensity"] = rest[:, 0].astype(np.float32)
        elif rest.shape[1] == 2:
            extra["intensity"] = rest[:, 0].astype(np.float32)
            extra["ring"] = rest[:, 1].astype(np.float32)
        elif rest.shape[1] == 3:
            if np.issubdtype(rest.dtype, np.floating):
                rest = finite_colours(rest, points, label)
            scale = 255.0 if rest.size and np.issubdtype(rest.dtype, np.floating) and rest.max() <= 1.0 else 1.0
            colors = np.clip(np.rint(rest * scale), 0, 255).astype(np.uint8)
        elif rest.shape[1] > 3:
            extra["features"] = rest.astype(np.float32)
    return PointCloud(points, colors, extra)


# line breaks to str.splitlines() (and count_lines) that numpy's text reader takes for spaces within a row: a table
# holding one goes the line-aware way, so that "1 2 3\f4 5 6" is two points, as the service's line count says
_BREAKS_NUMPY_JOINS = re.compile(rb"[\x0b\x0c\x1c-\x1e]")


def _read_table(data: bytes, label: str) -> np.ndarray:
    """Rows of numbers split by commas or whitespace, ``#`` and ``//`` comments skipped -> (N, C) float64.

    numpy's C parser reads well-formed tables (the Python split below took 13 s and 1.3 GB for a 56 MiB file);
    anything it refuses is read again line by line, which names what is wrong, into one float64 buffer (8 bytes a
    value, where the text takes at least 2). Lines longer than MAX_LINE_BYTES are refused first."""
    check_line_lengths(data, label)
    # an empty field before a value ("1,2,,4", ",1,2") would vanish in the whitespace split and shift the next
    # values into its column: refused (the slow path below names the line); a trailing comma shifts nothing
    empty_field = re.search(rb"(^|[\r\n])[ \t]*,|,[ \t]*,", data) is not None
    if not empty_field and not _BREAKS_NUMPY_JOINS.search(data):
        try:
            table = np.loadtxt(io.BytesIO(data.replace(b",", b" ")), comments=("#", "//"), ndmin=2)
            return table if table.size else np.zeros((0, 3), dtype=np.float64)
        except ValueError:
            pass
    try:
        text = data.decode("utf-8")
    except UnicodeDecodeError as err:
        raise ValueError(f"{label}: not a text file ({err})") from err
    values = array("d")  # the rows' values, one after another
    width = 0
    for number, line in enumerate(split_lines(text), 1):
        if line.lstrip().startswith(("#", "//")):
            continue
        if "," in line and any(not field.strip() for field in line.split(",")[:-1]):
            raise ValueError(f"{label}: line {number}: an empty field between commas ({line.strip()[:80]!r})")
        row = line.replace(",", " ").split()
        if not row:
            continue
        if width and len(row) != width:
            raise ValueError(f"{label}: line {number} has {len(row)} values, the rows before it {width}")
        width = len(row)
        try:
            values.extend(map(float, row))
        except ValueError:
            bad = next(v for v in row if not _is_float(v))
            raise ValueError(f"{label}: line {number}: non-numeric value {bad[:40]!r}") from None
    if not width:
        return np.zeros((0, 3), dtype=np.float64)
    return np.frombuffer(values, dtype=np.float64).reshape(-1, width)  # (N, C)


_LINE_BREAK = re.compile("\r\n|[\n\r\x0b\x0c\x1c-\x1e\x85\u2028\u2029]")  # every break str.splitlines() knows


def split_lines(text: str) -> Iterator[str]:
    """The lines of ``str.splitlines()``, one at a time: a table's slow path keeps one line, not all of them."""
    start = 0
    for brk in _LINE_BREAK.finditer(text):
        yield text[start : brk.start()]
        start = brk.end()
    if start < len(text):
        yield text[start:]


def _is_float(text: str) -> bool:
    try:
        float(text)
    except ValueError:
        return False
    return True


def load_points(
    path_or_bytes: Source,
    filename_or_format: str | None = None,
    *,
    columns: int | None = None,
    nonfinite: str | None = None,
) -> PointCloud:
    """Read a point cloud in any supported format.

    path_or_bytes: a path, the file's bytes or a binary stream.
    filename_or_format: the file name (its extension decides) or a format name from FORMATS; optional for
    paths.
    columns: float32 values per point of a ``.bin`` (default 5 for nuScenes ``*.pcd.bin``, 4 otherwise, i.e.
    KITTI velodyne; an N x 4 x 4-byte file is ambiguous, so pass 3 for plain xyz).
    nonfinite: 'raise' or 'drop' for NaN/inf points; None uses the reader's default ('drop' for PCD, whose
    organised clouds mark missing returns with NaN; 'raise' otherwise).
    Returns PointCloud(points (N, 3) float32, colors (N, 3) uint8 | None, extra).
    Raises ValueError naming the file when it is malformed.
    """
    fmt, filename = _format_of(path_or_bytes, filename_or_format)
    label = source_label(path_or_bytes, filename or None)
    if fmt == "ply":
        return read_ply(path_or_bytes, name=label, nonfinite=nonfinite or "raise")
    if fmt == "pcd":
        return read_pcd(path_or_bytes, name=label, nonfinite=nonfinite or "drop")
    if fmt == "bin":
        if columns is None:
            columns = 5 if filename.endswith(".pcd.bin") else 4
        values = read_float32_bin(path_or_bytes, columns, name=label, finite=nonfinite != "drop")
        return check_cloud(cloud_from_columns(values, label), label, nonfinite or "raise")
    data, label = read_source(path_or_bytes, label)
    values = read_npy(data, label) if fmt == "npy" else _read_table(data, label)
    return check_cloud(cloud_from_columns(values, label), label, nonfinite or "raise")
