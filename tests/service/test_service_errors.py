"""Every error answer through the real app: one shape `{"error": {"code", "message"}}` and the right status."""

from __future__ import annotations

import asyncio
import gzip
import io
import json
import logging
import re
import threading
import time
from collections.abc import Callable

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from model_core.data.npy import npy_bytes
from model_core.data.ply import ply_bytes
from tests.mutations import mutated

OCTET = "application/octet-stream"
NPY = "application/x-npy"
PLY = "application/x-ply"
SMALL = {"points": [[0.1, 0.0, 0.0], [0.0, 0.1, 0.0]], "num_points": 16}


def _error(r, status: int, code: str | None = None) -> str:
    assert r.status_code == status, r.text
    body = r.json()
    assert set(body) == {"error"} and set(body["error"]) == {"code", "message"}, body
    if code is not None:
        assert body["error"]["code"] == code
    assert body["error"]["message"]
    return body["error"]["message"]


def _post(client, body: bytes, kind: str, **kw):
    return client.post("/complete", content=body, headers={"Content-Type": kind}, **kw)


# ------------------------------------------------------------------------------------------------------ 400


@pytest.mark.parametrize("body,kind", [
    (b"{not json", "application/json"),
    (b'{"points": [[1, 2, 3]]', "application/json"),
    (b"\xff\xfe\x00", "application/json"),
    (b"\x00" * 13, OCTET),
    (b"definitely not numpy", NPY),
    (b"\x93NUMPY\x01\x00garbage", NPY),
    (b"not a ply at all", PLY),
    (b"ply\nformat binary_little_endian 1.0\nelement vertex 10\nproperty float x\nproperty float y\n"
     b"property float z\nend_header\n\x00\x00", PLY),
    (b"--xyz\r\nbroken", "multipart/form-data; boundary=xyz"),
    (b'{"points": ' + b"[" * 100_000 + b"]" * 100_000 + b"}", "application/json"),  # deeper than any parser's stack
    (b'{"points": [[' + b"9" * 5000 + b', 0, 0]]}', "application/json"),  # an int Python will not convert
])
def test_malformed_bodies_are_400(client, body, kind):
    _error(_post(client, body, kind), 400, "malformed_input")


def test_pickled_npy_is_refused(client):
    buf = io.BytesIO()
    np.save(buf, np.array([{"evil": 1}], dtype=object), allow_pickle=True)
    _error(_post(client, buf.getvalue(), NPY), 400, "malformed_input")


def test_malformed_multipart_file_is_400(client):
    r = client.post("/complete", files={"file": ("scan.ply", b"ply\ngarbage")})
    _error(r, 400, "malformed_input")
    r = client.post("/complete", files={"file": ("scan.ply", ply_bytes(np.zeros((3, 3))))}, data={"box": "{oops"})
    _error(r, 400, "malformed_input")


# ------------------------------------------------------------------------------------------------------ 401


def test_api_key(make_client):
    with make_client(api_key="s3cret") as c:
        assert "api key" in _error(c.post("/complete", json=SMALL), 401, "unauthorized")
        _error(c.post("/complete", json=SMALL, headers={"X-API-Key": "wrong"}), 401, "unauthorized")
        _error(c.get("/v2/models"), 401, "unauthorized")
        assert c.post("/complete", json=SMALL, headers={"X-API-Key": "s3cret"}).status_code == 200
        assert c.post("/complete", json=SMALL, headers={"Authorization": "Bearer s3cret"}).status_code == 200
        assert c.get("/v2/models", headers={"X-API-Key": "s3cret"}).status_code == 200
        # Probes and metrics stay open for the orchestrator.
        assert c.get("/v2/health/ready").status_code == 200
        assert c.get("/metrics").status_code == 200


def test_every_route_but_probes_metrics_and_docs_needs_the_api_key(make_client):
    """docs/service.md: with PCS_API_KEY set, /complete*, /reconstruct-scene and /v2/models* need it; probes,
    /metrics and /docs stay open. Checked on every route the app has, so a new route cannot forget the key."""
    from fastapi.routing import APIRoute

    guarded = ("/complete", "/reconstruct-scene", "/v2/models")
    with make_client(api_key="s3cret") as c:
        routes = [(m, r.path) for r in c.app.routes if isinstance(r, APIRoute) for m in sorted(r.methods)]
        assert {p for _, p in routes} >= {"/complete", "/complete/batch", "/complete/kitti", "/reconstruct-scene",
                                          "/v2/models/{name}/infer", "/v2/health/ready", "/metrics"}
        for method, path in routes:
            url = path.replace("{name}", "s2unet").replace("{version}", "1")
            status = c.request(method, url, json=SMALL).status_code
            if path.startswith(guarded):
                assert status == 401, (method, path, status)
            else:
                assert status != 401, (method, path, status)
        assert c.get("/docs").status_code == 200 and c.get("/openapi.json").status_code == 200


# ------------------------------------------------------------------------------------------------------ 404/405/406


def test_unknown_model_lists_only_completion_models(client):
    message = _error(client.post("/complete", json={"points": [[0, 0, 0]], "model": "votenet"}), 422, "invalid_input")
    assert "'s2unet'" in message and "votenet" not in message.split("got")[0]


def test_unknown_model_and_route(client):
    r = client.get("/v2/models/nope")  # the protocol's model metadata route: the protocol's error shape
    assert r.status_code == 404 and r.json()["code"] == "not_found"
    _error(client.get("/no/such/route"), 404, "not_found")
    r = client.get("/complete")  # the documented code, and the methods the route takes
    _error(r, 405, "method_not_allowed")
    assert r.headers["allow"] == "POST"


@pytest.mark.parametrize("accept", ["text/html", "image/png", "application/json;q=0", "application/json;Q=0"])
def test_not_acceptable(client, accept):
    assert "offered" in _error(client.post("/complete", json=SMALL, headers={"Accept": accept}), 406,
                               "not_acceptable")


# ------------------------------------------------------------------------------------------------------ 408


async def _upload(app, path: str, kind: str, chunks: list[bytes], pause_s: float = 0.0, stall: bool = False):
    """POST straight through the ASGI app from a client that sends ``chunks`` ``pause_s`` apart and, with
    ``stall``, then stops sending while staying connected (a dead uploader). -> (status, headers, body)."""
    sent, answer = 0, {"status": None, "headers": {}, "body": b""}

    async def receive():
        nonlocal sent
        if sent < len(chunks):
            if sent:
                await asyncio.sleep(pause_s)
            sent += 1
            return {"type": "http.request", "body": chunks[sent - 1], "more_body": stall or sent < len(chunks)}
        await asyncio.Event().wait()  # nothing more comes: a stalled upload, or a client waiting for its answer

    async def send(message):
        if message["type"] == "http.response.start":
            answer["status"] = message["status"]
            answer["headers"] = {k.decode().lower(): v.decode() for k, v in message.get("headers", [])}
        elif message["type"] == "http.response.body":
            answer["body"] += message.get("body", b"")

    total = sum(len(c) for c in chunks) + (1000 if stall else 0)  # a stalled client declared more than it sent
    scope = {"type": "http", "asgi": {"version": "3.0"}, "http_version": "1.1", "method": "POST",
             "scheme": "http", "path": path, "raw_path": path.encode(), "query_string": b"", "root_path": "",
             "headers": [(b"host", b"test"), (b"content-type", kind.encode()),
                         (b"content-length", str(total).encode())],
             "client": ("127.0.0.1", 50000), "server": ("test", 80), "state": {}}
    await asyncio.wait_for(app(scope, receive, send), timeout=20)
    return answer["status"], answer["headers"], answer["body"]


def _stalled_bodies() -> list[tuple[str, str, bytes]]:
    cloud = np.zeros((64, 3), np.float32).tobytes()
    frame = b"--b\r\nContent-Disposition: form-data; name=\"velodyne\"; filename=\"0.bin\"\r\n\r\n"
    return [("/complete", "application/json", b'{"points": [[0.1, 0.0, 0.0], '),
            ("/complete", OCTET, cloud[:500]),
            ("/complete/batch", "application/json", b'{"items": [{"points": '),
            ("/complete/kitti", "multipart/form-data; boundary=b", frame + b"\x00" * 64),
            ("/reconstruct-scene", PLY, b"ply\nformat ascii 1.0\nelement vertex 1000\n")]


@pytest.mark.parametrize("path,kind,first", _stalled_bodies(), ids=lambda v: v if isinstance(v, str) else None)
def test_stalled_upload_gets_408_and_gives_its_queue_place_back(make_client, path, kind, first):
    # Capacity 1: the stalled upload holds the only place while it lasts, and must give it back.
    with make_client(body_timeout_s=0.3, max_concurrency=1, queue_size=0) as c:
        queue = c.app.state.runtime.queue
        t0 = time.perf_counter()
        status, headers, body = c.portal.call(_upload, c.app, path, kind, [first], 0.0, True)
        assert 0.25 < time.perf_counter() - t0 < 5.0
        assert status == 408, body
        error = json.loads(body)["error"]
        assert error["code"] == "body_timeout" and "0.3 s" in error["message"], error
        assert f"{len(first)} bytes arrived" in error["message"]
        assert headers.get("connection") == "close"
        assert queue.admitted == 0 and queue.running == 0
        assert c.post("/complete", json=SMALL).status_code == 200


def test_slow_steady_upload_is_read_and_its_deadline_starts_after_it(make_client):
    # 5 gaps of 0.3 s (1.5 s in all): within the 5 s body limit, and longer than the 1 s request deadline (queue +
    # inference), which starts once the body is in, so the slow upload does not use it up.
    body = json.dumps(SMALL).encode()
    chunks = [body[i:i + 8] for i in range(0, 40, 8)] + [body[40:]]
    with make_client(body_timeout_s=5.0, request_timeout_s=1.0, max_concurrency=1, queue_size=0) as c:
        status, _, answer = c.portal.call(_upload, c.app, "/complete", "application/json", chunks, 0.3)
        assert status == 200, answer
        assert json.loads(answer)["num_points"] == 16
        assert c.app.state.runtime.queue.admitted == 0


# ------------------------------------------------------------------------------------------------------ 413


def test_body_too_large_by_content_length(make_client):
    with make_client(max_body_bytes=4096) as c:
        r = c.post("/complete", content=b"\x00" * 12 * 400, headers={"Content-Type": OCTET})
        assert "Content-Length" in _error(r, 413, "body_too_large")
        # and the connection is closed, as for the 408: else the server goes on reading (and dropping) the upload
        assert r.headers["connection"] == "close"
        assert c.post("/complete", json=SMALL).status_code == 200


def test_body_too_large_chunked_without_content_length(make_client):
    def chunks():
        for _ in range(10):
            yield b"\x00" * 1200

    with make_client(max_body_bytes=4096) as c:
        r = c.post("/complete", content=chunks(), headers={"Content-Type": OCTET})
        assert "content-length" not in {k.lower() for k in r.request.headers}
        assert r.request.headers.get("transfer-encoding") == "chunked"
        _error(r, 413, "body_too_large")
        assert r.headers["connection"] == "close"
        assert c.get("/v2/health/ready").status_code == 200


def test_too_many_points(make_client):
    with make_client(max_points=100) as c:
        pts = np.zeros((101, 3), np.float32)
        for r in (c.post("/complete", json={"points": pts.tolist()}),
                  _post(c, pts.tobytes(), OCTET),
                  _post(c, ply_bytes(pts), PLY),
                  c.post("/complete/batch", json={"items": [{"points": pts.tolist()}]})):
            assert "at most 100" in _error(r, 413, "too_many_points")
        assert c.post("/complete", json={"points": pts[:100].tolist(), "num_points": 8}).status_code == 200


def test_files_declaring_too_many_points_are_413_before_parsing(make_client):
    ply = (b"ply\nformat binary_little_endian 1.0\nelement vertex 5000000\nproperty float x\nproperty float y\n"
           b"property float z\nend_header\n" + b"\x00" * 1200)
    pcd = (b"VERSION .7\nFIELDS x y z\nSIZE 4 4 4\nTYPE F F F\nCOUNT 1 1 1\nWIDTH 5000000\nHEIGHT 1\n"
           b"VIEWPOINT 0 0 0 1 0 0 0\nPOINTS 5000000\nDATA ascii\n0 0 0\n")
    table = b"0.1 0.2 0.3\n" * 300
    with make_client(max_points=100) as c:
        assert "5000000 vertices in its PLY header" in _error(_post(c, ply, PLY), 413, "too_many_points")
        for name, data, needle in (("s.ply", ply, "PLY header"), ("s.pcd", pcd, "5000000 points in its PCD header"),
                                   ("s.xyz", table, "300 lines"), ("s.csv", table.replace(b" ", b","), "300 lines"),
                                   # \r alone ends a line for the parsers: these were parsed whole, then refused
                                   ("r.xyz", table.replace(b"\n", b"\r"), "300 lines"),
                                   ("f.txt", table.replace(b"\n", b"\x0c"), "300 lines")):
            r = c.post("/complete", files={"file": (name, data)})
            assert needle in _error(r, 413, "too_many_points"), name
        # At the limit (and a few comment lines over it) the table is read, not refused for its lines.
        ok = b"# x y z\n" * 10 + b"0.1 0.2 0.3\n" * 100
        for data in (ok, ok.replace(b"\n", b"\r\n")):  # \r\n is one line break, not two
            assert c.post("/complete", files={"file": ("s.xyz", data)}, params={"num_points": 8}).status_code == 200


def test_json_with_more_values_than_points_can_have_is_413_before_parsing(make_client):
    # One flat array of numbers opens no bracket per point: it used to be parsed whole (a 57 MiB one took 860 MB)
    # and only then refused for its shape.
    flat = b'{"points": [[' + b",".join([b"0.5"] * 2000) + b"]]}"
    with make_client(max_points=100, max_batch_items=10) as c:
        for route, body in (("/complete", flat), ("/complete/batch", b'{"items": [' + flat + b"]}")):
            message = _error(c.post(route, content=body, headers={"Content-Type": "application/json"}), 413,
                             "too_many_points")
            assert "comma-separated JSON values" in message and "at most 100 points" in message
        assert c.get("/v2/health/ready").status_code == 200


def test_the_value_guard_takes_every_valid_request_at_the_limit(make_client):
    box = {"center": [10.5, 2.2, -0.98], "size": [4.1, 1.7, 1.5], "yaw": 0.3}
    pts = np.random.default_rng(0).normal(size=(100, 3)).round(3)
    with make_client(max_points=100, max_batch_items=4) as c:
        r = c.post("/complete", json={"points": (pts * 0.1).tolist(), "model": "pcn", "num_points": 8})
        assert r.status_code == 200, r.text
        items = [{"points": (pts[i::4] + [10.5, 2.2, -0.98]).tolist(), "box": box, "model": "s2unet",
                  "num_points": 8} for i in range(4)]  # 100 points in all, each item with every option
        r = c.post("/complete/batch", json={"items": items})
        assert r.status_code == 200, r.text


def test_batch_clouds_together_count_against_max_points(make_client):
    pts = np.zeros((40, 3)).tolist()
    with make_client(max_points=100) as c:
        r = c.post("/complete/batch", json={"items": [{"points": pts, "num_points": 8}] * 3})
        assert "120 points in all, at most 100" in _error(r, 413, "too_many_points")
        assert c.post("/complete/batch", json={"items": [{"points": pts, "num_points": 8}] * 2}).status_code == 200


def test_a_bad_cloud_anywhere_in_a_batch_is_refused_before_any_cloud_runs(make_client):
    calls = []

    class Counting(Gated):
        def complete(self, *args, **kwargs):
            calls.append(1)
            return self.inner.complete(*args, **kwargs)

    ok = {"points": [[0.1, 0.0, 0.0]], "num_points": 8}
    bad = {**ok, "box": {"center": [20_000.0, 0.0, 0.0], "size": [4.0, 1.8, 1.5], "yaw": 0.0}}
    with make_client(wrap=Counting) as c:
        assert "items.2.box" in _error(c.post("/complete/batch", json={"items": [ok, ok, bad]}), 422, "invalid_input")
        assert calls == []  # the two good clouds used to run first
        assert c.post("/complete/batch", json={"items": [ok, ok]}).status_code == 200 and len(calls) == 2


# ------------------------------------------------------------------------------------------------------ 415


@pytest.mark.parametrize("kind", ["text/plain", "application/x-www-form-urlencoded", "image/png", None])
def test_unsupported_content_type(client, kind):
    headers = {"Content-Type": kind} if kind else {}
    _error(client.post("/complete", content=b"1 2 3", headers=headers), 415, "unsupported_media_type")


@pytest.mark.parametrize("coding", ["gzip", "br", "GZIP", "deflate, gzip"])
def test_a_compressed_body_is_415_not_read_as_points(client, coding):
    # gzip bytes were parsed as JSON (400) or, 12 bytes at a time, as float32 points; "br" on a plain body was a 200
    body = gzip.compress(json.dumps(SMALL).encode())
    for kind in ("application/json", "application/octet-stream"):
        r = client.post("/complete", content=body, headers={"Content-Type": kind, "Content-Encoding": coding})
        assert "Content-Encoding" in _error(r, 415, "unsupported_media_type")
    plain = client.post("/complete", json=SMALL, headers={"Content-Encoding": "identity"})
    assert plain.status_code == 200


def test_unsupported_upload_extension(client):
    _error(client.post("/complete", files={"file": ("scan.docx", b"\x00" * 12)}), 415, "unsupported_media_type")


# ------------------------------------------------------------------------------------------------------ 422


@pytest.mark.parametrize("payload,needle", [
    ({"points": []}, "body.points: expected an (N, 3) array with at least one point (N >= 1), got an empty cloud"),
    ({"points": [[1, 2]]}, "got shape (1, 2)"),
    ({"points": [[1, 2, 3], [4, 5]]}, "every row of one length; row 0 has 3 values, row 1 has 2"),
    ({"points": [1.0, [1, 2], [1, 2, 3]]}, "row 1 is a list where row 0 is a number"),
    ({"points": [[1, 2, 3, 4]]}, "got shape (1, 4)"),
    ({"points": [["a", 2, 3]]}, "body.points: expected an (N, 3) array of numbers, got values of JSON type string"),
    ({"points": "nope"}, "body.points: expected an (N, 3) array of numbers (could not convert"),
    ({"box": {"center": [0, 0, 0], "size": [1, 1, 1]}}, "body.points: field required"),
    ({"points": [[0, 0, 0]], "box": {"center": [0, 0, 0], "size": [1, 0, 1], "yaw": 0}},
     "size: expected (l, w, h) > 0, got [1.0, 0.0, 1.0]"),
    ({"points": [[0, 0, 0]], "box": {"center": [0, 0], "size": [1, 1, 1], "yaw": 0}}, "box.center.2: Field required"),
    ({"points": [[0, 0, 0]], "box": {"center": [0, 0, 0], "size": [1, -2, 1], "yaw": 0}},
     "size: expected (l, w, h) > 0, got [1.0, -2.0, 1.0]"),
    ({"points": [[0, 0, 0]], "model": "pointr"}, "model: expected a completion model, one of"),
    ({"points": [[1e30, 2, 3]]}, "canonical object frame"),
    ({"points": [[0, 0, 0]], "num_points": True}, "num_points: Value error, expected a JSON number, got the boolean"),
    ({"points": [[0, 0, 0]], "num_points": "16"}, "num_points: Value error, expected a JSON number, got the string"),
    ({"points": [[0, 0, 0]], "box": {"center": [0, 0, 0], "size": [4, 2, 1.5], "yaw": True}},
     "body.box.yaw: Value error, expected a JSON number, got the boolean"),
    ({"points": [[0, 0, 0]], "box": {"center": ["1", 0, 0], "size": [4, 2, 1.5], "yaw": 0}},
     "body.box.center.0: Value error, expected a JSON number, got the string"),
    ({"points": [[0, 0, 0]], "box": {"center": [0, 0, 0], "size": [1e300, 1, 1], "yaw": 0}}, "vehicle's size"),
    ({"points": [[0, 0, 0]], "box": {"center": [1e6, 0, 0], "size": [4, 2, 1.5], "yaw": 0}}, "centre within"),
    ({"points": [[0, 0, 0], [0.5, 0, 0]], "box": {"center": [0, 0, 0], "size": [1e-9, 1e-9, 1e-9], "yaw": 0}},
     "vehicle's size"),  # under a centimetre
    ({"points": [[0, 0, 0], [0.5, 0, 0]], "box": {"center": [0, 0, 0], "size": [0.02, 0.02, 0.02], "yaw": 0}},
     "near its box"),  # 0.5 m from a 2 cm box's centre is 25 box lengths
    ({"points": [[0, 0, 0]], "num_points": 0}, "body.num_points: Input should be greater than or equal to 1"),
    ({"points": [[0, 0, 0]], "num_points": 10**6}, "num_points: expected an integer in [1, 18432] for model 's2unet'"),
    ({"points": [[0, 0, 0]], "colour": "red"}, "body.colour: Extra inputs are not permitted"),
    ([[0, 0, 0]], "body: expected a JSON object with 'points', got list"),
])
def test_invalid_json_content_is_422(client, payload, needle):
    assert needle in _error(client.post("/complete", json=payload), 422, "invalid_input")


@pytest.mark.parametrize("token", [b"NaN", b"Infinity", b"-Infinity"])
def test_nan_and_inf_are_422(client, token):
    body = b'{"points": [[0.1, 0.2, 0.3], [0.1, ' + token + b', 0.3]]}'
    assert "NaN or Inf" in _error(_post(client, body, "application/json"), 422, "invalid_input")
    pts = np.array([[0.1, 0.2, 0.3], [float(token), 0, 0]], np.float32)  # the same value in each binary body
    buf = io.BytesIO()
    np.save(buf, pts)
    for body, kind in ((pts.tobytes(), OCTET), (buf.getvalue(), NPY), (ply_bytes(pts), PLY)):
        # the raw bodies' check says "NaN or Inf", the file readers' (PLY here) "non-finite coordinates"
        assert re.search("NaN or Inf|non-finite", _error(_post(client, body, kind), 422, "invalid_input")), kind


def test_binary_shape_and_empty_are_422(client):
    for arr in (np.zeros((5, 4), np.float32), np.zeros(6, np.float32), np.zeros((0, 3), np.float32)):
        buf = io.BytesIO()
        np.save(buf, arr)
        _error(_post(client, buf.getvalue(), NPY), 422, "invalid_input")
    _error(_post(client, b"", OCTET), 422, "invalid_input")
    _error(_post(client, ply_bytes(np.zeros((0, 3))), PLY), 422, "invalid_input")


@pytest.mark.parametrize("box,words", [("1,2,3", "got 3 values"), ("1,2,3,4,5,6,x", "could not convert"),
                                       ("0,0,0,4,0,1.5,0", "size"),
                                       ("0,0,0,4,2,1.5,nan", "7 finite numbers cx,cy,cz,l,w,h,yaw"), ("", "box")])
def test_bad_query_box_is_422(client, box, words):
    pts = np.zeros((3, 3), np.float32)
    message = _error(_post(client, pts.tobytes(), OCTET, params={"box": box}), 422, "invalid_input")
    assert message.startswith("box") and words in message and "array" not in message, message


@pytest.mark.parametrize("route,name,value", [
    ("/complete", "num_points", "1_000"), ("/complete", "num_points", " 64"), ("/complete", "num_points", "+64"),
    ("/reconstruct-scene", "score_threshold", "0_5"), ("/reconstruct-scene", "max_objects", "1_0"),
    ("/complete/kitti", "min_points", "1_0")])
def test_a_query_number_not_written_plainly_is_422(client, route, name, value):
    """pydantic's lax parsing took ``0_5`` for 5 and ``1_000`` for 1000 (Python's digit separators), and spaces or a
    '+' around a number; a query number is now digits with an optional fraction and exponent, as a JSON number."""
    message = _error(client.post(route, content=b"\x00" * 12, params={name: value},
                                 headers={"Content-Type": "application/octet-stream"}), 422, "invalid_input")
    assert message.startswith(f"query.{name}: expected a plain decimal number") and repr(value) in message, message


def test_a_plain_query_number_is_read(client):
    r = client.post("/complete", content=b"\x00" * 12, params={"num_points": "64.0"},
                    headers={"Content-Type": "application/octet-stream"})
    assert r.status_code == 200 and len(r.json()["points"]) == 64


@pytest.mark.parametrize("route", ["/complete", "/complete/batch", "/complete/kitti", "/reconstruct-scene"])
def test_unknown_query_parameter_is_422(client, route):
    message = _error(client.post(route, json=SMALL, params={"num_point": "2048"}), 422, "invalid_input")
    assert message.startswith("query string: unknown parameter(s) ['num_point'];"), message  # not num_points


@pytest.mark.parametrize("route, name", [("/complete", "num_points"), ("/complete/kitti", "num_points"),
                                         ("/reconstruct-scene", "max_objects")])
def test_a_query_parameter_given_twice_is_422(client, route, name):
    # "?num_points=8&num_points=9" was read as 9 without a word, where a form field given twice is refused
    pts = np.zeros((3, 3), np.float32).tobytes()
    r = client.post(f"{route}?{name}=8&{name}=9", content=pts, headers={"content-type": OCTET})
    assert _error(r, 422, "invalid_input") == (f"query string: parameter(s) ['{name}'] given more than once; "
                                               "expected each at most once")


def test_declared_query_parameters_are_not_refused(client):
    pts = np.array([[0.1, 0.0, 0.0], [0.0, 0.1, 0.0]], np.float32).tobytes()
    r = _post(client, pts, OCTET, params={"num_points": "64", "model": "pcn", "box": "0,0,0,4,2,1.5,0"})
    assert r.status_code == 200 and r.json()["num_points"] == 64


def test_query_options_conflicts_are_422(client):
    # JSON bodies carry their options in the body.
    _error(client.post("/complete", json=SMALL, params={"box": "0,0,0,4,2,1.5,0"}), 422, "invalid_input")
    # The box once, not in the form and in the query.
    pts = ply_bytes(np.zeros((3, 3)))
    r = client.post("/complete", files={"file": ("s.ply", pts)}, params={"box": "0,0,0,4,2,1.5,0"},
                    data={"box": '{"center": [0, 0, 0], "size": [4, 2, 1.5], "yaw": 0}'})
    _error(r, 422, "invalid_input")
    _error(client.post("/complete", files={"other": ("s.ply", pts)}), 422, "invalid_input")
    _error(_post(client, np.zeros((3, 3), np.float32).tobytes(), OCTET, params={"num_points": "many"}), 422,
           "invalid_input")
    # An empty box field is an error, as ?box= is, not a silent fall-back to the canonical frame.
    for empty in ("", "  "):
        r = client.post("/complete", files={"file": ("s.ply", pts)}, data={"box": empty})
        assert "box: the form field is empty" in _error(r, 422, "invalid_input")
    _error(client.post("/complete", files={"file": ("s.ply", pts)}, params={"box": ""}), 422, "invalid_input")


# ------------------------------------------------------------------------------------------------------ 503/504


class Gated:
    """The real pipeline behind a gate (and an optional delay): lets a test hold inference slots."""

    def __init__(self, inner, delay: float = 0.0) -> None:
        self.inner, self.delay = inner, delay
        self.models, self.default = inner.models, inner.default
        self.gate = threading.Event()
        self.calls = 0  # inferences started

    def warmup(self) -> None:
        pass

    def prepare(self, *args, **kwargs):
        return self.inner.prepare(*args, **kwargs)

    def complete(self, *args, **kwargs):
        self.calls += 1
        self.gate.wait(timeout=20)
        time.sleep(self.delay)
        return self.inner.complete(*args, **kwargs)


def _wait_for(condition, timeout: float = 10.0) -> None:
    end = time.monotonic() + timeout
    while not condition():
        assert time.monotonic() < end, "timed out waiting"
        time.sleep(0.01)


def _gating(holder: dict) -> Callable:
    """A ``wrap`` for make_client that puts a Gated around the pipeline and keeps it in ``holder["gated"]``."""

    def wrap(p):
        holder["gated"] = Gated(p)
        return holder["gated"]

    return wrap


def test_full_queue_gives_503_with_retry_after(make_client):
    holder: dict = {}
    wrap = _gating(holder)
    with make_client(wrap=wrap, max_concurrency=1, queue_size=1, retry_after_s=3) as c:
        queue = c.app.state.runtime.queue
        answers: list = []

        def send() -> None:
            answers.append(c.post("/complete", json=SMALL))

        first = threading.Thread(target=send)
        first.start()
        _wait_for(lambda: queue.running == 1)
        second = threading.Thread(target=send)
        second.start()
        _wait_for(lambda: queue.admitted == 2)
        metrics = c.get("/metrics").text
        assert "pcs_queue_depth 1.0" in metrics and "pcs_inference_in_flight 1.0" in metrics
        t0 = time.perf_counter()
        r = c.post("/complete", json=SMALL)
        assert time.perf_counter() - t0 < 2.0  # refused at once, not after waiting
        assert "busy" in _error(r, 503, "overloaded")
        assert r.headers["retry-after"] == "3"
        holder["gated"].gate.set()
        first.join(20)
        second.join(20)
        assert [a.status_code for a in answers] == [200, 200]
        assert queue.admitted == 0 and queue.running == 0
        assert 'pcs_rejected_total{reason="queue_full"} 1.0' in c.get("/metrics").text


def test_a_bad_cloud_sent_to_a_busy_server_gets_its_422_at_once_not_a_504(make_client):
    """Coordinates out of range and bad boxes are refused before the request waits for a slot (they used to wait
    for it, on a busy server until the 504, and hold a queue place all that time), on every route."""
    holder: dict = {}
    wrap = _gating(holder)
    with make_client(wrap=wrap, max_concurrency=1, queue_size=4, request_timeout_s=5) as c:
        queue = c.app.state.runtime.queue
        first = threading.Thread(target=lambda: c.post("/complete", json=SMALL))
        first.start()
        _wait_for(lambda: queue.running == 1)
        bad = [
            ("/complete", {"points": [[50.0, 0, 0]], "num_points": 16}, "points: expected"),
            ("/complete", {"points": [[0.1, 0, 0]], "box": {"center": [0, 0, 0], "size": [200, 2, 2], "yaw": 0},
                           "num_points": 16}, "box"),
            ("/v2/models/s2unet/infer", {"inputs": [{"name": "points", "datatype": "FP32", "shape": [1, 3],
                                                     "data": [50, 0, 0]}]}, "points"),
            ("/reconstruct-scene", {"points": [[20000.0, 0, 0]]}, "room-scale coordinates"),
        ]
        try:
            for path, body, needle in bad:
                t0 = time.perf_counter()
                r = c.post(path, json=body)
                assert time.perf_counter() - t0 < 2.0, path  # not after waiting for the slot
                assert r.status_code == 422 and needle in r.text, (path, r.status_code, r.text)
            assert holder["gated"].calls == 1  # none of them ran an inference
        finally:
            holder["gated"].gate.set()
            first.join(20)
        assert queue.admitted == 0 and queue.running == 0


def test_timeout_gives_504_and_frees_the_slot(make_client):
    def wrap(p):
        gated = Gated(p, delay=3.0)
        gated.gate.set()
        return gated

    with make_client(wrap=wrap, request_timeout_s=0.2, max_concurrency=1, queue_size=0) as c:
        t0 = time.perf_counter()
        r = c.post("/complete", json=SMALL)
        assert time.perf_counter() - t0 < 2.0  # answered at the deadline, not after the 3 s thread
        assert "0.2 s" in _error(r, 504, "timeout")
        queue = c.app.state.runtime.queue
        # The thread still runs: its slot stays taken until it ends, then frees itself.
        _error(c.post("/complete", json=SMALL), 503, "overloaded")
        _wait_for(lambda: queue.admitted == 0)
        assert c.get("/v2/health/ready").status_code == 200


def test_timed_out_batch_stops_at_the_next_cloud_and_frees_its_slot(make_client):
    calls = []
    holder = {}

    def wrap(p):
        gated = holder["gated"] = Gated(p, delay=0.25)
        gated.gate.set()
        inner = gated.complete

        def complete(*args, **kwargs):
            calls.append(1)
            return inner(*args, **kwargs)

        gated.complete = complete
        return gated

    with make_client(wrap=wrap, request_timeout_s=1.0, max_concurrency=1, queue_size=0) as c:
        r = c.post("/complete/batch", json={"items": [SMALL] * 40})
        _error(r, 504, "timeout")
        queue = c.app.state.runtime.queue
        _wait_for(lambda: queue.admitted == 0, timeout=5.0)  # 40 x 0.25 s would be 10 s
        assert len(calls) <= 8, len(calls)  # 1.0 s / 0.25 s = 4 clouds, plus the one running at the deadline
        # The slot is free again: a request without the artificial delay gets it (no race with the 1 s limit).
        holder["gated"].delay = 0.0
        assert c.post("/complete", json=SMALL).status_code == 200


# ------------------------------------------------------------------------------------------------------ robustness


def test_garbage_never_kills_the_server(client):
    rng = np.random.default_rng(0)
    kinds = ["application/json", OCTET, NPY, PLY, "multipart/form-data; boundary=b"]
    for i in range(40):
        body = rng.bytes(int(rng.integers(0, 300)))
        if i % 5 == 0:
            body = b"ply\n" + body
        r = _post(client, body, kinds[i % len(kinds)])
        assert r.status_code in (400, 413, 415, 422), (r.status_code, r.text)
        assert set(r.json()) == {"error"}
    assert client.get("/v2/health/ready").status_code == 200
    assert client.post("/complete", json=SMALL).status_code == 200
    assert client.app.state.runtime.queue.admitted == 0


def test_damaged_file_headers_are_4xx_not_500(make_client):
    # Each was a 500 (MemoryError, OverflowError, TokenError) or a minute of work before the readers checked
    # their headers against the bytes (tests/data/test_data_damaged_files.py); found by fuzzing the live app.
    cloud = np.random.default_rng(0).normal(size=(40, 3)).astype(np.float32) * 0.3
    npy = npy_bytes(cloud)
    ply = ply_bytes(cloud, np.full((40, 3), 7, np.uint8), binary=False)
    from model_core.data.pcd import pcd_bytes

    pcd = pcd_bytes(cloud, encoding="ascii")
    with make_client(max_points=100) as c:
        for body, kind, status, needle in (
            (npy.replace(b"(40, 3), }", b"(40, 3), \x8e"), NPY, 400, "not a readable .npy array"),
            (npy.replace(b"(40, 3)", b"(99999999999999999999999999999999, 3)"), NPY, 400,
             "larger than numpy can index"),  # no such array can exist: malformed, not merely too large
            (npy.replace(b"(40, 3)", b"(90, 3)"), NPY, 400, "(1080 bytes of data), the file holds 480"),
            (ply.replace(b" 7 7 7", b" 935 7 7", 1), PLY, 400, "malformed PLY"),
            (json.dumps({"points": [[1e300, 0, 0]]}).encode(), "application/json", 422, "beyond float32's range"),
        ):
            assert needle in _error(_post(c, body, kind), status), (body[:80], needle)
        for name, data, status, needle in (
            ("a.npy", npy.replace(b"(40, 3)", b"(1000000000000, 3)"), 413, "1000000000000 rows in its .npy header"),
            ("a.pcd", pcd.replace(b"COUNT 1 1 1", b"COUNT 1 199999999999 1"), 400, "values per point, at most 1024"),
            ("a.pcd", pcd.replace(b"COUNT 1 1 1", b"COUNT 1 1 1000"), 413, "table of 160320 bytes, at most 25600"),
        ):
            assert needle in _error(c.post("/complete", files={"file": (name, data)}), status), (name, needle)
        assert c.post("/complete", files={"file": ("a.npy", npy)}, params={"num_points": 8}).status_code == 200


_CLOUD = np.random.default_rng(1).normal(size=(30, 3)).astype(np.float32) * 0.3
FUZZ_BODIES = [
    ("json", json.dumps({"points": _CLOUD.tolist(), "num_points": 16}).encode(), "application/json"),
    ("json box", json.dumps({"points": (_CLOUD + [10, 3, 0]).tolist(), "num_points": 16,
                             "box": {"center": [10, 3, 0], "size": [4, 1.8, 1.5], "yaw": 0.3}}).encode(),
     "application/json"),
    ("float32", _CLOUD.tobytes(), OCTET),
    ("npy", npy_bytes(_CLOUD), NPY),
    ("ply ascii", ply_bytes(_CLOUD, binary=False), PLY),
    ("ply binary", ply_bytes(_CLOUD), PLY),
]


@settings(max_examples=600, deadline=None, suppress_health_check=list(HealthCheck))
@given(request=st.sampled_from(FUZZ_BODIES).flatmap(
    lambda item: mutated(item[1]).map(lambda damaged: (item[0], damaged, item[2]))))
def test_mutated_bodies_get_an_answer_or_a_4xx_never_a_5xx(client, request):
    name, body, kind = request
    r = client.post("/complete", content=body, headers={"Content-Type": kind},
                    params=None if kind == "application/json" else {"num_points": 16})
    assert r.status_code in (200, 400, 413, 422), (name, r.status_code, r.text[:300], body[:200])
    if r.status_code != 200:
        _error(r, r.status_code)


class Broken(Gated):
    def complete(self, *args, **kwargs):
        raise RuntimeError("the runtime fell over")


def test_unexpected_errors_are_500_in_the_same_shape(pipeline, make_settings):
    from fastapi.testclient import TestClient

    from service.app import create_app

    app = create_app(make_settings(), pipeline_factory=lambda s: Broken(pipeline))
    logger, lines = logging.getLogger("service"), []
    handler = logging.Handler()
    handler.setFormatter(next(h.formatter for h in logger.handlers if getattr(h, "_pcs_json", False)))
    handler.emit = lambda record: lines.append(json.loads(handler.format(record)))  # as it is written, in context
    logger.addHandler(handler)
    with TestClient(app, raise_server_exceptions=False) as c:
        try:
            r = c.post("/complete", json=SMALL, headers={"X-Request-ID": "trace-42"})
        finally:
            logger.removeHandler(handler)
        assert _error(r, 500, "internal") == "internal server error"  # no internals leak out
        # the answer and the traceback's log record carry the request id (both lacked it: Starlette answered the
        # 500 outside the middleware that sets it)
        assert r.headers["x-request-id"] == "trace-42"
        unhandled = [line for line in lines if line["msg"] == "unhandled error"]
        assert len(unhandled) == 1 and unhandled[0]["request_id"] == "trace-42"
        assert "the runtime fell over" in json.dumps(unhandled[0])  # the traceback is in the record
        assert c.app.state.runtime.queue.admitted == 0
        assert c.get("/v2/health/ready").status_code == 200
        assert 'route="/complete",status="500"' in c.get("/metrics").text


def test_every_body_of_the_soak_benchmark_gets_its_status(client):
    from bench.soak import bad_bodies

    for name, body, kind, expected in bad_bodies():
        r = _post(client, body, kind)
        assert r.status_code == expected, (name, r.status_code, r.text[:200])
        assert set(r.json()) == {"error"}


def test_a_whole_json_number_is_a_valid_integer_option(client):
    r = client.post("/complete", json={"points": [[0.1, 0.0, 0.0]], "num_points": 16.0})
    assert r.status_code == 200 and r.json()["num_points"] == 16


def test_a_damaged_upload_is_read_once_and_a_nan_one_is_422(client, monkeypatch):
    # each failing upload used to be parsed twice, the second time with NaN points dropped, to tell 422 from 400
    from service import codecs

    calls = []
    real = codecs.load_points
    monkeypatch.setattr(codecs, "load_points", lambda *a, **k: calls.append(a[1]) or real(*a, **k))
    r = client.post("/complete", files={"file": ("s.xyz", b"1 2 3\n4 five 6\n")})
    assert _error(r, 400, "malformed_input").startswith("s.xyz: line 2: non-numeric value 'five'")
    assert calls == ["s.xyz"]
    r = client.post("/complete", files={"file": ("s.xyz", b"1 2 3\nnan 5 6\n")})
    assert "non-finite" in _error(r, 422, "invalid_input") and calls == ["s.xyz", "s.xyz"]
    r = client.post("/complete", files={"file": ("s.bin", np.array([[0, 0, np.nan, 1]], "<f4").tobytes())})
    assert "non-finite coordinates" in _error(r, 422, "invalid_input")  # readable, not usable
    buf = io.BytesIO()
    np.save(buf, np.array([[0, 0, 0], [np.nan, 1, 1]], np.float32))
    r = client.post("/complete", files={"file": ("s.npy", buf.getvalue())})  # named, as every other format's
    assert _error(r, 422, "invalid_input").startswith("s.npy: 1 point(s) with NaN or Inf")
    # a NaN reflectance is a column the service does not use: the point is read, as from every other format
    scan = np.array([[0, 0, 0, np.nan]], "<f4").tobytes()
    r = client.post("/complete?num_points=64", files={"file": ("s.bin", scan)})
    assert r.status_code == 200 and r.json()["quality"]["input_points"] == 1
