"""Procedural indoor furniture: watertight meshes of the 8 scene classes, and SDF samples for the shape prior.

Every mesh is built in the **box frame**: origin at the centre of its tight bounding box, x forward (the side
a person uses: the seat of a chair, the doors of a cabinet, the screen of a display), y left, z up, metres.
The tight bounds equal ``params.size = (forward, left, up)`` exactly (a final per-axis rescale of a few per
cent removes what the faceted cylinders and star bases leave short of the box).

A piece is a set of closed primitives (boxes, cylinders, convex hulls), merged with an exact boolean union
(and a difference for the hollow basin of a bathtub or a bin) by ``manifold3d`` through ``trimesh.boolean``.
The result is one closed, consistently wound body with outward normals, so inside/outside and the sign of an
SDF are well defined.

Sizes are drawn around the ScanNet class means (``CLASS_MEAN_SIZES``) with about 10% spread per axis, clipped
to +-30%; a few styles shift one axis on purpose (a round table is about square, an L-shaped sofa is deeper, a
three-seat sofa is wider than a two-seat one).

SDF samples (``sdf_samples``) live in the **unit box frame**: each axis of the tight box is mapped to ``[-0.5,
0.5]`` separately (per-axis scaling, not a uniform one). That matches the reconstruction step, where a decoded
unit-box mesh is scaled per axis into the predicted box, so the prior never has to learn the box aspect.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np
import trimesh

from model_core.geometry.validation import check_count, check_nonnegative

__all__ = [
    "CLASSES",
    "CLASS_MEAN_SIZES",
    "STYLES",
    "FurnitureParams",
    "SdfSamples",
    "sample_furniture_params",
    "build_furniture",
    "make_furniture",
    "unit_box_transform",
    "sdf_samples",
]

CLASSES: tuple[str, ...] = (
    "table",
    "chair",
    "bookshelf",
    "sofa",
    "trash_bin",
    "cabinet",
    "display",
    "bathtub",
)

# ScanNet class means (forward, left, up), metres, as used by VoteNet's ScanNet config.
CLASS_MEAN_SIZES: dict[str, tuple[float, float, float]] = {
    "table": (0.726, 1.245, 0.664),
    "chair": (0.579, 0.551, 0.849),
    "bookshelf": (0.338, 1.067, 1.338),
    "sofa": (0.894, 1.692, 0.765),
    "trash_bin": (0.279, 0.366, 0.456),
    "cabinet": (0.567, 0.960, 1.000),
    "display": (0.164, 0.607, 0.476),
    "bathtub": (0.516, 0.853, 0.439),
}

STYLES: dict[str, tuple[str, ...]] = {
    "table": ("four_leg", "round_pedestal", "desk_drawers"),
    "chair": ("four_leg", "office_swivel", "armchair"),
    "bookshelf": ("with_back", "no_back", "cubby"),
    "sofa": ("two_seat", "three_seat", "l_shape"),
    "trash_bin": ("cylinder", "box", "tapered"),
    "cabinet": ("doors", "drawers", "drawers_doors"),
    "display": ("monitor", "tv_stand", "tv_feet"),
    "bathtub": ("alcove", "oval_basin", "freestanding"),
}

# Per-style multipliers on the class mean size (forward, left, up).
_STYLE_SIZE_FACTOR: dict[tuple[str, str], tuple[float, float, float]] = {
    ("table", "round_pedestal"): (1.2, 0.75, 1.0),
    ("table", "desk_drawers"): (0.95, 1.1, 1.1),
    ("chair", "armchair"): (1.35, 1.4, 0.95),
    ("chair", "office_swivel"): (1.1, 1.15, 1.1),
    ("sofa", "two_seat"): (1.0, 0.85, 1.0),
    ("sofa", "three_seat"): (1.0, 1.15, 1.0),
    ("sofa", "l_shape"): (1.35, 1.1, 1.0),
    ("display", "monitor"): (1.0, 0.9, 1.0),
    ("display", "tv_stand"): (1.1, 1.2, 1.15),
    ("display", "tv_feet"): (1.1, 1.2, 1.1),
}

_N_SHAPE = 8  # number of style-specific proportions in FurnitureParams.shape


@dataclass(frozen=True)
class FurnitureParams:
    """Everything ``build_furniture`` needs; the build is a deterministic function of these fields.

    cls, style: one of ``CLASSES`` and one of ``STYLES[cls]``.
    size: (forward, left, up) of the tight bounding box, metres.
    board: panel / top / seat thickness, metres.
    leg: leg, post or wall width, metres.
    count: a style-dependent count (chair slats, shelves, drawers, seats, doors, bin lid flag ...).
    shape: ``_N_SHAPE`` style-specific proportions in [0, 1) (seat height, insets, radii ...).
    seed: the seed the parameters were drawn from.
    """

    cls: str
    style: str
    size: tuple[float, float, float]
    board: float
    leg: float
    count: int
    shape: tuple[float, ...]
    seed: int


class SdfSamples(NamedTuple):
    """Training samples for the shape prior, all in the unit box frame ([-0.5, 0.5]^3, per-axis scaling).

    surface: (N, 3) float32 points uniform (by area) on the surface.
    points: (M, 3) float32 query points: near-surface ones first, then uniform ones.
    signs: (M,) float32, -1 inside the shape, +1 outside.
    """

    surface: np.ndarray
    points: np.ndarray
    signs: np.ndarray


# ----------------------------------------------------------------------------------------------------------
# primitives (z from 0 at the floor; the final normalisation recentres)


def _lerp(a: float, b: float, u: float) -> float:
    return a + (b - a) * u


def _box(x0: float, x1: float, y0: float, y1: float, z0: float, z1: float) -> trimesh.Trimesh:
    return trimesh.creation.box(
        bounds=[[min(x0, x1), min(y0, y1), min(z0, z1)], [max(x0, x1), max(y0, y1), max(z0, z1)]]
    )


def _cyl(
    cx: float, cy: float, z0: float, z1: float, rx: float, ry: float | None = None, sections: int = 32
) -> trimesh.Trimesh:
    """Vertical (elliptic) cylinder from z0 to z1."""
    m = trimesh.creation.cylinder(radius=1.0, height=z1 - z0, sections=sections)
    t = np.diag([rx, rx if ry is None else ry, 1.0, 1.0])
    t[:3, 3] = [cx, cy, 0.5 * (z0 + z1)]
    m.apply_transform(t)
    return m


def _rod(p0: Sequence[float], p1: Sequence[float], r: float, sections: int = 16) -> trimesh.Trimesh:
    return trimesh.creation.cylinder(radius=r, segment=np.array([p0, p1], dtype=float), sections=sections)


def _ellipse_ring(cx: float, cy: float, rx: float, ry: float, z: float, n: int = 40) -> np.ndarray:
    """(n, 3) points of a horizontal ellipse."""
    a = np.linspace(0.0, 2 * np.pi, n, endpoint=False)
    return np.stack([cx + rx * np.cos(a), cy + ry * np.sin(a), np.full(n, z)], axis=1)


def _rrect_ring(x0: float, x1: float, y0: float, y1: float, r: float, z: float, n: int = 8) -> np.ndarray:
    """(4n, 3) points of a horizontal rounded rectangle with corner radius r."""
    r = min(r, 0.5 * (x1 - x0) - 1e-4, 0.5 * (y1 - y0) - 1e-4)
    pts = []
    for cx, cy, a0 in (
        (x1 - r, y1 - r, 0.0),
        (x0 + r, y1 - r, 0.5 * np.pi),
        (x0 + r, y0 + r, np.pi),
        (x1 - r, y0 + r, 1.5 * np.pi),
    ):
        a = a0 + np.linspace(0.0, 0.5 * np.pi, n)
        pts.append(np.stack([cx + r * np.cos(a), cy + r * np.sin(a), np.full(n, z)], axis=1))
    return np.concatenate(pts)


def _hull(*rings: np.ndarray) -> trimesh.Trimesh:
    return trimesh.convex.convex_hull(np.concatenate(rings))


def _rprism(x0: float, x1: float, y0: float, y1: float, z0: float, z1: float, r: float) -> trimesh.Trimesh:
    """Box with rounded vertical edges."""
    return _hull(_rrect_ring(x0, x1, y0, y1, r, z0), _rrect_ring(x0, x1, y0, y1, r, z1))


def _union(parts: list[trimesh.Trimesh]) -> trimesh.Trimesh:
    return trimesh.boolean.union(parts, engine="manifold")


def _minus(a: trimesh.Trimesh, b: trimesh.Trimesh | list[trimesh.Trimesh]) -> trimesh.Trimesh:
    return trimesh.boolean.difference([a, *(b if isinstance(b, list) else [b])], engine="manifold")


# ----------------------------------------------------------------------------------------------------------
# builders: each returns parts (or one mesh) spanning x in [-dx/2, dx/2], y in [-dy/2, dy/2], z in [0, dz]


def _table(p: FurnitureParams) -> trimesh.Trimesh:
    dx, dy, dz = p.size
    u, t, w = p.shape, p.board, p.leg
    top_z = dz - t
    if p.style == "round_pedestal":
        parts = [_cyl(0, 0, top_z, dz, dx / 2, dy / 2, sections=48)]
        rb = min(dx, dy) * _lerp(0.28, 0.38, u[0])
        col = _lerp(0.03, 0.06, u[1])
        parts.append(_cyl(0, 0, 0.03, top_z + 0.005, col))
        if u[2] < 0.5:  # flat disc foot with a cone
            parts.append(_cyl(0, 0, 0.0, 0.03, rb, sections=40))
            parts.append(_hull(_ellipse_ring(0, 0, rb * 0.7, rb * 0.7, 0.029), _ellipse_ring(0, 0, col, col, 0.12)))
        else:  # four splayed feet
            for k in range(4):
                a = np.pi / 4 + k * np.pi / 2
                parts.append(_rod((0, 0, 0.08), (rb * np.cos(a), rb * np.sin(a), 0.02), 0.02, sections=12))
                parts.append(_cyl(rb * np.cos(a), rb * np.sin(a), 0.0, 0.04, 0.025, sections=12))
            parts.append(_cyl(0, 0, 0.0, 0.1, col * 1.3))
        parts.append(_cyl(0, 0, top_z - 0.03, top_z + 0.001, min(dx, dy) * 0.2))  # mounting plate
        return _union(parts)

    parts = [_box(-dx / 2, dx / 2, -dy / 2, dy / 2, top_z, dz)]
    inset = _lerp(0.0, 0.06, u[0])
    apron_h = _lerp(0.05, 0.1, u[1])
    lx0, lx1 = -dx / 2 + inset, dx / 2 - inset - w
    ly0, ly1 = -dy / 2 + inset, dy / 2 - inset - w
    if p.style == "four_leg":
        round_legs = u[2] > 0.5
        for x in (lx0, lx1):
            for y in (ly0, ly1):
                if round_legs:
                    parts.append(_cyl(x + w / 2, y + w / 2, 0.0, top_z + 0.002, w / 2, sections=16))
                else:
                    parts.append(_box(x, x + w, y, y + w, 0.0, top_z + 0.002))
        # apron rails just below the top, set back a little from the leg faces
        a = 0.01
        parts.append(_box(lx0 + a, lx0 + a + 0.02, ly0, ly1 + w, top_z - apron_h, top_z + 0.001))
        parts.append(_box(lx1 + w - a - 0.02, lx1 + w - a, ly0, ly1 + w, top_z - apron_h, top_z + 0.001))
        parts.append(_box(lx0, lx1 + w, ly0 + a, ly0 + a + 0.02, top_z - apron_h, top_z + 0.001))
        parts.append(_box(lx0, lx1 + w, ly1 + w - a - 0.02, ly1 + w - a, top_z - apron_h, top_z + 0.001))
        if u[3] > 0.6:  # lower shelf
            parts.append(_box(lx0 + 0.005, lx1 + w - 0.005, ly0 + 0.005, ly1 + w - 0.005, 0.12, 0.12 + t * 0.7))
        return _union(parts)

    # desk with a drawer block on one side (left or right), legs on the other, and a modesty panel at the back
    side = 1.0 if u[2] < 0.5 else -1.0
    bw = dy * _lerp(0.28, 0.38, u[3])
    y_in, y_out = side * (dy / 2 - inset - bw), side * (dy / 2 - inset)
    bx0, bx1 = -dx / 2 + inset + 0.02, dx / 2 - inset - 0.03
    parts.append(_box(bx0, bx1, y_in, y_out, 0.0, top_z + 0.002))
    n = max(2, p.count)
    gap = 0.006
    zs = np.linspace(0.06, top_z - 0.01, n + 1)
    yb0, yb1 = sorted((y_in, y_out))
    for k in range(n):
        z0, z1 = zs[k] + gap / 2, zs[k + 1] - gap / 2
        parts.append(_box(bx1 - 0.002, bx1 + 0.015, yb0 + 0.01, yb1 - 0.01, z0, z1))
        hz = 0.5 * (z0 + z1) if k < n - 1 else z1 - 0.04
        hy = 0.5 * (yb0 + yb1)
        parts.append(_box(bx1 + 0.013, dx / 2 - inset, hy - 0.05, hy + 0.05, hz - 0.008, hz + 0.008))
    ly = -side * (dy / 2 - inset - w / 2)
    for x in (lx0 + w / 2, lx1 + w / 2):
        parts.append(_box(x - w / 2, x + w / 2, ly - w / 2, ly + w / 2, 0.0, top_z + 0.002))
    ym0, ym1 = sorted((ly, y_in))
    parts.append(_box(lx0 + 0.01, lx0 + 0.03, ym0, ym1, top_z * _lerp(0.35, 0.6, u[4]), top_z + 0.001))
    return _union(parts)


def _upholstered(p: FurnitureParams, arms: tuple[bool, bool], seats: int) -> trimesh.Trimesh:
    """A sofa-like body: legs, base, back, arms, seat and back cushions (armchair and straight sofas)."""
    dx, dy, dz = p.size
    u = p.shape
    leg_h = _lerp(0.03, 0.1, u[0])
    seat_h = dz * _lerp(0.5, 0.6, u[1])
    back_d = dx * _lerp(0.18, 0.28, u[2])
    arm_w = p.leg
    arm_top = _lerp(seat_h + 0.12, dz * 0.85, u[3])
    cush = _lerp(0.08, 0.14, u[4])
    yl = -dy / 2 + (arm_w if arms[1] else 0.0)  # arms[0]: left (+y), arms[1]: right (-y)
    yr = dy / 2 - (arm_w if arms[0] else 0.0)
    parts = [
        _box(-dx / 2 + back_d / 2, dx / 2 - 0.01, -dy / 2 + 0.01, dy / 2 - 0.01, leg_h, seat_h - cush + 0.005),
        _rprism(-dx / 2, -dx / 2 + back_d, -dy / 2, dy / 2, leg_h, dz, min(0.04, back_d / 3)),
    ]
    for on, sgn in zip(arms, (1.0, -1.0), strict=True):
        if not on:
            continue
        y0, y1 = sorted((sgn * dy / 2, sgn * (dy / 2 - arm_w)))
        r = arm_w / 2
        parts.append(_box(-dx / 2 + 0.01, dx / 2, y0, y1, leg_h, arm_top - r))
        parts.append(
            _rod(
                (-dx / 2 + 0.01, 0.5 * (y0 + y1), arm_top - r),
                (dx / 2, 0.5 * (y0 + y1), arm_top - r),
                r,
                sections=20,
            )
        )
    # seat cushions, split into `seats` with small gaps; rounded front edge via a rounded prism
    ys = np.linspace(yl, yr, seats + 1)
    for k in range(seats):
        parts.append(
            _rprism(-dx / 2 + back_d - 0.02, dx / 2, ys[k] + 0.005, ys[k + 1] - 0.005, seat_h - cush, seat_h, 0.03)
        )
        if u[5] > 0.35:  # back cushions
            parts.append(
                _rprism(
                    -dx / 2 + back_d - 0.02,
                    -dx / 2 + back_d + _lerp(0.08, 0.14, u[6]),
                    ys[k] + 0.01,
                    ys[k + 1] - 0.01,
                    seat_h - 0.005,
                    dz - _lerp(0.04, 0.1, u[7]),
                    0.04,
                )
            )
    li = 0.04
    for x in (-dx / 2 + li, dx / 2 - li):
        for y in (-dy / 2 + li, dy / 2 - li):
            parts.append(_cyl(x, y, 0.0, leg_h + 0.01, 0.022, sections=12))
    return _union(parts)


def _chair(p: FurnitureParams) -> trimesh.Trimesh:
    dx, dy, dz = p.size
    u, t, w = p.shape, p.board, p.leg
    if p.style == "armchair":
        return _upholstered(p, arms=(True, True), seats=1)
    seat_h = dz * _lerp(0.5, 0.58, u[1])
    if p.style == "four_leg":
        parts = [_box(-dx / 2 + 0.005, dx / 2, -dy / 2, dy / 2, seat_h - t, seat_h)]
        fi = _lerp(0.0, 0.04, u[0])
        for y in (-dy / 2 + fi, dy / 2 - fi - w):
            parts.append(_box(dx / 2 - fi - w, dx / 2 - fi, y, y + w, 0.0, seat_h - t + 0.002))  # front legs
            parts.append(_box(-dx / 2, -dx / 2 + w, y, y + w, 0.0, dz))  # rear legs run up as back posts
        rail = _lerp(0.06, 0.14, u[2])
        yi0, yi1 = -dy / 2 + fi + w - 0.002, dy / 2 - fi - w + 0.002
        bt = min(w * 0.8, 0.03)
        parts.append(_box(-dx / 2 + 0.003, -dx / 2 + 0.003 + bt, yi0, yi1, dz - rail, dz))  # top rail
        if p.count == 0:  # solid back panel
            parts.append(
                _box(
                    -dx / 2 + 0.005,
                    -dx / 2 + 0.005 + bt * 0.7,
                    yi0,
                    yi1,
                    _lerp(seat_h + 0.04, dz - rail - 0.1, u[3]),
                    dz - rail + 0.002,
                )
            )
        else:  # vertical slats
            for y in np.linspace(yi0, yi1, p.count + 2)[1:-1]:
                parts.append(
                    _box(
                        -dx / 2 + 0.005,
                        -dx / 2 + 0.005 + bt * 0.7,
                        y - 0.015,
                        y + 0.015,
                        seat_h - 0.002,
                        dz - rail + 0.002,
                    )
                )
        if u[4] > 0.5:  # stretchers between the legs
            zh = _lerp(0.1, 0.2, u[5])
            for y in (-dy / 2 + fi + w / 2, dy / 2 - fi - w / 2):
                parts.append(_rod((-dx / 2 + w / 2, y, zh), (dx / 2 - fi - w / 2, y, zh), w * 0.3, sections=10))
        return _union(parts)

    # office swivel chair: five-star base on casters, gas column, seat, backrest on a spine, optional armrests
    rad = 0.5 * min(dx, dy)
    caster = 0.025
    hub_r = 0.045
    a0 = _lerp(0.0, 2 * np.pi / 5, u[0])
    parts = [_cyl(0, 0, 0.045, 0.11, hub_r, sections=20)]
    for k in range(5):
        a = a0 + 2 * np.pi * k / 5
        tip = ((rad - caster) * np.cos(a), (rad - caster) * np.sin(a))
        parts.append(_rod((0, 0, 0.09), (tip[0], tip[1], 0.06), 0.018, sections=10))
        parts.append(_cyl(tip[0], tip[1], 0.0, 0.065, caster, sections=12))
    seat_t = _lerp(0.06, 0.1, u[2])
    parts.append(_cyl(0, 0, 0.1, seat_h - seat_t + 0.01, 0.025, sections=16))
    armrests = p.count > 0
    aw = 0.05 if armrests else 0.0
    parts.append(
        _rprism(-dx / 2 + 0.04, dx / 2, -dy / 2 + aw + 0.01, dy / 2 - aw - 0.01, seat_h - seat_t, seat_h, 0.06)
    )
    parts.append(_box(-dx / 2 + 0.01, -dx / 2 + 0.2, -0.03, 0.03, seat_h - seat_t - 0.02, seat_h + 0.16))  # spine
    bw = (dy / 2 - aw - 0.01) * _lerp(0.8, 1.0, u[3])
    parts.append(
        _rprism(-dx / 2, -dx / 2 + _lerp(0.04, 0.08, u[4]), -bw, bw, seat_h + _lerp(0.05, 0.12, u[5]), dz, 0.05)
    )
    if armrests:
        for sgn in (1.0, -1.0):
            y = sgn * (dy / 2 - aw / 2)
            parts.append(_box(-0.06, 0.0, y - 0.015, y + 0.015, seat_h - seat_t - 0.01, seat_h + 0.2))
            parts.append(_box(-dx / 2 + 0.12, dx / 2 - 0.1, y - aw / 2, y + aw / 2, seat_h + 0.18, seat_h + 0.22))
            parts.append(_box(-0.06, 0.03, 0.0, y, seat_h - seat_t - 0.02, seat_h - seat_t + 0.01))
    return _union(parts)


def _bookshelf(p: FurnitureParams) -> trimesh.Trimesh:
    dx, dy, dz = p.size
    u, t = p.shape, p.board
    plinth = _lerp(0.0, 0.08, u[0])
    back = p.style != "no_back"
    bt = 0.015
    x_back = -dx / 2 + (bt if back else 0.0)
    parts = [
        _box(-dx / 2, dx / 2, -dy / 2, -dy / 2 + t, 0.0, dz),
        _box(-dx / 2, dx / 2, dy / 2 - t, dy / 2, 0.0, dz),
        _box(-dx / 2, dx / 2, -dy / 2, dy / 2, dz - t, dz),
    ]
    if back:
        parts.append(_box(-dx / 2, x_back + 0.001, -dy / 2 + 0.002, dy / 2 - 0.002, 0.0, dz - 0.002))
    if plinth > 0.01:
        parts.append(_box(-dx / 2 + 0.01, dx / 2 - 0.02, -dy / 2 + t - 0.001, dy / 2 - t + 0.001, 0.0, plinth))
    n = max(2, p.count)
    shelf_front = dx / 2 - _lerp(0.0, 0.02, u[1])
    zs = np.linspace(plinth, dz - t, n + 1)
    for z in zs[:-1]:
        parts.append(_box(x_back - 0.001, shelf_front, -dy / 2 + t - 0.001, dy / 2 - t + 0.001, z, z + t))
    if p.style == "cubby":
        ncol = 2 + int(u[2] * 3)
        for y in np.linspace(-dy / 2 + t, dy / 2 - t, ncol + 1)[1:-1]:
            parts.append(_box(x_back - 0.001, shelf_front, y - t / 2, y + t / 2, plinth, dz - t + 0.001))
    elif not back:  # cross brace at the back keeps an open shelf rigid (and visibly backless)
        parts.append(_box(-dx / 2, -dx / 2 + t, -dy / 2 + t - 0.001, dy / 2 - t + 0.001, dz - t - 0.08, dz - t + 0.001))
    return _union(parts)


def _sofa(p: FurnitureParams) -> trimesh.Trimesh:
    if p.style in ("two_seat", "three_seat"):
        return _upholstered(p, arms=(True, True), seats=2 if p.style == "two_seat" else 3)
    # L-shape: a straight part at the back (depth d0) with one arm, plus a chaise reaching forward on the other side
    dx, dy, dz = p.size
    u = p.shape
    d0 = dx * _lerp(0.55, 0.68, u[6])
    side = 1.0 if u[7] < 0.5 else -1.0
    chaise_w = dy * _lerp(0.3, 0.38, u[5])
    main = FurnitureParams(p.cls, "two_seat", (d0, dy, dz), p.board, p.leg, 2, p.shape, p.seed)
    body = _upholstered(main, arms=(side < 0, side > 0), seats=2)
    body.apply_translation([-(dx - d0) / 2, 0.0, 0.0])
    leg_h = _lerp(0.03, 0.1, u[0])
    seat_h = dz * _lerp(0.5, 0.6, u[1])
    cush = _lerp(0.08, 0.14, u[4])
    y0, y1 = sorted((side * dy / 2, side * (dy / 2 - chaise_w)))
    xs = -dx / 2 + d0 - 0.1
    parts = [
        body,
        _box(xs, dx / 2 - 0.01, y0 + 0.01, y1 - 0.01, leg_h, seat_h - cush + 0.005),
        _rprism(xs + 0.05, dx / 2, y0 + 0.005, y1 - 0.005, seat_h - cush, seat_h, 0.04),
    ]
    for y in (y0 + 0.04, y1 - 0.04):
        parts.append(_cyl(dx / 2 - 0.04, y, 0.0, leg_h + 0.01, 0.022, sections=12))
    return _union(parts)


def _hollow_bin(outer: trimesh.Trimesh, cavity: trimesh.Trimesh) -> trimesh.Trimesh:
    return _minus(outer, cavity)


def _trash_bin(p: FurnitureParams) -> trimesh.Trimesh:
    dx, dy, dz = p.size
    u = p.shape
    wall = p.leg  # wall thickness (about 2 cm keeps the wall resolvable on a 32^3 grid)
    bottom = _lerp(0.015, 0.03, u[0])
    rim_h = _lerp(0.015, 0.04, u[1])
    lid = p.count == 1
    if p.style == "cylinder":
        body = _union(
            [
                _cyl(0, 0, 0.0, dz - rim_h + 0.001, dx / 2 * 0.96, dy / 2 * 0.96, sections=40),
                _cyl(0, 0, dz - rim_h, dz, dx / 2, dy / 2, sections=40),
            ]
        )
        cavity = _cyl(0, 0, bottom, dz + 0.05, dx / 2 - wall, dy / 2 - wall, sections=40)
        return _hollow_bin(body, cavity)
    if p.style == "box":
        r = _lerp(0.005, 0.04, u[2])
        if lid:  # closed swing-lid bin: solid body, lid slab with a flap groove, no cavity
            lid_t = _lerp(0.03, 0.05, u[3])
            body = _rprism(-dx / 2 + 0.01, dx / 2 - 0.01, -dy / 2 + 0.01, dy / 2 - 0.01, 0.0, dz - lid_t + 0.001, r)
            lid_m = _rprism(-dx / 2, dx / 2, -dy / 2, dy / 2, dz - lid_t, dz, r)
            groove = _box(-dx / 4, dx / 4, -dy / 2 - 0.01, dy / 2 + 0.01, dz - 0.006, dz + 0.01)
            return _union([body, _minus(lid_m, groove)])
        body = _union(
            [
                _rprism(-dx / 2 + 0.01, dx / 2 - 0.01, -dy / 2 + 0.01, dy / 2 - 0.01, 0.0, dz - rim_h + 0.001, r),
                _rprism(-dx / 2, dx / 2, -dy / 2, dy / 2, dz - rim_h, dz, r),
            ]
        )
        cavity = _rprism(
            -dx / 2 + 0.01 + wall,
            dx / 2 - 0.01 - wall,
            -dy / 2 + 0.01 + wall,
            dy / 2 - 0.01 - wall,
            bottom,
            dz + 0.05,
            max(r - wall, 0.005),
        )
        return _hollow_bin(body, cavity)
    # tapered: frustum, round or square-ish section, narrower at the bottom
    k = _lerp(0.65, 0.85, u[3])
    if u[4] < 0.5:
        outer = _hull(_ellipse_ring(0, 0, dx / 2 * k, dy / 2 * k, 0.0), _ellipse_ring(0, 0, dx / 2, dy / 2, dz))
        cav = _hull(
            _ellipse_ring(0, 0, dx / 2 * k - wall, dy / 2 * k - wall, bottom),
            _ellipse_ring(0, 0, dx / 2 - wall * 1.05, dy / 2 - wall * 1.05, dz + 0.001),
            _ellipse_ring(0, 0, dx / 2 - wall * 1.05, dy / 2 - wall * 1.05, dz + 0.05),
        )
    else:
        r = _lerp(0.01, 0.05, u[2])
        outer = _hull(
            _rrect_ring(-dx / 2 * k, dx / 2 * k, -dy / 2 * k, dy / 2 * k, r * k, 0.0),
            _rrect_ring(-dx / 2, dx / 2, -dy / 2, dy / 2, r, dz),
        )
        cav = _hull(
            _rrect_ring(-dx / 2 * k + wall, dx / 2 * k - wall, -dy / 2 * k + wall, dy / 2 * k - wall, r, bottom),
            _rrect_ring(
                -dx / 2 + wall * 1.05,
                dx / 2 - wall * 1.05,
                -dy / 2 + wall * 1.05,
                dy / 2 - wall * 1.05,
                r,
                dz + 0.001,
            ),
            _rrect_ring(
                -dx / 2 + wall * 1.05,
                dx / 2 - wall * 1.05,
                -dy / 2 + wall * 1.05,
                dy / 2 - wall * 1.05,
                r,
                dz + 0.05,
            ),
        )
    return _hollow_bin(outer, cav)


def _cabinet(p: FurnitureParams) -> trimesh.Trimesh:
    dx, dy, dz = p.size
    u, t = p.shape, p.board
    handle_d = 0.012  # handles stick out this far; they define the front of the box
    front = dx / 2 - handle_d  # front face of doors and drawer fronts
    door_t = 0.018
    carcass_x1 = front - door_t
    on_legs = u[0] > 0.7
    base_h = _lerp(0.06, 0.12, u[1])
    parts = [
        _box(-dx / 2, carcass_x1 + 0.001, -dy / 2 + 0.005, dy / 2 - 0.005, base_h, dz - t + 0.001),
        _box(-dx / 2, front + 0.004, -dy / 2, dy / 2, dz - t, dz),  # top slab, small overhang
    ]
    if on_legs:
        for x in (-dx / 2 + 0.04, carcass_x1 - 0.04):
            for y in (-dy / 2 + 0.04, dy / 2 - 0.04):
                parts.append(_cyl(x, y, 0.0, base_h + 0.005, 0.02, sections=12))
    else:  # recessed plinth
        parts.append(_box(-dx / 2 + 0.01, carcass_x1 - 0.05, -dy / 2 + 0.02, dy / 2 - 0.02, 0.0, base_h + 0.005))
    gap = 0.004
    y0, y1 = -dy / 2 + 0.006, dy / 2 - 0.006
    z_lo, z_hi = base_h + 0.003, dz - t - 0.003

    def drawer_rows(za: float, zb: float, n: int) -> None:
        zs = np.linspace(za, zb, n + 1)
        for k in range(n):
            parts.append(_box(carcass_x1 - 0.001, front, y0, y1, zs[k] + gap / 2, zs[k + 1] - gap / 2))
            hz = 0.5 * (zs[k] + zs[k + 1])
            hw = min(0.08, dy * 0.12)
            parts.append(_box(front - 0.001, dx / 2, -hw, hw, hz - 0.008, hz + 0.008))

    def doors(za: float, zb: float, n: int) -> None:
        ys = np.linspace(y0, y1, n + 1)
        for k in range(n):
            parts.append(_box(carcass_x1 - 0.001, front, ys[k] + gap / 2, ys[k + 1] - gap / 2, za, zb))
            # a vertical bar handle near the meeting edge (or the right edge for one door)
            hy = ys[k + 1] - 0.04 if (k % 2 == 0 and n > 1) or n == 1 else ys[k] + 0.04
            hz = za + 0.6 * (zb - za) if zb - za > 0.5 else 0.5 * (za + zb)
            hl = min(0.07, 0.3 * (zb - za))
            parts.append(_box(front - 0.001, dx / 2, hy - 0.008, hy + 0.008, hz - hl, hz + hl))

    n_doors = 2 if dy > 0.6 else 1
    if p.style == "doors":
        doors(z_lo, z_hi, n_doors if p.count < 3 else 3)
    elif p.style == "drawers":
        drawer_rows(z_lo, z_hi, max(2, p.count + 1))
    else:
        zm = z_hi - _lerp(0.14, 0.22, u[2]) * (dz - base_h)
        drawer_rows(zm + gap / 2, z_hi, 1)
        doors(z_lo, zm - gap / 2, n_doors)
    return _union(parts)


def _display(p: FurnitureParams) -> trimesh.Trimesh:
    dx, dy, dz = p.size
    u = p.shape
    if p.style == "monitor":
        pt = _lerp(0.012, 0.025, u[0])
        xp = dx * _lerp(0.0, 0.2, u[1])  # screen plane
        z0 = dz * _lerp(0.15, 0.3, u[2])
        bw = dy * _lerp(0.3, 0.42, u[3])
        hd = _lerp(0.02, 0.035, u[4])  # rear housing depth
        xh = xp - pt / 2 - hd
        neck_d = 0.025
        xn = max(xh - neck_d + 0.003, -dx / 2 + 0.01)
        parts = [
            _box(xp - pt / 2, xp + pt / 2, -dy / 2, dy / 2, z0, dz),
            _rprism(
                xh,
                xp - pt / 2 + 0.001,
                -dy * 0.3,
                dy * 0.3,
                z0 + (dz - z0) * 0.15,
                dz - (dz - z0) * 0.2,
                0.02,
            ),
            _box(xn, xn + neck_d, -0.03, 0.03, 0.005, z0 + (dz - z0) * 0.55),
            _rprism(-dx / 2, dx / 2, -bw / 2, bw / 2, 0.0, 0.015, 0.03),
        ]
        return _union(parts)
    pt = _lerp(0.03, 0.06, u[0])
    xp = _lerp(-0.2, 0.2, u[1]) * (dx / 2 - pt / 2 - 0.01)
    z0 = dz * (_lerp(0.08, 0.16, u[2]) if p.style == "tv_stand" else _lerp(0.04, 0.1, u[2]))
    parts = [
        _box(xp - pt / 2, xp + pt / 2, -dy / 2, dy / 2, z0, dz),
        _box(
            xp - pt / 2 - 0.015,
            xp - pt / 2 + 0.001,
            -dy * 0.35,
            dy * 0.35,
            z0 + (dz - z0) * 0.2,
            dz - (dz - z0) * 0.2,
        ),
    ]
    if p.style == "tv_stand":
        bw = dy * _lerp(0.25, 0.45, u[3])
        parts.append(_rprism(-dx / 2, dx / 2, -bw / 2, bw / 2, 0.0, 0.02, 0.03))
        parts.append(_box(xp - pt / 2 - 0.03, xp - pt / 2 + 0.001, -0.04, 0.04, 0.01, z0 + (dz - z0) * 0.4))
    else:
        fy = dy * _lerp(0.3, 0.44, u[3])
        for y in (-fy, fy):
            parts.append(_box(-dx / 2, dx / 2, y - 0.02, y + 0.02, 0.0, 0.015))
            parts.append(_box(xp - 0.012, xp + 0.012, y - 0.015, y + 0.015, 0.005, z0 + 0.03))
    return _union(parts)


def _bathtub(p: FurnitureParams) -> trimesh.Trimesh:
    dx, dy, dz = p.size
    u = p.shape
    w = p.leg  # rim / wall width
    bottom = _lerp(0.04, 0.08, u[0])
    if p.style == "alcove":
        outer = _rprism(-dx / 2, dx / 2, -dy / 2, dy / 2, 0.0, dz, _lerp(0.005, 0.03, u[1]))
        r = _lerp(0.05, 0.15, u[2])
        end = w * _lerp(1.0, 1.8, u[3])  # thicker wall at the tap end
        cav = _hull(
            _rrect_ring(-dx / 2 + w + 0.03, dx / 2 - w - 0.03, -dy / 2 + end + 0.03, dy / 2 - w - 0.03, r, bottom),
            _rrect_ring(-dx / 2 + w, dx / 2 - w, -dy / 2 + end, dy / 2 - w, r, dz - 0.01),
            _rrect_ring(-dx / 2 + w, dx / 2 - w, -dy / 2 + end, dy / 2 - w, r, dz + 0.05),
        )
        return _minus(outer, cav)
    if p.style == "oval_basin":
        outer = _rprism(-dx / 2, dx / 2, -dy / 2, dy / 2, 0.0, dz, min(dx, dy) * _lerp(0.1, 0.3, u[1]))
        k = _lerp(0.7, 0.85, u[2])
        rx, ry = dx / 2 - w, dy / 2 - w
        cav = _hull(
            _ellipse_ring(0, 0, rx * k, ry * k, bottom, 48),
            _ellipse_ring(0, 0, rx, ry, dz - 0.01, 48),
            _ellipse_ring(0, 0, rx, ry, dz + 0.05, 48),
        )
        return _minus(outer, cav)
    # freestanding: tapered oval body on four feet
    feet_h = _lerp(0.04, 0.09, u[1])
    k = _lerp(0.78, 0.9, u[2])
    body = _hull(
        _ellipse_ring(0, 0, dx / 2 * k, dy / 2 * k, feet_h, 48),
        _ellipse_ring(0, 0, dx / 2 * (1 + k) / 2, dy / 2 * (1 + k) / 2, feet_h + 0.3 * (dz - feet_h), 48),
        _ellipse_ring(0, 0, dx / 2, dy / 2, dz, 48),
    )
    parts = [body]
    for sx in (-1, 1):
        for sy in (-1, 1):
            parts.append(_cyl(sx * 0.55 * dx / 2 * k, sy * 0.7 * dy / 2 * k, 0.0, feet_h + 0.02, 0.025, sections=16))
    rx, ry = dx / 2 - w, dy / 2 - w
    cav = _hull(
        _ellipse_ring(0, 0, rx * k * 0.9, ry * k * 0.9, feet_h + bottom, 48),
        _ellipse_ring(0, 0, rx, ry, dz - 0.01, 48),
        _ellipse_ring(0, 0, rx, ry, dz + 0.05, 48),
    )
    return _minus(_union(parts), cav)


_BUILDERS = {
    "table": _table,
    "chair": _chair,
    "bookshelf": _bookshelf,
    "sofa": _sofa,
    "trash_bin": _trash_bin,
    "cabinet": _cabinet,
    "display": _display,
    "bathtub": _bathtub,
}


# ----------------------------------------------------------------------------------------------------------
# public API


def _check_cls_style(cls: str, style: str | None) -> None:
    if cls not in CLASSES:
        raise ValueError(f"cls: expected one of {CLASSES}, got {cls!r}")
    if style is not None and style not in STYLES[cls]:
        raise ValueError(f"style: expected one of {STYLES[cls]} for {cls!r}, got {style!r}")


def sample_furniture_params(cls: str, seed: int, style: str | None = None) -> FurnitureParams:
    """Draw the parameters of one piece of furniture; the same (cls, seed, style) always gives the same params.

    ``style=None`` draws one of ``STYLES[cls]`` uniformly (from the seed).
    """
    _check_cls_style(cls, style)
    seed = check_count(seed, "seed", minimum=0)
    rng = np.random.default_rng([seed, CLASSES.index(cls)])
    styles = STYLES[cls]
    pick = styles[int(rng.integers(len(styles)))]
    style = pick if style is None else style
    factor = np.asarray(_STYLE_SIZE_FACTOR.get((cls, style), (1.0, 1.0, 1.0)))
    spread = np.clip(np.exp(rng.normal(0.0, 0.06) + rng.normal(0.0, 0.08, size=3)), 0.7, 1.3)
    size = np.asarray(CLASS_MEAN_SIZES[cls]) * factor * spread
    shape = tuple(float(v) for v in rng.random(_N_SHAPE))
    board = float(rng.uniform(0.02, 0.045))
    leg = float(rng.uniform(0.035, 0.06))
    count = 0
    if cls == "table":
        count = int(rng.integers(2, 5))  # drawers in the desk block
        if style == "round_pedestal":
            size[0] = size[1] = 0.5 * (size[0] + size[1])
    elif cls == "chair":
        count = int(rng.integers(0, 5)) if style == "four_leg" else int(rng.integers(0, 2))  # slats / armrests
        leg = float(rng.uniform(0.03, 0.045))
        if style == "armchair":
            leg = float(rng.uniform(0.1, 0.18))  # arm width
    elif cls == "bookshelf":
        board = float(rng.uniform(0.018, 0.03))
        count = int(np.clip(round(size[2] / rng.uniform(0.28, 0.4)), 2, 7))  # shelves
    elif cls == "sofa":
        leg = float(rng.uniform(0.12, 0.22))  # arm width
        count = {"two_seat": 2, "three_seat": 3, "l_shape": 2}[style]
    elif cls == "trash_bin":
        leg = float(rng.uniform(0.015, 0.025))  # wall thickness
        count = int(rng.random() < 0.5) if style == "box" else 0  # lid
    elif cls == "cabinet":
        board = float(rng.uniform(0.02, 0.035))
        count = int(rng.integers(1, 5))  # drawers - 1 / doors style selector
    elif cls == "bathtub":
        leg = float(rng.uniform(0.04, 0.07))  # rim width
    return FurnitureParams(
        cls=cls,
        style=style,
        size=(float(size[0]), float(size[1]), float(size[2])),
        board=board,
        leg=leg,
        count=count,
        shape=shape,
        seed=seed,
    )


def build_furniture(params: FurnitureParams) -> trimesh.Trimesh:
    """Build the watertight mesh of ``params`` in its box frame; tight bounds are ``+-params.size / 2``."""
    if not isinstance(params, FurnitureParams):
        raise ValueError(f"params: expected a FurnitureParams, got {type(params).__name__}")
    _check_cls_style(params.cls, params.style)
    try:
        size = np.asarray(params.size, dtype=float)
    except (TypeError, ValueError) as e:
        raise ValueError(f"params.size: expected 3 finite sizes >= 0.05 m, got {params.size!r}") from e
    if size.shape != (3,) or not np.all(np.isfinite(size)) or np.any(size < 0.05):
        raise ValueError(f"params.size: expected 3 finite sizes >= 0.05 m, got {params.size}")
    for name in ("board", "leg"):
        v = getattr(params, name)
        if (isinstance(v, bool) or not isinstance(v, int | float | np.number) or not np.isfinite(v)
                or not 0 < v < size.min()):
            raise ValueError(f"params.{name}: expected a thickness in (0, {size.min():.3g}) m (under the smallest "
                             f"size), got {v!r}")
    if isinstance(params.count, bool) or not isinstance(params.count, int | np.integer) or not 0 <= params.count <= 16:
        raise ValueError(f"params.count: expected an int in [0, 16], got {params.count!r}")
    shape = params.shape
    if (not isinstance(shape, tuple | list) or len(shape) != _N_SHAPE
            or not all(isinstance(v, int | float | np.number) and not isinstance(v, bool) and 0 <= v < 1
                       for v in shape)):
        raise ValueError(f"params.shape: expected {_N_SHAPE} numbers in [0, 1), got {shape!r}")
    mesh = _BUILDERS[params.cls](params)
    lo, hi = mesh.bounds
    t = np.diag(np.append(size / (hi - lo), 1.0))
    t[:3, 3] = -(lo + hi) / 2 * size / (hi - lo)
    mesh.apply_transform(t)
    mesh.vertices[:] = np.clip(mesh.vertices, -size / 2, size / 2)  # remove round-off beyond the box
    return mesh


def make_furniture(cls: str, seed: int, style: str | None = None) -> tuple[trimesh.Trimesh, FurnitureParams]:
    """``sample_furniture_params`` then ``build_furniture``; returns (mesh, params)."""
    params = sample_furniture_params(cls, seed, style)
    return build_furniture(params), params


def unit_box_transform(size: Sequence[float]) -> np.ndarray:
    """(4, 4) transform from the box frame to the unit box frame: each axis divided by its size (per axis)."""
    try:
        s = np.asarray(size, dtype=float)
    except (TypeError, ValueError) as e:
        raise ValueError(f"size: expected 3 finite positive numbers, got {size!r}") from e
    if s.shape != (3,) or not np.all(np.isfinite(s)) or not np.all(s > 0):
        raise ValueError(f"size: expected 3 finite positive numbers, got {size}")
    return np.diag(np.append(1.0 / s, 1.0))


def _winding_number(mesh: trimesh.Trimesh, points: np.ndarray, chunk_elems: int = 65_536) -> np.ndarray:
    """(M,) generalised winding number of a closed mesh at ``points (M, 3)``: ~1 inside, ~0 outside.

    Sum over triangles of the solid angle they subtend (Van Oosterom & Strackee), divided by 4 pi. Unlike a ray
    parity test it cannot miscount at grazing edges or thin gaps, which ``mesh.contains`` did about once in a
    few thousand near-surface points.
    """
    tri = mesh.triangles  # (F, 3, 3)
    v = [tri[:, k, j] for k in range(3) for j in range(3)]  # 9 x (F,): vertex k, coordinate j
    out = np.empty(len(points))
    step = max(1, chunk_elems // max(len(tri), 1))
    for i in range(0, len(points), step):
        p = points[i : i + step]
        px, py, pz = (p[:, j : j + 1] for j in range(3))  # (m, 1) each
        ax, ay, az = v[0] - px, v[1] - py, v[2] - pz  # (m, F) each
        bx, by, bz = v[3] - px, v[4] - py, v[5] - pz
        cx, cy, cz = v[6] - px, v[7] - py, v[8] - pz
        la = np.sqrt(ax * ax + ay * ay + az * az)
        lb = np.sqrt(bx * bx + by * by + bz * bz)
        lc = np.sqrt(cx * cx + cy * cy + cz * cz)
        num = ax * (by * cz - bz * cy) + ay * (bz * cx - bx * cz) + az * (bx * cy - by * cx)  # det[a, b, c]
        den = (
            la * lb * lc
            + (ax * bx + ay * by + az * bz) * lc
            + (bx * cx + by * cy + bz * cz) * la
            + (cx * ax + cy * ay + cz * az) * lb
        )
        out[i : i + step] = np.arctan2(num, den).sum(axis=1) / (2 * np.pi)
    return out


def sdf_samples(
    mesh: trimesh.Trimesh,
    n_surface: int = 2048,
    n_near: int = 1024,
    n_uniform: int = 1024,
    seed: int = 0,
    sigma: float = 0.05,
) -> SdfSamples:
    """Shape-prior samples of a watertight mesh, in its unit box frame.

    The mesh is centred on its tight box and each axis scaled to length 1 (per-axis, see the module docstring),
    so everything lies in [-0.5, 0.5]^3. Surface points: ``n_surface`` uniform by area. Query points:
    ``n_near`` surface points + N(0, sigma^2) noise (sigma = 0.05 as in the paper), then ``n_uniform`` uniform in
    [-0.5, 0.5]^3. Signs: -1 inside, +1 outside, from the generalised winding number (> 0.5 inside).
    """
    if not isinstance(mesh, trimesh.Trimesh) or len(mesh.faces) == 0:
        raise ValueError("mesh: expected a non-empty trimesh.Trimesh")
    if not mesh.is_watertight:
        raise ValueError("mesh: expected a watertight mesh (the sign of the SDF is undefined otherwise)")
    if not np.all(np.isfinite(mesh.vertices)) or not np.all(mesh.extents > 0):
        raise ValueError(f"mesh: expected finite vertices and a positive extent on every axis, got extents "
                         f"{mesh.extents}")
    n_surface = check_count(n_surface, "n_surface", minimum=1)
    n_near = check_count(n_near, "n_near", minimum=0)
    n_uniform = check_count(n_uniform, "n_uniform", minimum=0)
    seed = check_count(seed, "seed", minimum=0)
    check_nonnegative(sigma, "sigma")
    rng = np.random.default_rng(seed)
    lo, hi = mesh.bounds
    unit = mesh.copy()
    unit.apply_translation(-(lo + hi) / 2)
    unit.apply_transform(unit_box_transform(hi - lo))
    surface, _ = trimesh.sample.sample_surface(unit, n_surface, seed=int(rng.integers(2**31)))
    near, _ = (
        trimesh.sample.sample_surface(unit, n_near, seed=int(rng.integers(2**31)))
        if n_near
        else (np.zeros((0, 3)), None)
    )
    near = near + rng.normal(0.0, sigma, size=near.shape)
    uniform = rng.uniform(-0.5, 0.5, size=(n_uniform, 3))
    points = np.concatenate([near, uniform])
    inside = _winding_number(unit, points) > 0.5 if len(points) else np.zeros(0, dtype=bool)
    signs = np.where(inside, -1.0, 1.0)
    return SdfSamples(surface.astype(np.float32), points.astype(np.float32), signs.astype(np.float32))
