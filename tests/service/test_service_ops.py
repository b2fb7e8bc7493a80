"""Operations through the real app: probes, models, metrics, request ids and JSON logs, OpenAPI, start-up
failures; plus the no-torch import, the CLI and the Dockerfile's structure."""

from __future__ import annotations

import hashlib
import json
import logging
import re
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from fastapi.testclient import TestClient

from bench.server import free_port
from model_core.data.ply import read_ply, write_ply
from model_core.geometry.boxes import Box3D
from model_core.geometry.frames import to_canonical
from model_core.pipelines.manifest import ModelLoadError
from service.app import create_app
from service.cli import main as cli_main

ROOT = Path(__file__).resolve().parents[2]
MODELS = ROOT / "models"

SMALL = {"points": [[0.1, 0.0, 0.0], [0.0, 0.1, 0.0]], "num_points": 16}


@pytest.mark.parametrize("path", ["/v2/health/live", "/healthz"])
def test_live(client, path):
    r = client.get(path)
    assert r.status_code == 200 and r.json()["status"] == "live"


@pytest.mark.parametrize("path", ["/v2/health/ready", "/readyz"])
def test_ready(client, path):
    r = client.get(path)
    assert r.status_code == 200 and r.json() == {"status": "ready", "ready": True}


def test_not_ready_outside_the_lifespan(make_settings):
    app = create_app(make_settings())
    c = TestClient(app)  # no `with`: the lifespan has not run, nothing is loaded
    r = c.get("/v2/health/ready")
    assert r.status_code == 503 and r.json()["error"]["code"] == "not_ready"
    assert c.get("/v2/health/live").status_code == 200
    assert c.post("/complete", json=SMALL).status_code == 503


def test_models(client):
    manifest = json.loads((MODELS / "manifest.json").read_text())["models"]
    r = client.get("/v2/models")
    assert r.status_code == 200
    names = [m["name"] for m in r.json()["models"]]
    assert names == sorted(manifest)  # completion and scene models alike
    one = client.get("/v2/models/s2unet").json()
    entry = manifest["s2unet"]
    assert one["sha256"] == entry["sha256"] and one["version"] == entry["version"]
    assert one["versions"] == [one["version"]]
    assert one["graph"] == {"inputs": entry["inputs"], "outputs": entry["outputs"]}
    assert one["frame"] == entry["frame"] and one["metrics"] == entry["metrics"]
    # the protocol's metadata: a completion model's tensors are those its infer route takes and gives
    assert [t["name"] for t in one["inputs"]] == ["points", "box"] and [t["name"] for t in one["outputs"]] == ["points"]
    from service import oip

    assert tuple(t["name"] for t in one["inputs"]) == oip.INPUTS  # the infer route's own tensor names
    assert tuple(t["name"] for t in one["outputs"]) == oip.OUTPUTS
    # a scene model's are its graph's, a named dimension -1
    det = client.get("/v2/models/votenet").json()
    assert [t["name"] for t in det["inputs"]] == list(manifest["votenet"]["inputs"])
    points = next(t for t in det["inputs"] if t["name"] == "points")
    shape = manifest["votenet"]["inputs"]["points"]["shape"]
    assert points["datatype"] == "FP32" and points["shape"] == [-1 if isinstance(d, str) else d for d in shape]


def test_metrics_count_requests_by_route_and_status(client):
    client.post("/complete", json=SMALL)
    client.post("/complete", json={"points": []})
    client.get("/v2/models/nope")
    text = client.get("/metrics").text
    assert re.search(r'pcs_requests_total\{method="POST",route="/complete",status="200"\} [1-9]', text)
    assert re.search(r'pcs_requests_total\{method="POST",route="/complete",status="422"\} [1-9]', text)
    assert re.search(r'pcs_requests_total\{method="GET",route="/v2/models/\{name\}",status="404"\} [1-9]', text)
    # answered before routing (the body limit) or by a plain Starlette route: counted under their route too (both
    # were "unmatched"); a path no route knows still is
    too_long = client.post("/complete", content=b"{}", headers={"Content-Type": "application/json",
                                                                "Content-Length": "99999999999"})
    assert too_long.status_code == 413
    client.get("/docs")
    client.get("/no/such/path")
    text = client.get("/metrics").text
    assert re.search(r'pcs_requests_total\{method="POST",route="/complete",status="413"\} [1-9]', text)
    assert re.search(r'pcs_requests_total\{method="GET",route="/docs",status="200"\} [1-9]', text)
    assert re.search(r'pcs_requests_total\{method="GET",route="unmatched",status="404"\} [1-9]', text)
    assert not re.search(r'route="unmatched",status="(200|413)"', text)
    for name in ("pcs_request_duration_seconds_bucket", 'pcs_inference_duration_seconds_bucket{le="0.005",'
                 'model="s2unet"}', "pcs_queue_depth", "pcs_inference_in_flight", "pcs_http_requests_in_flight",
                 "pcs_ready 1.0"):
        assert name in text, name


def test_request_id_is_echoed_or_made(client):
    r = client.post("/complete", json=SMALL, headers={"X-Request-ID": "abc-123"})
    assert r.headers["x-request-id"] == "abc-123"
    made = client.get("/v2/health/live").headers["x-request-id"]
    assert re.fullmatch(r"[0-9a-f]{32}", made)
    # Errors carry it too: one raised in the route (415) and one the middleware raises before routing (413 from
    # the declared Content-Length alone, the body never read)
    assert client.post("/complete", content=b"x", headers={"Content-Type": "text/plain",
                                                           "X-Request-ID": "e-1"}).headers["x-request-id"] == "e-1"
    big = client.post("/complete", content=b"{}", headers={"Content-Type": "application/json",
                                                           "Content-Length": "99999999999", "X-Request-ID": "e-2"})
    assert big.status_code == 413 and big.headers["x-request-id"] == "e-2"
    assert re.fullmatch(r"[0-9a-f]{32}", client.get("/v2/health/live",
                                                    headers={"X-Request-ID": "bad id\n"}).headers["x-request-id"])


class _Collect(logging.Handler):
    def __init__(self) -> None:
        super().__init__()
        self.lines: list[str] = []

    def emit(self, record: logging.LogRecord) -> None:
        self.lines.append(self.format(record))


def test_access_log_is_json_with_the_request_id(client):
    logger = logging.getLogger("service")
    handler = _Collect()
    handler.setFormatter(next(h.formatter for h in logger.handlers if getattr(h, "_pcs_json", False)))
    logger.addHandler(handler)
    level = logger.level
    logger.setLevel(logging.INFO)
    try:
        client.post("/complete", json=SMALL, headers={"X-Request-ID": "log-me"})
    finally:
        logger.removeHandler(handler)
        logger.setLevel(level)
    entries = [json.loads(line) for line in handler.lines]
    access = [e for e in entries if e.get("logger") == "service.access"]
    assert access and access[-1]["request_id"] == "log-me"
    assert access[-1]["route"] == "/complete" and access[-1]["status"] == 200 and access[-1]["duration_ms"] > 0


def test_openapi_documents_routes_and_examples(client):
    spec = client.get("/openapi.json").json()
    for path in ("/complete", "/complete/batch", "/complete/kitti", "/v2/health/live", "/v2/health/ready",
                 "/v2/models", "/v2/models/{name}", "/metrics"):
        assert path in spec["paths"], path
    body = spec["paths"]["/complete"]["post"]["requestBody"]["content"]
    assert {"application/json", "application/octet-stream", "application/x-npy", "application/x-ply",
            "multipart/form-data"} <= set(body)
    schemas = spec["components"]["schemas"]
    assert body["application/json"]["schema"]["$ref"].split("/")[-1] in schemas
    assert {"CompleteRequest", "BatchRequest", "BoxIn", "ErrorResponse"} <= set(schemas)
    assert spec["paths"]["/complete"]["post"]["responses"]["413"]["content"]["application/json"]["schema"]
    # The documented examples work as they are.
    for example in body["application/json"]["examples"].values():
        assert client.post("/complete", json=example["value"]).status_code == 200
    batch_example = schemas["BatchRequest"]["examples"][0]
    assert client.post("/complete/batch", json=batch_example).status_code == 200
    assert client.get("/docs").status_code == 200


def test_corrupt_model_fails_start_up(tmp_path, make_settings):
    shutil.copytree(MODELS, tmp_path / "models")
    onnx = tmp_path / "models" / "pcn.onnx"
    data = bytearray(onnx.read_bytes())
    data[len(data) // 2] ^= 0xFF
    onnx.write_bytes(bytes(data))
    app = create_app(make_settings(model_dir=tmp_path / "models"))
    with pytest.raises(ModelLoadError, match=r"model 'pcn': sha256 of .*pcn\.onnx is [0-9a-f]{64}, manifest says"), \
            TestClient(app):
        pass
    assert app.state.runtime is None


def test_missing_model_fails_start_up(tmp_path, make_settings):
    shutil.copytree(MODELS, tmp_path / "models")
    (tmp_path / "models" / "s2unet.onnx").unlink()
    with pytest.raises(ModelLoadError, match=r"model 's2unet': file .*s2unet\.onnx is missing"), \
            TestClient(create_app(make_settings(model_dir=tmp_path / "models"))):
        pass
    app = create_app(make_settings(model_dir=tmp_path))
    with pytest.raises(ModelLoadError, match="no manifest.json"), TestClient(app):
        pass


def test_bad_settings_are_refused(make_settings):
    for bad in ({"max_concurrency": 0}, {"request_timeout_s": 0}, {"port": 70000}, {"log_level": "LOUD"},
                {"queue_size": -1}):
        (name,) = bad
        with pytest.raises(ValueError, match=name):  # refused for that setting, not for another reason
            make_settings(**bad)
        make_settings(**{name: make_settings().model_dump()[name]})  # its default is fine


def test_settings_come_from_the_environment(monkeypatch):
    from service.settings import Settings

    monkeypatch.setenv("PCS_MAX_POINTS", "1234")
    monkeypatch.setenv("PCS_API_KEY", "k")
    monkeypatch.setenv("PCS_MODEL_DIR", "/somewhere")
    s = Settings()
    assert s.max_points == 1234 and s.api_key.get_secret_value() == "k" and str(s.model_dir) == "/somewhere"
    assert Settings.model_fields["max_body_bytes"].default == 64 * 1024 * 1024
    assert Settings.model_fields["max_points"].default == 200_000


def test_service_never_imports_torch():
    """Import the app, load every shipped model and answer both routes: torch is never imported."""
    code = ("import sys, service.app, service.cli; "
            "from fastapi.testclient import TestClient; "
            "from service.settings import Settings; "
            "c = TestClient(service.app.create_app(Settings(warmup=False, threads=1))).__enter__(); "
            "r = c.post('/reconstruct-scene', json={'points': [[0, 0, 0], [1, 0, 0.5], [0, 1, 1]], "
            "'mesh_resolution': 24, 'score_threshold': 0.0, 'max_objects': 2}); "
            "assert r.status_code == 200, r.text; "
            "r = c.post('/complete', json={'points': [[0, 0, 0], [0.1, 0, 0]], 'num_points': 64}); "
            "assert r.status_code == 200, r.text; "
            "assert 'torch' not in sys.modules, sorted(m for m in sys.modules if m.startswith('torch'))")
    proc = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=120,
                          env={"PATH": "/usr/bin:/bin", "OMP_NUM_THREADS": "1"})
    assert proc.returncode == 0, proc.stderr


def test_cli_complete_models(tmp_path, car_scan, capsys):
    pts, box = car_scan
    write_ply(tmp_path / "scan.ply", pts)
    rc = cli_main(["complete", str(tmp_path / "scan.ply"), "-o", str(tmp_path / "done.ply"), "--box",
                   ",".join(map(str, box)), "--num-points", "256", "--models-dir", str(MODELS), "--threads", "1"])
    assert rc == 0
    report = json.loads(capsys.readouterr().out)
    assert report["frame"] == "sensor" and report["num_points"] == 256
    out = read_ply(tmp_path / "done.ply").points
    assert out.shape == (256, 3) and np.linalg.norm(out.mean(0) - np.array(box[:3])) < box[3]
    capsys.readouterr()
    # the same sensor-frame scan without its box is metres read as canonical units: refused, with the reason
    assert cli_main(["complete", str(tmp_path / "scan.ply"), "-o", str(tmp_path / "x.npy"),
                     "--models-dir", str(MODELS)]) == 1
    assert "canonical object frame" in capsys.readouterr().err
    write_ply(tmp_path / "canonical.ply", to_canonical(pts, Box3D(box[:3], box[3:6], box[6])))
    assert cli_main(["complete", str(tmp_path / "canonical.ply"), "-o", str(tmp_path / "done.npy"),
                     "--num-points", "32", "--models-dir", str(MODELS), "--model", "pcn"]) == 0
    assert np.load(tmp_path / "done.npy").shape == (32, 3)
    capsys.readouterr()
    assert cli_main(["models", "--models-dir", str(MODELS), "--json"]) == 0
    rows = json.loads(capsys.readouterr().out)
    assert {r["name"] for r in rows} >= {"s2unet", "pcn"} and all(r["state"] == "ok" for r in rows)
    assert cli_main(["complete", str(tmp_path / "scan.ply"), "-o", str(tmp_path / "x.ply"), "--box", "1,2",
                     "--models-dir", str(MODELS)]) == 1
    assert "box" in capsys.readouterr().err


def _stages(text: str) -> list[list[str]]:
    """Dockerfile instructions (continuations joined), split into stages at FROM."""
    lines, current = [], ""
    for raw in text.splitlines():
        line = raw.strip()
        if not line or line.startswith("#"):
            continue
        current += " " + line.rstrip("\\").strip() if current else line.rstrip("\\").strip()
        if not line.endswith("\\"):
            lines.append(current)
            current = ""
    stages: list[list[str]] = []
    for line in lines:
        if line.upper().startswith("FROM "):
            stages.append([])
        if stages:
            stages[-1].append(line)
    return stages


def test_dockerfile_structure():
    stages = _stages((ROOT / "Dockerfile").read_text())
    assert len(stages) >= 2, "multi-stage"
    runtime = stages[-1]
    assert re.match(r"FROM python:3\.11-slim", runtime[0])
    text = "\n".join(runtime)
    installs = [i for i in runtime if i.upper().startswith("RUN") and "pip install" in i]
    assert installs and all("[serve]" in i for i in installs), "runtime installs the serve extra"
    assert not re.search(r"torch|\[train\]|\[dev\]|build-essential|gcc|g\+\+", text, re.I)
    assert any(i.upper().startswith("COPY") and "--from=" in i for i in runtime)
    assert any(i.upper().startswith("COPY") and "models/" in i for i in runtime)
    users = [i.split()[1] for i in runtime if i.upper().startswith("USER ")]
    assert users and users[-1] not in ("root", "0")
    cmd = [i for i in runtime if i.upper().startswith("CMD")][-1]
    argv = json.loads(cmd[3:].strip())  # exec form
    assert argv[0] == "uvicorn" and "service.app:app" in argv
    health = [i for i in runtime if i.upper().startswith("HEALTHCHECK")]
    assert health and "/v2/health/ready" in health[0] and "urllib" in health[0]
    assert any("AS builder" in s[0] or " as builder" in s[0].lower() for s in stages[:-1])


def test_the_default_model_is_a_setting(make_client, make_settings, pipeline):
    """PCS_DEFAULT_MODEL picks what a request naming no model gets, on every completion route; a request that
    names one still gets that one; a name that is not a loaded completion model stops the start-up by its name."""
    small = {"points": [[0.1, 0.0, 0.0], [0.0, 0.1, 0.0]], "num_points": 64}
    with make_client() as c:
        assert c.post("/complete", json=small).json()["model"]["name"] == "s2unet"  # unset: the pipeline's
    with make_client(default_model="s2unet_int8") as c:
        assert c.post("/complete", json=small).json()["model"]["name"] == "s2unet_int8"
        assert c.post("/complete", json={**small, "model": "pcn"}).json()["model"]["name"] == "pcn"
        items = c.post("/complete/batch", json={"items": [small, {**small, "model": "s2unet"}]}).json()["items"]
        assert [i["model"]["name"] for i in items] == ["s2unet_int8", "s2unet"]
        octet = np.asarray(small["points"], np.float32).tobytes()
        r = c.post("/complete", content=octet, params={"num_points": 16},
                   headers={"Content-Type": "application/octet-stream", "Accept": "application/json"})
        assert r.json()["model"]["name"] == "s2unet_int8"
    for name in ("nope", "votenet"):  # unknown, and a model that is not a completion model
        app = create_app(make_settings(default_model=name), pipeline_factory=lambda _: pipeline,
                         scene_factory=lambda _: None)
        with pytest.raises(ModelLoadError, match=rf"^PCS_DEFAULT_MODEL: expected one of .*, got '{name}'"), \
                TestClient(app):
            pass


def test_cli_complete_uses_the_default_model_setting(tmp_path, capsys, monkeypatch):
    scan = _scan(tmp_path)
    monkeypatch.setenv("PCS_DEFAULT_MODEL", "pcn")
    argv = ["complete", str(scan), "-o", str(tmp_path / "o.npy"), "--num-points", "64", "--models-dir", str(MODELS)]
    capsys.readouterr()
    assert cli_main(argv) == 0 and json.loads(capsys.readouterr().out)["model"] == "pcn"
    assert cli_main([*argv, "--model", "s2unet"]) == 0 and json.loads(capsys.readouterr().out)["model"] == "s2unet"
    monkeypatch.setenv("PCS_DEFAULT_MODEL", "nope")
    _cli_fails(capsys, argv, 1, "PCS_DEFAULT_MODEL: expected one of", "got 'nope'")


def test_every_setting_is_documented():
    from service.settings import Settings

    for doc in (ROOT / "docs" / "service.md", ROOT / "README.md"):
        text = doc.read_text()
        missing = [f"PCS_{name.upper()}" for name in Settings.model_fields if f"`PCS_{name.upper()}" not in text]
        assert not missing, (doc.name, missing)


def test_every_route_dependency_is_async(client):
    # A plain def dependency runs in FastAPI's thread pool: one hop per dependency per request.
    import inspect

    from fastapi.routing import APIRoute

    def calls(dependant):
        for dep in dependant.dependencies:
            yield dep.call
            yield from calls(dep)

    routes = [r for r in client.app.routes if isinstance(r, APIRoute)]
    assert len(routes) >= 8
    for route in routes:
        for call in calls(route.dependant):
            assert inspect.iscoroutinefunction(call), (route.path, call)


# ------------------------------------------------------------------------------------------ CLI: bad input
# Every failure of `pcserve` is one line on stderr naming what was wrong, with exit status 1 (the input, the models,
# the settings) or 2 (the command line does not parse, or -o names a format the CLI cannot write); never a traceback.


def _cli_fails(capsys, argv: list[str], code: int, *words: str) -> str:
    capsys.readouterr()
    try:
        rc = cli_main(argv)
    except SystemExit as e:  # argparse
        rc = e.code
    out, err = capsys.readouterr()
    assert rc == code, (argv, rc, err)
    assert len(err.strip().splitlines()) == 1 and "Traceback" not in err, err
    assert err.startswith("pcserve"), err
    for word in words:
        assert word.lower() in err.lower(), (word, err)
    return err


def _scan(tmp_path: Path) -> Path:
    path = tmp_path / "scan.npy"
    np.save(path, np.random.default_rng(0).normal(scale=0.2, size=(50, 3)).astype(np.float32))
    return path


def _broken_inputs(tmp_path: Path) -> dict[str, tuple[Path, str]]:
    files = {
        "empty.ply": b"",
        "truncated.ply": b"ply\nformat binary_little_endian 1.0\nelement vertex 100\nproperty float x\n"
                         b"property float y\nproperty float z\nend_header\n" + b"\0" * 20,
        "bad.npy": b"\x93NUMPY\x01\x00garbage",
        "bad.pcd": b"# .PCD v0.7\nVERSION 0.7\nFIELDS x y z\nSIZE 4 4 4\nTYPE F F F\nCOUNT 1 1 1\nWIDTH 10\n"
                   b"HEIGHT 1\nPOINTS 10\nDATA binary\n\0\0",
        "bad.bin": b"\0" * 7,
        "bad.xyz": b"1 2 3\n4 five 6\n",
        "binary.xyz": b"\xff\xfe\0" * 20,
        "scan.foo": b"1 2 3\n",
    }
    for name, data in files.items():
        (tmp_path / name).write_bytes(data)
    np.save(tmp_path / "objects.npy", np.array([{"a": 1}], dtype=object), allow_pickle=True)
    np.save(tmp_path / "nan.npy", np.array([[np.nan, 0, 0], [1, 2, 3]], np.float32))
    np.save(tmp_path / "flat.npy", np.zeros((5, 2), np.float32))
    (tmp_path / "folder.ply").mkdir()
    expect = {"missing.ply": "no such file", "empty.ply": "not a PLY", "truncated.ply": "truncated",
              "bad.npy": "not a readable .npy array", "objects.npy": "pickle", "nan.npy": "finite",
              "flat.npy": "shape (5, 2)",
              "bad.pcd": "the data holds 0", "bad.bin": "not a whole number of float32 rows",
              "bad.xyz": "line 2: non-numeric value 'five'", "binary.xyz": "not a text file",
              "scan.foo": "expected one of .ply", "folder.ply": "is a folder"}
    return {name: (tmp_path / name, word) for name, word in expect.items()}


def test_cli_bad_input_files(tmp_path, capsys):
    for name, (path, word) in _broken_inputs(tmp_path).items():
        err = _cli_fails(capsys, ["complete", str(path), "-o", str(tmp_path / "out.ply"), "--models-dir",
                                  str(MODELS)], 1, word)
        assert name in err
    assert not (tmp_path / "out.ply").exists()


def test_cli_unreadable_input(tmp_path, capsys, monkeypatch):
    scan = _scan(tmp_path)
    real = __import__("os").access
    monkeypatch.setattr("service.cli.os.access", lambda p, mode: False if Path(p) == scan else real(p, mode))
    _cli_fails(capsys, ["complete", str(scan), "-o", str(tmp_path / "o.npy")], 1, "scan.npy", "cannot be read")


def test_cli_bad_output_paths(tmp_path, capsys, monkeypatch):
    scan = _scan(tmp_path)
    (tmp_path / "folder.ply").mkdir()
    cases = [(tmp_path / "nowhere" / "o.ply", 1, "nowhere does not exist"),
             (scan / "o.ply", 1, "is not a folder"),
             (tmp_path / "folder.ply", 1, "names a folder"),
             (f"{tmp_path}/new.ply/", 1, "names a folder"),
             (tmp_path / "o.bin", 2, "cannot write '.bin'"),
             (tmp_path / "o.csv", 2, "expected a file name ending in one of .ply .pcd .npy .xyz .txt"),
             (tmp_path / "noext", 2, "has no extension")]
    for out, code, word in cases:
        _cli_fails(capsys, ["complete", str(scan), "-o", str(out), "--models-dir", str(MODELS)], code, word)
    assert not (tmp_path / "new.ply").exists()
    real = __import__("os").access
    monkeypatch.setattr("service.cli.os.access", lambda p, mode: False if Path(p) == tmp_path else real(p, mode))
    _cli_fails(capsys, ["complete", str(scan), "-o", str(tmp_path / "o.ply")], 1, "o.ply", "permission denied")


def test_cli_refuses_to_overwrite_its_input(tmp_path, capsys):
    scan = _scan(tmp_path)
    before = scan.read_bytes()
    (tmp_path / "link.npy").symlink_to(scan)
    for out in (scan, tmp_path / "link.npy"):  # the scan was replaced by its completion, exit 0
        _cli_fails(capsys, ["complete", str(scan), "-o", str(out), "--models-dir", str(MODELS)], 1, "is the input file")
    assert scan.read_bytes() == before


def test_cli_output_folder_that_cannot_be_entered(tmp_path, capsys, monkeypatch):
    # Path.is_dir raises PermissionError under a folder without x permission: it was "[Errno 13] ...", no -o
    def denied(self):
        raise PermissionError(13, "Permission denied")

    monkeypatch.setattr("service.cli.Path.is_dir", denied)
    _cli_fails(capsys, ["complete", str(_scan(tmp_path)), "-o", str(tmp_path / "locked" / "o.ply")], 1,
               "-o ", "cannot write there (permission denied)")


def test_cli_failed_write_leaves_no_partial_file(tmp_path, capsys, monkeypatch):
    scan, out = _scan(tmp_path), tmp_path / "done.npy"
    out.write_bytes(b"the previous result")

    def full_disk(f, *args, **kwargs):
        f.write(b"half")
        raise OSError(28, "No space left on device")

    monkeypatch.setattr("service.cli.np.save", full_disk)
    _cli_fails(capsys, ["complete", str(scan), "-o", str(out), "--num-points", "8", "--models-dir", str(MODELS)], 1,
               "done.npy", "no space left")
    assert out.read_bytes() == b"the previous result"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["done.npy", "scan.npy"]  # no temporary file left


@pytest.mark.parametrize(("box", "word"), [
    ("1,2,3", "got 3 values"), ("1,2,3,4,5,6,7,8", "got 8 values"), ("", "got 1 values"),
    ("nan,0,0,4,2,1.5,0", "cx is 'nan'"), ("0,0,0,4,2,inf,0", "h is 'inf'"), ("0,0,0,4,2,1.5,1e400", "yaw"),
    ("0,0,0,4,0,1.5,0", "size"), ("0,0,0,4,-2,1.5,0", "size"), ("a,0,0,4,2,1.5,0", "cx is 'a'"),
    ("0,0,0,1e6,2,1.5,0", "vehicle's size")])
def test_cli_bad_box(tmp_path, capsys, box, word):
    _cli_fails(capsys, ["complete", str(_scan(tmp_path)), "-o", str(tmp_path / "o.npy"), f"--box={box}",
                        "--models-dir", str(MODELS)], 1, "box", word)
    assert not (tmp_path / "o.npy").exists()


def test_cli_bad_model_counts_and_threads(tmp_path, capsys):
    base = ["complete", str(_scan(tmp_path)), "-o", str(tmp_path / "o.npy"), "--models-dir", str(MODELS)]
    _cli_fails(capsys, [*base, "--model", "nope"], 1, "--model 'nope'", "pcn, s2unet, s2unet_int8")
    _cli_fails(capsys, [*base, "--model", "votenet"], 1, "expected one of")  # a scene model is no completion model
    for n in ("0", "-1", "1e3", "abc", "2.5"):
        _cli_fails(capsys, [*base, "--num-points", n], 2, "--num-points", "whole number >= 1", n)
    _cli_fails(capsys, [*base, "--num-points", "99999999999999999999"], 1, "num_points", "18432")
    for t in ("0", "-1", "100000", "x"):
        _cli_fails(capsys, [*base, "--threads", t], 2, "--threads", "from 1 to 256")
    _cli_fails(capsys, ["complete", str(tmp_path / "scan.npy")], 2, "required", "-o/--output")
    _cli_fails(capsys, ["frobnicate"], 2, "invalid choice")
    assert not (tmp_path / "o.npy").exists()


def _manifests(tmp_path: Path) -> dict[str, tuple[Path, str]]:
    cases = {"not-json": (b"{not json", "not valid JSON"), "not-utf8": (b"\xff\xfe", "not UTF-8"),
             "a-list": (b"[1, 2]", 'no "models" object'),
             "entry-str": (b'{"models": {"s2unet": "x"}}', "is not an object"),
             "no-file": (b'{"models": {"s2unet": {"task": "completion", "sha256": "0"}}}', 'with "file"'),
             "no-outputs": (b'{"models": {"s2unet": {"task": "completion", "file": "a.onnx", "sha256": "0"}}}',
                            "outputs.dense.shape"),
             "no-completion": (b'{"models": {}}', "no completion model")}
    out = {"missing": (tmp_path / "missing", "does not exist")}
    for name, (data, word) in cases.items():
        (tmp_path / name).mkdir()
        (tmp_path / name / "manifest.json").write_bytes(data)
        out[name] = (tmp_path / name, word)
    (tmp_path / "empty").mkdir()
    out["empty"] = (tmp_path / "empty", "no manifest.json")
    return out


def test_cli_bad_models_folder(tmp_path, capsys, monkeypatch):
    scan = _scan(tmp_path)
    for name, (folder, word) in _manifests(tmp_path).items():
        monkeypatch.setenv("PCS_MODEL_DIR", str(folder))
        _cli_fails(capsys, ["complete", str(scan), "-o", str(tmp_path / "o.npy")], 1, word, "PCS_MODEL_DIR"
                   if name in ("missing", "empty") else name)
        _cli_fails(capsys, ["models"], 1, "lists no models" if name == "no-completion" else word)
        _cli_fails(capsys, ["serve"], 1, word)
    _cli_fails(capsys, ["models", "--models-dir", str(scan)], 1, "is not a folder", "--models-dir")
    # a model file that does not match its sha256: `models` lists it and exits 1, `serve` refuses before uvicorn
    bad = tmp_path / "bad-sha"
    shutil.copytree(MODELS, bad)
    manifest = json.loads((bad / "manifest.json").read_text())
    manifest["models"]["pcn"]["sha256"] = "0" * 64
    (bad / "manifest.json").write_text(json.dumps(manifest))
    monkeypatch.setenv("PCS_MODEL_DIR", str(bad))
    capsys.readouterr()
    assert cli_main(["models", "--json"]) == 1
    states = {r["name"]: r["state"] for r in json.loads(capsys.readouterr().out)}
    assert states["pcn"] == "sha256 mismatch" and states["s2unet"] == "ok"
    _cli_fails(capsys, ["serve"], 1, "pcn", "sha256")
    _cli_fails(capsys, ["complete", str(scan), "-o", str(tmp_path / "o.npy"), "--model", "pcn"], 1, "sha256")
    # a file that matches its sha256 but is no ONNX model: `serve` says so in one line, before uvicorn starts
    (bad / "pcn.onnx").write_bytes(b"not an onnx model")
    manifest["models"]["pcn"]["sha256"] = hashlib.sha256(b"not an onnx model").hexdigest()
    (bad / "manifest.json").write_text(json.dumps(manifest))
    import uvicorn

    calls = []
    monkeypatch.setattr(uvicorn, "run", lambda *a, **kw: calls.append(a))
    _cli_fails(capsys, ["serve", "--port", str(free_port())], 1, "pcn", "onnxruntime cannot load")
    assert calls == []


def test_cli_serve_refuses_what_only_the_warm_up_finds_in_one_line(tmp_path, capsys, monkeypatch):
    """A PCS_DEFAULT_MODEL that is not loaded, and a model file of the right sha256 holding another graph, used to
    pass `serve`'s checks and fail in uvicorn's lifespan: 70 lines of traceback and exit 3. Now one line, exit 1,
    before uvicorn; and a request to such a graph with the warm-up off is the server's 500, not the caller's 422."""
    import uvicorn

    calls = []
    monkeypatch.setattr(uvicorn, "run", lambda *a, **kw: calls.append(a))
    monkeypatch.setenv("PCS_MODEL_DIR", str(MODELS))
    monkeypatch.setenv("PCS_DEFAULT_MODEL", "nope")
    _cli_fails(capsys, ["serve", "--port", str(free_port())], 1, "PCS_DEFAULT_MODEL", "'nope'")
    monkeypatch.delenv("PCS_DEFAULT_MODEL")
    swapped = tmp_path / "swapped"
    shutil.copytree(MODELS, swapped)
    manifest = json.loads((swapped / "manifest.json").read_text())
    shutil.copy(swapped / manifest["models"]["shape-decoder"]["file"], swapped / manifest["models"]["pcn"]["file"])
    manifest["models"]["pcn"]["sha256"] = manifest["models"]["shape-decoder"]["sha256"]
    (swapped / "manifest.json").write_text(json.dumps(manifest))
    monkeypatch.setenv("PCS_MODEL_DIR", str(swapped))
    _cli_fails(capsys, ["serve", "--port", str(free_port())], 1, "model 'pcn'", "warm-up", "onnxruntime failed")
    assert calls == []
    from service.app import create_app
    from service.settings import Settings

    with TestClient(create_app(Settings(model_dir=swapped, warmup=False))) as client:
        r = client.post("/complete", json={"points": [[0.1, 0.0, 0.0], [0.0, 0.1, 0.0]], "model": "pcn"})
        assert r.status_code == 500 and r.json()["error"]["code"] == "internal", r.text
        assert client.post("/complete", json={"points": [[0.1, 0.0, 0.0], [0.0, 0.1, 0.0]]}).status_code == 200


def test_cli_bad_settings_in_the_environment(tmp_path, capsys, monkeypatch):
    monkeypatch.setenv("PCS_PORT", "abc")
    _cli_fails(capsys, ["models", "--models-dir", str(MODELS)], 1, "PCS_PORT='abc'", "integer")
    monkeypatch.setenv("PCS_PORT", "70000")
    monkeypatch.setenv("PCS_THREADS", "0")
    _cli_fails(capsys, ["serve"], 1, "PCS_PORT='70000'", "PCS_THREADS='0'")


def test_cli_serve_bad_address(capsys, monkeypatch):
    import socket

    import uvicorn

    calls = []
    monkeypatch.setattr(uvicorn, "run", lambda app, **kw: calls.append({"app": app, **kw}))
    monkeypatch.setenv("PCS_MODEL_DIR", str(MODELS))
    for port in ("0", "-1", "70000", "abc"):
        _cli_fails(capsys, ["serve", f"--port={port}"], 2, "--port", "from 1 to 65535")
    _cli_fails(capsys, ["serve", "--host", ""], 2, "--host", "bind address")
    _cli_fails(capsys, ["serve", "--host", "999.1.1.1"], 1, "--host '999.1.1.1'", "not an address")
    monkeypatch.setenv("PCS_HOST", "999.1.1.1")  # named as where it came from (it said --host)
    _cli_fails(capsys, ["serve"], 1, "PCS_HOST '999.1.1.1'", "not an address")
    monkeypatch.delenv("PCS_HOST")
    with socket.socket() as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen()
        port = taken.getsockname()[1]
        _cli_fails(capsys, ["serve", "--port", str(port)], 1, f"127.0.0.1:{port}", "in use")
    assert calls == []  # each refused before uvicorn
    free = free_port()
    assert cli_main(["serve", "--port", str(free)]) == 0
    assert calls[-1]["port"] == free and calls[-1]["host"] == "127.0.0.1"
    records = []
    handler = logging.Handler()
    handler.emit = records.append
    logging.getLogger("service.runtime").addHandler(handler)
    try:
        with TestClient(calls[-1]["app"]) as client:  # the app itself, its models loaded before uvicorn was called
            assert client.get("/v2/health/ready").status_code == 200
            assert "s2unet" in {m["name"] for m in client.get("/v2/models").json()["models"]}
    finally:
        logging.getLogger("service.runtime").removeHandler(handler)
    loaded = [r for r in records if r.getMessage() == "models loaded"]
    assert len(loaded) == 1 and loaded[0].load_ms > 1.0  # the loading done before uvicorn, not 0.0
    monkeypatch.setenv("PCS_PORT", str(free))
    assert cli_main(["serve"]) == 0 and calls[-1]["port"] == free


# ------------------------------------------------------------------------------------ CLI: what it writes


@pytest.mark.parametrize("ext", [".ply", ".pcd", ".npy", ".xyz", ".txt"])
def test_cli_complete_writes_the_pipelines_points(tmp_path, car_scan, capsys, pipeline, ext):
    """The written cloud: the requested size, in the sensor frame around the box (its centre at negative x, given
    as `--box -15,...`), and read back it is exactly what the pipeline gave."""
    from model_core.data.formats import load_points

    pts, box = car_scan
    box = [-box[0], *box[1:]]
    pts = pts - np.float32([30.0, 0, 0])  # the same car, mirrored to x < 0 by a shift of its centre
    np.save(tmp_path / "scan.npy", pts)
    out = tmp_path / f"done{ext}"
    capsys.readouterr()
    assert cli_main(["complete", str(tmp_path / "scan.npy"), "-o", str(out), "--box", ",".join(map(str, box)),
                     "--num-points", "500", "--models-dir", str(MODELS), "--threads", "1"]) == 0
    report = json.loads(capsys.readouterr().out)
    assert report["num_points"] == 500 and report["frame"] == "sensor" and report["model"] == "s2unet"
    back = load_points(out).points
    b = Box3D(box[:3], box[3:6], box[6])
    expected = pipeline.complete(pts, box=b, num_points=500).points
    assert back.shape == (500, 3) and np.array_equal(back, expected)
    local = to_canonical(back, b) * box[3]  # metres in the box's axes
    assert (np.abs(local) <= 0.8 * np.array(box[3:6])).all()  # every point within 1.6x the box
    assert np.linalg.norm(back.mean(0) - np.array(box[:3])) < 0.5
    umask = __import__("os").umask(0)
    __import__("os").umask(umask)
    assert out.stat().st_mode & 0o777 == 0o666 & ~umask


def test_cli_box_as_numbers_json_or_json_file_is_the_same_box(tmp_path, car_scan, capsys):
    """`--box` takes seven numbers, the JSON object `/complete` takes, or a .json file of it: the same answer."""
    pts, box = car_scan
    np.save(tmp_path / "scan.npy", pts)
    as_json = json.dumps({"center": list(box[:3]), "size": list(box[3:6]), "yaw": box[6]})
    (tmp_path / "box.json").write_text(as_json)
    outs = []
    for k, given in enumerate((",".join(map(str, box)), as_json, str(tmp_path / "box.json"))):
        outs.append(tmp_path / f"done{k}.npy")
        assert cli_main(["complete", str(tmp_path / "scan.npy"), "-o", str(outs[-1]), "--box", given,
                         "--num-points", "300", "--models-dir", str(MODELS), "--threads", "1"]) == 0
        assert json.loads(capsys.readouterr().out)["frame"] == "sensor"
    first = np.load(outs[0])
    assert all(np.array_equal(np.load(o), first) for o in outs[1:])
    scan = str(tmp_path / "scan.npy")
    _cli_fails(capsys, ["complete", scan, "-o", str(tmp_path / "x.npy"), "--box", str(tmp_path / "none.json"),
                        "--models-dir", str(MODELS)], 1, "--box: cannot read", "none.json")
    _cli_fails(capsys, ["complete", scan, "-o", str(tmp_path / "x.npy"), "--box", '{"center": [1, 2, 3]}',
                        "--models-dir", str(MODELS)], 1, "box.size")
    (tmp_path / "bad.json").write_text("{oops")
    _cli_fails(capsys, ["complete", scan, "-o", str(tmp_path / "x.npy"), "--box", str(tmp_path / "bad.json"),
                        "--models-dir", str(MODELS)], 1, "box: not valid JSON")


def test_cli_subprocess_errors_are_one_line(tmp_path):
    """Through a real process (`python -m service.cli`): stderr is one line and stdout empty."""
    for argv, code in ([["complete", str(tmp_path / "missing.ply"), "-o", str(tmp_path / "o.ply")], 1],
                       [["serve", "--port", "0"], 2]):
        proc = subprocess.run([sys.executable, "-m", "service.cli", *argv], cwd=ROOT, capture_output=True,
                              text=True, timeout=60)
        assert proc.returncode == code and proc.stdout == "", proc
        assert len(proc.stderr.strip().splitlines()) == 1 and "Traceback" not in proc.stderr, proc.stderr


def test_the_cli_default_output_size_is_the_pipelines():
    # the CLI writes the number out (importing the pipeline would slow its --help); it must stay the same number
    from model_core.pipelines.completion import OUTPUT_POINTS
    from service.cli import parser

    assert parser().parse_args(["complete", "a.ply", "-o", "b.ply"]).num_points == OUTPUT_POINTS
