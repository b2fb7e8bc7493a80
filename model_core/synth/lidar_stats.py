"""Points-per-car versus range: simulated LiDAR crops against real KITTI crops.

The real crops are for evaluation only (shared/real-data/MANIFEST.md): this module reads their counts to *compare*
the simulator with the real sensor; the simulator's parameters come from the sensor's specification.

Run ``python -m model_core.synth.lidar_stats --out /tmp/points_vs_range.png`` to simulate ~200 cars and plot them
against ``real-data/kitti/cars/index.json``.
"""

from __future__ import annotations

import argparse
import json
import os
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import trimesh

from model_core.cli import check_writable_folder, one_line_errors
from model_core.geometry.validation import check_count
from model_core.synth.scanners import LidarConfig, random_vehicle_placement, scan_vehicle_lidar
from model_core.synth.vehicles import make_vehicle


def placeholder_car(length: float = 3.9, width: float = 1.6, height: float = 1.5) -> trimesh.Trimesh:
    """A car-shaped stand-in (body, cabin, four wheels) in the box frame: centred, x forward, z up, metres."""
    clearance, wheel_r = 0.15, 0.32
    body_h = 0.55 * height - clearance
    body = trimesh.creation.box((length, width, body_h))
    body.apply_translation([0, 0, -height / 2 + clearance + body_h / 2])
    cabin_h = height - clearance - body_h
    cabin = trimesh.creation.box((0.5 * length, 0.92 * width, cabin_h))
    cabin.apply_translation([-0.05 * length, 0, height / 2 - cabin_h / 2])
    parts = [body, cabin]
    for sx in (-1, 1):
        for sy in (-1, 1):
            wheel = trimesh.creation.cylinder(radius=wheel_r, height=0.2, sections=24)
            wheel.apply_transform(trimesh.transformations.rotation_matrix(np.pi / 2, [1, 0, 0]))
            wheel.apply_translation([sx * 0.32 * length, sy * (width / 2 - 0.1), -height / 2 + wheel_r])
            parts.append(wheel)
    return trimesh.util.concatenate(parts)


def real_points_vs_range(index_path: str | Path) -> list[tuple[float, int]]:
    """(range_m, n_points) of every labelled car in a PCN-layout ``index.json`` (cars with 0 points included)."""
    with open(index_path) as f:
        cars = json.load(f)["cars"]
    return [(float(c["range_m"]), int(c["n_points"])) for c in cars]


def simulate_points_vs_range(
    n_cars: int,
    seed: int,
    config: LidarConfig = LidarConfig(),  # noqa: B008 - frozen dataclass
    range_max: float = 80.0,
    placeholder: bool = False,
) -> list[tuple[float, int]]:
    """(range, n_points) of n_cars simulated cars from ``make_vehicle`` (or box-and-cylinder placeholder cars).

    ``n_cars`` an int >= 1 and ``seed`` an int >= 0 (``ValueError`` naming the argument otherwise)."""
    n_cars = check_count(n_cars, "n_cars", minimum=1)  # was an empty result (NaN medians) for n_cars <= 0
    seed = check_count(seed, "seed", minimum=0)  # was numpy's "expected non-negative integer"
    rng = np.random.default_rng(seed)
    out = []
    for i in range(n_cars):
        if not placeholder:
            mesh, _ = make_vehicle(seed * 100003 + i)
        else:
            mesh = placeholder_car(*rng.uniform([3.5, 1.5, 1.4], [4.6, 1.85, 1.65]))
        size = mesh.bounds[1] - mesh.bounds[0]
        mesh = mesh.copy()
        mesh.apply_translation(-(mesh.bounds[0] + mesh.bounds[1]) / 2)
        box = random_vehicle_placement(size, rng, range_min=4.0, range_max=range_max)
        scan = scan_vehicle_lidar(mesh, box, config, rng)
        out.append((float(np.linalg.norm(box.center[:2])), len(scan.points)))
    return out


def binned_medians(pairs: list[tuple[float, int]], edges: Sequence[float]) -> list[tuple[float, float, int]]:
    """Per range bin [edges[i], edges[i+1]): (bin centre, median n_points, cars in the bin)."""
    r = np.array([p[0] for p in pairs])
    n = np.array([p[1] for p in pairs])
    rows = []
    for lo, hi in zip(edges[:-1], edges[1:], strict=True):
        m = (r >= lo) & (r < hi)
        rows.append(((lo + hi) / 2, float(np.median(n[m])) if m.any() else float("nan"), int(m.sum())))
    return rows


def points_vs_range_plot(sim: list[tuple[float, int]], real: list[tuple[float, int]], path: str | Path) -> None:
    """Scatter n_points (log y; 0 drawn at 0.5) against range for simulated and real cars, saved to path."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 4.5))
    if sim:
        r, n = np.array(sim, dtype=float).T
        ax.scatter(r, np.maximum(n, 0.5), c="tab:blue", s=10, alpha=0.5, label=f"simulated ({len(sim)})")
    if real:
        r, n = np.array(real, dtype=float).T
        ax.scatter(r, np.maximum(n, 0.5), c="tab:red", s=28, marker="x", label=f"real KITTI ({len(real)})")
    ax.set_yscale("log")
    ax.set_xlabel("range to box centre (m)")
    ax.set_ylabel("points in the box")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def real_data_root() -> Path:
    env = os.environ.get("PCS_REAL_DATA")
    return Path(env) if env else Path(__file__).resolve().parents[2].parent / "shared" / "real-data"


def _check_cli_args(out: str, n: int, seed: int) -> None:
    """The command line's checks, before any car is simulated (``ValueError`` naming the flag)."""
    if n < 1:
        raise ValueError(f"--n: expected an int >= 1 (simulated cars), got {n}")
    if seed < 0:
        raise ValueError(f"--seed: expected an int >= 0, got {seed}")
    path = Path(out)
    if not str(out) or path.is_dir():
        raise ValueError(f"--out: expected a file name for the PNG, got {str(out)!r}")
    check_writable_folder(path.parent, "--out")  # was a FileNotFoundError from savefig, after the simulation


@one_line_errors("python -m model_core.synth.lidar_stats")
def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(prog="python -m model_core.synth.lidar_stats", description=__doc__)
    parser.add_argument("--out", default="/tmp/points_vs_range.png")
    parser.add_argument("--n", type=int, default=200)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)
    try:
        _check_cli_args(args.out, args.n, args.seed)
    except ValueError as e:
        parser.error(str(e))
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    sim = simulate_points_vs_range(args.n, args.seed)
    index = real_data_root() / "kitti" / "cars" / "index.json"
    real = real_points_vs_range(index) if index.exists() else []
    points_vs_range_plot(sim, real, args.out)
    edges = [0, 10, 15, 20, 30, 40, 50, 60, 80]
    print("bin  sim_median(n)  real_median(n)")
    for (c, ms, ns), (_, mr, nr) in zip(binned_medians(sim, edges), binned_medians(real, edges), strict=True):
        print(f"{c:5.1f}  {ms:8.1f} ({ns:3d})  {mr:8.1f} ({nr:2d})")


if __name__ == "__main__":  # pragma: no cover
    main()
