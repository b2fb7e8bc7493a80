"""The Open Inference Protocol routes (``/v2``, ``/v2/models/{name}/ready``, ``/v2/models/{name}/infer``): the
same completion as ``POST /complete`` for the same cloud, JSON and binary tensors alike, the protocol's error shape
for every bad request, and a real Triton client (``tritonclient.http``) against a real uvicorn server."""

from __future__ import annotations

import json

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from service.oip import HEADER_LENGTH

INFER = "/v2/models/{}/infer"


def _cloud(n: int = 120, seed: int = 3) -> np.ndarray:
    rng = np.random.default_rng(seed)
    return (rng.normal(size=(n, 3)) * [0.3, 0.1, 0.08]).astype(np.float32)


def _tensor(name: str, values: np.ndarray, datatype: str = "FP32", nested: bool = False) -> dict:
    data = values.tolist() if nested else values.reshape(-1).tolist()
    return {"name": name, "datatype": datatype, "shape": list(values.shape), "data": data}


def _binary_request(tensors: list[tuple[str, np.ndarray, str]], binary_out: bool = True,
                    **extra) -> tuple[bytes, dict[str, str]]:
    """A request with every tensor in binary after the JSON, framed by ``Inference-Header-Content-Length``."""
    inputs, blobs = [], []
    for name, values, datatype in tensors:
        blob = np.ascontiguousarray(values).tobytes()
        inputs.append({"name": name, "datatype": datatype, "shape": list(values.shape),
                       "parameters": {"binary_data_size": len(blob)}})
        blobs.append(blob)
    head = json.dumps({"inputs": inputs, "outputs": [{"name": "points", "parameters": {"binary_data": binary_out}}],
                       **extra}).encode()
    return head + b"".join(blobs), {HEADER_LENGTH: str(len(head))}


def _binary_points(r) -> tuple[dict, np.ndarray]:
    n = int(r.headers[HEADER_LENGTH])
    head = json.loads(r.content[:n])
    out = head["outputs"][0]
    assert out["parameters"]["binary_data_size"] == len(r.content) - n
    return head, np.frombuffer(r.content[n:], "<f4").reshape(out["shape"])


def _complete_octet(client, points: np.ndarray, model: str, num_points: int, box: list[float] | None = None):
    query = f"?model={model}&num_points={num_points}" + (f"&box={','.join(map(str, box))}" if box else "")
    r = client.post("/complete" + query, content=points.astype("<f4").tobytes(),
                    headers={"Content-Type": "application/octet-stream", "Accept": "application/octet-stream"})
    assert r.status_code == 200, r.text
    return np.frombuffer(r.content, "<f4").reshape(-1, 3), r.headers


def test_server_metadata_and_model_readiness(client):
    meta = client.get("/v2").json()
    assert meta["name"] == "pointcloud-service" and "binary_tensor_data" in meta["extensions"]
    names = [m["name"] for m in client.get("/v2/models").json()["models"]]
    for name in names:
        version = client.get(f"/v2/models/{name}").json()["version"]
        for path in (f"/v2/models/{name}/ready", f"/v2/models/{name}/versions/{version}/ready"):
            r = client.get(path)
            assert r.status_code == 200 and r.json() == {"name": name, "ready": True}
    r = client.get("/v2/models/s2unet/versions/999/ready")
    assert r.status_code == 404 and "999" in r.json()["error"] and r.json()["code"] == "not_found"
    r = client.get("/v2/models/nope/ready")
    assert r.status_code == 404 and isinstance(r.json()["error"], str)


@pytest.mark.parametrize("model", ["s2unet", "pcn"])
def test_json_infer_gives_the_completion_of_post_complete(client, model):
    points = _cloud()
    want, headers = _complete_octet(client, points, model, 2048)
    body = {"id": "req-7", "parameters": {"num_points": 2048}, "inputs": [_tensor("points", points)]}
    r = client.post(INFER.format(model), json=body)
    assert r.status_code == 200, r.text
    answer = r.json()
    assert answer["model_name"] == model and answer["model_version"] == headers["x-model-version"]
    assert answer["id"] == "req-7"
    assert answer["parameters"]["frame"] == "canonical" and answer["parameters"]["input_points"] == len(points)
    assert answer["parameters"]["fidelity"] == pytest.approx(float(headers["x-fidelity"]), rel=1e-6)
    (out,) = answer["outputs"]
    assert out["name"] == "points" and out["datatype"] == "FP32" and out["shape"] == [2048, 3]
    got = np.array(out["data"], dtype=np.float32).reshape(out["shape"])
    np.testing.assert_array_equal(got, want)  # float32 exactly: the JSON data is not rounded
    assert "inference;dur=" in r.headers["server-timing"]


def test_binary_nested_and_other_float_types_read_the_same_cloud(client):
    points = _cloud(200)
    want, _ = _complete_octet(client, points, "s2unet", 1024)
    body, headers = _binary_request([("points", points[None], "FP32")], parameters={"num_points": 1024})
    r = client.post(INFER.format("s2unet"), content=body, headers=headers)
    assert r.status_code == 200 and r.headers["content-type"] == "application/octet-stream"
    head, got = _binary_points(r)
    assert head["model_name"] == "s2unet" and got.shape == (1024, 3)
    np.testing.assert_array_equal(got, want)
    # the same cloud as nested JSON data, as FP64, and binary in with JSON out: the same answer
    for request in ({"inputs": [_tensor("points", points, nested=True)], "parameters": {"num_points": 1024}},
                    {"inputs": [_tensor("points", points.astype(np.float64), "FP64")],
                     "parameters": {"num_points": 1024}}):
        out = client.post(INFER.format("s2unet"), json=request).json()["outputs"][0]
        np.testing.assert_array_equal(np.array(out["data"], np.float32).reshape(-1, 3), want)
    body, headers = _binary_request([("points", points, "FP32")], binary_out=False, parameters={"num_points": 1024})
    out = client.post(INFER.format("s2unet"), content=body, headers=headers).json()["outputs"][0]
    np.testing.assert_array_equal(np.array(out["data"], np.float32).reshape(-1, 3), want)
    # FP16 in binary: the cloud rounded to float16 is what gets completed
    half = points.astype(np.float16)
    want16, _ = _complete_octet(client, half.astype(np.float32), "s2unet", 1024)
    body, headers = _binary_request([("points", half, "FP16")], parameters={"num_points": 1024})
    np.testing.assert_array_equal(_binary_points(client.post(INFER.format("s2unet"), content=body,
                                                             headers=headers))[1], want16)


def test_a_box_input_answers_in_the_sensor_frame(client, car_scan):
    points, box = car_scan
    want, _ = _complete_octet(client, points, "s2unet", 512, box)
    body, headers = _binary_request([("points", points, "FP32"), ("box", np.array(box, np.float64), "FP64")],
                                    parameters={"num_points": 512})
    head, got = _binary_points(client.post(INFER.format("s2unet"), content=body, headers=headers))
    assert head["parameters"]["frame"] == "sensor"
    np.testing.assert_array_equal(got, want)
    # the version path serves the loaded version and no other
    version = head["model_version"]
    ok = client.post(f"/v2/models/s2unet/versions/{version}/infer", content=body, headers=headers)
    np.testing.assert_array_equal(_binary_points(ok)[1], want)
    r = client.post("/v2/models/s2unet/versions/0/infer", content=body, headers=headers)
    assert r.status_code == 404 and r.json()["code"] == "not_found"


def test_openapi_documents_the_protocol_and_its_examples_work(client):
    spec = client.get("/openapi.json").json()
    assert {"/v2", "/v2/models/{name}/ready", "/v2/models/{name}/infer"} <= set(spec["paths"])
    op = spec["paths"]["/v2/models/{name}/infer"]["post"]
    body = op["requestBody"]["content"]
    schemas = spec["components"]["schemas"]
    assert {"InferRequest", "TensorIn", "InferResponse", "ProtocolErrorResponse"} <= set(schemas)
    assert op["responses"]["422"]["content"]["application/json"]["schema"]["$ref"].endswith("ProtocolErrorResponse")
    for example in body["application/json"]["examples"].values():
        r = client.post(INFER.format("s2unet"), json=example["value"])
        assert r.status_code == 200, r.text
        assert r.json()["outputs"][0]["shape"] == [example["value"]["parameters"]["num_points"], 3]


def test_openapi_documents_the_model_metadata_errors_in_the_shape_they_come_in(client):
    """GET /v2/models/{name} answers its errors in the protocol's shape: its OpenAPI must say so (a client generated
    from the spec reads ``error`` as a string there), as it does for the ready and infer routes."""
    spec = client.get("/openapi.json").json()
    for status in ("401", "404", "503"):
        ref = spec["paths"]["/v2/models/{name}"]["get"]["responses"][status]["content"]["application/json"]["schema"]
        assert ref["$ref"].endswith("/ProtocolErrorResponse"), (status, ref)
    r = client.get("/v2/models/nope")
    assert r.status_code == 404 and isinstance(r.json()["error"], str)
    # the list route keeps the service's shape, and says so
    ref = spec["paths"]["/v2/models"]["get"]["responses"]["401"]["content"]["application/json"]["schema"]
    assert ref["$ref"].endswith("/ErrorResponse")


def _points(data, shape=None, datatype="FP32", **extra) -> dict:
    shape = shape if shape is not None else [len(data) // 3, 3]
    return {"name": "points", "datatype": datatype, "shape": shape, "data": data, **extra}


P = [0.1, 0.0, 0.05, -0.2, 0.1, 0.0]

# request JSON -> (status, code, words of the message)
BAD_JSON = [
    ({"inputs": []}, 422, "invalid_input", ["'points'", "required"]),
    ({"inputs": [_points(P)], "outputs": [{"name": "coarse"}]}, 422, "invalid_input", ["unknown output", "coarse"]),
    ({"inputs": [_points(P)], "outputs": [{"name": "points"}, {"name": "points"}]}, 422, "invalid_input",
     ["twice"]),
    ({"inputs": [_points(P), _points(P)]}, 422, "invalid_input", ["'points' given 2 times"]),
    ({"inputs": [{**_points(P), "name": "xyz"}]}, 422, "invalid_input", ["unknown tensor", "'xyz'"]),
    ({"inputs": [_points(P, datatype="INT32")]}, 422, "invalid_input", ["datatype", "FP32", "INT32"]),
    ({"inputs": [_points(P, shape=[6])]}, 422, "invalid_input", ["[N, 3]", "[6]"]),
    ({"inputs": [_points(P, shape=[2, 3, 1])]}, 422, "invalid_input", ["[N, 3]"]),
    ({"inputs": [_points(P, shape=[-2, 3])]}, 422, "invalid_input", ["sizes >= 0"]),
    ({"inputs": [_points([], shape=[0, 3])]}, 422, "invalid_input", ["at least one point"]),
    ({"inputs": [_points(P, shape=[3, 3])]}, 422, "invalid_input", ["holds 9 values", "has 6"]),
    ({"inputs": [_points(P[:5] + ["0.1"])]}, 422, "invalid_input", ["numbers", "string"]),
    ({"inputs": [_points(P[:5] + [True])]}, 422, "invalid_input", ["numbers", "boolean"]),
    ({"inputs": [_points(P[:5] + [None])]}, 422, "invalid_input", ["numbers", "null"]),
    ({"inputs": [_points(P[:5] + [1e300], datatype="FP64")]}, 422, "invalid_input", ["float32's range"]),
    ({"inputs": [_points(P[:5] + [10**400])]}, 422, "invalid_input", ["float64's range"]),
    ({"inputs": [{k: v for k, v in _points(P).items() if k != "data"}]}, 422, "invalid_input", ["neither"]),
    ({"inputs": [_points(P, parameters={"binary_data_size": 24})]}, 422, "invalid_input", ["both"]),
    ({"inputs": [_points(P, parameters={"shared_memory_region": "x"})]}, 422, "invalid_input",
     ["shared_memory_region"]),
    ({"inputs": [_points(P), {"name": "box", "datatype": "FP32", "shape": [6], "data": [0, 0, 0, 4, 2, 1]}]},
     422, "invalid_input", ["inputs.box.shape", "[7]"]),
    ({"inputs": [_points(P), {"name": "box", "datatype": "FP32", "shape": [7], "data": [0, 0, 0, 4, 0, 1, 0]}]},
     422, "invalid_input", ["inputs.box", "size"]),
    ({"inputs": [_points(P)], "parameters": {"num_points": 0}}, 422, "invalid_input", ["num_points", ">= 1"]),
    ({"inputs": [_points(P)], "parameters": {"num_points": "64"}}, 422, "invalid_input", ["num_points"]),
    ({"inputs": [_points(P)], "parameters": {"num_points": 10**6}}, 422, "invalid_input", ["num_points", "18432"]),
    ({"inputs": [_points(P)], "parameters": {"priority": 1}}, 422, "invalid_input",
     ["parameters: unknown 'priority'; "]),
    ({"inputs": [_points(P)], "parameters": {"binary_data_output": "yes"}}, 422, "invalid_input",
     ["binary_data_output", "true or false"]),
    ({"inputs": [_points(P)], "extra": 1}, 422, "invalid_input", ["extra"]),
    ({"inputs": [_points(P, shape=[300_000, 3])]}, 413, "too_many_points", ["300000 points"]),
    ([1, 2, 3], 422, "invalid_input", ["object"]),
]


@pytest.mark.parametrize("body,status,code,words", BAD_JSON)
def test_each_bad_request_gets_its_status_in_the_protocols_error_shape(client, body, status, code, words):
    r = client.post(INFER.format("s2unet"), content=json.dumps(body).encode())
    assert r.status_code == status, r.text
    error = r.json()
    assert set(error) == {"error", "code"} and error["code"] == code and isinstance(error["error"], str)
    for word in words:
        assert word in error["error"], (word, error["error"])


def test_bad_framing_media_type_model_and_query(client):
    points = _cloud(10)
    body, headers = _binary_request([("points", points, "FP32")])
    cases = [
        (body[:-4], headers, 400, "malformed_input", "only 116 follow"),
        (body + b"xx", headers, 400, "malformed_input", "2 bytes after"),
        (body, {HEADER_LENGTH: "abc"}, 400, "malformed_input", HEADER_LENGTH),
        (body, {HEADER_LENGTH: str(len(body) + 1)}, 400, "malformed_input", HEADER_LENGTH),
        (body, {}, 400, "malformed_input", "not valid JSON"),  # binary data without the header
        (b"{", {}, 400, "malformed_input", "not valid JSON"),
        (body, {**headers, "Content-Type": "text/plain"}, 415, "unsupported_media_type", "text/plain"),
    ]
    n = int(headers[HEADER_LENGTH])
    head = body[:n].replace(b'"binary_data_size": 120', b'"binary_data_size": 60')
    cases.append((head + body[n:], {HEADER_LENGTH: str(len(head))}, 422, "invalid_input", "expected 120"))
    for content, hdrs, status, code, word in cases:
        r = client.post(INFER.format("s2unet"), content=content, headers=hdrs)
        assert (r.status_code, r.json()["code"]) == (status, code), r.text
        assert word in r.json()["error"], r.json()
    r = client.post(INFER.format("votenet"), content=body, headers=headers)
    assert r.status_code == 404 and "/reconstruct-scene" in r.json()["error"]
    r = client.post(INFER.format("nope"), content=body, headers=headers)
    assert r.status_code == 404 and r.json()["code"] == "not_found"
    r = client.post(INFER.format("s2unet") + "?num_points=5", content=body, headers=headers)
    assert r.status_code == 422 and "num_points" in r.json()["error"]
    # so does the model metadata route; the rest of the service keeps its own error shape
    r = client.get("/v2/models/nope")
    assert r.status_code == 404 and r.json()["code"] == "not_found" and "no model named" in r.json()["error"]
    r = client.get("/v2/models/s2unet/versions/999")
    assert r.status_code == 404 and "no version '999'" in r.json()["error"]
    r = client.get("/v2/health/nope")
    assert r.status_code == 404 and r.json()["error"]["code"] == "not_found"
    for empty in ("/v2/models//infer", "/v2/models/s2unet/versions//infer"):  # an empty name is the protocol's too
        r = client.post(empty, content=body, headers=headers)
        assert r.status_code == 404 and r.json()["code"] == "not_found" and isinstance(r.json()["error"], str), empty


def test_an_integral_float_num_points_is_read_as_on_post_complete(client):
    """``"num_points": 16.0`` is 16 on /complete's JSON body (docs/service.md); the protocol route refused it."""
    body = {"inputs": [_points(P)], "parameters": {"num_points": 16.0}}
    r = client.post(INFER.format("s2unet"), content=json.dumps(body).encode())
    assert r.status_code == 200, r.text
    assert r.json()["outputs"][0]["shape"] == [16, 3]
    body["parameters"]["num_points"] = 16.5
    r = client.post(INFER.format("s2unet"), content=json.dumps(body).encode())
    assert r.status_code == 422 and "parameters.num_points" in r.json()["error"]


def test_api_key_and_body_limit_answer_in_the_protocols_shape(make_client):
    body = json.dumps({"inputs": [_points(P)]}).encode()
    with make_client(api_key="s3cret", max_body_bytes=2048) as c:
        r = c.post(INFER.format("s2unet"), content=body)
        assert r.status_code == 401 and r.json()["code"] == "unauthorized" and "api key" in r.json()["error"]
        assert c.get("/v2/models/s2unet/ready").status_code == 401
        r = c.post(INFER.format("s2unet"), content=b" " * 4000, headers={"X-API-Key": "s3cret"})
        assert r.status_code == 413 and r.json()["code"] == "body_too_large"
        r = c.post(INFER.format("s2unet"), content=body, headers={"X-API-Key": "s3cret"})
        assert r.status_code == 200 and r.json()["outputs"][0]["shape"] == [16384, 3]
        assert c.get("/v2").status_code == 200  # server metadata, like the health probes, needs no key


def test_a_triton_client_completes_clouds_through_a_real_server(tmp_path):
    """tritonclient.http against uvicorn: health, metadata, readiness, JSON and binary tensors, and a readable
    error for a bad request."""
    th = pytest.importorskip("tritonclient.http")
    from tritonclient.utils import InferenceServerException

    from bench.server import Server
    from tests.service.conftest import MODELS, ROOT

    points = _cloud(300)
    settings = {"PCS_MODEL_DIR": str(MODELS), "PCS_THREADS": "1", "PCS_LOG_LEVEL": "WARNING"}
    with Server(settings, cwd=ROOT) as srv:
        client = th.InferenceServerClient(srv.url.removeprefix("http://"))
        assert client.is_server_live() and client.is_server_ready()
        assert client.is_model_ready("s2unet") and not client.is_model_ready("nope")
        assert "binary_tensor_data" in client.get_server_metadata()["extensions"]
        meta = client.get_model_metadata("s2unet")
        assert meta["name"] == "s2unet" and meta["platform"] == "onnxruntime_onnx"
        assert [(t["name"], t["datatype"], t["shape"]) for t in meta["inputs"]] == [("points", "FP32", [-1, 3]),
                                                                                    ("box", "FP32", [7])]
        assert [(t["name"], t["datatype"]) for t in meta["outputs"]] == [("points", "FP32")]
        assert client.get_model_metadata("s2unet", model_version=meta["versions"][0])["name"] == "s2unet"
        with pytest.raises(InferenceServerException) as err:
            client.get_model_metadata("nope")
        assert err.value.status() == "404" and "no model named 'nope'" in str(err.value)
        answers = []
        for binary in (True, False):
            tensor = th.InferInput("points", list(points.shape), "FP32")
            tensor.set_data_from_numpy(points, binary_data=binary)
            result = client.infer("s2unet", [tensor], outputs=[th.InferRequestedOutput("points", binary_data=binary)],
                                  parameters={"num_points": 2048}, request_id="t1")
            assert result.get_response()["id"] == "t1"
            answers.append(result.as_numpy("points"))
        assert answers[0].shape == (2048, 3) and answers[0].dtype == np.float32
        np.testing.assert_array_equal(answers[0], answers[1])
        bad = th.InferInput("points", [1, 2], "FP32")
        bad.set_data_from_numpy(np.zeros((1, 2), np.float32))
        with pytest.raises(InferenceServerException) as err:
            client.infer("s2unet", [bad])
        assert "[N, 3]" in str(err.value) and err.value.status() == "422"
        client.close()


@settings(max_examples=200, deadline=None)
@given(n=st.integers(1, 40), dtype=st.sampled_from(["FP16", "FP32", "FP64"]), layout=st.sampled_from(
    ["flat", "nested", "binary"]), batch=st.booleans(), with_box=st.booleans(), seed=st.integers(0, 2**16))
def test_decode_reads_every_encoding_of_the_same_tensor_alike(n, dtype, layout, batch, with_box, seed):
    """Unit level: whatever the datatype, nesting, batch axis or binary framing, the decoded cloud is the sent
    values (as float32), the box the sent box, and the binary offsets line up when a box follows the points."""
    from service.oip import DTYPES, decode_infer

    rng = np.random.default_rng(seed)
    cloud = (rng.normal(size=(n, 3)) * 3).astype(DTYPES[dtype])
    sent = cloud[None] if batch else cloud
    box = np.array([1.0, -2.0, 0.5, 4.0, 1.8, 1.5, 0.3], DTYPES[dtype])
    tensors = [("points", sent)] + ([("box", box)] if with_box else [])
    if layout == "binary":
        body, headers = _binary_request([(name, v, dtype) for name, v in tensors], parameters={"num_points": 7})
    else:
        request = {"inputs": [_tensor(name, v, dtype, nested=layout == "nested") for name, v in tensors],
                   "parameters": {"num_points": 7}}
        body, headers = json.dumps(request).encode(), {}
    got = decode_infer(body, headers.get(HEADER_LENGTH), max_points=1000, model="pcn")
    np.testing.assert_array_equal(got.job.points, cloud.astype(np.float32))
    assert got.job.model == "pcn" and got.job.num_points == 7
    if with_box:
        np.testing.assert_allclose(got.job.box.to_array(), box.astype(np.float64), rtol=0, atol=0)
    else:
        assert got.job.box is None


def test_json_data_holds_values_of_its_datatype_as_binary_data_does():
    """A tensor's JSON numbers are values of its datatype: FP16 0.1 is float16's 0.0999755859375, as the same
    tensor sent in binary is (it was completed as float32's 0.1, so JSON and binary FP16 gave different clouds),
    and an FP16 number beyond float16's range is refused like an FP32 one beyond float32's."""
    from service.errors import InvalidInput
    from service.oip import decode_infer

    values = [0.1, -0.2, 0.3, 1.7, 0.333, -2.05]
    box = [1.1, -2.3, 0.57, 4.13, 1.81, 1.49, 0.3]
    for datatype, dtype in (("FP16", np.float16), ("FP32", np.float32), ("FP64", np.float64)):
        request = {"inputs": [_points(values, datatype=datatype),
                              {"name": "box", "datatype": datatype, "shape": [7], "data": box}]}
        got = decode_infer(json.dumps(request).encode(), None, max_points=10, model="s2unet")
        tensor = np.array(values, dtype).reshape(-1, 3)
        body, headers = _binary_request([("points", tensor, datatype), ("box", np.array(box, dtype), datatype)])
        binary = decode_infer(body, headers[HEADER_LENGTH], max_points=10, model="s2unet")
        np.testing.assert_array_equal(got.job.points, tensor.astype(np.float32))
        np.testing.assert_array_equal(got.job.points, binary.job.points)
        np.testing.assert_array_equal(got.job.box.to_array(), binary.job.box.to_array())
    with pytest.raises(InvalidInput, match=r"inputs.points.data: 100000 \(value 0\) is beyond FP16's range"):
        decode_infer(json.dumps({"inputs": [_points([1e5, 0.0, 0.0], datatype="FP16")]}).encode(), None,
                     max_points=10, model="s2unet")  # named by its own datatype, not blamed on float32


def test_an_empty_outputs_list_asks_for_every_output(client):
    """``"outputs": []`` names no output, like no ``outputs`` at all: Triton and KServe answer every output then
    (the answer was an empty ``outputs`` list: no points)."""
    points = _cloud(40)
    want, _ = _complete_octet(client, points, "s2unet", 256)
    for parameters, binary in (({"num_points": 256}, False), ({"num_points": 256, "binary_data_output": True}, True)):
        r = client.post(INFER.format("s2unet"), json={"inputs": [_tensor("points", points)], "outputs": [],
                                                      "parameters": parameters})
        assert r.status_code == 200, r.text
        if binary:
            head, got = _binary_points(r)
        else:
            (out,) = r.json()["outputs"]
            assert out["name"] == "points" and out["shape"] == [256, 3]
            got = np.array(out["data"], np.float32).reshape(out["shape"])
        np.testing.assert_array_equal(got, want)


@pytest.mark.parametrize("header", ["\u00b2", "\u00b9\u00b2", "\u00b3"])
def test_a_header_length_of_non_ascii_digits_is_malformed(header):
    """``Inference-Header-Content-Length`` arrives latin-1 decoded, so a byte 0xB2 is '²', which str.isdigit()
    takes for a digit and int() refuses: it was a 422 saying "invalid literal for int()", not the 400 for a bad
    header."""
    from service.errors import MalformedInput
    from service.oip import decode_infer

    body = json.dumps({"inputs": [_points(P)]}).encode()
    with pytest.raises(MalformedInput, match=HEADER_LENGTH):
        decode_infer(body, header, max_points=10, model="s2unet")



def test_deeply_nested_or_huge_client_values_get_short_422s_not_500s(client):
    """A parameter nested ~1000 deep parsed fine but broke repr() in the error message (RecursionError, a 500);
    a 100,000-long shape came back whole in the message (300 kB)."""
    points = {"name": "points", "datatype": "FP32", "shape": [1, 3], "data": [0.1, 0, 0]}
    d = 1000
    body = f'{{"inputs":[{json.dumps(points)}],"parameters":{{"num_points":{"[" * d + "]" * d}}}}}'
    r = client.post("/v2/models/s2unet/infer", content=body, headers={"Content-Type": "application/json"})
    assert r.status_code == 422 and "nested too deeply to show" in r.text, (r.status_code, r.text[:200])
    r = client.post("/v2/models/s2unet/infer", json={"inputs": [{**points, "shape": [1] * 100_000}]})
    assert r.status_code == 422 and len(r.content) < 1000, (r.status_code, len(r.content))
