"""``POST /reconstruct-scene`` through the real app and the shipped scene models: every body format, every answer
format, the bounds on the options and the error shape for bad input."""

from __future__ import annotations

import io
import json
import struct

import numpy as np
import pytest
import trimesh

from model_core.data.ply import ply_bytes
from model_core.pipelines.scene_objects import to_unit_box
from service import scene_io
from tests.service.test_service_errors import _error

GLB = "model/gltf-binary"


@pytest.fixture(scope="module")
def room() -> np.ndarray:
    """A scanned synthetic room (the data engine's scanner), 20,000 points (N, 6) xyz rgb."""
    from model_core.data.scenes import SceneDataConfig, generate_scene

    scan, _ = generate_scene(987_654, SceneDataConfig(max_points=20_000, n_poses=3))
    return scan.vert.astype(np.float32)


def _post(client, room, accept="application/json", **options):
    body = {"points": np.round(room, 4).tolist(), "mesh_resolution": 16, "score_threshold": 0.05, **options}
    return client.post("/reconstruct-scene", json=body, headers={"Accept": accept})


@pytest.fixture(scope="module")
def reference(client, room) -> dict[str, dict]:
    """The JSON answers for the room with its colours ("rgb") and without ("xyz"), computed once (~4 s each)."""
    out = {}
    for name, pts in (("rgb", room), ("xyz", room[:, :3])):
        r = _post(client, pts)
        assert r.status_code == 200, r.text
        out[name] = r.json()
    return out


def _boxes(answer: dict) -> list[dict]:
    return [o["box"] for o in answer["objects"]]


def test_json_answer_has_labelled_boxes_and_meshes_inside_them(reference, room):
    out = reference["rgb"]
    assert out["num_points"] == len(room) and out["detector_points"] <= len(room)
    assert set(out["model"]) == {"scene-detector", "scene-encoder", "scene-decoder"}
    assert {"detect", "encode", "mesh", "total", "decode", "queue"} <= set(out["timing_ms"])
    assert 1 <= len(out["objects"]) <= 64
    labels = {"table", "chair", "bookshelf", "sofa", "trash_bin", "cabinet", "display", "bathtub"}
    for obj in out["objects"]:
        assert obj["label"] in labels and 0.05 < obj["score"] <= 1.0
        box = np.array([*obj["box"]["center"], *obj["box"]["size"], obj["box"]["heading"]])
        assert (box[3:6] > 0).all() and -np.pi <= box[6] <= np.pi
        v, f = np.asarray(obj["mesh"]["vertices"]), np.asarray(obj["mesh"]["faces"])
        assert v.shape[1] == 3 and f.shape[1] == 3 and f.max() < len(v)
        if obj["mesh_source"] != "box":
            assert np.abs(to_unit_box(v, box)).max() <= 0.55 + 1e-4
    scores = [o["score"] for o in out["objects"]]
    assert scores == sorted(scores, reverse=True)


def test_options_bound_the_answer(client, room, reference):
    assert len(reference["rgb"]["objects"]) > 2
    top = _post(client, room, max_objects=2).json()
    assert _boxes(top) == _boxes(reference["rgb"])[:2]  # the two best of the unbounded answer
    none = _post(client, room, score_threshold=1.0).json()
    assert none["objects"] == []


def test_same_scan_same_answer(client, room, reference):
    assert _boxes(_post(client, room).json()) == _boxes(reference["rgb"])


def test_colour_columns_are_accepted_and_ignored(reference):
    assert _boxes(reference["rgb"]) == _boxes(reference["xyz"])


def test_glb_answer_has_one_named_node_per_object_as_in_the_json_answer(client, room, reference):
    r = _post(client, room, accept=GLB)
    assert r.status_code == 200 and r.headers["content-type"] == GLB
    body = r.content
    assert body[:4] == b"glTF"
    n = struct.unpack("<I", body[12:16])[0]
    gltf = json.loads(body[20 : 20 + n])
    nodes = [nd for nd in gltf["nodes"] if "mesh" in nd]
    objects = reference["rgb"]["objects"]  # the same request answered in JSON
    assert len(nodes) == int(r.headers["X-Num-Objects"]) == len(objects) >= 1
    for i, (nd, obj) in enumerate(zip(nodes, objects, strict=True)):
        assert nd["name"] == f"{obj['label']}_{i}"
        assert nd["extras"] == {k: obj[k] for k in ("label", "score", "box", "mesh_source")}
    scene = trimesh.load(io.BytesIO(body), file_type="glb")
    assert len(scene.geometry) == len(nodes)
    for nd, obj in zip(nodes, objects, strict=True):
        np.testing.assert_allclose(scene.geometry[nd["name"]].bounds,
                                   [np.min(obj["mesh"]["vertices"], 0), np.max(obj["mesh"]["vertices"], 0)],
                                   atol=1e-4)


def test_ply_answer_carries_object_ids_and_labels_as_in_the_json_answer(client, room, reference):
    from plyfile import PlyData

    r = _post(client, room, accept="application/x-ply")
    assert r.status_code == 200
    ply = PlyData.read(io.BytesIO(r.content))
    v = ply["vertex"]
    objects = reference["rgb"]["objects"]  # the same request answered in JSON
    assert int(r.headers["X-Num-Objects"]) == len(objects) >= 1
    assert set(np.unique(v["object_id"])) == set(range(len(objects)))
    (comment,) = [c for c in ply.comments if c.startswith("labels: ")]
    names = dict(item.split("=") for item in comment.removeprefix("labels: ").split())
    assert names["0"] == "table" and len(names) == 8
    for i, obj in enumerate(objects):
        rows = v["object_id"] == i
        assert set(v["label"][rows].tolist()) == {int(k) for k, c in names.items() if c == obj["label"]}
        assert rows.sum() == len(obj["mesh"]["vertices"])
    assert len(ply["face"]) == sum(len(o["mesh"]["faces"]) for o in objects)


@pytest.mark.parametrize("kind", ["octet", "npy", "ply", "multipart"])
def test_binary_bodies_match_json(client, room, reference, kind):
    xyz = np.round(room[:, :3], 4).astype(np.float32)  # what _post sends for reference["xyz"]
    ref = reference["xyz"]
    params = {"mesh_resolution": 16, "score_threshold": 0.05}
    if kind == "octet":
        r = client.post("/reconstruct-scene", params=params, content=xyz.tobytes(),
                        headers={"Content-Type": "application/octet-stream"})
    elif kind == "npy":
        buf = io.BytesIO()
        np.save(buf, xyz)
        r = client.post("/reconstruct-scene", params=params, content=buf.getvalue(),
                        headers={"Content-Type": "application/x-npy"})
    elif kind == "ply":
        r = client.post("/reconstruct-scene", params=params, content=ply_bytes(xyz),
                        headers={"Content-Type": "application/x-ply"})
    else:
        r = client.post("/reconstruct-scene", params=params, files={"file": ("room.ply", ply_bytes(xyz))})
    assert r.status_code == 200, r.text
    assert [o["box"] for o in r.json()["objects"]] == [o["box"] for o in ref["objects"]]


@pytest.mark.parametrize("as_file", [False, True])
def test_npy_scene_with_colour_columns_is_read_like_the_json_body(client, room, reference, as_file):
    """(N, 6) x y z r g b is a scene body in .npy as in JSON (colours ignored); /complete's .npy stays (N, 3)."""
    rows = np.concatenate([np.round(room[:, :3], 4), room[:, 3:]], axis=1).astype(np.float32)
    buf = io.BytesIO()
    np.save(buf, rows)
    params = {"mesh_resolution": 16, "score_threshold": 0.05}
    if as_file:
        r = client.post("/reconstruct-scene", params=params, files={"file": ("room.npy", buf.getvalue())})
    else:
        r = client.post("/reconstruct-scene", params=params, content=buf.getvalue(),
                        headers={"Content-Type": "application/x-npy"})
    assert r.status_code == 200, r.text
    assert [o["box"] for o in r.json()["objects"]] == [o["box"] for o in reference["xyz"]["objects"]]
    buf = io.BytesIO()
    np.save(buf, rows[:5, :4])
    r = client.post("/reconstruct-scene", content=buf.getvalue(), headers={"Content-Type": "application/x-npy"})
    assert "(N, 3) or (N, 6) array, got shape (5, 4)" in _error(r, 422, "invalid_input")
    buf = io.BytesIO()
    np.save(buf, rows[:5])
    r = client.post("/complete", content=buf.getvalue(), headers={"Content-Type": "application/x-npy"})
    assert "expected an (N, 3) array, got shape (5, 6)" in _error(r, 422, "invalid_input")


@pytest.mark.parametrize(
    ("body", "status", "needle"),
    [
        ({"points": [[0, 0, 0, 1]]}, 422, "(N, 3) x y z or (N, 6)"),
        ({"points": [[0.1, 0.2, 0.0], [0.5, 0.1, 0.4, 200, 180, 150]]}, 422, "row 0 has 3 values, row 1 has 6"),
        ({"points": []}, 422, "at least one point"),
        ({}, 422, "points: field required"),
        # each needle names the field and the reason: the field's name alone would match any of its errors
        ({"points": [[0, 0, 0]], "mesh_resolution": 65}, 422, "mesh_resolution: Input should be less than or equal"),
        ({"points": [[0, 0, 0]], "mesh_resolution": 4}, 422, "mesh_resolution: Input should be greater than or equal"),
        ({"points": [[0, 0, 0]], "max_objects": 100000}, 422, "max_objects: Input should be less than or equal to 128"),
        ({"points": [[0, 0, 0]], "score_threshold": -1}, 422, "score_threshold: Input should be greater than or equal"),
        ({"points": [[0, 0, 0]], "max_objects": True}, 422, "max_objects: Value error, expected a JSON number"),
        ({"points": [[0, 0, 0]], "score_threshold": "0.5"}, 422, "score_threshold: Value error, expected a JSON"),
        ({"points": [[0, 0, 0]], "colour": True}, 422, "colour: Extra inputs are not permitted"),
        ({"points": [["x", 0, 0]]}, 422, "numbers"),
        ({"points": [[1e30, 0, 0], [0, 0, 0]]}, 422, "room-scale coordinates"),
        ([1, 2, 3], 422, "JSON object"),
    ],
)
def test_bad_json_bodies(client, body, status, needle):
    assert needle in _error(client.post("/reconstruct-scene", json=body), status, "invalid_input")


def test_nan_and_malformed(client):
    r = client.post("/reconstruct-scene", content=b'{"points": [[0, 0, NaN]]}',
                    headers={"Content-Type": "application/json"})
    assert "NaN" in _error(r, 422, "invalid_input")
    r = client.post("/reconstruct-scene", content=b'{"points": [[0, 0, 0]], "score_threshold": NaN}',
                    headers={"Content-Type": "application/json"})
    assert "score_threshold: Input should be a finite number" in _error(r, 422, "invalid_input")  # was "<= 1"
    r = client.post("/reconstruct-scene", content=b'{"points": [[0, 0', headers={"Content-Type": "application/json"})
    assert "JSON" in _error(r, 400, "malformed_input")
    r = client.post("/reconstruct-scene", content=b"\0" * 13, headers={"Content-Type": "application/octet-stream"})
    assert "12" in _error(r, 400, "malformed_input")  # float32 x 3 a point
    deep = b'{"points": ' + b"[" * 100_000 + b"]" * 100_000 + b"}"
    r = client.post("/reconstruct-scene", content=deep, headers={"Content-Type": "application/json"})
    assert "nested too deeply" in _error(r, 400, "malformed_input")


def test_query_options_with_json_and_bad_query(client):
    r = client.post("/reconstruct-scene?mesh_resolution=16", json={"points": [[0, 0, 0]]})
    assert "query string" in _error(r, 422, "invalid_input")
    r = client.post("/reconstruct-scene?mesh_resolution=100", content=np.zeros((4, 3), np.float32).tobytes(),
                    headers={"Content-Type": "application/octet-stream"})
    assert "mesh_resolution" in _error(r, 422, "invalid_input")


def test_not_acceptable_and_unsupported(client):
    r = client.post("/reconstruct-scene", json={"points": [[0, 0, 0]]}, headers={"Accept": "image/png"})
    assert "model/gltf-binary" in _error(r, 406, "not_acceptable")
    r = client.post("/reconstruct-scene", content=b"x", headers={"Content-Type": "text/csv"})
    assert "text/csv" in _error(r, 415, "unsupported_media_type")


def test_too_many_points_is_413(make_client):
    with make_client(max_scene_points=100) as c:
        r = c.post("/reconstruct-scene", json={"points": np.zeros((101, 3)).tolist()})
        assert "at most 100" in _error(r, 413, "too_many_points")
        r = c.post("/reconstruct-scene", content=np.zeros((101, 3), np.float32).tobytes(),
                   headers={"Content-Type": "application/octet-stream"})
        assert "at most 100" in _error(r, 413, "too_many_points")
        flat = b'{"points": [[' + b",".join([b"0.5"] * 700) + b"]]}"  # more numbers than 100 xyz+rgb points have
        r = c.post("/reconstruct-scene", content=flat, headers={"Content-Type": "application/json"})
        assert "comma-separated" in _error(r, 413, "too_many_points")
        rgb = np.random.default_rng(0).uniform(0, 1, size=(100, 6)).round(3)  # the most points, with colours
        r = c.post("/reconstruct-scene", json={"points": rgb.tolist(), "score_threshold": 0.5, "max_objects": 4})
        assert r.status_code == 200, r.text


def test_scene_models_are_listed(client):
    names = {m["name"]: m for m in client.get("/v2/models").json()["models"]}
    assert {"votenet", "shape-encoder", "shape-decoder"} <= set(names)
    assert names["votenet"]["task"] == "scene-detector"


@pytest.mark.parametrize("accept", ["application/json", GLB, "application/x-ply"])
def test_no_object_is_a_valid_empty_answer(client, room, accept):
    """A score threshold nothing passes gives an empty but well-formed answer in every format, not an error."""
    from plyfile import PlyData

    r = _post(client, room, accept=accept, score_threshold=1.0)
    assert r.status_code == 200, r.text
    assert r.headers["X-Num-Objects"] == "0"
    if accept == GLB:
        assert len(trimesh.load(io.BytesIO(r.content), file_type="glb").geometry) == 0
        magic, version, length, chunk, kind = struct.unpack_from("<4sIII4s", r.content)
        doc = json.loads(r.content[20:20 + chunk])
        assert (magic, version, length, kind) == (b"glTF", 2, len(r.content), b"JSON")
        # glTF 2.0's schema: an array present holds at least one item (the scene had "nodes": [])
        assert all(v != [] for scene in doc["scenes"] for v in scene.values()) and doc["asset"]["version"] == "2.0"
    elif accept == "application/x-ply":
        assert len(PlyData.read(io.BytesIO(r.content))["vertex"]) == 0
    else:
        assert r.json()["objects"] == []


def test_timed_out_scene_stops_between_objects_and_frees_its_slot(make_client, room):
    # 128 objects at 64^3 take about a minute on 2 cores; the 0.5 s deadline must end the work, not only the wait.
    import time

    with make_client(request_timeout_s=0.5, max_concurrency=1, queue_size=0) as c:
        body = {"points": np.round(room[:, :3], 4).tolist(), "mesh_resolution": 64, "score_threshold": 0.0,
                "max_objects": 128}
        r = c.post("/reconstruct-scene", json=body)
        assert r.status_code == 504 and r.json()["error"]["code"] == "timeout", r.text
        queue = c.app.state.runtime.queue
        end = time.monotonic() + 10
        while queue.admitted and time.monotonic() < end:
            time.sleep(0.05)
        assert queue.admitted == 0 and queue.running == 0
        queue.timeout_s = 30.0  # the slot is free: the next request must get it, not race the 0.5 s limit
        assert c.post("/complete", json={"points": [[0.1, 0.0, 0.0]], "num_points": 8}).status_code == 200


def _result_of(meshes: list[trimesh.Trimesh], labels: list[int]):
    from model_core.pipelines.scene import SceneObject, SceneResult

    box = np.array([0.0, 0.0, 0.5, 1.0, 1.0, 1.0, 0.0])
    objects = [SceneObject(f"class{k}", k, 0.9, 0.95, box, m, "encoder") for m, k in zip(meshes, labels, strict=True)]
    return SceneResult(objects, 100, 100, {"scene-detector": "votenet:1"})


def test_ply_answer_round_trips_exactly():
    """Vertices, faces (offset per object), object ids and labels read back as written, by plyfile and trimesh."""
    from plyfile import PlyData

    rng = np.random.default_rng(0)
    meshes = [trimesh.creation.icosphere(subdivisions=s) for s in (1, 2, 0)]
    for m in meshes:
        m.vertices = m.vertices * rng.uniform(0.2, 2.0) + rng.uniform(-3, 3, 3)
    body = scene_io.scene_ply(_result_of(meshes, [3, 0, 7]), [f"c{k}" for k in range(8)])
    ply = PlyData.read(io.BytesIO(body))
    v, f = ply["vertex"], np.stack(ply["face"]["vertex_indices"])
    offsets = np.cumsum([0] + [len(m.vertices) for m in meshes])
    np.testing.assert_array_equal(np.stack([v["x"], v["y"], v["z"]], 1),
                                  np.concatenate([m.vertices for m in meshes]).astype(np.float32))
    np.testing.assert_array_equal(f, np.concatenate([m.faces + o for m, o in zip(meshes, offsets, strict=False)]))
    np.testing.assert_array_equal(v["object_id"], np.repeat([0, 1, 2], np.diff(offsets)))
    np.testing.assert_array_equal(v["label"], np.repeat([3, 0, 7], np.diff(offsets)))
    assert ply.comments == ["labels: " + " ".join(f"{k}=c{k}" for k in range(8))]
    back = trimesh.load(io.BytesIO(body), file_type="ply", process=False)
    assert back.faces.shape == (sum(len(m.faces) for m in meshes), 3) and abs(back.volume - sum(
        m.volume for m in meshes)) < 1e-3


def test_ply_answer_is_written_without_per_face_python_objects():
    """The PLY of a large answer costs about its own size in memory. It was written through a Python list per face
    and plyfile's row-by-row list writer: ~30 s and ~1.3 GB for the largest answer (128 objects at 64^3), after
    the request's queue slot and deadline were over."""
    import tracemalloc

    meshes = [trimesh.creation.icosphere(subdivisions=5) for _ in range(10)]  # 204,800 faces in all
    result = _result_of(meshes, [1] * 10)
    tracemalloc.start()
    try:
        body = scene_io.scene_ply(result, ["a"] * 8)
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    assert peak < 2.5 * len(body), (peak, len(body))  # the rows and the answer; it was > 6x


@pytest.mark.parametrize("heading", [-np.pi, -np.pi + 3e-7, np.pi - 3e-7, np.pi, 0.25, -2.0])
def test_answered_heading_stays_in_minus_pi_to_pi_after_rounding(heading):
    """The decoder's headings lie in [-pi, pi] (pi itself by float rounding of the wrap); the JSON and the GLB
    extras give them to 6 decimals, in [-pi, pi) and within 1e-6 of the same angle. round(-pi, 6) = -3.141593
    was answered, below -pi."""
    box = np.array([1.0, 2.0, 0.5, 0.8, 0.6, 0.9, heading])
    import dataclasses

    result = _result_of([trimesh.creation.box()], [1])
    result.objects[0] = dataclasses.replace(result.objects[0], box=box)
    glb = scene_io.scene_glb(result)
    n = struct.unpack_from("<I", glb, 12)[0]
    extras = [nd["extras"] for nd in json.loads(glb[20 : 20 + n])["nodes"] if "mesh" in nd]
    for got in (scene_io.scene_json(result)["objects"][0]["box"]["heading"], extras[0]["box"]["heading"]):
        assert -np.pi <= got < np.pi
        assert abs(np.angle(np.exp(1j * (got - heading)))) <= 1e-6


def test_a_scan_wider_than_an_indoor_scene_is_refused_before_the_detector(client):
    """The detector's float32 ball queries lose their radii's precision far from the scan's mean: a room with 3
    points near the far corner of the coordinate range made onnxruntime index past the scan (a 500), and two rooms
    1.4 km apart gave 15 m "tables". A scan wider than SCENE_EXTENT_M along any axis is a 422 naming its extent
    and axis, as is a room in millimetres; one just inside the limit is answered."""
    from model_core.pipelines.scene import SCENE_EXTENT_M

    rng = np.random.default_rng(0)
    room = rng.uniform([0, 0, 0], [6, 5, 2.5], size=(3000, 3))
    corner = np.concatenate([room, np.full((3, 3), 9999.0) - [0, 10, 10]])  # the probe's points, widest along x
    message = _error(client.post("/reconstruct-scene", json={"points": corner.tolist()}), 422, "invalid_input")
    assert "spans 9999 m along x" in message and f"at most {SCENE_EXTENT_M:g} m" in message, message
    millimetres = room * 1000
    message = _error(client.post("/reconstruct-scene", json={"points": millimetres.tolist()}), 422, "invalid_input")
    assert "along x" in message and "millimetres" in message, message
    wide = np.concatenate([room, room + [SCENE_EXTENT_M - 6.5, 0, 0]])  # 99.5 m along x
    assert client.post("/reconstruct-scene", json={"points": wide.tolist()}).status_code == 200
