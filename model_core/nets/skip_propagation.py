"""Skip-propagation shape encoder (the paper's SP variant): ResPointNet over the aligned object points, with the
detector's proposal feature fed in at the input and again at the output.

REFERENCES.md §2: "Skip propagation variant: a new encoder that also takes the proposal's box feature". The point
branch is the prior's ResPointNet (``nets.shape_prior.ResPointNetEncoder``: Linear(3, 2H), 5 residual blocks with
max-pool concatenation, max-pool, ReLU, Linear(H, C)); the proposal feature f (C_f,) of the VoteNet head
(``VoteNet.forward_with_features``) is projected to 2H and added to every point's first layer (the same as
concatenating it to each point), and concatenated to the pooled feature before the last layer, so the box
feature reaches the embedding without passing through the max-pool. Both feature projections start at zero, so
after :meth:`SkipPropagationEncoder.load_point_branch` the encoder computes exactly the prior's encoder.

Shapes: B batch, N points, H hidden width, C embedding width, C_f proposal feature width.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import torch
from torch import nn

from model_core.nets.checks import check_cloud, check_rows
from model_core.nets.shape_prior import ResnetBlockFC, ResPointNetEncoder


@dataclass(frozen=True)
class SkipPropagationConfig:
    feature_dim: int = 64  # C_f, VoteNetConfig.agg_mlp[-1]
    hidden: int = 512  # H, as the prior's encoder_hidden
    c_dim: int = 128  # C


class SkipPropagationEncoder(nn.Module):
    """points (B, N, 3) in the unit box frame and proposal features (B, C_f) -> embedding z (B, C)."""

    def __init__(self, cfg: SkipPropagationConfig | None = None) -> None:
        super().__init__()
        cfg = SkipPropagationConfig() if cfg is None else cfg
        self.cfg = cfg
        h = cfg.hidden
        self.fc_pos = nn.Linear(3, 2 * h)
        self.fc_feat_in = nn.Linear(cfg.feature_dim, 2 * h, bias=False)
        self.blocks = nn.ModuleList([ResnetBlockFC(2 * h, h) for _ in range(5)])
        self.fc_c = nn.Linear(h, cfg.c_dim)
        self.fc_feat_out = nn.Linear(cfg.feature_dim, cfg.c_dim, bias=False)
        nn.init.zeros_(self.fc_feat_in.weight)
        nn.init.zeros_(self.fc_feat_out.weight)

    def forward(self, points: torch.Tensor, features: torch.Tensor) -> torch.Tensor:
        """points (B, N, 3), features (B, C_f) -> z (B, C); a bad shape or dtype is a ValueError naming it."""
        check_cloud("points", points, 3, self.fc_pos.weight.dtype)
        check_rows("features", features, self.cfg.feature_dim, self.fc_pos.weight.dtype, points.shape[0])
        net = self.fc_pos(points) + self.fc_feat_in(features).unsqueeze(1)  # (B, N, 2H)
        for block in self.blocks[:-1]:
            net = block(net)  # (B, N, H)
            pooled = net.max(dim=1, keepdim=True).values.expand_as(net)  # (B, N, H)
            net = torch.cat([net, pooled], dim=2)  # (B, N, 2H)
        net = self.blocks[-1](net).max(dim=1).values  # (B, H)
        return self.fc_c(torch.relu(net)) + self.fc_feat_out(features)  # (B, C)

    def load_point_branch(self, encoder: ResPointNetEncoder) -> SkipPropagationEncoder:
        """Copy a prior encoder's weights into the point branch (widths must match); returns self."""
        own = {k: v for k, v in self.state_dict().items() if not k.startswith("fc_feat")}
        theirs = encoder.state_dict()
        if set(own) != set(theirs) or any(own[k].shape != theirs[k].shape for k in own):
            raise ValueError("encoder: expected a ResPointNetEncoder with the same hidden width and c_dim")
        self.load_state_dict(theirs, strict=False)
        return self

    def config_dict(self) -> dict:
        return {"arch": "skip_propagation", **asdict(self.cfg)}
