"""Facts about the synthetic rooms: object counts, no interpenetration, supports, labels, npz round trip."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import trimesh
from scipy.spatial import cKDTree

from model_core.geometry.boxes import Box3D, box_iou_3d
from model_core.synth.furniture import CLASSES
from model_core.synth.scenes import (
    MAX_OBJECTS,
    MIN_OBJECTS,
    ScanData,
    Scene,
    bev_overlap,
    load_scene_npz,
    make_scene,
    save_scene_npz,
    scan_scene,
)
from model_core.synth.scenes import _rect as rect

SEEDS = (0, 1, 2, 3, 4, 5)


@pytest.fixture(scope="module")
def scenes() -> list[Scene]:
    return [make_scene(s) for s in SEEDS]


@pytest.fixture(scope="module")
def scanned(scenes) -> list[tuple[Scene, ScanData]]:
    return [(sc, scan_scene(sc, np.random.default_rng(7))) for sc in scenes[:3]]


def _bev_box(o) -> Box3D:
    return Box3D(center=[o.center[0], o.center[1], 0.5], size=[o.size[0], o.size[1], 1.0], yaw=o.heading)


def test_object_counts(scenes):
    for sc in scenes:
        assert MIN_OBJECTS <= len(sc.objects) <= MAX_OBJECTS
    assert len(make_scene(3, n_objects=4).objects) == 4
    assert len(make_scene(3, n_objects=15).objects) == 15


def test_room_size_ranges(scenes):
    for sc in scenes:
        lx, ly, h = sc.room_size
        assert 3.0 <= lx <= 8.0 and 3.0 <= ly <= 8.0 and 2.5 <= h <= 3.0


def test_no_two_objects_overlap_except_supports(scenes):
    for sc in scenes:
        objs = sc.objects
        for i in range(len(objs)):
            for j in range(i + 1, len(objs)):
                if objs[i].support == j or objs[j].support == i:
                    continue
                a, b = objs[i], objs[j]
                if a.support >= 0 or b.support >= 0:  # a supported object vs a third one: check 3D
                    iou = box_iou_3d(Box3D(a.center, a.size, a.heading), Box3D(b.center, b.size, b.heading))
                else:
                    iou = box_iou_3d(_bev_box(a), _bev_box(b))
                assert iou == 0.0, (sc.seed, i, j)
                if a.support < 0 and b.support < 0:
                    assert not bev_overlap(rect(a.center, a.size, a.heading), rect(b.center, b.size, b.heading))


def test_supported_objects_stand_on_their_support(scenes):
    n_supported = 0
    for sc in scenes:
        for o in sc.objects:
            if o.support < 0:
                assert o.center[2] == pytest.approx(o.size[2] / 2)  # on the floor
                continue
            n_supported += 1
            s = sc.objects[o.support]
            assert o.cls == "display" and s.cls in ("table", "cabinet")
            assert o.center[2] - o.size[2] / 2 == pytest.approx(s.center[2] + s.size[2] / 2, abs=1e-9)
            # footprint inside the support's top
            local = (Box3D(o.center, o.size, o.heading).corners()[:4, :2] - s.center[:2]) @ np.array(
                [[np.cos(s.heading), -np.sin(s.heading)], [np.sin(s.heading), np.cos(s.heading)]]
            )
            assert np.all(np.abs(local) <= s.size[:2] / 2 + 1e-9)
            # touching only in z: the meshes' vertical extents meet at one height
            assert o.mesh.bounds[0, 2] == pytest.approx(s.mesh.bounds[1, 2], abs=1e-6)
    assert n_supported > 0


def test_objects_inside_the_room_and_meshes_match_boxes(scenes):
    for sc in scenes:
        lo, hi = sc.room_bounds
        for o in sc.objects:
            v = o.mesh.vertices
            assert np.all(v >= lo - 1e-6) and np.all(v <= hi + 1e-6)
            c, s = np.cos(o.heading), np.sin(o.heading)
            local = (v - o.center) @ np.array([[c, -s, 0], [s, c, 0], [0, 0, 1.0]])
            np.testing.assert_allclose(local.min(0), -o.size / 2, atol=1e-6)
            np.testing.assert_allclose(local.max(0), o.size / 2, atol=1e-6)
            assert o.mesh.is_watertight
            assert o.class_id == CLASSES.index(o.cls)


def test_chairs_at_tables_face_them(scenes):
    n = 0
    for sc in scenes:
        tables = [o for o in sc.objects if o.cls == "table"]
        for ch in (o for o in sc.objects if o.cls == "chair"):
            if not tables:
                continue
            t = min(tables, key=lambda t: np.linalg.norm(t.center[:2] - ch.center[:2]))
            to_table = t.center[:2] - ch.center[:2]
            if np.linalg.norm(to_table) > 0.5 * (t.size[0] + t.size[1]) / 2 + ch.size[0] + 0.2:
                continue  # a free-standing chair
            fwd = np.array([np.cos(ch.heading), np.sin(ch.heading)])
            assert fwd @ to_table / np.linalg.norm(to_table) > 0.5
            n += 1
    assert n > 0


def test_scan_labels_are_consistent(scanned):
    for sc, scan in scanned:
        n = len(scan.vert)
        assert scan.vert.shape == (n, 6) and scan.vert.dtype == np.float32 and n > 10000
        assert scan.ins_label.shape == (n,) and scan.sem_label.shape == (n,)
        assert scan.boxes.shape == (len(sc.objects), 8) and scan.boxes.dtype == np.float32
        np.testing.assert_array_equal(scan.boxes[:, 7], [o.class_id for o in sc.objects])
        assert scan.vert[:, 3:].min() >= 0 and scan.vert[:, 3:].max() <= 255
        bg = scan.ins_label < 0
        assert np.all(scan.sem_label[bg] == -1) and np.all(scan.ins_label[bg] == -1)
        classes = scan.boxes[:, 7].astype(int)
        np.testing.assert_array_equal(scan.sem_label[~bg], classes[scan.ins_label[~bg]])
        rng = np.random.default_rng(0)
        for k, o in enumerate(sc.objects):
            pts = scan.vert[scan.ins_label == k, :3].astype(np.float64)
            if len(pts) == 0:
                continue
            pts = pts[rng.permutation(len(pts))[:300]]
            surf, _ = trimesh.sample.sample_surface(o.mesh, 30000, seed=k)
            d, _ = cKDTree(surf).query(pts)
            assert np.quantile(d, 0.95) < 0.05, (sc.seed, k, o.cls)


def test_determinism(scenes):
    again = make_scene(SEEDS[0])
    np.testing.assert_array_equal(again.boxes, scenes[0].boxes)
    np.testing.assert_array_equal(again.room_size, scenes[0].room_size)
    a = scan_scene(again, np.random.default_rng(3))
    b = scan_scene(scenes[0], np.random.default_rng(3))
    np.testing.assert_array_equal(a.vert, b.vert)
    np.testing.assert_array_equal(a.ins_label, b.ins_label)
    assert not np.array_equal(make_scene(SEEDS[0] + 100).boxes, scenes[0].boxes)


def test_npz_round_trip(scanned, tmp_path):
    sc, scan = scanned[0]
    path = save_scene_npz(tmp_path / "scene.npz", scan, room_size=sc.room_size)
    with np.load(path, allow_pickle=False) as z:
        assert {"vert", "boxes", "ins_label", "sem_label", "room_size"} <= set(z.files)
    back = load_scene_npz(path)
    for x, y in zip(scan, back, strict=True):
        np.testing.assert_array_equal(x, y)



@pytest.mark.parametrize(
    ("call", "match"),
    [
        (lambda: make_scene(0, n_objects=3), "n_objects"),
        (lambda: make_scene(0, n_objects=16), "n_objects"),
        (lambda: make_scene(0, n_objects=5.0), "n_objects"),
        (lambda: make_scene(0, n_objects=True), "n_objects"),
        (lambda: make_scene(-1), "seed"),
        (lambda: make_scene("a"), "seed"),
        (lambda: scan_scene("scene", np.random.default_rng(0)), "scene"),
    ],
)
def test_bad_arguments_raise(call, match):
    with pytest.raises(ValueError, match=match):
        call()


def test_save_scene_npz_rejects_a_name_numpy_would_change(tmp_path):
    """numpy appends ".npz" to such a name, so the returned path named no file."""
    scan = ScanData(vert=np.zeros((1, 6), np.float32), ins_label=np.zeros(1, np.int64),
                    sem_label=np.zeros(1, np.int64), boxes=np.zeros((0, 8), np.float32))
    with pytest.raises(ValueError, match="path: expected a file name ending in .npz"):
        save_scene_npz(tmp_path / "scene", scan)
    assert not list(tmp_path.iterdir())
    assert save_scene_npz(tmp_path / "scene.npz", scan).is_file()


def test_an_empty_room_scans_to_background_only(scenes):
    """A Scene without objects used to fail in np.stack ("need at least one array to stack")."""
    empty = dataclasses.replace(scenes[0], objects=[])
    assert empty.boxes.shape == (0, 8)
    scan = scan_scene(empty, np.random.default_rng(0), n_poses=1)
    assert len(scan.vert) > 0 and np.all(scan.ins_label == -1) and np.all(scan.sem_label == -1)
