"""POST /complete and /complete/batch through the real app: every body format, every answer format, the box
given three ways, and the frames."""

from __future__ import annotations

import io
import json

import numpy as np
import pytest

from model_core.data.pcd import pcd_bytes
from model_core.data.ply import ply_bytes, read_ply
from model_core.geometry.boxes import Box3D
from model_core.geometry.frames import to_canonical
from model_core.geometry.metrics import fidelity

OCTET = "application/octet-stream"
NPY = "application/x-npy"
PLY = "application/x-ply"


def _box_json(box: list[float]) -> dict:
    return {"center": box[:3], "size": box[3:6], "yaw": box[6]}


def _npy(arr: np.ndarray) -> bytes:
    buf = io.BytesIO()
    np.save(buf, arr)
    return buf.getvalue()


def test_json_canonical_answer_shape(client):
    pts = np.random.default_rng(1).normal(scale=0.2, size=(40, 3))
    r = client.post("/complete", json={"points": pts.tolist(), "num_points": 256})
    assert r.status_code == 200, r.text
    body = r.json()
    assert body["frame"] == "canonical"
    assert body["num_points"] == 256 and np.asarray(body["points"]).shape == (256, 3)
    from model_core.pipelines.manifest import read_manifest
    from tests.service.conftest import MODELS

    shipped = read_manifest(MODELS)["models"]["s2unet"]["version"]
    assert body["model"] == {"name": "s2unet", "version": shipped}
    assert body["quality"]["input_points"] == 40
    # fidelity: mean squared distance from each input point to the answer (canonical frame, no box here)
    assert body["quality"]["fidelity"] == pytest.approx(fidelity(pts, np.asarray(body["points"])), rel=1e-4)
    assert set(body["timing_ms"]) == {"decode", "queue", "preprocess", "inference", "sampling", "fidelity",
                                      "postprocess", "total"}
    assert r.headers["content-type"].startswith("application/json")


def test_default_num_points_is_16384(client):
    r = client.post("/complete", json={"points": [[0.1, 0.0, 0.0], [0.0, 0.1, 0.0]]})
    assert r.status_code == 200 and r.json()["num_points"] == 16384


def test_pcn_model(client):
    r = client.post("/complete", json={"points": [[0.1, 0.0, 0.0], [0.0, 0.1, 0.0]], "model": "pcn",
                                       "num_points": 100})
    assert r.status_code == 200 and r.json()["model"]["name"] == "pcn"


def test_sensor_frame_answer_lies_at_the_box(client, car_scan):
    pts, box = car_scan
    r = client.post("/complete", json={"points": pts.tolist(), "box": _box_json(box), "num_points": 512})
    assert r.status_code == 200, r.text
    out = np.asarray(r.json()["points"])
    assert r.json()["frame"] == "sensor"
    # The answer is around the box (15 m away from the sensor), not around the sensor origin.
    assert np.linalg.norm(out.mean(axis=0) - np.array(box[:3])) < box[3]
    assert np.linalg.norm(out - np.array(box[:3]), axis=1).max() < 2 * np.linalg.norm(box[3:6])


@pytest.mark.parametrize("accept", [OCTET, NPY, PLY])
def test_binary_answers_match_json(client, car_scan, accept):
    pts, box = car_scan
    payload = {"points": pts.tolist(), "box": _box_json(box), "num_points": 300}
    ref = np.asarray(client.post("/complete", json=payload).json()["points"])
    r = client.post("/complete", json=payload, headers={"Accept": accept})
    assert r.status_code == 200, r.text
    assert r.headers["content-type"].startswith(accept)
    assert r.headers["x-num-points"] == "300" and r.headers["x-frame"] == "sensor"
    assert r.headers["x-model"] == "s2unet"
    timing = dict(item.split(";dur=") for item in r.headers["server-timing"].split(", "))
    assert {"decode", "queue", "inference", "sampling", "total"} <= set(timing)
    assert 0 < float(timing["inference"]) <= float(timing["total"])
    if accept == OCTET:
        out = np.frombuffer(r.content, dtype="<f4").reshape(-1, 3)
    elif accept == NPY:
        out = np.load(io.BytesIO(r.content), allow_pickle=False)
    else:
        out = read_ply(r.content).points
    assert out.shape == (300, 3)
    np.testing.assert_allclose(out, ref, atol=2e-6)
    # the fidelity is measured in the car's canonical frame, where the network works
    b = Box3D(box[:3], box[3:6], box[6])
    expected = fidelity(to_canonical(pts, b), to_canonical(out, b))
    assert float(r.headers["x-fidelity"]) == pytest.approx(expected, rel=1e-4)


@pytest.mark.parametrize("accept", ["*/*", "application/*", "text/html;q=0.9, application/json", ""])
def test_accept_wildcards_give_json(client, accept):
    r = client.post("/complete", json={"points": [[0.0, 0.1, 0.0]], "num_points": 8}, headers={"Accept": accept})
    assert r.status_code == 200 and r.headers["content-type"].startswith("application/json")


def test_accept_q_values_pick_the_preferred(client):
    r = client.post("/complete", json={"points": [[0.0, 0.1, 0.0]], "num_points": 8},
                    headers={"Accept": "application/json;q=0.5, application/x-npy;q=0.9"})
    assert r.headers["content-type"].startswith(NPY)


def _body_variants(pts: np.ndarray) -> dict[str, tuple[bytes, str]]:
    return {
        "octet": (pts.astype("<f4").tobytes(), OCTET),
        "npy": (_npy(pts), NPY),
        "npy-float64": (_npy(pts.astype(np.float64)), NPY),
        "ply-binary": (ply_bytes(pts), PLY),
        "ply-ascii": (ply_bytes(pts, binary=False), PLY),
    }


def test_every_body_format_gives_the_same_answer(client, car_scan):
    pts, box = car_scan
    query = {"box": ",".join(map(str, box)), "num_points": 200}
    ref = client.post("/complete", json={"points": pts.tolist(), "box": _box_json(box), "num_points": 200},
                      headers={"Accept": OCTET}).content
    for name, (body, kind) in _body_variants(pts).items():
        r = client.post("/complete", params=query, content=body, headers={"Content-Type": kind, "Accept": OCTET})
        assert r.status_code == 200, (name, r.text)
        assert r.headers["x-input-points"] == str(len(pts))
        np.testing.assert_allclose(np.frombuffer(r.content, "<f4"), np.frombuffer(ref, "<f4"), atol=1e-5,
                                   err_msg=name)


def _table(points: np.ndarray, sep: str) -> bytes:
    return "\n".join(sep.join(f"{v:.7f}" for v in row) for row in points).encode()


@pytest.mark.parametrize("filename,maker", [
    ("scan.ply", ply_bytes),
    ("scan.npy", _npy),
    ("scan.xyz", lambda p: _table(p, " ")),
    ("scan.txt", lambda p: _table(p, " ")),
    ("scan.csv", lambda p: _table(p, ",")),
    ("scan.pcd", pcd_bytes),
    # KITTI velodyne: float32 x y z reflectance; the 4th column must be dropped, not read as the next point's x
    ("scan.bin", lambda p: np.c_[p, np.full(len(p), 0.5)].astype("<f4").tobytes()),
    # nuScenes: float32 x y z intensity ring
    ("scan.pcd.bin", lambda p: np.c_[p, np.full(len(p), 7.0), np.zeros(len(p))].astype("<f4").tobytes()),
])
def test_multipart_file_formats(client, car_scan, filename, maker):
    pts, box = car_scan
    ref = client.post("/complete", json={"points": pts.tolist(), "box": _box_json(box), "num_points": 128},
                      headers={"Accept": OCTET}).content
    r = client.post("/complete", files={"file": (filename, maker(pts), "application/octet-stream")},
                    data={"box": json.dumps(_box_json(box))}, params={"num_points": 128},
                    headers={"Accept": OCTET})
    assert r.status_code == 200, r.text
    np.testing.assert_allclose(np.frombuffer(r.content, "<f4"), np.frombuffer(ref, "<f4"), atol=1e-4)


def test_box_in_json_multipart_and_query_give_the_same_answer(client, car_scan):
    pts, box = car_scan
    answers = [
        client.post("/complete", json={"points": pts.tolist(), "box": _box_json(box), "num_points": 256}),
        client.post("/complete", files={"file": ("scan.ply", ply_bytes(pts))},
                    data={"box": json.dumps(_box_json(box))}, params={"num_points": 256}),
        client.post("/complete", files={"file": ("scan.ply", ply_bytes(pts))},
                    params={"box": ",".join(map(str, box)), "num_points": 256}),
        # a box file saved with a UTF-8 byte-order mark (Windows editors): read as the JSON body's would be
        client.post("/complete", files={"file": ("scan.ply", ply_bytes(pts))},
                    data={"box": "\ufeff" + json.dumps(_box_json(box))}, params={"num_points": 256}),
        client.post("/complete", content=ply_bytes(pts), headers={"Content-Type": PLY},
                    params={"box": ",".join(map(str, box)), "num_points": 256}),
    ]
    for r in answers:
        assert r.status_code == 200, r.text
        assert r.json()["frame"] == "sensor"
    ref = np.asarray(answers[0].json()["points"])
    for r in answers[1:]:
        np.testing.assert_allclose(np.asarray(r.json()["points"]), ref, atol=1e-5)


def test_query_model_and_num_points_for_binary_bodies(client):
    pts = np.random.default_rng(2).normal(scale=0.2, size=(30, 3)).astype("<f4")
    r = client.post("/complete", content=pts.tobytes(), params={"model": "pcn", "num_points": 64},
                    headers={"Content-Type": OCTET, "Accept": NPY})
    assert r.status_code == 200, r.text
    assert r.headers["x-model"] == "pcn" and r.headers["x-frame"] == "canonical"
    assert np.load(io.BytesIO(r.content)).shape == (64, 3)


def test_large_input_is_capped_but_counted(client):
    pts = np.random.default_rng(3).normal(scale=0.2, size=(10_000, 3)).astype("<f4")
    r = client.post("/complete", content=pts.tobytes(), params={"num_points": 64},
                    headers={"Content-Type": OCTET})
    assert r.status_code == 200 and r.json()["quality"]["input_points"] == 10_000


def test_batch_in_order(client, car_scan):
    pts, box = car_scan
    items = [{"points": pts.tolist(), "box": _box_json(box), "num_points": 64},
             {"points": [[0.1, 0.0, 0.0], [0.0, 0.1, 0.0]], "num_points": 32, "model": "pcn"}]
    r = client.post("/complete/batch", json={"items": items})
    assert r.status_code == 200, r.text
    out = r.json()["items"]
    assert [o["num_points"] for o in out] == [64, 32]
    assert [o["frame"] for o in out] == ["sensor", "canonical"]
    assert [o["model"]["name"] for o in out] == ["s2unet", "pcn"]
    single = client.post("/complete", json=items[0]).json()
    np.testing.assert_allclose(out[0]["points"], single["points"], atol=1e-6)


def test_batch_errors_name_the_item(client):
    r = client.post("/complete/batch", json={"items": [{"points": [[0, 0, 0]]}, {"points": [[0, 0]]}]})
    assert r.status_code == 422 and "items.1.points" in r.json()["error"]["message"]
    assert client.post("/complete/batch", json={"items": []}).status_code == 422
    ok = {"points": [[0.1, 0.0, 0.0]], "num_points": 8}
    far_box = {"center": [20_000.0, 0.0, 0.0], "size": [4.0, 1.8, 1.5], "yaw": 0.0}
    for bad, needle in (({"model": "pcm"}, "items.2.model: expected a completion model"),
                        ({"num_points": 99_999}, "items.2.num_points: expected an integer in [1, "),
                        ({"box": far_box}, "items.2.box: expected a centre within"),
                        ({"points": [[50.0, 0.0, 0.0]]}, "items.2.points: expected points in the canonical")):
        r = client.post("/complete/batch", json={"items": [ok, ok, {**ok, **bad}]})
        # the options, the box and the points' range were named without their item (and found only after
        # the items before them had run)
        assert r.status_code == 422 and needle in r.json()["error"]["message"], (bad, r.text)
    assert client.post("/complete/batch", json={"items": [{"points": [[0, 0, 0]]}]},
                       headers={"Accept": NPY}).status_code == 406
    assert client.post("/complete/batch", content=b"\x00" * 12,
                       headers={"Content-Type": OCTET}).status_code == 415
