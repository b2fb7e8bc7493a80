import numpy as np
import pytest

from model_core.geometry.validation import (
    as_matrix,
    as_points,
    as_rng,
    as_vector,
    check_count,
    check_finite,
    check_nonnegative,
    check_positive,
)


def test_as_points_accepts_lists_and_casts():
    out = as_points([[0, 1, 2], [3, 4, 5]])
    assert out.shape == (2, 3) and out.dtype == np.float64
    assert as_points(np.zeros((4, 2), np.float32), dims=2, dtype=np.float32).dtype == np.float32


def test_as_points_no_copy_when_already_valid():
    a = np.zeros((5, 3))
    assert as_points(a) is a


@pytest.mark.parametrize(
    ("value", "match"),
    [
        (np.zeros((0, 3)), r"pts: expected an \(N, 3\) array with N >= 1, got shape \(0, 3\)"),
        (np.zeros(3), r"pts: expected an \(N, 3\) array .* got shape \(3,\)"),
        (np.zeros((4, 2)), r"pts: expected an \(N, 3\) array .* got shape \(4, 2\)"),
        (np.zeros((2, 4, 3)), r"pts: .* got shape \(2, 4, 3\)"),
        (np.array([[0.0, np.nan, 0.0]]), r"pts: expected finite values, got 1 row"),
        (np.array([[0.0, np.inf, 0.0], [1, 1, -np.inf]]), r"pts: expected finite values, got 2 row"),
        (np.array([["a", "b", "c"]]), r"pts: expected a numeric array"),
        ([[1, 2, 3], [1, 2]], r"pts: expected a numeric array"),
        (np.ones((2, 3), dtype=complex), r"pts: expected a real-valued array"),
        (None, r"pts: expected a numeric array"),
    ],
)
def test_as_points_errors(value, match):
    with pytest.raises(ValueError, match=match):
        as_points(value, "pts")


def test_as_points_min_points():
    with pytest.raises(
        ValueError, match=r"points: expected an \(N, 3\) array with N >= 8, got shape \(7, 3\)"
    ):
        as_points(np.zeros((7, 3)), min_points=8)
    assert as_points(np.zeros((0, 3)), min_points=0).shape == (0, 3)


def test_vector_and_matrix():
    assert as_vector([1, 2, 3], "v", 3).shape == (3,)
    with pytest.raises(ValueError, match=r"v: expected a \(3,\) array, got shape \(2,\)"):
        as_vector([1, 2], "v", 3)
    with pytest.raises(ValueError, match=r"v: expected finite values"):
        as_vector([1, np.nan, 2], "v", 3)
    with pytest.raises(ValueError, match=r"R: expected a \(3, 3\) array, got shape \(3, 4\)"):
        as_matrix(np.zeros((3, 4)), "R", (3, 3))


def test_scalar_checks():
    assert check_positive(2, "r") == 2.0
    assert check_nonnegative(0, "r") == 0.0
    assert check_finite(-1.5, "yaw") == -1.5
    for bad in (0, -1):
        with pytest.raises(ValueError, match="r: expected a positive number"):
            check_positive(bad, "r")
    with pytest.raises(ValueError, match="r: expected a finite number"):
        check_positive(np.nan, "r")
    with pytest.raises(ValueError, match="r: expected a number"):
        check_positive("x", "r")
    with pytest.raises(ValueError, match="r: expected a non-negative number"):
        check_nonnegative(-0.1, "r")
    with pytest.raises(ValueError, match="r: expected a number, got bool"):
        check_finite(True, "r")


def test_check_count():
    assert check_count(np.int64(3), "m") == 3
    for bad in (0, 1.5, True, "3"):
        with pytest.raises(ValueError, match="m: expected an integer >= 1"):
            check_count(bad, "m")


def test_as_rng():
    g = np.random.default_rng(0)
    assert as_rng(g) is g
    assert as_rng(1).random() == np.random.default_rng(1).random()
    with pytest.raises(ValueError, match="seed: expected a non-negative int"):
        as_rng(-1)
    with pytest.raises(ValueError, match="seed: expected a non-negative int"):
        as_rng("abc")
