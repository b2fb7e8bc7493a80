"""S2U-Net (sparse-to-uniform vehicle completion): PCN encoder + coarse FC decoder + PU-GAN up-down-up expansion.

paper §3 and REFERENCES.md §1. Leaves first: grid codes, grouped self-attention, up / down feature operators, the
up-down-up unit, then the full network. Farthest point sampling from P*r dense points to 16384 happens outside
the network (in the pipeline), so the ONNX graph stays small.

Shapes: B batch, N input points, P coarse points, r up-ratio, C feature channels, M = P * r dense points.
Dense point m = p * r + j is copy j of coarse point p.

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

from model_core.nets.pcn import CoarseDecoder, PointNetEncoder, select_points


@dataclass(frozen=True)
class S2UNetConfig:
    num_coarse: int = 1024  # P
    up_ratio: int = 18  # r >= 16 so that P * r >= 16384 distinct points
    latent: int = 1024  # global feature width
    channels: int = 64  # C, width of the expansion features
    knn: int = 8  # neighbours among coarse points for the local edge feature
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


def checkerboard(r: int) -> torch.Tensor:
    """(r,) +1 / -1 in a checkerboard over the grid of the r grid codes (neighbouring copies get opposite signs)."""
    a, b = grid_shape(r)
    rows, cols = torch.meshgrid(torch.arange(a), torch.arange(b), indexing="ij")
    return ((rows + cols) % 2 * 2 - 1).reshape(r).float()


def patch_normals(patches: torch.Tensor) -> torch.Tensor:
    """Unit normals (..., 3) of patches (..., r, 3) whose copies are laid out like the grid codes: the cross product
    of the patch's two grid directions (mean last-minus-first column and row of copies); no eigen-decomposition,
    so it exports to ONNX."""
    a, b = grid_shape(patches.shape[-2])
    g = patches.reshape(*patches.shape[:-2], a, b, 3)
    u = (g[..., -1, :, :] - g[..., 0, :, :]).mean(dim=-2)  # (..., 3), along the grid's columns
    v = (g[..., :, -1, :] - g[..., :, 0, :]).mean(dim=-2)  # (..., 3), along its rows
    n = u[..., [1, 2, 0]] * v[..., [2, 0, 1]] - u[..., [2, 0, 1]] * v[..., [1, 2, 0]]
    return n / (n.norm(dim=-1, keepdim=True) + 1e-12)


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

    The first layer acts on [feature | code]; being linear, it splits into a per-point part (computed once per
    coarse point, before duplication) and a per-copy part (r values), which is what keeps it cheap.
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
    """Per-coarse-point features: [xyz | projected global feature | max over kNN edge features] -> C."""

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


class CoarseRefine(nn.Module):
    """One shift per coarse point, shared by its r copies: [xyz | feature (C) | global code] -> width -> width -> 3.

    Not in the paper (docs/completion.md, stage 3): S2U-Net's expansion sees the 1024-d shape code only through a
    2C-wide projection, while PCN's folding MLP sees all of it at every output point; this branch gives the
    expansion a wide path to move whole patches onto the surface, at the cost of 1024 points x width^2 per sample.
    The per-sample part of the first layer is computed once per sample; the last layer starts at zero, so a
    network that grows this branch computes exactly what it computed before.
    """

    def __init__(self, c: int, latent: int, width: int) -> None:
        super().__init__()
        self.local = nn.Conv1d(3 + c, width, 1)
        self.glob = nn.Linear(latent, width, bias=False)
        self.hidden = nn.Conv1d(width, width, 1)
        self.out = nn.Conv1d(width, 3, 1)
        nn.init.zeros_(self.out.weight)
        nn.init.zeros_(self.out.bias)

    def forward(self, seeds: torch.Tensor, feat: torch.Tensor, code: torch.Tensor) -> torch.Tensor:
        """seeds (B, P', 3), feat (B, C, P'), code (B, latent) -> shift (B, P', 3)."""
        x = torch.relu(self.local(torch.cat([seeds.transpose(1, 2), feat], dim=1)) + self.glob(code).unsqueeze(2))
        return self.out(torch.relu(self.hidden(x))).transpose(1, 2)  # (B, P', 3)


class HeadContext(nn.Module):
    """A per-patch term added to the output head's hidden layer: [xyz | feature (C) | global code] -> width -> 64.

    Not in the paper (docs/completion.md, stage 4): CoarseRefine moves a patch as a whole; this lets the wide
    context change the *shape* of each patch (the head's hidden units of all r copies of a coarse point are shifted
    alike, before the ReLU). Per coarse point, so its cost is 1024 x width x (C + 67) per sample; the last layer
    starts at zero, so a network grown by it computes exactly what it computed before.
    """

    def __init__(self, c: int, latent: int, width: int, hidden: int) -> None:
        super().__init__()
        self.local = nn.Conv1d(3 + c, width, 1)
        self.glob = nn.Linear(latent, width, bias=False)
        self.out = nn.Conv1d(width, hidden, 1)
        nn.init.zeros_(self.out.weight)
        nn.init.zeros_(self.out.bias)

    def forward(self, seeds: torch.Tensor, feat: torch.Tensor, code: torch.Tensor) -> torch.Tensor:
        """seeds (B, P', 3), feat (B, C, P'), code (B, latent) -> (B, hidden, P', 1), broadcast over the r copies."""
        x = torch.relu(self.local(torch.cat([seeds.transpose(1, 2), feat], dim=1)) + self.glob(code).unsqueeze(2))
        return self.out(x).unsqueeze(3)


class FoldHead(nn.Module):
    """A second, deeper output head for every dense point: [expanded feature (C) | patch context] -> width -> width
    -> 3, added to the head's raw offsets before the tanh bound.

    Not in the paper (docs/completion_experiments.md, stage 5): PU-GAN's head (C -> 64 -> 3) regresses each copy's
    offset from its C-wide expanded feature alone, where PCN's folding MLP regresses it at 512 channels from the whole
    shape code. This gives S2U-Net's copies a folding-sized MLP on top of the up-down-up features; the patch context
    ([xyz | feature | global code] -> width, per coarse point) is added to its first layer, broadcast over the r copies.
    Per dense point, so it costs P * r * width * (C + width) per sample; the last layer starts at zero, so a network
    grown by it computes exactly what it computed before.
    """

    def __init__(self, c: int, latent: int, width: int) -> None:
        super().__init__()
        self.point = nn.Conv1d(c, width, 1)
        self.local = nn.Conv1d(3 + c, width, 1, bias=False)
        self.glob = nn.Linear(latent, width, bias=False)
        self.hidden = nn.Conv1d(width, width, 1)
        self.out = nn.Conv1d(width, 3, 1)
        nn.init.zeros_(self.out.weight)
        nn.init.zeros_(self.out.bias)

    def forward(self, h: torch.Tensor, seeds: torch.Tensor, feat: torch.Tensor, code: torch.Tensor) -> torch.Tensor:
        """h (B, C, P', r), seeds (B, P', 3), feat (B, C, P'), code (B, latent) -> raw offsets (B, 3, P', r)."""
        patch = self.local(torch.cat([seeds.transpose(1, 2), feat], dim=1)) + self.glob(code).unsqueeze(2)
        x = torch.relu(pointwise(self.point, h) + patch.unsqueeze(3))  # (B, width, P', r)
        return pointwise(self.out, torch.relu(pointwise(self.hidden, x)))  # (B, 3, P', r)


class LocalInput(nn.Module):
    """What the input shows near each coarse point: its k nearest input points, relative to it, through a shared
    MLP 3 -> 64 -> width and a max-pool; added to the expansion's per-point feature (width -> C) and to the output
    head's hidden layer (width -> 64, broadcast over the r copies).

    Not in the paper (docs/completion_experiments.md, stage 6): everywhere else S2U-Net (like PCN) sees the observed
    points only through the 1024-d global code, so a patch on the observed part of the car cannot place itself on the
    points it lies on. Inputs with fewer than k points are padded with copies of their first point, ranked after every
    real point (a max-pool ignores duplicates), so any number of points from 1 up works. Both output layers start at
    zero, so a network grown by this branch computes exactly what it computed before.
    """

    def __init__(self, c: int, width: int, k: int, hidden: int) -> None:
        super().__init__()
        self.k = k
        self.mlp = nn.Sequential(nn.Conv2d(3, 64, 1), nn.ReLU(), nn.Conv2d(64, width, 1))
        self.to_feat = nn.Conv1d(width, c, 1)
        self.to_head = nn.Conv1d(width, hidden, 1)
        for layer in (self.to_feat, self.to_head):
            nn.init.zeros_(layer.weight)
            nn.init.zeros_(layer.bias)

    def forward(self, seeds: torch.Tensor, points: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """seeds (B, P', 3), points (B, N, 3) -> (feature term (B, C, P'), head term (B, hidden, P', 1))."""
        b, p, k = seeds.shape[0], seeds.shape[1], self.k
        padded = torch.cat([points, points[:, :1].expand(-1, k, -1)], dim=1)  # (B, N + k, 3)
        d = torch.cat([torch.cdist(seeds, points), torch.cdist(seeds, points[:, :1]).expand(-1, -1, k) + 1e4], dim=2)
        idx = d.topk(k, dim=2, largest=False).indices  # (B, P', k): real points first, pads only when N < k
        nbrs = torch.gather(padded, 1, idx.reshape(b, -1, 1).expand(-1, -1, 3)).view(b, p, k, 3)
        rel = (nbrs - seeds.unsqueeze(2)).permute(0, 3, 1, 2)  # (B, 3, P', k)
        local = self.mlp(rel).max(dim=3).values  # (B, width, P')
        return self.to_feat(local), self.to_head(local).unsqueeze(3)


class PatchThickness(nn.Module):
    """Splits each patch into two interleaved layers: copy j moves by +s or -s (a checkerboard over the grid codes)
    along the patch's normal, with s = bound * tanh(a 1x1 conv of the patch's feature), learned per patch.

    Not in the paper (docs/completion_experiments.md, stage 6): PU-GAN's copies of a coarse point form a flat sheet laid
    out like their grid codes, and a network that does not know exactly where the surface is gains Chamfer distance by
    spreading points across its uncertainty, which a sheet can only do in its own plane (splitting the sheets into two
    layers at test time, `model_core.evaluate.checkpoints.split_patches`, lowers CD-L1). The normal is `patch_normals`.
    The conv starts at zero, so a network grown by it computes exactly what it computed before.
    """

    def __init__(self, c: int, r: int, bound: float) -> None:
        super().__init__()
        self.bound = bound
        self.scale = nn.Conv1d(c, 1, 1)
        nn.init.zeros_(self.scale.weight)
        nn.init.zeros_(self.scale.bias)
        self.register_buffer("sign", checkerboard(r).reshape(1, 1, r, 1), persistent=False)

    def forward(self, dense: torch.Tensor, feat: torch.Tensor) -> torch.Tensor:
        """dense (B, P', r, 3), feat (B, C, P') -> the shift of every copy, (B, P', r, 3)."""
        s = self.bound * torch.tanh(self.scale(feat)).transpose(1, 2)  # (B, P', 1)
        return (s * patch_normals(dense)).unsqueeze(2) * self.sign


class NeighbourAttention(nn.Module):
    """Every dense point attends over the copies of the k nearest *other* coarse points' patches, where they were
    placed by the head (pass one), and moves by what it sees: a term added to the head's raw offsets.

    Not in the paper (docs/completion_experiments.md, stage 14). PU-GAN attends over all expanded points; the group
    attention above only sees a point's own r copies, which share one feature and differ only by their grid code, and
    the trained network left it unused (gamma ~1e-4). This is REFERENCES.md's other local form: the keys are the
    k * r copies of neighbouring patches, so a patch can see where its neighbours put their points (the gaps between
    patches are where S2U-Net trails PCN). Logits are q . key / sqrt(D) minus a learned multiple of the squared
    distance between the two copies; values are [value (D) | the key copy's position], and the attended position
    minus the query's own is the direction towards its neighbours' points. [expanded feature | attended] -> hidden ->
    3, whose last layer starts at zero, so a network grown by this branch computes exactly what it computed before.
    Positions are taken relative to the query's coarse point and divided by `scale`, which keeps the squared
    distances well conditioned in float32. Cost: P * r * k * r * (D + 3) per sample for the attention map.
    """

    def __init__(self, c: int, k: int, dim: int, hidden: int, scale: float) -> None:
        super().__init__()
        self.k, self.scale, self.dim, self.norm = k, scale, dim, 1 / math.sqrt(dim)
        self.query = nn.Conv1d(c, dim, 1)
        self.key = nn.Conv1d(c, dim, 1)
        self.value = nn.Conv1d(c, dim, 1)
        self.sharpness = nn.Parameter(torch.zeros(1))  # softplus(0) = 0.69 per squared scale unit
        self.mix = nn.Conv1d(c + dim + 3, hidden, 1)
        self.out = nn.Conv1d(hidden, 3, 1)
        nn.init.zeros_(self.out.weight)
        nn.init.zeros_(self.out.bias)

    def nearest(self, coarse: torch.Tensor, subset: torch.Tensor | None) -> torch.Tensor:
        """(B, P', k) indices into `coarse` (B, P, 3) of the k nearest other coarse points of the rows `subset`."""
        d = torch.cdist(select_points(coarse, subset), coarse)  # (B, P', P)
        return d.topk(self.k + 1, dim=2, largest=False).indices[:, :, 1:]  # the nearest is the point itself

    def forward(self, h: torch.Tensor, dense: torch.Tensor, seeds: torch.Tensor, key_h: torch.Tensor,
                key_dense: torch.Tensor, key_index: torch.Tensor) -> torch.Tensor:
        """Queries: h (B, C, P', r), their positions dense (B, P', r, 3), their coarse points seeds (B, P', 3).
        Keys: the patches key_h (B, C, Q, r) at key_dense (B, Q, r, 3); key_index (B, P', k) picks each query
        patch's k of them. -> raw offset term (B, 3, P', r)."""
        b, _, p, r = h.shape
        d = self.dim
        # keys, values and positions of every key copy as rows (B Q, r (2D + 3)), and one row gather for all three
        # (ONNX Gather, where an element-wise torch.gather exports to the slower GatherElements)
        table = torch.cat([pointwise(self.key, key_h), pointwise(self.value, key_h),
                           key_dense.permute(0, 3, 1, 2)], dim=1)  # (B, 2D + 3, Q, r)
        q_rows = table.shape[2]
        table = table.permute(0, 2, 3, 1).reshape(b * q_rows, -1)  # (B Q, r (2D + 3))
        offsets = (torch.arange(b, device=h.device) * q_rows).view(b, 1, 1)
        picked = table.index_select(0, (key_index + offsets).reshape(-1)).view(b, p, -1, 2 * d + 3)  # (B,P',kr,.)
        keys, values, key_xyz = picked.split([d, d, 3], dim=3)  # (B, P', kr, D | D | 3)
        q = pointwise(self.query, h).permute(0, 2, 3, 1)  # (B, P', r, D)
        centre = seeds.unsqueeze(2)  # (B, P', 1, 3)
        xq = (dense - centre) / self.scale  # (B, P', r, 3)
        xk = (key_xyz - centre) / self.scale  # (B, P', kr, 3)
        d2 = ((xq * xq).sum(3, keepdim=True) + (xk * xk).sum(3).unsqueeze(2)
              - 2 * (xq @ xk.transpose(2, 3)))  # (B, P', r, kr)
        logits = (q @ keys.transpose(2, 3)) * self.norm - F.softplus(self.sharpness) * d2
        beta = torch.softmax(logits, dim=3)  # (B, P', r, kr)
        seen = beta @ torch.cat([values, xk], dim=3)  # (B, P', r, D + 3)
        seen = torch.cat([seen[..., :-3], seen[..., -3:] - xq], dim=3).permute(0, 3, 1, 2)  # (B, D + 3, P', r)
        x = torch.relu(pointwise(self.mix, torch.cat([h, seen], dim=1)))  # (B, hidden, P', r)
        return pointwise(self.out, x)  # (B, 3, P', r)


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
        self.refine = CoarseRefine(c, cfg.latent, cfg.refine) if cfg.refine else None
        self.context = HeadContext(c, cfg.latent, cfg.head_context, 64) if cfg.head_context else None
        self.fold = FoldHead(c, cfg.latent, cfg.fold_head) if cfg.fold_head else None
        self.local = LocalInput(c, cfg.local_input, cfg.local_input_k, 64) if cfg.local_input else None
        self.thick = PatchThickness(c, cfg.up_ratio, cfg.thickness) if cfg.thickness else None
        self.neighbours = (NeighbourAttention(c, cfg.neighbours, cfg.neighbour_dim, 64, cfg.neighbour_scale)
                           if cfg.neighbours else None)

    def forward(self, points: torch.Tensor, coarse_subset: torch.Tensor | None = None):
        """`coarse_subset` (P',) or (B, P') int64 expands only those coarse points (training on a budget,
        `select_points`); None = all. With the neighbour attention, training also runs the patches of the subset's
        neighbours (without gradient), so the subset's output equals the same rows of the full expansion."""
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


def _channel_segments(name: str, dim: int, c: int, r: int) -> list[int] | None:
    """How input `dim` of tensor `name` of an S2U-Net with expansion width `c` is laid out: the sizes of its parts
    in order (a part of size c or its multiples scales with c), or None when the dimension is one plain block."""
    if dim != 1:
        return None
    if name == "features.fuse.0.weight":
        return [3, 2 * c, c]  # [xyz | projected global feature | kNN edge feature]
    if name.endswith("mix.0.weight"):
        return [c, 2]  # [feature | grid code]
    if name in ("refine.local.weight", "context.local.weight", "fold.local.weight"):
        return [3, c]  # [xyz | feature]
    if name == "expand.down.reduce.0.weight":
        return [c] * r  # channel j*c + k is channel k of copy j
    return None


def widen_state(old: dict[str, torch.Tensor], fresh: dict[str, torch.Tensor], c_old: int, c_new: int,
                r: int) -> dict[str, torch.Tensor]:
    """A state dict for an S2U-Net whose expansion is `c_new` wide that computes what `old` (width `c_old`)
    computes (a function-preserving widening, as in Net2Net, with new units read through zero weights instead of
    copies of old ones): every old weight keeps its place, the new channels
    start from `fresh` (a new network's own initialisation), and every weight from a new channel to an old unit is
    zero, as are the new rows of the attention's g (so the new f x g terms add nothing to the attention logits).
    The new channels then learn from there. Returns the entries of `old`, widened; tensors only the wide network
    has (a branch grown at the same time) are left to the caller, as in a warm start."""
    if not 0 < c_old <= c_new:
        raise ValueError(f"c_new: expected >= c_old = {c_old} > 0, got {c_new}")
    out: dict[str, torch.Tensor] = {}
    for name, src in old.items():
        if name.startswith("neighbours."):
            raise ValueError(f"widen_state: {name}: widening a network with the neighbour attention is not supported")
        if name not in fresh:
            raise ValueError(f"widen_state: {name} of the old network is not in the wide one")
        new = fresh[name]
        if src.dim() != new.dim():
            raise ValueError(f"widen_state: {name} has {src.dim()} dims in the old network, {new.dim()} in the new")
        index = []  # per dimension: where the old entries go in the new tensor
        for d, (a, b) in enumerate(zip(src.shape, new.shape, strict=True)):
            parts_old, parts_new = _channel_segments(name, d, c_old, r), _channel_segments(name, d, c_new, r)
            if parts_old is None:
                parts_old, parts_new = [a], [b]
            if sum(parts_old) != a or sum(parts_new) != b:
                raise ValueError(f"widen_state: {name} dim {d}: {a} -> {b} does not fit widths {c_old} -> {c_new}")
            idx, start = [], 0
            for po, pn in zip(parts_old, parts_new, strict=True):
                idx.append(torch.arange(start, start + po))
                start += pn
            index.append(torch.cat(idx))
        w = new.detach().clone()
        if name.endswith("attention.g.weight") or name.endswith("attention.g.bias"):
            w.zero_()
        if w.dim() >= 2 and w.shape[1] != src.shape[1]:  # old units read nothing from the new channels
            w[index[0]] = 0.0
        w[torch.meshgrid(*index, indexing="ij")] = src
        out[name] = w
    return out
