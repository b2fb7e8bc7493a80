"""Does S2U-Net's narrowest uniformity win (p = 0.4%, inputs under 50 points: 0.02823 vs PCN's 0.02843) survive
another draw of the inputs? docs/results/uniformity_draws.md.

Run from the repository root after the data command of docs/completion.md (data/cars-v1):
`.venv/bin/python docs/results/uniformity_draws.py 0 1 2 3 4`. The shipped fp32 models through the pipeline's
own steps (ONNX Runtime, FPS to 16384), the cars of the evaluation's "<50" bucket (every 4th of the 500 test cars,
`pick_test_partials`), the same GT seeds per car as the evaluation (`make_seeds(gt, 1000, seed=car)`). Draw 0 is
the evaluation's own pick of each car's partial (it must give back results/completion.json's numbers); draw k
picks another partial of the same cars (`pick_test_partials(..., seed=k)`).
"""

import sys

import numpy as np

from model_core.data.cars import CarShards
from model_core.evaluate.completion import BUCKETS, UNIFORMITY_P, make_seeds, pick_test_partials
from model_core.geometry.metrics import chamfer_l1, uniformity_pugan
from model_core.geometry.sampling import farthest_point_sampling_bucket
from model_core.pipelines.completion import OUTPUT_FPS_HEIGHT, CompletionPipeline

N_OUT, N_CARS = 16384, 500
LO, HI, NAME = BUCKETS[0]  # the "<50" bucket


def main(draws: list[int]) -> None:
    pipe = CompletionPipeline("models", threads=2)
    data = CarShards("data/cars-v1", split="test")
    print(f"bucket {NAME}; per draw: cars, mean input points, then per model CD-L1 x1000 and uniformity at p = "
          + " / ".join(f"{p * 100:.1f}%" for p in UNIFORMITY_P))
    for draw in draws:
        rows: dict[str, list[list[float]]] = {"s2unet": [], "pcn": []}
        sizes = []
        for car, part in pick_test_partials(data, N_CARS, draw):
            if not LO <= len(part) <= HI:
                continue
            gt, area = data.gt[car].astype(np.float64), float(data.area[car])
            seeds = make_seeds(gt, 1000, seed=car)
            sizes.append(len(part))
            _, dense = pipe.models["s2unet"].run(part.astype(np.float32))
            outs = {"s2unet": dense[farthest_point_sampling_bucket(dense, N_OUT, height=OUTPUT_FPS_HEIGHT)],
                    "pcn": pipe.models["pcn"].run(part.astype(np.float32))[1]}
            for name, out in outs.items():
                out = out.astype(np.float64)
                rows[name].append([chamfer_l1(out, gt) * 1e3]
                                  + [uniformity_pugan(out, seeds, area, p) for p in UNIFORMITY_P])
        line = [f"draw {draw}: {len(sizes)} cars, {np.mean(sizes):.1f} points"]
        for name, r in rows.items():
            m = np.mean(r, axis=0)
            line.append(f"{name} {m[0]:.2f} " + " / ".join(f"{u:.5f}" for u in m[1:]))
        s, p = np.mean(rows["s2unet"], axis=0), np.mean(rows["pcn"], axis=0)
        line.append("S2U-Net lower at " + ", ".join(f"{q * 100:.1f}%: {'yes' if a < b else 'NO'} ({(b - a) / b:+.1%})"
                                                    for q, a, b in zip(UNIFORMITY_P, s[1:], p[1:], strict=True)))
        print(" | ".join(line), flush=True)


if __name__ == "__main__":
    main([int(a) for a in sys.argv[1:]] or [0])
