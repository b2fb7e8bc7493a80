"""Synthetic indoor rooms: a floor, four walls (maybe with a door gap) and 4-15 pieces of furniture, then a scan.

Scene frame: z up, metres, floor at ``z = 0``, the room's interior is ``[-Lx/2, Lx/2] x [-Ly/2, Ly/2] x [0,
H]``. Walls are 0.1 m thick boxes outside the interior; there is no ceiling. Objects are placed by groups with
rejection sampling:

- a table with chairs around it, each chair facing the table;
- a desk against a wall with a chair in front of it, maybe a monitor on it and a bin next to it;
- a sofa against a wall facing the room, maybe a (coffee) table in front of it;
- bookshelves and cabinets against a wall, back to the wall (a cabinet may carry a display);
- a bathtub in a corner; free-standing chairs and bins with a random heading.

No two footprints (oriented BEV rectangles, separating-axis test) come closer than a small margin, except a
display and the table or cabinet it stands on: its bottom lies exactly on the support's top (they touch in z
only). A zone in front of the door is meant to be kept free (on walls 1 and 2 it is mirrored along the wall:
see the comment in ``make_scene``).

Ground truth per object: class, box (centre, size = (forward, left, up), heading about +z), mesh in the scene
frame, the furniture parameters and a base colour. ``scan_scene`` turns a scene into VoteNet-style arrays
(``vert (N, 6)`` xyz rgb, ``ins_label``, ``sem_label``, ``boxes (K, 8)``).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import NamedTuple

import numpy as np
import trimesh

from model_core.geometry.validation import as_rng, check_count
from model_core.synth.furniture import CLASSES, FurnitureParams, build_furniture, sample_furniture_params

__all__ = [
    "MIN_OBJECTS",
    "MAX_OBJECTS",
    "SceneObject",
    "Scene",
    "ScanData",
    "make_scene",
    "scan_scene",
    "save_scene_npz",
    "load_scene_npz",
    "bev_overlap",
]

MIN_OBJECTS, MAX_OBJECTS = 4, 15
_WALL_T = 0.1  # wall thickness, outside the interior
_FLOOR_T = 0.05
_MARGIN = 0.03  # minimum gap between two footprints
_WALL_GAP = (0.005, 0.04)  # gap between an object's back and the wall

# base colours (RGB 0-255) per class; each object jitters its own
_CLASS_RGB = {
    "table": (150, 110, 70),
    "chair": (90, 70, 60),
    "bookshelf": (170, 140, 100),
    "sofa": (70, 90, 130),
    "trash_bin": (60, 60, 60),
    "cabinet": (200, 190, 170),
    "display": (30, 30, 35),
    "bathtub": (235, 235, 230),
}


@dataclass
class SceneObject:
    """One piece of furniture in a scene.

    center: (3,) box centre; size: (3,) (forward, left, up); heading: radians about +z (the front faces
    (cos, sin, 0)); mesh: watertight, scene frame; support: index of the object it stands on, or -1 (floor);
    color: (3,) base RGB 0-255.
    """

    cls: str
    class_id: int
    center: np.ndarray
    size: np.ndarray
    heading: float
    mesh: trimesh.Trimesh
    params: FurnitureParams
    support: int = -1
    color: np.ndarray = field(default_factory=lambda: np.array([128, 128, 128], dtype=np.uint8))

    @property
    def box(self) -> np.ndarray:
        """(8,) float32 cx cy cz dx dy dz heading class_id."""
        return np.array([*self.center, *self.size, self.heading, self.class_id], dtype=np.float32)


@dataclass
class Scene:
    """A room: ``room_size = (Lx, Ly, H)``, objects, floor and wall meshes (walls: several boxes)."""

    room_size: np.ndarray
    objects: list[SceneObject]
    floor: trimesh.Trimesh
    walls: list[trimesh.Trimesh]
    door: tuple[int, float, float, float] | None  # (wall index, centre along the wall, width, height)
    seed: int
    floor_color: np.ndarray = field(default_factory=lambda: np.array([140, 120, 100], dtype=np.uint8))
    wall_color: np.ndarray = field(default_factory=lambda: np.array([220, 215, 205], dtype=np.uint8))

    @property
    def room_bounds(self) -> np.ndarray:
        """(2, 3) interior bounds [[xmin, ymin, 0], [xmax, ymax, H]]."""
        lx, ly, h = self.room_size
        return np.array([[-lx / 2, -ly / 2, 0.0], [lx / 2, ly / 2, h]])

    @property
    def boxes(self) -> np.ndarray:
        """(K, 8) float32 cx cy cz dx dy dz heading class_id; (0, 8) for an empty room."""
        if not self.objects:
            return np.zeros((0, 8), dtype=np.float32)
        return np.stack([o.box for o in self.objects]).astype(np.float32)


class ScanData(NamedTuple):
    """A scanned scene, VoteNet/ScanNet style.

    vert: (N, 6) float32 xyz + rgb (0-255). ins_label: (N,) int64 object index, -1 for floor/walls.
    sem_label: (N,) int64 class id 0-7, -1 for floor/walls. boxes: (K, 8) float32 cx cy cz dx dy dz heading class.
    """

    vert: np.ndarray
    ins_label: np.ndarray
    sem_label: np.ndarray
    boxes: np.ndarray


# ----------------------------------------------------------------------------------------------------------
# footprints


def _rect(center: np.ndarray, size: np.ndarray, heading: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """BEV rectangle as (centre (2,), half sizes (2,), axes (2, 2) rows = forward, left)."""
    c, s = np.cos(heading), np.sin(heading)
    return np.asarray(center[:2], float), np.asarray(size[:2], float) / 2, np.array([[c, s], [-s, c]])


def bev_overlap(a: tuple, b: tuple, margin: float = 0.0) -> bool:
    """True when two BEV rectangles ``_rect(...)`` come closer than ``margin`` (separating-axis test)."""
    ca, ha, ra = a
    cb, hb, rb = b
    d = cb - ca
    for axis in (*ra, *rb):
        pa = ha[0] * abs(ra[0] @ axis) + ha[1] * abs(ra[1] @ axis)
        pb = hb[0] * abs(rb[0] @ axis) + hb[1] * abs(rb[1] @ axis)
        if abs(d @ axis) >= pa + pb + margin:
            return False
    return True


def _corners(rect: tuple) -> np.ndarray:
    c, h, r = rect
    signs = np.array([[1, 1], [-1, 1], [-1, -1], [1, -1]], float)
    return c + (signs * h) @ r  # (4, 2)


class _Layout:
    """Mutable placement state for one attempt at a room."""

    def __init__(self, lx: float, ly: float, rng: np.random.Generator):
        self.lx, self.ly, self.rng = lx, ly, rng
        self.rects: list[tuple] = []  # footprints of floor objects and keep-out zones
        self.items: list[dict] = []  # placed objects (params, center, heading, support)

    def inside(self, rect: tuple) -> bool:
        c = _corners(rect)
        return bool(np.all(np.abs(c[:, 0]) <= self.lx / 2 - 1e-4) and np.all(np.abs(c[:, 1]) <= self.ly / 2 - 1e-4))

    def free(self, rect: tuple) -> bool:
        return self.inside(rect) and not any(bev_overlap(rect, r, _MARGIN) for r in self.rects)

    def try_floor(self, params: FurnitureParams, xy: np.ndarray, heading: float) -> int:
        """Place ``params`` on the floor if its footprint is free; returns its index or -1."""
        size = np.asarray(params.size)
        center = np.array([xy[0], xy[1], size[2] / 2])
        rect = _rect(center, size, heading)
        if not self.free(rect):
            return -1
        self.rects.append(rect)
        self.items.append({"params": params, "center": center, "heading": float(heading), "support": -1})
        return len(self.items) - 1

    def try_on(self, params: FurnitureParams, support: int, local_xy: np.ndarray) -> int:
        """Place ``params`` on top of item ``support`` at ``local_xy`` in the support's frame (same heading)."""
        sup = self.items[support]
        ssize = np.asarray(sup["params"].size)
        size = np.asarray(params.size)
        if np.any(np.abs(local_xy) + size[:2] / 2 > ssize[:2] / 2 - 0.01):
            return -1
        h = sup["heading"]
        c, s = np.cos(h), np.sin(h)
        xy = sup["center"][:2] + np.array([c * local_xy[0] - s * local_xy[1], s * local_xy[0] + c * local_xy[1]])
        center = np.array([xy[0], xy[1], sup["center"][2] + ssize[2] / 2 + size[2] / 2])
        self.items.append({"params": params, "center": center, "heading": h, "support": support})
        return len(self.items) - 1

    # walls: 0 at x = -Lx/2 (inward +x), 1 at x = +Lx/2, 2 at y = -Ly/2 (inward +y), 3 at y = +Ly/2
    def wall_frame(self, wall: int) -> tuple[np.ndarray, np.ndarray, float, float]:
        """(point on the wall (2,), inward normal (2,), heading facing inward, wall length)."""
        if wall == 0:
            return np.array([-self.lx / 2, 0.0]), np.array([1.0, 0.0]), 0.0, self.ly
        if wall == 1:
            return np.array([self.lx / 2, 0.0]), np.array([-1.0, 0.0]), np.pi, self.ly
        if wall == 2:
            return np.array([0.0, -self.ly / 2]), np.array([0.0, 1.0]), np.pi / 2, self.lx
        return np.array([0.0, self.ly / 2]), np.array([0.0, -1.0]), -np.pi / 2, self.lx

    def against_wall(self, params: FurnitureParams, wall: int, along: float | None = None, corner: int = 0) -> int:
        """Back to ``wall``, facing the room; ``along`` in [-1, 1] of the free length, or a corner (+-1)."""
        p0, n, heading, length = self.wall_frame(wall)
        dx, dy = params.size[0], params.size[1]
        gap = self.rng.uniform(*_WALL_GAP)
        room = length / 2 - dy / 2 - 0.01
        if room <= 0:
            return -1
        frac = float(corner) if corner else (self.rng.uniform(-1, 1) if along is None else along)
        s = frac * room
        t = np.array([-n[1], n[0]])
        xy = p0 + n * (dx / 2 + gap) + t * s
        return self.try_floor(params, xy, heading)

    def random_xy(self) -> np.ndarray:
        return self.rng.uniform([-self.lx / 2, -self.ly / 2], [self.lx / 2, self.ly / 2])


# ----------------------------------------------------------------------------------------------------------
# groups: each returns the number of objects it placed (0 when its anchor did not fit)


def _params(rng: np.random.Generator, cls: str, style: str | None = None) -> FurnitureParams:
    return sample_furniture_params(cls, int(rng.integers(2**31 - 1)), style)


def _dining(lay: _Layout, budget: int) -> int:
    rng = lay.rng
    table = _params(rng, "table", rng.choice(["four_leg", "round_pedestal"]))
    ti = -1
    for _ in range(20):
        ti = lay.try_floor(table, lay.random_xy(), rng.uniform(-np.pi, np.pi))
        if ti >= 0:
            break
    if ti < 0:
        return 0
    placed = 1
    tc, th = lay.items[ti]["center"], lay.items[ti]["heading"]
    tx, ty = table.size[0], table.size[1]
    m = max(1, int(ty // 0.62))
    slots = [(side, (j + 0.5) / m - 0.5) for side in (1, -1) for j in range(m)] + [(2, 0.0), (-2, 0.0)]
    order = rng.permutation(len(slots))
    want = int(rng.integers(1, 5))
    for k in order:
        if placed >= budget or placed - 1 >= want:
            break
        side, frac = slots[k]
        chair = _params(rng, "chair", rng.choice(["four_leg", "four_leg", "office_swivel"]))
        gap = rng.uniform(0.03, 0.15)
        if abs(side) == 1:  # along a long (forward-facing) side of the table
            local = np.array([side * (tx / 2 + chair.size[0] / 2 + gap), frac * ty])
            face = th + (np.pi if side > 0 else 0.0)
        else:  # at an end
            local = np.array([0.0, np.sign(side) * (ty / 2 + chair.size[0] / 2 + gap)])
            face = th - np.sign(side) * np.pi / 2
        c, s = np.cos(th), np.sin(th)
        xy = tc[:2] + np.array([c * local[0] - s * local[1], s * local[0] + c * local[1]])
        if lay.try_floor(chair, xy, face + rng.normal(0, 0.08)) >= 0:
            placed += 1
    return placed


def _desk(lay: _Layout, budget: int) -> int:
    rng = lay.rng
    desk = _params(rng, "table", rng.choice(["desk_drawers", "four_leg"]))
    wall = int(rng.integers(4))
    di = lay.against_wall(desk, wall)
    if di < 0:
        return 0
    placed = 1
    dc, dh = lay.items[di]["center"], lay.items[di]["heading"]
    c, s = np.cos(dh), np.sin(dh)
    if placed < budget:
        chair = _params(rng, "chair", rng.choice(["office_swivel", "four_leg"]))
        local = np.array([desk.size[0] / 2 + chair.size[0] / 2 + rng.uniform(0.03, 0.2), rng.uniform(-0.15, 0.15)])
        xy = dc[:2] + np.array([c * local[0] - s * local[1], s * local[0] + c * local[1]])
        if lay.try_floor(chair, xy, dh + np.pi + rng.normal(0, 0.15)) >= 0:
            placed += 1
    if placed < budget and rng.random() < 0.8:
        for _ in range(4):
            disp = _params(rng, "display", "monitor" if rng.random() < 0.8 else "tv_stand")
            lx = -desk.size[0] / 2 + disp.size[0] / 2 + rng.uniform(0.02, 0.08)
            if lay.try_on(disp, di, np.array([lx, rng.uniform(-0.2, 0.2) * desk.size[1]])) >= 0:
                placed += 1
                break
    if placed < budget and rng.random() < 0.5:
        bin_ = _params(rng, "trash_bin")
        p0, n, _, length = lay.wall_frame(wall)
        t = np.array([-n[1], n[0]])
        s_desk = (dc[:2] - p0) @ t
        side = rng.choice([-1.0, 1.0])
        s_bin = s_desk + side * (desk.size[1] / 2 + bin_.size[1] / 2 + rng.uniform(0.05, 0.2))
        if abs(s_bin) < length / 2 - bin_.size[1] / 2 - 0.01:
            xy = p0 + n * (bin_.size[0] / 2 + rng.uniform(*_WALL_GAP)) + t * s_bin
            if lay.try_floor(bin_, xy, float(np.arctan2(n[1], n[0]))) >= 0:
                placed += 1
    return placed


def _sofa(lay: _Layout, budget: int) -> int:
    rng = lay.rng
    sofa = _params(rng, "sofa")
    si = lay.against_wall(sofa, int(rng.integers(4)), along=rng.uniform(-0.6, 0.6))
    if si < 0:
        return 0
    placed = 1
    if placed < budget and rng.random() < 0.6:
        sc, sh = lay.items[si]["center"], lay.items[si]["heading"]
        table = _params(rng, "table", rng.choice(["four_leg", "round_pedestal"]))
        d = sofa.size[0] / 2 + table.size[0] / 2 + rng.uniform(0.3, 0.5)
        xy = sc[:2] + d * np.array([np.cos(sh), np.sin(sh)])
        if lay.try_floor(table, xy, sh + rng.normal(0, 0.05)) >= 0:
            placed += 1
    return placed


def _wall_piece(lay: _Layout, budget: int) -> int:
    rng = lay.rng
    cls = rng.choice(["bookshelf", "cabinet", "cabinet", "trash_bin"])
    piece = _params(rng, str(cls))
    i = lay.against_wall(piece, int(rng.integers(4)))
    if i < 0:
        return 0
    placed = 1
    if cls == "cabinet" and placed < budget and rng.random() < 0.4:
        disp = _params(rng, "display", rng.choice(["tv_stand", "tv_feet", "monitor"]))
        if lay.try_on(disp, i, np.array([rng.uniform(-0.05, 0.05), 0.0])) >= 0:
            placed += 1
    return placed


def _bath(lay: _Layout, budget: int) -> int:
    rng = lay.rng
    tub = _params(rng, "bathtub")
    for wall in rng.permutation(4):
        if lay.against_wall(tub, int(wall), corner=int(rng.choice([-1, 1]))) >= 0:
            return 1
    return 0


def _free(lay: _Layout, budget: int) -> int:
    rng = lay.rng
    piece = _params(rng, str(rng.choice(["chair", "trash_bin"])))
    for _ in range(10):
        if lay.try_floor(piece, lay.random_xy(), rng.uniform(-np.pi, np.pi)) >= 0:
            return 1
    return 0


_GROUPS = ((_dining, 2.0), (_desk, 2.0), (_sofa, 1.5), (_wall_piece, 3.5), (_bath, 0.8), (_free, 1.2))


# ----------------------------------------------------------------------------------------------------------
# room geometry


def _room_meshes(lx: float, ly: float, h: float, door: tuple | None) -> tuple[trimesh.Trimesh, list]:
    t = _WALL_T

    def box(x0, x1, y0, y1, z0, z1):
        return trimesh.creation.box(bounds=[[x0, y0, z0], [x1, y1, z1]])

    floor = box(-lx / 2 - t, lx / 2 + t, -ly / 2 - t, ly / 2 + t, -_FLOOR_T, 0.0)
    spans = {  # wall -> (fixed-axis range, along-axis range); along runs in +y for walls 0/1, +x for 2/3
        0: ((-lx / 2 - t, -lx / 2), (-ly / 2 - t, ly / 2 + t)),
        1: ((lx / 2, lx / 2 + t), (-ly / 2 - t, ly / 2 + t)),
        2: ((-ly / 2 - t, -ly / 2), (-lx / 2, lx / 2)),
        3: ((ly / 2, ly / 2 + t), (-lx / 2, lx / 2)),
    }
    walls = []
    for w, (fixed, along) in spans.items():
        pieces = [(along[0], along[1], 0.0, h)]
        if door is not None and door[0] == w:
            _, s, dw, dh = door
            pieces = [
                (along[0], s - dw / 2, 0.0, h),
                (s + dw / 2, along[1], 0.0, h),
                (s - dw / 2, s + dw / 2, dh, h),
            ]
        for a0, a1, z0, z1 in pieces:
            if w < 2:
                walls.append(box(fixed[0], fixed[1], a0, a1, z0, z1))
            else:
                walls.append(box(a0, a1, fixed[0], fixed[1], z0, z1))
    return floor, walls


def _place_mesh(params: FurnitureParams, center: np.ndarray, heading: float) -> trimesh.Trimesh:
    mesh = build_furniture(params)
    t = trimesh.transformations.rotation_matrix(heading, [0, 0, 1])
    t[:3, 3] = center
    mesh.apply_transform(t)
    return mesh


def _jitter_rgb(rng: np.random.Generator, base: tuple[int, int, int], spread: float) -> np.ndarray:
    return np.clip(np.asarray(base) * rng.uniform(0.75, 1.2) + rng.normal(0, spread, 3), 0, 255).astype(np.uint8)


def make_scene(seed: int, n_objects: int | None = None) -> Scene:
    """A random room with ``n_objects`` (4-15; drawn uniformly when None) pieces of furniture.

    Deterministic in ``seed``. The room grows (within 3-8 m per side) with the number of objects; a layout that
    cannot place them all is retried in a fresh room.
    """
    seed = check_count(seed, "seed", minimum=0)
    rng = np.random.default_rng([seed, 7])
    if n_objects is None:
        n_objects = int(rng.integers(MIN_OBJECTS, MAX_OBJECTS + 1))
    if (
        isinstance(n_objects, bool)
        or not isinstance(n_objects, int | np.integer)
        or not (MIN_OBJECTS <= n_objects <= MAX_OBJECTS)
    ):
        raise ValueError(f"n_objects: expected an integer in [{MIN_OBJECTS}, {MAX_OBJECTS}] or None, got {n_objects!r}")
    n = int(n_objects)
    names, weights = zip(*_GROUPS, strict=True)
    prob = np.asarray(weights) / np.sum(weights)
    for attempt in range(30):
        need = min(64.0, 4.0 + 1.1 * n + 0.6 * attempt)
        for _ in range(100):
            lx, ly = rng.uniform(3.0, 8.0, size=2)
            if lx * ly >= need:
                break
        h = float(rng.uniform(2.5, 3.0))
        lay = _Layout(float(lx), float(ly), rng)
        door = None
        if rng.random() < 0.7:
            w = int(rng.integers(4))
            length = ly if w < 2 else lx
            dw, dh = float(rng.uniform(0.8, 1.0)), float(rng.uniform(2.0, 2.1))
            s = float(rng.uniform(-length / 2 + dw / 2 + 0.1, length / 2 - dw / 2 - 0.1))
            door = (w, s, dw, dh)
            p0, nrm, heading, _ = lay.wall_frame(w)
            tan = np.array([-nrm[1], nrm[0]])
            depth = 0.9
            # Known flaw, kept so that existing seeds give the same rooms (docs/data.md, Limits): the door gap
            # (``_room_meshes``) sits at ``s`` along +y (walls 0, 1) or +x (walls 2, 3), but ``tan`` points along
            # -y on wall 1 and -x on wall 2, so on those two walls this keep-out zone is the door's mirror image
            # and furniture can stand in front of the real door (16 % of the rooms of train seeds 0-299).
            c = p0 + nrm * depth / 2 + tan * s
            lay.rects.append(_rect(c, np.array([depth, dw + 0.2]), heading))  # keep-out in front of the door
        used_bath = False
        for _ in range(60):
            left = n - len(lay.items)
            if left <= 0:
                break
            g = names[int(rng.choice(len(names), p=prob))]
            if g is _bath:
                if not used_bath:
                    used_bath = g(lay, left) > 0
            else:
                g(lay, left)
        if len(lay.items) == n:
            break
    else:
        raise RuntimeError(f"make_scene: could not place {n} objects for seed {seed}")

    floor, walls = _room_meshes(lay.lx, lay.ly, h, door)
    objects = []
    for it in lay.items:
        p = it["params"]
        objects.append(
            SceneObject(
                cls=p.cls,
                class_id=CLASSES.index(p.cls),
                center=it["center"],
                size=np.asarray(p.size),
                heading=float(np.arctan2(np.sin(it["heading"]), np.cos(it["heading"]))),
                mesh=_place_mesh(p, it["center"], it["heading"]),
                params=p,
                support=it["support"],
                color=_jitter_rgb(rng, _CLASS_RGB[p.cls], 20.0),
            )
        )
    return Scene(
        room_size=np.array([lay.lx, lay.ly, h]),
        objects=objects,
        floor=floor,
        walls=walls,
        door=door,
        seed=seed,
        floor_color=_jitter_rgb(rng, (150, 125, 100), 15.0),
        wall_color=_jitter_rgb(rng, (215, 212, 205), 8.0),
    )


# ----------------------------------------------------------------------------------------------------------
# scanning


def _fallback_sweep(
    meshes: list[trimesh.Trimesh],
    instance_ids: np.ndarray,
    room_bounds: np.ndarray,
    n_poses: int,
    rng: np.random.Generator,
    width: int = 192,
    height: int = 144,
    fov_deg: float = 70.0,
    depth_noise: float = 0.005,
) -> tuple[np.ndarray, np.ndarray]:
    """Visible-surface sampling when ``scanners.rgbd_room_sweep`` is unavailable: pinhole depth cameras at
    1.2-1.7 m looking across the room from near its walls, first hits of their rays."""
    combined = trimesh.util.concatenate(meshes)
    face_inst = np.repeat(instance_ids, [len(m.faces) for m in meshes])
    lo, hi = room_bounds
    f = 0.5 / np.tan(np.radians(fov_deg) / 2)
    u, v = np.meshgrid(
        (np.arange(width) + 0.5) / width - 0.5, ((np.arange(height) + 0.5) / height - 0.5) * height / width
    )
    cam = np.stack([np.full(u.size, f), -u.ravel(), -v.ravel()], axis=1)  # x forward, y left, z up
    cam /= np.linalg.norm(cam, axis=1, keepdims=True)
    origins, dirs = [], []
    ctr = (lo + hi) / 2
    for k in range(n_poses):
        a = 2 * np.pi * (k + rng.uniform(-0.3, 0.3)) / n_poses
        eye = ctr + 0.42 * (hi - lo) * np.array([np.cos(a), np.sin(a), 0.0])
        eye[2] = rng.uniform(1.2, 1.7)
        target = ctr + rng.uniform(-0.25, 0.25, 3) * (hi - lo)
        target[2] = rng.uniform(0.3, 0.8)
        fwd = (target - eye) / np.linalg.norm(target - eye)
        left = np.cross([0, 0, 1.0], fwd)
        left /= np.linalg.norm(left)
        up = np.cross(fwd, left)
        d = cam @ np.stack([fwd, left, up])
        origins.append(np.repeat(eye[None], len(d), axis=0))
        dirs.append(d)
    o, d = np.concatenate(origins), np.concatenate(dirs)
    tri, ray, loc = combined.ray.intersects_id(o, d, multiple_hits=False, return_locations=True)
    dist = np.linalg.norm(loc - o[ray], axis=1)
    loc = loc + d[ray] * rng.normal(0, depth_noise, len(ray))[:, None] * dist[:, None] / 2
    return loc, face_inst[tri]


def scan_scene(scene: Scene, rng: np.random.Generator | int, n_poses: int = 6) -> ScanData:
    """Scan ``scene`` with an RGB-D sweep (``scanners.rgbd_room_sweep``; an internal ray-cast sweep if that is
    missing) and colour the points: each object's base colour plus N(0, 8^2) noise per point."""
    if not isinstance(scene, Scene):
        raise ValueError(f"scene: expected a Scene, got {type(scene).__name__}")
    rng = as_rng(rng, "rng")
    n_poses = check_count(n_poses, "n_poses", minimum=1)
    meshes = [scene.floor, *scene.walls, *(o.mesh for o in scene.objects)]
    ids = np.array([-1] * (1 + len(scene.walls)) + list(range(len(scene.objects))), dtype=np.int64)
    try:
        from model_core.synth.scanners import rgbd_room_sweep
    except ImportError:
        rgbd_room_sweep = None
    if rgbd_room_sweep is not None:
        scan = rgbd_room_sweep(meshes, ids, scene.room_bounds, n_poses=n_poses, rng=rng)
        pts, ins = np.asarray(scan.points, dtype=np.float64), np.asarray(scan.instance, dtype=np.int64)
    else:
        pts, ins = _fallback_sweep(meshes, ids, scene.room_bounds, n_poses, rng)
    k = len(scene.objects)
    palette = np.concatenate(
        [
            np.stack([o.color for o in scene.objects]).astype(float) if k else np.zeros((0, 3)),
            scene.floor_color[None].astype(float),
            scene.wall_color[None].astype(float),
        ]
    )
    which = np.where(ins >= 0, ins, np.where(pts[:, 2] < 0.01, k, k + 1))  # floor vs wall for background
    rgb = np.clip(palette[which] + rng.normal(0, 8.0, (len(pts), 3)), 0, 255)
    classes = np.array([o.class_id for o in scene.objects], dtype=np.int64)
    sem = np.where(ins >= 0, classes[np.clip(ins, 0, max(k - 1, 0))], -1) if k else np.full(len(ins), -1)
    vert = np.concatenate([pts, rgb], axis=1).astype(np.float32)
    return ScanData(vert=vert, ins_label=ins, sem_label=sem.astype(np.int64), boxes=scene.boxes)


def save_scene_npz(path: str | Path, scan: ScanData, room_size: np.ndarray | None = None) -> Path:
    """Write ``scan`` (and optionally the room size) to a compressed npz with VoteNet-like keys."""
    if not isinstance(scan, ScanData):
        raise ValueError(f"scan: expected a ScanData, got {type(scan).__name__}")
    path = Path(path)
    if path.suffix != ".npz":  # numpy would append ".npz" and the returned path would name no file
        raise ValueError(f"path: expected a file name ending in .npz, got {str(path)!r}")
    extra = {} if room_size is None else {"room_size": np.asarray(room_size, dtype=np.float32)}
    np.savez_compressed(
        path,
        vert=scan.vert.astype(np.float32),
        boxes=scan.boxes.astype(np.float32),
        ins_label=scan.ins_label.astype(np.int64),
        sem_label=scan.sem_label.astype(np.int64),
        **extra,
    )
    return path


def load_scene_npz(path: str | Path) -> ScanData:
    """Read a file written by ``save_scene_npz`` (no pickle)."""
    with np.load(Path(path), allow_pickle=False) as z:
        missing = {"vert", "boxes", "ins_label", "sem_label"} - set(z.files)
        if missing:
            raise ValueError(f"path: {path} lacks keys {sorted(missing)}")
        return ScanData(vert=z["vert"], ins_label=z["ins_label"], sem_label=z["sem_label"], boxes=z["boxes"])
