"""Quick-look renders of meshes and point clouds to a PNG grid (matplotlib, Agg backend).

Each item is drawn from several orthographic views by splatting dense surface samples into a z-buffer: meshes are
shaded by their face normals (two-sided Lambert), point clouds by depth. It is a check-your-data tool and the
docs gallery's renderer, not a photorealistic one; it needs no OpenGL.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import trimesh

from model_core.geometry.validation import as_points, check_count

__all__ = ["VIEWS", "view_rotation", "render_mesh_grid", "save_figure"]

# name -> (azimuth, elevation) of the viewer, degrees; azimuth 0 = looking from +x (the front), 90 = from +y.
VIEWS: dict[str, tuple[float, float]] = {
    "side": (-90.0, 0.0),
    "front_3q": (-40.0, 22.0),
    "rear_3q": (-140.0, 28.0),
    "front": (0.0, 0.0),
    "top": (-90.0, 89.0),
}


def save_figure(fig: Any, path: str | Path, dpi: int) -> Path:
    """Write a matplotlib figure to ``path`` (parent folders created), close it and return the path."""
    import matplotlib.pyplot as plt

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=dpi)
    plt.close(fig)
    return path


def view_rotation(azimuth_deg: float, elevation_deg: float) -> np.ndarray:
    """Rows = (right, up, towards the viewer) for a viewer at the given azimuth / elevation, z up. ``(3, 3)``"""
    az, el = np.radians(azimuth_deg), np.radians(elevation_deg)
    d = np.array([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)])
    right = np.cross(-d, [0.0, 0.0, 1.0])
    right /= np.linalg.norm(right)
    up = np.cross(right, -d)
    return np.stack([right, up, d])


def _samples(item: Any, n: int) -> tuple[np.ndarray, np.ndarray | None]:
    """Surface samples ``(N, 3)`` and their unit normals ``(N, 3)`` (None for point clouds)."""
    if isinstance(item, trimesh.Trimesh):
        pts, fid = trimesh.sample.sample_surface(item, n, seed=0)
        return np.asarray(pts), np.asarray(item.face_normals[fid])
    return as_points(item, "meshes[i]"), None


def _splat(
    pts: np.ndarray, normals: np.ndarray | None, rot: np.ndarray, center: np.ndarray, scale: float,
    shape: tuple[int, int],
) -> np.ndarray:
    """Z-buffer splat of points into an ``(H, W)`` image of shades in [0, 1] (NaN = background)."""
    hgt, wid = shape
    q = (pts - center) @ rot.T  # (N, 3): right, up, depth (larger = nearer)
    px = np.round(q[:, 0] * scale + wid / 2).astype(int)
    py = np.round(hgt / 2 - q[:, 1] * scale).astype(int)
    if normals is not None:
        nv = normals @ rot.T
        light = np.array([-0.4, 0.6, 0.7])
        light /= np.linalg.norm(light)
        nv *= np.where(nv[:, 2:3] < 0, -1.0, 1.0)  # two-sided
        shade = 0.2 + 0.8 * np.clip(nv @ light, 0.0, 1.0)
    else:
        d = q[:, 2]
        shade = 0.25 + 0.7 * (d - d.min()) / max(np.ptp(d), 1e-9)
    # 2x2 splats, far to near: the nearest sample is written last and wins (numpy applies repeated-index
    # assignments in order; not a documented guarantee, but stable across numpy versions in practice).
    px = np.concatenate([px, px + 1, px, px + 1])
    py = np.concatenate([py, py, py + 1, py + 1])
    depth, shade = np.tile(q[:, 2], 4), np.tile(shade, 4)
    ok = (px >= 0) & (px < wid) & (py >= 0) & (py < hgt)
    order = np.flatnonzero(ok)[np.argsort(depth[ok], kind="stable")]
    img = np.full(shape, np.nan)
    img[py[order], px[order]] = shade[order]
    return img


def render_mesh_grid(
    meshes: Sequence[Any],
    titles: Sequence[str] | None,
    path: str | Path,
    views: Sequence[str] = ("side", "front_3q", "rear_3q"),
    cols: int = 4,
    n_samples: int = 150_000,
    panel_px: tuple[int, int] = (150, 260),
) -> Path:
    """Render meshes (``trimesh.Trimesh``) or point clouds (``(N, 3)`` arrays) to a PNG grid; returns the path.

    Each item takes ``len(views)`` panels side by side (names from ``VIEWS``), ``cols`` items per row. All views
    of one item share its scale (equal axes); ``panel_px`` is (height, width) of one panel in pixels.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    if len(meshes) == 0:
        raise ValueError("meshes: expected at least one mesh or point cloud, got 0")
    if titles is not None and len(titles) != len(meshes):
        raise ValueError(f"titles: expected {len(meshes)} titles, got {len(titles)}")
    unknown = [v for v in views if v not in VIEWS]
    if unknown or not views:
        raise ValueError(f"views: expected names from {tuple(VIEWS)}, got {tuple(views)}")
    cols = check_count(cols, "cols")
    n_samples = check_count(n_samples, "n_samples")
    rows = -(-len(meshes) // cols)
    ph, pw = panel_px
    fig, axes = plt.subplots(
        rows, cols * len(views), figsize=(cols * len(views) * pw / 100, rows * (ph + 18) / 100), squeeze=False
    )
    for ax in axes.ravel():
        ax.axis("off")
    for i, item in enumerate(meshes):
        pts, normals = _samples(item, n_samples)
        center = (pts.min(axis=0) + pts.max(axis=0)) / 2
        radius = np.linalg.norm(pts - center, axis=1).max()
        scale = 0.95 * min(ph, pw) / 2 / radius * (pw / ph) ** 0.5
        scale = min(scale, 0.95 * pw / 2 / radius)
        for k, view in enumerate(views):
            ax = axes[i // cols, (i % cols) * len(views) + k]
            img = _splat(pts, normals, view_rotation(*VIEWS[view]), center, scale, (ph, pw))
            ax.imshow(np.ma.masked_invalid(img), cmap="gray", vmin=0.0, vmax=1.0, interpolation="nearest")
            ax.set_facecolor("white")
            if k == 0 and titles is not None:
                ax.set_title(str(titles[i]), fontsize=7, loc="left")
    fig.subplots_adjust(left=0.005, right=0.995, top=0.97, bottom=0.005, wspace=0.02, hspace=0.15)
    path = Path(path)
    fig.savefig(path, dpi=100, facecolor="white")
    plt.close(fig)
    return path
