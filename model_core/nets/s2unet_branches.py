"""S2U-Net's optional branches: what was added to the paper's network here (stages 3-14), and the
function-preserving widening used to warm-start wider expansions.

The paper's network is `model_core.nets.s2unet`; it builds a branch from here only when its `S2UNetConfig` field
is non-zero. Two branches are in the shipped network (`refine` and `head_context`, stages 3 and 4); the others were
trained and not shipped, and are off in every shipped config. Each branch's last layer starts at zero, so a network
grown by one computes what it computed before (tested). What each one is for and what it did: docs/completion.md
(Training) and docs/completion_experiments.md.

| config field | branch | stage | shipped |
|---|---|---|---|
| `refine` | `CoarseRefine`: one learned shift per coarse point | 3 | yes |
| `head_context` | `HeadContext`: a per-patch term in the output head | 4 | yes |
| `fold_head` | `FoldHead`: a PCN-like folding MLP added to the head | 5 | no |
| `local_input` | `LocalInput`: the observed points nearest each coarse point | 6 | no |
| `thickness` | `PatchThickness`: two layers per patch, a learned distance apart | 6 | no |
| `neighbours` | `NeighbourAttention`: attention over the copies of neighbouring patches | 14 | no |
| `channels` wider than a checkpoint's | `widen_state`: Net2Net-style widening of a trained expansion | 9, 12, 13 | no |

Shapes as in `model_core.nets.s2unet`: B batch, N input points, P' coarse points expanded, r copies, C channels.
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import nn

from model_core.nets.pcn import select_points
from model_core.nets.s2unet import grid_shape, pointwise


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
