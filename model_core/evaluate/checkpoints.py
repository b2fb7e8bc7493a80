"""Quick comparison of completion *checkpoints* (PyTorch, before export) on a held-out split.

Used to choose training settings on the **validation** split (docs/completion.md, "Stage 2"), so that the test
split is only read by the final evaluation (`python -m model_core.evaluate completion`). Per checkpoint and
input-size bucket: CD-L1 x1000 of the output (FPS to 16384 points, as the pipeline does) and of the coarse cloud,
its two directions (accuracy: output -> GT, completeness: GT -> output, mean unsquared distances x1000), and PU-GAN
uniformity at p = 0.4% and 1.2%. Where the completeness goes: `gt_to_out_seen` / `gt_to_out_unseen`, over the
ground-truth points within 2 cm of an input point (the observed part of the car) and over those more than 10 cm
from every input point (the part the network has to invent). Two facts about the shape of the output: `spacing`,
the mean distance from an output point to its nearest other output point (x1000; a cloud spread over more surface
has a larger one), and `patch_thickness`, the mean over coarse points of sqrt(smallest / largest eigenvalue) of the
covariance of that point's copies (0 for a flat patch, 1 for a round blob).

    python -m model_core.evaluate checkpoints runs/a/last.pt runs/b/last.pt --data data/cars-v1 --split val --cars 60

`--split-patches 0.002 0.003` adds, per checkpoint and half-thickness, a row for the output with every patch split
at test time into two layers that far either side of its plane (`split_patches`; stage 6 in
docs/completion_experiments.md). `--merge-input` adds a row per checkpoint for the output with the observed points
added to it before the final FPS (`merge_input`; stage 7 there). `input_to_out` is the mean distance from an input
point to the nearest output point (x1000, unsquared like the other directions; the real-car `fidelity` is its
squared form).
"""

from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree

from model_core.evaluate.completion import OUTPUT_POINTS, bucket_of, pick_test_partials, summarise
from model_core.geometry.metrics import chamfer_directions, chamfer_l1, uniformity_pugan, uniformity_seeds
from model_core.geometry.sampling import farthest_point_sampling_bucket
from model_core.pipelines.completion import OUTPUT_FPS_HEIGHT

METRICS = ("cd_l1", "out_to_gt", "gt_to_out", "gt_to_out_seen", "gt_to_out_unseen", "coarse_cd_l1",
           "uniformity_0.4%", "uniformity_1.2%", "spacing", "patch_thickness", "input_to_out")
MERGE = "merge"  # the variant key of `merge_input`
SEEN, UNSEEN = 0.02, 0.10  # canonical units (the car is 1 long)


def patch_thickness(dense: np.ndarray, num_coarse: int) -> float:
    """Mean sqrt(smallest / largest covariance eigenvalue) of each coarse point's copies; dense (P * r, 3) with copy
    j of coarse point p at row p * r + j."""
    if num_coarse < 1 or len(dense) % num_coarse:
        raise ValueError(f"dense: expected a multiple of num_coarse = {num_coarse} rows, got {len(dense)}")
    g = dense.reshape(num_coarse, -1, 3).astype(np.float64)
    g = g - g.mean(axis=1, keepdims=True)
    ev = np.linalg.eigvalsh(np.einsum("pri,prj->pij", g, g) / g.shape[1])  # ascending, (P, 3)
    return float(np.mean(np.sqrt(np.clip(ev[:, 0], 0, None) / np.maximum(ev[:, 2], 1e-20))))


def split_patches(dense: np.ndarray, num_coarse: int, half: float) -> np.ndarray:
    """Copy j of each coarse point moved by +-half (`checkerboard` over the grid of copies) along its patch's normal
    (`patch_normals`): what `S2UNetConfig.thickness` learns, applied at test time. dense (P * r, 3) with copy j of
    coarse point p at row p * r + j, laid out like the grid codes."""
    import torch

    from model_core.nets.s2unet_branches import checkerboard, patch_normals

    if num_coarse < 1 or len(dense) % num_coarse:
        raise ValueError(f"dense: expected a multiple of num_coarse = {num_coarse} rows, got {len(dense)}")
    g = torch.from_numpy(np.asarray(dense, np.float64).reshape(num_coarse, -1, 3))  # (P, r, 3)
    shift = half * checkerboard(g.shape[1]).double()[None, :, None] * patch_normals(g)[:, None]
    return (g + shift).reshape(-1, 3).numpy()


def merge_input(dense: np.ndarray, points: np.ndarray) -> np.ndarray:
    """The network's dense output with the observed points appended: (M + N, 3), for the final FPS to choose from
    (what MSN-style completion networks do; not S2U-Net's or PCN's own output)."""
    if dense.ndim != 2 or dense.shape[1] != 3 or points.ndim != 2 or points.shape[1] != 3:
        raise ValueError(f"dense, points: expected (M, 3) and (N, 3) arrays, got {dense.shape} and {points.shape}")
    return np.concatenate([dense, points.astype(dense.dtype)])


def compare(checkpoints: list[str], data_dir: str, split: str = "val", n_cars: int = 60,
            max_input_points: int = 4096, split_halves: tuple[float, ...] = (),
            merge: bool = False) -> dict[str, dict[str, dict[str, float]]]:
    """{checkpoint: {bucket or 'all': {metric: mean}}} over one partial per car (the evaluation's picks); with
    `split_halves`, also {f"{checkpoint} split {mm} mm": ...} per half-thickness (`split_patches`); with `merge`,
    also {f"{checkpoint} merge input": ...} (`merge_input`)."""
    import torch

    from model_core.data.cars import CarShards
    from model_core.geometry.validation import check_count
    from model_core.train.checks import check_dataset
    from model_core.train.completion import load_checkpoint

    if not checkpoints:
        raise ValueError("checkpoints: expected at least one checkpoint path")
    check_count(n_cars, "n_cars")
    nets = {c: load_checkpoint(c)[0] for c in checkpoints}  # every checkpoint checked before the data are read
    check_dataset(data_dir, (split,), "cars")
    data = CarShards(data_dir, split=split)
    picks = pick_test_partials(data, n_cars, 0)
    keys = ([(c, None) for c in checkpoints] + [(c, h) for c in checkpoints for h in split_halves]
            + [(c, MERGE) for c in checkpoints if merge])
    rows: dict[str, list[dict]] = {_key(c, h): [] for c, h in keys}
    for car, partial in picks:
        gt, area = data.gt[car].astype(np.float64), float(data.area[car])
        seeds = uniformity_seeds(gt, 1000, seed=car)
        to_input = cKDTree(partial).query(gt)[0]  # (G,)
        seen, unseen = to_input < SEEN, to_input > UNSEEN
        x = partial if len(partial) <= max_input_points else partial[
            farthest_point_sampling_bucket(partial, max_input_points)]
        outputs = {}
        for c, net in nets.items():
            with torch.inference_mode():
                outputs[c] = net(torch.from_numpy(np.asarray(x, np.float32))[None])
        for c, variant in keys:
            coarse, dense = outputs[c]
            out = dense[0].numpy()
            if variant == MERGE:
                out = merge_input(out, x)
            elif variant is not None:
                out = split_patches(out, coarse.shape[1], variant)
            shape = {} if variant == MERGE else {"patch_thickness": patch_thickness(out, coarse.shape[1])}
            row = rows[_key(c, variant)]
            if len(out) > OUTPUT_POINTS:
                out = out[farthest_point_sampling_bucket(out, OUTPUT_POINTS, height=OUTPUT_FPS_HEIGHT)]
            to_gt, to_out = chamfer_directions(out, gt)
            tree = cKDTree(out)
            row.append({"bucket": bucket_of(len(partial)), "n": len(partial),
                        "cd_l1": (to_gt.mean() + to_out.mean()) / 2 * 1e3,
                        "out_to_gt": float(to_gt.mean()) * 1e3, "gt_to_out": float(to_out.mean()) * 1e3,
                        "coarse_cd_l1": chamfer_l1(coarse[0].numpy(), gt) * 1e3,
                        "uniformity_0.4%": uniformity_pugan(out, seeds, area, 0.004),
                        "uniformity_1.2%": uniformity_pugan(out, seeds, area, 0.012),
                        "spacing": float(tree.query(out, k=2)[0][:, 1].mean()) * 1e3,
                        "input_to_out": float(tree.query(x)[0].mean()) * 1e3, **shape})
            for key, part in (("gt_to_out_seen", seen), ("gt_to_out_unseen", unseen)):
                if part.any():  # else left out of this car's row (summarise averages the rows that have it)
                    row[-1][key] = float(to_out[part].mean()) * 1e3
    return summarise(rows)


def _key(checkpoint: str, variant: float | str | None) -> str:
    """The row name of a checkpoint's output as it is (None), split by +-variant (a float) or merged (MERGE)."""
    if variant == MERGE:
        return f"{checkpoint} merge input"
    return checkpoint if variant is None else f"{checkpoint} split {variant * 1e3:g} mm"


def markdown(result: dict[str, dict[str, dict[str, float]]]) -> str:
    lines = ["| checkpoint | bucket | n | " + " | ".join(METRICS) + " |", "|---" * (3 + len(METRICS)) + "|"]
    for c, per in result.items():
        for g, m in per.items():
            cells = " | ".join(f"{m[k]:.4g}" if k in m else "-" for k in METRICS)
            lines.append(f"| {c} | {g} | {m['count']} | {cells} |")
    return "\n".join(lines)
