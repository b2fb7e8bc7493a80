"""Every real file in ``../shared/real-data`` (env PCS_REAL_DATA overrides) read with model_core.data, checked
against the facts in its MANIFEST and index.json files. Skipped when the folder is absent."""

from __future__ import annotations

import os
from collections import Counter
from pathlib import Path

import numpy as np
import pytest

from model_core.data.formats import load_points
from model_core.data.kitti import (
    kitti_frame_objects,
    read_float32_bin,
    read_kitti_calib,
    read_kitti_calib_matrices,
    read_kitti_labels,
    read_kitti_plane,
    read_nuscenes_bin,
    read_velodyne_bin,
)
from model_core.data.pcd import read_pcd
from model_core.data.pcn import iter_pcn_cars, read_index
from model_core.data.ply import read_ply, read_ply_mesh
from model_core.data.scannet import read_scan2cad_boxes, read_votenet_scene
from model_core.geometry.boxes import box_from_corners, points_in_box

_env = os.environ.get("PCS_REAL_DATA")
REAL_DATA = Path(_env) if _env else Path(__file__).resolve().parents[2].parent / "shared" / "real-data"

pytestmark = [
    pytest.mark.realdata,
    pytest.mark.skipif(not REAL_DATA.is_dir(), reason=f"real data not found at {REAL_DATA}"),
]

KITTI = REAL_DATA / "kitti"
FRAMES = sorted(p.stem for p in (KITTI / "object" / "velodyne").glob("*.bin")) if REAL_DATA.is_dir() else []


@pytest.fixture(scope="module")
def kitti_index():
    return read_index(KITTI / "cars")


def _frame_entry(index, frame):
    (entry,) = [v for k, v in index["frames"].items() if k.endswith("/" + frame)]
    return entry


def _nearest(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """For each row of a (N, 3), the distance to the nearest row of b (M, 3)."""
    return np.linalg.norm(a[:, None, :] - b[None, :, :], axis=2).min(axis=1)


def test_kitti_object_frames(kitti_index):
    assert len(FRAMES) == 16
    for frame in FRAMES:
        entry = _frame_entry(kitti_index, frame)
        scan = read_velodyne_bin(KITTI / "object" / "velodyne" / f"{frame}.bin")
        assert scan.shape == (entry["points"], 4) and scan.dtype == np.float32
        np.testing.assert_allclose(scan[:, :3].min(axis=0), entry["xyz_min"], atol=0.01)
        np.testing.assert_allclose(scan[:, :3].max(axis=0), entry["xyz_max"], atol=0.01)
        np.testing.assert_allclose([scan[:, 3].min(), scan[:, 3].max()], entry["intensity_range"], atol=1e-6)
        labels = read_kitti_labels(KITTI / "object" / "label_2" / f"{frame}.txt")
        assert Counter(o.type for o in labels) == Counter(entry["objects"])
        calib = read_kitti_calib(KITTI / "object" / "calib" / f"{frame}.txt")
        np.testing.assert_allclose(calib.R0_rect @ calib.R0_rect.T, np.eye(3), atol=1e-5)
        rotation = calib.Tr_velo_to_cam[:, :3]
        np.testing.assert_allclose(rotation @ rotation.T, np.eye(3), atol=1e-4)
        assert read_kitti_calib_matrices(KITTI / "object" / "calib" / f"{frame}.txt")["P2"].shape == (3, 4)
    planes = sorted((KITTI / "object" / "planes").glob("*.txt"))
    assert len(planes) == 13
    for path in planes:
        a, b, c, d = read_kitti_plane(path)
        assert b < -0.99 and 1.4 < d < 2.0  # camera frame y down, camera ~1.65 m above the road


def test_kitti_car_crops_match_index(kitti_index):
    """Cars cropped from the velodyne scans by their label boxes match index.json and the PCN files."""
    cars_by_frame: dict[str, list[dict]] = {}
    for car in kitti_index["cars"]:
        cars_by_frame.setdefault(car["frame"], []).append(car)
    assert sum(len(v) for v in cars_by_frame.values()) == 52
    for frame, cars in cars_by_frame.items():
        scan = read_velodyne_bin(KITTI / "object" / "velodyne" / f"{frame}.bin")
        labels = read_kitti_labels(KITTI / "object" / "label_2" / f"{frame}.txt")
        calib = read_kitti_calib(KITTI / "object" / "calib" / f"{frame}.txt")
        found = {id(obj): (box, points) for obj, box, points in kitti_frame_objects(scan, labels, calib)}
        for car in cars:
            obj = labels[car["label_index"]]
            assert obj.type == "Car" and obj.occluded == car["occluded"]
            np.testing.assert_allclose(obj.dims_hwl, car["hwl"])
            box, points = found[id(obj)]
            assert abs(len(points) - car["n_points"]) <= 3, car["id"]
            assert np.isclose(np.hypot(obj.location[0], obj.location[2]), car["range_m"], atol=0.01)
            pcd = KITTI / "cars" / "cars" / f"{car['id']}.pcd"
            if car["n_points"] == 0:
                assert not pcd.exists()
                continue
            np.testing.assert_allclose(
                box.corners(), np.loadtxt(KITTI / "cars" / "bboxes" / f"{car['id']}.txt"), atol=1e-4
            )
            stored = read_pcd(pcd, nonfinite="raise").points
            if len(points) == len(stored):
                assert _nearest(stored, points).max() < 1e-3


@pytest.mark.parametrize("root", ["kitti/cars", "nuscenes"])
def test_pcn_cars_match_index(root):
    index = read_index(REAL_DATA / root)
    expected = {c["id"]: c["n_points"] for c in index["cars"] if c["n_points"] > 0}
    seen = {}
    for car_id, points, corners in iter_pcn_cars(REAL_DATA / root):
        assert points.dtype == np.float32 and points.shape == (expected[car_id], 3)
        assert np.isfinite(points).all() and corners.shape == (8, 3)
        box = box_from_corners(corners)
        assert points_in_box(points, box, scale=1.001).all(), car_id
        seen[car_id] = len(points)
    assert seen == expected
    assert len(seen) == (50 if root == "kitti/cars" else 8)


def test_nuscenes_sweep_crops():
    (path,) = (REAL_DATA / "nuscenes").glob("*.pcd.bin")
    sweep = read_nuscenes_bin(path)
    assert sweep.shape[1] == 5 and len(sweep) > 30000
    assert set(np.unique(sweep[:, 4]).astype(int)) <= set(range(32))  # ring index of a 32-beam lidar
    assert np.array_equal(load_points(path).extra["ring"], sweep[:, 4])
    index = read_index(REAL_DATA / "nuscenes")
    lwh = {c["id"]: c["lwh"] for c in index["cars"]}
    for car_id, points, corners in iter_pcn_cars(REAL_DATA / "nuscenes"):
        box = box_from_corners(corners)
        np.testing.assert_allclose(box.size, lwh[car_id], atol=0.006)
        crop = sweep[points_in_box(sweep[:, :3], box), :3]
        assert len(crop) == len(points) and _nearest(points, crop).max() < 1e-4


def test_misc_cars_pcd():
    car6 = read_pcd(REAL_DATA / "misc-cars" / "pcl_car6.pcd", nonfinite="raise")  # binary_compressed
    assert b"DATA binary_compressed" in (REAL_DATA / "misc-cars" / "pcl_car6.pcd").read_bytes()[:400]
    assert car6.points.shape == (10031, 3) and car6.colors is None
    extent = car6.points.max(axis=0) - car6.points.min(axis=0)
    assert 1.0 < extent[2] < 2.5 and extent[:2].max() > 4.0  # two parked cars side by side, z up, metres
    demo = read_pcd(REAL_DATA / "misc-cars" / "pcn_demo_car.pcd", nonfinite="raise")
    assert demo.points.shape == (1511, 3)
    extent = demo.points.max(axis=0) - demo.points.min(axis=0)
    assert extent[0] <= 1.0 + 1e-3 and extent[0] == extent.max()  # canonical frame: length 1 along x


def test_pcd_binary_compressed_matches_open3d():
    o3d = pytest.importorskip("open3d")
    for path in (REAL_DATA / "misc-cars" / "pcl_car6.pcd", REAL_DATA / "indoor-misc" / "pcl_office1.pcd"):
        ours = read_pcd(path)
        theirs = o3d.io.read_point_cloud(str(path), remove_nan_points=True, remove_infinite_points=True)
        assert np.array_equal(ours.points, np.asarray(theirs.points, dtype=np.float32)), path.name
        if theirs.has_colors():
            np.testing.assert_allclose(ours.colors / 255.0, np.asarray(theirs.colors), atol=1e-6)


def test_indoor_misc():
    office = REAL_DATA / "indoor-misc" / "pcl_office1.pcd"
    cloud = read_pcd(office)  # organised 640 x 480 Kinect frame, NaN where there is no depth
    assert 200_000 < len(cloud.points) < 640 * 480 and cloud.colors.shape == (len(cloud.points), 3)
    assert cloud.points[:, 2].min() > 0.3  # camera frame, z forward
    with pytest.raises(ValueError, match=r"pcl_office1\.pcd: \d+ of 307200 points have non-finite"):
        read_pcd(office, nonfinite="raise")
    classroom = read_ply(REAL_DATA / "indoor-misc" / "classroom_unit2000_pc.ply")
    assert classroom.points.shape == (65459, 3)
    vertices, faces = read_ply_mesh(REAL_DATA / "indoor-misc" / "modelnet_bathtub_0154.ply")
    assert vertices.points.shape == (1494, 3) and faces.shape[1] == 3 and faces.max() < 1494


def test_votenet_scannet_scenes():
    for name, n_boxes in (("scene0000_00", 27), ("scene0000_01", 29), ("scene0000_02", 28)):
        scene = read_votenet_scene(REAL_DATA / "scannet" / name / name)
        assert scene.vert.shape == (50000, 6) and scene.bbox.shape == (n_boxes, 7)
        assert scene.vert[:, 3:].min() >= 0 and scene.vert[:, 3:].max() <= 255
        assert set(scene.bbox[:, 6].astype(int)) <= set(range(1, 41)) and (scene.bbox[:, 3:6] > 0).all()
        assert set(np.unique(scene.sem_label)) <= set(range(41))
        low, high = scene.vert[:, :3].min(axis=0), scene.vert[:, :3].max(axis=0)
        assert ((scene.bbox[:, :3] >= low - 0.1) & (scene.bbox[:, :3] <= high + 0.1)).all()
        cloud = load_points(REAL_DATA / "scannet" / name / f"{name}_vert.npy")
        assert np.array_equal(cloud.colors, scene.vert[:, 3:].astype(np.uint8))


def test_scene0470_mesh_and_boxes():
    folder = REAL_DATA / "scannet" / "scene0470_00"
    vertices, faces = read_ply_mesh(folder / "scene0470_00_vh_clean_2.ply")
    assert vertices.points.shape == (67465, 3) and vertices.colors.shape == (67465, 3)
    assert faces.shape == (127003, 3) and faces.max() < 67465
    labelled = read_ply(folder / "scene0470_00_vh_clean_2.labels.ply")
    assert np.array_equal(labelled.points, vertices.points) and labelled.extra["label"].max() <= 40
    boxes = read_scan2cad_boxes(folder / "gt_boxes_scene0470_00_derived.json")
    assert Counter(b.class_name for b in boxes) == {"chair": 5, "trash_bin": 1, "table": 1}
    points = vertices.points.astype(np.float64)
    for box in boxes:  # the JSON's convention: local = (p - c) @ R.T, R = [[c, s, 0], [-s, c, 0], [0, 0, 1]]
        c, s = np.cos(box.heading), np.sin(box.heading)
        local = (points - box.center) @ np.array([[c, s, 0], [-s, c, 0], [0, 0, 1]]).T
        inside = int((np.abs(local) <= box.size / 2).all(axis=1).sum())
        assert abs(inside - box.n_scan_points_inside) <= 5, box.class_name
        assert np.allclose(box.cad_to_scan[3], [0, 0, 0, 1])


def test_votenet_demo_and_sunrgbd():
    demo = REAL_DATA / "scannet" / "votenet_demo"
    assert load_points(demo / "input_pc_scannet.ply").points.shape == (40000, 3)
    assert load_points(demo / "input_pc_sunrgbd.ply").points.shape == (20000, 3)
    raw = read_float32_bin(REAL_DATA / "sunrgbd" / "000017.bin", 6)
    assert raw.shape == (50000, 6) and raw[:, 3:].min() >= 0 and raw[:, 3:].max() <= 1
    cloud = load_points(REAL_DATA / "sunrgbd" / "000017.bin", columns=6)
    assert np.array_equal(cloud.points, raw[:, :3]) and cloud.colors.dtype == np.uint8
    assert np.abs(cloud.colors / 255.0 - raw[:, 3:]).max() <= 0.5 / 255 + 1e-6
