import numpy as np
import pytest

from model_core.data.kitti import kitti_frame_objects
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
from model_core.geometry.frames import canonical_params, canonical_transform, from_canonical, to_canonical
from model_core.geometry.sampling import (
    MAX_SAMPLES,
    ball_query,
    farthest_point_sampling,
    farthest_point_sampling_bucket,
    resample,
    resample_indices,
    sample_surface,
)
from model_core.geometry.transforms import invert_rigid, random_rotation, rigid, rotation_error_deg, translation_error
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
    # text that float() would read, an array, an int beyond float's range: refused, not converted or overflowing
    for bad, match in (("1e-3", "expected a number, got '1e-3'"),
                       (np.array([2.0]), r"expected a number, got an array of shape \(1,\)"),
                       (10**400, "expected a finite number")):
        with pytest.raises(ValueError, match=f"r: {match}"):
            check_positive(bad, "r")
    assert check_positive(np.float32(2.5), "r") == 2.5 and check_positive(np.int64(3), "r") == 3.0


def test_points_beyond_the_coordinate_bound_are_refused_where_distances_are_taken():
    """Squared distances of coordinates near 1e155 overflow to inf, and a kd-tree then answers index N (out of
    range) for a nearest neighbour: the functions that take distances (kNN, ball query, the metrics) refuse such
    clouds. (FPS stays scale-invariant to 1e300, test_fps_indices_do_not_depend_on_scale_or_offset.)"""
    from model_core.geometry.metrics import chamfer_l1
    from model_core.geometry.sampling import knn
    from model_core.geometry.validation import MAX_COORDINATE

    ref = np.array([[MAX_COORDINATE * 10, 0, 0], [0, 1.0, 0]])
    for call in (lambda: knn(np.zeros((1, 3)), ref, 1), lambda: chamfer_l1(np.zeros((1, 3)), ref)):
        with pytest.raises(ValueError, match=r"ref|b: expected finite coordinates .*\(\|coordinate\| <= 1e\+150\)"):
            call()
    assert knn(np.zeros((1, 3)), ref / 10, 1)[1].tolist() == [[1]]  # the bound itself is accepted
    # a face of area inf drew no sample at all: every one landed on the finite faces
    from model_core.geometry.sampling import sample_surface

    v = np.array([[0, 0, 0], [1e160, 0, 0], [0, 1e160, 0], [0, 0, 1], [1, 0, 1], [0, 1, 1.0]])
    with pytest.raises(ValueError, match=r"vertices: expected finite coordinates"):
        sample_surface(v, np.array([[0, 1, 2], [3, 4, 5]]), 10, 0)
    with pytest.raises(ValueError, match="p: expected a numeric array, got dtype timedelta64"):
        as_points(np.zeros((2, 3), dtype="m8[s]"), "p")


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


# Bad input to the public geometry functions: a ValueError naming the argument, never a crash or a wrong result.


def _box() -> Box3D:
    return Box3D([1.0, 2.0, 0.0], [4.0, 2.0, 1.5], 0.3)


def _calib() -> KittiCalib:
    return KittiCalib(np.eye(3), np.array([[0.0, -1, 0, 0], [0, 0, -1, 0], [1, 0, 0, 0]]))


# a cyclic shift (c[[1, 2, 3, 0, 5, 6, 7, 4]]) is not here: it is a valid PCN box with l and w swapped
@pytest.mark.parametrize("order", [[1, 0, 2, 3, 4, 5, 6, 7], [4, 5, 6, 7, 0, 1, 2, 3], list(range(7, -1, -1))])
@pytest.mark.parametrize(
    "fn",
    [
        lambda c: to_canonical(np.zeros((2, 3)), c),
        lambda c: from_canonical(np.zeros((2, 3)), c),
        canonical_transform,
        canonical_params,
    ],
)
def test_canonical_frame_rejects_corners_out_of_order(fn, order):
    with pytest.raises(ValueError, match="box: expected 8 box corners in PCN order"):
        fn(_box().corners()[order])


@pytest.mark.parametrize("rtol", [np.nan, np.inf, "x", None, True, 0.0, -1e-4])
def test_box_from_corners_rejects_bad_rtol(rtol):
    with pytest.raises(ValueError, match="rtol: expected a"):
        box_from_corners(_box().corners(), rtol=rtol)


@pytest.mark.parametrize("fn", [farthest_point_sampling, farthest_point_sampling_bucket])
def test_fps_indices_do_not_depend_on_scale_or_offset(fn):
    cloud = np.random.default_rng(0).standard_normal((1000, 3))
    ref = fn(cloud, 100)
    assert len(set(ref.tolist())) == 100
    for scale in (1e-30, 1e39, 1e-300, 1e300):
        np.testing.assert_array_equal(fn(cloud * scale, 100), ref, err_msg=f"scale {scale}")
    np.testing.assert_array_equal(fn(cloud * 1e-3 + 1e3, 100), ref)


@pytest.mark.parametrize(
    ("call", "match"),
    [
        (lambda: points_in_box(np.zeros((2, 3)), _box().to_array()), "box: expected a Box3D, got ndarray"),
        (lambda: velo_to_cam(np.zeros((2, 3)), None), "calib: expected a KittiCalib, got NoneType"),
        (lambda: cam_to_velo(np.zeros((2, 3)), {}), "calib: expected a KittiCalib, got dict"),
        (lambda: box_from_kitti_label([0, 1, 9], [1.5, 1.6, 4], 0.0, None), "calib: expected a KittiCalib"),
        (lambda: box_to_kitti_label(_box().to_array(), _calib()), "box: expected a Box3D, got ndarray"),
        (lambda: box_to_kitti_label(_box(), None), "calib: expected a KittiCalib, got NoneType"),
    ],
)
def test_box_functions_reject_wrong_types(call, match):
    with pytest.raises(ValueError, match=match):
        call()


SINGULAR = [np.zeros((3, 3)), np.diag([1.0, 1.0, 0.0]), np.arange(1.0, 10.0).reshape(3, 3)]  # last: only by rounding


@pytest.mark.parametrize("m", SINGULAR)
def test_singular_calib_and_transform(m):
    with pytest.raises(ValueError, match="R0_rect: expected an invertible matrix"):
        KittiCalib(m, np.eye(3, 4))
    with pytest.raises(ValueError, match="Tr_velo_to_cam: expected an invertible matrix"):
        KittiCalib(np.eye(3), np.concatenate([m, np.ones((3, 1))], axis=1))
    with pytest.raises(ValueError, match="T: expected an invertible matrix"):
        invert_rigid(rigid(m, np.ones(3)))


@pytest.mark.parametrize("scale", [1e-300, 0.5, 1.01, -1.0])
def test_calib_matrices_must_be_rotations(scale):
    """A scaled (or reflected) R0_rect or Tr_velo_to_cam is invertible and well-conditioned, but not rigid: it would
    put a car anywhere from a metre to 1e300 m away, so it is refused by name."""
    tr = np.array([[0.0, -1, 0, 0], [0, 0, -1, -0.08], [1, 0, 0, -0.27]])
    with pytest.raises(ValueError, match=r"R0_rect: expected a rotation"):
        KittiCalib(np.eye(3) * scale, tr)
    with pytest.raises(ValueError, match=r"Tr_velo_to_cam: expected a rotation"):
        KittiCalib(np.eye(3), np.concatenate([tr[:, :3] * scale, tr[:, 3:]], axis=1))
    KittiCalib(np.eye(3) * (1 + 1e-5), tr)  # a calibration written with a few digits is still one


def test_calib_from_file_errors_name_the_file(tmp_path):
    r0 = "R0_rect: 1 0 0 0 1 0 0 0 1\n"
    tr = "Tr_velo_to_cam: 0 -1 0 0 0 0 -1 0 1 0 0 0\n"
    cases = {
        "short.txt": (r0.replace(" 1\n", "\n") + tr, r"R0_rect to be 9 numbers in .*short\.txt"),
        "text.txt": (r0 + tr.replace("-1 0 1", "-1 x 1"), r"Tr_velo_to_cam to be 12 numbers in .*text\.txt"),
        "nan.txt": (r0.replace("0 1 0", "0 nan 0") + tr, r"bad calibration in .*nan\.txt: R0_rect: expected finite"),
        "flat.txt": (r0.replace("0 0 1", "0 0 0") + tr, r"flat\.txt: R0_rect: expected an invertible matrix"),
        "calib_cam_to_cam.txt": ("calib_time: 09-Jan-2012 13:57:47\n" + r0 + tr, None),  # unused entries are fine
    }
    for name, (text, match) in cases.items():
        (tmp_path / name).write_text(text)
        if match is None:
            assert KittiCalib.from_file(tmp_path / name).R0_rect[2, 2] == 1.0
            continue
        with pytest.raises(ValueError, match=match):
            KittiCalib.from_file(tmp_path / name)
    (tmp_path / "binary.txt").write_bytes(b"\xff\xfe\x00R0")
    with pytest.raises(ValueError, match=r"path: expected a text calib file, .*binary\.txt"):
        KittiCalib.from_file(tmp_path / "binary.txt")
    with pytest.raises(FileNotFoundError, match=r"missing\.txt"):
        KittiCalib.from_file(tmp_path / "missing.txt")
    with pytest.raises(ValueError, match="path: expected a str or Path, got NoneType"):
        KittiCalib.from_file(None)  # type: ignore[arg-type]


@pytest.mark.parametrize("s", [1e-200, 1e-120, 1e120, 1e200])
def test_box_rejects_sizes_without_a_finite_positive_volume(s):
    with pytest.raises(ValueError, match="size: expected .* a finite positive volume"):
        Box3D([0.0, 0, 0], [s, s, s], 0.3)


def test_iou_at_extreme_scales_and_far_from_the_origin():
    half_shifted = box_iou_3d(Box3D([0.0, 0, 0], [2.0, 1, 1], 0.0), Box3D([1.0, 0, 0], [2.0, 1, 1], 0.0))
    for s in (1e-100, 1e100):  # volumes still representable
        a = Box3D([0.0, 0, 0], [2 * s, s, s], 0.0)
        assert box_iou_3d(a, a) == pytest.approx(1.0)
        assert box_iou_3d(a, Box3D([s, 0, 0], [2 * s, s, s], 0.0)) == pytest.approx(half_shifted)
    a, b = Box3D([0.0, 0, 0], [4.0, 2, 1.5], 0.3), Box3D([0.5, 0, 0], [4.0, 2, 1.5], 0.5)
    c, d = Box3D([0.0, 0, 0], [1.0, 0.8, 1.5], 0.3), Box3D([0.2, 0.1, 0.3], [1.0, 0.8, 1.5], 0.5)
    for s_xy, s_z in ((1e154, 1e-300), (1e-160, 1e300)):  # the volume is representable, the footprint's area not
        scaled = [Box3D(box.center * [s_xy, s_xy, s_z], box.size * [s_xy, s_xy, s_z], box.yaw) for box in (c, d)]
        assert box_iou_3d(scaled[0], scaled[0]) == pytest.approx(1.0)  # was NaN (inf / inf) or 0
        assert box_iou_3d(*scaled) == pytest.approx(box_iou_3d(c, d), rel=1e-9)
    for offset in (1e6, 1e8, 1e10):  # e.g. UTM coordinates
        shifted = [Box3D(box.center + offset, box.size, box.yaw) for box in (a, b)]
        assert box_iou_3d(*shifted) == pytest.approx(box_iou_3d(a, b), rel=1e-6)
    unit = Box3D([0.0, 0, 0], [1.0, 1, 1], 0.0)
    for far in (1e100, 1e300):  # the far box's corners collapse to one point: it must not count as overlapping
        assert box_iou_3d(unit, Box3D([far, far, 0.0], [1.0, 1, 1], 0.2)) == 0.0


@pytest.mark.parametrize(
    ("call", "match"),
    [
        (lambda: ball_query(np.zeros((1, 3)), np.zeros((3, 3)), 0.5, 10**9), r"k: expected Q \* k <= MAX_SAMPLES"),
        (lambda: ball_query(np.zeros((10**4, 3)), np.zeros((3, 3)), 0.5, 10**4), r"k: expected Q \* k <= MAX_SAMPL"),
        (lambda: sample_surface(np.eye(3), [[0, 1, 2]], 10**10, 0), "m: expected an integer >= 1 and <= 10000000"),
        (lambda: resample_indices(5, 10**12, 0), "m: expected an integer >= 1 and <= 10000000"),
        (lambda: resample(np.zeros((5, 3)), MAX_SAMPLES + 1, 0), "m: expected an integer >= 1 and <= 10000000"),
    ],
)
def test_sampling_rejects_huge_counts(call, match):
    with pytest.raises(ValueError, match=match):
        call()


def test_sampling_bounds_leave_ordinary_use_alone():
    assert ball_query(np.zeros((2, 3)), np.zeros((3, 3)), 0.5, 1000).shape == (2, 1000)  # k > N: padded
    assert resample_indices(10**12, 3, 0).shape == (3,)  # a large population is fine: only the output is bounded


@pytest.mark.parametrize(
    "R",
    [np.zeros((3, 3)), 2 * np.eye(3), np.diag([1.0, 1.0, -1.0]), np.eye(3) + 1e-3, rigid(np.zeros((3, 3)), np.ones(3))],
)
def test_rotation_error_rejects_non_rotations(R):
    with pytest.raises(ValueError, match=r"R_est: expected a rotation \(orthonormal within 1e-06, det \+1\)"):
        rotation_error_deg(R, np.eye(3))
    with pytest.raises(ValueError, match=r"R_gt: expected a rotation"):
        rotation_error_deg(np.eye(3), R)


def test_rotation_error_accepts_float32_rotations():
    R = random_rotation(0)
    assert rotation_error_deg(R.astype(np.float32), R) == pytest.approx(0.0, abs=1e-3)


RAGGED = [[1.0, 2.0], [3.0]]


@pytest.mark.parametrize(("call", "name"), [
    (lambda: translation_error(RAGGED, [0, 0, 0]), "t_est"),
    (lambda: translation_error([0, 0, 0], RAGGED), "t_gt"),
    (lambda: rotation_error_deg(RAGGED, np.eye(3)), "R_est"),
    (lambda: sample_surface(np.eye(3), [[0, 1, 2], [0, 1]], 10, 0), "faces"),
    (lambda: kitti_frame_objects(RAGGED, [], None), "velodyne"),
])
def test_ragged_nested_lists_are_a_value_error_naming_the_argument(call, name):
    # numpy's own message ("setting an array element with a sequence") named no argument
    with pytest.raises(ValueError, match=rf"^{name}: expected a numeric array"):
        call()


def test_iou_of_footprints_too_thin_for_float64_is_a_value_error():
    # a 1e-200 x 1e200 footprint has a representable volume and no area in units of its length: IoU was NaN
    thin = Box3D([0.0, 0, 0], [1e-200, 1e200, 1.0], 0.0)
    with pytest.raises(ValueError, match=r"a, b: footprints of sides .* too thin .* expected side ratios under"):
        box_iou_3d(thin, thin)
    long = Box3D([0.0, 0, 0], [1e-100, 1e100, 1.0], 0.0)  # a ratio of 1e200 still measures
    assert box_iou_3d(long, long) == pytest.approx(1.0)


def test_surface_sampling_weights_faces_by_area_at_any_scale():
    # |e1 x e2| overflowed for vertices at 1e100 (area inf): every sample went to the one unit face
    big = np.array([[0, 0, 0], [1e100, 0, 0], [0, 1e100, 0], [5, 5, 5], [6, 5, 5], [5, 6, 5]], float)
    assert np.bincount(sample_surface(big, [[0, 1, 2], [3, 4, 5]], 1000, 0)[1], minlength=2).tolist() == [1000, 0]
    equal = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [5, 5, 5], [6, 5, 5], [5, 6, 5]], float)
    for s in (1e-150, 1.0, 1e140):  # two equal faces: about half the samples each, whatever the unit
        counts = np.bincount(sample_surface(equal * s, [[0, 1, 2], [3, 4, 5]], 4000, 0)[1], minlength=2)
        assert abs(counts[0] - 2000) < 150, (s, counts)


@pytest.mark.parametrize("scale", [1e-300, 1e-150, 1.0, 1e150, 1e300])
def test_naive_fps_picks_the_same_points_at_any_scale(scale):
    # its squared distances underflowed to 0 at 1e-300 ([0, 49, 49, 49, 49]) and overflowed at 1e308
    from model_core.geometry import farthest_point_sampling, farthest_point_sampling_naive

    pts = np.random.default_rng(0).normal(size=(50, 3))
    expected = farthest_point_sampling_naive(pts, 8)
    np.testing.assert_array_equal(farthest_point_sampling_naive(pts * scale, 8), expected)
    np.testing.assert_array_equal(farthest_point_sampling(pts * scale, 8), expected)
    ends = np.array([[1.7e308, 0, 0], [-1.7e308, 0, 0], [0, 0, 0]])
    assert farthest_point_sampling_naive(ends, 3).tolist() == [0, 1, 2]


def test_canonical_frame_overflow_is_a_value_error():
    with pytest.raises(ValueError, match=r"points, box: expected values whose result stays finite"):
        from_canonical([[1e300, 0, 0]], Box3D([0.0, 0, 0], [1e10, 1, 1], 0.0))  # was [inf, nan, nan]
    with pytest.raises(ValueError, match=r"points, box: expected values whose result stays finite"):
        to_canonical([[1e300, 0, 0]], Box3D([0.0, 0, 0], [1e-10, 1, 1], 0.0))


@pytest.mark.parametrize("angle", [float("nan"), float("inf"), -float("inf"), "x", None])
def test_wrap_angle_names_a_bad_angle(angle):
    from model_core.geometry.transforms import wrap_angle

    with pytest.raises(ValueError, match=r"^angle: "):  # NaN came back as NaN, inf gave "math domain error"
        wrap_angle(angle)
