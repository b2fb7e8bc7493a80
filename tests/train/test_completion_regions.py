"""Facts about the training budget's regions (model_core.train.completion): per-sample ball subsets, the points the
final FPS keeps, and the ground-truth region of a per-sample subset."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from model_core.geometry.sampling import farthest_point_sampling_naive
from model_core.nets.pcn import select_points
from model_core.train.completion import ball_subset, expanded_region, fps_kept


def test_select_points_takes_each_samples_own_rows():
    pts = torch.randn(3, 10, 4)
    idx = torch.tensor([[0, 5], [9, 1], [2, 2]])
    got = select_points(pts, idx)
    assert torch.equal(got, torch.stack([pts[b, idx[b]] for b in range(3)]))
    assert torch.equal(select_points(pts, torch.tensor([4, 7])), pts[:, [4, 7]])
    assert select_points(pts, None) is pts
    with pytest.raises(ValueError, match="subset"):
        select_points(pts, torch.zeros(2, 2, dtype=torch.long))  # 2 index rows for a batch of 3


def test_ball_subset_is_the_k_nearest_coarse_points_of_one_of_them():
    coarse = torch.rand(4, 50, 3)
    idx = ball_subset(coarse, 12, np.random.default_rng(0))
    assert idx.shape == (4, 12)
    for b in range(4):
        chosen = coarse[b, idx[b]]
        rest = np.setdiff1d(np.arange(50), idx[b].numpy())
        # the ball holds its centre (distance 0), and nothing outside it is nearer the centre than its farthest point
        centre = int(idx[b][0])  # topk is sorted: the nearest point of the ball, the centre itself
        radius = torch.linalg.norm(chosen - coarse[b, centre], dim=1).max()
        assert (torch.linalg.norm(coarse[b, rest] - coarse[b, centre], dim=1) >= radius - 1e-6).all()
        # twelve distinct points: the centre's 12 nearest, by brute force
        assert len(set(idx[b].tolist())) == 12
        nearest = torch.linalg.norm(coarse[b] - coarse[b, centre], dim=1).argsort()[:12]
        assert set(idx[b].tolist()) == set(nearest.tolist())
    assert len({int(idx[b][0]) for b in range(4)}) > 1  # the centres are drawn, not always the same point
    with pytest.raises(ValueError, match=r"k: expected 1\.\.50 coarse points, got 51"):
        ball_subset(coarse, 51, np.random.default_rng(0))


def test_fps_kept_keeps_the_pipelines_share_with_gradient_on_the_kept_points_only():
    fine = torch.rand(2, 90, 3, requires_grad=True)
    kept = fps_kept(fine, 0.8)
    assert kept.shape == (2, 72, 3)
    for b in range(2):  # every kept point is one of the sample's own, none twice
        rows = {tuple(p) for p in kept[b].detach().numpy().round(6)}
        assert len(rows) == 72 and rows <= {tuple(p) for p in fine[b].detach().numpy().round(6)}
        # and they are what farthest point sampling keeps, in its order: an exact FPS of the sample's own points
        # from the first kept one (not any 72 of them, nor another sample's choice)
        own = fine[b].detach().numpy().astype(np.float64)
        start = int(np.flatnonzero((own == kept[b, 0].detach().numpy()).all(axis=1))[0])
        np.testing.assert_array_equal(kept[b].detach().numpy(), own[farthest_point_sampling_naive(own, 72, start)])
    kept.sum().backward()
    assert int((fine.grad.abs().sum(dim=2) > 0).sum()) == 2 * 72
    assert fps_kept(fine, 1.0) is fine


def test_expanded_region_of_per_sample_subsets_is_owned_by_them():
    rng = np.random.default_rng(1)
    coarse, gt = torch.rand(2, 30, 3), torch.rand(2, 500, 3)
    subset = torch.stack([torch.arange(0, 10), torch.arange(20, 30)])  # (B, P')
    region = expanded_region(gt, coarse, subset, 64, rng)
    assert region.shape == (2, 64, 3)
    for b in range(2):
        owner = torch.cdist(region[b], coarse[b]).argmin(dim=1)
        assert set(owner.tolist()) <= set(subset[b].tolist())


def test_expanded_region_of_a_shared_subset_is_owned_by_it_in_every_sample():
    coarse, gt = torch.rand(3, 30, 3), torch.rand(3, 500, 3)
    subset = torch.tensor([1, 4, 9, 16, 25])
    region = expanded_region(gt, coarse, subset, 40, np.random.default_rng(2))
    for b in range(3):
        assert set(torch.cdist(region[b], coarse[b]).argmin(dim=1).tolist()) <= set(subset.tolist())
