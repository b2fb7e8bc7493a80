"""Matplotlib (Agg) pictures for checking synthetic furniture and scenes by eye.

``plot_mesh_gallery`` draws shaded meshes in a grid; ``plot_scan`` draws a scanned room from the top (points
in their colours, boxes with a heading tick) and in 3D. Import cost stays out of the synthesis modules:
matplotlib is imported inside the functions.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np
import trimesh

__all__ = ["plot_mesh_gallery", "plot_scan", "box_corners_bev"]

_LIGHT = np.array([0.4, 0.3, 0.85]) / np.linalg.norm([0.4, 0.3, 0.85])


def box_corners_bev(center: Sequence[float], size: Sequence[float], heading: float) -> np.ndarray:
    """(4, 2) counter-clockwise BEV corners of a box (centre, size = (forward, left, up), heading about +z)."""
    c, s = np.cos(heading), np.sin(heading)
    dx, dy = size[0] / 2, size[1] / 2
    local = np.array([[dx, dy], [-dx, dy], [-dx, -dy], [dx, -dy]])
    return local @ np.array([[c, s], [-s, c]]) + np.asarray(center)[:2]


def _draw_mesh(ax, mesh: trimesh.Trimesh, elev: float, azim: float, color=(0.75, 0.7, 0.6)) -> None:
    """Shaded faces, back faces culled and long triangles split (matplotlib sorts faces by depth only)."""
    from mpl_toolkits.mplot3d.art3d import Poly3DCollection

    e, a = np.radians(elev), np.radians(azim)
    eye = np.array([np.cos(e) * np.cos(a), np.cos(e) * np.sin(a), np.sin(e)])
    v, f = trimesh.remesh.subdivide_to_size(mesh.vertices, mesh.faces, max_edge=mesh.extents.max() / 6, max_iter=12)
    tri = v[f]  # (M, 3, 3)
    normals = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    normals /= np.maximum(np.linalg.norm(normals, axis=1, keepdims=True), 1e-12)
    front = normals @ eye > 0
    shade = 0.35 + 0.65 * np.clip(normals[front] @ _LIGHT, 0.0, 1.0)
    fc = np.clip(np.asarray(color)[None, :] * shade[:, None], 0, 1)
    ax.add_collection3d(Poly3DCollection(tri[front], facecolors=fc, edgecolors=fc, linewidths=0.3))
    lo, hi = mesh.bounds
    ctr, r = (lo + hi) / 2, (hi - lo).max() / 2
    ax.set_xlim(ctr[0] - r, ctr[0] + r)
    ax.set_ylim(ctr[1] - r, ctr[1] + r)
    ax.set_zlim(ctr[2] - r, ctr[2] + r)
    ax.set_box_aspect((1, 1, 1))


def plot_mesh_gallery(
    meshes: Sequence[trimesh.Trimesh],
    titles: Sequence[str],
    path: str | Path,
    ncols: int = 6,
    elev: float = 22.0,
    azim: float = 35.0,
) -> Path:
    """Save shaded views of ``meshes`` in a grid with ``ncols`` columns; returns the PNG path.

    The default azimuth looks from the front-left (+x, +y), so a piece's front (+x) faces the viewer.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    if len(meshes) != len(titles):
        raise ValueError(f"titles: expected {len(meshes)} titles, got {len(titles)}")
    nrows = max(1, int(np.ceil(len(meshes) / ncols)))
    fig = plt.figure(figsize=(3.0 * ncols, 3.0 * nrows))
    for i, (mesh, title) in enumerate(zip(meshes, titles, strict=True)):
        ax = fig.add_subplot(nrows, ncols, i + 1, projection="3d")
        _draw_mesh(ax, mesh, elev, azim)
        ax.view_init(elev=elev, azim=azim)
        ax.set_title(title, fontsize=8)
        ax.set_xticks([])
        ax.set_yticks([])
        ax.set_zticks([])
    fig.tight_layout()
    path = Path(path)
    fig.savefig(path, dpi=80)
    plt.close(fig)
    return path


def plot_scan(
    vert: np.ndarray,
    boxes: np.ndarray,
    path: str | Path,
    class_names: Sequence[str] | None = None,
    ins_label: np.ndarray | None = None,
    max_points: int = 60000,
    seed: int = 0,
) -> Path:
    """Save a top view and a 3D view of a scanned room.

    vert: (N, 6) xyz + rgb (0-255); boxes: (K, 8) cx cy cz dx dy dz heading class_id; ins_label: (N,) optional,
    -1 = background (drawn small and faint so the objects stand out).
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rng = np.random.default_rng(seed)
    idx = rng.permutation(len(vert))[:max_points]
    pts, rgb = vert[idx, :3], np.clip(vert[idx, 3:6] / 255.0, 0, 1)
    fg = np.ones(len(idx), bool) if ins_label is None else np.asarray(ins_label)[idx] >= 0
    size = np.where(fg, 1.5, 0.2)
    fig = plt.figure(figsize=(16, 8))
    ax = fig.add_subplot(1, 2, 1)
    order = np.lexsort((pts[:, 2], fg))  # objects last, high points last, like a top-down camera
    ax.scatter(pts[order, 0], pts[order, 1], c=rgb[order], s=size[order], linewidths=0)
    for b in boxes:
        poly = box_corners_bev(b[:3], b[3:6], b[6])
        ax.plot(*np.vstack([poly, poly[:1]]).T, "r-", lw=1)
        tip = b[:2] + 0.5 * b[3] * np.array([np.cos(b[6]), np.sin(b[6])])
        ax.plot([b[0], tip[0]], [b[1], tip[1]], "b-", lw=1)
        name = class_names[int(b[7])] if class_names is not None else str(int(b[7]))
        ax.text(b[0], b[1], name, fontsize=7, color="k")
    ax.set_aspect("equal")
    ax.set_title("top view: boxes (red), heading = forward (blue)")
    ax3 = fig.add_subplot(1, 2, 2, projection="3d")
    ax3.scatter(pts[:, 0], pts[:, 1], pts[:, 2], c=rgb, s=size * 0.5, linewidths=0)
    for b in boxes:
        poly = box_corners_bev(b[:3], b[3:6], b[6])
        z0, z1 = b[2] - b[5] / 2, b[2] + b[5] / 2
        for z in (z0, z1):
            ax3.plot(*np.vstack([poly, poly[:1]]).T, zs=z, color="r", lw=0.8)
        for p in poly:
            ax3.plot([p[0], p[0]], [p[1], p[1]], [z0, z1], color="r", lw=0.8)
    lo, hi = pts.min(0), pts.max(0)
    ax3.set_box_aspect(tuple(np.maximum(hi - lo, 1e-3)))
    ax3.view_init(elev=35, azim=-60)
    ax3.set_title("3D view")
    fig.tight_layout()
    path = Path(path)
    fig.savefig(path, dpi=90)
    plt.close(fig)
    return path
