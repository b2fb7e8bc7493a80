"""Facts about the synthetic vehicles: determinism, frame and size, watertight parts, outer-surface sampling."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import trimesh

from model_core.synth.vehicles import (
    BODY_TYPE_PROBS,
    BODY_TYPES,
    KITTI_SIZE_RANGE,
    VehicleParams,
    build_vehicle,
    make_vehicle,
    outer_surface_points,
    sample_vehicle_params,
    vehicle_ground_truth,
)


def _parts(mesh: trimesh.Trimesh) -> list[trimesh.Trimesh]:
    return [trimesh.Trimesh(mesh.vertices, mesh.faces[a:b], process=False) for a, b in mesh.metadata["parts"]]


def distance_to_mesh(mesh: trimesh.Trimesh, points: np.ndarray, pad: float = 0.01) -> np.ndarray:
    """Exact point-to-surface distance ``(N,)`` for points within ``pad`` of the surface (no rtree needed)."""
    tri = mesh.triangles  # (F, 3, 3)
    lo, hi = tri.min(axis=1) - pad, tri.max(axis=1) + pad
    out = np.full(len(points), np.inf)
    for i, q in enumerate(points):
        cand = np.flatnonzero(np.all((q >= lo) & (q <= hi), axis=1))
        if len(cand):
            cp = trimesh.triangles.closest_point(tri[cand], np.repeat(q[None], len(cand), axis=0))
            out[i] = np.linalg.norm(cp - q, axis=1).min()
    return out


def test_body_types_and_probabilities() -> None:
    assert len(BODY_TYPES) >= 7
    assert set(BODY_TYPES) == set(BODY_TYPE_PROBS)
    assert sum(BODY_TYPE_PROBS.values()) == pytest.approx(1.0)
    top_two = sorted(BODY_TYPE_PROBS, key=BODY_TYPE_PROBS.get, reverse=True)[:2]
    assert set(top_two) == {"sedan", "hatchback"}


def test_same_seed_same_car() -> None:
    m1, p1 = make_vehicle(123)
    m2, p2 = make_vehicle(123)
    assert p1 == p2
    np.testing.assert_array_equal(m1.vertices, m2.vertices)
    np.testing.assert_array_equal(m1.faces, m2.faces)
    m3, _ = make_vehicle(124)
    assert m3.vertices.shape != m1.vertices.shape or not np.array_equal(m3.vertices, m1.vertices)


@pytest.mark.parametrize("body_type", BODY_TYPES)
def test_every_body_type_builds_in_the_box_frame(body_type: str) -> None:
    for seed in range(3):
        mesh, p = make_vehicle(seed, body_type)
        assert p.body_type == body_type
        size = np.array([p.length, p.width, p.height])
        for (lo, hi), v in zip(KITTI_SIZE_RANGE, size, strict=True):
            assert lo <= v <= hi
        np.testing.assert_allclose(mesh.bounds, np.stack([-size / 2, size / 2]), atol=1e-6)
        assert len(mesh.faces) <= 20_000
        # Every part (body, 4 wheels, mirrors, details) is a closed, outward-oriented solid.
        parts = _parts(mesh)
        assert len(parts) >= 7
        assert sum(len(q.faces) for q in parts) == len(mesh.faces)
        for q in parts:
            assert q.is_watertight
            assert q.volume > 0
        # The wheels touch the ground (bottom of the box); the roof reaches the top.
        wheels = parts[1:5]
        for w in wheels:
            assert w.bounds[0, 2] == pytest.approx(-p.height / 2, abs=1e-6)
        assert parts[0].bounds[1, 2] > p.height / 2 - 0.08
        # The nose is at +x: the front end is lower than the roof and the mirrors are ahead of the middle.
        mirrors = parts[5:7]
        assert all(m.centroid[0] > 0 for m in mirrors)


def test_body_shape_by_type() -> None:
    # Vans are taller than coupes; the windshield is sloped (the roof is shorter than the body).
    vans = [sample_vehicle_params(s, "van").height for s in range(30)]
    coupes = [sample_vehicle_params(s, "coupe").height for s in range(30)]
    assert np.mean(vans) > np.mean(coupes) + 0.3
    mesh, p = make_vehicle(7, "sedan")
    body = _parts(mesh)[0]
    top = body.vertices[body.vertices[:, 2] > p.height / 2 - 0.05]
    assert np.ptp(top[:, 0]) < 0.6 * p.length


def test_size_distribution_matches_kitti() -> None:
    sizes = np.array([[p.length, p.width, p.height] for p in (sample_vehicle_params(s) for s in range(300))])
    np.testing.assert_allclose(sizes.mean(axis=0), [3.9, 1.6, 1.5], atol=0.15)
    assert sizes[:, 0].std() > 0.2
    types = {sample_vehicle_params(s).body_type for s in range(300)}
    assert types == set(BODY_TYPES)


def test_ground_truth_lies_on_the_surface() -> None:
    mesh, _ = make_vehicle(5)
    gt = vehicle_ground_truth(mesh, n=16384, seed=1)
    assert gt.shape == (16384, 3)
    assert gt.dtype == np.float32
    np.testing.assert_array_equal(gt, vehicle_ground_truth(mesh, n=16384, seed=1))
    sub = gt[::64].astype(np.float64)
    assert distance_to_mesh(mesh, sub).max() < 1e-5
    assert np.all(gt >= mesh.bounds[0] - 1e-5) and np.all(gt <= mesh.bounds[1] + 1e-5)


def test_outer_surface_points_reject_hidden_samples() -> None:
    # Two overlapping cubes: no sample may lie strictly inside the other cube.
    a = trimesh.creation.box(extents=(1.0, 1.0, 1.0))
    b = trimesh.creation.box(extents=(1.0, 1.0, 1.0), transform=trimesh.transformations.translation_matrix((0.5, 0, 0)))
    both = trimesh.util.concatenate([a, b])
    both.metadata["parts"] = [(0, 12), (12, 24)]
    pts = outer_surface_points(both, 4000, seed=0)
    assert pts.shape == (4000, 3)
    inside_a = np.all(np.abs(pts) < 0.5 - 1e-6, axis=1)
    inside_b = np.all(np.abs(pts - [0.5, 0, 0]) < 0.5 - 1e-6, axis=1)
    assert not inside_a.any() and not inside_b.any()
    # The outer surface of the union has area 8 (two 1x1x1 cubes overlapping by half): the hidden faces at
    # x = 0 and x = 0.5 get no points.
    assert not np.any(np.isclose(pts[:, 0], 0.0) & (np.abs(pts[:, 1]) < 0.49) & (np.abs(pts[:, 2]) < 0.49))
    # Without a part table the connected components are used and give the same rejection.
    del both.metadata["parts"]
    pts2 = outer_surface_points(both, 2000, seed=0)
    assert not np.all(np.abs(pts2) < 0.5 - 1e-6, axis=1).any()



@pytest.mark.parametrize(
    ("call", "match"),
    [
        (lambda: sample_vehicle_params(1, "tank"), "body_type"),
        (lambda: sample_vehicle_params(-1), "seed"),
        (lambda: sample_vehicle_params(1.5), "seed"),  # type: ignore[arg-type]
        (lambda: sample_vehicle_params(True), "seed"),  # type: ignore[arg-type]
        (lambda: make_vehicle(2, "Sedan"), "body_type"),
        (lambda: build_vehicle("sedan"), "params"),  # type: ignore[arg-type]
        (lambda: build_vehicle(dataclasses.replace(sample_vehicle_params(1), length=-4.0)), "params.length"),
        (lambda: build_vehicle(dataclasses.replace(sample_vehicle_params(1), body_type="bus")), "body_type"),
        (lambda: vehicle_ground_truth(make_vehicle(1)[0], n=0), "n"),
        (lambda: vehicle_ground_truth(make_vehicle(1)[0], seed=-3), "seed"),
        (lambda: outer_surface_points(np.zeros((3, 3)), 10, 0), "mesh"),  # type: ignore[arg-type]
    ],
)
def test_bad_input_raises(call, match: str) -> None:
    with pytest.raises(ValueError, match=match):
        call()


def test_params_are_frozen() -> None:
    p = sample_vehicle_params(3)
    assert isinstance(p, VehicleParams)
    with pytest.raises(dataclasses.FrozenInstanceError):
        p.length = 1.0  # type: ignore[misc]


@pytest.mark.parametrize(
    ("change", "match"),
    [  # each of these used to build silently: a NaN mesh, or a wrong one hidden by the final rescale to the box
        ({"front_overhang": float("nan")}, "params.front_overhang: expected a number > 0"),
        ({"front_overhang": -5.0}, "params.front_overhang"),
        ({"mirror_protrusion": float("nan")}, "params.mirror_protrusion"),
        ({"mirror_protrusion": 5.0}, "params.mirror_protrusion"),  # body narrower than nothing
        ({"rim_radius_frac": float("nan")}, "params.rim_radius_frac"),
        ({"rim_radius_frac": 2.0}, "params.rim_radius_frac"),
        ({"cabin_inset": float("nan")}, "params.cabin_inset"),
        ({"section_exponent_low": 0.0}, "params.section_exponent_low"),  # was a ZeroDivisionError
        ({"plan_exponent_front": float("nan")}, "params.plan_exponent_front"),
        ({"belt_rear": float("nan")}, "params.belt_rear"),
        ({"roof_width_frac": float("nan")}, "params.roof_width_frac"),
        ({"ground_clearance": -1.0}, "params.ground_clearance"),
        ({"ground_clearance": float("nan")}, "params.ground_clearance"),  # was scipy's "`y` must contain ..."
        ({"roof_rail_height": 5.0}, "params.roof_rail_height"),
        ({"top_profile": ()}, "params.top_profile"),  # was an IndexError
        ({"top_profile": ((0.0, 0.5), (0.5, float("nan")), (1.0, 0.5))}, "params.top_profile"),
        ({"bed": (0.1, 0.4, float("nan"))}, "params.bed"),
    ],
)
def test_build_rejects_bad_params(change, match: str) -> None:
    with pytest.raises(ValueError, match=match):
        build_vehicle(dataclasses.replace(sample_vehicle_params(0), **change))


def test_every_sampled_car_passes_the_params_check() -> None:
    """The checks reject nothing that ``sample_vehicle_params`` draws (so valid data is unchanged)."""
    from model_core.synth.vehicles import _check_params

    for seed in [*range(300), *range(5_000_000, 5_000_100), *range(9_000_000, 9_000_100)]:
        _check_params(sample_vehicle_params(seed))
    for body_type in BODY_TYPES:
        for seed in range(100):
            _check_params(sample_vehicle_params(seed, body_type))


def test_outer_surface_points_reject_a_degenerate_mesh() -> None:
    """A zero-area mesh used to return its one vertex n times."""
    flat = trimesh.Trimesh(vertices=np.zeros((3, 3)), faces=[[0, 1, 2]], process=False)
    with pytest.raises(ValueError, match="mesh: expected finite vertices and a positive surface area"):
        outer_surface_points(flat, 10, 0)


def test_outer_surface_points_are_uniform_by_area() -> None:
    """Two separate cubes of edge 1 and 2 (areas 6 and 24, 12 triangles each): 1/5 of the samples on the small
    one. The other tests used equal triangles only, so they passed with faces drawn uniformly, not by area."""
    small = trimesh.creation.box(extents=(1.0, 1.0, 1.0))
    big = trimesh.creation.box(extents=(2.0, 2.0, 2.0), transform=trimesh.transformations.translation_matrix((5, 0, 0)))
    both = trimesh.util.concatenate([small, big])
    both.metadata["parts"] = [(0, 12), (12, 24)]
    pts = outer_surface_points(both, 20000, seed=0)
    share = float((pts[:, 0] < 2.5).mean())
    assert share == pytest.approx(0.2, abs=0.01)  # binomial sd 0.003
