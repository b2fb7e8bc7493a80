"""Facts about the VoteNet loss: targets from GT boxes and instance labels, a perfect prediction costs ~nothing
in the regression terms, and every term is finite and back-propagates through a tiny VoteNet."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from model_core.geometry.sampling import farthest_point_sampling
from model_core.losses.votenet import LossParts, collate_targets, scene_targets, votenet_loss
from model_core.nets.votenet import VoteNet, VoteNetConfig, VoteNetOutput

TINY = VoteNetConfig(
    sa_points=(64, 32, 16, 8),
    sa_radii=(0.3, 0.5, 0.8, 1.2),
    sa_samples=(16, 8, 8, 8),
    sa_mlps=((8, 8, 16), (16, 16, 16), (16, 16, 16), (16, 16, 16)),
    fp_mlps=((16, 16), (16, 16)),
    num_proposals=16,
    agg_mlp=(16, 16),
    head_width=16,
)


def _room(seed: int, n: int = 400) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Background floor points plus points inside 3 boxes; returns xyz (N, 3), ins_label (N,), boxes (3, 8)."""
    rng = np.random.default_rng(seed)
    boxes = np.array(
        [
            [0.5, 0.5, 0.4, 0.7, 1.2, 0.8, 0.3, 0],
            [2.0, 1.0, 0.45, 0.6, 0.5, 0.9, -1.0, 1],
            [1.0, 2.5, 0.7, 0.4, 1.0, 1.4, 2.0, 2],
        ]
    )
    xyz, ins = [rng.uniform([0, 0, 0], [3, 3, 0.02], (n // 4, 3))], [np.full(n // 4, -1)]
    for i, b in enumerate(boxes):
        local = rng.uniform(-0.5, 0.5, (n // 4, 3)) * b[3:6]
        c, s = math.cos(b[6]), math.sin(b[6])
        xyz.append(local @ np.array([[c, s, 0], [-s, c, 0], [0, 0, 1]]) + b[:3])
        ins.append(np.full(n // 4, i))
    return np.concatenate(xyz), np.concatenate(ins), boxes


def test_targets_from_boxes_and_instances():
    xyz, ins, boxes = _room(0)
    t = scene_targets(xyz, ins, boxes, TINY)
    on = ins >= 0
    np.testing.assert_allclose((xyz + t["vote_offset"])[on], boxes[ins[on], :3], atol=1e-5)
    assert (t["vote_offset"][~on] == 0).all() and t["vote_mask"].sum() == on.sum()
    np.testing.assert_array_equal(t["sem_class"], boxes[:, 7])
    mean = np.asarray(TINY.mean_sizes)[boxes[:, 7].astype(int)]
    np.testing.assert_allclose(t["size_residual"] + mean, boxes[:, 3:6], atol=1e-5)
    batch = collate_targets([t, scene_targets(xyz, np.where(ins == 2, -1, ins), boxes[:2], TINY)], max_boxes=5)
    assert batch.box_center.shape == (2, 5, 3) and batch.vote_offset.shape == (2, len(xyz), 3)
    assert batch.box_mask.tolist() == [[1, 1, 1, 0, 0], [1, 1, 0, 0, 0]]
    with pytest.raises(ValueError, match="ins_label"):
        scene_targets(xyz, np.full(len(xyz), 7), boxes, TINY)
    with pytest.raises(ValueError, match="boxes"):
        scene_targets(xyz, ins, boxes[:, :7], TINY)


def _perfect_output(targets, seed_xyz: torch.Tensor, seed_idx: torch.Tensor, cfg: VoteNetConfig) -> VoteNetOutput:
    """Outputs that say exactly the targets: votes on the centres, one proposal per box, right bins and residuals."""
    b, k = targets.box_center.shape[:2]
    nh, ns = cfg.num_heading_bins, cfg.num_classes
    vote = seed_xyz + torch.gather(targets.vote_offset, 1, seed_idx.unsqueeze(-1).expand(-1, -1, 3))
    big = 20.0
    heading_res = torch.zeros(b, k, nh).scatter(
        2, targets.heading_class[..., None], targets.heading_residual[..., None]
    )
    size_res = torch.zeros(b, k, ns, 3)
    size_res[torch.arange(b)[:, None], torch.arange(k)[None], targets.size_class] = targets.size_residual
    return VoteNetOutput(
        seed_xyz=seed_xyz,
        vote_xyz=vote,
        proposal_xyz=targets.box_center,
        objectness=torch.stack([torch.full((b, k), -big), torch.full((b, k), big)], dim=2),
        center=targets.box_center,
        heading_scores=torch.nn.functional.one_hot(targets.heading_class, nh).float() * big,
        heading_residuals=heading_res,
        size_scores=torch.nn.functional.one_hot(targets.size_class, ns).float() * big,
        size_residuals=size_res,
        sem_scores=torch.nn.functional.one_hot(targets.sem_class, ns).float() * big,
    )


def test_perfect_prediction_costs_nothing():
    xyz, ins, boxes = _room(1)
    targets = collate_targets([scene_targets(xyz, ins, boxes, TINY)])
    seed_idx = torch.from_numpy(farthest_point_sampling(xyz, 32))[None]
    seed_xyz = torch.tensor(xyz, dtype=torch.float32)[None][:, seed_idx[0]]
    parts = votenet_loss(_perfect_output(targets, seed_xyz, seed_idx, TINY), targets, seed_idx, TINY)
    assert isinstance(parts, LossParts) and parts.num_positive.item() == 3
    for name in ("vote", "center", "heading_reg", "size_reg"):
        assert getattr(parts, name).item() < 1e-5, name
    assert parts.total.item() < 1e-3


def test_each_term_grows_when_its_own_output_is_wrong():
    """The other side of the perfect prediction: moving one output away from its target raises that term (by the
    known amount where it is a plain distance) and leaves the other regression terms at ~0."""
    xyz, ins, boxes = _room(1)
    targets = collate_targets([scene_targets(xyz, ins, boxes, TINY)])
    seed_idx = torch.from_numpy(farthest_point_sampling(xyz, 32))[None]
    seed_xyz = torch.tensor(xyz, dtype=torch.float32)[None][:, seed_idx[0]]
    perfect = _perfect_output(targets, seed_xyz, seed_idx, TINY)
    shift = torch.tensor([0.1, 0.0, 0.0])
    wrong_class = (perfect.sem_scores.argmax(-1) + 1) % TINY.num_classes
    cases = {
        "vote": perfect._replace(vote_xyz=perfect.vote_xyz + shift),  # L1 of a 0.1 shift on every object seed
        "center": perfect._replace(center=perfect.center + shift),  # 0.1^2 each way (proposal -> GT, GT -> proposal)
        "heading_reg": perfect._replace(heading_residuals=perfect.heading_residuals + 0.2),
        "size_reg": perfect._replace(size_residuals=perfect.size_residuals + 0.2),
        "sem": perfect._replace(sem_scores=torch.nn.functional.one_hot(wrong_class, TINY.num_classes).float() * 20),
    }
    known = {"vote": 0.1, "center": 2 * 0.1**2}
    regression = ("vote", "center", "heading_reg", "size_reg")
    base = votenet_loss(perfect, targets, seed_idx, TINY)
    for name, out in cases.items():
        parts = votenet_loss(out, targets, seed_idx, TINY)
        got = getattr(parts, name).item()
        if name in known:
            assert got == pytest.approx(known[name], rel=1e-4), name
        assert got > 1e-3, (name, got)
        assert parts.total.item() > base.total.item() + 1e-4, name
        for other in regression:
            if other != name:
                assert getattr(parts, other).item() < 1e-5, (name, other)


def test_loss_backpropagates_through_votenet():
    torch.manual_seed(0)
    net = VoteNet(TINY).train()
    scenes = [_room(s) for s in (2, 3)]
    pts, idx = [], []
    for xyz, _, _ in scenes:
        pts.append(np.concatenate([xyz, xyz[:, 2:]], axis=1))
        idx.append(farthest_point_sampling(xyz, TINY.sa_points[0]))
    targets = collate_targets([scene_targets(x, i, b, TINY) for x, i, b in scenes])
    fps_idx = torch.from_numpy(np.stack(idx))
    out = net(torch.tensor(np.stack(pts), dtype=torch.float32), fps_idx)
    parts = votenet_loss(out, targets, fps_idx[:, : TINY.sa_points[1]], TINY)
    assert all(torch.isfinite(v) for v in parts)
    parts.total.backward()
    grads = [p.grad for p in net.parameters()]
    assert all(g is not None and torch.isfinite(g).all() for g in grads)
    assert net.backbone.sa[0].mlp[0].weight.grad.abs().sum() > 0
