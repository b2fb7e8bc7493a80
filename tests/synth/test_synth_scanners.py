"""Facts about the ray-cast scanners: points lie on what they hit, crops hold, scans are deterministic."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pytest
import trimesh
from scipy.spatial import cKDTree
from trimesh.ray.ray_pyembree import RayMeshIntersector

from model_core.geometry.boxes import Box3D
from model_core.synth.lidar_stats import (
    binned_medians,
    placeholder_car,
    points_vs_range_plot,
    real_points_vs_range,
    simulate_points_vs_range,
)
from model_core.synth.scanners import (
    LidarConfig,
    depth_camera_views,
    random_vehicle_placement,
    rgbd_room_sweep,
    scan_vehicle_lidar,
)

REAL_DATA = Path(os.environ.get("PCS_REAL_DATA", Path(__file__).resolve().parents[2].parent / "shared" / "real-data"))
MOUNT = 1.73


@pytest.fixture(scope="module")
def car() -> trimesh.Trimesh:
    return placeholder_car(3.9, 1.6, 1.5)


def _box(x: float, y: float = 0.0, yaw: float = 0.4, size=(3.9, 1.6, 1.5)) -> Box3D:
    s = np.asarray(size, dtype=float)
    return Box3D(center=np.array([x, y, -MOUNT + s[2] / 2]), size=s, yaw=yaw)


def _to_box_frame(points: np.ndarray, box: Box3D) -> np.ndarray:
    c, s = np.cos(box.yaw), np.sin(box.yaw)
    rot = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])
    return (points - box.center) @ rot


def _mesh_distance(mesh: trimesh.Trimesh, points: np.ndarray) -> np.ndarray:
    """(N,) exact distance to the mesh surface, brute force over all (point, triangle) pairs in float64."""
    tri = mesh.triangles  # (F, 3, 3)
    out = np.empty(len(points))
    for i0 in range(0, len(points), 64):
        p = points[i0 : i0 + 64]
        pairs_p = np.repeat(p, len(tri), axis=0)  # (64*F, 3)
        closest = trimesh.triangles.closest_point(np.tile(tri, (len(p), 1, 1)), pairs_p)
        out[i0 : i0 + 64] = np.linalg.norm(closest - pairs_p, axis=1).reshape(len(p), len(tri)).min(axis=1)
    return out


def _sample(points: np.ndarray, k: int, seed: int = 0) -> np.ndarray:
    idx = np.random.default_rng(seed).choice(len(points), size=min(k, len(points)), replace=False)
    return points[idx]


# ------------------------------------------------------------------------------------------------------------- LiDAR


def test_lidar_beam_layout_is_hdl64e():
    elev = LidarConfig().elevations_deg()
    assert elev.shape == (64,)
    assert elev[0] == pytest.approx(2.0) and elev[-1] == pytest.approx(-24.9)
    assert np.all(np.diff(elev) < 0)
    assert np.diff(elev[:32]) == pytest.approx(np.full(31, -1 / 3), abs=2e-3)
    assert np.diff(elev[32:]) == pytest.approx(np.full(31, -0.518), abs=2e-3)


def test_noise_free_lidar_points_lie_on_mesh_or_ground(car):
    box = _box(9.0, 2.0)
    scan = scan_vehicle_lidar(car, box, LidarConfig().noise_free(), np.random.default_rng(0))
    assert len(scan.points) > 500
    ground = scan.on_ground
    assert np.abs(scan.points[ground, 2] + MOUNT).max(initial=0) < 1e-4
    pts = _sample(_to_box_frame(scan.points[~ground], box), 600)
    assert _mesh_distance(car, pts).max() < 1e-4
    assert np.allclose(np.linalg.norm(scan.points, axis=1), scan.ranges, atol=1e-9)


def test_noisy_lidar_points_within_five_sigma(car):
    cfg = LidarConfig()
    box = _box(12.0, -3.0, yaw=2.0)
    scan = scan_vehicle_lidar(car, box, cfg, np.random.default_rng(1))
    assert len(scan.points) > 100
    pts = _sample(_to_box_frame(scan.points, box), 600)
    d = np.minimum(_mesh_distance(car, pts), np.abs(pts[:, 2] + box.size[2] / 2))
    assert d.max() < 5 * cfg.range_noise
    assert np.median(d) > 0.15 * cfg.range_noise  # and the noise is there (~0.4 sigma off the surface; 0 without)


@pytest.mark.parametrize("seed", range(4))
def test_lidar_points_are_inside_the_box(car, seed):
    rng = np.random.default_rng(seed)
    box = random_vehicle_placement((3.9, 1.6, 1.5), rng, range_min=5, range_max=30)
    scan = scan_vehicle_lidar(car, box, LidarConfig(), rng)
    local = _to_box_frame(scan.points, box)
    half = np.asarray(box.size) / 2
    assert np.all(np.abs(local) <= half + 1e-9)
    assert np.all(local[:, 2] >= -half[2] + LidarConfig().crop_floor - 1e-9)  # default crop drops the ground
    assert not scan.on_ground.any()


def test_lidar_sector_scan_matches_full_sweep_reference(car):
    """Naive reference: all 64 beams x the full 360 deg sweep through trimesh/embree, cropped by the box."""
    cfg = LidarConfig().noise_free()
    box = _box(15.0, 4.0, yaw=-0.7)
    scan = scan_vehicle_lidar(car, box, cfg, np.random.default_rng(3))
    phase = np.random.default_rng(3).uniform(0.0, np.deg2rad(cfg.az_step_deg))  # the first draw is the phase
    step = np.deg2rad(cfg.az_step_deg)
    az = phase + step * np.arange(np.ceil((-np.pi - phase) / step), np.floor((np.pi - phase) / step) + 1)
    ee, aa = np.meshgrid(np.deg2rad(cfg.elevations_deg()), az, indexing="ij")
    dirs = np.stack([np.cos(ee) * np.cos(aa), np.cos(ee) * np.sin(aa), np.sin(ee)], -1).reshape(-1, 3)
    placed = car.copy()
    c, s = np.cos(box.yaw), np.sin(box.yaw)
    placed.apply_transform(
        np.array([[c, -s, 0, box.center[0]], [s, c, 0, box.center[1]], [0, 0, 1, box.center[2]], [0, 0, 0, 1]])
    )
    loc, ray_idx, _ = RayMeshIntersector(placed).intersects_location(np.zeros_like(dirs), dirs, multiple_hits=False)
    t = np.full(len(dirs), np.inf)
    t[ray_idx] = np.linalg.norm(loc, axis=1)
    t_ground = np.where(dirs[:, 2] < 0, -MOUNT / np.minimum(dirs[:, 2], -1e-12), np.inf)
    t = np.minimum(t, t_ground)
    ok = np.isfinite(t)
    pts = t[ok, None] * dirs[ok]
    local = _to_box_frame(pts, box)
    inside = np.all(np.abs(local) <= np.asarray(box.size) / 2 + 1e-6, axis=1)
    edge = max(3, 0.005 * len(scan.points))  # float32 edge cases at the box's faces
    assert abs(int(inside.sum()) - len(scan.points)) <= edge
    # the same points, not only as many: each return is the reference's first hit (a scanner that returned the
    # last hit, the car's far side, gave as many points, 0.57 m away)
    far = cKDTree(pts[inside]).query(scan.points)[0] > 1e-6
    assert far.sum() <= edge, f"{far.sum()} of {len(scan.points)} returns are not the reference's first hits"
    assert scan.n_rays < 0.1 * len(dirs)  # the sector restriction is what makes it cheap


def test_ground_occludes_rays(car):
    sunk = Box3D(center=np.array([10.0, 0.0, -MOUNT]), size=np.array([3.9, 1.6, 1.5]), yaw=0.0)  # half underground
    cfg = LidarConfig().noise_free()
    with_ground = scan_vehicle_lidar(car, sunk, cfg, np.random.default_rng(0), ground=True)
    no_ground = scan_vehicle_lidar(car, sunk, cfg, np.random.default_rng(0), ground=False)
    car_pts = with_ground.points[~with_ground.on_ground]
    assert car_pts[:, 2].min() >= -MOUNT - 1e-6
    assert (no_ground.points[:, 2] < -MOUNT - 0.05).sum() > 20


def test_points_per_car_decrease_with_range(car):
    counts = []
    for r in (8.0, 15.0, 25.0, 40.0):
        rng = np.random.default_rng(int(r))
        n = [
            len(scan_vehicle_lidar(car, _box(r * np.cos(a), r * np.sin(a), yaw=y), LidarConfig(), rng).points)
            for a, y in zip(np.linspace(-0.6, 0.6, 6), np.linspace(-3, 3, 6), strict=True)
        ]
        counts.append(np.median(n))
    assert all(a > b for a, b in zip(counts[:-1], counts[1:], strict=True)), counts


def test_lidar_is_deterministic_by_seed(car):
    box = _box(11.0)
    a = scan_vehicle_lidar(car, box, LidarConfig(), np.random.default_rng(7))
    b = scan_vehicle_lidar(car, box, LidarConfig(), np.random.default_rng(7))
    c = scan_vehicle_lidar(car, box, LidarConfig(), np.random.default_rng(8))
    assert np.array_equal(a.points, b.points) and np.array_equal(a.beam, b.beam)
    assert len(a.points) != len(c.points) or not np.allclose(a.points, c.points)


def test_random_vehicle_placement_stands_on_ground():
    rng = np.random.default_rng(0)
    boxes = [random_vehicle_placement((4.0, 1.7, 1.5), rng, range_min=5, range_max=60) for _ in range(300)]
    centres = np.array([b.center for b in boxes])
    r = np.linalg.norm(centres[:, :2], axis=1)
    assert np.all((r >= 5) & (r <= 60))
    assert np.all(np.abs(np.arctan2(centres[:, 1], centres[:, 0])) <= np.pi / 4 + 1e-12)
    assert np.allclose(centres[:, 2], -MOUNT + 0.75)
    assert 15 < np.median(r) < 30  # KITTI-like: most cars in the 10-30 m band


def test_lidar_validation(car):
    rng = np.random.default_rng(0)
    with pytest.raises(ValueError, match="mesh"):
        scan_vehicle_lidar("car", _box(10), LidarConfig(), rng)
    with pytest.raises(ValueError, match="rng"):
        scan_vehicle_lidar(car, _box(10), LidarConfig(), 0)
    with pytest.raises(ValueError, match="box"):
        scan_vehicle_lidar(car, (1, 2, 3), LidarConfig(), rng)
    with pytest.raises(ValueError, match="config"):
        scan_vehicle_lidar(car, _box(10), {"beams": 64}, rng)
    with pytest.raises(ValueError, match="beams"):
        LidarConfig(beams=63)
    with pytest.raises(ValueError, match="dropout"):
        LidarConfig(dropout=1.5)
    with pytest.raises(ValueError, match="az_step_deg"):
        LidarConfig(az_step_deg=0.0)
    with pytest.raises(ValueError, match="size"):
        random_vehicle_placement((4.0, 1.7), rng)
    with pytest.raises(ValueError, match="range_max"):
        random_vehicle_placement((4.0, 1.7, 1.5), rng, range_min=30, range_max=10)


@pytest.mark.parametrize(("kwargs", "match"), [
    ({"reflectivity": 0.5}, "reflectivity: expected a pair"),  # was a TypeError from tuple unpacking
    ({"reflectivity": (0.1,)}, "reflectivity: expected a pair"),
    ({"occlusion_frac": 0.3}, "occlusion_frac: expected a pair"),
    ({"elev_max_deg": "2"}, "elev_max_deg: expected a number"),  # was a TypeError in a comparison
    ({"dropout": "0.1"}, "dropout: expected a number"),
    ({"mount_height": "1.73"}, "mount_height: expected a number"),
    ({"beams": 2**40}, "beams, az_step_deg: expected at most"),  # was accepted, then a MemoryError in a scan
    ({"az_step_deg": 1e-6}, "beams, az_step_deg: expected at most"),
])
def test_lidar_config_rejects_malformed_settings(kwargs, match):
    with pytest.raises(ValueError, match=match):
        LidarConfig(**kwargs)


def test_scanners_reject_degenerate_and_broken_meshes(car):
    """A zero-area mesh used to scan to nothing (LiDAR) or to NaN cameras (depth views); a face pointing past the
    vertex array went on to Open3D, which reads out of bounds."""
    rng = np.random.default_rng(0)
    flat = trimesh.Trimesh(vertices=np.zeros((3, 3)), faces=[[0, 1, 2]], process=False)
    broken = trimesh.Trimesh(vertices=[[0, 0, 0], [1, 0, 0], [0, 1, 0]], faces=[[0, 1, 5]], process=False)
    for mesh, match in ((flat, "positive surface area"), (broken, "face indices")):
        with pytest.raises(ValueError, match=f"mesh: expected .*{match}"):
            scan_vehicle_lidar(mesh, _box(10), LidarConfig(), rng)
        with pytest.raises(ValueError, match=f"mesh: expected .*{match}"):
            depth_camera_views(mesh, 2, rng)
    meshes, ids, bounds = _room()
    with pytest.raises(ValueError, match=r"meshes\[1\]: expected .*positive surface area"):
        rgbd_room_sweep([meshes[0], flat], [0, 1], bounds, rng=rng)


@pytest.mark.parametrize(("kwargs", "match"), [
    ({"up": (0.0, 0.0, float("nan"))}, "up: expected a finite"),  # was accepted: NaN cameras, empty views
    ({"up": "z"}, "up: expected a finite"),
    ({"elevation_deg": 10.0}, "elevation_deg: expected a pair"),  # was a TypeError
    ({"elevation_deg": (10.0,)}, "elevation_deg: expected a pair"),
    ({"fov_deg": "50"}, "fov_deg: expected a number"),
    ({"width": 4000, "height": 3000}, "n_views x width x height: expected at most"),
])
def test_depth_views_reject_malformed_settings(car, kwargs, match):
    with pytest.raises(ValueError, match=match):
        depth_camera_views(car, 2, np.random.default_rng(0), **kwargs)


def test_placement_and_sweep_reject_malformed_settings():
    rng = np.random.default_rng(0)
    with pytest.raises(ValueError, match="size: expected"):  # numpy's own message named nothing
        random_vehicle_placement("abc", rng)
    with pytest.raises(ValueError, match="fov_deg: expected a number"):
        random_vehicle_placement((4.0, 1.7, 1.5), rng, fov_deg="90")
    meshes, ids, bounds = _room()
    with pytest.raises(ValueError, match="fov_deg: expected a number"):
        rgbd_room_sweep(meshes, ids, bounds, rng=rng, fov_deg="58")
    with pytest.raises(ValueError, match="n_poses x width x height: expected at most"):
        rgbd_room_sweep(meshes, ids, bounds, n_poses=1000, rng=rng)


# ------------------------------------------------------------------------------------------------------- depth camera


def test_depth_views_lie_on_mesh_in_mesh_frame(car):
    shifted = car.copy()
    shifted.apply_translation([5.0, -2.0, 1.0])  # the views must follow the mesh's own frame
    views = depth_camera_views(shifted, 8, np.random.default_rng(0), noise=0.0)
    assert len(views) == 8
    assert all(v.shape[1] == 3 and len(v) > 500 for v in views)
    pts = _sample(np.concatenate(views), 800)
    assert _mesh_distance(shifted, pts).max() < 1e-4


def test_noisy_depth_views_within_five_sigma(car):
    views = depth_camera_views(car, 4, np.random.default_rng(1), noise=0.002)
    pts = _sample(np.concatenate(views), 800)
    d = _mesh_distance(car, pts)
    assert d.max() < 5 * 0.002
    assert np.median(d) > 0.15 * 0.002  # and the noise is there (~0.4 sigma off the surface; 0 without)


def test_depth_views_see_from_above_not_below(car):
    views = depth_camera_views(car, 8, np.random.default_rng(2), noise=0.0, elevation_deg=(20.0, 40.0))
    pts = np.concatenate(views)
    assert (pts[:, 2] > 0.7).mean() > 0.1  # the roof (z = +0.75) is seen
    assert (pts[:, 2] < -0.74).mean() < 0.01  # the underside is not


def test_depth_views_deterministic_and_validated(car):
    a = depth_camera_views(car, 3, np.random.default_rng(5))
    b = depth_camera_views(car, 3, np.random.default_rng(5))
    assert all(np.array_equal(x, y) for x, y in zip(a, b, strict=True))
    with pytest.raises(ValueError, match="n_views"):
        depth_camera_views(car, 0, np.random.default_rng(0))
    with pytest.raises(ValueError, match="rng"):
        depth_camera_views(car, 2, None)
    with pytest.raises(ValueError, match="noise"):
        depth_camera_views(car, 2, np.random.default_rng(0), noise=-1.0)
    with pytest.raises(ValueError, match="mesh"):
        depth_camera_views(trimesh.Trimesh(), 2, np.random.default_rng(0))


# --------------------------------------------------------------------------------------------------------- room sweep


def _room() -> tuple[list[trimesh.Trimesh], list[int], np.ndarray]:
    lx, ly, lz = 6.0, 5.0, 2.6
    floor = trimesh.creation.box((lx, ly, 0.02))
    floor.apply_translation([lx / 2, ly / 2, -0.01])
    meshes, ids = [floor], [0]
    for k, (c, e) in enumerate(
        [
            ([lx / 2, 0, lz / 2], (lx, 0.02, lz)),
            ([lx / 2, ly, lz / 2], (lx, 0.02, lz)),
            ([0, ly / 2, lz / 2], (0.02, ly, lz)),
            ([lx, ly / 2, lz / 2], (0.02, ly, lz)),
        ]
    ):
        w = trimesh.creation.box(e)
        w.apply_translation(c)
        meshes.append(w)
        ids.append(1 + k)
    table = trimesh.creation.box((1.2, 0.7, 0.75))
    table.apply_translation([3.0, 2.5, 0.375])
    table.visual.face_colors = [200, 30, 30, 255]
    chair = trimesh.creation.icosphere(3, radius=0.3)
    chair.apply_translation([1.8, 1.6, 0.3])
    cabinet = trimesh.creation.box((0.5, 0.9, 1.0))
    cabinet.apply_translation([4.5, 3.5, 0.5])
    meshes += [table, chair, cabinet]
    ids += [10, 11, 12]
    return meshes, ids, np.array([[0, 0, 0], [lx, ly, lz]])


def test_room_sweep_labels_match_nearest_mesh():
    meshes, ids, bounds = _room()
    scan = rgbd_room_sweep(
        meshes, ids, bounds, n_poses=6, rng=np.random.default_rng(0), width=64, height=48, noise=0.0, noise_per_m=0.0
    )
    assert len(scan.points) > 0.9 * 6 * 64 * 48  # a closed room: nearly every ray hits
    assert set(np.unique(scan.instance)) <= set(ids) and {10, 11, 12} <= set(np.unique(scan.instance))
    idx = np.random.default_rng(0).choice(len(scan.points), 600, replace=False)
    pts, lab = scan.points[idx], scan.instance[idx]
    dist = np.stack([_mesh_distance(m, pts) for m in meshes], axis=1)  # (600, M)
    own = dist[np.arange(len(idx)), [ids.index(i) for i in lab]]
    assert own.max() < 1e-4
    assert np.all(own <= dist.min(axis=1) + 1e-6)
    # each point is the first surface its camera's ray meets, with every mesh in the way: nothing is seen through a
    # wall or the floor (cast again with trimesh's embree, independently of the scanner's open3d)
    eye = scan.poses[scan.camera[idx], :3, 3]
    ray = (pts - eye) / np.linalg.norm(pts - eye, axis=1, keepdims=True)
    room = trimesh.util.concatenate(meshes)
    hits, ray_idx, tri = RayMeshIntersector(room).intersects_location(eye, ray, multiple_hits=False)
    first = np.full(len(idx), np.inf)
    first[ray_idx] = np.linalg.norm(hits - eye[ray_idx], axis=1)
    assert np.allclose(first, np.linalg.norm(pts - eye, axis=1), atol=1e-4)
    # normals are the hit surface's (up to sign), turned to face the camera that saw the point
    along = np.abs(np.sum(scan.normals[idx][ray_idx] * room.face_normals[tri], axis=1))
    assert np.mean(along > 0.999) > 0.99  # a few points on an edge may pick the neighbouring face
    assert np.all(np.sum(scan.normals[idx] * (eye - pts), axis=1) > 0)
    # colours follow the hit mesh
    assert np.all(scan.colors[scan.instance == 10] == [200, 30, 30])


def test_room_sweep_cameras_and_noise():
    meshes, ids, bounds = _room()
    scan = rgbd_room_sweep(meshes, ids, bounds, n_poses=5, rng=np.random.default_rng(1), width=64, height=48)
    heights = scan.poses[:, 2, 3]
    assert np.all((heights >= 1.2) & (heights <= 1.6))
    assert np.all(scan.poses[:, 2, 2] < 0)  # optical axis (camera z) points slightly down
    assert np.all(np.abs(scan.poses[:, 2, 2]) < 0.6)
    eye = scan.poses[scan.camera, :3, 3]
    depth_m = np.linalg.norm(scan.points - eye, axis=1)
    idx = np.random.default_rng(0).choice(len(scan.points), 500, replace=False)
    dist = np.stack([_mesh_distance(m, scan.points[idx]) for m in meshes], axis=1).min(axis=1)
    sigma = 0.005 + 0.0025 * depth_m[idx]
    assert np.all(dist < 5 * sigma)
    assert np.median(dist / sigma) > 0.15  # the default noise is on (0 with noise=0, noise_per_m=0)
    again = rgbd_room_sweep(meshes, ids, bounds, n_poses=5, rng=np.random.default_rng(1), width=64, height=48)
    assert np.array_equal(scan.points, again.points) and np.array_equal(scan.instance, again.instance)


def test_room_sweep_validation():
    meshes, ids, bounds = _room()
    rng = np.random.default_rng(0)
    with pytest.raises(ValueError, match="instance_ids"):
        rgbd_room_sweep(meshes, ids[:-1], bounds, rng=rng)
    with pytest.raises(ValueError, match="room_bounds"):
        rgbd_room_sweep(meshes, ids, [[0, 0, 0], [6, 5]], rng=rng)
    with pytest.raises(ValueError, match="room_bounds"):
        rgbd_room_sweep(meshes, ids, [[0, 0, 0], [6, 5, 1.0]], rng=rng)
    with pytest.raises(ValueError, match="meshes"):
        rgbd_room_sweep([], [], bounds, rng=rng)
    with pytest.raises(ValueError, match="n_poses"):
        rgbd_room_sweep(meshes, ids, bounds, n_poses=0, rng=rng)
    with pytest.raises(ValueError, match="rng"):
        rgbd_room_sweep(meshes, ids, bounds)


# ------------------------------------------------------------------------------------------------ realism vs KITTI


def test_points_vs_range_plot_writes_png(tmp_path):
    out = tmp_path / "p.png"
    points_vs_range_plot([(10.0, 1000), (30.0, 0)], [(12.0, 700)], out)
    assert out.stat().st_size > 1000


@pytest.mark.realdata
@pytest.mark.skipif(not (REAL_DATA / "kitti" / "cars" / "index.json").exists(), reason="real data absent")
def test_simulated_counts_resemble_kitti_crops():
    """Evaluation only: median points per car in 10-40 m bins within a factor 2.5 of the real crops."""
    real = real_points_vs_range(REAL_DATA / "kitti" / "cars" / "index.json")
    sim = simulate_points_vs_range(80, seed=0)
    edges = [10, 20, 30, 40]
    for (_, ms, ns), (_, mr, nr) in zip(binned_medians(sim, edges), binned_medians(real, edges), strict=True):
        assert ns > 5 and nr > 3
        assert 1 / 2.5 < ms / mr < 2.5, (ms, mr)


@pytest.mark.parametrize(("kwargs", "match"), [
    ({"n_cars": 0, "seed": 0}, "n_cars: expected an integer >= 1"),  # was an empty list (NaN medians)
    ({"n_cars": 2, "seed": -1}, "seed: expected an integer >= 0"),  # was numpy's "expected non-negative integer"
])
def test_simulate_points_vs_range_rejects_bad_arguments(kwargs, match):
    with pytest.raises(ValueError, match=match):
        simulate_points_vs_range(**kwargs)


@pytest.mark.parametrize(("argv", "message"), [
    (["--n", "0"], "--n: expected an int >= 1"),
    (["--seed", "-1"], "--seed: expected an int >= 0, got -1"),  # was a traceback from numpy
    (["--out", "/etc/passwd/p.png"], "--out: "),  # was a FileNotFoundError, after the whole simulation
])
def test_lidar_stats_cli_bad_arguments_are_one_line_errors(argv, message, capsys, monkeypatch, tmp_path):
    import model_core.synth.lidar_stats as ls

    def no_simulation(*a, **k):
        raise AssertionError("simulated before the arguments were checked")

    monkeypatch.setattr(ls, "simulate_points_vs_range", no_simulation)
    argv = argv if "--out" in argv else [*argv, "--out", str(tmp_path / "p.png")]
    with pytest.raises(SystemExit) as e:
        ls.main(argv)
    last = capsys.readouterr().err.strip().splitlines()[-1]
    assert e.value.code == 2 and last.startswith(f"python -m model_core.synth.lidar_stats: error: {message}")


def test_lidar_stats_cli_writes_into_a_new_folder(tmp_path, capsys):
    from model_core.synth.lidar_stats import main

    out = tmp_path / "new" / "p.png"  # savefig raised FileNotFoundError here, after the simulation
    main(["--n", "2", "--out", str(out)])
    assert out.stat().st_size > 1000 and "sim_median" in capsys.readouterr().out
