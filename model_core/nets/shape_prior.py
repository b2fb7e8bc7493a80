"""Shape prior of the weakly-supervised scene reconstruction paper: ResPointNet encoder + CBN sign-distance decoder.

REFERENCES.md §2. The encoder is Occupancy Networks' ``ResnetPointnet``: points (B, N, 3) in the unit box frame
([-0.5, 0.5]^3, see ``synth.furniture.sdf_samples``) -> embedding z (B, c_dim). The decoder maps query points and
z to ``tanh(f)`` in [-1, 1], trained against sign(SDF) (negative inside); the surface is its 0 level.

Leaves first: the residual FC block, the encoder, conditional batch norm, the decoder, then the prior that holds
both plus the class-mean embeddings (a persistent buffer, filled after training, so one checkpoint carries the
prior and its retrieval targets). The encoder and the decoder export to ONNX separately: a scene encodes each
object once and decodes a whole grid.

Shapes: B batch, N input points, M query points, H hidden width, C embedding width (c_dim), NC classes.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import cast

import torch
from torch import nn

from model_core.nets.checks import check_cloud, check_rows


@dataclass(frozen=True)
class ShapePriorConfig:
    c_dim: int = 128  # C, embedding width
    encoder_hidden: int = 512  # H of ResPointNet (its first layer is 3 -> 2H)
    decoder_hidden: int = 128  # decoder width
    decoder_blocks: int = 5
    decoder_residual: bool = False  # the paper's decoder has no skip; Occupancy Networks' adds one per block
    num_classes: int = 8  # rows of the class-mean embedding table


class ResnetBlockFC(nn.Module):
    """fc1(relu(fc0(relu(x)))) + shortcut(x), fc1 initialised to zero (Occupancy Networks)."""

    def __init__(self, size_in: int, size_out: int) -> None:
        super().__init__()
        size_h = min(size_in, size_out)
        self.fc_0 = nn.Linear(size_in, size_h)
        self.fc_1 = nn.Linear(size_h, size_out)
        self.shortcut = None if size_in == size_out else nn.Linear(size_in, size_out, bias=False)
        nn.init.zeros_(self.fc_1.weight)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        dx = self.fc_1(torch.relu(self.fc_0(torch.relu(x))))
        return dx + (x if self.shortcut is None else self.shortcut(x))


class ResPointNetEncoder(nn.Module):
    """Linear(3, 2H); 5 residual blocks 2H -> H, blocks 1-4 followed by [x | max-pool(x)]; max-pool; ReLU; Linear(H, C).

    A set function: invariant to the order of the points and to duplicated points; any N >= 1.
    """

    def __init__(self, hidden: int = 512, c_dim: int = 128) -> None:
        super().__init__()
        self.fc_pos = nn.Linear(3, 2 * hidden)
        self.blocks = nn.ModuleList([ResnetBlockFC(2 * hidden, hidden) for _ in range(5)])
        self.fc_c = nn.Linear(hidden, c_dim)

    def forward(self, points: torch.Tensor) -> torch.Tensor:
        """points (B, N, 3) -> z (B, C); a bad shape or dtype is a ValueError naming `points`."""
        check_cloud("points", points, 3, self.fc_pos.weight.dtype)
        net = self.fc_pos(points)  # (B, N, 2H)
        for block in self.blocks[:-1]:
            net = block(net)  # (B, N, H)
            pooled = net.max(dim=1, keepdim=True).values.expand_as(net)  # (B, N, H)
            net = torch.cat([net, pooled], dim=2)  # (B, N, 2H)
        net = self.blocks[-1](net).max(dim=1).values  # (B, H)
        return self.fc_c(torch.relu(net))  # (B, C)


class CBatchNorm1d(nn.Module):
    """Conditional batch norm: BatchNorm1d(affine=False)(x) * gamma(z) + beta(z), gamma/beta 1x1 convs of z.

    gamma starts at 1 (weight 0, bias 1), beta at 0, so the layer starts as a plain batch norm.
    """

    def __init__(self, c_dim: int, channels: int) -> None:
        super().__init__()
        self.bn = nn.BatchNorm1d(channels, affine=False)
        self.gamma = nn.Conv1d(c_dim, channels, 1)
        self.beta = nn.Conv1d(c_dim, channels, 1)
        for conv, bias in ((self.gamma, 1.0), (self.beta, 0.0)):
            nn.init.zeros_(conv.weight)
            nn.init.constant_(cast(torch.Tensor, conv.bias), bias)

    def forward(self, x: torch.Tensor, z: torch.Tensor) -> torch.Tensor:
        """x (B, C_x, M), z (B, C) -> (B, C_x, M)."""
        zc = z.unsqueeze(2)  # (B, C, 1)
        return self.bn(x) * self.gamma(zc) + self.beta(zc)


class CBNBlock(nn.Module):
    """CBN -> ReLU -> Conv1d -> CBN -> ReLU -> Conv1d (+ x when ``residual``)."""

    def __init__(self, c_dim: int, width: int, residual: bool) -> None:
        super().__init__()
        self.residual = residual
        self.bn_0, self.bn_1 = CBatchNorm1d(c_dim, width), CBatchNorm1d(c_dim, width)
        self.fc_0, self.fc_1 = nn.Conv1d(width, width, 1), nn.Conv1d(width, width, 1)

    def forward(self, x: torch.Tensor, z: torch.Tensor) -> torch.Tensor:
        h = self.fc_0(torch.relu(self.bn_0(x, z)))  # (B, W, M)
        h = self.fc_1(torch.relu(self.bn_1(h, z)))
        return x + h if self.residual else h


class CBNDecoder(nn.Module):
    """Conv1d(3, W); blocks of [CBN, ReLU, Conv1d, CBN, ReLU, Conv1d]; CBN; ReLU; Conv1d(W, 1); tanh.

    Per query point (in eval mode): the output for a point does not depend on the other query points.
    """

    def __init__(self, c_dim: int = 128, width: int = 128, blocks: int = 5, residual: bool = False) -> None:
        super().__init__()
        self.fc_p = nn.Conv1d(3, width, 1)
        self.blocks = nn.ModuleList([CBNBlock(c_dim, width, residual) for _ in range(blocks)])
        self.bn = CBatchNorm1d(c_dim, width)
        self.fc_out = nn.Conv1d(width, 1, 1)

    def forward(self, queries: torch.Tensor, z: torch.Tensor) -> torch.Tensor:
        """queries (B, M, 3), z (B, C) -> tanh(f) (B, M) in [-1, 1], negative inside. A bad shape or dtype (also
        a z of another batch size, which would otherwise broadcast) is a ValueError naming the argument."""
        check_cloud("queries", queries, 3, self.fc_p.weight.dtype)
        check_rows("z", z, self.bn.gamma.in_channels, self.fc_p.weight.dtype, queries.shape[0])
        net = self.fc_p(queries.transpose(1, 2))  # (B, W, M)
        for block in self.blocks:
            net = block(net, z)
        out = self.fc_out(torch.relu(self.bn(net, z)))  # (B, 1, M)
        return torch.tanh(out.squeeze(1))  # (B, M)

    def forward_folded(self, queries: torch.Tensor, z: torch.Tensor) -> torch.Tensor:
        """``forward`` in eval mode with every conditional batch norm folded into the conv before it (what is
        exported): per sample, CBN(W h + b) = (a W) h + (a b + c) with a = gamma(z) / sqrt(var + eps) and
        c = beta(z) - mean a, so each layer is one matmul with weights computed once per z, a bias and a ReLU
        instead of a conv, a multiply, an add and a ReLU over every query point. Needs ``residual=False`` (each CBN
        then follows a conv directly)."""
        if self.blocks and self.blocks[0].residual:
            raise ValueError("forward_folded: expected a decoder built with residual=False")
        convs: list[nn.Conv1d] = [self.fc_p]
        norms: list[CBatchNorm1d] = []
        for block in self.blocks:
            convs += [block.fc_0, block.fc_1]
            norms += [block.bn_0, block.bn_1]
        norms.append(self.bn)
        zc = z.unsqueeze(2)  # (B, C, 1)
        h = queries  # (B, M, C_in): points along rows, no transposes
        for conv, cbn in zip(convs, norms, strict=True):
            a = cbn.gamma(zc).squeeze(2) / torch.sqrt(cast(torch.Tensor, cbn.bn.running_var) + cbn.bn.eps)  # (B, W)
            c = cbn.beta(zc).squeeze(2) - cast(torch.Tensor, cbn.bn.running_mean) * a
            w = a.unsqueeze(2) * conv.weight.squeeze(2).unsqueeze(0)  # (B, W, C_in)
            h = torch.relu(torch.matmul(h, w.transpose(1, 2)) + (a * cast(torch.Tensor, conv.bias) + c).unsqueeze(1))
        out = torch.matmul(h, self.fc_out.weight.squeeze(2).t()) + cast(torch.Tensor, self.fc_out.bias)  # (B, M, 1)
        return torch.tanh(out.squeeze(2))


class ShapePrior(nn.Module):
    """Encoder + decoder + class-mean embeddings ``class_means (NC, C)`` (zeros until set after training)."""

    def __init__(self, cfg: ShapePriorConfig | None = None) -> None:
        super().__init__()
        cfg = ShapePriorConfig() if cfg is None else cfg
        self.cfg = cfg
        self.encoder = ResPointNetEncoder(cfg.encoder_hidden, cfg.c_dim)
        self.decoder = CBNDecoder(cfg.c_dim, cfg.decoder_hidden, cfg.decoder_blocks, cfg.decoder_residual)
        self.register_buffer("class_means", torch.zeros(cfg.num_classes, cfg.c_dim))

    def forward(self, surface: torch.Tensor, queries: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """surface (B, N, 3), queries (B, M, 3) -> (z (B, C), tanh(f) (B, M)); bad shapes are a ValueError."""
        check_cloud("surface", surface, 3, self.encoder.fc_pos.weight.dtype)
        check_cloud("queries", queries, 3, self.encoder.fc_pos.weight.dtype, batch=surface.shape[0])
        z = self.encoder(surface)
        return z, self.decoder(queries, z)

    def config_dict(self) -> dict:
        return {"arch": "shape_prior", **asdict(self.cfg)}
