"""Bodies in, answers out: the formats of the HTTP API, as functions of bytes and arrays (``read_form`` and
``read_points_body`` also read the Starlette request a body comes in), and ``Job``, what a decoded completion
request is to the runtime.

Request bodies: ``application/json``, ``application/octet-stream`` (little-endian float32, N x 3),
``application/x-npy`` (``allow_pickle=False``), ``application/x-ply`` (ascii or binary) and ``multipart/form-data``
(a ``file`` part whose extension picks the reader). Answers: JSON, octet-stream, x-npy or x-ply, chosen by
``Accept``.

A body that cannot be decoded at all raises ``MalformedInput`` (400); one that decodes to something unusable
(empty, NaN/Inf, wrong shape, bad box) raises ``InvalidInput`` (422); too many points raise ``TooManyPoints`` (413).
"""

from __future__ import annotations

import json
import math
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import PurePath
from typing import Any

import numpy as np
from pydantic import ValidationError
from starlette.datastructures import UploadFile
from starlette.requests import Request
from starlette.responses import JSONResponse, Response

from model_core.data.cloud import NonFiniteError, PointCloud, count_lines
from model_core.data.formats import FORMATS, load_points
from model_core.data.npy import declared_shape, npy_bytes, read_npy
from model_core.data.pcd import declared_data_bytes, declared_points
from model_core.data.ply import declared_vertices, ply_bytes, read_ply
from model_core.geometry.boxes import Box3D
from model_core.pipelines.completion import CompletionResult
from service.errors import (
    InvalidInput,
    MalformedInput,
    NotAcceptable,
    TooManyPoints,
    UnsupportedMediaType,
    brief,
    validation_message,
)
from service.schemas import BoxIn, CompleteOptions

JSON = "application/json"
OCTET = "application/octet-stream"
NPY = "application/x-npy"
PLY = "application/x-ply"
MULTIPART = "multipart/form-data"

ANSWER_TYPES = (JSON, OCTET, NPY, PLY)
BODY_TYPES = (JSON, OCTET, NPY, PLY, MULTIPART)
_ALIASES = {"application/npy": NPY, "application/ply": PLY, "text/ply": PLY}


@dataclass(frozen=True)
class Job:
    """One validated completion request: points (N, 3) float32 and the options."""

    points: np.ndarray
    box: Box3D | None
    model: str | None
    num_points: int


# ---------------------------------------------------------------------------------------------- media types


def media_type(content_type: str | None) -> str:
    """``'Application/JSON; charset=utf-8'`` -> ``'application/json'`` (aliases resolved, '' when absent)."""
    base = (content_type or "").split(";", 1)[0].strip().lower()
    return _ALIASES.get(base, base)


def _specificity(media_range: str, kind: str) -> int:
    """How closely ``media_range`` (``*/*``, ``type/*`` or a type) names ``kind``: 2 exactly, 1 by its type, 0 by
    ``*/*``; -1 when it does not match."""
    if media_range == kind:
        return 2
    if media_range == "*/*":
        return 0
    if media_range.endswith("/*") and kind.split("/", 1)[0] == media_range[:-2]:
        return 1
    return -1


def negotiate(accept: str | None, offered: tuple[str, ...] = ANSWER_TYPES) -> str:
    """The answer type for an ``Accept`` header (RFC 9110 12.5.1): each offered type takes the q of the most
    specific media range that matches it (``model/*``, ``application/*``, ``*/*``), so ``type;q=0`` refuses a
    type even under a wildcard; the highest q wins, then a type named outright over one matched by a wildcard,
    then the first offered. No header means the first. Raises NotAcceptable when nothing offered is accepted."""
    if not accept or not accept.strip():
        return offered[0]
    items = []
    for item in accept.split(","):
        parts = [p.strip() for p in item.split(";")]
        q = 1.0
        for param in parts[1:]:
            name, _, value = param.partition("=")
            if name.strip().lower() == "q":  # parameter names are case-insensitive (RFC 9110 5.6.6)
                try:
                    q = float(value)
                except ValueError:
                    q = 0.0
        items.append((_ALIASES.get(parts[0].lower(), parts[0].lower()), q if math.isfinite(q) else 0.0))
    best, best_key = None, (0.0, -1)
    for kind in offered:  # in order: the first offered wins ties
        matches = [(_specificity(media_range, kind), q) for media_range, q in items]
        specificity = max(spec for spec, _ in matches)
        if specificity < 0:
            continue
        key = (max(q for spec, q in matches if spec == specificity), specificity)
        if key[0] > 0 and key > best_key:
            best, best_key = kind, key
    if best is None:
        raise NotAcceptable(f"Accept: none of {brief(accept)} is offered here; offered: {', '.join(offered)}")
    return best


# --------------------------------------------------------------------------------------------- validation


def check_points(values: Any, max_points: int, name: str = "points", columns: tuple[int, ...] = (3,),
                 shape: str = "an (N, 3) array") -> np.ndarray:
    """(N, C) float32 from anything array-like, C one of ``columns`` (``shape`` names them in messages);
    InvalidInput (422) or TooManyPoints (413) otherwise."""
    if isinstance(values, list):  # parsed JSON, where numpy would also take "1.5" and true as numbers
        _check_json_numbers(values, name, shape)
        _check_rows(values, name, shape)
    try:
        with np.errstate(all="ignore"):  # what does not convert to a finite value is reported below
            arr = np.asarray(values, dtype=np.float64)
    except (ValueError, TypeError, OverflowError) as e:
        raise InvalidInput(f"{name}: expected {shape} of numbers ({e})") from e
    if arr.size == 0:
        raise InvalidInput(f"{name}: expected {shape} with at least one point (N >= 1), got an empty cloud")
    if arr.ndim != 2 or arr.shape[1] not in columns:
        raise InvalidInput(f"{name}: expected {shape}, got shape {arr.shape}")
    if arr.shape[0] > max_points:
        raise TooManyPoints(f"{name}: {arr.shape[0]} points, at most {max_points} are accepted")
    with np.errstate(over="ignore"):  # beyond float32's range (3.4e38) becomes Inf, reported next
        arr = arr.astype(np.float32)
    finite = np.isfinite(arr).all(axis=1)
    if not finite.all():
        raise InvalidInput(f"{name}: {int((~finite).sum())} point(s) with NaN or Inf or beyond float32's range "
                           f"(first at index {int(np.flatnonzero(~finite)[0])})")
    return arr


def _check_rows(rows: list, name: str, shape: str) -> None:
    """InvalidInput naming the row when a JSON point list mixes rows and numbers or rows of different lengths
    (numpy's own message for both speaks of an 'inhomogeneous shape')."""
    nested = [isinstance(row, list) for row in rows]
    if any(nested) and not all(nested):
        i = nested.index(not nested[0])
        raise InvalidInput(f"{name}: expected {shape}; row {i} is {'a list' if nested[i] else 'a number'} where row 0 "
                           f"is {'a list' if nested[0] else 'a number'}")
    if all(nested) and len({len(row) for row in rows}) > 1:
        i = next(i for i, row in enumerate(rows) if len(row) != len(rows[0]))
        raise InvalidInput(f"{name}: expected {shape}, every row of one length; row 0 has {len(rows[0])} values, "
                           f"row {i} has {len(rows[i])}")


def _check_json_numbers(rows: list, name: str, shape: str) -> None:
    """InvalidInput when a JSON point list holds anything but numbers (strings, true / false, null, objects);
    rows that are not lists are left to the shape check. As long as the conversion to an array that follows:
    0.5 ms for 2048 points, 50 ms for 200,000 (2026-12-18, AMD EPYC)."""
    kinds: set[type] = set()
    for row in rows:
        kinds.update(map(type, row) if isinstance(row, list) else (type(row),))
    bad = kinds - {int, float, list}
    if bad:
        raise InvalidInput(f"{name}: expected {shape} of numbers, got values of JSON type "
                           f"{', '.join(sorted(JSON_TYPE_NAMES.get(t, t.__name__) for t in bad))}")


JSON_TYPE_NAMES = {str: "string", bool: "boolean", type(None): "null", dict: "object"}


def box_from_model(box: BoxIn, name: str = "box") -> Box3D:
    try:
        return Box3D(center=np.array(box.center), size=np.array(box.size), yaw=box.yaw)
    except ValueError as e:
        raise InvalidInput(f"{name}: {e}") from e


def parse_box_query(text: str) -> Box3D:
    """``'cx,cy,cz,l,w,h,yaw'`` -> Box3D; InvalidInput otherwise."""
    parts = [p.strip() for p in text.split(",")]
    if len(parts) != 7:
        raise InvalidInput(f"box: expected 7 comma-separated numbers cx,cy,cz,l,w,h,yaw, got {len(parts)} values")
    try:
        values = np.array([float(p) for p in parts])
    except ValueError as e:
        raise InvalidInput(f"box: expected 7 comma-separated numbers cx,cy,cz,l,w,h,yaw ({e})") from e
    if not np.isfinite(values).all():
        raise InvalidInput(f"box: expected 7 finite numbers cx,cy,cz,l,w,h,yaw, got {brief(text)}")
    try:
        return Box3D.from_array(values)
    except ValueError as e:
        raise InvalidInput(f"box: {e}") from e


def parse_box_json(text: str | bytes) -> Box3D:
    """A ``box`` form field: the JSON object of the JSON body. An empty field is an error, as ``?box=`` is: a
    client whose box came out empty must not get the canonical frame back without a word. A UTF-8 byte-order
    mark before it is read past, as for a JSON body (which json reads with one)."""
    text = text.removeprefix("\ufeff") if isinstance(text, str) else text.removeprefix(b"\xef\xbb\xbf")
    if not text.strip():
        raise InvalidInput('box: the form field is empty; expected the box JSON {"center": [x, y, z], "size": '
                           '[l, w, h], "yaw": rad}, or no box field for the canonical frame')
    try:
        return box_from_model(BoxIn.model_validate_json(text))
    except ValidationError as e:
        errors = e.errors()
        if any(err.get("type") == "json_invalid" for err in errors):
            raise MalformedInput(f"box: not valid JSON ({errors[0].get('msg')})") from e
        raise InvalidInput(validation_message(errors, "box")) from e


# ------------------------------------------------------------------------------------------------- bodies


def load_json(body: bytes) -> Any:
    """A JSON request body; MalformedInput (400) when it is not JSON."""
    import orjson  # ~4x faster than json for long point lists; orjson.JSONDecodeError subclasses json's

    try:
        return orjson.loads(body)
    except json.JSONDecodeError:
        pass  # strict JSON failed; json also reads NaN / Infinity, which validation then rejects with a 422
    try:
        return json.loads(body)
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise MalformedInput(f"body: not valid JSON ({e})") from e
    except RecursionError as e:  # arrays nested thousands deep: orjson stops at 1024 levels, json at the stack
        raise MalformedInput("body: not valid JSON (arrays or objects nested too deeply)") from e
    except ValueError as e:  # an integer of thousands of digits: Python's int() refuses to convert it
        raise MalformedInput(f"body: a number JSON cannot hold ({e})") from e


def _options(obj: Any, where: str) -> tuple[Any, CompleteOptions]:
    if not isinstance(obj, dict):
        raise InvalidInput(f"{where}: expected a JSON object with 'points', got {type(obj).__name__}")
    if "points" not in obj:
        raise InvalidInput(f"{where}.points: field required")
    rest = {k: v for k, v in obj.items() if k != "points"}
    try:
        options = CompleteOptions.model_validate(rest)
    except ValidationError as e:
        raise InvalidInput(validation_message(list(e.errors()), where)) from e
    return obj["points"], options


def job_from_object(obj: Any, max_points: int, where: str = "body") -> Job:
    """A Job from one parsed JSON request object ``{"points": ..., "box": ..., "model": ..., "num_points": ...}``."""
    points, options = _options(obj, where)
    box = box_from_model(options.box, f"{where}.box") if options.box is not None else None
    return Job(check_points(points, max_points, f"{where}.points"), box, options.model, options.num_points)


# Commas a JSON cloud object may hold besides its points' (box, model, num_points and their separators)
JSON_OPTION_COMMAS = 64


def check_json_values(body: bytes, max_points: int, objects: int = 1, per_point: int = 3) -> None:
    """Refuse a JSON body with more values than ``max_points`` points can have, before parsing it.

    Parsed JSON costs ~30-100 bytes of Python objects per number (a 57 MiB body of one flat array of floats took
    860 MB to parse), so the body limit alone does not bound memory. Every value in a JSON array but the last is
    followed by a comma, and a point has ``per_point`` numbers (x, y, z; a scene's may add r, g, b), so
    ``per_point * max_points`` commas, plus a few per cloud object for its options, bound every array the body can
    hold. (Deep nesting without commas is refused by the parser.)
    """
    limit = per_point * max_points + JSON_OPTION_COMMAS * objects
    commas = body.count(b",")
    if commas > limit:
        raise TooManyPoints(f"body: {commas} comma-separated JSON values, more than the {limit} that "
                            f"{max_points} points ({per_point} numbers each) and their options can take; "
                            f"at most {max_points} points are accepted in one request")


def decode_json(body: bytes, max_points: int) -> Job:
    """``POST /complete`` JSON body -> Job."""
    check_json_values(body, max_points)
    return job_from_object(load_json(body), max_points)


def decode_batch(body: bytes, max_points: int, max_items: int) -> list[Job]:
    """``POST /complete/batch`` JSON body -> Jobs in order; ``max_points`` bounds all its clouds together."""
    check_json_values(body, max_points, objects=max_items)
    obj = load_json(body)
    if not isinstance(obj, dict) or set(obj) != {"items"} or not isinstance(obj["items"], list):
        raise InvalidInput("body: expected a JSON object {\"items\": [{\"points\": ...}, ...]}")
    items = obj["items"]
    if not 1 <= len(items) <= max_items:
        raise InvalidInput(f"items: expected 1 to {max_items} clouds, got {len(items)}")
    jobs = [job_from_object(item, max_points, f"items.{i}") for i, item in enumerate(items)]
    total = sum(len(job.points) for job in jobs)
    if total > max_points:
        raise TooManyPoints(f"items: {total} points in all, at most {max_points} are accepted in one request")
    return jobs


def decode_octet(body: bytes, max_points: int) -> np.ndarray:
    """Little-endian float32 N x 3 -> (N, 3)."""
    if len(body) % 12:
        raise MalformedInput(f"body: {len(body)} bytes is not a whole number of float32 x y z rows (12 bytes)")
    if len(body) // 12 > max_points:
        raise TooManyPoints(f"points: {len(body) // 12} points, at most {max_points} are accepted")
    return check_points(np.frombuffer(body, dtype="<f4").reshape(-1, 3), max_points)


def decode_npy(body: bytes, max_points: int, name: str = "body", columns: tuple[int, ...] = (3,)) -> np.ndarray:
    """A ``.npy`` file holding an (N, C) numeric array (no pickles), C one of ``columns`` -> its (N, 3) x y z
    (a scene's ``columns=(3, 6)`` also takes x y z r g b rows, as its JSON body does)."""
    check_declared_size(body, "npy", name, max_points)
    try:
        arr = read_npy(body, name)
    except ValueError as e:
        raise MalformedInput(str(e)) from e
    if arr.dtype.kind not in "fiu":
        raise InvalidInput(f"{name}: expected a numeric (N, 3) array, got dtype {arr.dtype}")
    shape = "an (N, 3) array" if columns == (3,) else " or ".join(f"(N, {c})" for c in columns) + " array"
    return check_points(arr, max_points, name=name, columns=columns, shape=shape)[:, :3]


# Lines a text table may have besides its points' (a header, comments, blank lines)
TEXT_EXTRA_LINES = 64
# Bytes a PCD point may take in the decoded table (64 float32 fields): a binary_compressed file can decompress to
# ~88x its size, so the table's declared size is bounded, not only its point count
PCD_BYTES_PER_POINT = 256


def check_declared_size(data: bytes, suffix: str, name: str, max_points: int) -> None:
    """TooManyPoints from what file ``name`` of format ``suffix`` says about its size before it is parsed: the
    vertex or point count in a PLY or PCD header (and the size of a PCD's point table), the rows in a .npy header,
    the line count of a text table (a 56 MiB .xyz of 3 M lines took 9 s and 1.3 GB to parse only to be refused)."""
    if suffix == "ply":
        declared, what = declared_vertices(data), "vertices in its PLY header"
    elif suffix == "pcd":
        declared, what = declared_points(data), "points in its PCD header"
    elif suffix == "npy":
        shape = declared_shape(data)
        declared, what = (shape[0] if shape else None), f"rows in its .npy header (shape {shape})"
    elif suffix in ("xyz", "txt", "csv"):
        lines = count_lines(data)  # every line break the parsers split on, \r alone included
        declared = lines if lines > max_points + TEXT_EXTRA_LINES else None
        what = "lines"
    else:
        return
    if declared is not None and declared > max_points:
        raise TooManyPoints(f"{name}: {declared} {what}, at most {max_points} points are accepted")
    table = declared_data_bytes(data) if suffix == "pcd" else None
    if table is not None and table > max_points * PCD_BYTES_PER_POINT:
        raise TooManyPoints(f"{name}: its PCD header declares a point table of {table} bytes, at most "
                            f"{max_points * PCD_BYTES_PER_POINT} ({max_points} points x {PCD_BYTES_PER_POINT} "
                            "bytes) are read")


def _read_cloud(read: Callable[[], PointCloud], max_points: int) -> np.ndarray:
    """``read()``'s points, read once: its NonFiniteError (a file that reads, with NaN/Inf points) as InvalidInput
    (422), any other ValueError (a file that cannot be read) as MalformedInput (400)."""
    try:
        cloud = read()
    except NonFiniteError as e:
        raise InvalidInput(str(e)) from e
    except ValueError as e:
        raise MalformedInput(str(e)) from e
    return check_points(cloud.points, max_points)


def decode_ply(body: bytes, max_points: int, name: str = "body") -> np.ndarray:
    """A PLY file (ascii or binary) -> its vertices (N, 3)."""
    check_declared_size(body, "ply", name, max_points)
    return _read_cloud(lambda: read_ply(body, name=name), max_points)


def decode_file(data: bytes, filename: str, max_points: int, npy_columns: tuple[int, ...] = (3,)) -> np.ndarray:
    """An uploaded point-cloud file; its extension picks the reader (ply, npy, pcd, bin, xyz, txt, csv);
    ``npy_columns`` as ``decode_npy``'s ``columns``."""
    suffix = PurePath(filename.lower()).suffix.lstrip(".")
    if suffix == "ply":
        return decode_ply(data, max_points, filename)
    if suffix == "npy":
        return decode_npy(data, max_points, filename, npy_columns)
    if suffix not in FORMATS:
        raise UnsupportedMediaType(f"file: cannot read {brief(filename)}; expected one of .{', .'.join(FORMATS)}")
    check_declared_size(data, suffix, filename, max_points)
    return _read_cloud(lambda: load_points(data, filename), max_points)


async def read_form(request: Request, max_files: int = 3):
    """The multipart form of ``request``; a malformed one raises MalformedInput."""
    from starlette.exceptions import HTTPException

    try:
        return await request.form(max_files=max_files, max_fields=16)
    except HTTPException as e:  # Starlette turns most python-multipart errors into 400s
        raise MalformedInput(f"body: malformed multipart form ({e.detail})") from e
    except ValueError as e:  # the parser's own errors (a wrong boundary, a part without headers) are ValueErrors
        raise MalformedInput(f"body: malformed multipart form ({e})") from e


def check_form_fields(form, allowed: tuple[str, ...], hint: str = "") -> None:
    """InvalidInput for a form field not in ``allowed`` or given twice (a typo must not pass unnoticed)."""
    unknown = sorted({k for k in form if k not in allowed})
    if unknown:
        raise InvalidInput(f"form: unknown field(s) {', '.join(brief(k) for k in unknown[:5])}; expected "
                           f"{', '.join(map(repr, allowed))}" + (f" ({hint})" if hint else ""))
    twice = [k for k in allowed if len(form.getlist(k)) > 1]
    if twice:
        raise InvalidInput(f"form: field(s) {', '.join(map(repr, twice))} given more than once")


def form_file(form, field: str) -> UploadFile:
    value = form.get(field)
    if not form:  # nothing could be parsed out of the body
        raise MalformedInput("body: a multipart form without any part (wrong boundary or truncated)")
    if not isinstance(value, UploadFile):
        raise InvalidInput(f"{field}: expected a file part named {field!r} in the multipart form")
    return value


async def read_points_body(request: Request, kind: str, max_points: int, form_fields: tuple[str, ...] = ("file",),
                           hint: str = "the options go in the query string",
                           npy_columns: tuple[int, ...] = (3,)) -> tuple[np.ndarray, Any]:
    """The points of a non-JSON body of media type ``kind`` (octet-stream, npy, PLY, or a multipart form's
    ``file`` part) and the parsed form (None unless multipart), decoding in a worker thread. A form may hold only
    ``form_fields`` (``hint`` says where the rest go); a .npy may have ``npy_columns`` columns."""
    from starlette.concurrency import run_in_threadpool

    if kind == MULTIPART:
        form = await read_form(request, max_files=2)  # 2, so that a box sent as a file gets its own message
        try:
            check_form_fields(form, form_fields, hint)
            upload = form_file(form, "file")
            data, filename = await upload.read(), upload.filename or "upload"
        finally:  # uploads over 1 MB are spooled to temporary files: free them now, not at garbage collection
            await form.close()
        return await run_in_threadpool(decode_file, data, filename, max_points, npy_columns), form
    body = await request.body()
    if kind == NPY:
        return await run_in_threadpool(decode_npy, body, max_points, "body", npy_columns), None
    decoders: dict[str, Callable[[bytes, int], np.ndarray]] = {OCTET: decode_octet, PLY: decode_ply}
    return await run_in_threadpool(decoders[kind], body, max_points), None


BINARY_SCHEMA = {"schema": {"type": "string", "format": "binary"}}
BINARY_BODY_DOCS = {  # the OpenAPI requestBody entries of the binary body types
    OCTET: {**BINARY_SCHEMA, "description": "little-endian float32, N x 3 (12 bytes a point)"},
    NPY: {**BINARY_SCHEMA, "description": "a .npy file of an (N, 3) array (no pickles)"},
    PLY: {**BINARY_SCHEMA, "description": "a PLY file, ascii or binary"},
}


# ------------------------------------------------------------------------------------------------ answers


def rounded(points: np.ndarray) -> np.ndarray:
    # 1e-6 (a micrometre in the sensor frame) keeps the JSON short; binary answers carry the exact float32.
    return np.round(np.asarray(points, dtype=np.float64), 6)


class FastJSONResponse(JSONResponse):
    """JSON through orjson, which writes numpy arrays natively: 16384 points in ~5 ms instead of ~40 ms."""

    def render(self, content: Any) -> bytes:
        import orjson

        return orjson.dumps(content, option=orjson.OPT_SERIALIZE_NUMPY)


def result_json(result: CompletionResult, extra_timing: dict[str, float] | None = None) -> dict[str, Any]:
    """The ``CompleteResponse`` dict of one result."""
    return {
        "points": rounded(result.points),
        "num_points": int(len(result.points)),
        "frame": result.frame,
        "model": {"name": result.model, "version": result.version},
        "quality": {"input_points": result.input_points, "fidelity": result.fidelity},
        "timing_ms": {**result.timing_ms, **(extra_timing or {})},
    }


def server_timing(timing_ms: dict[str, float]) -> str:
    """A W3C ``Server-Timing`` header value: ``inference;dur=134.1, sampling;dur=44.3, ...`` (milliseconds)."""
    return ", ".join(f"{name};dur={ms:.1f}" for name, ms in timing_ms.items())


def result_headers(result: CompletionResult, extra_timing: dict[str, float] | None = None) -> dict[str, str]:
    """The answer's facts as headers, for binary answers (the JSON answer has them in its body)."""
    return {
        "X-Num-Points": str(len(result.points)),
        "X-Frame": result.frame,
        "X-Model": result.model,
        "X-Model-Version": result.version,
        "X-Input-Points": str(result.input_points),
        "X-Fidelity": f"{result.fidelity:.9g}",
        "Server-Timing": server_timing({**result.timing_ms, **(extra_timing or {})}),
    }


def array_bytes(points: np.ndarray, kind: str, extra: dict[str, np.ndarray] | None = None) -> bytes:
    """(M, 3) points as octet-stream (float32 LE), .npy or binary PLY bytes."""
    pts = np.ascontiguousarray(points, dtype="<f4")
    if kind == OCTET:
        return pts.tobytes()
    if kind == NPY:
        return npy_bytes(pts)
    if kind == PLY:
        return ply_bytes(pts, extra=extra)
    raise ValueError(f"kind: expected one of {ANSWER_TYPES[1:]}, got {kind!r}")


def encode_result(result: CompletionResult, kind: str, extra_timing: dict[str, float] | None = None) -> Response:
    """The answer to ``POST /complete`` in the negotiated ``kind``."""
    if kind == JSON:
        return FastJSONResponse(result_json(result, extra_timing))
    return Response(array_bytes(result.points, kind), media_type=kind, headers=result_headers(result, extra_timing))
