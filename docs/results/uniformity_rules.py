"""The uniformity target under two readings of the PU-GAN metric: docs/results/uniformity_rules.md.

The project's rule (``uniformity_pugan`` as evaluated): every one of the 1000 disks counts in the mean, a disk
with fewer than 2 points scoring 0. PU-GAN's own evaluation code (``analyze_uniform``) instead leaves out the
disks with fewer than 5 points and averages over the others (``skip_below=PUGAN_MIN_DISK_POINTS``).

Run from the repository root after the data command of docs/completion.md (data/cars-v1):
`.venv/bin/python docs/results/uniformity_rules.py 500` (all four buckets, the evaluation's draw, ~13 min) or
`.venv/bin/python docs/results/uniformity_rules.py 500 --draws 1 2 3 4 --bucket "<50"` (other draws of one bucket).
The shipped fp32 models through the pipeline's steps, the evaluation's cars, partials and GT seeds.
"""

import argparse

import numpy as np

from model_core.data.cars import CarShards
from model_core.evaluate.completion import BUCKETS, UNIFORMITY_P, bucket_of, make_seeds, pick_test_partials
from model_core.geometry.metrics import PUGAN_MIN_DISK_POINTS, uniformity_pugan
from model_core.geometry.sampling import farthest_point_sampling_bucket
from model_core.pipelines.completion import OUTPUT_FPS_HEIGHT, CompletionPipeline

N_OUT = 16384
RULES = {"project": None, "PU-GAN code": PUGAN_MIN_DISK_POINTS}


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("cars", type=int, nargs="?", default=500)
    ap.add_argument("--draws", type=int, nargs="+", default=[0])
    ap.add_argument("--bucket", default=None, help="only this input-size bucket, e.g. '<50'")
    args = ap.parse_args()
    pipe = CompletionPipeline("models", threads=2)
    data = CarShards("data/cars-v1", split="test")
    print("| draw | bucket | cars | rule | " + " | ".join(f"S2U-Net / PCN at {p * 100:.1f}%" for p in UNIFORMITY_P)
          + " | S2U-Net lower in |")
    print("|---|---|---|---|" + "---|" * len(UNIFORMITY_P) + "---|")
    for draw in args.draws:
        rows: dict[str, dict[str, list[list[float]]]] = {}  # bucket -> model -> per car [rule x p]
        for car, part in pick_test_partials(data, args.cars, draw):
            bucket = bucket_of(len(part))
            if args.bucket is not None and bucket != args.bucket:
                continue
            gt, area = data.gt[car].astype(np.float64), float(data.area[car])
            seeds = make_seeds(gt, 1000, seed=car)
            _, dense = pipe.models["s2unet"].run(part.astype(np.float32))
            outs = {"s2unet": dense[farthest_point_sampling_bucket(dense, N_OUT, height=OUTPUT_FPS_HEIGHT)],
                    "pcn": pipe.models["pcn"].run(part.astype(np.float32))[1]}
            for name, out in outs.items():
                out = out.astype(np.float64)
                rows.setdefault(bucket, {}).setdefault(name, []).append(
                    [uniformity_pugan(out, seeds, area, p, skip) for skip in RULES.values() for p in UNIFORMITY_P])
        for bucket in [b for _, _, b in BUCKETS if b in rows]:
            s, c = (np.mean(rows[bucket][m], axis=0) for m in ("s2unet", "pcn"))
            n = len(rows[bucket]["s2unet"])
            for k, rule in enumerate(RULES):
                cells, wins = [], 0
                for j in range(len(UNIFORMITY_P)):
                    a, b = s[k * len(UNIFORMITY_P) + j], c[k * len(UNIFORMITY_P) + j]
                    wins += a < b
                    cells.append(f"{a:.5f} / {b:.5f} ({(b - a) / b:+.1%})")
                print(f"| {draw} | {bucket} | {n} | {rule} | " + " | ".join(cells) + f" | {wins} of 3 |", flush=True)


if __name__ == "__main__":
    main()
