import math

import numpy as np
import pytest

from model_core.geometry.boxes import (
    Box3D,
    KittiCalib,
    box_from_corners,
    box_from_kitti_label,
    box_iou_3d,
    box_to_kitti_label,
    cam_to_velo,
    points_in_box,
    velo_to_cam,
)


def _random_box(rng) -> Box3D:
    return Box3D(rng.uniform(-30, 30, 3), rng.uniform(0.5, 5, 3), float(rng.uniform(-np.pi, np.pi)))


def _synthetic_calib(rng) -> KittiCalib:
    """KITTI-like: camera x = -velo y, y = -velo z, z = velo x, then a small random rotation and offset."""
    axes = np.array([[0.0, -1, 0], [0, 0, -1], [1, 0, 0]])
    tilt = _small_rotation(rng, 0.02)
    tr = np.concatenate([tilt @ axes, rng.uniform(-0.3, 0.3, (3, 1))], axis=1)
    return KittiCalib(R0_rect=_small_rotation(rng, 0.01), Tr_velo_to_cam=tr)


def _small_rotation(rng, max_angle: float) -> np.ndarray:
    """Rotation by up to ``max_angle`` radians about a random axis (Rodrigues)."""
    axis = rng.standard_normal(3)
    axis /= np.linalg.norm(axis)
    K = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    angle = rng.uniform(0, max_angle)
    return np.eye(3) + math.sin(angle) * K + (1 - math.cos(angle)) * K @ K


def test_corners_pcn_order_at_yaw_zero():
    box = Box3D(center=[10.0, 2.0, -1.0], size=[4.0, 2.0, 1.5], yaw=0.0)
    c = box.corners()
    expected_local = np.array(
        [
            [-2, 1, 0],
            [-2, -1, 0],
            [2, -1, 0],
            [2, 1, 0],
            [-2, 1, 1.5],
            [-2, -1, 1.5],
            [2, -1, 1.5],
            [2, 1, 1.5],
        ]
    )
    np.testing.assert_allclose(c, expected_local + [10.0, 2.0, -1.75])
    np.testing.assert_allclose(box.bottom_center, [10.0, 2.0, -1.75])
    np.testing.assert_allclose(c.mean(axis=0), box.center)


def test_corners_yaw_quarter_turn_heading_points_to_plus_y():
    c = Box3D(center=[0.0, 0, 0], size=[4.0, 2.0, 1.0], yaw=math.pi / 2).corners()
    np.testing.assert_allclose(c[3] - c[0], [0, 4, 0], atol=1e-12)  # heading (c0 -> c3) along +y


def test_box_corners_round_trip():
    rng = np.random.default_rng(0)
    for _ in range(50):
        box = _random_box(rng)
        back = box_from_corners(box.corners())
        np.testing.assert_allclose(back.to_array(), box.to_array(), atol=1e-9)
        np.testing.assert_allclose(Box3D.from_array(box.to_array()).corners(), box.corners())


def test_box_from_corners_rejects_wrong_order():
    c = Box3D([0.0, 0, 0], [4.0, 2, 1.5], 0.3).corners()
    with pytest.raises(ValueError, match="corners: expected 8 box corners in PCN order"):
        box_from_corners(c[[1, 0, 2, 3, 4, 5, 6, 7]])
    with pytest.raises(ValueError, match=r"corners: expected an \(8, 3\) array"):
        box_from_corners(np.zeros((9, 3)))
    with pytest.raises(ValueError, match=r"corners: expected an \(N, 3\) array with N >= 8"):
        box_from_corners(np.zeros((7, 3)))


def test_box_validation():
    with pytest.raises(ValueError, match=r"size: expected \(l, w, h\) > 0"):
        Box3D([0.0, 0, 0], [1.0, 0.0, 1.0], 0.0)
    with pytest.raises(ValueError, match="center: expected finite values"):
        Box3D([np.nan, 0, 0], [1.0, 1.0, 1.0], 0.0)
    with pytest.raises(ValueError, match=r"center: expected a \(3,\) array"):
        Box3D([0.0, 0], [1.0, 1.0, 1.0], 0.0)
    with pytest.raises(ValueError, match="yaw: expected a finite number"):
        Box3D([0.0, 0, 0], [1.0, 1.0, 1.0], np.inf)
    with pytest.raises(ValueError, match=r"array: expected a \(7,\) array"):
        Box3D.from_array(np.zeros(6))
    box = Box3D([0.0, 0, 0], [1.0, 1.0, 1.0], 0)
    with pytest.raises(ValueError, match="read-only"):
        box.center[0] = 1.0
    with pytest.raises(AttributeError):
        box.yaw = 1.0  # type: ignore[misc]


def test_velo_cam_round_trip_and_kitti_axes():
    calib = _synthetic_calib(np.random.default_rng(1))
    pts = np.random.default_rng(2).uniform(-40, 40, (100, 3))
    np.testing.assert_allclose(cam_to_velo(velo_to_cam(pts, calib), calib), pts, atol=1e-9)
    exact = KittiCalib(np.eye(3), np.array([[0.0, -1, 0, 0], [0, 0, -1, 0], [1, 0, 0, 0]]))
    np.testing.assert_allclose(velo_to_cam([[10.0, 2.0, 1.0]], exact), [[-2.0, -1.0, 10.0]])


def test_kitti_label_round_trip_synthetic_calib():
    rng = np.random.default_rng(3)
    calib = _synthetic_calib(rng)
    for _ in range(20):
        loc, hwl, ry = rng.uniform(-20, 20, 3), rng.uniform(1, 5, 3), float(rng.uniform(-np.pi, np.pi))
        box = box_from_kitti_label(loc, hwl, ry, calib)
        np.testing.assert_allclose(box.size, hwl[::-1])
        assert box.yaw == pytest.approx(-ry - math.pi / 2)
        label = box_to_kitti_label(box, calib)
        np.testing.assert_allclose(label.location, loc, atol=1e-9)
        np.testing.assert_allclose(label.dims_hwl, hwl)
        assert label.rotation_y == pytest.approx(ry)
        np.testing.assert_allclose(box.center - box.bottom_center, [0, 0, hwl[0] / 2])


def test_kitti_label_exact_axes():
    # camera x = -velo y, y = -velo z, z = velo x; a car 10 m ahead, facing the camera's +x (rotation_y = 0)
    calib = KittiCalib(np.eye(3), np.array([[0.0, -1, 0, 0], [0, 0, -1, 0], [1, 0, 0, 0]]))
    box = box_from_kitti_label([0.0, 1.7, 10.0], [1.5, 1.6, 4.0], 0.0, calib)
    np.testing.assert_allclose(box.center, [10.0, 0.0, -1.7 + 0.75])
    assert box.yaw == pytest.approx(-math.pi / 2)  # camera +x is velodyne -y
    with pytest.raises(ValueError, match="dims_hwl: expected a positive number"):
        box_from_kitti_label([0.0, 1.7, 10.0], [1.5, -1.6, 4.0], 0.0, calib)
    with pytest.raises(ValueError, match="rotation_y: expected a finite number"):
        box_from_kitti_label([0.0, 1.7, 10.0], [1.5, 1.6, 4.0], np.nan, calib)
    with pytest.raises(ValueError, match=r"Tr_velo_to_cam: expected a \(3, 4\) array"):
        KittiCalib(np.eye(3), np.eye(4))


def test_calib_from_file(tmp_path):
    path = tmp_path / "000000.txt"
    path.write_text(
        "P0: 1 0 0 0 0 1 0 0 0 0 1 0\nR0_rect: 1 0 0 0 1 0 0 0 1\nTr_velo_to_cam: "
        + " ".join(["0", "-1", "0", "0.1", "0", "0", "-1", "0.2", "1", "0", "0", "0.3"])
        + "\n\n"
    )
    calib = KittiCalib.from_file(path)
    np.testing.assert_allclose(calib.Tr_velo_to_cam[:, 3], [0.1, 0.2, 0.3])
    (tmp_path / "bad.txt").write_text("P0: 1 2 3\n")
    with pytest.raises(ValueError, match="expected R0_rect and Tr_velo_to_cam"):
        KittiCalib.from_file(tmp_path / "bad.txt")


def test_points_in_box():
    box = Box3D([1.0, 2.0, 0.0], [4.0, 2.0, 2.0], math.pi / 2)  # length along +y
    pts = np.array([[1.0, 2.0, 0.0], [1.0, 3.9, 0.0], [2.9, 2.0, 0.0], [1.0, 2.0, 1.0], [1.0, 2.0, 1.01]])
    assert points_in_box(pts, box).tolist() == [True, True, False, True, False]
    assert points_in_box(pts, box, scale=1.2).tolist() == [True, True, False, True, True]
    assert points_in_box(np.zeros((0, 3)), box).shape == (0,)
    corners = box.corners()
    assert points_in_box(corners + (box.center - corners) * 1e-9, box).all()
    with pytest.raises(ValueError, match="scale: expected a positive number"):
        points_in_box(pts, box, scale=0.0)
    with pytest.raises(ValueError, match="points: expected finite values"):
        points_in_box(np.full((1, 3), np.nan), box)


def test_iou_known_values():
    a = Box3D([0.0, 0, 0], [2.0, 2.0, 2.0], 0.0)
    assert box_iou_3d(a, a) == pytest.approx(1.0)
    assert box_iou_3d(a, Box3D([5.0, 0, 0], [2.0, 2.0, 2.0], 0.0)) == 0.0
    assert box_iou_3d(a, Box3D([0.0, 0, 3.0], [2.0, 2.0, 2.0], 0.0)) == 0.0  # BEV overlap, z disjoint
    assert box_iou_3d(a, Box3D([1.0, 0, 0], [2.0, 2.0, 2.0], 0.0)) == pytest.approx(1 / 3)  # half shifted
    assert box_iou_3d(a, Box3D([1.0, 1.0, 1.0], [2.0, 2.0, 2.0], 0.0)) == pytest.approx(1 / 15)
    # a yaw of pi (or a square box turned by pi/2) is the same box
    b = Box3D([3.0, -1.0, 0.5], [4.0, 1.8, 1.5], 0.4)
    assert box_iou_3d(b, Box3D(b.center, b.size, 0.4 + math.pi)) == pytest.approx(1.0)
    assert box_iou_3d(a, Box3D([0.0, 0, 0], [2.0, 2.0, 2.0], math.pi / 2)) == pytest.approx(1.0)
    # contained box: IoU = volume ratio
    assert box_iou_3d(a, Box3D([0.1, 0, 0], [1.0, 1.0, 1.0], 0.7)) == pytest.approx(1 / 8)


def test_iou_square_rotated_45_deg_closed_form():
    # unit square vs the same square turned by 45 deg: intersection is a regular octagon of area 2(sqrt2 - 1)
    a = Box3D([0.0, 0, 0], [1.0, 1.0, 1.0], 0.0)
    b = Box3D([0.0, 0, 0], [1.0, 1.0, 1.0], math.pi / 4)
    inter = 2 * (math.sqrt(2) - 1)
    assert box_iou_3d(a, b) == pytest.approx(inter / (2 - inter))


def test_iou_symmetric_and_vs_monte_carlo():
    rng = np.random.default_rng(4)
    samples = rng.uniform(-4, 4, (200000, 3))
    for _ in range(5):
        a = Box3D(rng.uniform(-1, 1, 3), rng.uniform(1, 3, 3), float(rng.uniform(-np.pi, np.pi)))
        b = Box3D(a.center + rng.uniform(-1, 1, 3), rng.uniform(1, 3, 3), float(rng.uniform(-np.pi, np.pi)))
        iou = box_iou_3d(a, b)
        assert iou == pytest.approx(box_iou_3d(b, a), abs=1e-12)
        ina, inb = points_in_box(samples, a), points_in_box(samples, b)
        assert iou == pytest.approx((ina & inb).sum() / (ina | inb).sum(), abs=0.02)


def test_iou_errors():
    with pytest.raises(ValueError, match="b: expected a Box3D"):
        box_iou_3d(Box3D([0.0, 0, 0], [1.0, 1, 1], 0.0), np.zeros(7))  # type: ignore[arg-type]
