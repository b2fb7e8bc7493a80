"""Two checks on the shipped S2U-Net's patches: docs/completion_experiments.md, "Two more checks". Run from the
repository root after `.venv/bin/python -m model_core.data cars --count 1 --val 60 --test 1 --out /tmp/cars-val
--workers 2` (the first 60 validation cars of data/cars-v1).

1. Does the tanh bound on the offsets (`S2UNetConfig.offset_scale`) hold the patches back? The shipped network's
   weights are rebuilt from models/s2unet.onnx (`_onnx_state`) and |tanh(raw offset)| is read on 12 cars.
2. Do the patches cover the space between coarse points, or leave holes? Patch radius (largest distance of a copy
   from its patch's mean) against the distance to the nearest other coarse point, and the ground-truth points left
   far from every output point, on 20 cars, for S2U-Net (after the pipeline's FPS) and PCN.
"""

import numpy as np
import torch
from scipy.spatial import cKDTree

from model_core.data.cars import CarShards
from model_core.evaluate.completion import pick_test_partials
from model_core.geometry.sampling import farthest_point_sampling_bucket
from model_core.pipelines.completion import OUTPUT_FPS_HEIGHT, CompletionPipeline
from model_core.train.completion import _onnx_state, build_model

data = CarShards("/tmp/cars-val", split="val")
picks = pick_test_partials(data, 60, 0)

state, cfg = _onnx_state("models/s2unet.onnx")
net = build_model("s2unet", cfg).eval()
net.load_state_dict(state)
bounded = []
for _car, part in picks[:12]:
    x = torch.from_numpy(part.astype(np.float32))[None]
    with torch.no_grad():
        feature = net.encoder(x)
        _seeds, _feat, _h, raw = net._patches(x, feature, net.coarse(feature), None)
    bounded.append(torch.tanh(raw).abs().flatten().numpy())
t = np.concatenate(bounded)
print("|tanh(raw offset)| quantiles 50 / 90 / 99 / 99.9%:", np.quantile(t, [0.5, 0.9, 0.99, 0.999]).round(3),
      f"share above 0.9: {(t > 0.9).mean():.4f}; bound {net.cfg.offset_scale}")

pipe = CompletionPipeline("models", threads=2)
rows: dict[str, list[tuple[float, ...]]] = {"s2unet": [], "pcn": []}
for car, part in picks[:20]:
    gt = data.gt[car].astype(np.float64)
    for name in rows:
        coarse, dense = pipe.models[name].run(part.astype(np.float32))
        g = dense.reshape(coarse.shape[0], -1, 3)
        radius = np.linalg.norm(g - g.mean(axis=1, keepdims=True), axis=2).max(axis=1)
        spacing = cKDTree(coarse).query(coarse, k=2)[0][:, 1]
        out = dense if name == "pcn" else dense[farthest_point_sampling_bucket(dense, 16384, height=OUTPUT_FPS_HEIGHT)]
        d_gt = cKDTree(out).query(gt)[0]
        rows[name].append((np.median(radius), np.median(spacing), np.median(radius / spacing),
                           np.median(d_gt) * 1e3, np.quantile(d_gt, 0.9) * 1e3, (d_gt > 0.03).mean() * 100))
for name, r in rows.items():
    a = np.mean(r, axis=0)
    print(f"{name}: patch radius {a[0]:.4f}, nearest coarse point {a[1]:.4f}, radius / spacing {a[2]:.2f}; "
          f"GT -> output median {a[3]:.2f}, 90th percentile {a[4]:.2f} (x1e-3); GT points > 0.03 away {a[5]:.2f}%")
