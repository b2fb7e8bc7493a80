"""Point-cloud metrics: Chamfer (L1 / L2), F-score, exact EMD, PU-GAN uniformity, NUC, fidelity.

All distances are Euclidean and computed with cKDTree (no dense ``(N, M)`` matrix, except the exact EMD).
Results are plain floats in the cloud's units; scaling for reports (x1000 for CD-L1, x10^4 for CD-L2) is the
caller's job. ``N`` and ``M`` are the two clouds' sizes, ``S`` the number of seeds (disks).
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np
from scipy.optimize import linear_sum_assignment
from scipy.spatial import cKDTree

from model_core.geometry.validation import as_metric_points, as_rng, check_count, check_positive

__all__ = [
    "nearest_distances",
    "chamfer_l1",
    "chamfer_l2",
    "FScore",
    "fscore",
    "emd_exact",
    "EMD_MAX_POINTS",
    "uniformity_pugan",
    "PUGAN_MIN_DISK_POINTS",
    "nuc",
    "uniformity_seeds",
    "fidelity",
]

EMD_MAX_POINTS = 2048


def nearest_distances(src: np.ndarray, dst: np.ndarray) -> np.ndarray:
    """``(N,)`` distance from every ``src (N, 3)`` point to its nearest ``dst (M, 3)`` point."""
    s = as_metric_points(src, "src")
    d = as_metric_points(dst, "dst")
    return cKDTree(d).query(s, k=1)[0]


def _two_way(a, b) -> tuple[np.ndarray, np.ndarray]:
    """(distance from each point of a to b, from each point of b to a), unsquared: the two Chamfer directions."""
    a = as_metric_points(a, "a")
    b = as_metric_points(b, "b")
    return cKDTree(b).query(a, k=1)[0], cKDTree(a).query(b, k=1)[0]


chamfer_directions = _two_way


def chamfer_l1(a: np.ndarray, b: np.ndarray) -> float:
    """CD-L1 (PCN): ``(mean_a min_b |a - b| + mean_b min_a |b - a|) / 2``, unsquared.

    ``a (N, 3)``, ``b (M, 3)``."""
    d_ab, d_ba = _two_way(a, b)
    return float((d_ab.mean() + d_ba.mean()) / 2.0)


def chamfer_l2(a: np.ndarray, b: np.ndarray) -> float:
    """CD-L2 (PCN): ``mean_a min_b |a - b|^2 + mean_b min_a |b - a|^2`` (sum of the two means, no 1/2)."""
    d_ab, d_ba = _two_way(a, b)
    return float((d_ab**2).mean() + (d_ba**2).mean())


class FScore(NamedTuple):
    f: float
    precision: float  # share of predicted points within threshold of a GT point
    recall: float  # share of GT points within threshold of a predicted point


def fscore(pred: np.ndarray, gt: np.ndarray, threshold: float) -> FScore:
    """F-score at ``threshold`` (a distance <= threshold counts as a match).

    ``pred (M, 3)``, ``gt (N, 3)``. ``f = 0`` when precision and recall are both 0.
    """
    pred = as_metric_points(pred, "pred")
    gt = as_metric_points(gt, "gt")
    threshold = check_positive(threshold, "threshold")
    precision = float((cKDTree(gt).query(pred, k=1)[0] <= threshold).mean())
    recall = float((cKDTree(pred).query(gt, k=1)[0] <= threshold).mean())
    f = 0.0 if precision + recall == 0 else 2.0 * precision * recall / (precision + recall)
    return FScore(f=f, precision=precision, recall=recall)


def emd_exact(a: np.ndarray, b: np.ndarray) -> float:
    """Exact EMD: mean Euclidean (unsquared) distance of the optimal one-to-one matching (Hungarian).

    ``a`` and ``b`` are ``(N, 3)`` with the same ``N <= 2048`` (subsample first; 2048 takes ~0.3 s).
    This is the evaluation EMD; the approx-match EMD used in training overestimates it by 24-37%.
    """
    a = as_metric_points(a, "a")
    b = as_metric_points(b, "b")
    if len(a) != len(b):
        raise ValueError(f"b: expected as many points as a ({len(a)}), got {len(b)}; subsample to equal N")
    if len(a) > EMD_MAX_POINTS:
        raise ValueError(f"a: expected at most {EMD_MAX_POINTS} points for exact EMD, got {len(a)}")
    cost = np.sqrt(((a[:, None, :] - b[None, :, :]) ** 2).sum(axis=-1))  # (N, N)
    rows, cols = linear_sum_assignment(cost)
    return float(cost[rows, cols].mean())


def _disk_members(pred, seeds, area, p) -> tuple[np.ndarray, list[list[int]], float]:
    pred = as_metric_points(pred, "pred", min_points=2)
    seeds = as_metric_points(seeds, "seeds")
    area = check_positive(area, "area")
    p = check_positive(p, "p")
    if p >= 1:
        raise ValueError(f"p: expected a fraction in (0, 1), got {p}")
    radius = math.sqrt(area * p / math.pi)
    n_hat = p * len(pred)  # the expected count per disk, which both metrics divide by
    if not (radius > 0 and math.isfinite(radius) and n_hat >= 1e-12):
        raise ValueError(f"area, p: expected a disk of positive radius and expected count, got area {area:g}, "
                         f"p {p:g} (radius {radius:g}, {n_hat:g} of the {len(pred)} points expected in it)")
    return pred, cKDTree(pred).query_ball_point(seeds, r=radius), radius


PUGAN_MIN_DISK_POINTS = 5  # PU-GAN's evaluation code (analyze_uniform) skips disks with fewer points


def uniformity_pugan(pred: np.ndarray, seeds: np.ndarray, area: float, p: float,
                     skip_below: int | None = None) -> float:
    """PU-GAN uniformity (lower is more uniform), with **Euclidean balls** instead of geodesic disks.

    ``pred (M, 3)`` the cloud to judge, ``seeds (S, 3)`` disk centres on the GT surface (PU-GAN: S = 1000, see
    :func:`uniformity_seeds`), ``area`` the GT surface area, ``p`` the disk's share of it (0.004 ... 0.012).
    For each seed i: ``r = sqrt(area p / pi)``, ``S_i`` = pred points within ``r`` (a ball, an accepted
    substitute for a geodesic disk on point clouds, REFERENCES.md "Uniformity"), ``n_hat = p M``,
    ``imbalance_i = (|S_i| - n_hat)^2 / n_hat``, ``d_hat = sqrt(2 pi r^2 / (sqrt(3) |S_i|))`` (hexagonal
    packing), ``clutter_i`` = mean over the points of ``S_i`` of ``(d_NN - d_hat)^2 / d_hat`` with ``d_NN``
    the nearest-neighbour distance *within* ``S_i``. ``U = mean_i(imbalance_i * clutter_i)``. PU-GAN's paper
    writes both aggregations as sums; we average (over points and over disks, as REFERENCES.md states) so the
    value does not grow with ``S`` or the disk population. Disks with fewer than 2 points have no
    nearest-neighbour spacing: their clutter is 0, so they contribute nothing (their imbalance still shows in
    :func:`nuc`), but they count in the mean.

    ``skip_below=k`` is the rule of PU-GAN's own evaluation code instead (``analyze_uniform``, with
    k = ``PUGAN_MIN_DISK_POINTS`` = 5): disks with fewer than k points are left out, and the mean is over the
    others (0 when none is left). A disk with 2-4 points, at a hole in the cloud, scores high under the default
    rule and not at all under PU-GAN's; docs/results/uniformity_rules.md measures what this changes.
    """
    pred, members, radius = _disk_members(pred, seeds, area, p)
    if skip_below is not None:
        skip_below = check_count(skip_below, "skip_below", minimum=2)
    n_hat = p * len(pred)
    scores = np.zeros(len(members))
    kept = np.ones(len(members), dtype=bool)
    for i, idx in enumerate(members):
        n = len(idx)
        if skip_below is not None and n < skip_below:
            kept[i] = False
            continue
        if n < 2:
            continue
        local = pred[idx]
        d_nn = cKDTree(local).query(local, k=2)[0][:, 1]
        d_hat = math.sqrt(2.0 * math.pi * radius**2 / (math.sqrt(3.0) * n))
        clutter = float(((d_nn - d_hat) ** 2 / d_hat).mean())
        scores[i] = (n - n_hat) ** 2 / n_hat * clutter
    return float(scores[kept].mean()) if kept.any() else 0.0


def nuc(pred: np.ndarray, seeds: np.ndarray, area: float, p: float) -> float:
    """PU-Net's normalised uniformity coefficient: std over disks of ``n_i / (M p)`` (Euclidean balls, radius
    ``sqrt(area p / pi)`` around ``seeds (S, 3)``; population std, ``ddof = 0``). ``pred (M, 3)``."""
    pred, members, _ = _disk_members(pred, seeds, area, p)
    counts = np.array([len(m) for m in members], dtype=np.float64)
    return float((counts / (len(pred) * p)).std())


def uniformity_seeds(
    gt_points: np.ndarray,
    n_seeds: int = 1000,
    seed: int | np.random.Generator | None = 0,
    method: str = "fps",
) -> np.ndarray:
    """``(S, 3)`` disk centres on the GT: farthest point sampling (``method="fps"``, start drawn from
    ``seed``) or a random subset (``"random"``). ``S = min(n_seeds, N)``."""
    gt = as_metric_points(gt_points, "gt_points")
    n_seeds = check_count(n_seeds, "n_seeds", 1)
    rng = as_rng(seed)
    if method == "fps":
        from model_core.geometry.sampling import farthest_point_sampling

        start = int(rng.integers(0, len(gt)))
        return gt[farthest_point_sampling(gt, n_seeds, start_index=start)]
    if method == "random":
        return gt[rng.choice(len(gt), size=min(n_seeds, len(gt)), replace=False)]
    raise ValueError(f"method: expected 'fps' or 'random', got {method!r}")


def fidelity(inputs: np.ndarray, outputs: np.ndarray) -> float:
    """Fidelity (GRNet / PoinTr on KITTI): mean over ``inputs (N, 3)`` of the squared distance to the nearest
    ``outputs (M, 3)`` point. 0 when the output contains the input."""
    x = as_metric_points(inputs, "inputs")
    y = as_metric_points(outputs, "outputs")
    # an unbalanced, non-compact tree: same exact distances, built ~25% faster (the tree is used for one query)
    tree = cKDTree(y, balanced_tree=False, compact_nodes=False)
    return float((tree.query(x, k=1)[0] ** 2).mean())
