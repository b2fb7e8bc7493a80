"""The common result type of the point-cloud readers and the handling of their inputs.

Every reader accepts a path, the file's bytes (the HTTP service decodes uploads) or an open binary stream, and
names the file in its errors: the path, the stream's ``name`` or an explicit ``name=``
(``"<bytes>"`` otherwise).
"""

from __future__ import annotations

import os
import re
from pathlib import Path
from typing import BinaryIO, NamedTuple, TypeAlias

import numpy as np
import numpy.typing as npt

Source: TypeAlias = str | os.PathLike[str] | bytes | bytearray | memoryview | BinaryIO


class NonFiniteError(ValueError):
    """A file that reads, with points NaN, Inf or beyond float32's range: decodable but not usable (the service's
    422, where a file that cannot be read at all is its 400). The coordinates count, and a point's colour (it has
    to become 0-255); every reader carries the other columns (intensity, ring, ...) through as the file has them,
    NaN included."""


def finite_colours(rgb: np.ndarray, points: np.ndarray, label: str) -> np.ndarray:
    """``rgb`` (N, 3) float colours with the rows of non-finite ``points`` (N, 3) zeroed (those points are dropped
    or refused by ``check_cloud``, whatever their colour); a NonFiniteError when a finite point's colour is not
    finite."""
    rows = np.isfinite(points).all(axis=1)
    finite = np.isfinite(rgb).all(axis=1)
    if not finite[rows].all():
        bad = int(np.flatnonzero(rows & ~finite)[0])
        raise NonFiniteError(f"{label}: {int((rows & ~finite).sum())} colours are NaN or Inf (first at index {bad}); "
                             "expected finite red, green, blue values")
    return np.where(rows[:, None], rgb, 0)


def nonfinite_points(label: str, finite: npt.ArrayLike) -> NonFiniteError:
    """The error for the points whose row of ``finite`` (N,) bool is False: how many, and the first."""
    finite = np.asarray(finite, dtype=bool)
    bad = int(np.flatnonzero(~finite)[0])
    return NonFiniteError(f"{label}: {int((~finite).sum())} of {finite.size} points have non-finite coordinates "
                          f"(first at index {bad}); expected finite x, y, z within float32's range")


class PointCloud(NamedTuple):
    """A point cloud as read from a file.

    points: (N, 3) float32 xyz.
    colors: (N, 3) uint8 rgb (0-255), or None when the file has no colour.
    extra: every other per-point attribute, name -> (N,) or (N, C) array (e.g. ``intensity``, ``label``).
    """

    points: np.ndarray
    colors: np.ndarray | None
    extra: dict[str, np.ndarray]


def source_label(source: Source, name: str | None = None) -> str:
    """The name used for ``source`` in error messages."""
    if name is not None:
        return name
    if isinstance(source, str | os.PathLike):
        return str(source)
    stream_name = getattr(source, "name", None)
    return str(stream_name) if isinstance(stream_name, str) else "<bytes>"


def read_source(source: Source, name: str | None = None) -> tuple[bytes, str]:
    """Read the whole of ``source``; returns (data, label) with the label for error messages."""
    label = source_label(source, name)
    if isinstance(source, bytes | bytearray | memoryview):
        return bytes(source), label
    if isinstance(source, str | os.PathLike):
        path = Path(source)
        if path.is_dir():
            raise IsADirectoryError(f"{label}: a directory; expected a point-cloud file")
        if not path.is_file():
            raise FileNotFoundError(f"{label}: no such file")
        return path.read_bytes(), label
    if hasattr(source, "read"):
        data = source.read()
        if not isinstance(data, bytes | bytearray):
            raise ValueError(f"{label}: expected a binary stream, got one that returns {type(data).__name__}")
        return bytes(data), label
    raise ValueError(f"source: expected a path, bytes or a binary stream, got {type(source).__name__}")


# Every line boundary str.splitlines() knows, as UTF-8 (bytes.splitlines() and numpy's text reader take \n, \r and
# \r\n), besides \n and \r, which are counted on their own
_OTHER_LINE_BREAKS = (b"\x0b", b"\x0c", b"\x1c", b"\x1d", b"\x1e", "\x85".encode(), "\u2028".encode(),
                      "\u2029".encode())


def count_lines(data: bytes) -> int:
    """How many lines ``str.splitlines()`` splits UTF-8 ``data`` into (\r\n counts once), counted without decoding
    or splitting it; no fewer than ``bytes.splitlines()`` or numpy's text reader find. For refusing an oversized
    file before it is parsed."""
    breaks = data.count(b"\n") + data.count(b"\r") - data.count(b"\r\n") + sum(map(data.count, _OTHER_LINE_BREAKS))
    return breaks + (bool(data) and not data.endswith((b"\n", b"\r", *_OTHER_LINE_BREAKS)))


# The longest line a text reader takes: a point's row of 1024 values of 25 characters is 25 KiB. The readers (numpy,
# plyfile, the table's slow path) hold a line's values as one object each before they can refuse a row: one line of
# 59 MiB, its header declaring one vertex, took 2.4 GB to refuse.
MAX_LINE_BYTES = 2**20
_LINE_PIECE = 8 * 2**20  # bytes scanned at a time for line breaks


def check_line_lengths(data: bytes, label: str, start: int = 0) -> None:
    """ValueError when a line of text ``data`` after byte ``start`` (lines end at \n or \r) is longer than
    MAX_LINE_BYTES; checked before the text is parsed, in 8 MiB pieces (no copy of the text)."""
    piece = _LINE_PIECE
    last = start - 1  # the last line break seen (before the first line: start - 1)
    for lo in range(start, len(data), piece):
        b = np.frombuffer(data, dtype=np.uint8, count=min(piece, len(data) - lo), offset=lo)
        ends = np.flatnonzero((b == 10) | (b == 13)) + lo  # (L,) the piece's line breaks
        lengths = np.diff(ends, prepend=last) - 1  # (L,) the lines they end
        long = np.flatnonzero(lengths > MAX_LINE_BYTES)
        if long.size:
            last = int(ends[long[0]] - lengths[long[0]] - 1)
        elif ends.size:
            last = int(ends[-1])
        if long.size or lo + len(b) - last - 1 > MAX_LINE_BYTES:  # a line ended, or one still open, too long
            raise ValueError(f"{label}: a line longer than {MAX_LINE_BYTES} bytes (from byte {last + 1}); expected "
                             "text lines of at most that (one point, or one element, a line)")


def open_sink(sink: str | os.PathLike[str] | BinaryIO) -> tuple[BinaryIO, bool]:
    """A binary stream for ``sink`` (a path or a stream); the flag says whether the caller must close it."""
    if isinstance(sink, str | os.PathLike):
        return open(sink, "wb"), True  # noqa: SIM115 (closed by the caller)
    if hasattr(sink, "write"):
        return sink, False
    raise TypeError(f"path_or_buffer: expected a path or a binary stream, got {type(sink).__name__}")


_ATTRIBUTE_NAME = re.compile(r"[A-Za-z_][A-Za-z0-9_]*")  # goes into a file's header as it is


def writable_points(points: np.ndarray) -> np.ndarray:
    """A writer's ``points``: an (N, 3) array of real numbers (not complex, bool or objects)."""
    points = np.asarray(points)
    if points.ndim != 2 or points.shape[1] != 3 or points.dtype.kind not in "fiu":
        raise ValueError(f"points: expected an (N, 3) array of real numbers, got {points.dtype} of shape "
                         f"{points.shape}")
    return points


def writable_colors(colors: np.ndarray | None, n: int) -> np.ndarray | None:
    """A writer's ``colors`` as (n, 3) uint8: integer rgb in 0-255 (floats are refused, not guessed at); None stays
    None."""
    if colors is None:
        return None
    colors = np.asarray(colors)
    if colors.shape != (n, 3) or colors.dtype.kind not in "iu":
        raise ValueError(f"colors: expected integer rgb in 0-255 (uint8) of shape ({n}, 3), got {colors.dtype} of "
                         f"shape {colors.shape}")
    if colors.size and (colors.min() < 0 or colors.max() > 255):
        raise ValueError("colors: values must lie in 0-255")
    return colors.astype(np.uint8)


def writable_extra(key: object, value: np.ndarray, n: int, taken: dict[str, np.ndarray]) -> np.ndarray:
    """A writer's ``extra[key]``: a name of ASCII letters, digits and underscores that is not in ``taken`` (the
    file's other columns), and an (n,) array of real numbers."""
    if not isinstance(key, str) or not _ATTRIBUTE_NAME.fullmatch(key):
        raise ValueError(f"extra[{key!r}]: expected a name of ASCII letters, digits and underscores, not starting "
                         "with a digit")
    value = np.asarray(value)
    if key in taken or value.shape != (n,) or value.dtype.kind not in "fiu":
        raise ValueError(f"extra[{key!r}]: expected a new ({n},) numeric attribute, got {value.dtype} {value.shape}")
    return value


def check_cloud(cloud: PointCloud, label: str, nonfinite: str = "raise") -> PointCloud:
    """Check shapes and finiteness of a decoded cloud; ``nonfinite='drop'`` removes NaN/inf points."""
    if nonfinite not in ("raise", "drop"):
        raise ValueError(f"nonfinite: expected 'raise' or 'drop', got {nonfinite!r}")
    points = np.ascontiguousarray(cloud.points, dtype=np.float32)
    n = points.shape[0]
    if points.ndim != 2 or points.shape[1] != 3:
        raise ValueError(f"{label}: expected (N, 3) points, got shape {points.shape}")
    for key, value in cloud.extra.items():
        if value.shape[0] != n:
            raise ValueError(f"{label}: attribute {key!r} has {value.shape[0]} values for {n} points")
    if cloud.colors is not None and cloud.colors.shape != (n, 3):
        raise ValueError(f"{label}: expected (N, 3) colours, got shape {cloud.colors.shape} for {n} points")
    finite = np.isfinite(points).all(axis=1)
    if finite.all():
        return PointCloud(points, cloud.colors, cloud.extra)
    if nonfinite == "raise":
        raise nonfinite_points(label, finite)
    colors = None if cloud.colors is None else cloud.colors[finite]
    extra = {key: value[finite] for key, value in cloud.extra.items()}
    return PointCloud(points[finite], colors, extra)
