"""Pictures of the synthetic data engine, for docs/data.md, and example inputs for the service.

    python -m model_core.synth gallery [--out docs/img] [--sim-cars 400] [--seed 0]
    python -m model_core.synth examples [--out examples] [--seed 0]

writes five PNGs into ``--out`` and prints the points-per-car table of docs/data.md:

- ``vehicles_gallery.png``  24 generated vehicles, every body type, side and front three-quarter views;
- ``furniture_gallery.png`` the 8 furniture classes x 3 styles each;
- ``scene_example.png``     one scanned synthetic room: top view with oriented boxes coloured by class, and 3D;
- ``points_vs_range.png``   simulated vs real KITTI points per car against range (real crops from
  ``real-data/kitti/cars/index.json``, found through ``PCS_REAL_DATA`` or ``../shared/real-data``; simulated only,
  and said so in the legend, when they are absent);
- ``lidar_examples.png``    simulated HDL-64E scans of three cars at 8, 20 and 40 m beside their meshes.

Everything is deterministic in ``--seed``; the whole run takes under a minute (35 s on the 2-core machine of
docs/data.md).

``examples`` writes requests to try the service with (a few seconds; no torch: ``make examples`` runs it in
``make serve``'s environment plus open3d, the scanners' ray caster), from the *test* split's seeds (never trained
on):

- ``car_scan.ply``      a simulated HDL-64E crop of one car, sensor frame, metres (float32 x, y, z);
- ``car_box.json``      its box, ``{"center", "size", "yaw"}``, as ``/complete`` takes it;
- ``car_request.json``  the two together, a JSON body for ``POST /complete``;
- ``room.ply``          one scanned synthetic room, z up, metres, with colours (x, y, z, red, green, blue);
- ``room_labels.json``  its objects' classes and boxes (centre, size = forward, left, up; heading), to compare the
  answer of ``POST /reconstruct-scene`` with.
"""

from __future__ import annotations

import argparse
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
import trimesh

from model_core.cli import check_writable_folder, one_line_errors

RANGE_EDGES = (0.0, 10.0, 15.0, 20.0, 30.0, 40.0, 50.0, 60.0, 80.0)
LIDAR_EXAMPLE_RANGES = (8.0, 20.0, 40.0)
# vehicles per body type in the 24-car gallery (the common types get one more)
_GALLERY_TYPES = {"sedan": 4, "hatchback": 4, "wagon": 4, "coupe": 3, "suv": 3, "pickup": 3, "van": 3}
_CLASS_COLORS = ("tab:brown", "tab:blue", "tab:orange", "tab:purple", "tab:gray", "tab:green", "tab:red", "tab:cyan")


def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


# ----------------------------------------------------------------------------------------------------------
# meshes


def vehicles_gallery(path: Path, seed: int = 0) -> Path:
    """24 vehicles covering all body types (``_GALLERY_TYPES``), titled with type and box size l x w x h."""
    from model_core.synth.render import render_mesh_grid
    from model_core.synth.vehicles import BODY_TYPES, make_vehicle

    meshes, titles = [], []
    for t, body_type in enumerate(BODY_TYPES):
        for j in range(_GALLERY_TYPES[body_type]):
            mesh, p = make_vehicle(seed * 1000 + 10 * t + j, body_type)
            meshes.append(mesh)
            titles.append(f"{body_type}  {p.length:.2f} x {p.width:.2f} x {p.height:.2f} m")
    return render_mesh_grid(meshes, titles, path, views=("side", "front_3q"), cols=4)


def furniture_gallery(path: Path, seed: int = 0) -> Path:
    """Every furniture class in each of its three styles, one front three-quarter view each."""
    from model_core.synth.furniture import CLASSES, STYLES, make_furniture
    from model_core.synth.render import render_mesh_grid

    meshes, titles = [], []
    for c, cls in enumerate(CLASSES):
        for s, style in enumerate(STYLES[cls]):
            mesh, p = make_furniture(cls, seed * 1000 + 10 * c + s, style)
            meshes.append(mesh)
            fw, lf, up = p.size
            titles.append(f"{cls} / {style}  {fw:.2f}x{lf:.2f}x{up:.2f} m")
    return render_mesh_grid(meshes, titles, path, views=("front_3q",), cols=6, panel_px=(190, 230))


# ----------------------------------------------------------------------------------------------------------
# scene


def _box_corners(box: np.ndarray) -> np.ndarray:
    """(8, 3) corners of a scene box (cx cy cz dx dy dz heading ...): bottom face 0-3, top face 4-7."""
    c, s = np.cos(box[6]), np.sin(box[6])
    dx, dy, dz = box[3:6] / 2
    local = np.array([[dx, dy], [-dx, dy], [-dx, -dy], [dx, -dy]])
    xy = local @ np.array([[c, s], [-s, c]]) + box[:2]
    return np.concatenate([np.c_[xy, np.full(4, box[2] - dz)], np.c_[xy, np.full(4, box[2] + dz)]])


def scene_example(path: Path, seed: int = 0, max_background: int = 40_000) -> Path:
    """One synthetic room, scanned by the RGB-D sweep. Left: top view, object points coloured by their semantic
    label, oriented boxes in the same class colours with a tick towards the object's front, floor and walls grey.
    Right: 3D view of the scanned colours with the boxes as wireframes. Every object point is drawn; the
    background is thinned to ``max_background`` points."""
    from matplotlib import patheffects
    from matplotlib.colors import to_rgb
    from matplotlib.lines import Line2D

    from model_core.synth.furniture import CLASSES
    from model_core.synth.scenes import make_scene, scan_scene

    plt = _plt()
    scene = make_scene(seed + 3, n_objects=12)
    scan = scan_scene(scene, np.random.default_rng(seed), n_poses=6)
    rng = np.random.default_rng(seed)
    bg = np.flatnonzero(scan.ins_label < 0)
    idx = np.concatenate([rng.choice(bg, min(max_background, len(bg)), replace=False),
                          np.flatnonzero(scan.ins_label >= 0)])
    pts, rgb, sem = scan.vert[idx, :3], scan.vert[idx, 3:6] / 255.0, scan.sem_label[idx]
    fg = sem >= 0
    palette = np.array([to_rgb(c) for c in _CLASS_COLORS] + [(0.78, 0.78, 0.78)])
    sem_rgb = palette[np.where(fg, sem, len(_CLASS_COLORS))]
    lx, ly, h = scene.room_size

    fig = plt.figure(figsize=(16, 7))
    ax = fig.add_axes((0.04, 0.08, 0.42, 0.8))
    order = np.lexsort((pts[:, 2], fg))  # background first, then objects from low to high, like a top camera
    ax.scatter(pts[order, 0], pts[order, 1], c=sem_rgb[order], s=np.where(fg[order], 0.8, 0.3), linewidths=0,
               alpha=0.6)
    outline = [patheffects.withStroke(linewidth=3.2, foreground="k")]  # keeps a box visible over its own points
    for b in scan.boxes:
        color = _CLASS_COLORS[int(b[7])]
        cor = _box_corners(b)[:4]
        ax.plot(*np.vstack([cor, cor[:1]])[:, :2].T, color=color, lw=1.8, path_effects=outline)
        tip = b[:2] + 0.5 * b[3] * np.array([np.cos(b[6]), np.sin(b[6])])
        ax.plot([b[0], tip[0]], [b[1], tip[1]], color=color, lw=1.5, path_effects=outline)
    ax.set_aspect("equal")
    ax.set_xlim(-lx / 2 - 0.2, lx / 2 + 0.2)
    ax.set_ylim(-ly / 2 - 0.2, ly / 2 + 0.2)
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.set_title(f"top view: room {lx:.1f} x {ly:.1f} x {h:.1f} m, {len(scan.vert):,} points, {len(scan.boxes)} "
                 "objects\npoints and boxes coloured by class, tick = the object's front, grey = floor and walls",
                 fontsize=10)
    present = sorted({int(b[7]) for b in scan.boxes})
    handles = [Line2D([], [], color=_CLASS_COLORS[k], lw=2, label=CLASSES[k]) for k in present]
    fig.legend(handles=handles, loc="center", bbox_to_anchor=(0.5, 0.5), fontsize=9, frameon=False)

    ax3 = fig.add_axes((0.52, 0.02, 0.47, 0.92), projection="3d")
    ax3.scatter(pts[:, 0], pts[:, 1], pts[:, 2], c=rgb, s=np.where(fg, 0.5, 0.15), linewidths=0)
    edges = [(0, 1), (1, 2), (2, 3), (3, 0), (4, 5), (5, 6), (6, 7), (7, 4), (0, 4), (1, 5), (2, 6), (3, 7)]
    for b in scan.boxes:
        cor = _box_corners(b)
        for i, j in edges:
            ax3.plot(*cor[[i, j]].T, color=_CLASS_COLORS[int(b[7])], lw=1.0)
    ax3.set_box_aspect((lx + 0.2, ly + 0.2, h))
    ax3.set_xlim(-lx / 2 - 0.1, lx / 2 + 0.1)
    ax3.set_ylim(-ly / 2 - 0.1, ly / 2 + 0.1)
    ax3.set_zlim(0, h)
    ax3.view_init(elev=38, azim=-62)
    ax3.set_title("3D view in the scanned colours (no ceiling), boxes as wireframes", fontsize=10)
    fig.savefig(path, dpi=90)
    plt.close(fig)
    return Path(path)


# ----------------------------------------------------------------------------------------------------------
# LiDAR


def points_vs_range(
    path: Path, n_cars: int = 250, seed: int = 0, real_index: Path | None = None
) -> list[tuple[float, float, int, float, int]]:
    """Simulated (``lidar_stats.simulate_points_vs_range``) against real KITTI crops, side by side with the same
    axes, each with its per-bin medians (and the other set's medians dashed). Returns the table rows
    (bin centre, simulated median, simulated cars, real median, real cars); real columns are NaN / 0 without data.
    """
    from model_core.synth.lidar_stats import binned_medians, real_points_vs_range, simulate_points_vs_range

    plt = _plt()
    sim = simulate_points_vs_range(n_cars, seed, range_max=RANGE_EDGES[-1])
    real = real_points_vs_range(real_index) if real_index is not None and real_index.exists() else []
    sim_m = binned_medians(sim, RANGE_EDGES)
    real_m = binned_medians(real, RANGE_EDGES) if real else [(c, float("nan"), 0) for c, _, _ in sim_m]
    panels = [("simulated HDL-64E crops", sim, sim_m, "tab:blue", "o")]
    if real:
        panels.append(("real KITTI crops", real, real_m, "tab:red", "x"))
    fig, axes = plt.subplots(1, len(panels), figsize=(6.2 * len(panels), 4.6), sharey=True, squeeze=False)
    for ax, (name, pairs, med, color, marker) in zip(axes[0], panels, strict=True):
        r, n = np.array(pairs, dtype=float).T
        ax.scatter(r, np.maximum(n, 0.5), c=color, s=12 if marker == "o" else 30, marker=marker, alpha=0.6,
                   linewidths=1 if marker == "x" else 0, label=f"{name} ({len(pairs)} cars)")
        c, m, _ = (np.array(col, dtype=float) for col in zip(*med, strict=True))
        ax.plot(c, np.maximum(m, 0.5), "-", color=color, lw=2, marker="s", ms=4, label="median per range bin")
        other = real_m if med is sim_m else sim_m
        if real:
            oc, om, _ = (np.array(col, dtype=float) for col in zip(*other, strict=True))
            ax.plot(oc, np.maximum(om, 0.5), "--", color="k", lw=1.2,
                    label="median, " + ("real" if med is sim_m else "simulated"))
        else:
            ax.plot([], [], " ", label=f"real KITTI crops: not found\n({real_index}); simulated only")
        ax.set_yscale("log")
        ax.set_xlim(0, RANGE_EDGES[-1])
        ax.set_xlabel("range to box centre (m)")
        ax.grid(True, which="both", alpha=0.3)
        ax.legend(fontsize=8, loc="upper right")
        ax.set_title(name, fontsize=10)
    axes[0, 0].set_ylabel("points in the box (0 drawn at 0.5)")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return [(c, ms, ns, mr, nr) for (c, ms, ns), (_, mr, nr) in zip(sim_m, real_m, strict=True)]


def _zbuffer(pts: np.ndarray, shade: np.ndarray, rot: np.ndarray, half: tuple[float, float], px: float) -> np.ndarray:
    """Nearest-sample image ``(H, W)`` of shades (NaN = background) of points ``(N, 3)`` seen through ``rot``
    (rows = right, up, towards the viewer), over the screen window ``[-half[0], half[0]] x [-half[1], half[1]]``
    at ``px`` pixels per metre; each sample covers 2 x 2 pixels."""
    q = pts @ rot.T  # (N, 3): right, up, depth (larger = nearer)
    wid, hgt = int(2 * half[0] * px), int(2 * half[1] * px)
    col = np.floor((q[:, 0] + half[0]) * px).astype(int)
    row = np.floor((half[1] - q[:, 1]) * px).astype(int)
    col, row = np.concatenate([col, col + 1, col, col + 1]), np.concatenate([row, row, row + 1, row + 1])
    depth, shade = np.tile(q[:, 2], 4), np.tile(shade, 4)
    ok = (col >= 0) & (col < wid) & (row >= 0) & (row < hgt)
    key = row[ok] * wid + col[ok]
    order = np.lexsort((-depth[ok], key))  # per pixel, the nearest sample first
    first = order[np.r_[True, key[order][1:] != key[order][:-1]]]
    img = np.full(hgt * wid, np.nan)
    img[key[first]] = shade[ok][first]
    return img.reshape(hgt, wid)


def lidar_examples(path: Path, seed: int = 0) -> Path:
    """Three cars, each shown as a shaded mesh and as simulated LiDAR crops at 8, 20 and 40 m (same view, same
    scale), so the sparsity at range is visible. The sensor sits front-left of the car; occluders are off."""
    from model_core.geometry.boxes import Box3D
    from model_core.synth.render import view_rotation
    from model_core.synth.scanners import LidarConfig, scan_vehicle_lidar
    from model_core.synth.vehicles import make_vehicle

    plt = _plt()
    config = replace(LidarConfig(), occlusion_prob=0.0)
    rng = np.random.default_rng(seed)
    cars = [make_vehicle(seed * 1000 + k, t) for k, t in enumerate(("sedan", "hatchback", "suv"))]
    view = view_rotation(55.0, 22.0)  # from the front-left, a little above
    light = np.array([0.3, 0.6, 0.75]) / np.linalg.norm([0.3, 0.6, 0.75])
    cols = 1 + len(LIDAR_EXAMPLE_RANGES)
    fig, axes = plt.subplots(len(cars), cols, figsize=(3.6 * cols, 2.3 * len(cars)), squeeze=False)
    for row, (mesh, p) in enumerate(cars):
        pts, fid = trimesh.sample.sample_surface(mesh, 200_000, seed=seed)
        normals = mesh.face_normals[fid] @ view.T
        normals *= np.where(normals[:, 2:3] < 0, -1.0, 1.0)  # two-sided
        shade = 0.2 + 0.75 * np.clip(normals @ light, 0, 1)
        half = (0.55 * np.linalg.norm(mesh.extents), 0.3 * np.linalg.norm(mesh.extents))
        extent = (-half[0], half[0], -half[1], half[1])
        img = _zbuffer(np.asarray(pts), shade, view, half, px=80.0)
        ax = axes[row, 0]
        ax.imshow(np.ma.masked_invalid(img), cmap="gray", vmin=0, vmax=1, extent=extent, interpolation="nearest")
        ax.set_title(f"{p.body_type} {p.length:.2f} x {p.width:.2f} x {p.height:.2f} m (mesh)", fontsize=8)
        faint = np.ma.masked_invalid(0.86 + 0.1 * img)  # the mesh, light, under the scan points
        for col, r in enumerate(LIDAR_EXAMPLE_RANGES, start=1):
            az = np.deg2rad(12.0)
            center = np.array([r * np.cos(az), r * np.sin(az), -config.mount_height + p.height / 2])
            yaw = float(az + np.pi - np.pi / 4)  # the sensor sees the car's front-left corner
            box = Box3D(center=center, size=np.asarray(mesh.extents), yaw=yaw)
            scan = scan_vehicle_lidar(mesh, box, config, rng)
            local = (scan.points - center) @ box.rotation  # sensor frame -> box frame: p_box = R^T (p - c)
            ax = axes[row, col]
            ax.imshow(faint, cmap="gray", vmin=0, vmax=1, extent=extent, interpolation="nearest")
            q = local @ view.T
            ax.scatter(q[:, 0], q[:, 1], c="tab:red", s=5 if len(local) < 500 else 1.5, linewidths=0)
            ax.set_title(f"LiDAR at {r:.0f} m: {len(local)} points", fontsize=8)
        for ax in axes[row]:
            ax.set_xlim(-half[0], half[0])
            ax.set_ylim(-half[1], half[1])
            ax.axis("off")
    fig.suptitle("simulated HDL-64E crops (range noise, dropout, reflectivity falloff, one paint reflectivity drawn "
                 "per scan; no occluders), seen from the sensor's side; grey = the mesh", fontsize=9)
    fig.subplots_adjust(left=0.01, right=0.99, top=0.9, bottom=0.01, wspace=0.03, hspace=0.2)
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return Path(path)


# ----------------------------------------------------------------------------------------------------------
# example inputs for the service

EXAMPLE_CAR_POINTS = (30, 2000)  # the example crop's point count: sparse, as real KITTI crops often are


def _rounded(values) -> list[float]:
    """Numbers for the example JSON files: 0.1 mm / 1e-4 rad is far below the sensor's noise."""
    return [round(float(v), 4) for v in values]


def example_car(seed: int = 0) -> tuple[np.ndarray, dict]:
    """A LiDAR crop of a held-out car (test split) in the sensor frame, and its box as ``/complete`` takes it.

    The car is placed 8-30 m from the sensor (``random_vehicle_placement``); placements are drawn until the crop
    has ``EXAMPLE_CAR_POINTS`` points (30 to 1999)."""
    from model_core.data.cars import SPLIT_SEED_BASE
    from model_core.synth.scanners import random_vehicle_placement, scan_vehicle_lidar
    from model_core.synth.vehicles import make_vehicle

    car_seed = SPLIT_SEED_BASE["test"] + seed
    mesh, _ = make_vehicle(car_seed)
    rng = np.random.default_rng([car_seed, 7])
    lo, hi = EXAMPLE_CAR_POINTS
    for _ in range(100):
        box = random_vehicle_placement(mesh.extents, rng, range_min=8.0, range_max=30.0)
        points = scan_vehicle_lidar(mesh, box, rng=rng).points
        if lo <= len(points) < hi:
            break
    else:  # pragma: no cover - every car tried gets there in a few draws
        raise RuntimeError(f"car seed {car_seed}: no placement gave {lo}-{hi - 1} points in 100 draws")
    box_json = {"center": _rounded(box.center), "size": _rounded(box.size), "yaw": _rounded([box.yaw])[0]}
    return np.asarray(points, dtype=np.float32), box_json


def examples(out: str | Path = "examples", seed: int = 0) -> dict[str, Path]:
    """Write the example requests (module docstring) into ``out``; returns name -> path."""
    import json

    from model_core.data.cars import SPLIT_SEED_BASE
    from model_core.data.ply import write_ply
    from model_core.data.scenes import generate_scene
    from model_core.synth.furniture import CLASSES

    _check_out_and_seed(out, seed)
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    points, box = example_car(seed)
    written = {name: out / name for name in ("car_scan.ply", "car_box.json", "car_request.json", "room.ply",
                                             "room_labels.json")}
    write_ply(written["car_scan.ply"], points)
    written["car_box.json"].write_text(json.dumps(box) + "\n")
    request = {"points": [_rounded(p) for p in points], "box": box}
    written["car_request.json"].write_text(json.dumps(request) + "\n")
    scan, _ = generate_scene(SPLIT_SEED_BASE["test"] + seed)
    write_ply(written["room.ply"], scan.vert[:, :3], np.clip(np.round(scan.vert[:, 3:6]), 0, 255).astype(np.uint8))
    objects = [{"label": CLASSES[int(b[7])], "center": _rounded(b[:3]), "size": _rounded(b[3:6]),
                "heading": _rounded([b[6]])[0]} for b in scan.boxes]
    lines = ",\n  ".join(json.dumps(o) for o in objects)  # one object a line
    written["room_labels.json"].write_text(f'{{"objects": [\n  {lines}\n]}}\n')
    for path in written.values():
        print(path)
    print(f"car: {len(points)} points, box {box}; room: {len(scan.vert)} points, {len(objects)} objects")
    return written


# ----------------------------------------------------------------------------------------------------------
# command line


def gallery(out: str | Path = "docs/img", sim_cars: int = 400, seed: int = 0) -> dict[str, Path]:
    """Write the five docs pictures into ``out``; returns name -> path. Prints timings and the range table."""
    _check_gallery_args(out, sim_cars, seed)
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    from model_core.synth.lidar_stats import real_data_root

    index = real_data_root() / "kitti" / "cars" / "index.json"
    written: dict[str, Path] = {}
    rows: list = []
    steps = [
        ("vehicles_gallery", lambda p: vehicles_gallery(p, seed)),
        ("furniture_gallery", lambda p: furniture_gallery(p, seed)),
        ("scene_example", lambda p: scene_example(p, seed)),
        ("points_vs_range", lambda p: rows.extend(points_vs_range(p, sim_cars, seed, index)) or p),
        ("lidar_examples", lambda p: lidar_examples(p, seed)),
    ]
    for name, fn in steps:
        t0 = time.perf_counter()
        written[name] = Path(fn(out / f"{name}.png"))
        print(f"{written[name]}  ({time.perf_counter() - t0:.1f} s)")
    print(f"\npoints per car, median per range bin (simulated: {sim_cars} cars, seed {seed}; real: {index})")
    print("| range bin (m) | simulated median (cars) | real KITTI median (cars) |")
    print("|---|---|---|")
    def fmt(m: float, n: int) -> str:
        return "-" if n == 0 else f"{m:.0f} ({n})"

    for (_, ms, ns, mr, nr), lo, hi in zip(rows, RANGE_EDGES[:-1], RANGE_EDGES[1:], strict=True):
        print(f"| {lo:.0f}-{hi:.0f} | {fmt(ms, ns)} | {fmt(mr, nr)} |")
    return written


def _check_gallery_args(out: str | Path, sim_cars: int, seed: int) -> None:
    if isinstance(sim_cars, bool) or not isinstance(sim_cars, int) or sim_cars < 1:
        raise ValueError(f"sim_cars: expected an int >= 1, got {sim_cars!r}")
    _check_out_and_seed(out, seed)


def _check_out_and_seed(out: str | Path, seed: int) -> None:
    if isinstance(seed, bool) or not isinstance(seed, int) or seed < 0:
        raise ValueError(f"seed: expected an int >= 0, got {seed!r}")
    if Path(out).exists() and not Path(out).is_dir():
        raise ValueError(f"out: {out} exists and is not a folder")
    check_writable_folder(out, "out")  # also under a file, or in a folder this process cannot write


@one_line_errors("python -m model_core.synth")
def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(prog="python -m model_core.synth", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = parser.add_subparsers(dest="command", required=True)
    g = sub.add_parser("gallery", help="regenerate the docs pictures")
    g.add_argument("--out", default="docs/img")
    g.add_argument("--sim-cars", type=int, default=400, help="simulated cars for the points-vs-range plot")
    g.add_argument("--seed", type=int, default=0)
    e = sub.add_parser("examples", help="write example requests for the service (a car crop, a room)")
    e.add_argument("--out", default="examples")
    e.add_argument("--seed", type=int, default=0, help="which test-split car and room")
    args = parser.parse_args(argv)
    try:  # a bad argument is a one-line error before any picture is drawn
        if args.command == "gallery":
            _check_gallery_args(args.out, args.sim_cars, args.seed)
        else:
            _check_out_and_seed(args.out, args.seed)
    except ValueError as err:
        msg = str(err)
        parser.error("--sim-cars" + msg[len("sim_cars"):] if msg.startswith("sim_cars") else "--" + msg)
    if args.command == "gallery":
        gallery(args.out, args.sim_cars, args.seed)
    else:
        examples(args.out, args.seed)


if __name__ == "__main__":
    main()
