"""ScanNet scenes: VoteNet's ``scannet_train_detection_data`` ``.npy`` files and the Scan2CAD-derived oriented
ground-truth boxes of ``real-data/scannet/scene0470_00`` (z up, metres).

The raw ScanNet meshes (``*_vh_clean_2.ply``) are read with ``model_core.data.ply.read_ply_mesh``.
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import NamedTuple

import numpy as np


class ScannetScene(NamedTuple):
    """A VoteNet ScanNet scene.

    vert: (N, 6) float32 x y z r g b (rgb 0-255, axis-aligned frame); bbox: (K, 7) float64 cx cy cz dx dy dz
    nyu40id (axis-aligned boxes); ins_label: (N,) int64 instance id per point (0 = none); sem_label: (N,)
    int64 NYU40 id.
    """

    vert: np.ndarray
    bbox: np.ndarray
    ins_label: np.ndarray
    sem_label: np.ndarray


class SceneBox(NamedTuple):
    """An oriented box of a scene: centre (3,), size (3,) = (forward, left, up), heading about +z (radians),
    with its class name; ``cad_to_scan`` (4, 4) maps the aligned ShapeNet model into the scan
    (None if absent)."""

    class_name: str
    center: np.ndarray
    size: np.ndarray
    heading: float
    cad_to_scan: np.ndarray | None
    n_scan_points_inside: int | None


def _load_npy(path: Path) -> np.ndarray:
    try:
        return np.load(path, allow_pickle=False)
    except FileNotFoundError:
        raise
    except (ValueError, OSError, EOFError) as err:
        raise ValueError(f"{path}: not a readable .npy array: {err}") from err


def read_votenet_scene(prefix: str | os.PathLike[str]) -> ScannetScene:
    """Read ``<prefix>_vert.npy``, ``_bbox.npy``, ``_ins_label.npy`` and ``_sem_label.npy``.

    prefix: e.g. ``.../scene0000_00/scene0000_00``; a scene folder (``.../scene0000_00``) also works.
    Raises ValueError naming the file when shapes disagree or values are not finite.
    """
    prefix = Path(prefix)
    if prefix.is_dir():
        prefix = prefix / prefix.name
    paths = {
        key: prefix.with_name(f"{prefix.name}_{key}.npy")
        for key in ("vert", "bbox", "ins_label", "sem_label")
    }
    arrays = {key: _load_npy(path) for key, path in paths.items()}
    vert, bbox = arrays["vert"], arrays["bbox"]
    if vert.ndim != 2 or vert.shape[1] != 6 or vert.shape[0] < 1:
        raise ValueError(f"{paths['vert']}: expected an (N, 6) array with N >= 1, got shape {vert.shape}")
    if bbox.ndim != 2 or bbox.shape[1] != 7:
        raise ValueError(f"{paths['bbox']}: expected a (K, 7) array, got shape {bbox.shape}")
    for key, array in (("vert", vert), ("bbox", bbox)):
        if not np.isfinite(array).all():
            raise ValueError(f"{paths[key]}: contains NaN or inf")
    n = vert.shape[0]
    labels = {}
    for key in ("ins_label", "sem_label"):
        array = arrays[key]
        if array.shape != (n,) or array.dtype.kind not in "iu":
            raise ValueError(f"{paths[key]}: expected ({n},) integer labels, got {array.dtype} {array.shape}")
        labels[key] = array.astype(np.int64)
    return ScannetScene(
        vert.astype(np.float32), bbox.astype(np.float64), labels["ins_label"], labels["sem_label"]
    )


def read_scan2cad_boxes(path: str | os.PathLike[str]) -> list[SceneBox]:
    """Read ``gt_boxes_<scene>_derived.json``: its ``boxes`` list, each with ``class`` and
    ``box3d_center_size_heading`` = [cx, cy, cz, size_forward, size_left, size_up, heading]."""
    path = Path(path)
    try:
        document = json.loads(path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as err:
        raise ValueError(f"{path}: not valid JSON: {err}") from err
    entries = document.get("boxes") if isinstance(document, dict) else None
    if not isinstance(entries, list):
        raise ValueError(f"{path}: expected an object with a 'boxes' list")
    boxes = []
    for i, entry in enumerate(entries):
        try:
            values = np.asarray(entry["box3d_center_size_heading"], dtype=np.float64)
            class_name = str(entry["class"])
            matrix = entry.get("cad_to_scan_4x4")
            cad_to_scan = None if matrix is None else np.asarray(matrix, dtype=np.float64)
        except (KeyError, TypeError, ValueError) as err:
            raise ValueError(f"{path}: box {i}: missing or malformed field: {err}") from err
        if values.shape != (7,) or not np.isfinite(values).all() or (values[3:6] <= 0).any():
            raise ValueError(
                f"{path}: box {i}: expected 7 finite values with positive sizes, got {values.tolist()}"
            )
        if cad_to_scan is not None and cad_to_scan.shape != (4, 4):
            raise ValueError(f"{path}: box {i}: cad_to_scan_4x4 must be 4 x 4, got {cad_to_scan.shape}")
        inside = entry.get("n_scan_points_inside")
        boxes.append(
            SceneBox(
                class_name,
                values[:3],
                values[3:6],
                float(values[6]),
                cad_to_scan,
                None if inside is None else int(inside),
            )
        )
    return boxes
