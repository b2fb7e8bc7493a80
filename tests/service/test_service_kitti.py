"""POST /complete/kitti: a synthetic KITTI frame written by the test, and a real one when present."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pytest

from model_core.data.kitti import kitti_frame_objects, read_kitti_calib, read_kitti_labels, read_velodyne_bin
from model_core.data.ply import read_ply
from model_core.geometry.boxes import Box3D, KittiCalib, box_to_kitti_label, points_in_box
from model_core.geometry.transforms import wrap_angle
from tests.service.test_service_errors import _error

ROOT = Path(__file__).resolve().parents[2]
REAL_DATA = Path(os.environ.get("PCS_REAL_DATA", ROOT.parent / "shared" / "real-data"))
KITTI = REAL_DATA / "kitti" / "object"
PLY = "application/x-ply"

CALIB = KittiCalib(R0_rect=np.eye(3), Tr_velo_to_cam=np.array([[0.0, -1.0, 0.0, 0.0], [0.0, 0.0, -1.0, -0.08],
                                                                 [1.0, 0.0, 0.0, -0.27]]))
OBJECTS = [  # type, box; the last car has no points in its box
    ("Car", Box3D(np.array([12.0, 3.0, -0.98]), np.array([4.0, 1.7, 1.5]), 0.3)),
    ("Pedestrian", Box3D(np.array([8.0, -1.0, -0.9]), np.array([0.6, 0.6, 1.7]), 0.0)),
    ("Van", Box3D(np.array([20.0, -4.0, -0.7]), np.array([5.0, 2.0, 2.1]), -0.2)),
    ("Car", Box3D(np.array([40.0, 10.0, -1.0]), np.array([4.2, 1.8, 1.5]), 1.0)),
]


def _calib_text(calib: KittiCalib) -> str:
    p = " ".join(["7.0e+02", "0", "6.0e+02", "0", "0", "7.0e+02", "1.8e+02", "0", "0", "0", "1", "0"])
    rows = [f"P{i}: {p}" for i in range(4)]
    rows.append("R0_rect: " + " ".join(f"{v:.12e}" for v in calib.R0_rect.ravel()))
    rows.append("Tr_velo_to_cam: " + " ".join(f"{v:.12e}" for v in calib.Tr_velo_to_cam.ravel()))
    rows.append("Tr_imu_to_velo: " + " ".join(["1", "0", "0", "0", "0", "1", "0", "0", "0", "0", "1", "0"]))
    return "\n".join(rows) + "\n"


def _label_text() -> str:
    lines = ["DontCare -1 -1 -10 500.0 180.0 520.0 200.0 -1 -1 -1 -1000 -1000 -1000 -10"]
    for kind, box in OBJECTS:
        lab = box_to_kitti_label(box, CALIB)
        h, w, l = lab.dims_hwl
        x, y, z = lab.location
        lines.append(f"{kind} 0.00 0 0.0 100.0 100.0 200.0 200.0 {h:.4f} {w:.4f} {l:.4f} {x:.4f} {y:.4f} {z:.4f} "
                     f"{lab.rotation_y:.6f}")
    return "\n".join(lines) + "\n"


def _velodyne(seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    parts = []
    for _, box in OBJECTS[:3]:
        local = rng.uniform(-0.45, 0.45, size=(200, 3)) * box.size  # inside the box, box frame
        parts.append(local @ box.rotation.T + box.center)
    ground = np.stack([rng.uniform(0, 60, 500), rng.uniform(-20, 20, 500), np.full(500, -1.73)], axis=1)
    parts.append(ground[np.abs(ground[:, 1]) > 12])  # keep the ground clear of the boxes
    xyz = np.concatenate(parts)
    return np.concatenate([xyz, rng.uniform(0, 1, (len(xyz), 1))], axis=1).astype(np.float32)  # (N, 4)


@pytest.fixture(scope="module")
def frame() -> dict[str, tuple[str, bytes]]:
    return {"velodyne": ("000000.bin", _velodyne().tobytes()), "label": ("000000.txt", _label_text().encode()),
            "calib": ("000000.txt", _calib_text(CALIB).encode())}


def test_synthetic_frame_labels_round_trip(frame):
    # The frame the test writes is what the readers see (guards the test itself).
    labels = read_kitti_labels(frame["label"][1])
    objects = kitti_frame_objects(read_velodyne_bin(frame["velodyne"][1]), labels, read_kitti_calib(frame["calib"][1]))
    assert [len(p) for _, _, p in objects] == [200, 0]
    np.testing.assert_allclose(objects[0][1].to_array(), OBJECTS[0][1].to_array(), atol=1e-3)


def test_cars_are_completed_in_the_velodyne_frame(client, frame):
    r = client.post("/complete/kitti", files=frame, params={"num_points": 128})
    assert r.status_code == 200, r.text
    body = r.json()
    assert body["frame"] == "velodyne" and body["model"]["name"] == "s2unet"
    objs = body["objects"]
    assert [o["type"] for o in objs] == ["Car", "Car"]
    assert [o["label_index"] for o in objs] == [1, 4]  # line numbers in label_2, DontCare included
    assert [o["id"] for o in objs] == [0, 1]
    first, empty = objs
    assert first["input_points"] == 200 and first["num_points"] == 128 and first["skipped"] is None
    pts = np.asarray(first["points"])
    box = OBJECTS[0][1]
    assert pts.shape == (128, 3) and np.linalg.norm(pts.mean(0) - box.center) < box.size[0]
    np.testing.assert_allclose(first["box"]["center"], box.center, atol=1e-3)
    assert empty["input_points"] == 0 and empty["points"] is None and "fewer than 1" in empty["skipped"]


@pytest.mark.parametrize("yaw", [3.0, -3.0, 0.3])
def test_a_car_facing_any_way_comes_back_in_its_box_with_its_heading(client, yaw):
    """The answer's yaw is the car's, in [-pi, pi) (KITTI's rotation_y makes -rotation_y - pi/2 fall below -pi for
    cars facing backwards), and its completed points lie in the car's box enlarged by 10%: a heading or axis error
    would rotate the car out of an elongated box."""
    box = Box3D(np.array([15.0, -2.0, -0.95]), np.array([4.2, 1.7, 1.5]), yaw)
    rng = np.random.default_rng(7)
    local = rng.uniform(-0.45, 0.45, size=(300, 3)) * box.size
    xyz = local @ box.rotation.T + box.center
    velodyne = np.concatenate([xyz, rng.uniform(0, 1, (300, 1))], axis=1).astype(np.float32)
    lab = box_to_kitti_label(box, CALIB)
    (h, w, l), (x, y, z) = lab.dims_hwl, lab.location
    label = (f"Car 0.00 0 0.0 100.0 100.0 200.0 200.0 {h:.4f} {w:.4f} {l:.4f} {x:.4f} {y:.4f} {z:.4f} "
             f"{wrap_angle(lab.rotation_y):.6f}\n")  # in [-pi, pi), as KITTI writes it
    files = {"velodyne": ("1.bin", velodyne.tobytes()), "label": ("1.txt", label.encode()),
             "calib": ("1.txt", _calib_text(CALIB).encode())}
    r = client.post("/complete/kitti", files=files, params={"num_points": 512})
    assert r.status_code == 200, r.text
    (car,) = r.json()["objects"]
    assert -np.pi <= car["box"]["yaw"] < np.pi
    assert abs(np.angle(np.exp(1j * (car["box"]["yaw"] - yaw)))) < 1e-3
    inside = points_in_box(np.asarray(car["points"]), box, scale=1.1)
    assert inside.mean() > 0.95, inside.mean()


@pytest.mark.parametrize(("center", "size", "message"), [
    ([40.0, 10.0, -1.0], [4.2, 0.005, 1.5], "box: expected a vehicle's size"),
    ([3.3e7, 10.0, -1.0], [4.2, 1.8, 1.5], "box: expected a centre within"),
])
def test_a_skipped_objects_box_is_checked_like_any_other(client, frame, center, size, message):
    """An object with no points in its box comes back skipped, with its box: that box must be one /complete would
    take (an impossible one was echoed with a 200)."""
    lab = box_to_kitti_label(Box3D(np.array(center), np.array(size), 1.0), CALIB)
    (h, w, l), (x, y, z) = lab.dims_hwl, lab.location
    label = (_label_text() + f"Car 0.00 0 0.0 100.0 100.0 200.0 200.0 {h:.4f} {w:.4f} {l:.4f} {x:.4f} {y:.4f} "
             f"{z:.4f} {lab.rotation_y:.6f}\n")
    r = client.post("/complete/kitti", files=dict(frame, label=("000000.txt", label.encode())))
    assert f"label: object 5 (Car): {message}" in _error(r, 422, "invalid_input")


def test_vans_on_request_and_ply_answer(client, frame):
    r = client.post("/complete/kitti", files=frame, params={"num_points": 64, "include_van": True},
                    headers={"Accept": PLY})
    assert r.status_code == 200, r.text
    assert r.headers["content-type"].startswith(PLY) and r.headers["x-objects"] == "2"
    cloud = read_ply(r.content)
    ids = cloud.extra["object_id"]
    assert cloud.points.shape == (128, 3) and sorted(set(ids.tolist())) == [0, 1]
    as_json = client.post("/complete/kitti", files=frame, params={"num_points": 64, "include_van": True}).json()
    assert [o["type"] for o in as_json["objects"]] == ["Car", "Van", "Car"]
    for obj in as_json["objects"][:2]:
        np.testing.assert_allclose(cloud.points[ids == obj["id"]], obj["points"], atol=1e-5)
        center = np.array(obj["box"]["center"])
        assert np.linalg.norm(cloud.points[ids == obj["id"]].mean(0) - center) < obj["box"]["size"][0]


def test_kitti_errors(client, frame):
    def error(status: int, code: str, **kw) -> str:
        return _error(client.post("/complete/kitti", **kw), status, code)

    # each needle names the file and the reason: the file's name alone would match any of its errors
    assert "velodyne: 17 bytes is not a whole number of float32" in error(
        400, "malformed_input", files=dict(frame, velodyne=("x.bin", b"\x00" * 17)))
    assert "label: line 1: expected 15 or 16 values, got 4" in error(
        400, "malformed_input", files=dict(frame, label=("x.txt", b"Car 1 2 3\n")))
    assert "calib: P0: expected 12 values, got 3" in error(
        400, "malformed_input", files=dict(frame, calib=("x.txt", b"P0: 1 2 3\n")))
    lines = _calib_text(KittiCalib(R0_rect=np.eye(3), Tr_velo_to_cam=np.eye(3, 4))).splitlines()
    singular = "\n".join("R0_rect: " + " ".join(["0"] * 9) if line.startswith("R0_rect") else line for line in lines)
    message = error(400, "malformed_input", files=dict(frame, calib=("calib.txt", singular.encode())))
    assert "calib" in message and "R0_rect" in message and "invertible" in message
    tiny = "\n".join(line.split(":")[0] + ": " + " ".join(f"{float(v) * 1e-300:.6e}" for v in line.split()[1:])
                     if line.startswith("Tr_velo_to_cam") else line for line in lines)
    message = error(400, "malformed_input", files=dict(frame, calib=("calib.txt", tiny.encode())))
    assert "Tr_velo_to_cam: expected a rotation" in message
    missing = {k: v for k, v in frame.items() if k != "calib"}
    assert "calib: expected a file part named 'calib'" in error(422, "invalid_input", files=missing)
    assert "'extra'" in error(422, "invalid_input", files=frame, data={"extra": "1"})
    assert "Maximum number of files is 3" in error(400, "malformed_input",
                                                   files=dict(frame, extra=("x.txt", b"")))  # a 4th file
    nan = np.full((4, 4), np.nan, np.float32).tobytes()
    assert "velodyne: 4 of 4 points have non-finite coordinates" in error(
        422, "invalid_input", files=dict(frame, velodyne=("x.bin", nan)))
    assert "model: expected a completion model" in error(422, "invalid_input", files=frame, params={"model": "nope"})
    error(406, "not_acceptable", files=frame, headers={"Accept": "application/x-npy"})
    error(415, "unsupported_media_type", content=b"{}", headers={"Content-Type": "application/json"})


def test_kitti_scan_over_the_point_limit_is_413(make_client, frame):
    with make_client(max_points=100) as c:
        r = c.post("/complete/kitti", files=frame)
        assert r.status_code == 413 and r.json()["error"]["code"] == "too_many_points"


def test_more_objects_than_a_request_may_complete_are_422(make_client, frame):
    car = _label_text().splitlines()[1]
    many = dict(frame, label=("x.txt", ("\n".join([car] * 5) + "\n").encode()))
    with make_client(max_batch_items=4) as c:
        r = c.post("/complete/kitti", files=many, params={"num_points": 16})
        assert r.status_code == 422 and "5 Car objects, at most 4" in r.json()["error"]["message"]
        for ends in (b"\n", b"\r", b"\x0c"):  # every line break read_kitti_labels splits on (\r alone was let through)
            r = c.post("/complete/kitti", files=dict(frame, label=("x.txt", (car.encode() + ends) * 2000)))
            assert r.status_code == 422 and "2000 lines" in r.json()["error"]["message"], ends
        assert c.post("/complete/kitti", files=frame, params={"num_points": 16}).status_code == 200  # 2 cars


@pytest.mark.realdata
@pytest.mark.skipif(not (KITTI / "velodyne").is_dir(), reason="no KITTI object data in ../shared/real-data")
def test_real_kitti_frame(client):
    for velo in sorted((KITTI / "velodyne").glob("*.bin")):
        label, calib = KITTI / "label_2" / f"{velo.stem}.txt", KITTI / "calib" / f"{velo.stem}.txt"
        if not (label.is_file() and calib.is_file()):
            continue
        cars = kitti_frame_objects(read_velodyne_bin(velo), read_kitti_labels(label), read_kitti_calib(calib))
        if any(len(p) >= 10 for _, _, p in cars):
            break
    else:
        pytest.skip("no KITTI frame with a Car of 10 points or more")
    files = {"velodyne": (velo.name, velo.read_bytes()), "label": (label.name, label.read_bytes()),
             "calib": (calib.name, calib.read_bytes())}
    r = client.post("/complete/kitti", files=files, params={"num_points": 256, "min_points": 10})
    assert r.status_code == 200, r.text
    objs = r.json()["objects"]
    n_cars = sum(ln.startswith("Car ") for ln in label.read_text().splitlines())
    assert len(objs) == n_cars and all(o["type"] == "Car" for o in objs)
    done = [o for o in objs if o["points"] is not None]
    assert done, "at least one car has 10 points"
    for o in done:
        pts, center, size = np.asarray(o["points"]), np.array(o["box"]["center"]), np.array(o["box"]["size"])
        assert pts.shape == (256, 3) and o["input_points"] >= 10
        assert np.linalg.norm(pts.mean(0) - center) < np.linalg.norm(size)


def test_a_label_the_pipeline_refuses_is_named_by_its_object(client, frame):
    lines = _label_text().splitlines()
    car = lines[1].split()
    for value, needle in (("400.0", "label: object 1 (Car): box: expected a vehicle's size"),
                          ("0.0", "label: object 1 (Car): dims_hwl: expected a positive number")):
        bad = lines[:1] + [" ".join(car[:10] + [value] + car[11:])] + lines[2:]  # the car's length
        r = client.post("/complete/kitti", files=dict(frame, label=("x.txt", ("\n".join(bad) + "\n").encode())),
                        params={"num_points": 16})
        # was "box: ..." and "dims_hwl: ...", naming neither the label file nor the object
        assert r.status_code == 422 and r.json()["error"]["message"].startswith(needle), (value, r.text)
