"""What the evaluation's input-size buckets hold, and what a LiDAR-only "> 1000" bucket would change
(docs/completion.md, "Held-out synthetic cars"). Run from the repository root after the data command of
docs/completion.md: `.venv/bin/python docs/results/bucket_mix.py`.

1. For the 500 test cars and the evaluation's picks (`pick_test_partials(data, 500, 0)`): how many picks per bucket
   are LiDAR scans or depth views, whole or thinned into the bucket.
2. For the first 24 "> 1000" cars whose pick is a depth view and which also have a LiDAR scan of 1000+ points: CD-L1
   x1000 of each shipped fp32 model (the pipeline, 16384 points) on the depth pick and on one such LiDAR scan.
"""

from collections import Counter

import numpy as np

from model_core.data.cars import CarShards
from model_core.evaluate.completion import BUCKETS, pick_test_partials
from model_core.geometry.metrics import chamfer_l1
from model_core.pipelines.completion import CompletionPipeline

data = CarShards("data/cars-v1", split="test")
by_car: dict[int, list[tuple[np.ndarray, int]]] = {}
for car, partial, src in data.iter_partials():
    by_car.setdefault(car, []).append((partial, src))
picks = pick_test_partials(data, 500, 0)


def kind(car: int, part: np.ndarray) -> str:
    """'lidar' / 'depth' for a stored partial, 'thinned lidar' / 'thinned depth' for a subset of the largest one."""
    for p, src in by_car[car]:
        if len(p) == len(part) and np.array_equal(p, part):
            return "lidar" if src == 0 else "depth"
    return "thinned " + ("lidar" if max(by_car[car], key=lambda t: len(t[0]))[1] == 0 else "depth")


mix = Counter((BUCKETS[i % len(BUCKETS)][2], kind(car, part)) for i, (car, part) in enumerate(picks))
kinds = ("lidar", "depth", "thinned lidar", "thinned depth")
print("| bucket | " + " | ".join(kinds) + " |")
for _, _, bucket in BUCKETS:
    print(f"| {bucket} | " + " | ".join(str(mix[bucket, k]) for k in kinds) + " |")

pipe = CompletionPipeline("models", threads=2, names=("s2unet", "pcn"))
rng = np.random.default_rng(1)
cd: dict[str, list[float]] = {}
n = 0
for i, (car, part) in enumerate(picks):
    if BUCKETS[i % len(BUCKETS)][2] != ">1000" or kind(car, part) != "depth":
        continue
    lidar = [p for p, src in by_car[car] if src == 0 and len(p) >= 1000]
    if not lidar:
        continue
    scan = lidar[int(rng.integers(len(lidar)))]
    gt = data.gt[car].astype(np.float64)
    for model in ("s2unet", "pcn"):
        for tag, x in (("depth pick", part), ("LiDAR scan", scan)):
            out = pipe.complete(x, None, model=model, num_points=16384).points
            cd.setdefault(f"{model}, {tag}", []).append(chamfer_l1(out, gt) * 1e3)
    n += 1
    if n == 24:
        break
print(f"\n{n} '> 1000' cars, CD-L1 x1000:", {k: round(float(np.mean(v)), 2) for k, v in cd.items()})
