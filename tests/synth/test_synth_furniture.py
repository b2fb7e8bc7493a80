"""Facts about the procedural furniture: closed meshes, exact bounds, plausible sizes, SDF signs."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import trimesh

from model_core.synth.furniture import (
    CLASS_MEAN_SIZES,
    CLASSES,
    STYLES,
    build_furniture,
    make_furniture,
    sample_furniture_params,
    sdf_samples,
    unit_box_transform,
)

ALL_STYLES = [(c, s) for c in CLASSES for s in STYLES[c]]


def test_class_order_matches_conventions():
    assert CLASSES == ("table", "chair", "bookshelf", "sofa", "trash_bin", "cabinet", "display", "bathtub")
    assert set(STYLES) == set(CLASSES) and all(len(STYLES[c]) >= 3 for c in CLASSES)


@pytest.mark.parametrize(("cls", "style"), ALL_STYLES)
def test_mesh_is_one_closed_body_with_exact_bounds(cls, style):
    for seed in (0, 1, 2, 3):
        mesh, params = make_furniture(cls, seed, style)
        assert params.cls == cls and params.style == style
        assert mesh.is_watertight and mesh.is_winding_consistent
        assert mesh.volume > 0  # outward normals
        assert len(mesh.split(only_watertight=False)) == 1
        size = np.asarray(params.size)
        np.testing.assert_allclose(mesh.bounds, np.stack([-size / 2, size / 2]), atol=1e-6)


def test_determinism_by_seed():
    a_mesh, a = make_furniture("chair", 11)
    b_mesh, b = make_furniture("chair", 11)
    assert a == b
    np.testing.assert_array_equal(a_mesh.vertices, b_mesh.vertices)
    np.testing.assert_array_equal(a_mesh.faces, b_mesh.faces)
    assert sample_furniture_params("chair", 12) != a
    assert sample_furniture_params("table", 11).size != sample_furniture_params("chair", 11).size


def test_style_none_draws_every_style():
    seen = {sample_furniture_params("sofa", s).style for s in range(40)}
    assert seen == set(STYLES["sofa"])


@pytest.mark.parametrize("cls", CLASSES)
def test_sizes_near_class_means(cls):
    mean = np.asarray(CLASS_MEAN_SIZES[cls])
    sizes = np.array([sample_furniture_params(cls, s).size for s in range(60)])
    ratio = sizes / mean
    assert np.all(ratio > 0.45) and np.all(ratio < 1.9)
    np.testing.assert_allclose(sizes.mean(0), mean, rtol=0.3)
    assert np.all(sizes.std(0) > 0.02 * mean)  # some spread


def test_front_faces_plus_x():
    # a chair's backrest is at the back (-x): the top 10% of the chair lies in the rear half
    mesh, p = make_furniture("chair", 3, "four_leg")
    top = mesh.vertices[mesh.vertices[:, 2] > p.size[2] / 2 - 0.1 * p.size[2]]
    assert top[:, 0].max() < 0
    # a cabinet's handles stick out at the front (+x)
    mesh, p = make_furniture("cabinet", 3, "doors")
    front = mesh.vertices[mesh.vertices[:, 0] > p.size[0] / 2 - 1e-6]
    assert 0 < len(front) < 0.2 * len(mesh.vertices)

    def area_on_plane(x: float) -> float:  # of the faces lying in the plane x = const
        on = np.all(np.abs(mesh.triangles[:, :, 0] - x) < 1e-6, axis=1)
        return float(mesh.area_faces[on].sum())

    face = p.size[1] * p.size[2]  # w x h
    # only the handles' tips reach the front plane; the carcass's flat back fills the rear one (a cabinet turned
    # round, handles at the back, passes the vertex count above but not this)
    assert area_on_plane(p.size[0] / 2) < 0.1 * face and area_on_plane(-p.size[0] / 2) > 0.5 * face


def test_sdf_signs_for_a_cube():
    cube = trimesh.creation.box(extents=(2.0, 1.0, 0.5))
    s = sdf_samples(cube, n_surface=512, n_near=512, n_uniform=2000, seed=0)
    assert s.surface.shape == (512, 3) and s.points.shape == (2512, 3) and s.signs.shape == (2512,)
    assert s.surface.dtype == np.float32 and s.signs.dtype == np.float32
    np.testing.assert_allclose(np.abs(s.surface).max(0), 0.5, atol=1e-5)  # per-axis unit box
    p = s.points.astype(np.float64)
    inside = np.all(np.abs(p) < 0.5 - 1e-4, axis=1)
    outside = np.any(np.abs(p) > 0.5 + 1e-4, axis=1)
    assert np.all(s.signs[inside] == -1) and np.all(s.signs[outside] == 1)
    assert inside.sum() > 1000 and outside.sum() > 100
    assert np.all(np.abs(p[512:]) <= 0.5)  # uniform part


@pytest.mark.parametrize(
    ("cls", "style"), [("bathtub", "alcove"), ("chair", "office_swivel"), ("trash_bin", "tapered")]
)
def test_sdf_signs_match_an_independent_occupancy_test(cls, style):
    o3d = pytest.importorskip("open3d")
    mesh, _ = make_furniture(cls, 0, style)
    s = sdf_samples(mesh, n_surface=256, n_near=1000, n_uniform=1000, seed=1)
    lo, hi = mesh.bounds
    unit = mesh.copy()
    unit.apply_translation(-(lo + hi) / 2)
    unit.apply_transform(unit_box_transform(hi - lo))
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(
        o3d.core.Tensor(unit.vertices.astype(np.float32)), o3d.core.Tensor(unit.faces.astype(np.uint32))
    )
    q = o3d.core.Tensor(s.points)
    occ = scene.compute_occupancy(q, nsamples=5).numpy() > 0.5  # ray-parity vote over 5 directions
    dist = scene.compute_distance(q).numpy()
    clear = dist > 1e-3
    np.testing.assert_array_equal(s.signs[clear], np.where(occ[clear], -1.0, 1.0))
    assert (s.signs == -1).sum() > 50 and (s.signs == 1).sum() > 50


def test_sdf_deterministic():
    mesh, _ = make_furniture("table", 2)
    a, b = sdf_samples(mesh, 128, 64, 64, seed=5), sdf_samples(mesh, 128, 64, 64, seed=5)
    for x, y in zip(a, b, strict=True):
        np.testing.assert_array_equal(x, y)


@pytest.mark.parametrize(
    ("call", "match"),
    [
        (lambda: sample_furniture_params("lamp", 0), "cls"),
        (lambda: sample_furniture_params("chair", 0, "stool"), "style"),
        (lambda: sample_furniture_params("chair", -1), "seed"),
        (lambda: sample_furniture_params("chair", 1.5), "seed"),
        (lambda: sample_furniture_params("chair", True), "seed"),
        (lambda: make_furniture("sofa", 0, "four_leg"), "style"),
        (lambda: build_furniture("chair"), "params"),
        (lambda: sdf_samples(trimesh.Trimesh(vertices=np.eye(3), faces=[[0, 1, 2]])), "watertight"),
        (lambda: sdf_samples(trimesh.creation.box(), n_surface=0), "n_surface"),
    ],
)
def test_bad_arguments_raise(call, match):
    with pytest.raises(ValueError, match=match):
        call()


@pytest.mark.parametrize(
    ("change", "match"),
    [  # each of these used to build silently (the final rescale hides it), hang, or fail inside manifold/scipy
        ({"board": float("nan")}, "params.board"),
        ({"board": -0.01}, "params.board"),
        ({"board": 5.0}, "params.board"),
        ({"leg": 0.0}, "params.leg"),
        ({"count": -1}, "params.count"),
        ({"count": 1.5}, "params.count"),
        ({"count": 10**6}, "params.count"),  # a table with a million drawers: ran for minutes
        ({"shape": ()}, "params.shape"),  # was an IndexError
        ({"shape": (float("nan"),) * 8}, "params.shape"),
        ({"size": "abc"}, "params.size"),
    ],
)
def test_build_rejects_bad_params(change, match):
    with pytest.raises(ValueError, match=match):
        build_furniture(dataclasses.replace(sample_furniture_params("table", 0, "desk_drawers"), **change))


def test_every_sampled_piece_passes_the_params_check():
    """The new checks reject nothing ``sample_furniture_params`` draws: thicknesses stay under the smallest size."""
    for cls in CLASSES:
        for seed in range(2000):
            p = sample_furniture_params(cls, seed)
            assert 0 < p.board < min(p.size) and 0 < p.leg < min(p.size) and 0 <= p.count <= 16
            assert len(p.shape) == 8 and all(0 <= v < 1 for v in p.shape)


def test_sdf_and_unit_box_reject_bad_numbers():
    box = trimesh.creation.box()
    with pytest.raises(ValueError, match="sigma: expected a finite number"):  # NaN queries before
        sdf_samples(box, 8, 8, 8, sigma=float("nan"))
    with pytest.raises(ValueError, match="sigma: expected a non-negative"):  # numpy's "scale < 0" before
        sdf_samples(box, 8, 8, 8, sigma=-1.0)
    with pytest.raises(ValueError, match="size: expected 3 finite positive"):  # a zero row before
        unit_box_transform([np.inf, 1.0, 1.0])
    flat = trimesh.Trimesh(vertices=[[0, 0, 0], [1, 0, 0], [0, 1, 0]], faces=[[0, 1, 2], [0, 2, 1]], process=False)
    with pytest.raises(ValueError, match="mesh: expected finite vertices and a positive extent"):
        sdf_samples(flat, 8)
