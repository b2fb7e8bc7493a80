"""Synthetic scene dataset: procedural rooms (``synth.scenes``), scanned by the RGB-D sweep, one npz per scene.

Layout of a dataset folder (version `scenes-v1`):
    manifest.json               version, config, split sizes and seed bases, class counts, file list per split
    <split>/<seed>.npz          one scene, written by ``synth.scenes.save_scene_npz`` (compressed, no pickle):
        vert        (N, 6) float32   xyz (scene frame: z up, metres, floor at z = 0) + rgb 0-255
        boxes       (K, 8) float32   cx cy cz dx dy dz heading class_id (docs/conventions.md, "Scene frame")
        ins_label   (N,) int64       object index into ``boxes``, -1 for floor and walls
        sem_label   (N,) int64       class id 0-7 (``synth.furniture.CLASSES``), -1 for floor and walls
        room_size   (3,) float32     interior size Lx, Ly, H of the room

Point budget: an RGB-D sweep of 6 poses returns ~0.45 M points per room. When ``max_points`` is set (default
100 000) a scene keeps a uniform random subset of that many points, drawn without replacement by the scene's own
generator, so the subset is part of the deterministic output; every object keeps its share of the points in
expectation (roughly what a ScanNet mesh's vertices give VoteNet, which then samples 40k-50k per training step).
Scenes with fewer points are stored whole. ``max_points=None`` keeps every point.

Splits use disjoint seed ranges (train / val / test never share a room), fixed by ``SPLIT_SEED_BASE``; a scene's
file is named by its seed and is a pure function of (seed, config). Shapes: N points, K objects.
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from model_core.data.cars import write_manifest

if TYPE_CHECKING:
    from model_core.synth.scenes import ScanData

VERSION = "scenes-v1"
SPLIT_SEED_BASE = {"train": 0, "val": 5_000_000, "test": 9_000_000}
MAX_POSES = 128  # 128 RGB-D frames of 320 x 240 rays: ~10 M rays, the most synth.scanners casts at once


@dataclass(frozen=True)
class SceneDataConfig:
    max_points: int | None = 100_000  # random subset per scene; None keeps the whole sweep
    n_poses: int = 6  # RGB-D camera poses per room (synth.scanners.rgbd_room_sweep)

    def __post_init__(self) -> None:
        mp = self.max_points
        if mp is not None and (isinstance(mp, bool) or not isinstance(mp, int) or mp < 1):
            raise ValueError(f"max_points: expected an int >= 1 or None, got {mp!r}")
        if isinstance(self.n_poses, bool) or not isinstance(self.n_poses, int) or not 1 <= self.n_poses <= MAX_POSES:
            raise ValueError(f"n_poses: expected an int in [1, {MAX_POSES}], got {self.n_poses!r}")


def generate_scene(
    seed: int, cfg: SceneDataConfig = SceneDataConfig()  # noqa: B008 - frozen dataclass
) -> tuple[ScanData, np.ndarray]:
    """One scanned room from ``seed``: ``(ScanData, room_size (3,))``, subsampled to ``cfg.max_points``.

    ``seed``: an int >= 0; ``cfg``: a ``SceneDataConfig`` (``ValueError`` naming the argument otherwise)."""
    from model_core.geometry.validation import check_count
    from model_core.synth.scenes import ScanData, make_scene, scan_scene

    seed = check_count(seed, "seed", minimum=0)  # numpy's own error named nothing
    if not isinstance(cfg, SceneDataConfig):
        raise ValueError(f"cfg: expected a SceneDataConfig, got {type(cfg).__name__}")
    rng = np.random.default_rng([seed, 11])
    scene = make_scene(seed)
    scan = scan_scene(scene, rng, n_poses=cfg.n_poses)
    if cfg.max_points is not None and len(scan.vert) > cfg.max_points:
        keep = np.sort(rng.choice(len(scan.vert), cfg.max_points, replace=False))
        scan = ScanData(
            vert=scan.vert[keep], ins_label=scan.ins_label[keep], sem_label=scan.sem_label[keep], boxes=scan.boxes
        )
    return scan, np.asarray(scene.room_size, dtype=np.float32)


def _write_scene(args: tuple[Path, str, int, SceneDataConfig]) -> dict:
    """Generate and save one scene (in the worker, so only this small summary crosses processes)."""
    from model_core.synth.scenes import save_scene_npz

    out, split, seed, cfg = args
    scan, room_size = generate_scene(seed, cfg)
    name = f"{split}/{seed:07d}.npz"
    save_scene_npz(out / name, scan, room_size=room_size)
    return {
        "file": name,
        "seed": seed,
        "n_points": len(scan.vert),
        "classes": [int(c) for c in scan.boxes[:, 7]],
    }


def build_scenes(
    out: str | Path,
    counts: dict[str, int],
    workers: int = 1,
    cfg: SceneDataConfig = SceneDataConfig(),  # noqa: B008 - frozen dataclass
) -> Path:
    """Generate the dataset into `out` (a new or empty folder); `counts` maps split name -> number of scenes.
    Returns the manifest path. Every argument is checked before any work; the manifest is written last (atomically),
    so an interrupted build leaves a folder without one, which no reader takes for a dataset."""
    from tqdm import tqdm

    from model_core.synth.furniture import CLASSES
    from model_core.workers import worker_map

    out, counts = check_build_args(out, counts, workers, cfg)
    files: dict[str, list[str]] = {}
    scenes: dict[str, list[dict]] = {}
    class_counts: dict[str, dict[str, int]] = {}
    with worker_map(workers) as imap:
        for split, n in counts.items():
            (out / split).mkdir(parents=True, exist_ok=True)
            jobs = [(out, split, SPLIT_SEED_BASE[split] + i, cfg) for i in range(n)]
            rows = list(tqdm(imap(_write_scene, jobs), total=n, desc=f"{split} scenes"))
            files[split] = [r["file"] for r in rows]
            scenes[split] = [{k: r[k] for k in ("file", "seed", "n_points")} | {"n_objects": len(r["classes"])}
                             for r in rows]
            ids = np.array([c for r in rows for c in r["classes"]], dtype=np.int64)
            class_counts[split] = {c: int((ids == k).sum()) for k, c in enumerate(CLASSES)}
    manifest = {
        "version": VERSION,
        "config": asdict(cfg),
        "counts": counts,
        "seed_base": SPLIT_SEED_BASE,
        "classes": list(CLASSES),
        "class_counts": class_counts,
        "frame": "scene frame: z up, metres, floor at z = 0 (docs/conventions.md)",
        "keys": {"vert": "(N, 6) xyz rgb", "boxes": "(K, 8) cx cy cz dx dy dz heading class",
                 "ins_label": "(N,) -1 background", "sem_label": "(N,) -1 background", "room_size": "(3,)"},
        "files": files,
        "scenes": scenes,
    }
    return write_manifest(out, manifest)


def check_build_args(out: Any, counts: Any, workers: Any, cfg: Any) -> tuple[Path, dict[str, int]]:
    """``build_scenes``'s argument checks (``ValueError`` naming the argument), without building anything."""
    from model_core.data.cars import check_counts, check_out_folder
    from model_core.workers import check_workers

    counts = check_counts(counts, "scenes")
    check_workers(workers)
    if not isinstance(cfg, SceneDataConfig):
        raise ValueError(f"cfg: expected a SceneDataConfig, got {type(cfg).__name__}")
    return check_out_folder(out), counts


class SceneShards:
    """The scenes of one split, read lazily from disk: ``ds[i] -> (vert (N, 6), boxes (K, 8), ins (N,), sem (N,))``."""

    def __init__(self, root: str | Path, split: str = "train") -> None:
        self.root = Path(root)
        manifest_path = self.root / "manifest.json"
        if not manifest_path.exists():
            raise ValueError(
                f"root: no manifest.json in {self.root}; build it with `python -m model_core.data scenes`"
            )
        self.manifest = json.loads(manifest_path.read_text())
        if self.manifest.get("version") != VERSION:
            raise ValueError(f"root: expected a {VERSION} dataset, got version {self.manifest.get('version')!r}")
        if split not in self.manifest["files"]:
            raise ValueError(f"split: {split!r} is not in {self.root}; have {sorted(self.manifest['files'])}")
        self.split = split
        self.files = list(self.manifest["files"][split])
        self.seeds = np.array([s["seed"] for s in self.manifest["scenes"][split]], dtype=np.int64)

    def __len__(self) -> int:
        return len(self.files)

    def __getitem__(self, i: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        from model_core.synth.scenes import load_scene_npz

        if isinstance(i, bool) or not isinstance(i, int | np.integer) or not -len(self) <= i < len(self):
            raise IndexError(f"i: expected an index in [0, {len(self)}), got {i!r}")
        scan = load_scene_npz(self.root / self.files[int(i)])
        return scan.vert, scan.boxes, scan.ins_label, scan.sem_label

    def room_size(self, i: int) -> np.ndarray:
        """(3,) interior size Lx, Ly, H of scene ``i``."""
        with np.load(self.root / self.files[int(i)], allow_pickle=False) as z:
            return z["room_size"]
