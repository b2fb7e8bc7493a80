"""Mirrored input at test time: docs/results/mirror_input.md. Run from the repository root."""

import numpy as np

from model_core.data.cars import CarShards
from model_core.evaluate.completion import bucket_of, make_seeds, pick_test_partials
from model_core.geometry.metrics import chamfer_l1, uniformity_pugan
from model_core.pipelines.completion import CompletionPipeline

data = CarShards("data/cars-v1", split="val")
picks = pick_test_partials(data, 60, 0)
pipe = CompletionPipeline("models", threads=2)
MIRROR = np.diag([1.0, 1.0, -1.0])  # z -> -z: the car's width axis in the canonical frame

# Is the ground truth symmetric? Two random halves of one car's points against each other, then one half mirrored.
for car, _ in picks[:5]:
    gt = data.gt[car].astype(np.float64)
    a, b = np.split(np.random.default_rng(car).permutation(gt), 2)
    print(f"car {car}: CD-L1 x1000 half/half {chamfer_l1(a, b) * 1e3:.3f}, half/mirrored half "
          f"{chamfer_l1(a, b @ MIRROR) * 1e3:.3f}")

for name in ["s2unet", "pcn"]:
    for mode in ["as sent", "+ mirror"]:
        rows = []
        for car, part in picks:
            x = part if mode == "as sent" else np.concatenate([part, part @ MIRROR])
            out = pipe.complete(x.astype(np.float32), None, model=name, num_points=16384).points
            gt = data.gt[car].astype(np.float64)
            seeds = make_seeds(gt, 1000, seed=car)
            area = float(data.area[car])
            rows.append((bucket_of(len(part)), chamfer_l1(out, gt) * 1e3, uniformity_pugan(out, seeds, area, 0.004),
                         uniformity_pugan(out, seeds, area, 0.012)))
        by_bucket: dict[str, list[float]] = {}
        for bucket, cd, *_ in rows:
            by_bucket.setdefault(bucket, []).append(cd)
        cols = np.mean([r[1:] for r in rows], axis=0)
        print(f"{name:7s} {mode:8s} CD-L1 {cols[0]:.3f}  uniformity {cols[1]:.4f} / {cols[2]:.4f} | "
              + " ".join(f"{k} {np.mean(v):.3f}" for k, v in by_bucket.items()), flush=True)
