"""Is S2U-Net's KITTI fidelity gap the same trade as its CD-L1 gap? docs/results/fidelity_split.md.

Run from the repository root with ../shared/real-data present, after
`.venv/bin/python -m model_core.data cars --count 1 --val 60 --test 1 --out /tmp/cars-val --workers 2` (the first
60 validation cars of data/cars-v1, the cars of completion_experiments.md's tables). The shipped fp32 models through
the pipeline's own steps (ONNX Runtime, FPS to 16384); S2U-Net also with every patch split at test time into two
layers +-h along its normal (`split_patches`, stage 6), untrained. Synthetic: CD-L1 and PU-GAN uniformity on the 60
validation cars; real: fidelity on the 50 KITTI cars, each mapped to the canonical frame by its labelled box.
"""

from pathlib import Path

import numpy as np

from model_core.data.cars import CarShards
from model_core.evaluate.checkpoints import split_patches
from model_core.evaluate.completion import make_seeds, pick_test_partials, real_cars
from model_core.geometry.frames import to_canonical
from model_core.geometry.metrics import chamfer_directions, fidelity, uniformity_pugan
from model_core.geometry.sampling import farthest_point_sampling_bucket
from model_core.pipelines.completion import OUTPUT_FPS_HEIGHT, CompletionPipeline

HALVES = [0.0, 0.002, 0.003, 0.006]
N_OUT = 16384

pipe = CompletionPipeline("models", threads=2)


def outputs(points: np.ndarray) -> dict[str, np.ndarray]:
    """The 16384-point output of PCN and of S2U-Net at each split half-thickness (0 = as served)."""
    out = {"pcn": pipe.models["pcn"].run(points.astype(np.float32))[1].astype(np.float64)}
    _coarse, dense = pipe.models["s2unet"].run(points.astype(np.float32))
    for h in HALVES:
        d = split_patches(dense, 1024, h) if h else dense.astype(np.float64)
        out[f"s2unet +-{h * 1e3:.0f} mm"] = d[farthest_point_sampling_bucket(d, N_OUT, height=OUTPUT_FPS_HEIGHT)]
    return out


data = CarShards("/tmp/cars-val", split="val")
synthetic: dict[str, list[tuple[float, float, float]]] = {}
for car, part in pick_test_partials(data, 60, 0):
    gt = data.gt[car].astype(np.float64)
    seeds, area = make_seeds(gt, 1000, seed=car), float(data.area[car])
    for name, out in outputs(part).items():
        d_out, d_gt = chamfer_directions(out, gt)
        synthetic.setdefault(name, []).append(((d_out.mean() + d_gt.mean()) / 2 * 1e3,
                                               uniformity_pugan(out, seeds, area, 0.004),
                                               uniformity_pugan(out, seeds, area, 0.012)))
real: dict[str, list[float]] = {}
for _ds, _cid, pts, box in [c for c in real_cars(Path("../shared/real-data")) if c[0] == "kitti"]:
    ci = to_canonical(pts, box)
    for name, out in outputs(ci).items():
        real.setdefault(name, []).append(fidelity(ci, out) * 1e3)

n_real = len(next(iter(real.values())))
print(f"| model | CD-L1 x1000 (60 val cars) | uniformity 0.4% / 1.2% | KITTI fidelity x1e-3 ({n_real} cars) |")
print("|---|---|---|---|")
for name in synthetic:
    cd, u4, u12 = np.mean(synthetic[name], axis=0)
    print(f"| {name} | {cd:.2f} | {u4:.4f} / {u12:.4f} | {np.mean(real[name]):.3f} |")
