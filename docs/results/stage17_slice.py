"""Stage 17's picture (docs/img/completion_stage17_slice.png): 2 cm slices across four validation cars.

The shipped S2U-Net (C = 64) and PCN (the stage-4 pair in models/), and stage 17's S2U-Net (C = 96, trained from
scratch on the same recipe, runs/s2unet_c96s_v4 from docs/results/stage17.sh), beside the ground truth. The cars are
those of the stage-6 to stage-11 slice pictures. Run from the repository root (about 20 s):

    .venv/bin/python docs/results/stage17_slice.py
"""

import matplotlib
import numpy as np
import onnxruntime as ort
import torch

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402

from model_core.data.cars import CarShards  # noqa: E402
from model_core.evaluate.completion import pick_test_partials  # noqa: E402
from model_core.geometry.sampling import farthest_point_sampling_bucket  # noqa: E402
from model_core.train.completion import load_checkpoint  # noqa: E402


def onnx_dense(path: str):
    session = ort.InferenceSession(path, providers=["CPUExecutionProvider"])
    return lambda partial: session.run(["dense"], {"points": partial[None]})[0][0]


def torch_dense(path: str):
    net = load_checkpoint(path)[0].eval()

    def run(partial: np.ndarray) -> np.ndarray:
        with torch.inference_mode():
            return net(torch.from_numpy(partial)[None])[1][0].numpy()

    return run


runs = {"S2U-Net shipped (C = 64)": onnx_dense("models/s2unet.onnx"),
        "S2U-Net stage 17 (C = 96)": torch_dense("runs/s2unet_c96s_v4/last.pt"),
        "PCN shipped": onnx_dense("models/pcn.onnx")}
data = CarShards("data/cars-v1", split="val")
picks = pick_test_partials(data, 60, 0)
cars = [picks[i] for i in (0, 1, 2, 7)]
fig, axes = plt.subplots(len(cars), len(runs) + 1, figsize=(3.0 * (len(runs) + 1), 2.6 * len(cars)))
for r, (car, partial) in enumerate(cars):
    partial = partial.astype(np.float32)
    outs = []
    for dense in runs.values():
        d = dense(partial)
        outs.append(d[farthest_point_sampling_bucket(d, 16384, height=6)] if len(d) > 16384 else d)
    for c, (name, cloud) in enumerate(zip([*runs, "ground truth"], [*outs, data.gt[car]], strict=True)):
        cut = cloud[np.abs(cloud[:, 0] - 0.1) < 0.01]  # a 2 cm slice across the car, 0.1 ahead of its centre
        ax = axes[r, c]
        ax.scatter(cut[:, 2], cut[:, 1], s=0.6, c="k", linewidths=0)
        ax.set_aspect("equal")
        ax.set_xlim(-0.3, 0.3)
        ax.set_ylim(-0.25, 0.25)
        ax.set_xticks([])
        ax.set_yticks([])
        ax.set_title(f"car {car}: {name}" if c == 0 else name, fontsize=8)
fig.tight_layout()
fig.savefig("docs/img/completion_stage17_slice.png", dpi=110)
print("wrote docs/img/completion_stage17_slice.png")
