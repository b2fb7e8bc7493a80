"""Quick comparison of completion *checkpoints* (PyTorch, before export) on a held-out split.

Used to choose training settings on the **validation** split (docs/completion.md, "Stage 2"), so that the test
split is only read by the final evaluation (`python -m model_core.evaluate completion`). Per checkpoint and
input-size bucket: CD-L1 x1000 of the output (FPS to 16384 points, as the pipeline does) and of the coarse cloud,
its two directions (accuracy: output -> GT, completeness: GT -> output, mean unsquared distances x1000), and PU-GAN
uniformity at p = 0.4% and 1.2%.

    python -m model_core.evaluate checkpoints runs/a/last.pt runs/b/last.pt --data data/cars-v1 --split val --cars 60
"""

from __future__ import annotations

import numpy as np

from model_core.evaluate.completion import OUTPUT_POINTS, bucket_of, pick_test_partials, summarise
from model_core.geometry.metrics import chamfer_directions, chamfer_l1, uniformity_pugan, uniformity_seeds
from model_core.geometry.sampling import farthest_point_sampling_bucket

METRICS = ("cd_l1", "out_to_gt", "gt_to_out", "coarse_cd_l1", "uniformity_0.4%", "uniformity_1.2%")


def compare(checkpoints: list[str], data_dir: str, split: str = "val", n_cars: int = 60,
            max_input_points: int = 4096) -> dict[str, dict[str, dict[str, float]]]:
    """{checkpoint: {bucket or 'all': {metric: mean}}} over one partial per car (the evaluation's picks)."""
    import torch

    from model_core.data.cars import CarShards
    from model_core.train.completion import load_checkpoint

    if not checkpoints:
        raise ValueError("checkpoints: expected at least one checkpoint path")
    data = CarShards(data_dir, split=split)
    picks = pick_test_partials(data, n_cars, 0)
    nets = {c: load_checkpoint(c)[0] for c in checkpoints}
    rows: dict[str, list[dict]] = {c: [] for c in checkpoints}
    for car, partial in picks:
        gt, area = data.gt[car].astype(np.float64), float(data.area[car])
        seeds = uniformity_seeds(gt, 1000, seed=car)
        x = partial if len(partial) <= max_input_points else partial[
            farthest_point_sampling_bucket(partial, max_input_points)]
        for c, net in nets.items():
            with torch.inference_mode():
                coarse, dense = net(torch.from_numpy(np.asarray(x, np.float32))[None])
            out = dense[0].numpy()
            if len(out) > OUTPUT_POINTS:
                out = out[farthest_point_sampling_bucket(out, OUTPUT_POINTS)]
            to_gt, to_out = chamfer_directions(out, gt)
            rows[c].append({"bucket": bucket_of(len(partial)), "n": len(partial),
                            "cd_l1": (to_gt.mean() + to_out.mean()) / 2 * 1e3,
                            "out_to_gt": float(to_gt.mean()) * 1e3, "gt_to_out": float(to_out.mean()) * 1e3,
                            "coarse_cd_l1": chamfer_l1(coarse[0].numpy(), gt) * 1e3,
                            "uniformity_0.4%": uniformity_pugan(out, seeds, area, 0.004),
                            "uniformity_1.2%": uniformity_pugan(out, seeds, area, 0.012)})
    return summarise(rows)


def markdown(result: dict[str, dict[str, dict[str, float]]]) -> str:
    lines = ["| checkpoint | bucket | n | " + " | ".join(METRICS) + " |", "|---" * (3 + len(METRICS)) + "|"]
    for c, per in result.items():
        for g, m in per.items():
            lines.append(f"| {c} | {g} | {m['count']} | " + " | ".join(f"{m[k]:.4g}" for k in METRICS) + " |")
    return "\n".join(lines)
