"""Matplotlib (Agg) pictures of reconstructed scenes, for checking them by eye.

``plot_reconstruction`` draws a scan from the top with the detected boxes coloured by class (ground-truth boxes
dashed) and, beside it, the reconstructed meshes in 3D; the real-scan evaluation (``model_core.evaluate.scene_real``)
saves these. ``box_corners_bev`` gives a box's four corners seen from above. Import cost stays out of the callers:
matplotlib is imported inside the function.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np
import trimesh

from model_core.synth.render import save_figure

__all__ = ["plot_reconstruction", "box_corners_bev", "CLASS_COLOURS"]

_LIGHT = np.array([0.4, 0.3, 0.85]) / np.linalg.norm([0.4, 0.3, 0.85])


def box_corners_bev(center: Sequence[float], size: Sequence[float], heading: float) -> np.ndarray:
    """(4, 2) counter-clockwise BEV corners of a box (centre, size = (forward, left, up), heading about +z)."""
    c, s = np.cos(heading), np.sin(heading)
    dx, dy = size[0] / 2, size[1] / 2
    local = np.array([[dx, dy], [-dx, dy], [-dx, -dy], [dx, -dy]])
    return local @ np.array([[c, s], [-s, c]]) + np.asarray(center)[:2]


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
