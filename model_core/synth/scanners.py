"""Ray-cast sensors: a rotating multi-beam LiDAR, a PCN-style depth camera and an RGB-D sweep through a room.

All three cast rays with Open3D's ``RaycastingScene`` (Embree underneath). Measured on this project's 2-core machines
against trimesh's ``RayMeshIntersector`` (embreex), 100k rays on a 20k-face mesh: Open3D build + cast 22-32 ms and
it returns the hit distance, triangle id, geometry id and face normal directly; trimesh ``intersects_first`` 30-57 ms
(build + cast, triangle id only; distances need a second pass) and ``intersects_location`` 40-120 ms. Both agree on
every hit triangle. Embree works in float32 (hit distances good to ~1e-7 * range), so every hit is refined in
float64 against the plane of the triangle it hit: scanned points lie on the mesh to ~1e-12 m.

Frames (docs/conventions.md):
- LiDAR: sensor frame, x forward, y left, z up, metres, origin at the sensor; the ground is the plane
  ``z = -mount_height``. Rays are cast in the *box frame* (the ray origins and directions are moved into it), so the
  mesh is used as given, the crop is an axis-aligned test, and the ground is ``z = -box.center_z - mount_height``.
- Depth camera: points come back in the mesh's own frame.
- Room sweep: the scene frame, z up, metres, floor at ``z = room_bounds[0, 2]`` (0 for synthetic rooms).

Every scanner takes a ``numpy.random.Generator``; the same generator state gives the same scan.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, NamedTuple

import numpy as np
import trimesh

from model_core.geometry.boxes import Box3D
from model_core.geometry.transforms import rotation_z
from model_core.geometry.validation import check_count, check_finite, check_nonnegative, check_positive

# The most rays one scan casts at once (~200-300 bytes of working memory each, so ~2-3 GB at the limit): far above
# every default (HDL-64E: 64 x 2083 per turn; depth camera: 8 x 160 x 120; room sweep: 6 x 320 x 240), and a clear
# ValueError instead of a MemoryError deep inside numpy or Open3D for absurd sensor settings.
MAX_RAYS = 10_000_000

# ----------------------------------------------------------------------------------------------------------------
# validation and ray casting helpers
# ----------------------------------------------------------------------------------------------------------------


def _check_mesh(mesh: Any, name: str = "mesh") -> trimesh.Trimesh:
    if not isinstance(mesh, trimesh.Trimesh):
        raise ValueError(f"{name}: expected a trimesh.Trimesh, got {type(mesh).__name__}")
    if len(mesh.faces) == 0:
        raise ValueError(f"{name}: expected a mesh with at least 1 face, got 0 faces")
    if not np.all(np.isfinite(mesh.vertices)):
        raise ValueError(f"{name}: expected finite vertex coordinates")
    faces = np.asarray(mesh.faces)
    if faces.min() < 0 or faces.max() >= len(mesh.vertices):
        raise ValueError(
            f"{name}: expected face indices in [0, {len(mesh.vertices)}) (its vertex count), got "
            f"[{faces.min()}, {faces.max()}]"
        )
    if not mesh.area > 0:
        raise ValueError(f"{name}: expected a mesh with a positive surface area, got a degenerate one (area 0)")
    return mesh


def _real(value: Any, name: str) -> float:
    """``value`` as a float, raising ``ValueError`` unless it is a finite real number (not a bool or a string)."""
    if isinstance(value, bool) or not isinstance(value, int | float | np.integer | np.floating):
        raise ValueError(f"{name}: expected a number, got {value!r}")
    return check_finite(value, name)


def _check_number(value: Any, name: str, lo: float, hi: float, lo_open: bool = False) -> None:
    """Raise ``ValueError`` unless ``value`` is a finite number in [lo, hi] (``(lo, hi]`` with ``lo_open``)."""
    v = _real(value, name)
    if not (lo < v if lo_open else lo <= v) or not v <= hi:
        raise ValueError(f"{name}: expected a number in {'(' if lo_open else '['}{lo:g}, {hi:g}], got {value!r}")


def _check_pair(value: Any, name: str) -> tuple[float, float]:
    """``(low, high)``: two finite numbers; ``ValueError`` naming ``name`` otherwise (the order is checked later)."""
    if isinstance(value, str) or not isinstance(value, tuple | list | np.ndarray) or len(value) != 2:
        raise ValueError(f"{name}: expected a pair (low, high) of numbers, got {value!r}")
    return _real(value[0], name), _real(value[1], name)


def _check_ray_budget(n_rays: int, what: str) -> None:
    if n_rays > MAX_RAYS:
        raise ValueError(f"{what}: expected at most {MAX_RAYS:,} rays per scan, got {n_rays:,}")


def _check_rng(rng: Any) -> np.random.Generator:
    if not isinstance(rng, np.random.Generator):
        raise ValueError(f"rng: expected a numpy.random.Generator, got {type(rng).__name__}")
    return rng


class _Hits(NamedTuple):
    t: np.ndarray  # (R,) float64 hit distance along the unit ray, inf for a miss
    geometry: np.ndarray  # (R,) int64 index of the mesh hit, -1 for a miss
    primitive: np.ndarray  # (R,) int64 triangle index within that mesh, -1 for a miss
    normal: np.ndarray  # (R, 3) float64 face normal of the hit triangle (zeros for a miss)


def _cast(meshes: list[trimesh.Trimesh], origins: np.ndarray, dirs: np.ndarray) -> _Hits:
    """First hit of each ray against several meshes. origins, dirs: (R, 3), dirs unit length."""
    try:
        import open3d as o3d  # heavy import, only where rays are cast
    except ModuleNotFoundError as e:  # serve-only environments have the core without it
        raise ModuleNotFoundError(
            "the simulated scanners cast their rays with open3d, which is not installed here: `make examples` (or "
            "pip install -e '.[scan]') adds it to make serve's environment; make test's has it", name="open3d") from e

    scene = o3d.t.geometry.RaycastingScene()
    ids = []
    for m in meshes:
        ids.append(
            scene.add_triangles(
                o3d.core.Tensor(np.ascontiguousarray(m.vertices, dtype=np.float32)),
                o3d.core.Tensor(np.ascontiguousarray(m.faces, dtype=np.uint32)),
            )
        )
    rays = o3d.core.Tensor(np.ascontiguousarray(np.concatenate([origins, dirs], axis=1), dtype=np.float32))
    out = scene.cast_rays(rays)
    t = out["t_hit"].numpy().astype(np.float64)
    hit = np.isfinite(t)
    gid_raw = out["geometry_ids"].numpy().astype(np.int64)
    lookup = {g: i for i, g in enumerate(ids)}
    geometry = np.full(len(t), -1, dtype=np.int64)
    geometry[hit] = np.vectorize(lookup.__getitem__, otypes=[np.int64])(gid_raw[hit]) if hit.any() else []
    primitive = np.where(hit, out["primitive_ids"].numpy().astype(np.int64), -1)
    normal = np.zeros((len(t), 3))
    # refine in float64: intersect each ray with its hit triangle's plane (Embree works in float32, which puts
    # points up to ~1e-7 * range off the surface and, e.g., just outside a crop box that the surface touches)
    for g in np.unique(geometry[hit]):
        sel = np.nonzero(geometry == g)[0]
        m = meshes[g]
        n = m.face_normals[primitive[sel]]  # (S, 3) float64 unit normals
        v0 = m.vertices[m.faces[primitive[sel], 0]]
        denom = np.sum(n * dirs[sel], axis=1)
        ok = np.abs(denom) > 1e-12  # grazing hits keep the float32 distance
        t[sel[ok]] = np.sum(n[ok] * (v0[ok] - origins[sel[ok]]), axis=1) / denom[ok]
        normal[sel] = n
    return _Hits(t=t, geometry=geometry, primitive=primitive, normal=normal)


# ----------------------------------------------------------------------------------------------------------------
# (a) rotating multi-beam LiDAR
# ----------------------------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class LidarConfig:
    """A rotating multi-beam LiDAR, by default KITTI's Velodyne HDL-64E.

    Beams: two blocks of ``beams // 2`` lasers, evenly spaced: the upper block from ``elev_max_deg`` down to
    ``elev_upper_min_deg`` (~1/3 deg apart), the lower block from ``elev_lower_max_deg`` down to ``elev_min_deg``
    (~1/2 deg apart). The whole beam fan turns by a random phase in ``[0, az_step_deg)`` per scan.

    Returns: Gaussian range noise ``range_noise`` (m, along the ray); every return is lost with probability
    ``dropout``; every beam is lost entirely with probability ``beam_dropout``; returns beyond ``max_range`` are lost.

    Return strength (the far-range falloff): the HDL-64E datasheet gives 120 m for 80 % reflectivity and 50 m for
    10 %, i.e. the usual ``signal ~ reflectivity * cos(incidence) / range**2`` law. Each scan draws one surface
    reflectivity, log-uniform in ``reflectivity`` (dark to white paint), and a ray returns only while
    ``reflectivity * cos(incidence) * speckle / 0.8 >= (range / max_range)**2``, with a per-ray log-normal speckle
    of sigma ``speckle``. ``reflectivity=None`` turns this off (every ray within ``max_range`` returns). The ground
    has reflectivity 0.15 (asphalt).

    Occlusion by other objects (KITTI's labels include partly hidden cars): with probability ``occlusion_prob`` a
    random azimuth interval covering ``occlusion_frac`` (uniform range) of the car's angular extent is removed;
    half of those occluders are "low" (a car in front) and remove only the rays below a random elevation between the
    car's bottom and top.

    Where the defaults come from: ``az_step_deg = 0.1728`` is the HDL-64E's firing rate at KITTI's 10 Hz (~2083
    shots per laser per turn; the datasheet's 0.08-0.09 deg holds at 5 Hz), ``dropout`` ~10 % and ``beam_dropout``
    are sensor-level losses, ``occlusion_prob = 0.5`` follows KITTI's labels (about half of the labelled cars are
    partly occluded). With these, simulated points per car agree with the real KITTI crops in
    ``shared/real-data/kitti/cars`` to within a factor ~1.3-2 per range bin (``model_core.synth.lidar_stats``); the
    real crops were used to check, not to fit.

    Crop: like KITTI/PCN crops, the returned points are those inside the box, except that points less than
    ``crop_floor`` (m) above the box bottom are dropped. The box bottom lies on the ground, so with
    ``crop_floor = 0`` about half of the ground returns inside the footprint would survive the range noise; the
    default 0.05 m removes them (about 10 sigma of the vertical noise on near-horizontal rays) and loses only the
    bottom 5 cm of the tyres.
    """

    beams: int = 64
    elev_max_deg: float = 2.0
    elev_upper_min_deg: float = -8.33
    elev_lower_max_deg: float = -8.83
    elev_min_deg: float = -24.9
    az_step_deg: float = 0.1728
    mount_height: float = 1.73
    range_noise: float = 0.02
    dropout: float = 0.1
    beam_dropout: float = 0.02
    max_range: float = 120.0
    reflectivity: tuple[float, float] | None = (0.05, 0.8)
    speckle: float = 0.5
    occlusion_prob: float = 0.5
    occlusion_frac: tuple[float, float] = (0.2, 0.7)
    crop_floor: float = 0.05

    def __post_init__(self) -> None:
        if isinstance(self.beams, bool) or not isinstance(self.beams, int) or self.beams < 2 or self.beams % 2:
            raise ValueError(f"beams: expected an even int >= 2, got {self.beams!r}")
        for name in ("elev_max_deg", "elev_upper_min_deg", "elev_lower_max_deg", "elev_min_deg", "az_step_deg",
                     "mount_height", "range_noise", "dropout", "beam_dropout", "max_range", "speckle",
                     "occlusion_prob", "crop_floor"):
            _real(getattr(self, name), name)
        if not (
            self.elev_max_deg > self.elev_upper_min_deg >= self.elev_lower_max_deg > self.elev_min_deg
            and self.elev_min_deg > -90
            and self.elev_max_deg < 90
        ):
            raise ValueError(
                "elev_*_deg: expected 90 > elev_max_deg > elev_upper_min_deg >= elev_lower_max_deg > "
                f"elev_min_deg > -90, got {self.elev_max_deg}, {self.elev_upper_min_deg}, "
                f"{self.elev_lower_max_deg}, {self.elev_min_deg}"
            )
        if not 0 < self.az_step_deg <= 10:
            raise ValueError(f"az_step_deg: expected a number in (0, 10], got {self.az_step_deg!r}")
        _check_ray_budget(int(self.beams * np.ceil(360.0 / self.az_step_deg)), "beams, az_step_deg")
        check_positive(self.mount_height, "mount_height")
        check_nonnegative(self.range_noise, "range_noise")
        check_positive(self.max_range, "max_range")
        check_nonnegative(self.crop_floor, "crop_floor")
        for name in ("dropout", "beam_dropout", "occlusion_prob"):
            v = getattr(self, name)
            if not 0 <= v < 1:
                raise ValueError(f"{name}: expected a probability in [0, 1), got {v!r}")
        if self.reflectivity is not None:
            r_lo, r_hi = _check_pair(self.reflectivity, "reflectivity")
            if not 0 < r_lo <= r_hi <= 1:
                raise ValueError(f"reflectivity: expected 0 < low <= high <= 1 or None, got {self.reflectivity!r}")
        check_nonnegative(self.speckle, "speckle")
        lo, hi = _check_pair(self.occlusion_frac, "occlusion_frac")
        if not 0 <= lo <= hi <= 1:
            raise ValueError(f"occlusion_frac: expected 0 <= low <= high <= 1, got {self.occlusion_frac!r}")

    def elevations_deg(self) -> np.ndarray:
        """(beams,) beam elevations in degrees, top beam first."""
        half = self.beams // 2
        upper = np.linspace(self.elev_max_deg, self.elev_upper_min_deg, half)
        lower = np.linspace(self.elev_lower_max_deg, self.elev_min_deg, half)
        return np.concatenate([upper, lower])

    def noise_free(self) -> LidarConfig:
        """The same sensor with no noise, no dropout, no occluders and an exact box crop (for tests)."""
        from dataclasses import replace

        return replace(
            self, range_noise=0.0, dropout=0.0, beam_dropout=0.0, occlusion_prob=0.0, crop_floor=0.0, reflectivity=None
        )


class LidarScan(NamedTuple):
    """One car's share of a LiDAR sweep.

    points: (N, 3) float64, sensor frame, metres, inside the box.
    ranges: (N,) float64 measured range (m) of each point.
    beam: (N,) int64 beam index (0 = top beam) of each point.
    on_ground: (N,) bool, True for returns from the ground plane (only possible with ``crop_floor`` ~ 0).
    n_rays: int, rays cast (for timing and diagnostics).
    """

    points: np.ndarray
    ranges: np.ndarray
    beam: np.ndarray
    on_ground: np.ndarray
    n_rays: int


def _box_params(box: Any) -> tuple[np.ndarray, np.ndarray, float]:
    try:
        center = np.asarray(box.center, dtype=np.float64).reshape(3)
        size = np.asarray(box.size, dtype=np.float64).reshape(3)
        yaw = float(box.yaw)
    except (AttributeError, ValueError, TypeError) as e:
        raise ValueError(f"box: expected a Box3D with center (3,), size (3,) and yaw, got {box!r}") from e
    if not (np.all(np.isfinite(center)) and np.all(np.isfinite(size)) and np.isfinite(yaw) and np.all(size > 0)):
        raise ValueError(f"box: expected a finite centre, a positive size and a finite yaw, got {box!r}")
    return center, size, yaw


def _azimuth_sector(center: np.ndarray, size: np.ndarray, yaw: float, margin: float) -> tuple[float, float]:
    """Azimuth interval [start, start + width] (rad) covering the box seen from the origin, plus margin."""
    l, w, _ = size
    corners = np.array([[l, w], [l, -w], [-l, -w], [-l, w]]) / 2 @ rotation_z(yaw)[:2, :2].T + center[:2]  # (4, 2)
    if np.linalg.norm(center[:2]) <= np.hypot(l, w) / 2 + margin:  # sensor next to or inside the box
        return -np.pi, 2 * np.pi
    ref = np.arctan2(center[1], center[0])
    rel = np.angle(np.exp(1j * (np.arctan2(corners[:, 1], corners[:, 0]) - ref)))  # (4,) in (-pi, pi]
    lo, hi = rel.min() - margin, rel.max() + margin
    return ref + lo, hi - lo


def scan_vehicle_lidar(
    mesh: trimesh.Trimesh,
    box: Box3D,
    config: LidarConfig = LidarConfig(),  # noqa: B008 - frozen dataclass, safe as a default
    rng: np.random.Generator | None = None,
    ground: bool = True,
) -> LidarScan:
    """Scan one car with a rotating LiDAR and crop its points with its box.

    mesh: the car in the box frame (origin at the box's geometric centre, x forward, y left, z up, metres).
    box: where the car stands in the sensor frame; for a car on the ground ``box.center[2] = -mount_height + h/2``.
    config: the sensor (``config.noise_free()`` for exact points).
    rng: numpy Generator for the scan phase, noise, dropout and occluders (required).
    ground: if True the ground plane ``z = -config.mount_height`` stops rays (rays that reach it first are lost
        to the car; they return ground points, which the crop removes unless ``crop_floor`` is ~0).

    Only rays whose azimuth falls in the box's angular sector (plus 0.5 deg) and whose elevation can reach the box
    are cast. Returns a LidarScan; N may be 0 (a far or fully occluded car).
    """
    mesh = _check_mesh(mesh)
    rng = _check_rng(rng)
    if not isinstance(config, LidarConfig):
        raise ValueError(f"config: expected a LidarConfig, got {type(config).__name__}")
    center, size, yaw = _box_params(box)

    # rays: beams x azimuth columns over the car's sector
    margin = np.deg2rad(0.5)
    az0, width = _azimuth_sector(center, size, yaw, margin)
    step = np.deg2rad(config.az_step_deg)
    phase = rng.uniform(0.0, step)
    first = np.ceil((az0 - phase) / step)
    az = phase + step * np.arange(first, first + np.floor(width / step) + 1)  # (A,)
    elev = np.deg2rad(config.elevations_deg())  # (E,)
    horiz = max(np.linalg.norm(center[:2]) - np.hypot(size[0], size[1]) / 2, 1e-3)
    z_top, z_bot = center[2] + size[2] / 2, center[2] - size[2] / 2
    e_hi = np.arctan2(z_top, horiz if z_top > 0 else horiz + np.hypot(size[0], size[1]))
    e_lo = np.arctan2(z_bot, horiz if z_bot < 0 else horiz + np.hypot(size[0], size[1]))
    beam_ids = np.nonzero((elev <= e_hi + margin) & (elev >= e_lo - margin))[0]  # (E',)
    ee, aa = np.meshgrid(elev[beam_ids], az, indexing="ij")  # (E', A)
    beam = np.broadcast_to(beam_ids[:, None], ee.shape).ravel()
    dirs = np.stack([np.cos(ee) * np.cos(aa), np.cos(ee) * np.sin(aa), np.sin(ee)], axis=-1).reshape(-1, 3)
    n_rays = len(dirs)
    if n_rays == 0:  # the box is outside every beam's elevation
        empty = np.zeros((0, 3))
        return LidarScan(empty, np.zeros(0), np.zeros(0, np.int64), np.zeros(0, bool), 0)

    # cast in the box frame: p_box = R^T (p - c)
    rot = rotation_z(yaw)
    origin_box = -center @ rot  # (3,)
    dirs_box = dirs @ rot  # (R, 3)
    hits = _cast([mesh], np.broadcast_to(origin_box, dirs_box.shape), dirs_box)
    t = hits.t
    cos_inc = np.abs(np.sum(hits.normal * dirs_box, axis=1))  # (R,)
    on_ground = np.zeros(n_rays, dtype=bool)
    if ground:
        with np.errstate(divide="ignore"):
            t_ground = np.where(dirs[:, 2] < 0, -config.mount_height / dirs[:, 2], np.inf)
        on_ground = t_ground < t
        t = np.minimum(t, t_ground)
        cos_inc = np.where(on_ground, -dirs[:, 2], cos_inc)

    # sensor effects: weak returns, whole beams, single returns, occluded sectors, then range noise
    keep = np.isfinite(t) & (t <= config.max_range)
    if config.reflectivity is not None:
        r_lo, r_hi = config.reflectivity
        rho = np.where(on_ground, 0.15, np.exp(rng.uniform(np.log(r_lo), np.log(r_hi))))
        signal = rho * cos_inc / 0.8 * np.exp(rng.normal(0.0, config.speckle, n_rays))
        with np.errstate(invalid="ignore"):
            keep &= signal >= (t / config.max_range) ** 2
    if config.beam_dropout > 0:
        lost = rng.random(config.beams) < config.beam_dropout
        keep &= ~lost[beam]
    if config.dropout > 0:
        keep &= rng.random(n_rays) >= config.dropout
    if config.occlusion_prob > 0 and rng.random() < config.occlusion_prob:
        rel_az = np.angle(np.exp(1j * (np.arctan2(dirs[:, 1], dirs[:, 0]) - az0)))
        frac = rng.uniform(*config.occlusion_frac)
        car_width = max(width - 2 * margin, 0.0)
        start = margin + rng.uniform(0.0, car_width * (1 - frac))
        hidden = (rel_az >= start) & (rel_az <= start + frac * car_width)
        if rng.random() < 0.5:  # a low occluder (a car in front): hides rays below a random elevation
            hidden &= np.arcsin(dirs[:, 2]) <= rng.uniform(e_lo, e_hi)
        keep &= ~hidden
    if config.range_noise > 0:
        t = t + rng.normal(0.0, config.range_noise, n_rays)

    pts_box = origin_box + t[:, None] * dirs_box  # (R, 3), inf/nan for misses (masked by keep)
    half = size / 2 + 1e-9  # ground hits lie exactly on the bottom face: keep them despite rounding
    with np.errstate(invalid="ignore"):
        inside = np.all(np.abs(pts_box[:, :2]) <= half[:2], axis=1)
        inside &= (pts_box[:, 2] <= half[2]) & (pts_box[:, 2] >= -half[2] + config.crop_floor)
    keep &= inside
    points = (t[keep, None] * dirs[keep]).astype(np.float64)
    return LidarScan(points=points, ranges=t[keep], beam=beam[keep], on_ground=on_ground[keep], n_rays=n_rays)


def random_vehicle_placement(
    size: Any,
    rng: np.random.Generator,
    range_min: float = 5.0,
    range_max: float = 60.0,
    fov_deg: float = 90.0,
    mount_height: float = 1.73,
) -> Box3D:
    """A random box for a car of the given size standing on the ground, in the sensor frame.

    size: (l, w, h) metres. The centre's horizontal range r follows a Gamma(2, 12 m) law (mode 12 m, mean 24 m,
    a long tail: roughly KITTI's labelled-car distribution) truncated to [range_min, range_max]; its azimuth is
    uniform in the front-facing +-fov_deg/2 (KITTI labels are cropped to the camera view; 360 for a full circle);
    yaw is uniform in [-pi, pi); the wheels touch the ground: ``center z = -mount_height + h/2``.
    """
    rng = _check_rng(rng)
    try:
        s = np.asarray(size, dtype=np.float64)
    except (TypeError, ValueError) as e:
        raise ValueError(f"size: expected (l, w, h) with 3 positive numbers, got {size!r}") from e
    if s.shape != (3,) or not np.all(np.isfinite(s)) or not np.all(s > 0):
        raise ValueError(f"size: expected (l, w, h) with 3 positive numbers, got {size!r}")
    range_min = check_positive(range_min, "range_min")
    range_max = check_positive(range_max, "range_max")
    if range_max <= range_min:
        raise ValueError(f"range_max: expected a number > range_min = {range_min}, got {range_max}")
    _check_number(fov_deg, "fov_deg", 0, 360, lo_open=True)
    mount_height = check_positive(mount_height, "mount_height")
    for _ in range(1000):
        r = rng.gamma(2.0, 12.0)
        if range_min <= r <= range_max:
            break
    else:  # pragma: no cover - only for a window far out in the tail
        r = rng.uniform(range_min, range_max)
    az = np.deg2rad(rng.uniform(-fov_deg / 2, fov_deg / 2))
    center = np.array([r * np.cos(az), r * np.sin(az), -mount_height + s[2] / 2])
    return Box3D(center=center, size=s, yaw=float(rng.uniform(-np.pi, np.pi)))


# ----------------------------------------------------------------------------------------------------------------
# pinhole cameras: shared by (b) and (c)
# ----------------------------------------------------------------------------------------------------------------


def _look_at(eye: np.ndarray, target: np.ndarray, up: np.ndarray) -> np.ndarray:
    """(3, 3) camera-to-world rotation; columns: right, down, forward (OpenCV camera axes)."""
    fwd = target - eye
    fwd = fwd / np.linalg.norm(fwd)
    right = np.cross(fwd, up)
    if np.linalg.norm(right) < 1e-9:  # looking straight along up
        right = np.cross(fwd, np.array([1.0, 0.0, 0.0]) if abs(fwd[0]) < 0.9 else np.array([0.0, 1.0, 0.0]))
    right = right / np.linalg.norm(right)
    down = np.cross(fwd, right)
    return np.stack([right, down, fwd], axis=1)


def _pixel_dirs(width: int, height: int, fov_deg: float) -> tuple[np.ndarray, np.ndarray]:
    """Camera-frame ray directions of every pixel centre: (H*W, 3) unit vectors and (H*W,) their z (cos angle).

    fov_deg is the horizontal field of view; square pixels.
    """
    f = (width / 2) / np.tan(np.deg2rad(fov_deg) / 2)
    u, v = np.meshgrid(np.arange(width) + 0.5, np.arange(height) + 0.5)  # (H, W)
    d = np.stack([(u - width / 2) / f, (v - height / 2) / f, np.ones_like(u)], axis=-1).reshape(-1, 3)
    n = np.linalg.norm(d, axis=1)
    return d / n[:, None], 1.0 / n


# ----------------------------------------------------------------------------------------------------------------
# (b) PCN-style depth camera
# ----------------------------------------------------------------------------------------------------------------


def depth_camera_views(
    mesh: trimesh.Trimesh,
    n_views: int = 8,
    rng: np.random.Generator | None = None,
    width: int = 160,
    height: int = 120,
    fov_deg: float = 50.0,
    noise: float = 0.002,
    elevation_deg: tuple[float, float] = (0.0, 40.0),
    up: Any = (0.0, 0.0, 1.0),
) -> list[np.ndarray]:
    """Back-projected depth renders of one object from random views, like PCN's ShapeNet partials.

    Each view: a pinhole camera (width x height pixels, horizontal field of view fov_deg) on a sphere around the
    centre of the mesh's bounding box, at a uniform random azimuth and an elevation uniform in elevation_deg above
    the plane normal to ``up`` (z up: the box frame of docs/conventions.md; pass (0, 1, 0) for a y-up ShapeNet mesh),
    looking at the centre, at the distance where the bounding sphere just fits the narrower field of view (times
    U(1.0, 1.2)). Depth noise: Gaussian, sigma ``noise`` (mesh units) along the ray.

    Returns n_views arrays (N_i, 3) float64 in the mesh's own frame, one per view (N_i may differ; 0 never happens
    for a closed object in view).
    """
    mesh = _check_mesh(mesh)
    rng = _check_rng(rng)
    n_views = check_count(n_views, "n_views", 1)
    width = check_count(width, "width", 2)
    height = check_count(height, "height", 2)
    _check_ray_budget(n_views * width * height, "n_views x width x height")
    _check_number(fov_deg, "fov_deg", 1, 170)
    noise = check_nonnegative(noise, "noise")
    e_lo, e_hi = _check_pair(elevation_deg, "elevation_deg")
    if not -90 <= e_lo <= e_hi <= 90:
        raise ValueError(f"elevation_deg: expected -90 <= low <= high <= 90, got {elevation_deg!r}")
    try:
        up_v = np.asarray(up, dtype=np.float64)
    except (TypeError, ValueError) as e:
        raise ValueError(f"up: expected a finite non-zero 3-vector, got {up!r}") from e
    if up_v.shape != (3,) or not np.all(np.isfinite(up_v)) or np.linalg.norm(up_v) < 1e-9:
        raise ValueError(f"up: expected a finite non-zero 3-vector, got {up!r}")
    up_v = up_v / np.linalg.norm(up_v)

    lo, hi = mesh.bounds
    center = (lo + hi) / 2
    radius = np.linalg.norm(hi - lo) / 2
    # the narrower of the two fields of view decides the distance
    half_fov = min(np.deg2rad(fov_deg) / 2, np.arctan(np.tan(np.deg2rad(fov_deg) / 2) * height / width))
    # an orthonormal basis (a, b, up) for azimuth/elevation
    a = _look_at(np.zeros(3), up_v, np.array([1.0, 0.0, 0.0]) if abs(up_v[0]) < 0.9 else np.array([0, 1.0, 0]))
    a, b = a[:, 0], a[:, 1]

    cam_dirs, _ = _pixel_dirs(width, height, fov_deg)  # (H*W, 3)
    origins, dirs, view = [], [], []
    for k in range(n_views):
        azim = rng.uniform(0.0, 2 * np.pi)
        elev = np.deg2rad(rng.uniform(e_lo, e_hi))
        dist = radius / np.sin(half_fov) * rng.uniform(1.0, 1.2)
        offset = np.cos(elev) * (np.cos(azim) * a + np.sin(azim) * b) + np.sin(elev) * up_v
        eye = center + dist * offset
        rot = _look_at(eye, center, up_v)
        dirs.append(cam_dirs @ rot.T)
        origins.append(np.broadcast_to(eye, cam_dirs.shape))
        view.append(np.full(len(cam_dirs), k))
    o, d, v = np.concatenate(origins), np.concatenate(dirs), np.concatenate(view)
    t = _cast([mesh], o, d).t
    if noise > 0:
        t = t + rng.normal(0.0, noise, len(t))
    hit = np.isfinite(t)
    pts = o[hit] + t[hit, None] * d[hit]
    v = v[hit]
    return [pts[v == k] for k in range(n_views)]


# ----------------------------------------------------------------------------------------------------------------
# (c) RGB-D sweep through a room
# ----------------------------------------------------------------------------------------------------------------


class RoomScan(NamedTuple):
    """Fused RGB-D sweep of a room, scene frame (z up, metres).

    points: (N, 3) float64.
    instance: (N,) int64 instance id (from ``instance_ids``) of the mesh each point came from.
    normals: (N, 3) float64 unit face normals, turned towards the camera that saw the point.
    colors: (N, 3) uint8 face colour of the hit triangle (trimesh's default grey for meshes without colours).
    camera: (N,) int64 index of the camera pose that saw the point.
    poses: (P, 4, 4) float64 camera-to-scene transforms (OpenCV axes: x right, y down, z forward).
    """

    points: np.ndarray
    instance: np.ndarray
    normals: np.ndarray
    colors: np.ndarray
    camera: np.ndarray
    poses: np.ndarray


def _visual_colors(mesh: trimesh.Trimesh) -> Any:
    """The mesh's colour visuals (textured meshes are converted to per-face colours)."""
    visual: Any = mesh.visual
    return visual if hasattr(visual, "face_colors") else visual.to_color()


def _room_poses(lo: np.ndarray, hi: np.ndarray, n_poses: int, rng: np.random.Generator) -> np.ndarray:
    """(P, 4, 4) camera poses near the walls, 1.2-1.6 m above the floor, looking inward and slightly down."""
    inset = np.minimum(0.4, (hi[:2] - lo[:2]) / 4)
    a, b = lo[:2] + inset, hi[:2] - inset
    sx, sy = b - a
    perimeter = 2 * (sx + sy)
    s0 = rng.uniform(0.0, perimeter)
    poses = np.zeros((n_poses, 4, 4))
    centre = (lo + hi) / 2
    for k in range(n_poses):
        s = (s0 + (k + rng.uniform(-0.25, 0.25)) * perimeter / n_poses) % perimeter
        if s < sx:
            xy = a + [s, 0.0]
        elif s < sx + sy:
            xy = a + [sx, s - sx]
        elif s < 2 * sx + sy:
            xy = a + [sx - (s - sx - sy), sy]
        else:
            xy = a + [0.0, sy - (s - 2 * sx - sy)]
        eye = np.array([xy[0], xy[1], lo[2] + rng.uniform(1.2, 1.6)])
        target = np.array([centre[0], centre[1], lo[2] + rng.uniform(0.3, 0.8)])
        target[:2] += rng.normal(0.0, 0.15, 2) * (hi[:2] - lo[:2])
        poses[k, :3, :3] = _look_at(eye, target, np.array([0.0, 0.0, 1.0]))
        poses[k, :3, 3] = eye
        poses[k, 3, 3] = 1.0
    return poses


def rgbd_room_sweep(
    meshes: list[trimesh.Trimesh],
    instance_ids: list[int],
    room_bounds: Any,
    n_poses: int = 6,
    rng: np.random.Generator | None = None,
    width: int = 320,
    height: int = 240,
    fov_deg: float = 58.0,
    noise: float = 0.005,
    noise_per_m: float = 0.0025,
    max_depth: float = 8.0,
) -> RoomScan:
    """Scan a room with an RGB-D camera from n_poses poses and fuse the back-projected points.

    meshes: M meshes in the scene frame (z up, metres): furniture and also the floor and walls; occlusion between
        them follows from casting against all of them at once.
    instance_ids: M ints, the label of each mesh (the caller decides which are background).
    room_bounds: (2, 3) [[xmin, ymin, zmin], [xmax, ymax, zmax]]; zmin is the floor height.
    Cameras (Kinect-like: fov_deg horizontal, width x height pixels) stand ~0.4 m inside the walls, spread around the
    perimeter, 1.2-1.6 m above the floor, looking at the room's middle 0.3-0.8 m above the floor (slightly down).
    Depth noise: Gaussian along the ray, sigma = noise + noise_per_m * depth (m); hits beyond max_depth are lost.
    """
    if not isinstance(meshes, list | tuple) or len(meshes) == 0:
        raise ValueError(f"meshes: expected a non-empty list of trimesh.Trimesh, got {type(meshes).__name__}")
    meshes = [_check_mesh(m, f"meshes[{i}]") for i, m in enumerate(meshes)]
    ids = np.asarray(instance_ids)
    if ids.shape != (len(meshes),) or not np.issubdtype(ids.dtype, np.integer):
        raise ValueError(f"instance_ids: expected {len(meshes)} ints (one per mesh), got {instance_ids!r}")
    try:
        bounds = np.asarray(room_bounds, dtype=np.float64)
    except (TypeError, ValueError) as e:
        raise ValueError(f"room_bounds: expected [[xmin, ymin, zmin], [xmax, ymax, zmax]], got {room_bounds!r}") from e
    if bounds.shape != (2, 3) or not np.all(np.isfinite(bounds)) or not np.all(bounds[1] - bounds[0] > 0):
        raise ValueError(
            f"room_bounds: expected [[xmin, ymin, zmin], [xmax, ymax, zmax]] with max > min, got {room_bounds!r}"
        )
    if bounds[1, 2] - bounds[0, 2] < 1.7:
        raise ValueError(f"room_bounds: expected a room at least 1.7 m high for the cameras, got {room_bounds!r}")
    n_poses = check_count(n_poses, "n_poses", 1)
    rng = _check_rng(rng)
    width = check_count(width, "width", 2)
    height = check_count(height, "height", 2)
    _check_ray_budget(n_poses * width * height, "n_poses x width x height")
    _check_number(fov_deg, "fov_deg", 1, 170)
    noise = check_nonnegative(noise, "noise")
    noise_per_m = check_nonnegative(noise_per_m, "noise_per_m")
    max_depth = check_positive(max_depth, "max_depth")

    poses = _room_poses(bounds[0], bounds[1], n_poses, rng)
    cam_dirs, cos_z = _pixel_dirs(width, height, fov_deg)  # (H*W, 3), (H*W,)
    d = np.concatenate([cam_dirs @ p[:3, :3].T for p in poses])  # (P*H*W, 3)
    o = np.repeat(poses[:, :3, 3], len(cam_dirs), axis=0)
    cam = np.repeat(np.arange(n_poses), len(cam_dirs))
    hits = _cast(meshes, o, d)
    t = hits.t
    depth = t * np.tile(cos_z, n_poses)  # z-depth, what the sensor measures
    keep = np.isfinite(t) & (depth <= max_depth)
    t, depth, o, d = t[keep], depth[keep], o[keep], d[keep]
    if noise > 0 or noise_per_m > 0:
        t = t + rng.normal(0.0, 1.0, len(t)) * (noise + noise_per_m * depth)
    points = o + t[:, None] * d
    geom, prim = hits.geometry[keep], hits.primitive[keep]
    normals = hits.normal[keep]
    normals = np.where((np.sum(normals * d, axis=1) > 0)[:, None], -normals, normals)
    face_colors = [np.asarray(_visual_colors(m).face_colors)[:, :3] for m in meshes]
    offsets = np.cumsum([0] + [len(fc) for fc in face_colors])
    colors = np.concatenate(face_colors)[offsets[geom] + prim].astype(np.uint8)
    return RoomScan(
        points=points,
        instance=ids.astype(np.int64)[geom],
        normals=normals,
        colors=colors,
        camera=cam[keep],
        poses=poses,
    )
