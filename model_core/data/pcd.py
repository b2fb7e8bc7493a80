"""PCD point clouds (PCL's format): ``DATA ascii``, ``binary`` and ``binary_compressed`` (LZF).

Reading goes through pypcd4 (checked against the real PCL files in ``real-data``: ``pcl_car6.pcd`` and the
organised ``pcl_office1.pcd`` are binary_compressed); this module adds the validation pypcd4 leaves out
(truncated data, point counts, missing x y z) and turns the packed ``rgb``/``rgba`` field into uint8
colours. Writing is done here (ASCII with ``%.9g``, which round-trips float32 exactly; pypcd4 writes fixed
``%.10f``).

Organised clouds (HEIGHT > 1, e.g. Kinect frames) mark missing returns with NaN; ``read_pcd`` drops those
points by default (``nonfinite='drop'``), as PCL's ``removeNaNFromPointCloud`` does.
"""

from __future__ import annotations

import io
import os
import re
import struct
from typing import BinaryIO

import lzf
import numpy as np
import pypcd4

from model_core.data.cloud import (
    PointCloud,
    Source,
    check_cloud,
    check_line_lengths,
    open_sink,
    read_source,
    writable_colors,
    writable_extra,
    writable_points,
)

_ENCODINGS = ("ascii", "binary", "binary_compressed")
_PCD_TYPES = {"f": "F", "u": "U", "i": "I"}
_PCD_SIZES = {"f": (4, 8), "u": (1, 2, 4, 8), "i": (1, 2, 4, 8)}  # what read_pcd reads (pypcd4 has no float16)
_PAD_PREFIX = "#$%&~~"  # pypcd4's name for padding fields declared as "_"
MAX_VALUES_PER_POINT = 1024  # the widest PCL point type, the ESF descriptor, has 640


def _header(data: bytes, label: str) -> tuple[list[str], int]:
    """The PCD header lines up to and including DATA (comments dropped) and the offset of the data after them;
    raises when there is no DATA line. The lines are the ones pypcd4 reads (split at \n, UTF-8, stripped, the
    first to start with "DATA" in capitals the last), so that the sizes checked here are the sizes it reads."""
    end = 0
    lines: list[str] = []
    while end < len(data) and len(lines) < 64:
        stop = data.find(b"\n", end)
        stop = len(data) if stop < 0 else stop
        try:
            line = data[end:stop].decode("utf-8").strip()
        except UnicodeDecodeError as err:
            raise ValueError(f"{label}: PCD header line at byte {end} is not UTF-8 ({err.reason})") from None
        end = stop + 1
        if line and not line.startswith("#"):
            lines.append(line)
            if line.startswith("DATA"):
                return lines, end
    raise ValueError(f"{label}: not a PCD file (no DATA line in the header)")


def _points(header: dict[str, list[str]]) -> int:
    if header.get("POINTS"):
        return int(header["POINTS"][0])
    return int(header["WIDTH"][0]) * int((header.get("HEIGHT") or ["1"])[0])


def declared_points(data: bytes) -> int | None:
    """The point count a PCD header declares (POINTS, else WIDTH x HEIGHT), from the header alone; None without a
    readable one. Lets a caller refuse a file that is too large before any of it is parsed."""
    try:
        return _points(_check_header(_header(data, "pcd")[0], "pcd"))
    except (ValueError, KeyError, IndexError):
        return None


def declared_data_bytes(data: bytes) -> int | None:
    """The size of the point table a PCD header declares (points x the bytes of one point), from the header alone;
    None without a valid header. A binary_compressed file can hold ~88x more than its own size (LZF), so a caller
    that bounds memory checks this, not the file's size."""
    try:
        header = _check_header(_header(data, "pcd")[0], "pcd")
        return _points(header) * _row_bytes(header)
    except (ValueError, KeyError, IndexError):
        return None


def _counts(header: dict[str, list[str]]) -> list[str]:
    return header.get("COUNT") or ["1"] * len(header["FIELDS"])  # COUNT is optional: one value a field


def _row_bytes(header: dict[str, list[str]]) -> int:
    return sum(int(size) * int(count) for size, count in zip(header["SIZE"], _counts(header), strict=True))


def _check_header(lines: list[str], label: str) -> dict[str, list[str]]:
    for line in lines:  # pypcd4 takes a keyword in any letters: "POINTſ" would be POINTS here and nothing there
        if not line.split()[0].isascii():
            raise ValueError(f"{label}: PCD header line {line[:40]!r}: expected an ASCII keyword")
    header = {line.split()[0].upper(): line.split()[1:] for line in lines}
    for key in ("FIELDS", "SIZE", "TYPE", "WIDTH", "DATA"):
        if key not in header:
            raise ValueError(f"{label}: PCD header has no {key} line")
    n_fields = len(header["FIELDS"])
    for key in ("SIZE", "TYPE", "COUNT"):
        if key in header and len(header[key]) != n_fields:
            raise ValueError(
                f"{label}: PCD header {key} has {len(header[key])} entries for {n_fields} FIELDS"
            )
    if not header["DATA"]:
        raise ValueError(f"{label}: PCD header DATA line names no encoding, expected one of {_ENCODINGS}")
    if header["DATA"][0].lower() not in _ENCODINGS:
        raise ValueError(f"{label}: PCD DATA {header['DATA'][0]!r} is not one of {_ENCODINGS}")
    if len(lines) > 10:  # pypcd4 reads at most 10 header lines
        raise ValueError(f"{label}: PCD header has {len(lines)} lines, expected at most 10")
    for key in ("WIDTH", "HEIGHT", "POINTS"):
        if key in header and len(header[key]) != 1:
            raise ValueError(f"{label}: PCD header {key} has {len(header[key])} values, expected one")
    for key in ("SIZE", "COUNT", "WIDTH", "HEIGHT", "POINTS"):
        if not all(v.isascii() and v.isdigit() for v in header.get(key, [])):
            raise ValueError(f"{label}: PCD header {key} {' '.join(header[key])!r}: expected non-negative integers")
    if any(v not in ("1", "2", "4", "8") for v in header["SIZE"]):
        raise ValueError(f"{label}: PCD header SIZE {' '.join(header['SIZE'])!r}: expected sizes of 1, 2, 4 or 8 bytes")
    for field, kind, size in zip(header["FIELDS"], header["TYPE"], header["SIZE"], strict=True):
        sizes = _PCD_SIZES.get(kind.lower())
        if sizes is None or int(size) not in sizes:
            allowed = ", ".join(f"{t} {'/'.join(map(str, z))}" for t, z in _PCD_SIZES.items()).upper()
            raise ValueError(f"{label}: PCD field {field!r} has TYPE {kind} with SIZE {size}, expected one of "
                             f"(TYPE SIZE) {allowed}")
    if any(v == "0" for v in header.get("COUNT", [])):
        raise ValueError(f"{label}: PCD header COUNT {' '.join(header['COUNT'])!r}: expected counts >= 1")
    values = sum(int(v) for v in _counts(header))
    if values > MAX_VALUES_PER_POINT:  # pypcd4 builds one named column per value, before reading any data
        raise ValueError(f"{label}: PCD header COUNT gives {values} values per point, at most "
                         f"{MAX_VALUES_PER_POINT} are read")
    return header


def _unpack_rgb(values: np.ndarray) -> np.ndarray:
    """Packed 0x00RRGGBB (stored as float32 or uint32 bits) -> (N, 3) uint8."""
    if values.dtype.kind == "f":
        packed = np.ascontiguousarray(values, dtype=np.float32).view(np.uint32)
    else:
        packed = values.astype(np.uint32)
    return np.stack([(packed >> 16) & 255, (packed >> 8) & 255, packed & 255], axis=1).astype(np.uint8)


def _check_data_size(data: bytes, offset: int, header: dict[str, list[str]], label: str) -> None:
    """pypcd4 reads binary data by the header's size and passes a binary_compressed block's own two uint32 sizes
    (compressed, uncompressed) to LZF as they are: check both against the header and the file first, so that a
    damaged header cannot make it allocate more than the file can hold."""
    encoding = header["DATA"][0].lower() if header["DATA"] else ""
    points, row = _points(header), _row_bytes(header)
    expected = points * row
    if encoding == "binary" and expected > len(data) - offset:
        raise ValueError(f"{label}: PCD header says POINTS {points}, the data holds "
                         f"{(len(data) - offset) // row} ({len(data) - offset} bytes of {row}-byte points; truncated?)")
    if encoding != "binary_compressed" or not expected:
        return
    if len(data) < offset + 8:
        raise ValueError(f"{label}: PCD binary_compressed data has no size fields (truncated?)")
    compressed, uncompressed = struct.unpack_from("<II", data, offset)
    if uncompressed != expected:
        raise ValueError(f"{label}: PCD binary_compressed data says it decompresses to {uncompressed} bytes, the "
                         f"header's points x fields make {expected}")
    if compressed > len(data) - offset - 8:
        raise ValueError(f"{label}: PCD binary_compressed data says {compressed} compressed bytes, the file holds "
                         f"{len(data) - offset - 8} (truncated?)")


def _corrupt_block(data: bytes, offset: int, header: dict[str, list[str]], label: str) -> str | None:
    """Why pypcd4 failed, when the reason is a damaged binary_compressed block (LZF answers None or raises, and
    pypcd4 then fails on len(None)); None otherwise. Only run after a failure: a good block is decompressed once."""
    if (header["DATA"][0].lower() != "binary_compressed") or len(data) < offset + 8:
        return None
    compressed, uncompressed = struct.unpack_from("<II", data, offset)  # bounded by _check_data_size
    try:
        unpacked = lzf.decompress(data[offset + 8 : offset + 8 + compressed], uncompressed)
    except ValueError:
        unpacked = None
    if unpacked is not None:
        return None
    return (f"{label}: PCD binary_compressed data is corrupt (LZF could not decompress its {compressed} bytes to "
            f"{uncompressed})")


_EDGE_BLANKS = re.compile(rb"^[ \t]+|[ \t]+(?=\r?$)", re.M)
_INNER_BLANKS = re.compile(rb"[ \t]{2,}|\t")


def _single_spaced(data: bytes, start: int) -> bytes:
    """``data`` with the values of its ASCII point rows (from byte ``start``) one space apart: PCL reads values split
    by any run of spaces and tabs, pypcd4 (numpy's ``delimiter=" "``) only by one space, and refused a tab-separated
    file. A file that needs nothing comes back as it is, not copied (substring searches from ``start``; a regex pass
    took as long as the read)."""
    odd = (any(data.find(blank, start) >= 0 for blank in (b"\t", b"  ", b"\n ", b" \n", b" \r"))
           or data[start : start + 1] == b" " or data.endswith(b" "))
    if not odd:
        return data
    return data[:start] + _INNER_BLANKS.sub(b" ", _EDGE_BLANKS.sub(b"", data[start:]))


def _decode(data: bytes, label: str) -> PointCloud:
    lines, offset = _header(data, label)
    header = _check_header(lines, label)
    _check_data_size(data, offset, header, label)
    if header["DATA"][0].lower() == "ascii":
        check_line_lengths(data, label, offset)
        data = _single_spaced(data, offset)
    try:
        cloud = pypcd4.PointCloud.from_fileobj(io.BufferedReader(io.BytesIO(data)))
    except (ValueError, RuntimeError, TypeError, KeyError, IndexError, struct.error) as err:
        raise ValueError(_corrupt_block(data, offset, header, label) or f"{label}: malformed PCD: {err}") from err
    meta = cloud.metadata
    rows = np.atleast_1d(cloud.pc_data)
    if meta.points == 0:
        rows = np.zeros(0, dtype=meta.build_dtype())
    if rows.ndim != 1 or rows.shape[0] != meta.points:
        raise ValueError(
            f"{label}: PCD header says POINTS {meta.points}, the data holds {rows.shape[0]} (truncated?)"
        )
    if meta.width * meta.height != meta.points:
        raise ValueError(
            f"{label}: PCD WIDTH x HEIGHT = {meta.width} x {meta.height} != POINTS {meta.points}"
        )
    missing = [axis for axis in "xyz" if axis not in meta.fields]
    if missing:
        raise ValueError(f"{label}: PCD has no fields {missing} (fields: {list(meta.fields)})")
    counts = {field: count for field, count in zip(meta.fields, meta.count, strict=True) if field in ("x", "y", "z")}
    if any(count != 1 for count in counts.values()):
        raise ValueError(f"{label}: PCD fields x y z must have COUNT 1, got {counts}")
    points = np.stack([rows[axis] for axis in "xyz"], axis=1).astype(np.float32)  # (N, 3)
    colors = None
    extra: dict[str, np.ndarray] = {}
    for field, count in zip(meta.fields, meta.count, strict=True):
        if field in ("x", "y", "z") or field.startswith(_PAD_PREFIX):
            continue
        if count == 1:
            values = np.ascontiguousarray(rows[field])
        else:  # pypcd4 splits a COUNT > 1 field into field__0000 ... field__{count-1}
            values = np.stack([rows[f"{field}__{i:04d}"] for i in range(count)], axis=1)  # (N, C)
        if field in ("rgb", "rgba") and count == 1 and colors is None:
            colors = _unpack_rgb(values)
        else:
            extra[field] = values
    return PointCloud(points, colors, extra)


def read_pcd(path_or_bytes: Source, *, name: str | None = None, nonfinite: str = "drop") -> PointCloud:
    """Read a PCD file (ascii, binary or binary_compressed).

    path_or_bytes: a path, the file's bytes or a binary stream; name: the file's name for error messages.
    nonfinite: 'drop' (default) removes points with NaN/inf coordinates (PCL's marker for missing returns in
    organised clouds); 'raise' rejects them.
    Returns PointCloud(points (N, 3) float32, colors (N, 3) uint8 from a packed rgb/rgba field | None,
    extra {field: (N,) or (N, COUNT)}).
    Raises ValueError naming the file for a bad header, truncated data or missing x y z fields.
    """
    data, label = read_source(path_or_bytes, name)
    return check_cloud(_decode(data, label), label, nonfinite)


def _columns(
    points: np.ndarray, colors: np.ndarray | None, extra: dict[str, np.ndarray] | None, ascii_rgb: bool
):
    points = writable_points(points)
    n = points.shape[0]
    colors = writable_colors(colors, n)
    columns: dict[str, np.ndarray] = {axis: points[:, i].astype(np.float32) for i, axis in enumerate("xyz")}
    if colors is not None:
        c = colors.astype(np.uint32)
        packed = (c[:, 0] << 16) | (c[:, 1] << 8) | c[:, 2]  # (N,) 0x00RRGGBB
        # Binary files store rgb as float32 bits (PCL's PointXYZRGB); ASCII stores the integer (U 4).
        columns["rgb"] = packed if ascii_rgb else packed.view(np.float32)
    for key, value in (extra or {}).items():
        columns[key] = writable_extra(key, value, n, columns)
    return n, columns


def pcd_bytes(
    points: np.ndarray,
    colors: np.ndarray | None = None,
    encoding: str = "binary",
    extra: dict[str, np.ndarray] | None = None,
) -> bytes:
    """The bytes of a PCD v0.7 file holding points (N, 3) as float32, colors (N, 3) uint8 (a packed ``rgb``
    field) and extra {name: (N,)} numeric fields; encoding is 'ascii', 'binary' or 'binary_compressed'."""
    if encoding not in _ENCODINGS:
        raise ValueError(f"encoding: expected one of {_ENCODINGS}, got {encoding!r}")
    n, columns = _columns(points, colors, extra, ascii_rgb=encoding == "ascii")
    dtypes = [np.dtype(v.dtype).newbyteorder("<") for v in columns.values()]
    for key, dt in zip(columns, dtypes, strict=True):
        if dt.itemsize not in _PCD_SIZES.get(dt.kind, ()):
            raise ValueError(f"extra[{key!r}]: dtype {dt} cannot be stored in a PCD")
    header = (
        "\n".join(
            [
                "# .PCD v0.7 - Point Cloud Data file format",
                "VERSION 0.7",
                "FIELDS " + " ".join(columns),
                "SIZE " + " ".join(str(dt.itemsize) for dt in dtypes),
                "TYPE " + " ".join(_PCD_TYPES[dt.kind] for dt in dtypes),
                "COUNT " + " ".join("1" for _ in dtypes),
                f"WIDTH {n}",
                "HEIGHT 1",
                "VIEWPOINT 0 0 0 1 0 0 0",
                f"POINTS {n}",
                f"DATA {encoding}",
            ]
        ).encode()
        + b"\n"
    )
    if encoding == "ascii":
        formats = [
            "%.9g" if dt.kind == "f" and dt.itemsize == 4 else "%.17g" if dt.kind == "f" else "%d"
            for dt in dtypes
        ]
        body = io.StringIO()
        table = np.empty(n, dtype=[(k, dt) for k, dt in zip(columns, dtypes, strict=True)])
        for key, value in columns.items():
            table[key] = value
        np.savetxt(body, table, fmt=formats, delimiter=" ")
        return header + body.getvalue().encode()
    if encoding == "binary":
        table = np.empty(n, dtype=[(k, dt) for k, dt in zip(columns, dtypes, strict=True)])
        for key, value in columns.items():
            table[key] = value
        return header + table.tobytes()
    # binary_compressed: field after field (structure of arrays), LZF-compressed, after two uint32 sizes.
    raw = b"".join(
        np.ascontiguousarray(v, dtype=dt).tobytes() for v, dt in zip(columns.values(), dtypes, strict=True)
    )
    packed = lzf.compress(raw) if raw else b""
    if packed is None:  # incompressible: LZF gives up; store it as literal runs instead
        packed = _lzf_literal(raw)
    return header + struct.pack("<II", len(packed), len(raw)) + packed


def _lzf_literal(raw: bytes) -> bytes:
    """LZF stream of literal runs only (valid for any input, at most 1/32 larger)."""
    out = bytearray()
    for start in range(0, len(raw), 32):
        chunk = raw[start : start + 32]
        out.append(len(chunk) - 1)
        out += chunk
    return bytes(out)


def write_pcd(
    path_or_buffer: str | os.PathLike[str] | BinaryIO,
    points: np.ndarray,
    colors: np.ndarray | None = None,
    encoding: str = "binary",
    extra: dict[str, np.ndarray] | None = None,
) -> None:
    """Write a PCD file (see ``pcd_bytes``) to a path or a binary stream."""
    data = pcd_bytes(points, colors=colors, encoding=encoding, extra=extra)
    stream, owned = open_sink(path_or_buffer)
    try:
        stream.write(data)
    finally:
        if owned:
            stream.close()
