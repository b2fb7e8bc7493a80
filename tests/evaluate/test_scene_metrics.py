"""Facts about the scene metrics on constructed cases: perfect detections give AP 1, half recall gives AP 0.5,
points on a cube are at distance 0, a mesh is its own Chamfer 0 / IoU 1, the paper's form on known offsets."""

from __future__ import annotations

import math

import numpy as np
import pytest
import trimesh

from model_core.evaluate.scene import (
    MIN_POINTS_IN_BOX,
    ap_predictions,
    average_precision,
    detection_ap,
    match_detections,
    mesh_chamfer,
    paper_cd_x1000,
    point_to_mesh_distance,
    point_to_mesh_distance_naive,
    point_to_mesh_distances,
    volumetric_iou,
)
from model_core.pipelines.scene_objects import box_mesh, from_unit_box, grid_points, mesh_from_grid, to_unit_box

BOXES = np.array([[0, 0, 0.5, 1, 1, 1, 0.0], [3, 0, 0.5, 1, 2, 1, 0.3], [0, 3, 0.4, 0.5, 0.5, 0.8, -1.0]])
LABELS = np.array([0, 1, 0])


def test_ap_perfect_detections_is_one():
    gt = [(BOXES, LABELS), (BOXES[:2], LABELS[:2])]
    pred = [(BOXES, LABELS, np.array([0.9, 0.8, 0.7])), (BOXES[:2], LABELS[:2], np.array([0.6, 0.5]))]
    for thr in (0.25, 0.5):
        res = detection_ap(pred, gt, thr, num_classes=3)
        assert res["ap"][0] == pytest.approx(1.0) and res["ap"][1] == pytest.approx(1.0)
        assert math.isnan(res["ap"][2]) and res["mAP"] == pytest.approx(1.0)
        assert res["num_gt"] == [3, 2, 0]


def test_ap_half_recall_is_half():
    gt = [(BOXES[:1], LABELS[:1]), (BOXES[:1], LABELS[:1])]
    pred = [(BOXES[:1], LABELS[:1], np.array([0.9])), (np.zeros((0, 7)), np.zeros(0, int), np.zeros(0))]
    assert detection_ap(pred, gt, 0.25, num_classes=1)["ap"][0] == pytest.approx(0.5)


def test_ap_duplicates_and_misses_are_false_positives():
    shifted = BOXES[:1].copy()
    shifted[0, 0] += 5.0  # far away: a false positive ranked first
    pred = [(np.concatenate([shifted, BOXES[:1], BOXES[:1]]), np.zeros(3, int), np.array([0.9, 0.8, 0.7]))]
    res = detection_ap(pred, [(BOXES[:1], LABELS[:1])], 0.25, num_classes=1)
    assert res["ap"][0] == pytest.approx(0.5)  # recall 1 reached at precision 1/2, the duplicate changes nothing


def _detections(points: np.ndarray) -> tuple:
    """Two boxes of BOXES[:2] labelled 1 and 0 (box 0 mislabelled: its GT class 0 is second with p = 0.4)."""
    probs = np.array([[0.4, 0.6, 0.0], [0.7, 0.2, 0.1]])
    return BOXES[:2], np.array([0.9, 0.5]), probs, points


def test_votenet_protocol_proposes_every_class_and_drops_empty_boxes():
    inside = np.tile(BOXES[0, :3], (MIN_POINTS_IN_BOX, 1))  # enough points in box 0, none in box 1
    det = _detections(inside)
    boxes, labels, scores = ap_predictions(*det, "votenet")
    np.testing.assert_array_equal(boxes, np.repeat(BOXES[:1], 3, axis=0))
    np.testing.assert_array_equal(labels, [0, 1, 2])
    np.testing.assert_allclose(scores, 0.9 * np.array([0.4, 0.6, 0.0]))
    gt = [(BOXES[:1], LABELS[:1])]  # a class-0 object where box 0 is
    assert detection_ap([ap_predictions(*det, "votenet")], gt, 0.25, 3)["ap"][0] == pytest.approx(1.0)
    assert detection_ap([ap_predictions(*det, "argmax")], gt, 0.25, 3)["ap"][0] == pytest.approx(0.0)
    b, lab, sc = ap_predictions(*_detections(inside[:-1]), "votenet")  # one point short: box 0 dropped too
    assert len(b) == len(lab) == len(sc) == 0
    b, lab, sc = ap_predictions(*det, "argmax")
    np.testing.assert_array_equal(lab, [1, 0])
    np.testing.assert_allclose(sc, [0.9 * 0.6, 0.5 * 0.7])
    with pytest.raises(ValueError, match="protocol"):
        ap_predictions(*det, "coco")


def test_average_precision_envelope():
    assert average_precision(np.array([0.5, 0.5, 1.0]), np.array([1.0, 0.5, 2 / 3])) == pytest.approx(
        0.5 + 0.5 * 2 / 3
    )


def test_point_to_mesh_zero_on_cube_and_known_offsets():
    cube = trimesh.creation.box(extents=(1, 1, 1))
    on, _ = trimesh.sample.sample_surface(cube, 500, seed=0)
    assert point_to_mesh_distance(on, cube) == pytest.approx(0.0, abs=1e-5)
    off = np.array([[1.5, 0, 0], [0, 0, 0], [1.0, 1.0, 0.0], [0.5, 0.5, 1.5]])  # face, inside, edge, vertex-ish
    expect = np.array([1.0, 0.5, math.sqrt(0.5), 1.0])
    np.testing.assert_allclose(point_to_mesh_distances(off, cube), expect, atol=1e-5)
    np.testing.assert_allclose(point_to_mesh_distance_naive(off, cube), expect, atol=1e-9)


def test_fast_distance_matches_naive_reference():
    mesh = trimesh.creation.icosphere(subdivisions=2, radius=0.7)
    pts = np.random.default_rng(1).uniform(-1.2, 1.2, (300, 3))
    np.testing.assert_allclose(point_to_mesh_distances(pts, mesh), point_to_mesh_distance_naive(pts, mesh), atol=1e-5)


def test_chamfer_and_iou_of_a_mesh_with_itself_and_a_half():
    cube = trimesh.creation.box(extents=(1, 1, 1))
    assert mesh_chamfer(cube, cube, 2000) == pytest.approx(0.0, abs=1e-5)
    assert volumetric_iou(cube, cube, 20_000) == pytest.approx(1.0)
    half = trimesh.creation.box(extents=(0.5, 1, 1))
    half.apply_translation([-0.25, 0, 0])
    assert volumetric_iou(cube, half, 50_000) == pytest.approx(0.5, abs=0.02)


def test_paper_cd_on_vertices_and_padding():
    box = np.array([0, 0, 0, 1, 1, 1, 0.0])
    verts = np.array([[0.0, 0, 0]])
    pts = np.array([[0.1, 0, 0], [0.0, 0.2, 0], [5, 5, 5]])  # the last is outside the 1.2x box
    assert paper_cd_x1000(pts, box, verts) == pytest.approx(1000 * (0.01 + 0.04) / 2)
    assert paper_cd_x1000(pts, box, verts, pad_to=10) == pytest.approx(1000 * 0.05 / 10)


def test_match_detections_one_to_one_by_score():
    pairs = match_detections(np.concatenate([BOXES, BOXES[:1]]), np.array([0, 1, 0, 0]),
                             np.array([0.5, 0.9, 0.4, 0.8]), BOXES, LABELS)
    assert sorted(pairs) == [(1, 1), (2, 2), (3, 0)]  # detection 0 duplicates 3, which scores higher


def test_unit_box_round_trip_and_meshes():
    box = np.array([1.0, -2.0, 0.5, 0.8, 0.4, 1.2, 0.7])
    pts = np.random.default_rng(0).normal(size=(50, 3))
    np.testing.assert_allclose(from_unit_box(to_unit_box(pts, box), box), pts, atol=1e-12)
    np.testing.assert_allclose(np.abs(to_unit_box(box_mesh(box).vertices, box)), 0.5, atol=1e-12)
    grid = grid_points(24)
    sphere = np.linalg.norm(grid, axis=1) - 0.4  # negative inside
    mesh = mesh_from_grid(sphere, box)
    assert mesh.volume > 0  # outward normals
    unit = mesh_from_grid(sphere)
    assert unit.volume == pytest.approx(4 / 3 * math.pi * 0.4**3, rel=0.05)
    assert mesh.volume == pytest.approx(unit.volume * np.prod(box[3:6]), rel=1e-3)
