"""Training losses agree with the numpy metrics and have the right gradients."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from model_core.geometry.metrics import chamfer_l1, chamfer_l2, emd_exact
from model_core.losses.chamfer import chamfer, nearest_indices
from model_core.losses.emd import emd_subset


def test_chamfer_matches_numpy_metrics():
    rng = np.random.default_rng(0)
    a, b = rng.normal(size=(300, 3)), rng.normal(size=(200, 3))
    ta, tb = torch.tensor(a[None]), torch.tensor(b[None])
    assert float(chamfer(ta, tb)) == pytest.approx(chamfer_l1(a, b), rel=1e-6)
    assert float(chamfer(ta, tb, squared=True)) == pytest.approx(chamfer_l2(a, b), rel=1e-6)


def test_chunked_nearest_equals_dense():
    a, b = torch.randn(2, 1000, 3), torch.randn(2, 700, 3)
    dense = torch.cdist(a, b).argmin(dim=2)
    assert torch.equal(nearest_indices(a, b, chunk=97), dense)


def test_chamfer_of_identical_clouds_is_zero_and_offset_is_known():
    a = torch.randn(1, 64, 3)
    assert float(chamfer(a, a)) == pytest.approx(0.0, abs=1e-5)
    single = torch.zeros(1, 1, 3)
    assert float(chamfer(single, single + torch.tensor([0.0, 0.3, 0.4]))) == pytest.approx(0.5, rel=1e-6)


def test_chamfer_gradient_pulls_points_together():
    """One point each, 1 apart along x: CD-L1 = |a - b| (both directions), gradient (a - b) / |a - b| = -x;
    CD-L2 = 2 |a - b|^2, gradient 4 (a - b)."""
    b = torch.tensor([[[1.0, 0.0, 0.0]]])
    for squared, expected in ((False, -1.0), (True, -4.0)):
        a = torch.zeros(1, 1, 3, requires_grad=True)
        chamfer(a, b, squared=squared).backward()
        torch.testing.assert_close(a.grad, torch.tensor([[[expected, 0.0, 0.0]]]))


def test_emd_subset_is_exact_when_the_subset_is_everything():
    rng = np.random.default_rng(1)
    a, b = rng.normal(size=(128, 3)), rng.normal(size=(128, 3))
    approx = float(emd_subset(torch.tensor(a[None]), torch.tensor(b[None]), subset=128))
    assert approx == pytest.approx(emd_exact(a, b), rel=1e-9)


def test_emd_on_subsets_over_estimates_the_full_emd_less_as_the_subset_grows():
    """What `python -m model_core.losses.emd` measures, as a fact: two samples of one car-like distribution
    (seeded), the training EMD on random s-point subsets against the exact EMD of the full 512-point clouds. Smaller
    subsets are sparser, so their matched distances are longer: the estimate is above the exact value and falls
    towards it as s grows, reaching it at s = N."""
    rng = np.random.default_rng(3)
    gen = torch.Generator().manual_seed(3)
    ratios = {}
    for s in (128, 256, 512):
        r = []
        for _ in range(4):
            a = rng.normal(size=(512, 3)) * [0.25, 0.1, 0.1]
            b = rng.normal(size=(512, 3)) * [0.25, 0.1, 0.1] + [0.02, 0, 0]
            r.append(float(emd_subset(torch.tensor(a[None]), torch.tensor(b[None]), s, gen)) / emd_exact(a, b))
        ratios[s] = float(np.mean(r))
    assert ratios[512] == pytest.approx(1.0, rel=1e-9)
    assert ratios[128] > ratios[256] > 1.1, ratios


def test_emd_subset_of_a_permutation_is_zero_and_rejects_bad_shapes():
    a = torch.randn(2, 100, 3)
    assert float(emd_subset(a, a[:, torch.randperm(100)], subset=100).max()) == pytest.approx(0.0, abs=1e-5)
    with pytest.raises(ValueError, match="a, b"):
        emd_subset(torch.randn(2, 10, 3), torch.randn(3, 10, 3))
    with pytest.raises(ValueError, match="a, b"):
        chamfer(torch.randn(10, 3), torch.randn(10, 3))


# ---------------------------------------------------------------------------------------------------------------
# repulsion (PU-Net)


def _min_spacing(x: torch.Tensor) -> float:
    d = torch.cdist(x[0], x[0]) + torch.eye(x.shape[1]) * 1e9
    return float(d.min())


def test_repulsion_spreads_a_crowded_cluster_and_ignores_a_spread_one():
    from model_core.losses.repulsion import repulsion

    g = torch.Generator().manual_seed(0)
    crowded = (torch.rand(1, 64, 3, generator=g) * 0.01).requires_grad_(True)  # spacing far below h
    before = _min_spacing(crowded.detach())
    opt = torch.optim.SGD([crowded], lr=1e-3)
    for _ in range(50):
        opt.zero_grad()
        repulsion(crowded, h=0.05).sum().backward()
        opt.step()
    assert _min_spacing(crowded.detach()) > 2 * before
    # points on a grid of spacing 10 h feel no force
    grid = torch.stack(torch.meshgrid(*[torch.arange(4.0)] * 3, indexing="ij"), -1).reshape(1, -1, 3) * 0.5
    grid.requires_grad_(True)
    repulsion(grid, h=0.05).sum().backward()
    assert float(grid.grad.abs().max()) < 1e-12


def test_repulsion_matches_the_dense_formula():
    from model_core.losses.repulsion import repulsion

    x = torch.rand(2, 50, 3, generator=torch.Generator().manual_seed(1))
    d = torch.cdist(x, x)
    knn = d.topk(5, dim=2, largest=False).values[..., 1:]  # 4 neighbours, self excluded
    dense = (-knn * torch.exp(-(knn**2) / 0.2**2)).sum(-1).mean(-1)
    torch.testing.assert_close(repulsion(x, h=0.2, k=4), dense, atol=1e-6, rtol=1e-5)


@pytest.mark.parametrize(
    "shape,h,k,match",
    [((2, 10), 0.1, 4, "points"), ((1, 4, 3), 0.1, 4, "k"), ((1, 10, 3), 0.0, 4, "h"), ((1, 10, 3), 0.1, 0, "k")],
)
def test_repulsion_rejects_bad_arguments(shape, h, k, match):
    from model_core.losses.repulsion import repulsion

    with pytest.raises(ValueError, match=match):
        repulsion(torch.zeros(shape), h=h, k=k)
