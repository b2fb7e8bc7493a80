"""Synthetic car dataset: procedural vehicles, scanned by the simulated LiDAR and depth camera, in shards.

Layout of a dataset folder (version `cars-v1`):
    manifest.json               version, generator settings, split sizes and seed bases, shard list
    <split>-<k>.npz             one shard (no pickle):
        gt          (C, 16384, 3) float32   ground truth on the outer surface, canonical frame of the true box
        size        (C, 3) float32          box size l, w, h in metres
        area        (C,) float32            surface area in canonical units (for the uniformity metric)
        car_seed    (C,) int64              generator seed (the mesh can be rebuilt from it)
        body_type   (C,) <U16               body type name
        partial_xyz (T, 3) float32          all partial scans, concatenated, canonical frame of the true box
        partial_ptr (Q + 1,) int64          partial q is partial_xyz[ptr[q]:ptr[q + 1]]
        partial_car (Q,) int64              index (within the shard) of the car each partial belongs to
        partial_src (Q,) int8               0 = LiDAR (HDL-64E), 1 = depth camera
        partial_range (Q,) float32          horizontal sensor-to-box-centre distance, m (LiDAR; 0 for depth)

Splits use disjoint seed ranges (train / val / test never share a car), fixed by `SPLIT_SEED_BASE`.
Shapes: C cars, Q partials, T partial points in total.
"""

from __future__ import annotations

import json
import math
import os
from collections.abc import Iterator
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np

from model_core.cli import check_writable_folder

VERSION = "cars-v1"
SPLIT_SEED_BASE = {"train": 0, "val": 5_000_000, "test": 9_000_000}
MAX_PER_SPLIT = 4_000_000  # the smallest gap between two seed bases: splits never share a seed
GT_POINTS = 16384


def check_counts(counts: Any, what: str = "cars") -> dict[str, int]:
    """``counts`` (split name -> number of examples) checked: known splits, ints in ``[0, MAX_PER_SPLIT]`` (so the
    seed ranges of the splits stay disjoint). Returns a plain ``dict[str, int]`` in the same order."""
    if not isinstance(counts, dict):
        raise ValueError(f"counts: expected a dict split -> number of {what}, got {type(counts).__name__}")
    out: dict[str, int] = {}
    for split, n in counts.items():
        if split not in SPLIT_SEED_BASE:
            raise ValueError(f"counts: unknown split {split!r}; expected some of {sorted(SPLIT_SEED_BASE)}")
        if isinstance(n, bool) or not isinstance(n, int | np.integer) or n < 0:
            raise ValueError(f"counts[{split!r}]: expected an int >= 0 {what}, got {n!r}")
        if n > MAX_PER_SPLIT:
            raise ValueError(
                f"counts[{split!r}]: expected at most {MAX_PER_SPLIT} {what} (beyond it the split's seeds would "
                f"run into the next split's), got {n}"
            )
        out[split] = int(n)
    return out


def check_out_folder(out: Any) -> Path:
    """The dataset folder ``out`` as a Path, raising ``ValueError`` unless it is new or an empty folder: a build
    never mixes its files with another dataset's, overwrites one, or leaves an old manifest that would make an
    unfinished build look complete."""
    if not isinstance(out, str | os.PathLike) or not str(out):
        raise ValueError(f"out: expected a folder path, got {out!r}")
    path = Path(out)
    if path.exists() and not path.is_dir():
        raise ValueError(f"out: {path} exists and is not a folder; expected a new or empty folder")
    if path.is_dir():
        held = sorted(p.name for p in path.iterdir())
        if held:
            what = "a dataset (manifest.json)" if "manifest.json" in held else "an unfinished build or other files"
            shown = ", ".join(held[:5]) + (", ..." if len(held) > 5 else "")
            raise ValueError(
                f"out: {path} already holds {what}: {shown}; expected a new or empty folder (remove it or choose "
                "another --out)"
            )
    return check_writable_folder(path, "out")


def write_manifest(out: Path, manifest: dict) -> Path:
    """Write ``out/manifest.json`` atomically (a temporary file, then a rename): it appears only whole, and last."""
    path = out / "manifest.json"
    tmp = out / "manifest.json.tmp"
    tmp.write_text(json.dumps(manifest, indent=2))
    os.replace(tmp, path)
    return path


def _check_int(value: Any, name: str, minimum: int) -> None:
    if isinstance(value, bool) or not isinstance(value, int) or value < minimum:
        raise ValueError(f"{name}: expected an int >= {minimum}, got {value!r}")


@dataclass(frozen=True)
class CarDataConfig:
    lidar_scans: int = 4  # LiDAR placements per car
    depth_views: int = 8  # depth-camera views per car (PCN's ShapeNet protocol)
    range_min: float = 5.0
    range_max: float = 45.0
    shard_size: int = 200

    def __post_init__(self) -> None:
        _check_int(self.lidar_scans, "lidar_scans", 0)
        _check_int(self.depth_views, "depth_views", 0)
        if self.lidar_scans + self.depth_views < 1:
            raise ValueError("lidar_scans, depth_views: expected at least one partial per car, got 0 and 0")
        for name in ("range_min", "range_max"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(v) or v <= 0:
                raise ValueError(f"{name}: expected a positive number (metres), got {v!r}")
        if self.range_max <= self.range_min:
            raise ValueError(f"range_max: expected a number > range_min = {self.range_min}, got {self.range_max}")
        _check_int(self.shard_size, "shard_size", 1)


def generate_car(seed: int, cfg: CarDataConfig) -> dict:
    """One car: mesh from `seed`, ground truth and partial scans, all in the canonical frame of its box.

    ``seed``: an int >= 0; ``cfg``: a ``CarDataConfig`` (``ValueError`` naming the argument otherwise)."""
    from model_core.geometry.boxes import Box3D
    from model_core.geometry.frames import to_canonical
    from model_core.geometry.validation import check_count
    from model_core.synth.scanners import depth_camera_views, random_vehicle_placement, scan_vehicle_lidar
    from model_core.synth.vehicles import make_vehicle, vehicle_ground_truth

    seed = check_count(seed, "seed", minimum=0)  # numpy's own errors named nothing (or were a TypeError)
    if not isinstance(cfg, CarDataConfig):
        raise ValueError(f"cfg: expected a CarDataConfig, got {type(cfg).__name__}")
    rng = np.random.default_rng([seed, 1])
    mesh, params = make_vehicle(seed)
    size = np.asarray(mesh.extents, dtype=np.float64)
    own_box = Box3D(center=np.zeros(3), size=size, yaw=0.0)
    gt = to_canonical(vehicle_ground_truth(mesh, GT_POINTS, seed=seed), own_box).astype(np.float32)
    partials, sources, ranges = [], [], []
    for _ in range(cfg.lidar_scans):
        box = random_vehicle_placement(size, rng, range_min=cfg.range_min, range_max=cfg.range_max)
        scan = scan_vehicle_lidar(mesh, box, rng=rng)
        if len(scan.points) == 0:
            continue
        partials.append(to_canonical(scan.points, box).astype(np.float32))
        sources.append(0)
        ranges.append(float(np.linalg.norm(box.center[:2])))
    views = depth_camera_views(mesh, n_views=cfg.depth_views, rng=rng) if cfg.depth_views else []
    for view in views:
        if len(view) == 0:
            continue
        partials.append(to_canonical(view, own_box).astype(np.float32))
        sources.append(1)
        ranges.append(0.0)
    return {
        "gt": gt,
        "size": size.astype(np.float32),
        "area": np.float32(mesh.area / size[0] ** 2),
        "car_seed": seed,
        "body_type": params.body_type,
        "partials": partials,
        "src": sources,
        "range": ranges,
    }


def _write_shard(path: Path, cars: list[dict]) -> None:
    partials = [p for car in cars for p in car["partials"]]
    lengths = np.array([len(p) for p in partials], dtype=np.int64)
    np.savez(  # uncompressed: zlib on 40 MB of float32 per shard costs more than the generation
        path,
        gt=np.stack([c["gt"] for c in cars]),
        size=np.stack([c["size"] for c in cars]),
        area=np.array([c["area"] for c in cars], dtype=np.float32),
        car_seed=np.array([c["car_seed"] for c in cars], dtype=np.int64),
        body_type=np.array([c["body_type"] for c in cars], dtype="<U16"),
        partial_xyz=(np.concatenate(partials) if partials else np.zeros((0, 3))).astype(np.float32),
        partial_ptr=np.concatenate([[0], np.cumsum(lengths)]).astype(np.int64),
        partial_car=np.array([i for i, c in enumerate(cars) for _ in c["partials"]], dtype=np.int64),
        partial_src=np.array([s for c in cars for s in c["src"]], dtype=np.int8),
        partial_range=np.array([r for c in cars for r in c["range"]], dtype=np.float32),
    )


def build_cars(
    out: str | Path, counts: dict[str, int], cfg: CarDataConfig = CarDataConfig(), workers: int = 1
) -> Path:
    """Generate the dataset into `out` (a new or empty folder); `counts` maps split name -> number of cars.
    Returns the manifest path. Every argument is checked before any work; the manifest is written last (atomically),
    so an interrupted build leaves a folder without one, which no reader takes for a dataset."""
    from tqdm import tqdm

    from model_core.workers import worker_map

    out, counts = check_build_args(out, counts, cfg, workers)
    out.mkdir(parents=True, exist_ok=True)
    shards: dict[str, list[str]] = {}
    with worker_map(workers) as imap:
        for split, n in counts.items():
            seeds = [SPLIT_SEED_BASE[split] + i for i in range(n)]
            shards[split] = []
            for k, start in enumerate(range(0, n, cfg.shard_size)):
                chunk = seeds[start : start + cfg.shard_size]
                name = f"{split}-{k:03d}.npz"
                cars = list(
                    tqdm(
                        imap(_generate_star, [(s, cfg) for s in chunk]),
                        total=len(chunk),
                        desc=f"{split} shard {k}",
                    )
                )
                _write_shard(out / name, cars)
                shards[split].append(name)
    manifest = {
        "version": VERSION,
        "config": asdict(cfg),
        "counts": counts,
        "seed_base": SPLIT_SEED_BASE,
        "gt_points": GT_POINTS,
        "frame": "canonical (docs/conventions.md)",
        "shards": shards,
    }
    return write_manifest(out, manifest)


def check_build_args(out: Any, counts: Any, cfg: Any, workers: Any) -> tuple[Path, dict[str, int]]:
    """``build_cars``'s argument checks (``ValueError`` naming the argument), without building anything."""
    from model_core.workers import check_workers

    counts = check_counts(counts, "cars")
    if not isinstance(cfg, CarDataConfig):
        raise ValueError(f"cfg: expected a CarDataConfig, got {type(cfg).__name__}")
    check_workers(workers)
    return check_out_folder(out), counts


def _generate_star(args: tuple[int, CarDataConfig]) -> dict:
    return generate_car(*args)


class CarShards:
    """All shards of one split in memory, with a sampler for training (inputs from 1 point upward)."""

    def __init__(self, root: str | Path, split: str = "train") -> None:
        root = Path(root)
        manifest_path = root / "manifest.json"
        if not manifest_path.exists():
            raise ValueError(
                f"root: no manifest.json in {root}; build it with `python -m model_core.data cars`"
            )
        self.manifest = json.loads(manifest_path.read_text())
        names = self.manifest["shards"].get(split)
        if not names:
            raise ValueError(
                f"split: {split!r} has no shards in {root}; have {sorted(self.manifest['shards'])}"
            )
        parts = [dict(np.load(root / n, allow_pickle=False)) for n in names]
        offsets = np.cumsum([0] + [len(p["gt"]) for p in parts[:-1]])
        self.gt = np.concatenate([p["gt"] for p in parts])
        self.size = np.concatenate([p["size"] for p in parts])
        self.area = np.concatenate([p["area"] for p in parts])
        self.car_seed = np.concatenate([p["car_seed"] for p in parts])
        self.body_type = np.concatenate([p["body_type"] for p in parts])
        self.partials: list[np.ndarray] = []
        car, src, rng_m = [], [], []
        for off, p in zip(offsets, parts, strict=True):
            ptr = p["partial_ptr"]
            self.partials += [p["partial_xyz"][ptr[i] : ptr[i + 1]] for i in range(len(ptr) - 1)]
            car.append(p["partial_car"] + off)
            src.append(p["partial_src"])
            rng_m.append(p["partial_range"])
        self.partial_car = np.concatenate(car)
        self.partial_src = np.concatenate(src)
        self.partial_range = np.concatenate(rng_m)
        self._by_source = [np.flatnonzero(self.partial_src == 0), np.flatnonzero(self.partial_src == 1)]

    def __len__(self) -> int:
        return len(self.partials)

    def sample(
        self, rng: np.random.Generator, lidar_share: float = 0.6, thin: float = 0.4
    ) -> tuple[np.ndarray, np.ndarray]:
        """A random (partial (N, 3), gt (16384, 3)) for training.

        A LiDAR partial is drawn with probability `lidar_share` (the service's inputs are LiDAR crops), else a depth
        view. With probability `thin` the partial is thinned to a log-uniform 2 .. min(N, 2048) - 1 points, so
        that the sparse regime of real crops (many KITTI cars have under 50 points) is well covered.
        """
        pool = self._by_source[0] if rng.random() < lidar_share and len(self._by_source[0]) else self._by_source[1]
        if len(pool) == 0:
            pool = np.arange(len(self.partials))
        q = int(pool[rng.integers(len(pool))])
        partial = self.partials[q]
        if len(partial) > 2 and rng.random() < thin:
            n = int(np.exp(rng.uniform(np.log(2), np.log(min(len(partial), 2048)))))
            partial = partial[rng.choice(len(partial), n, replace=False)]
        return partial, self.gt[self.partial_car[q]]

    def iter_partials(self) -> Iterator[tuple[int, np.ndarray, int]]:
        """(car index, partial (N, 3), source) for every stored partial, in order."""
        for q, p in enumerate(self.partials):
            yield int(self.partial_car[q]), p, int(self.partial_src[q])
