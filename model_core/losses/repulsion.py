"""Repulsion loss (PU-Net, Yu et al. 2018, eq. 4): pushes each generated point away from its nearest neighbours.

L_rep = mean over points i of  sum over the k nearest other points i' of  -|x_i' - x_i| * exp(-|x_i' - x_i|^2 / h^2).

Each term is most negative at distance h / sqrt(2) and flat beyond ~2h, so points closer than h / sqrt(2) are
pushed apart and points already far enough apart are left alone; pick h = sqrt(2) x the spacing you want.
Neighbours are found under no_grad (`chamfer.knn_indices`) and the distances recomputed on gathered pairs, so
no (N x N) matrix is kept for autograd.

Shapes: B batch, N points, k neighbours.
"""

from __future__ import annotations

import torch

from model_core.losses.chamfer import knn_indices


def repulsion(points: torch.Tensor, h: float, k: int = 4, chunk: int = 4096) -> torch.Tensor:
    """Per-sample repulsion loss (B,) of points (B, N, 3); needs N > k."""
    if points.ndim != 3 or points.shape[-1] != 3:
        raise ValueError(f"points: expected (B, N, 3), got {tuple(points.shape)}")
    if not k >= 1 or points.shape[1] <= k:
        raise ValueError(f"k: expected 1 <= k < N = {points.shape[1]}, got {k}")
    if not h > 0:
        raise ValueError(f"h: expected a positive length, got {h}")
    idx = knn_indices(points, points, k + 1, chunk)[..., 1:]  # (B, N, k), self excluded
    b, n, _ = idx.shape
    nbrs = torch.gather(points, 1, idx.reshape(b, n * k, 1).expand(-1, -1, 3)).reshape(b, n, k, 3)
    d = ((nbrs - points.unsqueeze(2)) ** 2).sum(-1).add(1e-12).sqrt()  # (B, N, k)
    return (-d * torch.exp(-(d**2) / h**2)).sum(-1).mean(-1)
