import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from model_core.geometry.boxes import Box3D
from model_core.geometry.frames import canonical_params, canonical_transform, from_canonical, to_canonical

finite = st.floats(min_value=-80, max_value=80, allow_nan=False)
sizes = st.floats(min_value=0.2, max_value=20, allow_nan=False)
boxes = st.builds(
    lambda c, s, yaw: Box3D(np.array(c), np.array(s), yaw),
    st.tuples(finite, finite, st.floats(min_value=-5, max_value=5)),
    st.tuples(sizes, sizes, sizes),
    st.floats(min_value=-4 * math.pi, max_value=4 * math.pi, allow_nan=False),
)


@settings(max_examples=200, deadline=None)
@given(box=boxes, seed=st.integers(0, 2**31 - 1))
def test_to_from_canonical_invert(box, seed):
    pts = box.center + np.random.default_rng(seed).uniform(-10, 10, (64, 3))
    back = from_canonical(to_canonical(pts, box), box)
    np.testing.assert_allclose(back, pts, atol=1e-9 * (1 + np.abs(pts).max()))
    can = np.random.default_rng(seed).uniform(-1, 1, (16, 3))
    np.testing.assert_allclose(to_canonical(from_canonical(can, box), box), can, atol=1e-9)


@settings(max_examples=100, deadline=None)
@given(box=boxes)
def test_box_corners_map_to_unit_length_box(box):
    c = to_canonical(box.corners(), box)
    l, w, h = box.size
    np.testing.assert_allclose(c.mean(axis=0), 0, atol=1e-9)
    np.testing.assert_allclose(c.max(axis=0) - c.min(axis=0), [1.0, h / l, w / l], rtol=1e-9)
    np.testing.assert_allclose(c[3] - c[0], [1.0, 0, 0], atol=1e-9)  # heading -> +x
    np.testing.assert_allclose(c[4] - c[0], [0, h / l, 0], atol=1e-9)  # up -> +y
    np.testing.assert_allclose(c[0] - c[1], [0, 0, w / l], atol=1e-9)  # sensor's left -> +z


@settings(max_examples=50, deadline=None)
@given(box=boxes)
def test_canonical_transform_matches_functions(box):
    pts = np.random.default_rng(0).uniform(-10, 10, (20, 3)) + box.center
    T = canonical_transform(box)
    np.testing.assert_allclose(pts @ T[:3, :3].T + T[:3, 3], to_canonical(pts, box), atol=1e-9)
    Ti = np.linalg.inv(T)
    np.testing.assert_allclose(
        to_canonical(pts, box) @ Ti[:3, :3].T + Ti[:3, 3], pts, atol=1e-9 * (1 + np.abs(pts).max())
    )
    assert np.linalg.det(T[:3, :3]) == pytest.approx(-1.0 / box.size[0] ** 3)  # a reflection + scale


def test_known_case_and_corners_input():
    box = Box3D([10.0, 5.0, -1.0], [4.0, 2.0, 1.5], math.pi / 2)
    # a point 1 m ahead of the centre (heading = +y), 0.5 m up, 0.5 m to the left (-x)
    p = np.array([[9.5, 6.0, -0.5]])
    np.testing.assert_allclose(to_canonical(p, box), [[0.25, 0.125, 0.125]], atol=1e-12)
    np.testing.assert_allclose(to_canonical(p, box.corners()), to_canonical(p, box))
    centre, yaw, length = canonical_params(box.corners())
    np.testing.assert_allclose(centre, box.center)
    assert (yaw, length) == (pytest.approx(math.pi / 2), pytest.approx(4.0))
    assert to_canonical(np.zeros((0, 3)), box).shape == (0, 3)


def test_frames_errors():
    box = Box3D([0.0, 0, 0], [4.0, 2.0, 1.5], 0.0)
    with pytest.raises(ValueError, match=r"points: expected an \(N, 3\) array"):
        to_canonical(np.zeros((3, 2)), box)
    with pytest.raises(ValueError, match="points: expected finite values"):
        from_canonical(np.full((3, 3), np.nan), box)
    with pytest.raises(ValueError, match=r"box: expected a Box3D or \(8, 3\) corners"):
        to_canonical(np.zeros((3, 3)), np.zeros((9, 3)))
    with pytest.raises(ValueError, match=r"box: expected corners with \|c3 - c0\| > 0"):
        to_canonical(np.zeros((3, 3)), np.zeros((8, 3)))
