"""VoteNet (Qi et al. 2019) for the 8 furniture classes: PointNet++ backbone, voting, vote aggregation, proposal head.

Layer sizes follow REFERENCES.md §2 (paper widths in :meth:`VoteNetConfig.paper`); the **default widths are half**
of the paper's everywhere (SA MLPs [32,32,64] / [64,64,128] x 3, FP [128,128] x 2, 128-d seeds, aggregation
[64,64,64], head 64): about a quarter of the multiply-adds, so that training on synthetic scenes and inference
within the 3 s budget fit on 2 CPU cores. Point counts, radii and neighbour counts are the paper's. Measured on
one (shared) core at 50,000 input points: half widths ~1.0 s in PyTorch and ~1.0 s in ONNX Runtime, paper widths
~1.6 s in PyTorch; most of it is SA1's ball query over the raw points (2048 x N distances), so the cost grows
linearly with N and the pipeline should subsample large scans (VoteNet used 40k points on ScanNet).

FPS outside the graph (see ``model_core.nets.pointnet2``): the caller passes ``fps_idx (B, M1)``, the first
``M1 = sa_points[0]`` indices of one FPS over the input. SA1's centres are those points; SA2, SA3, SA4 take the
first 1024 / 512 / 256 of the previous layer's centres (prefixes of the same FPS); the 1024 seeds are SA2's
centres, i.e. the input points ``fps_idx[:, :1024]``.

Proposal sampling: VoteNet's default ('vote_fps') runs FPS over the votes, which are computed inside the graph,
so it cannot be moved out. We use VoteNet's 'seed_fps' mode instead: proposals are grouped around the votes of
the seeds picked by FPS over the *seeds*; the seeds are already FPS-ordered, so those are simply the first
``num_proposals`` votes. Each proposal groups up to ``agg_samples`` votes within ``agg_radius`` of its centre.

Input: ``points (B, N, 3 + F)`` = xyz (z up, metres) + F per-point features, F = 1 (height above the floor) by
default, F = 4 with rgb / 255 appended. Output: :class:`VoteNetOutput`, heading residuals in radians and size
residuals in metres (the head predicts them normalised by pi / NH and by the class mean size, as VoteNet does).

Shapes: B batch, N input points, S seeds (= votes), P proposals, NH heading bins, NS size classes, NC classes.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, fields
from typing import Any, NamedTuple

import torch
from torch import nn

from model_core.nets.checks import check_cloud, check_indices
from model_core.nets.pointnet2 import FeaturePropagation, SetAbstraction, gather_points, shared_mlp_1d
from model_core.synth.furniture import CLASS_MEAN_SIZES, CLASSES

# Mean box sizes (forward, left, up) in metres per class, table .. bathtub: RfD-Net's ScanNet means, kept once in
# the furniture generator (which draws its sizes around them).
SCANNET_MEAN_SIZES: tuple[tuple[float, float, float], ...] = tuple(CLASS_MEAN_SIZES[c] for c in CLASSES)


@dataclass(frozen=True)
class VoteNetConfig:
    in_features: int = 1  # F: height above the floor (4 with rgb)
    sa_points: tuple[int, int, int, int] = (2048, 1024, 512, 256)
    sa_radii: tuple[float, float, float, float] = (0.2, 0.4, 0.8, 1.2)
    sa_samples: tuple[int, int, int, int] = (64, 32, 16, 16)
    sa_mlps: tuple[tuple[int, ...], ...] = ((32, 32, 64), (64, 64, 128), (64, 64, 128), (64, 64, 128))
    fp_mlps: tuple[tuple[int, ...], ...] = ((128, 128), (128, 128))  # SA4 -> SA3, SA3 -> SA2 (the seeds)
    num_proposals: int = 256  # P, the first P votes ('seed_fps')
    agg_radius: float = 0.3
    agg_samples: int = 16
    agg_mlp: tuple[int, ...] = (64, 64, 64)
    head_width: int = 64
    num_heading_bins: int = 12  # NH
    mean_sizes: tuple[tuple[float, float, float], ...] = SCANNET_MEAN_SIZES  # (NS, 3); NS = NC, size class = class
    query_chunk: int = 256  # centres per ball-query chunk (memory O(chunk * N))
    nearest_in_ball: bool = False  # False: first k by index (VoteNet's CUDA op); True: k nearest (see ball_query)

    def __post_init__(self) -> None:
        if len(self.sa_points) != 4 or len(self.sa_radii) != 4 or len(self.sa_samples) != 4 or len(self.sa_mlps) != 4:
            raise ValueError("sa_points, sa_radii, sa_samples, sa_mlps: expected 4 entries each (SA1..SA4)")
        if len(self.fp_mlps) != 2:
            raise ValueError(f"fp_mlps: expected 2 MLPs (FP1, FP2), got {len(self.fp_mlps)}")
        if any(b > a for a, b in zip(self.sa_points[:-1], self.sa_points[1:], strict=True)) or self.sa_points[3] < 3:
            raise ValueError(f"sa_points: expected non-increasing counts with SA4 >= 3, got {self.sa_points}")
        if not 1 <= self.num_proposals <= self.sa_points[1]:
            raise ValueError(f"num_proposals: expected 1..{self.sa_points[1]} (the seeds), got {self.num_proposals}")

    @property
    def num_classes(self) -> int:
        return len(self.mean_sizes)

    @property
    def seed_dim(self) -> int:
        return self.fp_mlps[1][-1]

    @classmethod
    def paper(cls, **overrides: Any) -> VoteNetConfig:
        """VoteNet's published widths (REFERENCES.md §2)."""
        widths = dict(
            sa_mlps=((64, 64, 128), (128, 128, 256), (128, 128, 256), (128, 128, 256)),
            fp_mlps=((256, 256), (256, 256)),
            agg_mlp=(128, 128, 128),
            head_width=128,
        )
        return cls(**{**widths, **overrides})

    @classmethod
    def from_dict(cls, d: dict) -> VoteNetConfig:
        """Inverse of ``asdict`` after a JSON round trip (lists back to tuples; extra keys such as 'arch' ignored)."""

        def tup(v: Any) -> Any:
            return tuple(tup(x) for x in v) if isinstance(v, list | tuple) else v

        names = {f.name for f in fields(cls)}
        return cls(**{k: tup(v) for k, v in d.items() if k in names})


class VoteNetOutput(NamedTuple):
    """Everything the loss and the decoder need (flattened in this order by the ONNX export)."""

    seed_xyz: torch.Tensor  # (B, S, 3) = input points fps_idx[:, :S]
    vote_xyz: torch.Tensor  # (B, S, 3)
    proposal_xyz: torch.Tensor  # (B, P, 3) the aggregation centres (= vote_xyz[:, :P])
    objectness: torch.Tensor  # (B, P, 2) logits (not object, object)
    center: torch.Tensor  # (B, P, 3) proposal_xyz + predicted offset
    heading_scores: torch.Tensor  # (B, P, NH) logits
    heading_residuals: torch.Tensor  # (B, P, NH) radians
    size_scores: torch.Tensor  # (B, P, NS) logits
    size_residuals: torch.Tensor  # (B, P, NS, 3) metres
    sem_scores: torch.Tensor  # (B, P, NC) logits


class Backbone(nn.Module):
    """PointNet++ SSG: SA x 4 then FP x 2 back to the SA2 points (the seeds)."""

    def __init__(self, cfg: VoteNetConfig) -> None:
        super().__init__()
        chans, sas = cfg.in_features, []
        for m, r, k, mlp in zip(cfg.sa_points, cfg.sa_radii, cfg.sa_samples, cfg.sa_mlps, strict=True):
            sas.append(SetAbstraction(m, r, k, chans, mlp, cfg.query_chunk, cfg.nearest_in_ball))
            chans = mlp[-1]
        self.sa = nn.ModuleList(sas)
        c2, c3, c4 = cfg.sa_mlps[1][-1], cfg.sa_mlps[2][-1], cfg.sa_mlps[3][-1]
        self.fp1 = FeaturePropagation(c4 + c3, cfg.fp_mlps[0])
        self.fp2 = FeaturePropagation(cfg.fp_mlps[0][-1] + c2, cfg.fp_mlps[1])

    def forward(self, points: torch.Tensor, fps_idx: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """points (B, N, 3 + F), fps_idx (B, M1) -> seed xyz (B, S, 3), seed features (B, C, S)."""
        xyz = points[:, :, :3]  # (B, N, 3)
        feat = points[:, :, 3:].transpose(1, 2)  # (B, F, N)
        x1, f1 = self.sa[0](xyz, feat, centres=gather_points(xyz, fps_idx))  # (B, M1, 3), (B, C1, M1)
        x2, f2 = self.sa[1](x1, f1)  # prefixes of the same FPS
        x3, f3 = self.sa[2](x2, f2)
        x4, f4 = self.sa[3](x3, f3)
        f3 = self.fp1(x3, x4, f3, f4)  # (B, C, M3)
        return x2, self.fp2(x2, x3, f2, f3)  # (B, S, 3), (B, C, S)


class Voting(nn.Module):
    """Each seed votes an offset to its object's centre and a feature residual; vote features are L2-normalised."""

    def __init__(self, dim: int) -> None:
        super().__init__()
        self.net = nn.Sequential(shared_mlp_1d((dim, dim, dim)), nn.Conv1d(dim, 3 + dim, 1))

    def forward(self, seed_xyz: torch.Tensor, seed_feat: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(B, S, 3), (B, C, S) -> vote xyz (B, S, 3), vote features (B, C, S)."""
        out = self.net(seed_feat)  # (B, 3 + C, S)
        vote_xyz = seed_xyz + out[:, :3].transpose(1, 2)
        feat = seed_feat + out[:, 3:]
        return vote_xyz, feat / feat.norm(dim=1, keepdim=True).clamp_min(1e-12)


class ProposalHead(nn.Module):
    """Vote aggregation (an SA layer over the votes, centres = the first P votes) and the box head."""

    def __init__(self, cfg: VoteNetConfig) -> None:
        super().__init__()
        nh, ns = cfg.num_heading_bins, cfg.num_classes
        self.nh, self.ns, self.nc = nh, ns, cfg.num_classes
        self.aggregate = SetAbstraction(
            cfg.num_proposals,
            cfg.agg_radius,
            cfg.agg_samples,
            cfg.seed_dim,
            cfg.agg_mlp,
            cfg.query_chunk,
            cfg.nearest_in_ball,
        )
        w = cfg.head_width
        self.head = nn.Sequential(
            shared_mlp_1d((cfg.agg_mlp[-1], w, w)), nn.Conv1d(w, 2 + 3 + 2 * nh + 4 * ns + self.nc, 1)
        )
        self.register_buffer("mean_sizes", torch.tensor(cfg.mean_sizes, dtype=torch.float32), persistent=False)

    def forward(self, vote_xyz: torch.Tensor, vote_feat: torch.Tensor) -> tuple[torch.Tensor, ...]:
        """(B, S, 3), (B, C, S) -> proposal_xyz, objectness, center, heading scores/residuals, size ..., sem."""
        return self.forward_with_features(vote_xyz, vote_feat)[0]

    def forward_with_features(
        self, vote_xyz: torch.Tensor, vote_feat: torch.Tensor
    ) -> tuple[tuple[torch.Tensor, ...], torch.Tensor]:
        """As :meth:`forward`, plus the aggregated proposal features (B, C', P), C' = agg_mlp[-1]."""
        xyz, feat = self.aggregate(vote_xyz, vote_feat)  # (B, P, 3), (B, C', P)
        net = self.head(feat).transpose(1, 2)  # (B, P, D)
        b, p = net.shape[0], net.shape[1]
        nh, ns = self.nh, self.ns
        i = 5
        heading_scores, heading_res = net[:, :, i : i + nh], net[:, :, i + nh : i + 2 * nh] * (math.pi / nh)
        i += 2 * nh
        size_scores = net[:, :, i : i + ns]
        size_res = net[:, :, i + ns : i + 4 * ns].reshape(b, p, ns, 3) * self.mean_sizes  # (B, P, NS, 3)
        sem = net[:, :, i + 4 * ns :]
        heads = (xyz, net[:, :, :2], xyz + net[:, :, 2:5], heading_scores, heading_res, size_scores, size_res, sem)
        return heads, feat


class VoteNet(nn.Module):
    """points (B, N, 3 + F) and fps_idx (B, M1) int64 (first M1 FPS indices of the input) -> VoteNetOutput."""

    def __init__(self, cfg: VoteNetConfig | None = None) -> None:
        super().__init__()
        cfg = VoteNetConfig() if cfg is None else cfg
        self.cfg = cfg
        self.backbone = Backbone(cfg)
        self.voting = Voting(cfg.seed_dim)
        self.proposal = ProposalHead(cfg)

    def forward(self, points: torch.Tensor, fps_idx: torch.Tensor) -> VoteNetOutput:
        return self.forward_with_features(points, fps_idx)[0]

    def forward_with_features(self, points: torch.Tensor, fps_idx: torch.Tensor) -> tuple[VoteNetOutput, torch.Tensor]:
        """As :meth:`forward`, plus the proposal features (B, C', P) the head reads (C' = ``agg_mlp[-1]``).

        The skip-propagation shape encoder takes these; ``forward`` (and so the ONNX graph) is unchanged. A bad
        shape or dtype of ``points`` (B, N, 3 + F) or ``fps_idx`` (B, sa_points[0]) int64 is a ValueError naming it.
        """
        check_cloud("points", points, 3 + self.cfg.in_features, self.voting.net[1].weight.dtype)
        check_indices("fps_idx", fps_idx, (points.shape[0], self.cfg.sa_points[0]))
        seed_xyz, seed_feat = self.backbone(points, fps_idx)  # (B, S, 3), (B, C, S)
        vote_xyz, vote_feat = self.voting(seed_xyz, seed_feat)  # (B, S, 3), (B, C, S)
        heads, feat = self.proposal.forward_with_features(vote_xyz, vote_feat)
        return VoteNetOutput(seed_xyz, vote_xyz, *heads), feat

    def config_dict(self) -> dict:
        return {"arch": "votenet", **asdict(self.cfg)}
