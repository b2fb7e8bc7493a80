"""Numpy side of per-object scene reconstruction: group and align an object's points, mesh a decoded grid.

Between the detector and the shape prior (REFERENCES.md §2): the scan points within ``radius`` (1.0 m) of a
detected box centre are rotated into the box frame (x forward along the heading, y left, z up) and each axis is
divided by the box size, so the object's own points land in the **unit box** ``[-0.5, 0.5]^3`` where the prior
was trained (``synth.furniture.sdf_samples``); neighbours and floor inside the ball land outside it. After the
decoder: marching cubes at level 0 on a grid over ``[-extent, extent]^3`` (default 32^3 over [-0.55, 0.55]^3),
then the unit-box mesh is scaled per axis to the box, rotated by the heading and translated.

No torch here: the caller evaluates the decoder on :func:`grid_points`. Boxes are (7,) [cx, cy, cz, l, w, h,
heading] (``DecodedBoxes.boxes`` rows). Shapes: N scene points, M object points, R grid resolution.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
import trimesh

from model_core.geometry.transforms import rotation_z
from model_core.geometry.validation import as_points, as_rng, as_vector, check_count, check_positive

__all__ = [
    "MAX_RESOLUTION",
    "to_unit_box",
    "from_unit_box",
    "group_object_points",
    "grid_points",
    "coarse_to_fine_values",
    "mesh_from_grid",
    "box_mesh",
]


MAX_RESOLUTION = 512  # grid points per axis (512^3 queries, ~1.6 GB of float32 coordinates)
MAX_EXTENT = 1e6  # half-size of the grid cube, in unit-box units


def _extent(extent: float) -> float:
    out = check_positive(extent, "extent")
    if out > MAX_EXTENT:
        raise ValueError(f"extent: expected a half-size <= {MAX_EXTENT:g} (unit-box units), got {out:g}")
    return out


def _box(box: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    b = as_vector(box, "box", 7)
    if (b[3:6] <= 0).any():
        raise ValueError(f"box: expected sizes l, w, h > 0 in columns 3-5, got {b[3:6].tolist()}")
    return b[:3], b[3:6], rotation_z(float(b[6]))


def to_unit_box(xyz: np.ndarray, box: np.ndarray) -> np.ndarray:
    """(N, 3) scene points -> (N, 3) unit box frame of ``box``: R^T (p - c) / size, per axis."""
    c, s, r = _box(box)
    return (as_points(xyz, "xyz", min_points=0) - c) @ r / s


def from_unit_box(xyz: np.ndarray, box: np.ndarray) -> np.ndarray:
    """Inverse of :func:`to_unit_box`: (N, 3) unit box points -> scene frame, R (p * size) + c."""
    c, s, r = _box(box)
    return (as_points(xyz, "xyz", min_points=0) * s) @ r.T + c


def group_object_points(
    xyz: np.ndarray,
    box: np.ndarray,
    num_points: int = 2048,
    radius: float = 1.0,
    seed: int | np.random.Generator | None = 0,
    crop_scale: float | None = None,
) -> np.ndarray:
    """The scan points near a detected box, aligned to its unit box frame: ``(num_points, 3)`` float32.

    Points within ``radius`` of the box centre (the paper's grouping), or, with ``crop_scale``, only those also
    inside the box enlarged by that factor; resampled to ``num_points`` (without replacement when there are
    enough, else with). An empty group gives ``num_points`` copies of the box centre (the origin).
    """
    from model_core.geometry.sampling import MAX_SAMPLES

    pts = as_points(xyz, "xyz", min_points=0)
    num_points = check_count(num_points, "num_points", maximum=MAX_SAMPLES)
    radius = check_positive(radius, "radius")
    rng = as_rng(seed)
    c, _, _ = _box(box)
    near = pts[np.linalg.norm(pts - c, axis=1) <= radius]  # (not squared: radius**2 overflows for a huge radius)
    local = to_unit_box(near, box)
    if crop_scale is not None:
        local = local[(np.abs(local) <= 0.5 * check_positive(crop_scale, "crop_scale")).all(axis=1)]
    if len(local) == 0:
        return np.zeros((num_points, 3), dtype=np.float32)
    pick = rng.choice(len(local), num_points, replace=len(local) < num_points)
    return local[pick].astype(np.float32)


def grid_points(resolution: int = 32, extent: float = 0.55) -> np.ndarray:
    """(R^3, 3) float32 grid over [-extent, extent]^3 in C order (x slowest), for the decoder."""
    r = check_count(resolution, "resolution", minimum=2, maximum=MAX_RESOLUTION)
    extent = _extent(extent)
    axis = np.linspace(-extent, extent, r, dtype=np.float32)
    return np.stack(np.meshgrid(axis, axis, axis, indexing="ij"), axis=-1).reshape(-1, 3)


def mesh_from_grid(values: np.ndarray, box: np.ndarray | None = None, extent: float = 0.55) -> trimesh.Trimesh:
    """Marching cubes at level 0 of decoder values on :func:`grid_points` (negative inside), placed in ``box``.

    Args:
        values: (R^3,) or (R, R, R) finite decoder outputs tanh(f); box: (7,) or None to stay in the unit box frame.
    Returns:
        the mesh with outward normals (empty when the values do not cross 0).
    """
    from skimage.measure import marching_cubes

    extent = _extent(extent)
    if box is not None:
        _box(box)  # checked whether or not the values cross 0
    v = _values(values, "values")
    r = round(v.size ** (1 / 3))
    if r < 2 or r**3 != v.size:
        raise ValueError(f"values: expected R^3 grid values with R >= 2, got {v.size} values")
    v = v.reshape(r, r, r)
    if not (v.min() < 0.0 < v.max()):
        return trimesh.Trimesh(np.zeros((0, 3)), np.zeros((0, 3), dtype=np.int64))
    step = 2 * extent / (r - 1)
    verts, faces, _, _ = marching_cubes(v, level=0.0, spacing=(step, step, step), gradient_direction="descent")
    verts = verts - extent
    if box is not None:
        verts = from_unit_box(verts, box)
    return trimesh.Trimesh(verts, faces, process=False)


def box_mesh(box: np.ndarray) -> trimesh.Trimesh:
    """The box itself as a closed 12-triangle mesh in the scene frame (the 'box alone' baseline)."""
    unit = trimesh.creation.box(extents=(1.0, 1.0, 1.0))
    return trimesh.Trimesh(from_unit_box(unit.vertices, box), unit.faces, process=False)


def coarse_to_fine_values(
    fn: Callable[[np.ndarray], np.ndarray], resolution: int = 32, extent: float = 0.55, coarse: int | None = None,
    dilate: int = 1, grow: bool = False,
) -> tuple[np.ndarray, int]:
    """Decoder values on the :func:`grid_points` grid, evaluating the decoder densely only near the surface.

    ``fn`` maps (M, 3) float32 query points to (M,) values (negative inside). The field is first evaluated on a
    ``coarse`` grid (default ``(resolution + 1) // 2``) over the same cube; a fine point is evaluated exactly
    when the coarse cell holding it, or a neighbouring one, has corners of both signs; elsewhere it takes the
    trilinear interpolation of the coarse values (same sign as every coarse corner around it, which is all
    marching cubes needs there). Structures thinner than about two coarse cells with no coarse corner inside
    can be missed. ``dilate`` is how many coarse cells around the mixed ones are evaluated exactly too (the
    "neighbouring" cells above at 1; 0 = the mixed cells only, fewer queries, more missed structure).
    ``grow``: after that, wherever a fine cell with corners of both signs has a corner that was interpolated (the
    fine surface leaves the exact band), the coarse cells holding those corners are evaluated exactly too, until
    no such cell is left: the band follows the fine surface instead of a fixed margin around the coarse one.
    Returns (values (R^3,) in grid order, number of decoder queries made).
    """
    from scipy.ndimage import binary_dilation, map_coordinates

    if not callable(fn):
        raise ValueError(f"fn: expected a function of (M, 3) query points, got {type(fn).__name__}")
    r = check_count(resolution, "resolution", minimum=2, maximum=MAX_RESOLUTION)
    extent = _extent(extent)
    rc = (r + 1) // 2 if coarse is None else check_count(coarse, "coarse", minimum=2)

    def evaluate(queries: np.ndarray) -> np.ndarray:  # fn's values, checked: one finite number per query
        out = _values(fn(queries), "fn")
        if out.size != len(queries):
            raise ValueError(f"fn: expected {len(queries)} values (one per query point), got {out.size}")
        return out.reshape(-1)

    if rc >= r:
        return evaluate(grid_points(r, extent)), r**3
    vc = evaluate(grid_points(rc, extent)).reshape(rc, rc, rc)
    mixed = _mixed_cells(vc)  # (rc-1)^3 cells the surface crosses
    if check_count(dilate, "dilate", minimum=0):
        mixed = binary_dilation(mixed, iterations=dilate)  # and their neighbours
    pos = np.arange(r) * (rc - 1) / (r - 1)  # fine index -> coarse coordinate
    cell = np.minimum(pos.astype(np.int64), rc - 2)
    fine_cells = mixed[np.ix_(cell, cell, cell)]  # (r, r, r) fine points in a mixed (or neighbouring) cell
    coords = np.stack(np.meshgrid(pos, pos, pos, indexing="ij")).reshape(3, -1)
    values = map_coordinates(vc, coords, order=1).astype(np.float32)
    grid = grid_points(r, extent)
    done = np.zeros(r**3, dtype=bool)  # fine points evaluated exactly
    todo = fine_cells.reshape(-1)
    while todo.any():
        idx = np.flatnonzero(todo)
        values[idx] = evaluate(grid[idx])
        done[idx] = True
        if not grow:
            break
        fine_mixed = _mixed_cells(values.reshape(r, r, r))
        corners = np.zeros((r, r, r), dtype=bool)
        for dx, dy, dz in _CORNERS:
            corners[dx : r - 1 + dx, dy : r - 1 + dy, dz : r - 1 + dz] |= fine_mixed
        ii, jj, kk = np.unravel_index(np.flatnonzero(corners.reshape(-1) & ~done), (r, r, r))
        reached = np.zeros_like(mixed)
        reached[cell[ii], cell[jj], cell[kk]] = True  # coarse cells holding interpolated corners of the surface
        todo = reached[np.ix_(cell, cell, cell)].reshape(-1) & ~done
    return values, rc**3 + int(done.sum())


def _values(values: object, name: str) -> np.ndarray:
    """Decoder values as a finite float32 array (NaN or Inf from a decoder is refused, never meshed)."""
    try:
        v = np.asarray(values, dtype=np.float32)
    except (TypeError, ValueError) as err:
        raise ValueError(f"{name}: expected numeric decoder values, got {type(values).__name__}") from err
    if not np.isfinite(v).all():
        raise ValueError(f"{name}: expected finite decoder values, got {int((~np.isfinite(v)).sum())} NaN or Inf")
    return v


_CORNERS = [(dx, dy, dz) for dx in (0, 1) for dy in (0, 1) for dz in (0, 1)]


def _mixed_cells(v: np.ndarray) -> np.ndarray:
    """(R-1)^3 bool: the cells of an (R, R, R) grid of values whose 8 corners have both signs."""
    r = v.shape[0]
    neg = v < 0
    count = np.zeros((r - 1,) * 3, dtype=np.int8)  # corners inside per cell
    for dx, dy, dz in _CORNERS:
        count += neg[dx : r - 1 + dx, dy : r - 1 + dy, dz : r - 1 + dz]
    return (count > 0) & (count < 8)
