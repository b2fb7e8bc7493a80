"""Parametric synthetic vehicles: seven body types lofted from side profiles, with wheels, mirrors and details.

ShapeNet cannot be downloaded here, so the completion network trains on these cars. Construction:

- **Body**: a loft over ``x`` of cross-sections. The section at station ``x`` is a superellipse in ``(y, z)``
  (separate exponents for the lower and upper halves) spanning ``z_bot(x) .. z_top(x)``. Its half-width depends
  on height: the lower body is ``w(x)`` wide, above the belt line the greenhouse steps in (shoulder) and narrows
  linearly to ``roof_width_frac * w(x)`` at the roof (tumblehome). ``z_top(x)`` is a monotone (PCHIP) curve through
  the side-profile keypoints of the body type (nose, hood, windshield base, roof, rear window / hatch / tailgate,
  trunk, rear bumper); ``w(x)`` rounds the plan view at both ends. Wheel arches are carved parametrically: outside
  the wheel-well wall (``|y| > y_in``) the section's lower boundary is lifted to the arch circle, which leaves a
  cavity open to the side. The pickup bed is carved the same way from above (floor, side walls, tailgate). Each
  section is resampled by arc length to a fixed vertex count, consecutive sections are joined by quads and the
  ends are closed by fans: the body is a closed, watertight solid.
- **Wheels**: one revolved solid each (rounded tyre cross-section, rim face dished by ``rim_inset``), sitting
  inside the arch cavity so that it barely touches the body.
- **Mirrors** (always), **spoiler** and **roof rails** (optional): closed boxes overlapping the body slightly.

Frame: the box frame of ``docs/conventions.md``: origin at the geometric centre of the mesh's *tight* bounding
box, x forward (the nose is at ``+x``), y left, z up, metres. The tight box includes the mirrors and the wheels
(the wheels touch ``z = -height / 2``), and ``mesh.bounds == [-size / 2, size / 2]`` holds to 1e-9 after a final
per-axis rescale (the scale factors differ from 1 by under 0.2 %, except for the ~3 % of wagons, SUVs and vans
whose roof is too short for the rails they drew: the height kept for the rails stays empty and z is stretched by
2-5 %, wheels included; docs/data.md, Limits). The body itself is therefore
``width - 2 * mirror_protrusion`` wide; KITTI labels usually exclude mirrors, so a labelled KITTI car of the same
width is about 0.15 m wider in the body than the synthetic one.

Part structure: the returned mesh is the concatenation of closed parts (body first); ``mesh.metadata["parts"]`` holds
each part's ``(first_face, stop_face)`` range. Parts overlap a little (mirror and rail feet, spoiler), so
``outer_surface_points`` samples by area and rejects samples that fall inside another part.

Timings on this project's 2-core machine (300 cars): ``build_vehicle`` 35 ms mean per car, ``vehicle_ground_truth``
(16384 points, with the inside-another-part rejection) 0.1 s mean, 0.19 s max; 16-18k faces per car.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np
import trimesh
from scipy.interpolate import PchipInterpolator

from model_core.geometry.validation import check_count

__all__ = [
    "BODY_TYPES",
    "BODY_TYPE_PROBS",
    "KITTI_SIZE_RANGE",
    "VehicleParams",
    "sample_vehicle_params",
    "build_vehicle",
    "make_vehicle",
    "outer_surface_points",
    "vehicle_ground_truth",
]

BODY_TYPES: tuple[str, ...] = ("sedan", "hatchback", "wagon", "coupe", "suv", "pickup", "van")

# A German street (KITTI is Karlsruhe): hatchbacks and sedans most common, then wagons.
BODY_TYPE_PROBS: dict[str, float] = {
    "sedan": 0.28,
    "hatchback": 0.30,
    "wagon": 0.15,
    "coupe": 0.05,
    "suv": 0.10,
    "pickup": 0.04,
    "van": 0.08,
}

# KITTI "Car" label ranges (length, width, height), metres; sampled sizes are truncated to them.
KITTI_SIZE_RANGE: tuple[tuple[float, float], ...] = ((3.2, 4.9), (1.4, 1.9), (1.3, 2.0))

# Section resolution: vertices per half section (bottom centre to roof centre) and dense samples before resampling.
_HALF_SECTION = 40
_DENSE = 240
_WHEEL_SEGMENTS = 28  # divisible by 4, so the tyre's lowest point is a vertex (wheels touch the ground exactly)


@dataclass(frozen=True)
class _TypeSpec:
    """Per-body-type distributions. Heights in ``top_profile`` are fractions of the body height."""

    size_mean: tuple[float, float, float]  # (l, w, h), metres
    size_std: tuple[float, float, float]
    wheel_radius: tuple[float, float]  # uniform range, metres
    clearance: tuple[float, float]  # ground clearance range, metres
    front_overhang: tuple[float, float]  # fraction of the length
    wheelbase: tuple[float, float]  # fraction of the length
    top_profile: tuple[tuple[float, float], ...]  # (u, z / body height), u = 0 rear end .. 1 front end
    belt: tuple[float, float]  # belt line (rear, front), fraction of the body height
    roof_width: tuple[float, float]  # roof half-width / body half-width
    bed: tuple[float, float, float] | None = None  # (u_start, u_end, floor / body height) for pickups
    spoiler_prob: float = 0.0
    rails_prob: float = 0.0


_SPECS: dict[str, _TypeSpec] = {
    "sedan": _TypeSpec(
        (3.95, 1.62, 1.42), (0.22, 0.06, 0.05), (0.30, 0.34), (0.13, 0.18), (0.18, 0.21), (0.585, 0.615),
        ((0.0, 0.55), (0.03, 0.66), (0.14, 0.69), (0.25, 0.70), (0.38, 0.965), (0.47, 1.0), (0.57, 0.985),
         (0.74, 0.64), (0.95, 0.59), (1.0, 0.47)),
        (0.68, 0.63), (0.74, 0.82), spoiler_prob=0.15,
    ),
    "hatchback": _TypeSpec(
        (3.55, 1.57, 1.46), (0.20, 0.06, 0.05), (0.29, 0.32), (0.13, 0.17), (0.19, 0.22), (0.60, 0.635),
        ((0.0, 0.58), (0.02, 0.70), (0.09, 0.88), (0.19, 0.985), (0.40, 1.0), (0.56, 0.975), (0.74, 0.64),
         (0.95, 0.59), (1.0, 0.48)),
        (0.68, 0.63), (0.76, 0.84), spoiler_prob=0.3,
    ),
    "wagon": _TypeSpec(
        (4.15, 1.62, 1.47), (0.22, 0.06, 0.05), (0.31, 0.345), (0.13, 0.18), (0.18, 0.21), (0.58, 0.61),
        ((0.0, 0.58), (0.015, 0.75), (0.045, 0.94), (0.09, 0.99), (0.42, 1.0), (0.59, 0.975), (0.76, 0.64),
         (0.95, 0.59), (1.0, 0.48)),
        (0.67, 0.63), (0.78, 0.86), rails_prob=0.5,
    ),
    "coupe": _TypeSpec(
        (3.95, 1.62, 1.35), (0.22, 0.06, 0.04), (0.31, 0.35), (0.11, 0.15), (0.18, 0.21), (0.58, 0.61),
        ((0.0, 0.56), (0.03, 0.67), (0.12, 0.71), (0.20, 0.74), (0.40, 0.975), (0.48, 1.0), (0.56, 0.975),
         (0.74, 0.63), (0.95, 0.56), (1.0, 0.45)),
        (0.70, 0.62), (0.70, 0.78), spoiler_prob=0.4,
    ),
    "suv": _TypeSpec(
        (4.20, 1.72, 1.66), (0.25, 0.06, 0.06), (0.34, 0.39), (0.19, 0.24), (0.18, 0.21), (0.58, 0.61),
        ((0.0, 0.56), (0.015, 0.78), (0.05, 0.96), (0.09, 0.995), (0.48, 1.0), (0.63, 0.97), (0.78, 0.69),
         (0.95, 0.64), (1.0, 0.52)),
        (0.69, 0.67), (0.80, 0.88), rails_prob=0.6,
    ),
    "pickup": _TypeSpec(
        (4.55, 1.75, 1.70), (0.20, 0.06, 0.06), (0.36, 0.40), (0.20, 0.25), (0.16, 0.19), (0.60, 0.63),
        ((0.0, 0.64), (0.01, 0.66), (0.40, 0.66), (0.412, 0.70), (0.43, 0.975), (0.46, 1.0), (0.57, 0.99),
         (0.69, 0.71), (0.86, 0.68), (0.96, 0.65), (1.0, 0.52)),
        (0.67, 0.67), (0.82, 0.88), bed=(0.012, 0.402, 0.46),
    ),
    "van": _TypeSpec(
        (4.30, 1.75, 1.82), (0.25, 0.06, 0.08), (0.32, 0.36), (0.15, 0.20), (0.13, 0.17), (0.60, 0.63),
        ((0.0, 0.52), (0.008, 0.86), (0.03, 0.98), (0.06, 1.0), (0.70, 0.995), (0.78, 0.95), (0.885, 0.60),
         (0.96, 0.54), (1.0, 0.44)),
        (0.58, 0.56), (0.86, 0.92), rails_prob=0.3,
    ),
}


@dataclass(frozen=True)
class VehicleParams:
    """Every knob of one synthetic vehicle; ``build_vehicle`` depends on nothing else.

    Sizes are the tight bounding box of the finished mesh (mirrors and wheels included), metres. Profile heights
    are fractions of the body height (``height - roof_rail_height``); ``u`` runs from the rear end (0) to the
    nose (1). ``seed`` records which seed ``sample_vehicle_params`` drew these from (it is not used by the build).
    """

    body_type: str
    length: float
    width: float
    height: float
    wheel_radius: float
    wheel_width: float
    rim_radius_frac: float  # rim radius / wheel radius
    rim_inset: float  # depth of the rim face below the tyre's outer side, metres
    wheelbase: float  # metres
    front_overhang: float  # nose to front axle, metres
    ground_clearance: float  # metres
    top_profile: tuple[tuple[float, float], ...]  # (u, z / body height), strictly increasing u
    belt_rear: float  # belt line heights (fractions of the body height)
    belt_front: float
    roof_width_frac: float  # roof half-width / lower-body half-width (tumblehome)
    cabin_inset: float  # shoulder step from the lower body to the window base, metres
    section_exponent_low: float  # superellipse exponents of the cross-section's lower and upper halves
    section_exponent_high: float
    plan_exponent_front: float  # plan-view rounding of the nose and the tail (higher = squarer)
    plan_exponent_rear: float
    end_width_frac: float  # half-width at the very ends / body half-width
    mirror_protrusion: float  # how far the mirrors stick out past the body side, metres
    bed: tuple[float, float, float] | None  # pickup bed (u_start, u_end, floor / body height) or None
    spoiler: bool
    roof_rail_height: float  # 0 = no roof rails
    seed: int


# ----------------------------------------------------------------------------------------------------------------
# sampling


def _check_body_type(body_type: Any, name: str = "body_type") -> str:
    if not isinstance(body_type, str) or body_type not in BODY_TYPES:
        raise ValueError(f"{name}: expected one of {BODY_TYPES}, got {body_type!r}")
    return body_type


def _check_seed(seed: Any) -> int:
    return check_count(seed, "seed", minimum=0)


def _truncated_normal(rng: np.random.Generator, mean: float, std: float, lo: float, hi: float) -> float:
    for _ in range(100):
        v = rng.normal(mean, std)
        if lo <= v <= hi:
            return float(v)
    return float(np.clip(mean, lo, hi))


def _jitter_profile(
    rng: np.random.Generator, profile: tuple[tuple[float, float], ...]
) -> tuple[tuple[float, float], ...]:
    """Shift the keypoints a little (keeping the ends, the order and the roof peak at 1.0)."""
    u = np.array([p[0] for p in profile])
    z = np.array([p[1] for p in profile])
    peak = int(np.argmax(z))
    cabin_shift = rng.normal(0.0, 0.012)
    du = rng.normal(0.0, 0.006, size=u.shape) + cabin_shift * ((u > 0.1) & (u < 0.9))
    du[[0, -1]] = 0.0
    u_new = u + du
    dz = rng.normal(0.0, 0.012, size=z.shape)
    dz[peak] = 0.0
    z_new = np.clip(z + dz, 0.3, 0.995)
    z_new[peak] = 1.0
    # Keep u strictly increasing with a minimum gap of 40 % of the original gap.
    for i in range(1, len(u_new)):
        u_new[i] = max(u_new[i], u_new[i - 1] + 0.4 * (u[i] - u[i - 1]))
    u_new = np.clip(u_new, 0.0, 1.0)
    u_new[-1] = 1.0
    for i in range(len(u_new) - 2, 0, -1):
        u_new[i] = min(u_new[i], u_new[i + 1] - 0.4 * (u[i + 1] - u[i]))
    return tuple((round(float(a), 6), round(float(b), 6)) for a, b in zip(u_new, z_new, strict=True))


def sample_vehicle_params(seed: int, body_type: str | None = None) -> VehicleParams:
    """Draw one vehicle's parameters; the same ``seed`` (and ``body_type``) always gives the same car.

    ``body_type=None`` draws the type from ``BODY_TYPE_PROBS``. Sizes follow per-type normal distributions
    (vans and SUVs taller, coupes lower) truncated to ``KITTI_SIZE_RANGE``; over the type mix the mean is about
    3.9 x 1.6 x 1.5 m like KITTI's cars.
    """
    seed = _check_seed(seed)
    rng = np.random.default_rng(seed)
    type_draw = rng.random()
    if body_type is None:
        cum = np.cumsum([BODY_TYPE_PROBS[t] for t in BODY_TYPES])
        body_type = BODY_TYPES[min(int(np.searchsorted(cum / cum[-1], type_draw)), len(BODY_TYPES) - 1)]
    body_type = _check_body_type(body_type)
    spec = _SPECS[body_type]

    # Sizes: one shared "bigness" factor correlates length and width.
    big = rng.normal()
    (ml, mw, mh), (sl, sw, sh) = spec.size_mean, spec.size_std
    (l_lo, l_hi), (w_lo, w_hi), (h_lo, h_hi) = KITTI_SIZE_RANGE
    e = rng.normal(size=3)
    length = _truncated_normal(rng, ml + sl * 0.8 * big, sl * 0.6, l_lo, l_hi)
    width = _truncated_normal(rng, mw + sw * 0.6 * big, sw * 0.8, w_lo, w_hi)
    height = _truncated_normal(rng, mh + 0.2 * sh * e[2], sh, h_lo, h_hi)

    wheel_radius = float(rng.uniform(*spec.wheel_radius)) * (0.92 + 0.08 * length / ml)
    wheel_radius = float(np.clip(wheel_radius, 0.26, min(0.42, 0.26 * height)))
    wheelbase = float(rng.uniform(*spec.wheelbase)) * length
    front_overhang = float(rng.uniform(*spec.front_overhang)) * length
    rear_overhang = length - wheelbase - front_overhang
    min_overhang = wheel_radius + 0.12
    if rear_overhang < min_overhang:  # very short cars: shorten the wheelbase
        wheelbase -= min_overhang - rear_overhang
    rails = rng.random() < spec.rails_prob
    roof_lo, roof_hi = spec.roof_width
    return VehicleParams(
        body_type=body_type,
        length=length,
        width=width,
        height=height,
        wheel_radius=wheel_radius,
        wheel_width=float(rng.uniform(0.17, 0.24)) * (1.1 if body_type in ("suv", "pickup") else 1.0),
        rim_radius_frac=float(rng.uniform(0.55, 0.70)),
        rim_inset=float(rng.uniform(0.015, 0.045)),
        wheelbase=wheelbase,
        front_overhang=front_overhang,
        ground_clearance=float(rng.uniform(*spec.clearance)),
        top_profile=_jitter_profile(rng, spec.top_profile),
        belt_rear=float(spec.belt[0] + rng.normal(0, 0.012)),
        belt_front=float(spec.belt[1] + rng.normal(0, 0.012)),
        roof_width_frac=float(rng.uniform(roof_lo, roof_hi)),
        cabin_inset=float(rng.uniform(0.02, 0.05)),
        section_exponent_low=float(rng.uniform(2.6, 3.6)),
        section_exponent_high=float(rng.uniform(3.0, 4.2)) + (0.8 if body_type in ("van", "suv") else 0.0),
        plan_exponent_front=float(rng.uniform(3.0, 6.0)),
        plan_exponent_rear=float(rng.uniform(4.0, 8.0)) + (3.0 if body_type in ("van", "pickup") else 0.0),
        end_width_frac=float(rng.uniform(0.62, 0.78)),
        mirror_protrusion=float(rng.uniform(0.06, 0.10)),
        bed=spec.bed,
        spoiler=bool(rng.random() < spec.spoiler_prob),
        roof_rail_height=float(rng.uniform(0.04, 0.07)) if rails else 0.0,
        seed=seed,
    )


# ----------------------------------------------------------------------------------------------------------------
# body


@dataclass(frozen=True)
class _Layout:
    """Derived absolute dimensions of one build (construction frame: ground z = 0, x in [-l/2, l/2])."""

    half_length: float
    body_half_width: float
    body_height: float
    wheel_x: tuple[float, float]  # rear, front
    wheel_z: float
    arch_radius: float
    arch_z: float
    well_y: float  # wheel-well inner wall |y|
    wheel_y: float  # |y| of the wheel's centre plane


def _layout(p: VehicleParams) -> _Layout:
    half_w = p.width / 2 - p.mirror_protrusion
    x_front = p.length / 2 - p.front_overhang
    wheel_y = half_w - 0.015 - p.wheel_width / 2
    return _Layout(
        half_length=p.length / 2,
        body_half_width=half_w,
        body_height=p.height - p.roof_rail_height,
        wheel_x=(x_front - p.wheelbase, x_front),
        wheel_z=p.wheel_radius,
        arch_radius=p.wheel_radius + 0.05,
        arch_z=p.wheel_radius + 0.015,
        well_y=wheel_y - p.wheel_width / 2 - 0.05,
        wheel_y=wheel_y,
    )


def _smoothstep(t: np.ndarray) -> np.ndarray:
    t = np.clip(t, 0.0, 1.0)
    return t * t * (3.0 - 2.0 * t)


def _stations(p: VehicleParams, lay: _Layout) -> np.ndarray:
    """Loft stations along x, denser at the ends, over the arches and at the bed walls. ``(S,)``"""
    L, hl = p.length, lay.half_length
    t = np.linspace(0.0, 1.0, 46)
    u = 0.6 * t + 0.4 * (0.5 - 0.5 * np.cos(np.pi * t))
    ends = np.array([0.004, 0.010, 0.018, 0.028])
    u = np.concatenate([u, ends, 1.0 - ends])
    xs = [-hl + L * u]
    for xw in lay.wheel_x:
        ra = lay.arch_radius
        xs.append(xw + ra * np.cos(np.linspace(np.pi, 0.0, 14)))
        d = lay.arch_z - p.ground_clearance
        if d < ra:  # where the arch meets the sill: make the edge crisp
            xe = math.sqrt(ra * ra - d * d)
            xs.append(xw + np.array([-xe - 0.006, -xe + 0.006, xe - 0.006, xe + 0.006]))
    if p.bed is not None:
        u0, u1, _ = p.bed
        xs.append(-hl + L * np.array([u0 - 0.002, u0 + 0.002, u1 - 0.002, u1 + 0.002]))
    x = np.unique(np.clip(np.concatenate(xs), -hl, hl))
    keep = np.concatenate([[True], np.diff(x) > 0.003])
    x = x[keep]
    x[0], x[-1] = -hl, hl
    return x


def _body_sections(p: VehicleParams, lay: _Layout, x: np.ndarray) -> np.ndarray:
    """Right-half cross-sections at stations ``x``: ``(S, P, 2)`` (y <= 0, z), bottom centre to top centre."""
    hb, hw = lay.body_height, lay.body_half_width
    u = (x + lay.half_length) / p.length
    prof = np.array(p.top_profile)
    z_top = PchipInterpolator(prof[:, 0], prof[:, 1] * hb)(u)  # (S,)
    bump_r, bump_f = 0.30 + 0.04 * hb, 0.26 + 0.04 * hb
    zb_keys_u = [0.0, 0.04, 0.96, 1.0]
    zb_keys_z = [max(bump_r, p.ground_clearance + 0.1), p.ground_clearance, p.ground_clearance,
                 max(bump_f, p.ground_clearance + 0.1)]
    z_bot = PchipInterpolator(zb_keys_u, zb_keys_z)(u)
    z_belt = (p.belt_rear + (p.belt_front - p.belt_rear) * u) * hb
    z_top = np.maximum(z_top, z_bot + 0.1)

    # Plan-view rounding of the ends.
    tt = np.abs(2.0 * u - 1.0)
    pe = np.where(u > 0.5, p.plan_exponent_front, p.plan_exponent_rear)
    c = (1.0 - p.end_width_frac**pe) ** (1.0 / pe)
    w_low = hw * (1.0 - (c * tt) ** pe) ** (1.0 / pe)  # (S,)

    # Dense superellipse outline, angle phi from the bottom (-pi/2) to the top (+pi/2).
    phi = np.linspace(-np.pi / 2, np.pi / 2, _DENSE)[None, :]  # (1, Q)
    lower = phi < 0
    n_lo, n_hi = p.section_exponent_low, p.section_exponent_high
    s = np.abs(np.sin(phi))
    cph = np.abs(np.cos(phi))
    z_mid = (z_bot + 0.55 * (np.minimum(z_belt, z_top) - z_bot))[:, None]
    zb, zt, zbl, wl = z_bot[:, None], z_top[:, None], z_belt[:, None], w_low[:, None]
    z = np.where(lower, z_mid - (z_mid - zb) * s ** (2 / n_lo), z_mid + (zt - z_mid) * s ** (2 / n_hi))
    yn = np.where(lower, cph ** (2 / n_lo), cph ** (2 / n_hi))
    # Half-width by height: lower body, then a shoulder step and a linear taper to the roof (tumblehome).
    cab_base = wl - p.cabin_inset
    frac = np.clip((z - zbl) / max(hb - float(z_belt.min()), 1e-3), 0.0, 1.0)
    w_cab = cab_base + (wl * p.roof_width_frac - cab_base) * frac
    sh = _smoothstep((z - zbl) / 0.04)
    y = yn * (wl * (1.0 - sh) + w_cab * sh)  # (S, Q)

    # Wheel arches: outside the well wall, lift the lower boundary to the arch circle.
    for xw in lay.wheel_x:
        dx = x - xw
        inside = np.abs(dx) < lay.arch_radius
        za = np.where(inside, lay.arch_z + np.sqrt(np.maximum(lay.arch_radius**2 - dx**2, 0.0)), -np.inf)
        za = np.minimum(za, np.minimum(z_belt - 0.06, z_top - 0.1))[:, None]
        lift = (y > lay.well_y) & (z < za)
        z = np.where(lift, za, z)
    # Pickup bed: inside the side walls, push the top down to the floor.
    if p.bed is not None:
        u0, u1, floor = p.bed
        in_bed = ((u > u0) & (u < u1))[:, None]
        wall_y = wl - 0.06
        carve = in_bed & ~lower & (y < wall_y) & (z > floor * hb)
        z = np.where(carve, floor * hb, z)

    # Resample every section to _HALF_SECTION points equally spaced by arc length.
    seg = np.hypot(np.diff(y, axis=1), np.diff(z, axis=1))
    cum = np.concatenate([np.zeros((len(x), 1)), np.cumsum(seg, axis=1)], axis=1)  # (S, Q)
    out = np.empty((len(x), _HALF_SECTION, 2))
    for i in range(len(x)):
        target = np.linspace(0.0, cum[i, -1], _HALF_SECTION)
        out[i, :, 0] = -np.interp(target, cum[i], y[i])
        out[i, :, 1] = np.interp(target, cum[i], z[i])
    out[:, 0, 0] = 0.0
    out[:, -1, 0] = 0.0
    return out


def _loft(x: np.ndarray, half: np.ndarray) -> trimesh.Trimesh:
    """Close a loft of symmetric sections into a watertight mesh. ``half``: (S, P, 2) right halves."""
    S, P = half.shape[:2]
    left = half[:, -2:0:-1].copy()
    left[..., 0] *= -1.0
    ring = np.concatenate([half, left], axis=1)  # (S, R, 2), R = 2P - 2
    R = ring.shape[1]
    verts = np.empty((S * R + 2, 3))
    verts[: S * R, 0] = np.repeat(x, R)
    verts[: S * R, 1:] = ring.reshape(-1, 2)
    verts[S * R] = (x[0], 0.0, ring[0, :, 1].mean())
    verts[S * R + 1] = (x[-1], 0.0, ring[-1, :, 1].mean())
    i, j = np.meshgrid(np.arange(S - 1), np.arange(R), indexing="ij")
    a = (i * R + j).ravel()
    b = (i * R + (j + 1) % R).ravel()
    c = ((i + 1) * R + (j + 1) % R).ravel()
    d = ((i + 1) * R + j).ravel()
    quads = np.concatenate([np.stack([a, b, c], 1), np.stack([a, c, d], 1)])
    jj = np.arange(R)
    cap0 = np.stack([np.full(R, S * R), (jj + 1) % R, jj], 1)
    cap1 = np.stack([np.full(R, S * R + 1), (S - 1) * R + jj, (S - 1) * R + (jj + 1) % R], 1)
    return _oriented(verts, np.concatenate([quads, cap0, cap1]))


def _oriented(verts: np.ndarray, faces: np.ndarray) -> trimesh.Trimesh:
    mesh = trimesh.Trimesh(verts, faces, process=False)
    if mesh.volume < 0:
        mesh = trimesh.Trimesh(verts, faces[:, ::-1], process=False)
    return mesh


# ----------------------------------------------------------------------------------------------------------------
# wheels and details


def _revolve_y(r: np.ndarray, a: np.ndarray, segments: int) -> tuple[np.ndarray, np.ndarray]:
    """Revolve an axis-to-axis profile ``(r, a)`` (first and last r == 0) about the y axis.

    Returns vertices ``(V, 3)`` with ``x = r cos t, y = a, z = r sin t`` and faces ``(F, 3)`` (closed).
    """
    rr, aa = r[1:-1], a[1:-1]
    K = len(rr)
    t = np.linspace(0.0, 2 * np.pi, segments, endpoint=False)
    verts = np.empty((segments * K + 2, 3))
    verts[: segments * K, 0] = (np.cos(t)[:, None] * rr[None]).ravel()
    verts[: segments * K, 1] = np.tile(aa, segments)
    verts[: segments * K, 2] = (np.sin(t)[:, None] * rr[None]).ravel()
    verts[-2] = (0.0, a[0], 0.0)
    verts[-1] = (0.0, a[-1], 0.0)
    j, k = np.meshgrid(np.arange(segments), np.arange(K - 1), indexing="ij")
    v00 = (j * K + k).ravel()
    v01 = (j * K + k + 1).ravel()
    v10 = (((j + 1) % segments) * K + k).ravel()
    v11 = (((j + 1) % segments) * K + k + 1).ravel()
    quads = np.concatenate([np.stack([v00, v10, v11], 1), np.stack([v00, v11, v01], 1)])
    jj = np.arange(segments)
    cap0 = np.stack([np.full(segments, segments * K), ((jj + 1) % segments) * K, jj * K], 1)
    cap1 = np.stack([np.full(segments, segments * K + 1), jj * K + K - 1, ((jj + 1) % segments) * K + K - 1], 1)
    return verts, np.concatenate([quads, cap0, cap1])


def _wheel(p: VehicleParams, center: np.ndarray, outward: float) -> trimesh.Trimesh:
    """Tyre with a rounded cross-section and a dished rim, axle along y; ``outward`` = +1 (left) or -1."""
    R, hw = p.wheel_radius, p.wheel_width / 2
    r_rim = p.rim_radius_frac * R
    phi = np.linspace(np.pi / 2, -np.pi / 2, 13)
    n = 3.5
    tyre_r = r_rim + (R - r_rim) * np.abs(np.cos(phi)) ** (2 / n)
    tyre_a = hw * np.sign(np.sin(phi)) * np.abs(np.sin(phi)) ** (2 / n)
    face = hw - p.rim_inset
    r = np.concatenate([[0.0, 0.25 * r_rim, 0.92 * r_rim], tyre_r, [0.9 * r_rim, 0.0]])
    a = np.concatenate([[face + 0.01, face, face], tyre_a, [-hw + 0.02, -hw + 0.02]])
    verts, faces = _revolve_y(r, a * outward, _WHEEL_SEGMENTS)
    return _oriented(verts + center, faces)


def _box(lo: np.ndarray, hi: np.ndarray) -> trimesh.Trimesh:
    center = (np.asarray(lo) + np.asarray(hi)) / 2
    return trimesh.creation.box(extents=np.asarray(hi) - np.asarray(lo), transform=trimesh.transformations.
                                translation_matrix(center))


def _profile_at(p: VehicleParams, lay: _Layout, x: float) -> float:
    prof = np.array(p.top_profile)
    return float(PchipInterpolator(prof[:, 0], prof[:, 1] * lay.body_height)((x + lay.half_length) / p.length))


def _details(p: VehicleParams, lay: _Layout) -> list[trimesh.Trimesh]:
    """Mirrors, and the optional spoiler and roof rails."""
    prof = np.array(p.top_profile)
    hb, hl, L = lay.body_height, lay.half_length, p.length
    parts = []
    # Mirrors at the A-pillar base: the first keypoint ahead of the roof that drops to the belt (windshield base).
    peak = int(np.argmax(prof[:, 1]))
    front = prof[peak:]
    cowl_u = float(front[np.argmax(front[:, 1] < 0.8), 0])
    xm = -hl + L * cowl_u - 0.12
    um = (xm + hl) / L
    zm = (p.belt_rear + (p.belt_front - p.belt_rear) * um) * hb + 0.05
    hw = lay.body_half_width
    inner = hw - p.cabin_inset - 0.05
    for side in (1.0, -1.0):
        lo = np.array([xm - 0.07, inner, zm])
        hi = np.array([xm + 0.07, hw + p.mirror_protrusion, zm + 0.11])
        if side < 0:
            lo[1], hi[1] = -hi[1], -lo[1]
        parts.append(_box(lo, hi))
    if p.spoiler:
        if p.body_type in ("sedan", "coupe"):  # lip on the trunk
            x0, x1 = -hl + 0.02 * L, -hl + 0.09 * L
        else:  # roof spoiler over the hatch
            roof_end = float(prof[peak:][0, 0]) if peak == 0 else float(prof[max(peak - 1, 0), 0])
            x0, x1 = -hl + (roof_end - 0.06) * L, -hl + (roof_end + 0.01) * L
        zt = min(_profile_at(p, lay, x0), _profile_at(p, lay, x1))
        parts.append(_box(np.array([x0, -0.75 * hw, zt - 0.02]), np.array([x1, 0.75 * hw, zt + 0.035])))
    if p.roof_rail_height > 0:
        flat = prof[prof[:, 1] >= 0.985, 0]
        x0, x1 = -hl + (flat.min() + 0.01) * L, -hl + (flat.max() - 0.01) * L
        if x1 - x0 > 0.5:
            zr = hb
            yr = 0.82 * p.roof_width_frac * hw
            for side in (1.0, -1.0):
                parts.append(_box(np.array([x0, side * yr - 0.02, zr - 0.03]),
                                  np.array([x1, side * yr + 0.02, zr + p.roof_rail_height])))
    return parts


# ----------------------------------------------------------------------------------------------------------------
# public API


_FLOAT_FIELDS = (
    "length", "width", "height", "wheel_radius", "wheel_width", "rim_radius_frac", "rim_inset", "wheelbase",
    "front_overhang", "ground_clearance", "belt_rear", "belt_front", "roof_width_frac", "cabin_inset",
    "section_exponent_low", "section_exponent_high", "plan_exponent_front", "plan_exponent_rear", "end_width_frac",
    "mirror_protrusion", "roof_rail_height",
)
# (low, high, low open, high open) for every float field; None = unbounded on that side
_FLOAT_RANGES: dict[str, tuple[float | None, float | None, bool, bool]] = {
    "length": (0.0, None, True, False), "width": (0.0, None, True, False), "height": (0.0, None, True, False),
    "wheel_radius": (0.0, None, True, False), "wheel_width": (0.0, None, True, False),
    "rim_radius_frac": (0.0, 1.0, True, True), "rim_inset": (0.0, None, False, False),
    "wheelbase": (0.0, None, True, False), "front_overhang": (0.0, None, True, False),
    "ground_clearance": (0.0, None, False, False), "belt_rear": (0.0, 1.0, True, True),
    "belt_front": (0.0, 1.0, True, True), "roof_width_frac": (0.0, 1.0, True, False),
    "cabin_inset": (0.0, None, False, False), "section_exponent_low": (0.0, None, True, False),
    "section_exponent_high": (0.0, None, True, False), "plan_exponent_front": (0.0, None, True, False),
    "plan_exponent_rear": (0.0, None, True, False), "end_width_frac": (0.0, 1.0, True, False),
    "mirror_protrusion": (0.0, None, False, False), "roof_rail_height": (0.0, None, False, False),
}


def _interval(lo: float | None, hi: float | None, lo_open: bool, hi_open: bool) -> str:
    if hi is None:
        return f"a number {'>' if lo_open else '>='} {lo:g}"
    return f"a number in {'(' if lo_open else '['}{lo:g}, {hi:g}{')' if hi_open else ']'}"


def _check_profile(profile: Any) -> None:
    try:
        prof = np.asarray(profile, dtype=np.float64)
    except (TypeError, ValueError) as e:
        raise ValueError(f"params.top_profile: expected (u, z) pairs, got {profile!r}") from e
    if prof.ndim != 2 or prof.shape[1] != 2 or len(prof) < 2 or not np.all(np.isfinite(prof)):
        raise ValueError(f"params.top_profile: expected at least 2 finite (u, z) pairs, got {profile!r}")
    u, z = prof[:, 0], prof[:, 1]
    if u[0] != 0.0 or u[-1] != 1.0 or not np.all(np.diff(u) > 0):
        raise ValueError(f"params.top_profile: expected u strictly increasing from 0 (rear) to 1 (nose), got {u}")
    if not (np.all(z > 0) and np.all(z <= 1.0) and z.max() == 1.0):
        raise ValueError(f"params.top_profile: expected z in (0, 1] with the roof at 1 (the body height), got {z}")


def _check_params(params: Any) -> VehicleParams:
    if not isinstance(params, VehicleParams):
        raise ValueError(f"params: expected a VehicleParams, got {type(params).__name__}")
    _check_body_type(params.body_type, "params.body_type")
    for name in _FLOAT_FIELDS:
        v = getattr(params, name)
        lo, hi, lo_open, hi_open = _FLOAT_RANGES[name]
        ok = isinstance(v, int | float | np.floating | np.integer) and not isinstance(v, bool) and math.isfinite(v)
        ok = ok and (v > lo if lo_open else v >= lo) and (hi is None or (v < hi if hi_open else v <= hi))
        if not ok:
            raise ValueError(f"params.{name}: expected {_interval(lo, hi, lo_open, hi_open)}, got {v!r}")
    _check_profile(params.top_profile)
    if params.bed is not None:
        bed = params.bed
        if (not isinstance(bed, tuple | list) or len(bed) != 3
                or not all(isinstance(b, int | float) and math.isfinite(b) for b in bed)
                or not (0 <= bed[0] < bed[1] <= 1 and 0 < bed[2] < 1)):
            raise ValueError(f"params.bed: expected None or (u_start, u_end, floor) with 0 <= u_start < u_end <= 1 "
                             f"and 0 < floor < 1, got {bed!r}")
    if not isinstance(params.spoiler, bool | np.bool_):
        raise ValueError(f"params.spoiler: expected a bool, got {params.spoiler!r}")
    if params.roof_rail_height >= params.height / 2:
        raise ValueError(f"params.roof_rail_height: expected < height / 2, got {params.roof_rail_height}")
    if params.ground_clearance >= params.height / 2:
        raise ValueError(f"params.ground_clearance: expected < height / 2, got {params.ground_clearance}")
    if params.rim_inset >= params.wheel_width / 2:
        raise ValueError(f"params.rim_inset: expected < wheel_width / 2, got {params.rim_inset}")
    if params.width / 2 - params.mirror_protrusion - params.wheel_width - 0.065 <= 0:
        raise ValueError(
            "params.mirror_protrusion: expected width / 2 - mirror_protrusion > wheel_width + 0.065 (the wheels "
            f"and their wells must fit inside the body), got width {params.width}, mirror_protrusion "
            f"{params.mirror_protrusion}, wheel_width {params.wheel_width}"
        )
    if params.cabin_inset >= params.width / 2 - params.mirror_protrusion:
        raise ValueError(f"params.cabin_inset: expected < the body half-width, got {params.cabin_inset}")
    if params.wheel_radius * 2.2 > params.height:
        raise ValueError(f"params.wheel_radius: expected < height / 2.2, got {params.wheel_radius}")
    if params.wheelbase + params.front_overhang >= params.length - params.wheel_radius:
        raise ValueError("params.wheelbase: expected wheelbase + front_overhang < length - wheel_radius")
    return params


def build_vehicle(params: VehicleParams) -> trimesh.Trimesh:
    """Build the mesh of ``params`` in the box frame (metres, x forward, y left, z up, centred on its tight box).

    ``mesh.bounds == [[-l/2, -w/2, -h/2], [l/2, w/2, h/2]]`` exactly (``(l, w, h) = params.length, .width,
    .height``). The mesh concatenates closed parts (body, 4 wheels, 2 mirrors, optional spoiler and roof rails);
    ``mesh.metadata["parts"]`` lists each part's ``(first_face, stop_face)``.
    """
    p = _check_params(params)
    lay = _layout(p)
    x = _stations(p, lay)
    parts = [_loft(x, _body_sections(p, lay, x))]
    for xw in lay.wheel_x:
        for side in (1.0, -1.0):
            parts.append(_wheel(p, np.array([xw, side * lay.wheel_y, lay.wheel_z]), side))
    parts.extend(_details(p, lay))

    verts = np.concatenate([m.vertices for m in parts])
    offsets = np.cumsum([0] + [len(m.vertices) for m in parts])
    faces = np.concatenate([m.faces + o for m, o in zip(parts, offsets[:-1], strict=True)])
    face_stops = np.cumsum([len(m.faces) for m in parts])
    # Exact tight box: recentre and rescale per axis (factors within a fraction of a percent of 1).
    lo, hi = verts.min(axis=0), verts.max(axis=0)
    size = np.array([p.length, p.width, p.height])
    verts = (verts - (lo + hi) / 2) * (size / (hi - lo))
    mesh = trimesh.Trimesh(verts, faces, process=False)
    mesh.metadata["parts"] = [(int(a), int(b)) for a, b in zip([0, *face_stops[:-1]], face_stops, strict=True)]
    mesh.metadata["body_type"] = p.body_type
    return mesh


def make_vehicle(seed: int, body_type: str | None = None) -> tuple[trimesh.Trimesh, VehicleParams]:
    """``sample_vehicle_params`` then ``build_vehicle``: one random car and its parameters."""
    params = sample_vehicle_params(seed, body_type)
    return build_vehicle(params), params


def _parts(mesh: trimesh.Trimesh) -> list[trimesh.Trimesh]:
    ranges = mesh.metadata.get("parts")
    if not ranges:  # no part table: fall back to connected components
        labels = trimesh.graph.connected_component_labels(mesh.face_adjacency, node_count=len(mesh.faces))
        ranges = [np.flatnonzero(labels == k) for k in range(labels.max() + 1)]
        return [mesh.submesh([r], append=True) for r in ranges]
    return [trimesh.Trimesh(mesh.vertices, mesh.faces[a:b], process=False) for a, b in ranges]


def outer_surface_points(mesh: trimesh.Trimesh, n: int, seed: int) -> np.ndarray:
    """Sample ``n`` points uniformly by area on the outer surface of a multi-part mesh. ``(n, 3)`` float64.

    Samples on one part that fall inside another (closed) part are rejected, so overlaps between parts (mirror
    feet, rails, spoiler) leave no hidden points. Parts come from ``mesh.metadata["parts"]`` (as written by
    ``build_vehicle``) or, failing that, from the mesh's connected components.
    """
    if not isinstance(mesh, trimesh.Trimesh) or len(mesh.faces) == 0:
        raise ValueError(f"mesh: expected a non-empty trimesh.Trimesh, got {type(mesh).__name__}")
    if not np.all(np.isfinite(mesh.vertices)) or not mesh.area > 0:
        raise ValueError("mesh: expected finite vertices and a positive surface area, got a degenerate mesh")
    n = check_count(n, "n", minimum=1)
    seed = _check_seed(seed)
    rng = np.random.default_rng(seed)
    parts = _parts(mesh)
    stops = np.cumsum([len(m.faces) for m in parts])
    area = mesh.area_faces
    cdf = np.cumsum(area)
    kept: list[np.ndarray] = []
    have = 0
    while have < n:
        count = int((n - have) * 1.1) + 64
        fid = np.minimum(np.searchsorted(cdf, rng.random(count) * cdf[-1], side="right"), len(area) - 1)
        uv = rng.random((count, 2))
        flip = uv.sum(axis=1) > 1
        uv[flip] = 1 - uv[flip]
        tri = mesh.triangles[fid]  # (count, 3, 3)
        pts = tri[:, 0] + uv[:, :1] * (tri[:, 1] - tri[:, 0]) + uv[:, 1:] * (tri[:, 2] - tri[:, 0])
        owner = np.searchsorted(stops, fid, side="right")
        hidden = np.zeros(count, dtype=bool)
        if len(parts) > 1:
            for k, part in enumerate(parts):
                lo, hi = part.bounds
                cand = np.flatnonzero((owner != k) & ~hidden & np.all((pts > lo) & (pts < hi), axis=1))
                if len(cand):
                    hidden[cand] = part.contains(pts[cand])
        kept.append(pts[~hidden])
        have += int((~hidden).sum())
    return np.concatenate(kept)[:n]


def vehicle_ground_truth(mesh: trimesh.Trimesh, n: int = 16384, seed: int = 0) -> np.ndarray:
    """Ground truth for completion: ``n`` points on the outer surface, box frame, metres. ``(n, 3)`` float32."""
    return outer_surface_points(mesh, n, seed).astype(np.float32)
