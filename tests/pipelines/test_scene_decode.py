"""Facts about the numpy side of the detector: heading bins, decoding inverts the target encoding, 3D NMS, the FPS
indices fed to the graph, and that none of it imports torch."""

from __future__ import annotations

import math
import subprocess
import sys

import numpy as np
import pytest

from model_core.geometry.boxes import Box3D, box_iou_3d
from model_core.pipelines.scene_decode import (
    DecodedBoxes,
    angle_to_class,
    class_to_angle,
    decode_boxes,
    detector_input,
    fps_indices,
    height_above_floor,
    nms_3d,
    select_detections,
    subsample_indices,
)
from model_core.pipelines.scene_objects import coarse_to_fine_values, grid_points, group_object_points, mesh_from_grid

MEAN_SIZES = np.array(
    [[0.726, 1.245, 0.664], [0.579, 0.551, 0.849], [0.338, 1.067, 1.338], [0.894, 1.692, 0.765],
     [0.279, 0.366, 0.456], [0.567, 0.960, 1.000], [0.164, 0.607, 0.476], [0.516, 0.853, 0.439]]
)  # fmt: skip


def test_heading_bins_round_trip():
    angles = np.linspace(-3 * math.pi, 3 * math.pi, 1001)
    cls, res = angle_to_class(angles, 12)
    assert cls.min() >= 0 and cls.max() <= 11
    assert (np.abs(res) <= math.pi / 12 + 1e-12).all()
    back = class_to_angle(cls, res, 12)
    np.testing.assert_allclose(np.cos(back), np.cos(angles), atol=1e-9)
    np.testing.assert_allclose(np.sin(back), np.sin(angles), atol=1e-9)
    assert (back >= -math.pi).all() and (back < math.pi).all()
    assert angle_to_class(np.array([0.0]), 12)[0][0] == 0  # bin 0 is centred on heading 0


@pytest.mark.parametrize("num_bins", [0, -1, 1.5, True])
def test_heading_bins_reject_a_bad_number_of_bins(num_bins):
    with pytest.raises(ValueError, match="num_bins"):
        angle_to_class(np.zeros(3), num_bins)
    with pytest.raises(ValueError, match="num_bins"):
        class_to_angle(np.zeros(3, dtype=np.int64), np.zeros(3), num_bins)


def test_heading_bins_reject_a_nan_angle():  # was: class INT64_MIN
    with pytest.raises(ValueError, match="angle: expected finite"):
        angle_to_class(np.array([0.1, np.nan]), 12)


@pytest.mark.parametrize(("cls", "residual", "match"), [
    (np.array([1]), np.array([np.nan]), "residual: expected finite residuals"),  # was: NaN out
    (None, 0.0, "cls: expected integer bins in"),  # was: NaN out
    (np.array([1.0]), np.array([0.0]), "cls: expected integer bins in .* got dtype float64"),
    (np.array([12]), np.array([0.0]), r"cls: expected integer bins in \[0, 12\), .* values in \[12, 12\]"),
    (np.array([1, 2]), np.array([0.0]), r"residual: expected the shape of cls \(2,\), got \(1,\)"),
    (np.array([1]), np.array(["a"]), "residual: expected numeric residuals"),
])
def test_class_to_angle_rejects_what_angle_to_class_cannot_have_made(cls, residual, match):
    with pytest.raises(ValueError, match=match):
        class_to_angle(cls, residual, 12)


def _one_hot_logits(idx: np.ndarray, n: int) -> np.ndarray:
    out = np.full((len(idx), n), -10.0)
    out[np.arange(len(idx)), idx] = 10.0
    return out


def test_decode_inverts_the_target_encoding():
    """Head outputs built from a box's targets (its bins as one-hot logits, its residuals) decode to that box."""
    from model_core.losses.votenet import scene_targets
    from model_core.nets.votenet import VoteNetConfig

    cfg = VoteNetConfig()
    rng = np.random.default_rng(0)
    k = 8
    cls = np.arange(k)
    boxes = np.concatenate(
        [
            rng.uniform(-3, 3, (k, 3)),
            MEAN_SIZES[cls] * rng.uniform(0.7, 1.3, (k, 3)),
            rng.uniform(-math.pi, math.pi, (k, 1)),
            cls[:, None],
        ],
        axis=1,
    )
    xyz = boxes[:, :3] + 0.01
    t = scene_targets(xyz, np.arange(k), boxes, cfg)
    np.testing.assert_allclose(xyz + t["vote_offset"], boxes[:, :3], atol=1e-5)
    nh, ns = cfg.num_heading_bins, cfg.num_classes
    heading_res = np.zeros((k, nh))
    heading_res[np.arange(k), t["heading_class"]] = t["heading_residual"]
    size_res = rng.normal(size=(k, ns, 3))  # the other classes' residuals must not matter
    size_res[np.arange(k), t["size_class"]] = t["size_residual"]
    dec = decode_boxes(
        center=t["box_center"],
        heading_scores=_one_hot_logits(t["heading_class"], nh),
        heading_residuals=heading_res,
        size_scores=_one_hot_logits(t["size_class"], ns),
        size_residuals=size_res,
        sem_scores=_one_hot_logits(t["sem_class"], ns),
        objectness=_one_hot_logits(np.ones(k, dtype=int), 2),
        mean_sizes=np.asarray(cfg.mean_sizes),
    )
    np.testing.assert_allclose(dec.center, boxes[:, :3], atol=1e-5)
    np.testing.assert_allclose(dec.size, boxes[:, 3:6], atol=1e-5)
    np.testing.assert_allclose(np.cos(dec.heading - boxes[:, 6]), 1.0, atol=1e-9)
    np.testing.assert_array_equal(dec.label, cls)
    assert (dec.score > 0.99).all() and (dec.class_prob > 0.99).all()
    assert dec.boxes.shape == (k, 7)


def _decode_args(p: int = 4) -> dict[str, np.ndarray]:
    return dict(
        center=np.zeros((p, 3)), heading_scores=np.zeros((p, 12)), heading_residuals=np.zeros((p, 12)),
        size_scores=np.zeros((p, 8)), size_residuals=np.zeros((p, 8, 3)), sem_scores=np.zeros((p, 8)),
        objectness=np.zeros((p, 2)), mean_sizes=MEAN_SIZES.copy(),
    )  # fmt: skip


def test_decode_rejects_mismatched_shapes():
    p = 4
    args = _decode_args(p)
    assert len(decode_boxes(**args).score) == p
    with pytest.raises(ValueError, match="size_residuals: expected shape"):
        decode_boxes(**{**args, "size_residuals": np.zeros((p, 8))})
    with pytest.raises(ValueError, match="objectness: expected shape"):
        decode_boxes(**{**args, "objectness": np.zeros((p + 1, 2))})


@pytest.mark.parametrize(
    "name", ["center", "heading_scores", "heading_residuals", "size_scores", "size_residuals", "sem_scores",
             "objectness", "mean_sizes"],
)  # fmt: skip
def test_decode_rejects_non_finite_values(name):  # was: NaN scores or sizes passed through
    args = _decode_args()
    args[name].reshape(-1)[1] = np.nan
    with pytest.raises(ValueError, match=f"{name}: expected finite"):
        decode_boxes(**args)


@pytest.mark.parametrize("min_size", [-1.0, 0.0, np.nan, True, "small"])
def test_decode_rejects_a_min_size_that_is_not_positive(min_size):  # was: negative or NaN sizes
    with pytest.raises(ValueError, match="min_size"):
        decode_boxes(**_decode_args(), min_size=min_size)


def test_nms_removes_a_duplicate_and_keeps_a_disjoint_box():
    a = np.array([0.0, 0.0, 0.5, 1.0, 0.8, 1.0, 0.3])
    dup = a + np.array([0.05, -0.03, 0.0, 0.05, 0.0, 0.0, 0.05])
    far = np.array([3.0, 0.0, 0.5, 1.0, 0.8, 1.0, 0.0])
    assert box_iou_3d(Box3D.from_array(a), Box3D.from_array(dup)) > 0.25
    keep = nms_3d(np.stack([dup, far, a]), np.array([0.8, 0.5, 0.9]), iou=0.25)
    np.testing.assert_array_equal(keep, [2, 1])  # by descending score; the duplicate is gone
    # per-class NMS: the same overlap with different labels keeps both
    keep = nms_3d(np.stack([dup, far, a]), np.array([0.8, 0.5, 0.9]), iou=0.25, labels=np.array([1, 0, 0]))
    np.testing.assert_array_equal(keep, [2, 0, 1])
    assert nms_3d(np.zeros((0, 7)), np.zeros(0)).shape == (0,)


def test_nms_labels_must_be_class_ids():
    boxes = np.array([[0, 0, 0, 1, 1, 1, 0], [0.05, 0, 0, 1, 1, 1, 0], [5, 5, 0, 1, 1, 1, 0]], dtype=float)
    scores = np.array([0.9, 0.8, 0.7])
    assert nms_3d(boxes, scores, 0.25, labels=np.array([1, 1, 0])).tolist() == [0, 2]
    with pytest.raises(ValueError, match="labels: expected integer class ids, got dtype float64"):
        nms_3d(boxes, scores, 0.25, labels=[np.nan, np.nan, 0])  # kept both overlapping boxes


def test_nms_rejects_bad_input():
    with pytest.raises(ValueError, match=r"boxes: expected a \(K, 7\)"):
        nms_3d(np.zeros((3, 8)), np.zeros(3))
    with pytest.raises(ValueError, match="scores: expected shape"):
        nms_3d(np.zeros((3, 7)), np.zeros(2))


A_BOX = [0.0, 0.0, 0.5, 1.0, 0.8, 1.0, 0.3]


@pytest.mark.parametrize(
    ("boxes", "scores", "iou", "match"),
    [
        ([[np.nan, 0, 0.5, 1, 0.8, 1, 0.3]], [0.9], 0.25, "boxes: expected finite"),
        ([[0, 0, 0.5, 0.0, 0.8, 1, 0.3]], [0.9], 0.25, "boxes: expected sizes"),
        ([[0, 0, 0.5, 1.0, -0.8, 1, 0.3]], [0.9], 0.25, "boxes: expected sizes"),
        ([A_BOX], [np.nan], 0.25, "scores: expected finite"),
        ([A_BOX], [0.9], "a", "iou: expected a number"),
        ([A_BOX], [0.9], np.nan, "iou: expected a finite number"),
        ([A_BOX], [0.9], 1.5, "iou: expected a threshold"),
    ],
)
def test_nms_rejects_non_finite_or_flat_boxes_and_a_bad_threshold(boxes, scores, iou, match):
    with pytest.raises(ValueError, match=match):
        nms_3d(np.array(boxes, dtype=np.float64), np.array(scores), iou=iou)


def test_subsample_indices_checks_its_arguments():
    with pytest.raises(ValueError, match="n: expected an integer"):
        subsample_indices(0, 5, np.random.default_rng(0))
    with pytest.raises(ValueError, match="m: expected an integer"):
        subsample_indices(5, 2.0, np.random.default_rng(0))
    with pytest.raises(ValueError, match="rng"):
        subsample_indices(5, 3, "rng")
    np.testing.assert_array_equal(subsample_indices(5, 8, 3), subsample_indices(5, 8, np.random.default_rng(3)))


@pytest.mark.parametrize("percentile", ["x", 150.0, np.nan])
def test_height_above_floor_checks_the_percentile(percentile):
    with pytest.raises(ValueError, match="percentile"):
        height_above_floor(np.zeros((4, 3)), percentile)


def test_fps_indices_are_an_fps_and_pad_small_clouds():
    from model_core.geometry.sampling import farthest_point_sampling_naive

    xyz = np.random.default_rng(1).uniform(0, 2, (500, 3))
    idx = fps_indices(xyz, 64)
    assert idx.shape == (64,) and idx.dtype == np.int64
    np.testing.assert_array_equal(idx, farthest_point_sampling_naive(xyz, 64, start_index=int(idx[0])))
    small = fps_indices(xyz[:10], 32)
    assert small.shape == (32,) and set(small.tolist()) == set(range(10))
    np.testing.assert_array_equal(small[10:20], small[:10])  # cycles its FPS order


def test_height_above_floor():
    z = np.linspace(-0.2, 2.0, 1000)
    h = height_above_floor(np.stack([np.zeros_like(z), np.zeros_like(z), z], axis=1))
    assert h.shape == (1000, 1) and h.dtype == np.float32
    assert np.mean(h < 0) == pytest.approx(0.01, abs=0.002)


def test_scene_decode_does_not_import_torch():
    code = "import sys, model_core.pipelines.scene_decode; print('torch' in sys.modules)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "False"


def _field(q: np.ndarray) -> np.ndarray:
    """tanh of a signed distance: a sphere and a 6 cm slab, negative inside."""
    sphere = np.linalg.norm(q - [0.05, 0.0, 0.0], axis=1) - 0.3
    slab = np.maximum(np.abs(q[:, 2] + 0.2) - 0.03, np.abs(q[:, :2]).max(axis=1) - 0.4)
    return np.tanh(10 * np.minimum(sphere, slab))


@pytest.mark.parametrize("resolution", [32, 48])
def test_coarse_to_fine_gives_the_dense_mesh_with_fewer_queries(resolution):
    from model_core.pipelines.scene_objects import coarse_to_fine_values, grid_points, mesh_from_grid

    dense = _field(grid_points(resolution))
    values, queries = coarse_to_fine_values(_field, resolution)
    assert queries < 0.6 * resolution**3
    assert np.array_equal(values < 0, dense < 0)
    a, b = mesh_from_grid(dense), mesh_from_grid(values)
    assert len(a.faces) > 0
    np.testing.assert_allclose(b.vertices, a.vertices, atol=1e-6)
    np.testing.assert_array_equal(b.faces, a.faces)


def test_mesh_from_grid_rejects_non_finite_values():  # was: an empty mesh, as if the values did not cross 0
    from model_core.pipelines.scene_objects import grid_points, mesh_from_grid

    values = _field(grid_points(16))
    assert len(mesh_from_grid(values).faces) > 0
    values[7] = np.nan
    with pytest.raises(ValueError, match="values: expected finite"):
        mesh_from_grid(values)


def test_coarse_to_fine_at_or_below_the_coarse_size_is_dense():
    from model_core.pipelines.scene_objects import coarse_to_fine_values, grid_points

    values, queries = coarse_to_fine_values(_field, 8, coarse=8)
    assert queries == 512 and np.array_equal(values, _field(grid_points(8)).astype(np.float32))


def test_coarse_to_fine_dilation_widens_the_exact_band():
    """More dilation: more queries, a superset of exactly evaluated points; every exact point is the field's value."""
    from model_core.pipelines.scene_objects import coarse_to_fine_values, grid_points

    dense = _field(grid_points(32)).astype(np.float32)
    exact, queries = {}, {}
    for d in (0, 1, 2):
        values, queries[d] = coarse_to_fine_values(_field, 32, dilate=d)
        exact[d] = np.isclose(values, dense, atol=0, rtol=0)
    assert queries[0] < queries[1] < queries[2] <= 32**3
    assert np.all(exact[1][exact[0]]) and np.all(exact[2][exact[1]])
    assert np.array_equal(coarse_to_fine_values(_field, 32, dilate=0)[0] < 0, dense < 0)  # smooth field: same signs
    with pytest.raises(ValueError, match="dilate"):
        coarse_to_fine_values(_field, 32, dilate=-1)


def _thin_plate(q: np.ndarray) -> np.ndarray:
    """A sphere with a 2 cm plate through its side: thinner than a 16^3 cell, so the coarse grid misses most of it."""
    sphere = np.linalg.norm(q - np.array([0.1, 0.0, 0.0]), axis=1) - 0.3
    plate = np.maximum(np.abs(q[:, 2] + 0.2) - 0.01, np.abs(q[:, :2]).max(axis=1) - 0.4)
    return np.tanh(10 * np.minimum(sphere, plate))


def test_growing_the_band_follows_the_fine_surface_out_of_it():
    """Where the fine surface leaves the coarse band, growing it finds the rest: the dense grid's signs, with fewer
    queries than a fixed 1-cell margin (which still misses part of the plate)."""
    from model_core.pipelines.scene_objects import coarse_to_fine_values, grid_points

    dense = _thin_plate(grid_points(32)).astype(np.float32)
    fixed, n_fixed = coarse_to_fine_values(_thin_plate, 32, dilate=0)
    margin, n_margin = coarse_to_fine_values(_thin_plate, 32, dilate=1)
    grown, n_grown = coarse_to_fine_values(_thin_plate, 32, dilate=0, grow=True)
    assert np.sum((fixed < 0) != (dense < 0)) > 0 and np.sum((margin < 0) != (dense < 0)) > 0
    assert np.array_equal(grown < 0, dense < 0)
    assert n_fixed < n_grown < n_margin
    exact = np.isclose(grown, dense, atol=0, rtol=0)
    assert np.all(exact[np.isclose(fixed, dense, atol=0, rtol=0)])  # grown from the fixed band, never shrunk


def _proposals() -> DecodedBoxes:
    """Three proposals: 0 and 1 on the same seat (IoU 0.78) with different labels, 2 far away."""
    center = np.array([[0.0, 0.0, 0.4], [0.1, 0.0, 0.4], [3.0, 0.0, 0.4]])
    size = np.full((3, 3), 0.8)
    probs = np.array([[0.05, 0.9, 0.025, 0.025], [0.4, 0.05, 0.05, 0.5], [0.05, 0.9, 0.025, 0.025]])
    return DecodedBoxes(center, size, np.zeros(3), np.array([1, 3, 1]), np.array([0.9, 0.95, 0.6]),
                        probs[np.arange(3), [1, 3, 1]], probs)


def test_select_detections_scores_and_class_agnostic_suppression():
    dec, feats = _proposals(), np.arange(6.0).reshape(3, 2)
    served = select_detections(dec, feats, 0.0, 10, 0.25)  # objectness x class, class-agnostic
    np.testing.assert_allclose(served["scores"], [0.81, 0.54])  # 1 (0.475) is suppressed by 0 (0.81)
    np.testing.assert_array_equal(served["labels"], [1, 1])
    np.testing.assert_array_equal(served["features"], feats[[0, 2]])
    np.testing.assert_allclose(served["objectness"] * served["class_prob"], served["scores"])
    per_class = select_detections(dec, feats, 0.0, 10, 0.25, score="objectness", per_class_nms=True)
    np.testing.assert_allclose(per_class["scores"], [0.95, 0.9, 0.6])  # other labels do not suppress
    assert len(select_detections(dec, feats, 0.6, 10, 0.25)["scores"]) == 1  # threshold on the served score
    assert len(select_detections(dec, feats, 0.0, 1, 0.25, per_class_nms=True)["scores"]) == 1  # the cap


def test_select_detections_rejects_an_unknown_score():
    with pytest.raises(ValueError, match="score: expected one of"):
        select_detections(_proposals(), np.zeros((3, 2)), 0.0, 10, 0.25, score="confidence")


@pytest.mark.parametrize(("call", "match"), [
    # sizes that would ask for terabytes: refused by their bound, not by a MemoryError
    (lambda: subsample_indices(10, 10**12, 0), r"m: expected an integer >= 1 and <= 10000000"),
    (lambda: fps_indices(np.random.default_rng(0).random((10, 3)), 10**12), r"m: expected an integer >= 1 and <="),
    (lambda: group_object_points(np.zeros((5, 3)), [0, 0, 0, 1, 1, 1, 0], 10**11), r"num_points: expected .* <="),
    (lambda: grid_points(10**4), r"resolution: expected an integer >= 2 and <= 512"),
    (lambda: grid_points(2, "0.5"), r"extent: expected a number, got '0.5'"),
    (lambda: grid_points(2, 1e39), r"extent: expected a half-size <= 1e\+06"),
    # the decoder's values through coarse_to_fine_values: a function, one finite value per query
    (lambda: coarse_to_fine_values(None, 8), r"fn: expected a function of \(M, 3\) query points, got NoneType"),
    (lambda: coarse_to_fine_values(lambda q: np.full(len(q), np.nan), 8), r"fn: expected finite decoder values"),
    (lambda: coarse_to_fine_values(lambda q: np.zeros(3), 8), r"fn: expected 64 values \(one per query point\)"),
    # mesh_from_grid checks its extent and box whether or not the values cross 0
    (lambda: mesh_from_grid(np.linspace(-1, 1, 27), None, float("nan")), r"extent: expected a finite number"),
    (lambda: mesh_from_grid(np.linspace(-1, 1, 27), None, 0.0), r"extent: expected a positive number"),
    (lambda: mesh_from_grid(np.ones(27), "garbage"), r"box: expected a numeric array"),
    # the detector's input: xyz validated, rgb (N, 3) colours in [0, 255]
    (lambda: detector_input([[0, 0, 0]], None, 1)[0].shape == (1, 4) and detector_input([[0, 0]], None, 1),
     r"xyz: expected an \(N, 3\) array"),
    (lambda: detector_input(np.zeros((4, 3)), np.zeros((4, 2)), 2), r"rgb: expected an \(N, 3\) array"),
    (lambda: detector_input(np.zeros((4, 3)), np.full((4, 3), np.nan), 2), r"rgb: expected finite values"),
    (lambda: detector_input(np.zeros((4, 3)), np.full((3, 3), 9.0), 2), r"rgb: expected \(4, 3\) colours"),
    (lambda: detector_input(np.zeros((4, 3)), np.full((4, 3), 300.0), 2), r"rgb: expected \(4, 3\) colours in \[0"),
    # select_detections: a negative cap dropped boxes from the end, a NaN threshold kept none, short features were an
    # IndexError
    (lambda: select_detections(_proposals(), np.zeros((3, 2)), 0.0, -1, 0.25), r"max_objects: expected an integer"),
    (lambda: select_detections(_proposals(), np.zeros((3, 2)), 0.0, 1.5, 0.25), r"max_objects: expected an integer"),
    (lambda: select_detections(_proposals(), np.zeros((3, 2)), np.nan, 5, 0.25), r"score_threshold: expected a fin"),
    (lambda: select_detections(_proposals(), np.zeros((2, 2)), 0.0, 5, 0.25), r"features: expected a \(3, C_f\)"),
    (lambda: select_detections(tuple(_proposals()), np.zeros((3, 2)), 0.0, 5, 0.25), r"dec: expected a DecodedBoxes"),
    # text where numbers belong: numpy's own "could not convert string to float" named no argument
    (lambda: nms_3d([["a"] * 7], [0.9]), r"boxes: expected an array of real numbers"),
    (lambda: nms_3d([A_BOX], ["a"]), r"scores: expected an array of real numbers"),
    (lambda: angle_to_class(["a"], 12), r"angle: expected an array of real numbers"),
    (lambda: decode_boxes(**{**_decode_args(), "heading_scores": [["a"] * 12] * 4}), r"heading_scores: expected an"),
    (lambda: decode_boxes(**{**_decode_args(), "sem_scores": [["a"] * 8] * 4}), r"sem_scores: expected an array"),
    # class mean sizes <= 0 gave every box min_size, silently
    (lambda: decode_boxes(**{**_decode_args(), "mean_sizes": -MEAN_SIZES}), r"mean_sizes: expected class mean sizes"),
])
def test_scene_helpers_refuse_bad_input_with_a_value_error_naming_it(call, match):
    with pytest.raises(ValueError, match=match):
        call()


def test_decode_takes_the_size_from_the_size_class_and_class_prob_from_the_label():
    """Size = the *size* head's best class mean + its residual, even where the semantic head prefers another class;
    class_prob = softmax(sem_scores)[label] (one-hot logits, as in the test above, cannot tell these apart)."""
    args = _decode_args(2)
    args["size_scores"][:, 5] = 3.0  # size class 5 ...
    args["sem_scores"] = np.array([[0.0, 2.0, 1.0, 0, 0, 0, 0, 0], [1.5, 0, 0, 0, 0, 0, 0, 0.5]])  # ... labels 1, 0
    args["size_residuals"][:, 5] = [0.1, -0.05, 0.2]
    args["size_residuals"][:, 1] = 5.0  # the label's residual and mean must not be used
    args["size_residuals"][:, 0] = 5.0
    dec = decode_boxes(**args)
    np.testing.assert_allclose(dec.size, np.tile(MEAN_SIZES[5] + [0.1, -0.05, 0.2], (2, 1)))
    np.testing.assert_array_equal(dec.label, [1, 0])
    sem = np.exp(args["sem_scores"]) / np.exp(args["sem_scores"]).sum(axis=1, keepdims=True)
    np.testing.assert_allclose(dec.class_probs, sem)
    np.testing.assert_allclose(dec.class_prob, sem[[0, 1], [1, 0]])
    np.testing.assert_allclose(dec.score, 0.5)  # objectness logits (0, 0)


def test_nms_suppresses_only_an_iou_above_the_threshold():
    """At threshold 0 any overlap suppresses, touching boxes (IoU 0) do not; at 1 nothing is suppressed."""
    a = np.array([0.0, 0.0, 0.5, 1.0, 1.0, 1.0, 0.0])
    touching, overlapping = a + [1.0, 0, 0, 0, 0, 0, 0], a + [0.99, 0, 0, 0, 0, 0, 0]
    np.testing.assert_array_equal(nms_3d(np.stack([a, touching]), np.array([0.9, 0.8]), 0.0), [0, 1])
    np.testing.assert_array_equal(nms_3d(np.stack([a, overlapping]), np.array([0.9, 0.8]), 0.0), [0])
    np.testing.assert_array_equal(nms_3d(np.stack([a, a]), np.array([0.8, 0.9]), 1.0), [1, 0])
    # corners overlapping diagonally (centres 1.27 apart: beyond the half sides, within the half diagonals) are
    # still a pair the pre-filter must hand to the exact IoU
    corner = a + [0.9, 0.9, 0, 0, 0, 0, 0]
    assert box_iou_3d(Box3D.from_array(a), Box3D.from_array(corner)) > 0
    np.testing.assert_array_equal(nms_3d(np.stack([a, corner]), np.array([0.9, 0.8]), 0.0), [0])


def test_unit_box_frame_is_the_synthetic_scenes_object_frame():
    """The convention end to end, against the synthetic ground truth (``synth.scenes``: an object's mesh is its
    ``build_furniture`` mesh, of tight bounds +-size / 2, turned by the heading about +z and moved to the centre):
    ``to_unit_box`` of the scene mesh is the canonical mesh / size (the unit box the prior was trained in) and
    ``from_unit_box`` puts it back, for turned, asymmetric objects. A sign error in the heading made in both
    directions passes every round trip and turns each mesh (and each object's grouped points) the wrong way."""
    from model_core.geometry.boxes import Box3D
    from model_core.pipelines.scene_objects import box_mesh, from_unit_box, to_unit_box
    from model_core.synth.furniture import build_furniture
    from model_core.synth.scenes import make_scene

    objects = [o for o in make_scene(9_000_000).objects if abs(math.sin(2 * o.heading)) > 0.2]
    assert len(objects) >= 3 and {o.cls for o in objects} & {"chair", "sofa", "table"}
    for o in objects:
        box = np.r_[o.center, o.size, o.heading]
        unit = build_furniture(o.params).vertices / np.asarray(o.params.size)
        np.testing.assert_allclose(to_unit_box(o.mesh.vertices, box), unit, atol=1e-9)
        np.testing.assert_allclose(from_unit_box(unit, box), o.mesh.vertices, atol=1e-9)
        # the box mesh is the geometry's box: its vertices are Box3D's corners
        corners = Box3D.from_array(box).corners()
        verts = box_mesh(box).vertices
        assert np.abs(verts[:, None] - corners[None]).sum(-1).min(axis=1).max() < 1e-9
        # and the grouped points of the object's own surface land in the unit box
        pts = group_object_points(o.mesh.vertices, box, 256, 1.0, 0)
        assert (np.abs(pts) <= 0.5 + 1e-6).all()
