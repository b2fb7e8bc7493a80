"""Mirrored output at test time: docs/results/mirror_output.md. Run from the repository root.

Each network's dense output and its mirror image about the canonical z = 0 plane (the car's long vertical plane),
pooled, then farthest point sampling to 16384 points as the pipeline does; against the output as the pipeline
gives it. Both shipped fp32 models, the same 60 validation cars and partials as completion_experiments.md.
"""

import numpy as np

from model_core.data.cars import CarShards
from model_core.evaluate.completion import bucket_of, make_seeds, pick_test_partials
from model_core.geometry.metrics import chamfer_directions, uniformity_pugan
from model_core.geometry.sampling import farthest_point_sampling_bucket
from model_core.pipelines.completion import OUTPUT_FPS_HEIGHT, CompletionPipeline

data = CarShards("data/cars-v1", split="val")
picks = pick_test_partials(data, 60, 0)
pipe = CompletionPipeline("models", threads=2)
MIRROR = np.diag([1.0, 1.0, -1.0])  # z -> -z: the car's width axis in the canonical frame
N_OUT = 16384

for name in ["s2unet", "pcn"]:
    net = pipe.models[name]
    for mode in ["as served", "+ mirror"]:
        rows = []
        for car, part in picks:
            _coarse, dense = net.run(part.astype(np.float32))
            if mode == "+ mirror":
                dense = np.concatenate([dense, dense @ MIRROR.astype(np.float32)])
            out = dense[farthest_point_sampling_bucket(dense, N_OUT, height=OUTPUT_FPS_HEIGHT)].astype(np.float64)
            gt = data.gt[car].astype(np.float64)
            seeds = make_seeds(gt, 1000, seed=car)
            area = float(data.area[car])
            d_out, d_gt = chamfer_directions(out, gt)
            acc, comp = d_out.mean() * 1e3, d_gt.mean() * 1e3
            rows.append((bucket_of(len(part)), (acc + comp) / 2, acc, comp,
                         uniformity_pugan(out, seeds, area, 0.004), uniformity_pugan(out, seeds, area, 0.012)))
        by_bucket: dict[str, list[float]] = {}
        for bucket, cd, *_ in rows:
            by_bucket.setdefault(bucket, []).append(cd)
        cols = np.mean([r[1:] for r in rows], axis=0)
        print(f"{name:7s} {mode:9s} CD-L1 {cols[0]:.3f} (out->GT {cols[1]:.3f}, GT->out {cols[2]:.3f})  uniformity "
              f"{cols[3]:.4f} / {cols[4]:.4f} | " + " ".join(f"{k} {np.mean(v):.3f}" for k, v in by_bucket.items()),
              flush=True)
