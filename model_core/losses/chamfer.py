"""Chamfer distance in torch for training, without a dense (N x M) matrix kept for autograd.

Nearest neighbours are found under `no_grad` in row chunks (memory O(chunk * M)); the distances of the matched
pairs are then recomputed with autograd on gathered points (memory O(N + M)). The gradient equals that of the dense
formulation, because the argmin is piecewise constant.

Shapes: B batch, N points of `a`, M points of `b`.
"""

from __future__ import annotations

import torch


def knn_indices(a: torch.Tensor, b: torch.Tensor, k: int, chunk: int = 4096) -> torch.Tensor:
    """For each point of a (B, N, 3), the indices into b (B, M, 3) of its k nearest points, nearest first:
    (B, N, k) int64, found under no_grad in row chunks (memory O(chunk * M))."""
    out = []
    with torch.no_grad():
        for s in range(0, a.shape[1], chunk):
            d = torch.cdist(a[:, s : s + chunk], b)  # (B, chunk, M)
            out.append(d.argmin(dim=2, keepdim=True) if k == 1 else d.topk(k, dim=2, largest=False).indices)
    return torch.cat(out, dim=1)


def nearest_indices(a: torch.Tensor, b: torch.Tensor, chunk: int = 4096) -> torch.Tensor:
    """For each point of a (B, N, 3), the index into b (B, M, 3) of its nearest point: (B, N) int64."""
    return knn_indices(a, b, 1, chunk)[..., 0]


def _gather(points: torch.Tensor, idx: torch.Tensor) -> torch.Tensor:
    return torch.gather(points, 1, idx.unsqueeze(-1).expand(-1, -1, 3))  # (B, N, 3)


def chamfer_halves(a: torch.Tensor, b: torch.Tensor, squared: bool = False) -> tuple[torch.Tensor, torch.Tensor]:
    """The two halves of the Chamfer distance, per sample: (mean_a min|a-b|, mean_b min|b-a|), each (B,); squared
    distances with squared=True. For a point cloud `a` against its ground truth `b` they are accuracy (a -> b) and
    completeness (b -> a)."""
    if a.ndim != 3 or b.ndim != 3 or a.shape[-1] != 3 or b.shape[-1] != 3 or a.shape[0] != b.shape[0]:
        raise ValueError(f"a, b: expected (B, N, 3) and (B, M, 3), got {tuple(a.shape)} and {tuple(b.shape)}")
    d_ab = ((a - _gather(b, nearest_indices(a, b))) ** 2).sum(-1)  # (B, N)
    d_ba = ((b - _gather(a, nearest_indices(b, a))) ** 2).sum(-1)  # (B, M)
    if squared:
        return d_ab.mean(1), d_ba.mean(1)
    eps = 1e-12  # sqrt has an infinite gradient at 0
    return (d_ab + eps).sqrt().mean(1), (d_ba + eps).sqrt().mean(1)


def chamfer(a: torch.Tensor, b: torch.Tensor, squared: bool = False) -> torch.Tensor:
    """Per-sample Chamfer distance (B,).

    squared=False: CD-L1 = (mean_a min|a-b| + mean_b min|b-a|) / 2 (PCN convention);
    squared=True: CD-L2 = mean_a min|a-b|^2 + mean_b min|b-a|^2.
    """
    ab, ba = chamfer_halves(a, b, squared)
    return ab + ba if squared else (ab + ba) / 2
