import math

import numpy as np
import pytest

from model_core.geometry.metrics import (
    PUGAN_MIN_DISK_POINTS,
    chamfer_l1,
    chamfer_l2,
    emd_exact,
    fidelity,
    fscore,
    nearest_distances,
    nuc,
    uniformity_pugan,
    uniformity_seeds,
)


@pytest.fixture
def cloud():
    return np.random.default_rng(0).standard_normal((500, 3))


def test_identical_clouds_score_zero(cloud):
    assert chamfer_l1(cloud, cloud) == 0.0
    assert chamfer_l2(cloud, cloud) == 0.0
    assert emd_exact(cloud, cloud[::-1].copy()) == 0.0
    assert fidelity(cloud, cloud) == 0.0
    assert fscore(cloud, cloud, 1e-6) == (1.0, 1.0, 1.0)


def test_single_point_offset():
    a, b = np.zeros((1, 3)), np.array([[0.0, 0.3, 0.4]])  # |d| = 0.5
    assert chamfer_l1(a, b) == pytest.approx(0.5)
    assert chamfer_l2(a, b) == pytest.approx(0.5)  # 0.25 + 0.25 (sum of the two means)
    assert emd_exact(a, b) == pytest.approx(0.5)
    assert fidelity(a, b) == pytest.approx(0.25)
    assert fscore(a, b, 0.49).f == 0.0
    assert fscore(a, b, 0.5).f == 1.0


def test_translated_sparse_grid():
    # grid spacing 1, shift 0.1 << spacing: every nearest neighbour is the shifted copy
    g = np.stack(np.meshgrid(*[np.arange(5.0)] * 3, indexing="ij"), -1).reshape(-1, 3)
    d = np.array([0.1, 0.0, 0.0])
    assert chamfer_l1(g, g + d) == pytest.approx(0.1)
    assert chamfer_l2(g, g + d) == pytest.approx(0.02)
    assert emd_exact(g, g + d) == pytest.approx(0.1)
    np.testing.assert_allclose(nearest_distances(g, g + d), 0.1)


def test_chamfer_asymmetric_known_value():
    a = np.array([[0.0, 0, 0], [1.0, 0, 0]])
    b = np.array([[0.0, 0, 0]])
    # a -> b: (0 + 1) / 2 = 0.5; b -> a: 0
    assert chamfer_l1(a, b) == pytest.approx(0.25)
    assert chamfer_l2(a, b) == pytest.approx(0.5)
    assert fidelity(a, b) == pytest.approx(0.5)  # inputs -> outputs only
    assert fidelity(b, a) == 0.0  # output contains the input
    f = fscore(a, b, 0.1)  # precision: a in b? pred=a: 1/2; recall: b in a: 1
    assert (f.precision, f.recall) == (0.5, 1.0)
    assert f.f == pytest.approx(2 / 3)


def test_chamfer_vs_dense_reference(cloud):
    other = np.random.default_rng(1).standard_normal((300, 3))
    dm = np.linalg.norm(cloud[:, None] - other[None], axis=-1)
    assert chamfer_l1(cloud, other) == pytest.approx((dm.min(1).mean() + dm.min(0).mean()) / 2)
    assert chamfer_l2(cloud, other) == pytest.approx((dm.min(1) ** 2).mean() + (dm.min(0) ** 2).mean())


def test_emd_vs_brute_force_permutations():
    from itertools import permutations

    rng = np.random.default_rng(2)
    a, b = rng.standard_normal((6, 3)), rng.standard_normal((6, 3))
    cost = np.linalg.norm(a[:, None] - b[None], axis=-1)
    best = min(cost[np.arange(6), list(p)].mean() for p in permutations(range(6)))
    assert emd_exact(a, b) == pytest.approx(best)
    assert emd_exact(a, b) >= chamfer_l1(a, b) - 1e-12  # matching is never shorter than nearest


def test_metric_errors(cloud):
    with pytest.raises(ValueError, match=r"b: expected an \(N, 3\) array with N >= 1, got shape \(0, 3\)"):
        chamfer_l1(cloud, np.zeros((0, 3)))
    with pytest.raises(ValueError, match="a: expected finite values"):
        chamfer_l2(np.full((2, 3), np.nan), cloud)
    with pytest.raises(ValueError, match=r"a: expected an \(N, 3\) array .* got shape \(4, 2\)"):
        chamfer_l1(np.zeros((4, 2)), cloud)
    with pytest.raises(ValueError, match="threshold: expected a positive number"):
        fscore(cloud, cloud, 0)
    with pytest.raises(ValueError, match=r"gt: expected an \(N, 3\) array"):
        fscore(cloud, np.zeros(3), 0.1)
    with pytest.raises(ValueError, match=r"b: expected as many points as a \(500\), got 499"):
        emd_exact(cloud, cloud[:-1])
    with pytest.raises(ValueError, match="a: expected at most 2048 points"):
        emd_exact(np.zeros((2049, 3)), np.zeros((2049, 3)))
    with pytest.raises(ValueError, match="outputs: expected finite values"):
        fidelity(cloud, np.full((2, 3), np.inf))
    with pytest.raises(ValueError, match=r"inputs: expected an \(N, 3\) array with N >= 1"):
        fidelity(np.zeros((0, 3)), cloud)


def _hex_plane(spacing: float, extent: float) -> np.ndarray:
    """Hexagonal lattice on z = 0 covering [0, extent]^2."""
    rows = int(extent / (spacing * math.sqrt(3) / 2)) + 1
    cols = int(extent / spacing) + 1
    pts = [
        ((c + 0.5 * (r % 2)) * spacing, r * spacing * math.sqrt(3) / 2, 0.0)
        for r in range(rows)
        for c in range(cols)
    ]
    return np.array(pts)


def test_uniformity_hex_beats_clumped():
    hexp = _hex_plane(0.01, 1.0)  # ~13k points on a unit square
    m = len(hexp)
    rng = np.random.default_rng(3)
    centres = rng.uniform(0, 1, (200, 2))
    clumped = np.concatenate(
        [centres[rng.integers(0, 200, m)] + rng.normal(0, 0.01, (m, 2)), np.zeros((m, 1))], axis=1
    )
    random = np.concatenate([rng.uniform(0, 1, (m, 2)), np.zeros((m, 1))], axis=1)
    # seeds away from the border so that every disk lies inside the sheet
    seeds = np.concatenate([rng.uniform(0.15, 0.85, (200, 2)), np.zeros((200, 1))], axis=1)
    for p in (0.004, 0.008, 0.012):
        u = [uniformity_pugan(x, seeds, area=1.0, p=p) for x in (hexp, random, clumped)]
        assert u[0] < 0.1 * u[1] < 0.1 * u[2], (p, u)
        n = [nuc(x, seeds, area=1.0, p=p) for x in (hexp, random, clumped)]
        assert n[0] < n[1] < n[2], (p, n)
        assert n[0] < 0.05  # hex: every disk holds ~p*M points


def test_uniformity_known_structure():
    # every disk holds exactly n_hat points on a perfect lattice spacing -> imbalance 0 -> U = 0
    pred = np.array([[0.0, 0, 0], [0.1, 0, 0], [5.0, 0, 0], [5.1, 0, 0]])
    seeds = np.array([[0.05, 0, 0], [5.05, 0, 0]])
    p = 0.5  # n_hat = 2, r = sqrt(area p / pi)
    area = math.pi * 0.2**2 / p  # r = 0.2
    assert uniformity_pugan(pred, seeds, area, p) == 0.0
    assert nuc(pred, seeds, area, p) == 0.0
    # empty disk: imbalance but no clutter term -> contributes 0 to U, shows in NUC
    seeds2 = np.array([[0.05, 0, 0], [50.0, 0, 0]])
    assert uniformity_pugan(pred, seeds2, area, p) == 0.0
    assert nuc(pred, seeds2, area, p) == pytest.approx(0.5)  # counts/n_hat = [1, 0]


def test_uniformity_with_pugan_s_small_disk_rule():
    """PU-GAN's evaluation code leaves out disks with fewer than 5 points and averages over the rest; the default
    rule counts every disk, an empty one as 0. With one full disk and one empty one the two differ by exactly 2x;
    a disk of 3 points scores under the default rule and is left out under PU-GAN's."""
    rng = np.random.default_rng(6)
    sheet = np.concatenate([rng.uniform(0, 1, (4000, 2)), np.zeros((4000, 1))], axis=1)  # irregular: U > 0
    full, empty = [0.5, 0.5, 0.0], [9.0, 9.0, 0.0]
    area, p = 1.0, 0.01
    u_full = uniformity_pugan(sheet, np.array([full]), area, p)
    assert u_full > 0
    both = np.array([full, empty])
    assert uniformity_pugan(sheet, both, area, p) == pytest.approx(u_full / 2)
    assert uniformity_pugan(sheet, both, area, p, skip_below=PUGAN_MIN_DISK_POINTS) == pytest.approx(u_full)
    three = np.concatenate([sheet, [[9.0, 9.0, 0.0], [9.01, 9.0, 0.0], [9.0, 9.013, 0.0]]])
    u3 = [uniformity_pugan(three, np.array([empty]), area, p, skip) for skip in (None, 5)]
    assert u3[0] > 0 and u3[1] == 0.0  # scored by default, left out (nothing left: 0) by PU-GAN's rule
    with pytest.raises(ValueError, match="skip_below: expected an integer >= 2"):
        uniformity_pugan(sheet, both, area, p, skip_below=1)


def test_uniformity_errors():
    pred = np.random.default_rng(4).uniform(0, 1, (100, 3))
    with pytest.raises(ValueError, match="p: expected a fraction in"):
        uniformity_pugan(pred, pred[:5], 1.0, 1.5)
    with pytest.raises(ValueError, match="area: expected a positive number"):
        nuc(pred, pred[:5], 0.0, 0.01)
    with pytest.raises(ValueError, match=r"seeds: expected an \(N, 3\) array with N >= 1"):
        uniformity_pugan(pred, np.zeros((0, 3)), 1.0, 0.01)
    with pytest.raises(ValueError, match=r"pred: expected an \(N, 3\) array with N >= 2"):
        uniformity_pugan(pred[:1], pred[:5], 1.0, 0.01)
    # positive but so small that the radius or the expected count underflows: both metrics gave NaN (0 / 0)
    for fn, area, p in ((uniformity_pugan, 1e-200, 1e-200), (nuc, 1.0, 1e-320)):
        with pytest.raises(ValueError, match=r"area, p: expected a disk of positive radius and expected count"):
            fn(pred, pred[:5], area, p)


def test_uniformity_seeds():
    gt = np.random.default_rng(5).uniform(0, 1, (2000, 3))
    s = uniformity_seeds(gt, 100, seed=0)
    assert s.shape == (100, 3)
    np.testing.assert_array_equal(s, uniformity_seeds(gt, 100, seed=0))
    assert len(np.unique(s, axis=0)) == 100
    assert uniformity_seeds(gt, 100, seed=1, method="random").shape == (100, 3)
    assert uniformity_seeds(gt[:10], 100, seed=1).shape == (10, 3)
    with pytest.raises(ValueError, match="method: expected 'fps' or 'random'"):
        uniformity_seeds(gt, 10, seed=0, method="grid")
    with pytest.raises(ValueError, match="n_seeds: expected an integer >= 1"):
        uniformity_seeds(gt, 0, seed=0)
