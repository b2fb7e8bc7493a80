"""S2U-Net (sparse-to-uniform vehicle completion): PCN encoder + coarse FC decoder + PU-GAN up-down-up expansion.

paper §3 and REFERENCES.md §1. Leaves first: grid codes, grouped self-attention, up / down feature operators, the
up-down-up unit, then the full network. Farthest point sampling from P*r dense points to 16384 happens outside
the network (in the pipeline), so the ONNX graph stays small.

Shapes: B batch, N input points, P coarse points, r up-ratio, C feature channels, M = P * r dense points.
Dense point m = p * r + j is copy j of coarse point p.

What this project added to the paper's network (two branches the shipped model has, several tried and not shipped,
the widening of a trained expansion) is in `model_core.nets.s2unet_branches`, switched on by `S2UNetConfig` fields.

Attention is never a dense map over all M points (16k x 16k ~ 1 GB per sample): each coarse point's r copies
attend to each other, a (r x r) map per group; context between coarse points enters through the kNN edge
features and the global shape feature that every per-point feature carries.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass

import torch
import torch.nn.functional as F
from torch import nn

from model_core.nets.checks import check_cloud
from model_core.nets.pcn import CoarseDecoder, PointNetEncoder, select_points


@dataclass(frozen=True)
class S2UNetConfig:
    num_coarse: int = 1024  # P
    up_ratio: int = 18  # r >= 16 so that P * r >= 16384 distinct points
    latent: int = 1024  # global feature width
    channels: int = 64  # C, width of the expansion features
    knn: int = 8  # coarse points in each local edge feature: the point itself and its knn - 1 nearest
    grid_scale: float = 0.2  # 2-D codes in [-scale, scale]^2 (PU-GAN)
    offset_scale: float = 0.1  # offsets are tanh-bounded to this radius around the coarse point
    refine: int = 0  # width of the coarse-point refinement branch (0 = off, the paper's network; see CoarseRefine)
    head_context: int = 0  # width of the per-patch context of the output head (0 = off, the paper's; HeadContext)
    fold_head: int = 0  # width of the per-point folding MLP added to the output head (0 = off, the paper's; FoldHead)
    local_input: int = 0  # width of the observed-points feature of each coarse point (0 = off, the paper's; LocalInput)
    local_input_k: int = 8  # input points it looks at per coarse point
    thickness: float = 0.0  # bound on each patch's learned half-thickness (0 = off, the paper's; PatchThickness)
    neighbours: int = 0  # neighbouring patches each dense point attends over (0 = off, the paper's; NeighbourAttention)
    neighbour_dim: int = 16  # width of that attention's queries, keys and values
    neighbour_scale: float = 0.02  # length unit of its relative positions (about twice the dense points' spacing)

    @property
    def num_dense(self) -> int:
        return self.num_coarse * self.up_ratio


def grid_shape(r: int) -> tuple[int, int]:
    """The most square a x b grid with a * b = r, a <= b."""
    a = int(math.sqrt(r))
    while r % a:
        a -= 1
    return a, r // a


def grid_codes(r: int, scale: float) -> torch.Tensor:
    """(2, r) 2-D codes on the most square a x b grid with a*b = r (PU-GAN's gen_grid); code j is row j // b."""
    a, b = grid_shape(r)
    gx, gy = torch.meshgrid(torch.linspace(-scale, scale, a), torch.linspace(-scale, scale, b), indexing="ij")
    return torch.stack([gx.reshape(-1), gy.reshape(-1)], dim=0)


def pointwise(conv: nn.Conv1d, x: torch.Tensor) -> torch.Tensor:
    """Apply a 1x1 Conv1d's weights to every point of a (B, C, P, r) tensor: one GEMM over all P*r points."""
    return F.conv2d(x, conv.weight.unsqueeze(-1), conv.bias)  # (B, C_out, P, r)


class GroupAttention(nn.Module):
    """SAGAN self-attention within each coarse point's r copies: x (B, C, P, r) -> (B, C, P, r).

    f, g at C/4 and h at C channels; beta = softmax(g^T f) is an (r x r) map per group; gamma starts at 0.
    """

    def __init__(self, c: int) -> None:
        super().__init__()
        self.f = nn.Conv1d(c, max(c // 4, 1), 1)
        self.g = nn.Conv1d(c, max(c // 4, 1), 1)
        self.h = nn.Conv1d(c, c, 1)
        self.gamma = nn.Parameter(torch.zeros(1))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        f, g, h = pointwise(self.f, x), pointwise(self.g, x), pointwise(self.h, x)  # (B, C/4|C/4|C, P, r)
        beta = torch.softmax(g.permute(0, 2, 3, 1) @ f.permute(0, 2, 1, 3), dim=-1)  # (B, P, r, r)
        out = h.permute(0, 2, 1, 3) @ beta.transpose(2, 3)  # (B, P, C, r)
        return self.gamma * out.permute(0, 2, 1, 3) + x  # (B, C, P, r)


class UpFeature(nn.Module):
    """PU-GAN up_block: duplicate each point feature r times, append a grid code, attend within the r copies.

    Layers: 1x1 conv + ReLU on [feature (C) | code (2)] -> C (`mix`); group attention at C; 1x1 convs C -> 2C -> C
    with ReLUs (PU-GAN's 256 -> 128). Unlike PU-GAN, whose attention reads the (C + 2)-wide concatenation directly,
    `mix` comes first: being linear, it splits into a per-point part (computed once per coarse point, before
    duplication) and a per-copy part (r values), which is what keeps it cheap.
    """

    def __init__(self, c: int, r: int, grid_scale: float) -> None:
        super().__init__()
        self.r = r
        self.register_buffer("codes", grid_codes(r, grid_scale), persistent=False)
        self.mix = nn.Sequential(nn.Conv1d(c + 2, c, 1), nn.ReLU())  # on [feature (C) | code (2)]
        self.attention = GroupAttention(c)
        self.out = nn.Sequential(nn.Conv1d(c, 2 * c, 1), nn.ReLU(), nn.Conv1d(2 * c, c, 1), nn.ReLU())

    def forward(self, feat: torch.Tensor) -> torch.Tensor:
        c = feat.shape[1]
        w = self.mix[0].weight[:, :, 0]  # (C, C+2)
        per_point = F.conv1d(feat, w[:, :c, None], self.mix[0].bias)  # (B, C, P)
        per_copy = w[:, c:] @ self.codes  # (C, r)
        x = torch.relu(per_point.unsqueeze(3) + per_copy.unsqueeze(0).unsqueeze(2))  # (B, C, P, r)
        x = self.attention(x)  # (B, C, P, r)
        x = torch.relu(pointwise(self.out[0], x))  # (B, 2C, P, r)
        return torch.relu(pointwise(self.out[2], x))  # (B, C, P, r)


class DownFeature(nn.Module):
    """PU-GAN down_block: regroup the r copies of each point into one (r*C)-wide feature and reduce it to C.

    The regrouping + 1x1 conv is done as one (1 x r) convolution over the copies, with no transpose.
    """

    def __init__(self, c: int, r: int) -> None:
        super().__init__()
        self.reduce = nn.Sequential(nn.Conv1d(r * c, 2 * c, 1), nn.ReLU(), nn.Conv1d(2 * c, c, 1), nn.ReLU())

    def forward(self, dense: torch.Tensor) -> torch.Tensor:
        _, c, _, r = dense.shape
        first = self.reduce[0]
        # input channel j*C + c of the regrouped feature is channel c of copy j
        w = first.weight.view(-1, r, c).permute(0, 2, 1).unsqueeze(2)  # (2C, C, 1, r)
        x = torch.relu(F.conv2d(dense, w, first.bias).squeeze(3))  # (B, 2C, P)
        return self.reduce[3](self.reduce[2](x))  # (B, C, P)


class UpDownUp(nn.Module):
    """L = conv(F); H0 = up(L); E0 = down(H0) - L; H1 = up'(E0); out = H0 + H1 (B, C, P, r)."""

    def __init__(self, c: int, r: int, grid_scale: float) -> None:
        super().__init__()
        self.pre = nn.Sequential(nn.Conv1d(c, c, 1), nn.ReLU())
        self.up0 = UpFeature(c, r, grid_scale)
        self.down = DownFeature(c, r)
        self.up1 = UpFeature(c, r, grid_scale)

    def forward(self, feat: torch.Tensor) -> torch.Tensor:
        low = self.pre(feat)  # (B, C, P)
        h0 = self.up0(low)  # (B, C, P, r)
        e0 = self.down(h0) - low  # (B, C, P)
        return h0 + self.up1(e0)  # (B, C, P, r)


class CoarseFeatures(nn.Module):
    """Per-coarse-point features: [xyz | projected global feature | max over kNN edge features] -> C.

    The k = `knn` neighbours of a coarse point are the k nearest coarse points, the point itself included (its own
    edge feature is [xyz | 0]).
    """

    def __init__(self, cfg: S2UNetConfig) -> None:
        super().__init__()
        c = cfg.channels
        self.k = min(cfg.knn, cfg.num_coarse)
        self.global_proj = nn.Linear(cfg.latent, 2 * c)
        self.edge = nn.Sequential(nn.Conv2d(6, c, 1), nn.ReLU(), nn.Conv2d(c, c, 1))
        self.fuse = nn.Sequential(
            nn.Conv1d(3 + 2 * c + c, 2 * c, 1), nn.ReLU(), nn.Conv1d(2 * c, c, 1), nn.ReLU()
        )

    def forward(
        self, coarse: torch.Tensor, feature: torch.Tensor, subset: torch.Tensor | None
    ) -> torch.Tensor:
        b = coarse.shape[0]
        seeds = select_points(coarse, subset)  # (B, P', 3)
        k = self.k
        d = torch.cdist(seeds, coarse)  # (B, P', P)
        idx = d.topk(k, dim=2, largest=False).indices  # (B, P', K)
        # one flat gather of P'*K rows (not a (B, P', P, 3) expansion of the coarse cloud)
        flat = idx.reshape(b, -1, 1).expand(-1, -1, 3)  # (B, P'*K, 3)
        nbrs = torch.gather(coarse, 1, flat).view(b, seeds.shape[1], k, 3)  # (B, P', K, 3)
        centre = seeds.unsqueeze(2).expand_as(nbrs)  # (B, P', K, 3)
        edge = torch.cat([centre, nbrs - centre], dim=3).permute(0, 3, 1, 2)  # (B, 6, P', K)
        local = self.edge(edge).max(dim=3).values  # (B, C, P')
        glob = self.global_proj(feature).unsqueeze(2).expand(-1, -1, seeds.shape[1])  # (B, 2C, P')
        return self.fuse(torch.cat([seeds.transpose(1, 2), glob, local], dim=1))  # (B, C, P')


class S2UNet(nn.Module):
    """points (B, N, 3) -> (coarse (B, P, 3), dense (B, P*r, 3)), canonical object frame; FPS to 16384 is outside."""

    def __init__(self, cfg: S2UNetConfig = S2UNetConfig()) -> None:
        super().__init__()
        self.cfg = cfg
        c = cfg.channels
        self.encoder = PointNetEncoder(cfg.latent)
        self.coarse = CoarseDecoder(cfg.latent, cfg.num_coarse)
        self.features = CoarseFeatures(cfg)
        self.expand = UpDownUp(c, cfg.up_ratio, cfg.grid_scale)
        self.head = nn.Sequential(nn.Conv2d(c, 64, 1), nn.ReLU(), nn.Conv2d(64, 3, 1))
        # the branches added here (none in the paper's network; refine and head_context in the shipped one):
        # s2unet_branches.py (imported here, not at the top: it imports this module's leaves)
        from model_core.nets import s2unet_branches as b

        self.refine = b.CoarseRefine(c, cfg.latent, cfg.refine) if cfg.refine else None
        self.context = b.HeadContext(c, cfg.latent, cfg.head_context, 64) if cfg.head_context else None
        self.fold = b.FoldHead(c, cfg.latent, cfg.fold_head) if cfg.fold_head else None
        self.local = b.LocalInput(c, cfg.local_input, cfg.local_input_k, 64) if cfg.local_input else None
        self.thick = b.PatchThickness(c, cfg.up_ratio, cfg.thickness) if cfg.thickness else None
        self.neighbours = (b.NeighbourAttention(c, cfg.neighbours, cfg.neighbour_dim, 64, cfg.neighbour_scale)
                           if cfg.neighbours else None)

    def forward(self, points: torch.Tensor, coarse_subset: torch.Tensor | None = None):
        """`coarse_subset` (P',) or (B, P') int64 expands only those coarse points (training on a budget,
        `select_points`); None = all. With the neighbour attention, training also runs the patches of the subset's
        neighbours (without gradient), so the subset's output equals the same rows of the full expansion. A bad
        `points` shape or dtype is a ValueError naming it."""
        check_cloud("points", points, 3, self.coarse.fc[0].weight.dtype)
        feature = self.encoder(points)  # (B, latent)
        coarse = self.coarse(feature)  # (B, P, 3)
        seeds, feat, h, raw = self._patches(points, feature, coarse, coarse_subset)
        if self.neighbours is not None:
            raw = raw + self._neighbour_term(points, feature, coarse, coarse_subset, seeds, h, raw)
        dense = self._place(seeds, raw)  # (B, P', r, 3)
        if self.thick is not None:
            dense = dense + self.thick(dense, feat)  # (B, P', r, 3)
        return coarse, dense.reshape(points.shape[0], -1, 3)  # (B, P'*r, 3)

    def _place(self, seeds: torch.Tensor, raw: torch.Tensor) -> torch.Tensor:
        """Dense points (B, P', r, 3): the raw offsets (B, 3, P', r), tanh-bounded, around their coarse points."""
        return seeds.unsqueeze(2) + (self.cfg.offset_scale * torch.tanh(raw)).permute(0, 2, 3, 1)

    def _patches(self, points: torch.Tensor, feature: torch.Tensor, coarse: torch.Tensor,
                 subset: torch.Tensor | None) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
        """The patches of the coarse points `subset` (None = all): their (refined) coarse points (B, P', 3),
        features (B, C, P'), expanded features (B, C, P', r) and the head's raw offsets (B, 3, P', r)."""
        seeds = select_points(coarse, subset)  # (B, P', 3)
        feat = self.features(coarse, feature, subset)  # (B, C, P')
        head_local = None
        if self.local is not None:
            feat_local, head_local = self.local(seeds, points)
            feat = feat + feat_local  # (B, C, P')
        if self.refine is not None:
            seeds = seeds + self.refine(seeds, feat, feature)  # (B, P', 3)
        h = self.expand(feat)  # (B, C, P', r)
        hidden = self.head[0](h)  # (B, 64, P', r)
        if head_local is not None:
            hidden = hidden + head_local
        if self.context is not None:
            hidden = hidden + self.context(seeds, feat, feature)
        raw = self.head[2](self.head[1](hidden))  # (B, 3, P', r)
        if self.fold is not None:
            raw = raw + self.fold(h, seeds, feat, feature)  # (B, 3, P', r)
        return seeds, feat, h, raw

    def _neighbour_term(self, points: torch.Tensor, feature: torch.Tensor, coarse: torch.Tensor,
                        subset: torch.Tensor | None, seeds: torch.Tensor, h: torch.Tensor,
                        raw: torch.Tensor) -> torch.Tensor:
        """NeighbourAttention's term for the raw offsets (B, 3, P', r) of the patches `subset`."""
        nearest = self.neighbours.nearest(coarse, subset)  # (B, P', k) into the coarse points
        dense = self._place(seeds, raw)  # (B, P', r, 3), pass one
        if subset is None:  # every patch is there: the keys are rows of the queries' own tensors
            return self.neighbours(h, dense, seeds, h, dense, nearest)
        b, p, k = nearest.shape
        with torch.no_grad():  # the neighbours' patches, only to be looked at
            key_seeds, _, key_h, key_raw = self._patches(points, feature, coarse, nearest.reshape(b, p * k))
            key_dense = self._place(key_seeds, key_raw)  # (B, P'k, r, 3)
        index = torch.arange(p * k, device=raw.device).view(1, p, k).expand(b, -1, -1)
        return self.neighbours(h, dense, seeds, key_h, key_dense, index)

    def config_dict(self) -> dict:
        return {"arch": "s2unet", **asdict(self.cfg)}
