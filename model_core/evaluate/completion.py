"""Evaluation of the completion models, through the same ONNX pipeline the service uses.

Three parts (docs/completion.md):
1. held-out synthetic cars (canonical frame, exact ground truth): CD-L1, CD-L2, F-score@1%, exact EMD on 2048-point
   subsamples, PU-GAN uniformity at p = 0.4/0.8/1.2%, split by input size;
2. real KITTI and nuScenes cars (no ground truth): fidelity, the share of output points outside the labelled box
   enlarged by 10%, and the per-axis gap between the output's extent and the box's;
3. registration (paper §4.2.2): consecutive simulated frames of one car from a moving sensor, point-to-point ICP on
   partial pairs vs completed pairs (Open3D, PCN's protocol), rotation and translation errors.

The trivial baseline `input` is the partial itself resampled to 16384 points.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from model_core.cli import write_report
from model_core.geometry.boxes import Box3D, box_from_corners
from model_core.geometry.frames import from_canonical, to_canonical
from model_core.geometry.metrics import chamfer_l1, chamfer_l2, emd_exact, fidelity, fscore, uniformity_pugan
from model_core.geometry.metrics import uniformity_seeds as make_seeds
from model_core.geometry.sampling import resample
from model_core.geometry.transforms import invert_rigid, rigid, rotation_error_deg, rotation_z
from model_core.pipelines.completion import OUTPUT_POINTS, CompletionPipeline

# input-size buckets, inclusive bounds: the "< 50, 50-300, 300-1000, > 1000" read as half-open ranges, so
# 300 is in "300-1000" and 1000 in ">1000"
BUCKETS = ((1, 49, "<50"), (50, 299, "50-300"), (300, 999, "300-1000"), (1000, 10**9, ">1000"))
UNIFORMITY_P = (0.004, 0.008, 0.012)


def bucket_of(n: int) -> str:
    if not BUCKETS[0][0] <= n <= BUCKETS[-1][1]:
        raise ValueError(f"n: expected a number of input points in [1, {BUCKETS[-1][1]}], got {n}")
    return next(name for lo, hi, name in BUCKETS if lo <= n <= hi)


def _complete(
    pipe: CompletionPipeline | None, name: str, points: np.ndarray, box: Box3D | None, rng
) -> np.ndarray:
    if name == "input":
        out = resample(points if box is None else to_canonical(points, box), OUTPUT_POINTS, rng)
        return out if box is None else from_canonical(out, box)
    if pipe is None:
        raise ValueError(f"model: {name!r} needs a loaded pipeline")
    return pipe.complete(points, box, model=name, num_points=OUTPUT_POINTS).points


# ----------------------------------------------------------------------------------------------------------------
# 1. synthetic held-out cars


def pick_test_partials(data, n_cars: int, seed: int = 0) -> list[tuple[int, np.ndarray]]:
    """One partial per car, cars assigned round-robin to the input-size buckets so each bucket is populated: a
    random one of the car's partials (LiDAR scans and depth views alike) whose size falls in the bucket, else its
    largest partial thinned into it. Depth views hold ~1000-4300 points, so they fill most of the "> 1000" bucket
    and, thinned, most of "< 50" (the mix of the 500 test cars is in docs/completion.md, Results)."""
    rng = np.random.default_rng(seed)
    by_car: dict[int, list[np.ndarray]] = {}
    for car, partial, _src in data.iter_partials():
        by_car.setdefault(car, []).append(partial)
    picks = []
    for i, car in enumerate(sorted(by_car)[:n_cars]):
        lo, hi, _ = BUCKETS[i % len(BUCKETS)]
        fitting = [p for p in by_car[car] if lo <= len(p) <= hi]
        if fitting:
            picks.append((car, fitting[int(rng.integers(len(fitting)))]))
            continue
        big = max(by_car[car], key=len)
        n = int(rng.integers(lo, min(hi, len(big)) + 1)) if len(big) >= lo else len(big)
        picks.append((car, big[rng.choice(len(big), n, replace=False)]))
    return picks


def synthetic_metrics(pred: np.ndarray, gt: np.ndarray, area: float, seeds: np.ndarray, rng,
                      with_emd: bool = True) -> dict[str, float]:
    out = {"cd_l1": chamfer_l1(pred, gt) * 1e3, "cd_l2": chamfer_l2(pred, gt) * 1e4,
           "fscore": fscore(pred, gt, 0.01).f}
    if with_emd:  # exact Hungarian on 2048 points: ~0.3-1 s each, the evaluation's dominant cost
        sub_p = pred[rng.choice(len(pred), 2048, replace=False)]
        sub_g = gt[rng.choice(len(gt), 2048, replace=False)]
        out["emd"] = emd_exact(sub_p, sub_g) * 1e2
    for p in UNIFORMITY_P:
        out[f"uniformity_{p * 100:.1f}%"] = uniformity_pugan(pred, seeds, area, p)
    return out


def _car_metrics(task: tuple) -> tuple[int, int, dict[str, dict[str, float]]]:
    """Metrics of every model's completion of one car (runs in a worker process)."""
    car, n_in, preds, gt, area, with_emd = task
    rng = np.random.default_rng(car)
    seeds = make_seeds(gt, 1000, seed=car)
    return car, n_in, {name: synthetic_metrics(pred, gt, area, seeds, rng, with_emd) for name, pred in preds.items()}


def evaluate_synthetic(pipe, names, data_dir, n_cars: int = 500, seed: int = 0, split: str = "test",
                       workers: int = 2, emd_cars: int = 200) -> dict:
    """Complete one partial per held-out car with every model (in this process, ONNX Runtime) and score the
    completions in `workers` processes. The exact EMD is computed for the first `emd_cars` cars only (cars are
    assigned to the input-size buckets round-robin, so every bucket gets a quarter of them)."""
    from tqdm import tqdm

    from model_core.data.cars import CarShards
    from model_core.workers import worker_map

    data = CarShards(data_dir, split=split)
    picks = pick_test_partials(data, n_cars, seed)
    rng = np.random.default_rng(seed)

    def tasks():
        for i, (car, partial) in enumerate(picks):
            preds = {name: _complete(pipe, name, partial, None, rng) for name in names}
            yield car, len(partial), preds, data.gt[car].astype(np.float64), float(data.area[car]), i < emd_cars

    rows: dict[str, list[dict]] = {n: [] for n in names}
    with worker_map(workers) as imap:
        for _car, n_in, metrics in tqdm(imap(_car_metrics, tasks()), total=len(picks), desc="synthetic cars"):
            for name, m in metrics.items():
                rows[name].append({"bucket": bucket_of(n_in), "n": n_in, **m})
    return {"rows": rows, "n_cars": len(picks)}


def summarise(rows: dict[str, list[dict]]) -> dict:
    """Mean of every metric per model, overall and per input-size bucket (over the rows that have the metric;
    `count` rows in all, `emd_count` of them with the EMD)."""

    def means(sel: list[dict]) -> dict:
        keys = sorted({k for r in sel for k in r} - {"bucket", "n"})
        out = {k: float(np.mean([r[k] for r in sel if k in r])) for k in keys if any(k in r for r in sel)}
        return out | {"count": len(sel), "emd_count": sum("emd" in r for r in sel)}

    summary = {}
    for name, items in rows.items():
        per = {"all": means(items)}
        for _, _, b in BUCKETS:
            sel = [r for r in items if r["bucket"] == b]
            if sel:
                per[b] = means(sel)
        summary[name] = per
    return summary


# ----------------------------------------------------------------------------------------------------------------
# 2. real cars (no ground truth)


def real_cars(root: Path) -> list[tuple[str, str, np.ndarray, Box3D]]:
    """(dataset, id, points (N, 3) sensor frame, box) for every real car with >= 1 point."""
    from model_core.data.pcn import iter_pcn_cars

    cars = []
    for dataset, sub in (("kitti", root / "kitti" / "cars"), ("nuscenes", root / "nuscenes")):
        if not sub.exists():
            continue
        for car_id, points, corners in iter_pcn_cars(sub):
            if len(points) >= 1:
                cars.append((dataset, car_id, np.asarray(points, np.float64), box_from_corners(corners)))
    return cars


def real_metrics(inp: np.ndarray, out: np.ndarray, box: Box3D) -> dict[str, float]:
    ci, co = to_canonical(inp, box), to_canonical(out, box)
    half = np.array(
        [0.5, box.size[2] / box.size[0] / 2, box.size[1] / box.size[0] / 2]
    )  # canonical x, y=up, z
    outside = (np.abs(co) > 1.1 * half).any(axis=1).mean()
    extent = co.max(0) - co.min(0)
    gap = (extent - 2 * half) * box.size[0]  # metres, along l, h, w
    return {
        "fidelity": fidelity(ci, co) * 1e3,
        "outside_box_pct": float(outside * 100),
        "extent_gap_l_m": float(gap[0]),
        "extent_gap_w_m": float(gap[2]),
        "extent_gap_h_m": float(gap[1]),
    }


def evaluate_real(pipe, names, root: Path, seed: int = 0) -> dict:
    rng = np.random.default_rng(seed)
    cars = real_cars(root)
    rows: dict[str, list[dict]] = {n: [] for n in names}
    for dataset, car_id, points, box in cars:
        for name in names:
            out = _complete(pipe, name, points, box, rng)
            rows[name].append(
                {"dataset": dataset, "id": car_id, "n": len(points), **real_metrics(points, out, box)}
            )
    summary = {}
    for name, items in rows.items():
        summary[name] = {}
        for ds in sorted({r["dataset"] for r in items}):
            sel = [r for r in items if r["dataset"] == ds]
            keys = [k for k in sel[0] if k not in ("dataset", "id", "n")]
            summary[name][ds] = {k: float(np.mean([r[k] for r in sel])) for k in keys} | {"count": len(sel)}
            summary[name][ds]["abs_extent_gap_m"] = float(
                np.mean(
                    [
                        np.mean(
                            [abs(r["extent_gap_l_m"]), abs(r["extent_gap_w_m"]), abs(r["extent_gap_h_m"])]
                        )
                        for r in sel
                    ]
                )
            )
    return {"rows": rows, "summary": summary, "cars": cars}


# ----------------------------------------------------------------------------------------------------------------
# 3. registration between consecutive frames


@dataclass(frozen=True)
class RegistrationConfig:
    pairs: int = 200
    move_min: float = 0.5  # sensor displacement between the frames, metres
    move_max: float = 2.0
    turn_deg: float = 3.0  # sensor heading change between the frames (uniform +-)
    range_min: float = 6.0
    range_max: float = 30.0
    box_sigma_center: float = 0.03  # label noise on each frame's box (REFERENCES.md: human labels)
    box_sigma_yaw_deg: float = 1.0
    box_sigma_size: float = 0.02
    max_corr: float = 0.05  # ICP (PCN protocol)
    iterations: int = 100


def _pose(box: Box3D) -> np.ndarray:
    """(4, 4) box frame -> sensor frame."""
    return rigid(rotation_z(box.yaw), box.center)


def _noisy(box: Box3D, cfg: RegistrationConfig, rng) -> Box3D:
    return Box3D(
        center=box.center + rng.normal(scale=cfg.box_sigma_center, size=3),
        size=box.size * np.exp(rng.normal(scale=cfg.box_sigma_size, size=3)),
        yaw=box.yaw + math.radians(rng.normal(scale=cfg.box_sigma_yaw_deg)),
    )


def icp(source: np.ndarray, target: np.ndarray, cfg: RegistrationConfig) -> np.ndarray:
    """PCN's protocol: centre both clouds, point-to-point ICP from identity, undo the centring. (4, 4)."""
    import open3d as o3d

    cs, ct = source.mean(0), target.mean(0)
    src = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(source - cs))
    tgt = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(target - ct))
    result = o3d.pipelines.registration.registration_icp(
        src,
        tgt,
        cfg.max_corr,
        np.eye(4),
        o3d.pipelines.registration.TransformationEstimationPointToPoint(),
        o3d.pipelines.registration.ICPConvergenceCriteria(max_iteration=cfg.iterations),
    )
    pre, post = np.eye(4), np.eye(4)
    pre[:3, 3], post[:3, 3] = -cs, ct
    return post @ np.asarray(result.transformation) @ pre


def translation_error_at(T: np.ndarray, T_gt: np.ndarray, origin: np.ndarray) -> float:
    """Translation error (eq. 5) with both transforms expressed in a frame centred at `origin` (the car, in the
    coordinates of the frame the transforms map from: |T origin - T_gt origin|).

    With the sensor as origin, a rotation error of 1 degree alone moves a car 20 m away by 35 cm, so the sensor-frame
    translation would mostly re-count the rotation error; the paper's numbers (7 deg with 14 cm) are only possible
    in an object-centred frame. (R_est - R_gt) origin + t_est - t_gt is the displacement error at the car.
    """
    return float(np.linalg.norm((T[:3, :3] - T_gt[:3, :3]) @ origin + T[:3, 3] - T_gt[:3, 3]))


def simulate_pair(seed: int, cfg: RegistrationConfig):
    """Two LiDAR frames of one static car from a moving sensor: (points1, box1, points2, box2, T_2_to_1, rng), the
    pair's generator returned to draw its box noise from, so that a pair and its noise come from its seed alone."""
    from model_core.synth.scanners import random_vehicle_placement, scan_vehicle_lidar
    from model_core.synth.vehicles import make_vehicle

    rng = np.random.default_rng([seed, 7])
    mesh, _ = make_vehicle(seed)
    size = np.asarray(mesh.extents)
    for _ in range(50):
        box1 = random_vehicle_placement(size, rng, range_min=cfg.range_min, range_max=cfg.range_max)
        step = rng.uniform(cfg.move_min, cfg.move_max)
        heading = rng.uniform(-math.pi, math.pi)  # direction the sensor moves in
        dyaw = math.radians(rng.uniform(-cfg.turn_deg, cfg.turn_deg))
        shift = step * np.array([math.cos(heading), math.sin(heading), 0.0])
        motion = rigid(rotation_z(dyaw), shift)  # sensor-2 pose in sensor-1 coordinates
        pose2 = invert_rigid(motion) @ _pose(box1)
        box2 = Box3D(center=pose2[:3, 3], size=size, yaw=box1.yaw - dyaw)
        p1 = scan_vehicle_lidar(mesh, box1, rng=rng).points
        p2 = scan_vehicle_lidar(mesh, box2, rng=rng).points
        if len(p1) >= 10 and len(p2) >= 10:
            return p1, box1, p2, box2, motion, rng
    raise RuntimeError(f"seed {seed}: no pair with >= 10 points in both frames")


BOX_NOISE = {  # (centre sigma m, yaw sigma deg, size sigma) per box, REFERENCES.md §1 "Boxes in the wild"
    "label": (0.03, 1.0, 0.02),  # human labels: a few cm, about a degree
    "detector": (0.10, 3.0, 0.04),  # detector / tracker boxes: ~10 cm, a few degrees
}


def evaluate_registration(pipe, names, cfg: RegistrationConfig = RegistrationConfig(), seed_base: int = 9_500_000,
                          noise: str = "label"):
    """ICP on partial pairs, on completed pairs (each frame completed in its own noisy box), and the relative pose
    read off the two noisy boxes alone ("boxes": what a completion that merely follows its box would give)."""
    from dataclasses import replace

    from tqdm import tqdm

    sc, sy, ss = BOX_NOISE[noise]
    cfg = replace(cfg, box_sigma_center=sc, box_sigma_yaw_deg=sy, box_sigma_size=ss)
    errors: dict[str, list[tuple[float, float]]] = {"partial": [], "boxes": [], **{n: [] for n in names}}
    for i in tqdm(range(cfg.pairs), desc=f"registration pairs ({noise} boxes)"):
        p1, box1, p2, box2, T_gt, rng = simulate_pair(seed_base + i, cfg)
        nb1, nb2 = _noisy(box1, cfg, rng), _noisy(box2, cfg, rng)
        estimates = {"partial": icp(p2, p1, cfg), "boxes": _pose(nb1) @ np.linalg.inv(_pose(nb2))}
        for name in names:
            c1, c2 = _complete(pipe, name, p1, nb1, rng), _complete(pipe, name, p2, nb2, rng)
            estimates[name] = icp(c2, c1, cfg)
        for name, T in estimates.items():
            rot = rotation_error_deg(T[:3, :3], T_gt[:3, :3])
            # T and T_gt map frame-2 coordinates to frame 1: the car they act on is where frame 2 sees it
            errors[name].append((rot, translation_error_at(T, T_gt, box2.center)))
    summary = {}
    for name, errs in errors.items():
        e = np.array(errs)
        summary[name] = {"rotation_deg": float(e[:, 0].mean()), "translation_cm": float(e[:, 1].mean() * 100),
                         "rotation_deg_median": float(np.median(e[:, 0])),
                         "translation_cm_median": float(np.median(e[:, 1]) * 100), "pairs": len(e)}
    base = summary["partial"]
    for name in ["boxes", *names]:
        summary[name]["translation_change_pct"] = 100 * (summary[name]["translation_cm"] / base["translation_cm"] - 1)
        summary[name]["rotation_change_pct"] = 100 * (summary[name]["rotation_deg"] / base["rotation_deg"] - 1)
    return {"summary": summary, "config": cfg.__dict__, "box_noise": noise}


# ----------------------------------------------------------------------------------------------------------------
# report


def markdown_report(result: dict) -> str:
    lines = ["# Completion evaluation", ""]
    syn = result.get("synthetic")
    if syn:
        lines += [
            f"## Held-out synthetic cars ({syn['n_cars']} cars, canonical frame)",
            "",
            "CD-L1 x1000, CD-L2 x10^4, F@1%, EMD x100 (exact, 2048-point subsamples), PU-GAN uniformity "
            "(Euclidean balls) at p = 0.4/0.8/1.2%; lower is better except F.",
            "",
        ]
        keys = ["cd_l1", "cd_l2", "fscore", "emd", "uniformity_0.4%", "uniformity_0.8%", "uniformity_1.2%"]
        lines += ["| bucket | model | n (EMD n) | " + " | ".join(keys) + " |", "|" + "---|" * (len(keys) + 3)]
        for bucket in ["all"] + [b for _, _, b in BUCKETS]:
            for name, per in syn["summary"].items():
                if bucket in per:
                    row = per[bucket]
                    lines.append(
                        f"| {bucket} | {name} | {row['count']} ({row['emd_count']}) | "
                        + " | ".join(f"{row[k]:.4g}" if k in row else "-" for k in keys)
                        + " |"
                    )
        lines.append("")
    real = result.get("real")
    if real:
        lines += [
            "## Real cars (KITTI, nuScenes; no ground truth)",
            "",
            "fidelity x1000 (canonical frame), % of output points outside the box enlarged by 10%, "
            "mean |extent gap| in metres and per axis (output extent minus box extent).",
            "",
            "| dataset | model | cars | fidelity | outside % | abs gap | gap l | gap w | gap h |",
            "|---|---|---|---|---|---|---|---|---|",
        ]
        for name, per in real["summary"].items():
            for ds, r in per.items():
                lines.append(
                    f"| {ds} | {name} | {r['count']} | {r['fidelity']:.3f} | {r['outside_box_pct']:.2f} | "
                    f"{r['abs_extent_gap_m']:.3f} | {r['extent_gap_l_m']:+.3f} | {r['extent_gap_w_m']:+.3f} | "
                    f"{r['extent_gap_h_m']:+.3f} |"
                )
        lines.append("")
    for key, reg in result.get("registration", {}).items():
        s = reg["summary"]
        c = reg["config"]
        lines += [f"## Registration between consecutive frames: {key} boxes ({s['partial']['pairs']} pairs)", "",
                  f"Box noise per frame: centre sigma {c['box_sigma_center'] * 100:.0f} cm, yaw sigma "
                  f"{c['box_sigma_yaw_deg']:.0f} deg, size sigma {c['box_sigma_size'] * 100:.0f}%. 'boxes' = the "
                  "relative pose of the two noisy boxes, no ICP.", "",
                  "| clouds | rotation error (deg) | translation error (cm) | median rot | median trans | "
                  "change rot | change trans |", "|---|---|---|---|---|---|---|"]
        for name, r in s.items():
            lines.append(f"| {name} | {r['rotation_deg']:.3f} | {r['translation_cm']:.2f} | "
                         f"{r['rotation_deg_median']:.3f} | {r['translation_cm_median']:.2f} | "
                         f"{r.get('rotation_change_pct', 0):+.1f}% | {r.get('translation_change_pct', 0):+.1f}% |")
        lines.append("")
    return "\n".join(lines)


def run(
    models_dir: str,
    names: list[str],
    data_dir: str | None,
    real_root: str | None,
    out: str,
    n_cars: int = 500,
    pairs: int = 200,
    parts: tuple[str, ...] = ("synthetic", "real", "registration"),
) -> dict:
    learned = [n for n in names if n != "input"]
    pipe = CompletionPipeline(models_dir, names=tuple(learned)) if learned else None
    result: dict = {"models": names}
    if "synthetic" in parts and data_dir:
        syn = evaluate_synthetic(pipe, names, data_dir, n_cars)
        result["synthetic"] = {"summary": summarise(syn["rows"]), "n_cars": syn["n_cars"]}
    if "real" in parts and real_root and Path(real_root).exists():
        real = evaluate_real(pipe, names, Path(real_root))
        result["real"] = {"summary": real["summary"], "rows": real["rows"]}
    if "registration" in parts:
        reg_names = [n for n in names if n != "input"]
        result["registration"] = {noise: evaluate_registration(pipe, reg_names, RegistrationConfig(pairs=pairs),
                                                               noise=noise) for noise in BOX_NOISE}
    write_report(out, result, markdown_report(result), indent=2)
    return result


# ----------------------------------------------------------------------------------------------------------------
# pictures


def make_figures(pipe, names: list[str], data_dir: str | None, real_root: str | None, out_dir: str | Path,
                 runs: dict[str, str] | None = None, seed: int = 0, notes: dict[int, str] | None = None) -> list[Path]:
    """Side-by-side renders (input | each model | GT) for 6 synthetic and 6 real cars, and training curves."""
    from model_core.evaluate.figures import comparison_figure, training_curves

    out_dir = Path(out_dir)
    rng = np.random.default_rng(seed)
    written = []
    columns = ["input", *names]
    if data_dir:
        from model_core.data.cars import CarShards

        data = CarShards(data_dir, split="test")
        picks = pick_test_partials(data, 24, seed)
        wanted = [0, 4, 1, 5, 2, 3]  # two < 50, two 50-300, one 300-1000, one > 1000 (round-robin buckets)
        rows = []
        for i in wanted:
            car, partial = picks[i]
            outs = [_complete(pipe, n, partial, None, rng) for n in names]
            rows.append((f"synthetic {data.body_type[car]}", [partial, *outs, data.gt[car]]))
        written.append(comparison_figure(rows, [*columns, "ground truth"], out_dir / "completion_synthetic.png"))
    if real_root and Path(real_root).exists():
        cars = sorted(real_cars(Path(real_root)), key=lambda c: len(c[2]))
        kitti = [c for c in cars if c[0] == "kitti" and len(c[2]) >= 5]
        chosen = [kitti[int(q * (len(kitti) - 1))] for q in (0.0, 0.15, 0.35, 0.55, 0.8, 1.0)]
        rows = []
        for dataset, car_id, points, box in chosen:
            outs = [to_canonical(_complete(pipe, n, points, box, rng), box) for n in names]
            rows.append((f"{dataset} {car_id}", [to_canonical(points, box), *outs]))
        written.append(comparison_figure(rows, columns, out_dir / "completion_kitti.png"))
    if runs:
        logs = {n: [Path(d) / "train_log.csv" for d in r.split("+")] for n, r in runs.items()}
        logs = {n: paths for n, paths in logs.items() if all(p.exists() for p in paths)}
        if logs:
            written.append(training_curves(logs, out_dir / "training_curves.png", notes))
    return written
