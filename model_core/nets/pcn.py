"""PCN (Yuan et al. 2018): PointNet encoder, fully connected coarse decoder, folding fine decoder.

The baseline S2U-Net is compared against. Leaves first: the encoder and coarse decoder are shared with S2U-Net
(`model_core.nets.s2unet` imports them), the folding decoder is PCN's own.

Shapes: B batch, N input points, P coarse points, G grid points per coarse point, M = P * G fine points.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import torch
import torch.nn.functional as F
from torch import nn

from model_core.nets.checks import check_cloud


@dataclass(frozen=True)
class PCNConfig:
    num_coarse: int = 1024  # P
    grid_size: int = 4  # G = grid_size**2 points folded around each coarse point
    grid_scale: float = 0.05  # the grid spans [-scale, scale]^2
    latent: int = 1024  # global feature width
    fold_width: int = 512  # hidden width of the folding MLP

    @property
    def num_fine(self) -> int:
        return self.num_coarse * self.grid_size**2


class PointNetEncoder(nn.Module):
    """Two stacked PointNet layers (PCN's encoder, no batch norm).

    shared MLP 3->128->256, max-pool -> g1 (256); concat g1 to every point (512); MLP 512->512->latent; max-pool.
    Works for any N >= 1 (max-pool over points; duplicated points change nothing).
    """

    def __init__(self, latent: int = 1024) -> None:
        super().__init__()
        self.mlp1 = nn.Sequential(nn.Conv1d(3, 128, 1), nn.ReLU(), nn.Conv1d(128, 256, 1))
        self.mlp2 = nn.Sequential(nn.Conv1d(512, 512, 1), nn.ReLU(), nn.Conv1d(512, latent, 1))

    def forward(self, points: torch.Tensor) -> torch.Tensor:
        x = points.transpose(1, 2)  # (B, 3, N)
        f = self.mlp1(x)  # (B, 256, N)
        g = f.max(dim=2, keepdim=True).values  # (B, 256, 1)
        # mlp2's first layer acts on [f | g] (512); being linear it splits into the per-point part and the global
        # part, computed once per sample instead of once per point (same weights, same result, ~1/3 fewer FLOPs)
        first = self.mlp2[0]
        w = first.weight[:, :, 0]  # (512, 512)
        h = F.conv1d(f, w[:, :256, None], first.bias) + torch.matmul(w[:, 256:], g)  # (B, 512, N)
        f = self.mlp2[2](torch.relu(h))  # (B, latent, N)
        return f.max(dim=2).values  # (B, latent)


class CoarseDecoder(nn.Module):
    """Three FC layers: latent -> 1024 -> 1024 -> P*3 (PCN's coarse output)."""

    def __init__(self, latent: int = 1024, num_coarse: int = 1024) -> None:
        super().__init__()
        self.num_coarse = num_coarse
        self.fc = nn.Sequential(
            nn.Linear(latent, 1024),
            nn.ReLU(),
            nn.Linear(1024, 1024),
            nn.ReLU(),
            nn.Linear(1024, num_coarse * 3),
        )

    def forward(self, feature: torch.Tensor) -> torch.Tensor:
        return self.fc(feature).view(-1, self.num_coarse, 3)  # (B, P, 3)


def select_points(points: torch.Tensor, subset: torch.Tensor | None) -> torch.Tensor:
    """The rows `subset` of each cloud: points (B, P, D); subset None (all), (P',) shared by the batch, or (B, P')
    one index set per sample (training on a budget, `TrainConfig.coarse_region`) -> (B, P', D)."""
    if subset is None:
        return points
    if subset.dim() == 1:
        return points[:, subset]
    if subset.dim() != 2 or subset.shape[0] != points.shape[0]:
        raise ValueError(f"subset: expected (P',) or (B = {points.shape[0]}, P') indices, got {tuple(subset.shape)}")
    return torch.gather(points, 1, subset.unsqueeze(2).expand(-1, -1, points.shape[2]))


def folding_grid(grid_size: int, scale: float) -> torch.Tensor:
    """(G, 2) regular grid in [-scale, scale]^2, G = grid_size**2."""
    lin = torch.linspace(-scale, scale, grid_size)
    gx, gy = torch.meshgrid(lin, lin, indexing="ij")
    return torch.stack([gx.reshape(-1), gy.reshape(-1)], dim=1)


class FoldingDecoder(nn.Module):
    """PCN's fine stage: each coarse point gets a G-point grid; [grid | coarse xyz | global] -> MLP -> offset.

    The global feature's share of the first layer is computed once per sample (a linear layer splits over the
    concatenation), which is what makes 16k folded points affordable on a CPU.
    """

    def __init__(self, cfg: PCNConfig) -> None:
        super().__init__()
        self.register_buffer("grid", folding_grid(cfg.grid_size, cfg.grid_scale), persistent=False)
        w = cfg.fold_width
        self.local_in = nn.Conv1d(5, w, 1)  # grid (2) + coarse xyz (3)
        self.global_in = nn.Linear(cfg.latent, w, bias=False)
        self.mlp = nn.Sequential(nn.ReLU(), nn.Conv1d(w, w, 1), nn.ReLU(), nn.Conv1d(w, 3, 1))

    def forward(self, coarse: torch.Tensor, feature: torch.Tensor) -> torch.Tensor:
        b, p, _ = coarse.shape
        g = self.grid.shape[0]
        centres = coarse.unsqueeze(2).expand(b, p, g, 3)  # (B, P, G, 3)
        grid = self.grid.view(1, 1, g, 2).expand(b, p, g, 2)  # (B, P, G, 2)
        local = torch.cat([grid, centres], dim=3).reshape(b, p * g, 5).transpose(1, 2)  # (B, 5, P*G)
        h = self.local_in(local) + self.global_in(feature).unsqueeze(2)  # (B, w, P*G)
        offsets = self.mlp(h).transpose(1, 2)  # (B, P*G, 3)
        return centres.reshape(b, p * g, 3) + offsets  # (B, M, 3)


class PCN(nn.Module):
    """points (B, N, 3) -> (coarse (B, P, 3), fine (B, M, 3)), canonical object frame."""

    def __init__(self, cfg: PCNConfig = PCNConfig()) -> None:
        super().__init__()
        self.cfg = cfg
        self.encoder = PointNetEncoder(cfg.latent)
        self.coarse = CoarseDecoder(cfg.latent, cfg.num_coarse)
        self.fine = FoldingDecoder(cfg)

    def forward(self, points: torch.Tensor, coarse_subset: torch.Tensor | None = None):
        """`coarse_subset` (P',) or (B, P') int64 optionally restricts the fine stage to some coarse points
        (training only; `select_points`). A bad `points` shape or dtype is a ValueError naming it."""
        check_cloud("points", points, 3, self.coarse.fc[0].weight.dtype)
        feature = self.encoder(points)  # (B, latent)
        coarse = self.coarse(feature)  # (B, P, 3)
        seeds = select_points(coarse, coarse_subset)
        return coarse, self.fine(seeds, feature)

    def config_dict(self) -> dict:
        return {"arch": "pcn", **asdict(self.cfg)}
