"""Bad input found by review, through the real app: broken multipart forms, unknown form fields, non-numeric JSON
coordinates, echoed input kept short, explicit refusals in Accept, degenerate boxes, clients that hang up, and
metric labels that stay few."""

from __future__ import annotations

import re

import pytest

from tests.service.test_service_errors import SMALL, _error


@pytest.mark.parametrize("route", ["/complete", "/complete/kitti", "/reconstruct-scene"])
@pytest.mark.parametrize("body", [b"--x\r\n", b"--zzz\r\nfoo\r\n\r\n"])
def test_a_broken_multipart_form_is_400_on_every_route(client, route, body):
    r = client.post(route, content=body, headers={"Content-Type": "multipart/form-data; boundary=zzz"})
    assert "multipart" in _error(r, 400, "malformed_input")


@pytest.mark.parametrize("fields, word", [
    ({"model": "pcn"}, "'model'"),  # options belong in the query string
    ({"bxo": '{"center": [0, 0, 0], "size": [4, 2, 1.5], "yaw": 0}'}, "'bxo'"),  # a typo of box
])
def test_unknown_form_fields_are_422(client, fields, word):
    r = client.post("/complete", files={"file": ("scan.xyz", b"0.1 0 0\n0 0.1 0\n")}, data=fields)
    message = _error(r, 422, "invalid_input")
    assert word in message and "query string" in message


def test_a_box_sent_as_a_file_says_so(client):
    r = client.post("/complete", files={"file": ("scan.xyz", b"0.1 0 0\n"), "box": ("box.json", b"{}")})
    assert "got a file" in _error(r, 422, "invalid_input")


def test_a_scene_form_takes_only_its_file(client):
    r = client.post("/reconstruct-scene", files={"file": ("room.xyz", b"0 0 0\n1 1 1\n")}, data={"box": "x"})
    assert "'box'" in _error(r, 422, "invalid_input")


@pytest.mark.parametrize("points, kind", [
    ([["1", "2", "3"]], "string"), ([[True, False, 0.1]], "boolean"), ([[0.1, None, 0.0]], "null"),
    ([[0.1, 0.2, 0.3], [0.0, {"x": 1}, 0.0]], "object"),
])
def test_coordinates_must_be_json_numbers(client, points, kind):
    assert kind in _error(client.post("/complete", json={"points": points}), 422, "invalid_input")
    r = client.post("/reconstruct-scene", json={"points": points * 10})
    assert kind in _error(r, 422, "invalid_input")


def test_integers_are_numbers(client):
    """JSON integers are read as the numbers they are: the answer is the one for the same points written as floats
    (and not the one for other points), with the input's two points counted."""
    r = client.post("/complete", json={"points": [[1, 0, 0], [0, 1, 0]], "num_points": 8})
    assert r.status_code == 200, r.text
    answer = r.json()
    as_floats = client.post("/complete", json={"points": [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0]], "num_points": 8}).json()
    other = client.post("/complete", json={"points": [[1.0, 0.0, 0.0], [0.0, 0.5, 0.0]], "num_points": 8}).json()
    assert answer["num_points"] == len(answer["points"]) == 8 and answer["quality"]["input_points"] == 2
    assert answer["points"] == as_floats["points"]
    assert answer["points"] != other["points"]


@pytest.mark.parametrize("body", [
    {**SMALL, "model": "a" * 100_000},
    {**SMALL, "k" * 100_000: 1},
])
def test_error_messages_do_not_echo_huge_input(client, body):
    r = client.post("/complete", json=body)
    assert len(_error(r, 422, "invalid_input")) < 300  # names the field, quotes at most a short prefix of it


def test_a_huge_file_name_is_not_echoed(client):
    r = client.post("/complete", files={"file": ("x" * 200_000 + ".doc", b"0 0 0\n")})
    assert len(_error(r, 415, "unsupported_media_type")) < 500


@pytest.mark.parametrize("accept", ["application/json;q=0, */*", "application/json;q=0, application/*;q=0.5"])
def test_a_refused_type_is_not_chosen_through_a_wildcard(client, accept):
    r = client.post("/complete", json=SMALL, headers={"Accept": accept})
    assert r.status_code == 200 and r.headers["content-type"].startswith("application/octet-stream")  # docs


SCENE_ANSWERS = ("application/json", "model/gltf-binary", "application/x-ply")


@pytest.mark.parametrize(("accept", "chosen"), [
    ("application/json;q=0, application/*", "application/x-ply"),  # was GLB: application/* read as */*
    ("model/*", "model/gltf-binary"),  # was 406: only */* and application/* were ranges
    ("application/*;q=0, */*", "model/gltf-binary"),  # the more specific range refuses the application types
    ("*/*, application/x-ply", "application/x-ply"),  # named outright beats a wildcard at equal q
    ("model/*;q=0.5, application/json;q=0.4", "model/gltf-binary"),
    ("", "application/json"),
])
def test_accept_ranges_follow_rfc_9110(accept, chosen):
    from service.codecs import negotiate

    assert negotiate(accept, SCENE_ANSWERS) == chosen


def test_a_range_that_refuses_every_offered_type_is_406(client):
    _error(client.post("/complete", json=SMALL, headers={"Accept": "application/*;q=0, */*"}), 406, "not_acceptable")
    r = client.post("/reconstruct-scene", json={"points": [[0, 0, 0]]},
                    headers={"Accept": "model/*;q=0, application/*;q=0"})
    _error(r, 406, "not_acceptable")


def test_refusing_everything_offered_is_406(client):
    accept = ("application/json;q=0, application/octet-stream;q=0, application/x-npy;q=0, application/x-ply;q=0, "
              "*/*")
    _error(client.post("/complete", json=SMALL, headers={"Accept": accept}), 406, "not_acceptable")


@pytest.mark.parametrize("size", [[1e-9, 1.8, 1.5], [4.2, 1e-30, 1.5], [4.2, 1.8, 0.001]])
def test_a_box_too_small_for_a_vehicle_is_422(client, size):
    box = {"center": [15.0, 4.0, -1.0], "size": size, "yaw": 0.0}
    assert "vehicle's size" in _error(client.post("/complete", json={**SMALL, "box": box}), 422, "invalid_input")
    query = ",".join(map(str, [15.0, 4.0, -1.0, *size, 0.0]))
    r = client.post("/complete", content=b"\x00" * 12, params={"box": query},
                    headers={"Content-Type": "application/octet-stream"})
    assert "vehicle's size" in _error(r, 422, "invalid_input")


def _count(text: str, route: str, status: str) -> float:
    m = re.search(rf'pcs_requests_total\{{method="POST",route="{re.escape(route)}",status="{status}"\}} (\S+)', text)
    return float(m.group(1)) if m else 0.0


def test_a_client_that_hangs_up_mid_upload_is_not_a_server_error(client):
    """The body stops and the client is gone: the request ends as nginx's 499, and no 500 is counted."""
    before = client.get("/metrics").text

    async def hang_up() -> list[dict]:
        messages = iter([{"type": "http.request", "body": b'{"points": [[0.1, 0', "more_body": True},
                         {"type": "http.disconnect"}])
        sent: list[dict] = []

        async def receive() -> dict:
            return next(messages)

        async def send(message: dict) -> None:
            sent.append(message)

        scope = {"type": "http", "asgi": {"version": "3.0"}, "http_version": "1.1", "method": "POST",
                 "scheme": "http", "path": "/complete", "raw_path": b"/complete", "query_string": b"",
                 "root_path": "", "client": ("127.0.0.1", 1), "server": ("testserver", 80),
                 "headers": [(b"content-type", b"application/json"), (b"content-length", b"1000")]}
        await client.app(scope, receive, send)
        return sent

    sent = client.portal.call(hang_up)
    assert next(m for m in sent if m["type"] == "http.response.start")["status"] == 499
    after = client.get("/metrics").text
    assert _count(after, "/complete", "499") == _count(before, "/complete", "499") + 1
    assert _count(after, "/complete", "500") == _count(before, "/complete", "500")


def test_unknown_methods_share_one_metric_label(client):
    for i in range(5):
        client.request(f"X{i:04d}", "/complete")
    text = client.get("/metrics").text
    assert not re.search(r'method="X\d{4}"', text)
    assert 'method="other"' in text
