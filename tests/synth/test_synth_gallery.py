"""The docs gallery command: pictures are written, and the points-vs-range plot works without real data."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from model_core.synth.__main__ import RANGE_EDGES, _zbuffer, gallery, lidar_examples, points_vs_range


def test_points_vs_range_without_real_data(tmp_path):
    rows = points_vs_range(tmp_path / "pvr.png", n_cars=6, seed=1, real_index=tmp_path / "absent.json")
    assert (tmp_path / "pvr.png").stat().st_size > 10_000
    assert len(rows) == len(RANGE_EDGES) - 1
    assert sum(r[2] for r in rows) == 6 and all(r[4] == 0 for r in rows)


def test_lidar_examples_png(tmp_path):
    assert lidar_examples(tmp_path / "lidar.png").stat().st_size > 10_000


def test_zbuffer_keeps_the_nearest_sample():
    rot = np.eye(3)  # looking down -z: larger z is nearer
    pts = np.array([[0.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
    img = _zbuffer(pts, np.array([0.1, 0.9]), rot, (1.0, 1.0), px=4.0)
    assert img.shape == (8, 8) and np.nanmax(img) == 0.9 and np.nanmin(img) == 0.9


def test_gallery_rejects_bad_count(tmp_path):
    with pytest.raises(ValueError, match="sim_cars: expected an int >= 1"):
        gallery(tmp_path, sim_cars=0)


def test_gallery_checks_the_seed_before_drawing(tmp_path):
    """A negative seed used to fail inside make_vehicle after the output folder was made."""
    out = tmp_path / "img"
    with pytest.raises(ValueError, match="seed: expected an int >= 0"):
        gallery(out, sim_cars=1, seed=-1)
    assert not out.exists()


def test_gallery_command_gives_a_one_line_error(tmp_path, capsys):
    from model_core.synth.__main__ import main

    out = tmp_path / "img"
    with pytest.raises(SystemExit) as e:
        main(["gallery", "--out", str(out), "--seed", "-1"])
    assert e.value.code == 2 and "error: --seed: expected an int >= 0, got -1" in capsys.readouterr().err
    assert not out.exists()


def test_examples_are_valid_requests(tmp_path):
    """The example files read back as what their docstring says: a sparse crop inside its box (sensor frame), the
    same points in the JSON request, a coloured room whose labels are scene classes with boxes inside the room."""
    import json

    from model_core.data.ply import read_ply
    from model_core.geometry.boxes import Box3D, points_in_box
    from model_core.synth.__main__ import EXAMPLE_CAR_POINTS, examples
    from model_core.synth.furniture import CLASSES

    written = examples(tmp_path / "ex", seed=3)
    car = read_ply(written["car_scan.ply"])
    lo, hi = EXAMPLE_CAR_POINTS
    assert lo <= len(car.points) < hi and car.colors is None
    box_json = json.loads(written["car_box.json"].read_text())
    box = Box3D(center=np.array(box_json["center"]), size=np.array(box_json["size"]), yaw=box_json["yaw"])
    assert 8.0 <= np.linalg.norm(box.center[:2]) <= 30.0  # sensor frame: the car stands 8-30 m away
    assert points_in_box(car.points, box, scale=1.1).mean() > 0.99  # a crop of the car (noise aside)
    request = json.loads(written["car_request.json"].read_text())
    assert request["box"] == box_json
    np.testing.assert_allclose(np.array(request["points"]), car.points, atol=1e-4)
    room = read_ply(written["room.ply"])
    assert room.colors is not None and room.colors.shape == room.points.shape and len(room.points) > 10_000
    objects = json.loads(written["room_labels.json"].read_text())["objects"]
    assert objects and {o["label"] for o in objects} <= set(CLASSES)
    centers = np.array([o["center"] for o in objects])
    lo_xyz, hi_xyz = room.points.min(axis=0), room.points.max(axis=0)
    assert np.all(centers >= lo_xyz) and np.all(centers <= hi_xyz)
    assert np.all(centers[:, 2] > 0)  # z up, floor at 0


def test_examples_are_deterministic_and_check_their_seed(tmp_path):
    from model_core.synth.__main__ import example_car, main

    a, box_a = example_car(5)
    b, box_b = example_car(5)
    np.testing.assert_array_equal(a, b)
    assert box_a == box_b and not np.array_equal(example_car(6)[0][:10], a[:10])
    with pytest.raises(SystemExit) as e:
        main(["examples", "--out", str(tmp_path / "ex"), "--seed", "-2"])
    assert e.value.code == 2
    assert not (tmp_path / "ex").exists()


def test_examples_need_only_the_core_and_open3d(tmp_path):
    """`make examples` installs the `scan` extra (open3d) beside make serve's environment: the command must run with
    torch, onnx and matplotlib (the `train` extra's others) unimportable, and without open3d it names the fix in one
    line instead of a traceback."""
    import subprocess
    import sys

    root = Path(__file__).resolve().parents[2]
    code = ("import sys\n"
            "for m in {blocked}: sys.modules[m] = None  # import m now raises ModuleNotFoundError\n"
            "from model_core.synth.__main__ import main\n"
            "main(['examples', '--out', {out!r}])\n")

    def run(blocked: list[str], out: Path) -> subprocess.CompletedProcess:
        return subprocess.run([sys.executable, "-c", code.format(blocked=blocked, out=str(out))], cwd=root,
                              capture_output=True, text=True, timeout=300)

    ok = run(["torch", "onnx", "matplotlib"], tmp_path / "ok")
    assert ok.returncode == 0, ok.stderr[-2000:]
    assert sorted(p.name for p in (tmp_path / "ok").iterdir()) == ["car_box.json", "car_request.json",
                                                                    "car_scan.ply", "room.ply", "room_labels.json"]
    missing = run(["torch", "onnx", "matplotlib", "open3d"], tmp_path / "no")
    assert missing.returncode == 1
    assert missing.stderr.startswith("python -m model_core.synth: error: ") and "Traceback" not in missing.stderr
    assert "open3d" in missing.stderr and "make examples" in missing.stderr
