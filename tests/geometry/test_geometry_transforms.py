import math

import numpy as np
import pytest

from model_core.geometry.transforms import (
    apply_rigid,
    invert_rigid,
    random_rotation,
    rigid,
    rotation_error_deg,
    rotation_z,
    translation_error,
)


def test_rotation_z_quarter_turn():
    np.testing.assert_allclose(rotation_z(math.pi / 2) @ [1.0, 0, 0], [0, 1, 0], atol=1e-15)
    np.testing.assert_allclose(rotation_z(0.3) @ rotation_z(-0.3), np.eye(3), atol=1e-15)


def test_rigid_apply_invert_round_trip():
    rng = np.random.default_rng(0)
    for _ in range(10):
        T = rigid(random_rotation(rng), rng.standard_normal(3))
        pts = rng.standard_normal((50, 3))
        np.testing.assert_allclose(apply_rigid(invert_rigid(T), apply_rigid(T, pts)), pts, atol=1e-12)
        np.testing.assert_allclose(T @ invert_rigid(T), np.eye(4), atol=1e-12)
    assert apply_rigid(np.eye(4), np.zeros((0, 3))).shape == (0, 3)


def test_invert_non_orthonormal():
    T = rigid(np.diag([2.0, 0.5, -1.0]), [1.0, 2.0, 3.0])
    np.testing.assert_allclose(invert_rigid(T) @ T, np.eye(4), atol=1e-12)


def test_random_rotation_is_rotation_and_seeded():
    R = random_rotation(np.random.default_rng(1))
    np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-12)
    assert np.isclose(np.linalg.det(R), 1.0)
    np.testing.assert_array_equal(random_rotation(5), random_rotation(5))
    # uniform on SO(3): the mean of many rotations is ~0
    mean = np.mean([random_rotation(np.random.default_rng(i)) for i in range(2000)], axis=0)
    assert np.abs(mean).max() < 0.05


def test_pose_errors_known_values():
    assert rotation_error_deg(rotation_z(0.1), rotation_z(0.1)) == pytest.approx(0.0, abs=1e-6)
    assert rotation_error_deg(rotation_z(math.radians(30)), np.eye(3)) == pytest.approx(30.0)
    assert rotation_error_deg(rotation_z(math.pi), np.eye(3)) == pytest.approx(180.0)
    T1, T2 = rigid(rotation_z(0.5), [1, 2, 3]), rigid(rotation_z(0.2), [1, 2, 7])
    assert rotation_error_deg(T1, T2) == pytest.approx(math.degrees(0.3))
    assert translation_error(T1, T2) == pytest.approx(4.0)
    assert translation_error([0, 0, 0], [3, 4, 0]) == pytest.approx(5.0)


def test_transform_errors():
    with pytest.raises(ValueError, match="yaw: expected a finite number"):
        rotation_z(np.nan)
    with pytest.raises(ValueError, match=r"R: expected a \(3, 3\) array"):
        rigid(np.eye(4), np.zeros(3))
    with pytest.raises(ValueError, match=r"t: expected a \(3,\) array"):
        rigid(np.eye(3), np.zeros(4))
    with pytest.raises(ValueError, match=r"T: expected a \(4, 4\) matrix with last row"):
        apply_rigid(np.ones((4, 4)), np.zeros((2, 3)))
    with pytest.raises(ValueError, match=r"T: expected a \(4, 4\) array"):
        invert_rigid(np.eye(3)[:2])
    with pytest.raises(ValueError, match=r"points: expected an \(N, 3\) array"):
        apply_rigid(np.eye(4), np.zeros((2, 2)))
    with pytest.raises(ValueError, match="points: expected finite values"):
        apply_rigid(np.eye(4), np.full((2, 3), np.inf))
    with pytest.raises(ValueError, match=r"R_est: expected a \(3, 3\) array"):
        rotation_error_deg(np.eye(2), np.eye(3))
    with pytest.raises(ValueError, match=r"t_gt: expected a \(3,\) array"):
        translation_error(np.zeros(3), np.zeros(2))


@pytest.mark.parametrize("scale", [1.0 + 4e-6, 1.0 - 4e-6, 1.0 + 1e-9])
def test_invert_near_unit_scale_is_an_exact_inverse(scale):
    """A matrix within np.allclose's default rtol of orthonormal (R R^T = scale^2 I) was inverted by its transpose,
    which is off by scale^2 - 1 (about 8e-6 here): invert_rigid(T) @ T must give the identity back. (The scale is
    along z, the rotation's axis, so R R^T = diag(1, 1, scale^2) has exact zeros off the diagonal.)"""
    T = rigid(rotation_z(0.7) @ np.diag([1.0, 1.0, scale]), [1.0, -2.0, 3.0])
    np.testing.assert_allclose(invert_rigid(T) @ T, np.eye(4), rtol=0, atol=1e-12)
    pts = np.random.default_rng(0).standard_normal((20, 3))
    np.testing.assert_allclose(apply_rigid(invert_rigid(T), apply_rigid(T, pts)), pts, rtol=0, atol=1e-12)


def test_invert_canonical_transform_of_a_near_unit_box_gives_from_canonical():
    """canonical_transform scales by 1 / l; for l close to 1 its inverse by invert_rigid must still be
    from_canonical (it was from_canonical / l^2, off by 4e-6 for l = 1.000002)."""
    from model_core.geometry.boxes import Box3D
    from model_core.geometry.frames import canonical_transform, from_canonical, to_canonical

    box = Box3D(center=np.array([3.0, -1.0, 0.5]), size=np.array([1.000002, 0.4, 0.4]), yaw=0.4)
    pts = np.random.default_rng(1).uniform(-0.5, 0.5, (30, 3)) + box.center
    canon = to_canonical(pts, box)
    back = apply_rigid(invert_rigid(canonical_transform(box)), canon)
    np.testing.assert_allclose(back, from_canonical(canon, box), rtol=0, atol=1e-12)
    np.testing.assert_allclose(back, pts, rtol=0, atol=1e-12)


def test_wrap_angle_is_the_same_angle_in_minus_pi_to_pi():
    from model_core.geometry.transforms import wrap_angle

    angles = np.concatenate([np.random.default_rng(0).uniform(-50, 50, 1000), [np.pi, -np.pi, 0.0, 3 * np.pi]])
    wrapped = np.array([wrap_angle(a) for a in angles])
    assert ((wrapped >= -np.pi) & (wrapped < np.pi)).all()
    np.testing.assert_allclose(np.cos(wrapped), np.cos(angles), atol=1e-9)
    np.testing.assert_allclose(np.sin(wrapped), np.sin(angles), atol=1e-9)
    assert wrap_angle(np.pi) == -np.pi and wrap_angle(0.3) == 0.3
    below = np.nextafter(-np.pi, -4.0)  # a hair below -pi: (below + pi) mod 2 pi rounds to 2 pi
    assert -np.pi <= wrap_angle(below) < np.pi and abs(abs(wrap_angle(below)) - np.pi) < 1e-12


def test_finite_inputs_whose_result_overflows_are_value_errors_not_inf():
    """1e200 scales and translations are finite and accepted, but their products and differences are not: the
    answer used to be inf."""
    huge = np.diag([1e200, 1e200, 1e200, 1.0])
    with pytest.raises(ValueError, match=r"T, points: expected values whose result stays finite"):
        apply_rigid(huge, [[1e200, 0.0, 0.0]])
    with pytest.raises(ValueError, match=r"t_est, t_gt: expected values whose result stays finite"):
        translation_error([1e308, 0, 0], [-1e308, 0, 0])
    turn = rigid(rotation_z(math.pi / 4), [1.5e308, 1.5e308, 0.0])  # R^T t has x = 1.5e308 * 2 / sqrt(2)
    with pytest.raises(ValueError, match=r"T: expected values whose result stays finite"):
        invert_rigid(turn)
    assert np.isfinite(apply_rigid(huge, [[1.0, 0.0, 0.0]])).all()  # large, not overflowing: still answered
