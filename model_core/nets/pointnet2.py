"""PointNet++ SSG building blocks (Qi et al. 2017) as plain tensor ops, exportable to ONNX and fast on a CPU.

Leaves first: pairwise distances, gathers, ball query, grouping, 3-NN inverse-distance interpolation, then the set
abstraction (SA) and feature propagation (FP) layers. Nothing here needs a CUDA extension.

**Farthest point sampling is not in the graph.** FPS unrolls into thousands of ONNX nodes (REFERENCES.md §4), so
every SA layer takes its centres as given: the caller computes one FPS over the input outside the graph
(``model_core.geometry.sampling``) and passes its indices. Running FPS on an FPS-ordered set, from its first point,
returns a prefix of it (the next global pick maximises the distance to the points already chosen over *all*
points, hence also over the subset), so the centres of every later SA layer are a prefix of the previous layer's
points: SA2 = the first 1024 of SA1's 2048 centres, and so on. :class:`SetAbstraction` therefore takes its centres
as the first ``num_centres`` points of its input.

Layouts: coordinates channel-last ``(B, N, 3)``, features channel-first ``(B, C, N)`` (Conv1d/Conv2d layout, as in
VoteNet). Shapes: B batch, N reference points, M centres / query points, K neighbours, C channels.
"""

from __future__ import annotations

import torch
from torch import nn


def square_distance(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """(B, M, 3), (B, N, 3) -> (B, M, N) squared distances |a|^2 - 2 a.b + |b|^2 as one matmul.

    The terms ride along as extra coordinates, [a, |a|^2, 1] . [-2b, 1, |b|^2], so the (M, N) matrix is written
    once (the ball query over the raw input is the most expensive step of the detector). Float32 rounding is about
    1e-7 * |p|^2 and the result can be slightly negative: callers centre the points first (see ball_query).
    """
    aa = (a * a).sum(-1, keepdim=True)  # (B, M, 1)
    bb = (b * b).sum(-1, keepdim=True)  # (B, N, 1)
    left = torch.cat([a, aa, torch.ones_like(aa)], dim=2)  # (B, M, 5)
    right = torch.cat([-2.0 * b, torch.ones_like(bb), bb], dim=2)  # (B, N, 5)
    return torch.bmm(left, right.transpose(1, 2))  # (B, M, N)


def gather_points(xyz: torch.Tensor, idx: torch.Tensor) -> torch.Tensor:
    """xyz (B, N, 3), idx (B, M) int64 -> (B, M, 3)."""
    return torch.gather(xyz, 1, idx.unsqueeze(-1).expand(-1, -1, xyz.shape[2]))


def gather_features(features: torch.Tensor, idx: torch.Tensor) -> torch.Tensor:
    """features (B, C, N), idx (B, M) or (B, M, K) int64 -> (B, C, M) or (B, C, M, K)."""
    b, c = features.shape[0], features.shape[1]
    flat = idx.reshape(b, 1, -1).expand(b, c, -1)  # (B, C, M*K)
    return torch.gather(features, 2, flat).reshape(b, c, *idx.shape[1:])


def _ball_query_chunk(xyz: torch.Tensor, centres: torch.Tensor, radius: float, k: int, nearest: bool) -> torch.Tensor:
    d2 = square_distance(centres, xyz)  # (B, m, N')
    r2 = radius * radius
    if nearest:
        vals, pos = d2.topk(k, dim=2, largest=False, sorted=True)  # (B, m, K) ascending distance
        hit = vals <= r2
        first = pos[:, :, :1]  # the nearest point, inside or not
    else:
        order = torch.cumsum(torch.ones_like(d2[:1, :1]), dim=2) - 1.0  # (1, 1, N'): 0, 1, ..., N'-1, exact in float
        n = order[:, :, -1:] + 1.0  # (1, 1, 1) = N', a tensor so that the ONNX graph stays dynamic in N
        key = torch.where(d2 <= r2, order, n)  # (B, m, N'): the index if inside, else N'
        vals, pos = key.topk(k, dim=2, largest=False, sorted=True)  # (B, m, K): hits first, ascending index
        hit = vals < n
        first = torch.where(hit[:, :, :1], pos[:, :, :1], torch.zeros_like(pos[:, :, :1]))  # empty ball -> 0
    return torch.where(hit, pos, first)  # pad with the first hit


def ball_query(
    xyz: torch.Tensor, centres: torch.Tensor, radius: float, k: int, chunk: int = 256, nearest: bool = False
) -> torch.Tensor:
    """The first ``k`` points (by index) within ``radius`` of each centre, padded with the first hit.

    As VoteNet's CUDA ``ball_query``: indices ascending, a point at exactly ``radius`` counts, a ball with fewer
    than ``k`` hits repeats its first hit (duplicates do not change a max-pool), an empty ball gets index 0 in
    every slot (in the networks every centre is one of the reference points, so no ball is empty). ``k`` may
    exceed ``N``. With ``nearest=True`` the ``k`` *nearest* points inside the ball are taken instead, in ascending
    distance (as ``geometry.sampling.ball_query``; an empty ball gets the nearest point): independent of the
    point order and about 1.5x faster (one elementwise pass fewer over the distance matrix), but for a dense
    cloud the group shrinks to the k nearest neighbours instead of a subset spread over the ball.

    Built from one distance matrix (a single matmul) and one ``topk`` (over the key ``index if inside else N``),
    in chunks of ``chunk`` centres: memory O(B * chunk * N). ``k`` far dummy points are appended to the
    reference set so that ``topk`` always has ``k`` candidates; they are never inside a ball. Points are
    centred on the reference mean first, which keeps float32 rounding near the radius at about
    1e-7 * (scene extent)^2.

    Args:
        xyz: (B, N, 3) reference points, N >= 1; centres: (B, M, 3); radius > 0; k >= 1.
    Returns:
        (B, M, K) int64 indices into ``xyz``.
    """
    origin = xyz.mean(dim=1, keepdim=True)  # (B, 1, 3)
    xyz, centres = xyz - origin, centres - origin
    far = torch.full_like(xyz[:, :1], 1e4).expand(-1, k, -1)  # (B, K, 3) dummies, d^2 ~ 3e8 from any centre
    xyz = torch.cat([xyz, far], dim=1)  # (B, N + K, 3)
    m = centres.shape[1]
    parts = [_ball_query_chunk(xyz, centres[:, s : s + chunk], radius, k, nearest) for s in range(0, m, chunk)]
    return parts[0] if len(parts) == 1 else torch.cat(parts, dim=1)


def group(
    xyz: torch.Tensor,
    features: torch.Tensor | None,
    centres: torch.Tensor,
    idx: torch.Tensor,
    radius: float,
    normalize_xyz: bool = True,
) -> torch.Tensor:
    """Grouped local coordinates (relative to the centre, divided by ``radius`` if ``normalize_xyz``) + features.

    xyz (B, N, 3), features (B, C, N) or None, centres (B, M, 3), idx (B, M, K) -> (B, 3 + C, M, K).
    """
    b, m, k = idx.shape
    local = gather_points(xyz, idx.reshape(b, m * k)).reshape(b, m, k, 3) - centres.unsqueeze(2)  # (B, M, K, 3)
    if normalize_xyz:
        local = local / radius
    local = local.permute(0, 3, 1, 2)  # (B, 3, M, K)
    if features is None:
        return local
    return torch.cat([local, gather_features(features, idx)], dim=1)  # (B, 3 + C, M, K)


def three_nn_interpolate(unknown: torch.Tensor, known: torch.Tensor, features: torch.Tensor) -> torch.Tensor:
    """Inverse-distance weighted mean of the features of the 3 nearest known points (PointNet++ FP).

    weights = 1 / (d + 1e-8), normalised, with d the Euclidean distance, as in VoteNet. Distances are computed
    from coordinate differences (not the matmul form), so a query that coincides with a known point gets exactly
    that point's feature up to 1e-8 relative weight.

    Args:
        unknown: (B, N, 3) query points; known: (B, M, 3) with M >= 3; features: (B, C, M).
    Returns:
        (B, C, N).
    """
    d2 = (unknown.unsqueeze(2) - known.unsqueeze(1)).pow(2).sum(-1)  # (B, N, M)
    d2, idx = d2.topk(3, dim=2, largest=False, sorted=True)  # (B, N, 3)
    w = 1.0 / (d2.sqrt() + 1e-8)
    w = w / w.sum(dim=2, keepdim=True)  # (B, N, 3)
    return (gather_features(features, idx) * w.unsqueeze(1)).sum(-1)  # (B, C, N)


def shared_mlp_2d(widths: tuple[int, ...]) -> nn.Sequential:
    """1x1 Conv2d + BatchNorm2d + ReLU per layer over (B, C, M, K); widths = (C_in, C_1, ..., C_out)."""
    layers: list[nn.Module] = []
    for cin, cout in zip(widths[:-1], widths[1:], strict=True):
        layers += [nn.Conv2d(cin, cout, 1, bias=False), nn.BatchNorm2d(cout), nn.ReLU()]
    return nn.Sequential(*layers)


def shared_mlp_1d(widths: tuple[int, ...]) -> nn.Sequential:
    """1x1 Conv1d + BatchNorm1d + ReLU per layer over (B, C, N); widths = (C_in, C_1, ..., C_out)."""
    layers: list[nn.Module] = []
    for cin, cout in zip(widths[:-1], widths[1:], strict=True):
        layers += [nn.Conv1d(cin, cout, 1, bias=False), nn.BatchNorm1d(cout), nn.ReLU()]
    return nn.Sequential(*layers)


class SetAbstraction(nn.Module):
    """SSG set abstraction: centres -> ball query -> group [local xyz / radius | features] -> MLP -> max over K.

    ``centres`` are given (FPS outside the graph); by default they are the first ``num_centres`` input points,
    which is exact when the input is FPS-ordered (see the module docstring).
    """

    def __init__(
        self,
        num_centres: int,
        radius: float,
        k: int,
        in_channels: int,
        mlp: tuple[int, ...],
        chunk: int = 256,
        nearest: bool = False,
    ) -> None:
        super().__init__()
        self.num_centres, self.radius, self.k, self.chunk, self.nearest = num_centres, radius, k, chunk, nearest
        self.mlp = shared_mlp_2d((in_channels + 3, *mlp))

    def forward(
        self, xyz: torch.Tensor, features: torch.Tensor | None, centres: torch.Tensor | None = None
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """xyz (B, N, 3), features (B, C, N) or None, centres (B, M, 3) or None -> (centres, (B, C_out, M))."""
        if centres is None:
            centres = xyz[:, : self.num_centres]  # (B, M, 3), FPS prefix
        idx = ball_query(xyz, centres, self.radius, self.k, self.chunk, self.nearest)  # (B, M, K)
        grouped = group(xyz, features, centres, idx, self.radius)  # (B, 3 + C, M, K)
        return centres, self.mlp(grouped).max(dim=3).values  # (B, C_out, M)


class FeaturePropagation(nn.Module):
    """FP: 3-NN interpolate the coarse features onto the fine points, concat the fine features, shared MLP."""

    def __init__(self, in_channels: int, mlp: tuple[int, ...]) -> None:
        super().__init__()
        self.mlp = shared_mlp_1d((in_channels, *mlp))

    def forward(
        self, fine_xyz: torch.Tensor, coarse_xyz: torch.Tensor, fine_feat: torch.Tensor, coarse_feat: torch.Tensor
    ) -> torch.Tensor:
        """fine_xyz (B, N, 3), coarse_xyz (B, M, 3), fine_feat (B, C1, N), coarse_feat (B, C2, M) -> (B, C_out, N)."""
        up = three_nn_interpolate(fine_xyz, coarse_xyz, coarse_feat)  # (B, C2, N)
        return self.mlp(torch.cat([up, fine_feat], dim=1))  # (B, C_out, N)
