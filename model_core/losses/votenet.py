"""VoteNet's training loss and its targets (Qi et al. 2019, ``models/loss_helper.py``), simplified where noted.

Targets (:func:`scene_targets`, numpy, one scene; :func:`collate_targets` stacks and pads them):

- votes: each point of object ``i`` (``ins_label == i``, the row of ``boxes``) votes for the centre of GT box
  ``i``. Simplification: VoteNet's ScanNet targets use the centre of the instance's points' axis-aligned bounds
  and up to 3 votes per seed for overlapping boxes; we have exact oriented boxes, so one vote to the box centre.
- boxes: centre, heading bin + residual (``scene_decode.angle_to_class``), size class = semantic class with residual
  = size - the class mean size, semantic class.

Loss (VoteNet's recipe; all terms averaged over the entries their mask selects):

- vote: L1 distance (summed over xyz) between each seed's vote and its target, over seeds on objects;
- objectness: proposals whose centre (the aggregation centre) lies within 0.3 m of a GT centre are positive,
  beyond 0.6 m negative, in between ignored; cross-entropy weighted (0.2, 0.8) for (negative, positive);
- centre: chamfer-style, squared distance from each positive proposal's centre to the nearest GT centre plus from
  each GT centre to the nearest proposal centre;
- heading / size: cross-entropy on the bin / size class of the assigned GT box (the nearest GT centre) and Huber
  (delta 1) on the residual of that bin / class, normalised by pi / NH and by the class mean size; positives only;
- semantic: cross-entropy on the assigned box's class, positives only.

total = vote + 0.5 objectness + (centre + 0.1 heading_cls + heading_reg + 0.1 size_cls + size_reg) + 0.1 sem.
VoteNet multiplies the total by 10; we do not (it only rescales the learning rate; Adam is nearly invariant).

Shapes: B batch, N points, S seeds, P proposals, K GT boxes (padded), NH heading bins, NS size classes.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np
import torch
import torch.nn.functional as F

from model_core.geometry.validation import as_points, check_count
from model_core.nets.votenet import VoteNetConfig, VoteNetOutput
from model_core.pipelines.scene_decode import angle_to_class

_FAR = 1e3  # distance standing in for a padded (absent) GT box


class SceneTargets(NamedTuple):
    """Batched targets (torch). Padded boxes have ``box_mask == 0``."""

    vote_offset: torch.Tensor  # (B, N, 3) own box centre - point (0 on background)
    vote_mask: torch.Tensor  # (B, N) float, 1 on object points
    box_center: torch.Tensor  # (B, K, 3)
    heading_class: torch.Tensor  # (B, K) int64
    heading_residual: torch.Tensor  # (B, K) radians
    size_class: torch.Tensor  # (B, K) int64
    size_residual: torch.Tensor  # (B, K, 3) metres
    sem_class: torch.Tensor  # (B, K) int64
    box_mask: torch.Tensor  # (B, K) float


class LossParts(NamedTuple):
    total: torch.Tensor
    vote: torch.Tensor
    objectness: torch.Tensor
    center: torch.Tensor
    heading_cls: torch.Tensor
    heading_reg: torch.Tensor
    size_cls: torch.Tensor
    size_reg: torch.Tensor
    sem: torch.Tensor
    num_positive: torch.Tensor  # number of positive proposals in the batch (for logging)


@dataclass(frozen=True)
class VoteNetLossConfig:
    near_threshold: float = 0.3
    far_threshold: float = 0.6
    objectness_class_weights: tuple[float, float] = (0.2, 0.8)
    vote: float = 1.0
    objectness: float = 0.5
    center: float = 1.0
    heading_cls: float = 0.1
    heading_reg: float = 1.0
    size_cls: float = 0.1
    size_reg: float = 1.0
    sem: float = 0.1


def scene_targets(
    xyz: np.ndarray, ins_label: np.ndarray, boxes: np.ndarray, cfg: VoteNetConfig | None = None
) -> dict[str, np.ndarray]:
    """Targets of one scene as numpy arrays (the :class:`SceneTargets` fields without the batch axis).

    Args:
        xyz: (N, 3) points; ins_label: (N,) int, the row of ``boxes`` each point belongs to, -1 for background;
        boxes: (K, 8) cx cy cz dx dy dz heading class (``ScanData.boxes``); cfg: for NH and the mean sizes
        (default ``VoteNetConfig()``).
    """
    cfg = VoteNetConfig() if cfg is None else cfg
    pts = as_points(xyz, "xyz", min_points=1)
    ins = np.asarray(ins_label)
    if ins.shape != (len(pts),) or not np.issubdtype(ins.dtype, np.integer):
        raise ValueError(f"ins_label: expected an ({len(pts)},) integer array, got {ins.dtype} {ins.shape}")
    b = as_points(boxes, "boxes", min_points=0, dims=8)
    if ins.max(initial=-1) >= len(b) or ins.min(initial=-1) < -1:
        got = f"{ins.min()}..{ins.max()}"
        raise ValueError(f"ins_label: expected values in [-1, {len(b) - 1}] (rows of boxes), got {got}")
    cls = b[:, 7].astype(np.int64)
    if len(b) and (cls.min() < 0 or cls.max() >= cfg.num_classes):
        raise ValueError(f"boxes: expected class ids in [0, {cfg.num_classes}) in column 7, got {sorted(set(cls))}")
    on_obj = ins >= 0
    offset = np.zeros_like(pts)
    offset[on_obj] = b[ins[on_obj], :3] - pts[on_obj]
    h_cls, h_res = angle_to_class(b[:, 6], cfg.num_heading_bins)
    mean = np.asarray(cfg.mean_sizes, dtype=np.float64)
    return {
        "vote_offset": offset.astype(np.float32),
        "vote_mask": on_obj.astype(np.float32),
        "box_center": b[:, :3].astype(np.float32),
        "heading_class": h_cls,
        "heading_residual": h_res.astype(np.float32),
        "size_class": cls,
        "size_residual": (b[:, 3:6] - mean[cls]).astype(np.float32),
        "sem_class": cls,
        "box_mask": np.ones(len(b), dtype=np.float32),
    }


def collate_targets(targets: list[dict[str, np.ndarray]], max_boxes: int | None = None) -> SceneTargets:
    """Stack per-scene targets (same N) into tensors; boxes padded to ``max_boxes`` (default: the batch's most)."""
    if not targets:
        raise ValueError("targets: expected at least one scene")
    k = max(len(t["box_mask"]) for t in targets)
    k = max(k, 1) if max_boxes is None else check_count(max_boxes, "max_boxes", minimum=max(k, 1))
    out = {}
    for name in SceneTargets._fields:
        rows = []
        for t in targets:
            a = t[name]
            if name.startswith("vote"):
                rows.append(a)
                continue
            pad = np.zeros((k - len(a), *a.shape[1:]), dtype=a.dtype)
            rows.append(np.concatenate([a, pad]))
        out[name] = torch.from_numpy(np.stack(rows))
    return SceneTargets(**out)


def _gather(x: torch.Tensor, idx: torch.Tensor) -> torch.Tensor:
    """x (B, K, ...) , idx (B, P) -> (B, P, ...)."""
    shape = idx.shape + x.shape[2:]
    flat = idx.reshape(idx.shape[0], -1, *([1] * (x.ndim - 2))).expand(shape)
    return torch.gather(x, 1, flat)


def _sq_dist(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """(B, P, 3), (B, K, 3) -> (B, P, K) squared distances from differences (finite gradients at 0)."""
    return (a.unsqueeze(2) - b.unsqueeze(1)).pow(2).sum(-1)


def _masked_mean(x: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    return (x * mask).sum() / (mask.sum() + 1e-6)


def votenet_loss(
    out: VoteNetOutput,
    targets: SceneTargets,
    seed_idx: torch.Tensor,
    model_cfg: VoteNetConfig | None = None,
    cfg: VoteNetLossConfig | None = None,
) -> LossParts:
    """All VoteNet loss terms (see the module docstring).

    ``seed_idx (B, S)`` = ``fps_idx[:, :S]``, the seeds' indices into the input points; ``model_cfg`` gives NH
    and the mean sizes (default ``VoteNetConfig()``), ``cfg`` the thresholds and weights.
    """
    model_cfg = VoteNetConfig() if model_cfg is None else model_cfg
    cfg = VoteNetLossConfig() if cfg is None else cfg
    nh = model_cfg.num_heading_bins
    # votes
    vote_gt = out.seed_xyz + _gather(targets.vote_offset, seed_idx)  # (B, S, 3)
    vote_mask = torch.gather(targets.vote_mask, 1, seed_idx)  # (B, S)
    vote = _masked_mean((out.vote_xyz - vote_gt).abs().sum(-1), vote_mask)

    # objectness and assignment to the nearest GT centre
    absent = (1.0 - targets.box_mask).unsqueeze(1) * _FAR  # (B, 1, K)
    dist = _sq_dist(out.proposal_xyz.detach(), targets.box_center).sqrt() + absent  # (B, P, K)
    near, assign = dist.min(dim=2)  # (B, P)
    pos = (near < cfg.near_threshold).float()
    obj_mask = pos + (near > cfg.far_threshold).float()
    weights = out.objectness.new_tensor(cfg.objectness_class_weights)
    obj_ce = F.cross_entropy(out.objectness.transpose(1, 2), pos.long(), weight=weights, reduction="none")
    objectness = _masked_mean(obj_ce, obj_mask)

    # centre: chamfer between predicted centres (positives) and GT centres
    d2 = _sq_dist(out.center, targets.box_center) + absent  # (B, P, K)
    center = _masked_mean(d2.min(dim=2).values, pos) + _masked_mean(d2.min(dim=1).values, targets.box_mask)

    # heading
    h_cls = torch.gather(targets.heading_class, 1, assign)  # (B, P)
    heading_cls = _masked_mean(F.cross_entropy(out.heading_scores.transpose(1, 2), h_cls, reduction="none"), pos)
    h_res_gt = torch.gather(targets.heading_residual, 1, assign) / (math.pi / nh)
    h_res = torch.gather(out.heading_residuals, 2, h_cls.unsqueeze(-1)).squeeze(-1) / (math.pi / nh)
    heading_reg = _masked_mean(F.huber_loss(h_res, h_res_gt, delta=1.0, reduction="none"), pos)

    # size
    s_cls = torch.gather(targets.size_class, 1, assign)  # (B, P)
    size_cls = _masked_mean(F.cross_entropy(out.size_scores.transpose(1, 2), s_cls, reduction="none"), pos)
    mean = out.size_residuals.new_tensor(model_cfg.mean_sizes)[s_cls]  # (B, P, 3)
    idx = s_cls[:, :, None, None].expand(-1, -1, 1, 3)
    s_res = torch.gather(out.size_residuals, 2, idx).squeeze(2) / mean  # (B, P, 3)
    s_res_gt = _gather(targets.size_residual, assign) / mean
    size_reg = _masked_mean(F.huber_loss(s_res, s_res_gt, delta=1.0, reduction="none").mean(-1), pos)

    # semantics
    sem_gt = torch.gather(targets.sem_class, 1, assign)
    sem = _masked_mean(F.cross_entropy(out.sem_scores.transpose(1, 2), sem_gt, reduction="none"), pos)

    box = (
        cfg.center * center
        + cfg.heading_cls * heading_cls
        + cfg.heading_reg * heading_reg
        + cfg.size_cls * size_cls
        + cfg.size_reg * size_reg
    )
    total = cfg.vote * vote + cfg.objectness * objectness + box + cfg.sem * sem
    return LossParts(
        total, vote, objectness, center, heading_cls, heading_reg, size_cls, size_reg, sem, pos.sum().detach()
    )
