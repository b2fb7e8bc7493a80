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
    # a duplicate ranked before full recall counts: TP(gt 0), its duplicate, TP(gt 1) -> precision 1 at recall
    # 1/2, then 2/3 at recall 1: AP = 0.5 + 0.5 x 2/3 (a duplicate ignored would give 1.0)
    two = BOXES[:2]
    pred = [(np.concatenate([two[:1], two[:1], two[1:]]), np.zeros(3, int), np.array([0.9, 0.8, 0.7]))]
    res = detection_ap(pred, [(two, np.zeros(2, int))], 0.25, num_classes=1)
    assert res["ap"][0] == pytest.approx(0.5 + 0.5 * 2 / 3)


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
    # a concentric cube of side 1.2: inner -> outer is 0.1 everywhere; outer -> inner is 0.1 on the faces' middle
    # and grows towards their edges, 0.10490 on average (integrated on a grid): (0.1 + 0.10490) / 2
    assert mesh_chamfer(cube, trimesh.creation.box(extents=(1.2,) * 3), 20_000) == pytest.approx(0.10245, abs=5e-4)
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


def _exact_intersection_volume(a, b) -> float:
    """Volume of the intersection of two oriented boxes as a convex polytope: the 12 half-spaces of their faces
    intersected by scipy (Qhull), independent of the BEV clipping in ``box_iou_3d``."""
    from scipy.optimize import linprog
    from scipy.spatial import ConvexHull, HalfspaceIntersection

    rows = []
    for box in (a, b):
        for axis in range(3):
            n = box.rotation[:, axis]
            c, h = float(box.center @ n), float(box.size[axis]) / 2
            rows += [[*n, -(c + h)], [*(-n), c - h]]  # n.x <= c + h and -n.x <= -(c - h)
    hs = np.array(rows)
    norm = np.linalg.norm(hs[:, :3], axis=1)
    # Chebyshev centre: a strictly interior point, or none when the intersection has no volume
    lp = linprog([0, 0, 0, -1], A_ub=np.hstack([hs[:, :3], norm[:, None]]), b_ub=-hs[:, 3],
                 bounds=[(None, None)] * 3 + [(0, None)])
    if not lp.success or lp.x[3] < 1e-9:
        return 0.0
    return float(ConvexHull(HalfspaceIntersection(hs, lp.x[:3]).intersections).volume)


def test_box_iou_3d_matches_exact_polytope_intersection():
    """Oriented 3D IoU against the exact volume of the two boxes' intersection polytope on random pairs: far
    apart, overlapping, turned by multiples of 90 degrees, nested, and far from the origin."""
    from model_core.geometry.boxes import Box3D, box_iou_3d

    rng = np.random.default_rng(0)
    for t in range(240):
        offset = rng.uniform(-1, 1, 3) * (1e4 if t % 6 == 5 else 1.0)
        a = Box3D(offset + rng.uniform(-1, 1, 3), rng.uniform(0.1, 2, 3), rng.uniform(-7, 7))
        kind = t % 4
        if kind == 0:
            b = Box3D(offset + rng.uniform(-1, 1, 3), rng.uniform(0.1, 2, 3), rng.uniform(-7, 7))
        elif kind == 1:
            b = Box3D(a.center + rng.normal(0, 0.05, 3), a.size * rng.uniform(0.8, 1.2, 3), a.yaw + rng.normal(0, 0.1))
        elif kind == 2:
            b = Box3D(a.center + rng.normal(0, 0.3, 3), rng.uniform(0.1, 2, 3), a.yaw + math.pi / 2 * rng.integers(4))
        else:
            b = Box3D(a.center, a.size * 0.5, a.yaw + rng.uniform(-3, 3))
        inter = _exact_intersection_volume(a, b)
        expect = inter / (np.prod(a.size) + np.prod(b.size) - inter)
        assert box_iou_3d(a, b) == pytest.approx(expect, abs=1e-7)


def _votenet_eval_det_cls(pred, gt, c: int, thr: float) -> float:
    """VoteNet's ``eval_det_cls`` + ``voc_ap`` (all points), transcribed loop by loop: detections of class ``c``
    by descending score; each takes the GT box of its scene with the highest IoU (used or not); a TP when that IoU
    > thr and the box is still free, else a FP."""
    from model_core.geometry.boxes import Box3D, box_iou_3d

    recs = [{"bbox": [b for b, lab in zip(*g, strict=True) if lab == c]} for g in gt]
    npos = sum(len(r["bbox"]) for r in recs)
    for r in recs:
        r["det"] = [False] * len(r["bbox"])
    dets = [(s, b, sc) for s, (bs, ls, ss) in enumerate(pred) for b, lab, sc in zip(bs, ls, ss, strict=True)
            if lab == c]
    order = np.argsort(-np.array([d[2] for d in dets]), kind="stable")
    tp, fp = np.zeros(len(dets)), np.zeros(len(dets))
    for d, j in enumerate(order):
        s, bb, _ = dets[j]
        ovmax, jmax = -np.inf, -1
        for k, g in enumerate(recs[s]["bbox"]):
            iou = box_iou_3d(Box3D.from_array(bb), Box3D.from_array(g))
            if iou > ovmax:
                ovmax, jmax = iou, k
        if ovmax > thr and not recs[s]["det"][jmax]:
            tp[d], recs[s]["det"][jmax] = 1.0, True
        else:
            fp[d] = 1.0
    tp, fp = np.cumsum(tp), np.cumsum(fp)
    rec, prec = tp / npos, tp / np.maximum(tp + fp, np.finfo(np.float64).eps)
    mrec, mpre = np.concatenate(([0.0], rec, [1.0])), np.concatenate(([0.0], prec, [0.0]))
    for i in range(len(mpre) - 1, 0, -1):
        mpre[i - 1] = max(mpre[i - 1], mpre[i])
    i = np.flatnonzero(mrec[1:] != mrec[:-1])
    return float(((mrec[i + 1] - mrec[i]) * mpre[i + 1]).sum())


def test_detection_ap_matches_votenet_eval_det_on_random_scenes():
    """Per-class AP and mAP against the transcription of VoteNet's evaluation, on random scenes with noisy copies
    of the GT (duplicates included), false positives, tied scores, scenes without GT of a class and a class
    without any GT (NaN, left out of the mean)."""
    rng = np.random.default_rng(1)
    nc = 4
    for trial in range(60):
        pred, gt = [], []
        spread = 3.0 if trial % 2 else 1.0  # crowded rooms: a detection's best GT box is often taken already
        for _ in range(rng.integers(1, 4)):
            k = int(rng.integers(0, 5))
            g = np.column_stack([rng.uniform(0, spread, (k, 2)), rng.uniform(0.3, 0.6, k),
                                 rng.uniform(0.4, 1.2, (k, 3)), rng.uniform(-3, 3, k)])
            gl = rng.integers(0, nc - 1, k)  # class nc - 1 never has GT
            p = [row + np.r_[rng.normal(0, 0.15, 3), rng.normal(0, 0.1, 3), rng.normal(0, 0.2)]
                 for row in g for _ in range(rng.integers(0, 3))]
            p += [np.r_[rng.uniform(0, 3, 2), 0.5, rng.uniform(0.4, 1.2, 3), 0.0] for _ in range(rng.integers(0, 3))]
            p = np.array(p).reshape(-1, 7)
            p[:, 3:6] = np.abs(p[:, 3:6]) + 0.05
            pred.append((p, rng.integers(0, nc, len(p)), np.round(rng.uniform(0, 1, len(p)), 1)))
            gt.append((g, gl))
        for thr in (0.25, 0.5):
            res = detection_ap(pred, gt, thr, nc)
            expect = [_votenet_eval_det_cls(pred, gt, c, thr) if res["num_gt"][c] else math.nan for c in range(nc)]
            np.testing.assert_allclose(res["ap"], expect, atol=1e-12)
            valid = [e for e in expect if not math.isnan(e)]
            assert math.isnan(res["ap"][nc - 1])
            if valid:
                assert res["mAP"] == pytest.approx(float(np.mean(valid)), abs=1e-12)


def test_detection_ap_a_duplicate_whose_best_gt_is_taken_is_a_false_positive():
    """VoteNet's rule: a detection is matched to the GT box it overlaps most; if that box is taken it is a false
    positive, even when it also overlaps another, free GT box above the threshold."""
    from model_core.geometry.boxes import Box3D, box_iou_3d

    gt = np.array([[0.0, 0, 0.4, 0.6, 0.6, 0.8, 0], [0.5, 0, 0.4, 0.6, 0.6, 0.8, 0]])
    dup = np.array([[0.2, 0, 0.4, 0.6, 0.6, 0.8, 0]])  # closer to GT 0 than to GT 1, above 0.25 with both
    i0, i1 = (box_iou_3d(Box3D.from_array(dup[0]), Box3D.from_array(g)) for g in gt)
    assert i0 > i1 > 0.25
    pred = [(np.concatenate([gt[:1], dup]), np.zeros(2, int), np.array([0.9, 0.8]))]
    res = detection_ap(pred, [(gt, np.zeros(2, int))], 0.25, num_classes=1)
    assert res["ap"][0] == pytest.approx(_votenet_eval_det_cls(pred, [(gt, np.zeros(2, int))], 0, 0.25))
    assert res["ap"][0] == pytest.approx(0.5)  # recall 1/2 at precision 1, never more


def test_ap_match_needs_iou_strictly_above_the_threshold_and_match_detections_at_or_above():
    """VoteNet's rule (``ovmax > ovthresh``) against boxes of IoU exactly 0.5 and 0.25 (a box and its half / quarter
    height, computed exactly); the shape evaluation's ``match_detections`` takes IoU >= its threshold."""
    gt = np.array([[0.3, -0.2, 0.5, 2.0, 2.0, 2.0, 0.0]])
    for height, iou in ((1.0, 0.5), (0.5, 0.25)):
        det = gt.copy()
        det[0, 5] = height
        pred = [(det, np.zeros(1, int), np.array([0.9]))]
        assert detection_ap(pred, [(gt, np.zeros(1, int))], iou, 1)["ap"][0] == 0.0
        assert detection_ap(pred, [(gt, np.zeros(1, int))], iou - 1e-9, 1)["ap"][0] == pytest.approx(1.0)
        assert match_detections(det, np.zeros(1, int), np.array([0.9]), gt, np.zeros(1, int), iou) == [(0, 0)]


def test_votenet_protocol_keeps_each_class_score_with_its_box_and_label():
    """Two boxes with points inside: every (box, class) candidate carries objectness(box) x p(class | box)."""
    points = np.concatenate([np.tile(BOXES[0, :3], (MIN_POINTS_IN_BOX, 1)), np.tile(BOXES[1, :3], (9, 1))])
    probs = np.array([[0.4, 0.6, 0.0], [0.7, 0.2, 0.1]])
    boxes, labels, scores = ap_predictions(BOXES[:2], np.array([0.9, 0.5]), probs, points, "votenet")
    for box, label, score in zip(boxes, labels, scores, strict=True):
        k = int(np.flatnonzero((BOXES[:2] == box).all(axis=1))[0])
        assert score == pytest.approx([0.9, 0.5][k] * probs[k, label])
    assert sorted(zip(labels.tolist(), np.round(scores, 6).tolist(), strict=True)) == sorted(
        [(0, 0.36), (1, 0.54), (2, 0.0), (0, 0.35), (1, 0.1), (2, 0.05)])


_GOOD = (BOXES[:1], np.zeros(1, int), np.array([0.9]))


@pytest.mark.parametrize(("pred", "gt", "kwargs", "match"), [
    ([_GOOD], [(BOXES[:1], LABELS[:1])], {"num_classes": 0}, "num_classes: expected an integer >= 1"),
    ([_GOOD], [(BOXES[:1], LABELS[:1])], {"num_classes": 1.5}, "num_classes: expected an integer"),  # TypeError
    ([_GOOD], [(BOXES[:1], LABELS[:1])], {"iou_threshold": np.nan}, "iou_threshold: expected a finite"),  # AP 0
    ([_GOOD], [(BOXES[:1], LABELS[:1])], {"iou_threshold": 2.0}, r"iou_threshold: expected a number in \[0, 1\]"),
    ([(BOXES[:1], np.zeros(2, int), np.array([0.9]))], [(BOXES[:1], LABELS[:1])], {},
     r"pred\[0\] labels: expected shape \(1,\)"),  # was: IndexError
    ([(BOXES[:1], np.zeros(1, int), np.zeros(0))], [(BOXES[:1], LABELS[:1])], {}, r"pred\[0\] scores"),
    ([(BOXES[:1], np.zeros(1, int), np.array([np.nan]))], [(BOXES[:1], LABELS[:1])], {},
     r"pred\[0\] scores: expected finite"),  # was: ranked anywhere
    ([(np.ones((7, 8)), np.zeros(7, int), np.ones(7))], [(BOXES[:1], LABELS[:1])], {},
     r"pred\[0\] boxes: expected an \(N, 7\) array"),  # was: reshaped into 8 boxes of garbage, then IndexError
    ([_GOOD], [(np.ones((7, 8)), np.zeros(7, int))], {}, r"gt\[0\] boxes: expected an \(N, 7\) array"),
    ([_GOOD], [(np.array([[0, 0, 0, 0.0, 1, 1, 0]]), np.zeros(1, int))], {}, r"gt\[0\] boxes: expected sizes"),
    ([(BOXES[:1], np.array([0.5]), np.array([0.9]))], [(BOXES[:1], LABELS[:1])], {},
     r"pred\[0\] labels: expected class ids in \[0, 8\)"),  # was: never matched, silently
    ([_GOOD], [(BOXES[:1], np.array([8]))], {}, r"gt\[0\] labels: expected class ids in \[0, 8\)"),  # was: dropped
    ([BOXES[:1]], [(BOXES[:1], LABELS[:1])], {}, r"pred\[0\]: expected a tuple \(boxes, labels, scores\)"),
    ([_GOOD], [(BOXES[:1], LABELS[:1])] * 2, {}, "pred, gt: expected two lists"),
])
def test_detection_ap_refuses_bad_input_with_a_value_error_naming_it(pred, gt, kwargs, match):
    with pytest.raises(ValueError, match=match):
        detection_ap(pred, gt, **kwargs)


def test_detection_ap_takes_whole_float_labels_and_empty_scenes():
    gt = [(BOXES[:1], np.array([0.0])), (np.zeros((0, 7)), np.zeros(0))]
    pred = [(BOXES[:1], np.array([0.0]), np.array([0.9])), ([], [], [])]
    assert detection_ap(pred, gt, 0.25, 1)["ap"] == [pytest.approx(1.0)]


class _Field:
    """A decoder of a sphere of radius 0.3 in the unit box, whatever the embedding (torch in, torch out)."""

    def __call__(self, grid, z):
        import torch

        return torch.linalg.norm(grid, dim=-1) - 0.3


class _Prior:
    decoder = _Field()
    class_means = np.zeros((3, 4), dtype=np.float32)


class _Recorder:
    """An encoder that records the grouped points it is given and returns a zero embedding."""

    def __init__(self) -> None:
        self.seen: list[np.ndarray] = []

    def __call__(self, pts, *features):
        import torch

        self.seen.append(pts.numpy()[0])
        return torch.zeros(1, 4)


@pytest.mark.parametrize("crop_scale", [0.0, None, 1.2])
def test_evaluation_groups_each_weak_encoders_points_as_it_was_trained(crop_scale):
    """An encoder trained with ``crop_scale`` > 0 (``train_weak``: the ball's points also inside the box enlarged
    by it) is evaluated on such points; it used to get the whole 1 m ball, other input than it learned on."""
    from model_core.evaluate.scene import _object_meshes
    from model_core.pipelines.scene_objects import group_object_points

    box = np.array([0.5, -0.3, 0.4, 0.6, 0.4, 0.8, 0.7])
    rng = np.random.default_rng(0)
    inside = from_unit_box(rng.uniform(-0.5, 0.5, (200, 3)), box)
    around = from_unit_box(rng.uniform(-0.5, 0.5, (200, 3)) * 2.5, box)  # mostly beyond 1.2x, within 1 m
    xyz = np.concatenate([inside, around])
    train_config = {"object_points": 128, "group_radius": 1.0}
    if crop_scale is not None:
        train_config["crop_scale"] = crop_scale
    enc = _Recorder()
    encoders = {"weak": (enc, _Prior(), {"train_config": train_config, "weak": {"variant": "pe"}})}
    meshes = _object_meshes(_Prior(), None, encoders, xyz, box, 1, np.zeros(8, np.float32), [0, 1, 2], 8, 0.55)
    assert len(meshes["weak"].faces) > 0
    crop = crop_scale if crop_scale else None
    want = group_object_points(xyz, box, 128, 1.0, np.random.default_rng([0, 1, 2]), crop)
    np.testing.assert_array_equal(enc.seen[0], want)
    beyond = (np.abs(enc.seen[0]) > 0.6 + 1e-6).any(axis=1).mean()
    assert (beyond == 0) if crop else (beyond > 0.3)
