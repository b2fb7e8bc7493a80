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

from model_core.synth.render import save_figure

__all__ = ["plot_mesh_gallery", "plot_scan", "plot_reconstruction", "box_corners_bev", "CLASS_COLOURS"]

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
    return save_figure(fig, path, 80)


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
    return save_figure(fig, path, 90)


CLASS_COLOURS = ((0.85, 0.37, 0.01), (0.12, 0.47, 0.71), (0.55, 0.34, 0.29), (0.17, 0.63, 0.17),
                 (0.58, 0.40, 0.74), (0.89, 0.47, 0.76), (0.09, 0.75, 0.81), (0.74, 0.74, 0.13))


def plot_reconstruction(
    xyz: np.ndarray,
    objects: Sequence[tuple[np.ndarray, int, trimesh.Trimesh | None]],
    path: str | Path,
    class_names: Sequence[str],
    gt_boxes: np.ndarray | None = None,
    title: str = "",
    max_points: int = 40000,
    seed: int = 0,
) -> Path:
    """Top view (scan in grey, predicted boxes coloured by class, GT boxes dashed black) and a 3D view of the
    predicted meshes coloured by class over a faint scan.

    objects: (box (7,), class id, mesh or None) per detection; gt_boxes: (K, 7 or 8) or None.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.lines import Line2D
    from mpl_toolkits.mplot3d.art3d import Poly3DCollection

    pts = np.asarray(xyz)[np.random.default_rng(seed).permutation(len(xyz))[:max_points], :3]
    fig = plt.figure(figsize=(16, 7.5))
    ax = fig.add_subplot(1, 2, 1)
    order = np.argsort(pts[:, 2])
    z = pts[order, 2]
    shade = 0.75 - 0.5 * (z - z.min()) / max(float(np.ptp(z)), 1e-6)  # higher = darker, as seen from above
    ax.scatter(pts[order, 0], pts[order, 1], c=np.repeat(shade[:, None], 3, axis=1), s=0.6, linewidths=0)
    for b in [] if gt_boxes is None else gt_boxes:
        poly = box_corners_bev(b[:3], b[3:6], b[6])
        ax.plot(*np.vstack([poly, poly[:1]]).T, "k--", lw=1.2)
    for box, label, _ in objects:
        colour = CLASS_COLOURS[label % len(CLASS_COLOURS)]
        poly = box_corners_bev(box[:3], box[3:6], box[6])
        ax.plot(*np.vstack([poly, poly[:1]]).T, "-", color=colour, lw=1.6)
        tip = box[:2] + 0.5 * box[3] * np.array([np.cos(box[6]), np.sin(box[6])])
        ax.plot([box[0], tip[0]], [box[1], tip[1]], "-", color=colour, lw=1.0)
    handles = [Line2D([], [], color=CLASS_COLOURS[k], lw=2, label=c) for k, c in enumerate(class_names)]
    handles.append(Line2D([], [], color="k", ls="--", label="ground truth"))
    ax.legend(handles=handles, fontsize=7, loc="upper right")
    ax.set_aspect("equal")
    ax.set_title(f"{title} top view: detections (colour = class), GT (dashed)".strip(), fontsize=9)
    ax3 = fig.add_subplot(1, 2, 2, projection="3d")
    thin = pts[:: max(1, len(pts) // 8000)]
    ax3.scatter(thin[:, 0], thin[:, 1], thin[:, 2], c="0.6", s=0.2, linewidths=0, alpha=0.4)
    for _, label, mesh in objects:
        if mesh is None or len(mesh.faces) == 0:
            continue
        tri = mesh.vertices[mesh.faces]
        normals = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
        normals /= np.maximum(np.linalg.norm(normals, axis=1, keepdims=True), 1e-12)
        shade = 0.35 + 0.65 * np.clip(normals @ _LIGHT, 0.0, 1.0)
        fc = np.clip(np.asarray(CLASS_COLOURS[label % len(CLASS_COLOURS)])[None] * shade[:, None], 0, 1)
        ax3.add_collection3d(Poly3DCollection(tri, facecolors=fc, edgecolors=fc, linewidths=0.1))
    lo, hi = pts.min(0), pts.max(0)
    ax3.set_xlim(lo[0], hi[0])
    ax3.set_ylim(lo[1], hi[1])
    ax3.set_zlim(lo[2], hi[2])
    ax3.set_box_aspect(tuple(np.maximum(hi - lo, 1e-3)))
    ax3.view_init(elev=40, azim=-60)
    ax3.set_title("meshes from the shape prior, in their boxes", fontsize=9)
    fig.tight_layout()
    return save_figure(fig, path, 80)
