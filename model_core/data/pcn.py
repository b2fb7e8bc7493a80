"""Real cars in PCN's KITTI layout: ``<root>/cars/<id>.pcd`` (the points inside the box, sensor frame, metres)
and ``<root>/bboxes/<id>.txt`` (8 x 3 box corners in PCN's corner order, see docs/conventions.md), with an
optional ``<root>/index.json`` describing every car (``real-data/kitti/cars`` and ``real-data/nuscenes``).
"""

from __future__ import annotations

import json
import os
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np

from model_core.data.cloud import Source, read_source
from model_core.data.pcd import read_pcd


def read_pcn_corners(path_or_bytes: Source, *, name: str | None = None) -> np.ndarray:
    """Read a PCN ``bboxes/<id>.txt``: (8, 3) float64 corners, corners 0-3 the bottom face."""
    data, label = read_source(path_or_bytes, name)
    try:
        rows = [
            [float(v) for v in line.split()] for line in data.decode("utf-8").splitlines() if line.strip()
        ]
    except (UnicodeDecodeError, ValueError) as err:
        raise ValueError(f"{label}: malformed box corners: {err}") from err
    if len(rows) != 8 or any(len(r) != 3 for r in rows):
        raise ValueError(f"{label}: expected 8 lines of 3 corner coordinates, got {[len(r) for r in rows]}")
    corners = np.array(rows, dtype=np.float64)  # (8, 3)
    if not np.isfinite(corners).all():
        raise ValueError(f"{label}: box corners are not finite")
    return corners


def read_pcn_car(pcd_path: Source, bbox_path: Source) -> tuple[np.ndarray, np.ndarray]:
    """One PCN car: (points (N, 3) float32 from ``cars/<id>.pcd``, corners (8, 3) float64 from
    ``bboxes/<id>.txt``). Non-finite points raise ValueError."""
    points = read_pcd(pcd_path, nonfinite="raise").points
    return points, read_pcn_corners(bbox_path)


def iter_pcn_cars(root: str | os.PathLike[str]) -> Iterator[tuple[str, np.ndarray, np.ndarray]]:
    """Yield (id, points (N, 3) float32, corners (8, 3) float64) for every ``<root>/cars/*.pcd``,
    sorted by id.

    Raises ValueError when a car has no ``bboxes/<id>.txt``.
    """
    root = Path(root)
    cars = root / "cars"
    if not cars.is_dir():
        raise ValueError(f"root: expected a PCN layout with a cars/ folder, {cars} does not exist")
    for pcd in sorted(cars.glob("*.pcd")):
        bbox = root / "bboxes" / f"{pcd.stem}.txt"
        if not bbox.is_file():
            raise ValueError(f"{pcd}: no matching box file {bbox}")
        points, corners = read_pcn_car(pcd, bbox)
        yield pcd.stem, points, corners


def read_index(root: str | os.PathLike[str]) -> dict[str, Any]:
    """Read ``<root>/index.json`` of a real-data car folder.

    Returns the parsed JSON: a ``cars`` list of dicts with at least ``id`` and ``n_points`` (KITTI entries
    also have ``frame``, ``label_index``, ``range_m``, ``occluded``, ``truncated``, ``hwl``; nuScenes ones
    ``lwh``), plus KITTI's ``frames`` or nuScenes' ``sample_token`` / ``z_convention``.
    """
    path = Path(root) / "index.json"
    try:
        index = json.loads(path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as err:
        raise ValueError(f"{path}: not valid JSON: {err}") from err
    cars = index.get("cars") if isinstance(index, dict) else None
    if not isinstance(cars, list) or not all(
        isinstance(c, dict) and {"id", "n_points"} <= c.keys() for c in cars
    ):
        raise ValueError(
            f"{path}: expected an object with a 'cars' list of {{'id', 'n_points', ...}} entries"
        )
    return index
