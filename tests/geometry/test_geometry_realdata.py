"""Real KITTI checks of the box and canonical-frame conventions (skipped without ../shared/real-data)."""

import json
import os
from pathlib import Path

import numpy as np
import pytest

from model_core.geometry.boxes import (
    KittiCalib,
    box_from_corners,
    box_from_kitti_label,
    box_to_kitti_label,
    cam_to_velo,
    points_in_box,
    velo_to_cam,
)
from model_core.geometry.frames import from_canonical, to_canonical

REAL_DATA = Path(
    os.environ.get("PCS_REAL_DATA", Path(__file__).resolve().parents[2].parent / "shared" / "real-data")
)
KITTI = REAL_DATA / "kitti"

pytestmark = [
    pytest.mark.realdata,
    pytest.mark.skipif(
        not (KITTI / "cars" / "index.json").is_file(), reason=f"no KITTI real data under {KITTI}"
    ),
]


def _read_ascii_pcd(path: Path) -> np.ndarray:
    """``(N, 3)`` xyz of an ASCII PCD with fields x y z first."""
    lines = path.read_text().splitlines()
    header_end = next(i for i, line in enumerate(lines) if line.startswith("DATA"))
    assert lines[header_end].split()[1] == "ascii"
    body = [line.split()[:3] for line in lines[header_end + 1 :] if line.strip()]
    return np.array(body, dtype=np.float64).reshape(-1, 3)


def _cars() -> list[dict]:
    cars = json.loads((KITTI / "cars" / "index.json").read_text())["cars"]
    return [c for c in cars if (KITTI / "cars" / "bboxes" / f"{c['id']}.txt").is_file()]


def _label(frame: str, index: int) -> list[str]:
    return (KITTI / "object" / "label_2" / f"{frame}.txt").read_text().splitlines()[index].split()


def test_real_calib_round_trips():
    path = KITTI / "object" / "calib" / "000000.txt"
    calib = KittiCalib.from_file(path)
    entries = dict(line.split(":", 1) for line in path.read_text().splitlines() if ":" in line)
    np.testing.assert_array_equal(calib.R0_rect, np.array(entries["R0_rect"].split(), dtype=np.float64).reshape(3, 3))
    np.testing.assert_array_equal(
        calib.Tr_velo_to_cam, np.array(entries["Tr_velo_to_cam"].split(), dtype=np.float64).reshape(3, 4)
    )
    for rot in (calib.R0_rect, calib.Tr_velo_to_cam[:, :3]):  # rotations, to the file's 7 significant digits
        np.testing.assert_allclose(rot.T @ rot, np.eye(3), atol=1e-6)
        assert np.linalg.det(rot) == pytest.approx(1.0, abs=1e-6)
    pts = np.random.default_rng(0).uniform(-50, 50, (200, 3))
    np.testing.assert_allclose(cam_to_velo(velo_to_cam(pts, calib), calib), pts, atol=1e-9)
    # KITTI axes: camera z ~ velodyne x (forward), camera x ~ -velodyne y
    fwd = velo_to_cam(np.array([[10.0, 0, 0]]), calib)[0] - velo_to_cam(np.zeros((1, 3)), calib)[0]
    assert fwd[2] == pytest.approx(10.0, rel=1e-3)
    loc, hwl, ry = np.array([-16.53, 2.39, 58.49]), np.array([1.67, 1.87, 3.69]), 1.57
    label = box_to_kitti_label(box_from_kitti_label(loc, hwl, ry, calib), calib)
    np.testing.assert_allclose(label.location, loc, atol=1e-9)
    assert label.rotation_y == pytest.approx(ry)


def test_labels_reproduce_pcn_bboxes():
    """label_2 + calib -> Box3D -> corners gives the PCN-layout bboxes/*.txt; corners -> Box3D round trips."""
    cars = _cars()
    assert len(cars) >= 40
    for car in cars:
        calib = KittiCalib.from_file(KITTI / "object" / "calib" / f"{car['frame']}.txt")
        fields = _label(car["frame"], car["label_index"])
        assert fields[0] == "Car"
        loc, hwl, ry = np.array(fields[11:14], float), np.array(fields[8:11], float), float(fields[14])
        corners = np.loadtxt(KITTI / "cars" / "bboxes" / f"{car['id']}.txt")
        box = box_from_kitti_label(loc, hwl, ry, calib)
        np.testing.assert_allclose(box.corners(), corners, atol=1e-6, err_msg=car["id"])
        back = box_from_corners(corners)
        np.testing.assert_allclose(back.size, hwl[::-1], atol=1e-6)
        assert np.cos(back.yaw - box.yaw) == pytest.approx(1.0)


def test_car_points_in_canonical_frame():
    """Cropped car points lie in their box; in the canonical frame x spans about [-0.5, 0.5], y is up."""
    n_checked = 0
    for car in _cars():
        pts = _read_ascii_pcd(KITTI / "cars" / "cars" / f"{car['id']}.pcd")
        if len(pts) < 50:
            continue
        corners = np.loadtxt(KITTI / "cars" / "bboxes" / f"{car['id']}.txt")
        box = box_from_corners(corners)
        assert points_in_box(pts, box, scale=1.01).all(), car["id"]
        can = to_canonical(pts, corners)
        l, w, h = box.size
        assert np.abs(can[:, 0]).max() <= 0.5 + 1e-3, car["id"]
        assert np.abs(can[:, 1]).max() <= h / l / 2 + 1e-3, car["id"]  # y = up
        assert np.abs(can[:, 2]).max() <= w / l / 2 + 1e-3, car["id"]
        # the car's points are above its bottom face: canonical y increases with sensor z
        assert np.corrcoef(can[:, 1], pts[:, 2])[0, 1] > 0.99
        np.testing.assert_allclose(from_canonical(can, corners), pts, atol=1e-9)
        n_checked += 1
    assert n_checked >= 20
