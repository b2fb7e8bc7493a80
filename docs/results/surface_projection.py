"""Each output point projected onto the plane of its k nearest output points (PCA), after the final FPS:
docs/results/surface_projection.md. Run from the repository root: python docs/results/surface_projection.py 20"""

import sys

import numpy as np
from scipy.spatial import cKDTree

from model_core.data.cars import CarShards
from model_core.evaluate.completion import make_seeds, pick_test_partials
from model_core.geometry.metrics import chamfer_directions, uniformity_pugan
from model_core.geometry.sampling import farthest_point_sampling_bucket
from model_core.pipelines.completion import OUTPUT_FPS_HEIGHT, CompletionPipeline


def project(p: np.ndarray, k: int) -> np.ndarray:
    """p (N, 3), each point moved along the normal of its k neighbours' best-fit plane onto that plane."""
    neighbours = p[cKDTree(p).query(p, k=k)[1]]  # (N, k, 3), each point among its own neighbours
    centre = neighbours.mean(1)
    spread = neighbours - centre[:, None]
    normal = np.linalg.eigh(np.einsum("nki,nkj->nij", spread, spread))[1][:, :, 0]  # smallest eigenvalue's vector
    return p - ((p - centre) * normal).sum(1, keepdims=True) * normal


data = CarShards("data/cars-v1", split="val")
picks = pick_test_partials(data, int(sys.argv[1]), 0)
pipe = CompletionPipeline("models", threads=2)
print("model  k  CD-L1 x1000, output->GT, GT->output, uniformity 0.4%, 1.2%")
for name in ["s2unet", "pcn"]:
    net = pipe.models[name]
    for k in [0, 8, 16, 32]:
        rows = []
        for car, part in picks:
            _coarse, dense = net.run(part.astype(np.float32))
            out = dense[farthest_point_sampling_bucket(dense, 16384, height=OUTPUT_FPS_HEIGHT)].astype(np.float64)
            if k:
                out = project(out, k)
            gt = data.gt[car].astype(np.float64)
            seeds = make_seeds(gt, 1000, seed=car)
            area = float(data.area[car])
            acc, comp = (d.mean() * 1e3 for d in chamfer_directions(out, gt))
            rows.append(((acc + comp) / 2, acc, comp, uniformity_pugan(out, seeds, area, 0.004),
                         uniformity_pugan(out, seeds, area, 0.012)))
        print(name, k, np.round(np.mean(rows, 0), 4), flush=True)
