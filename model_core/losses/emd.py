"""Earth mover's distance for training: exact assignment on random equal-size subsets.

The exact EMD between two 1024-point clouds (Hungarian, scipy) costs ~65 ms per sample on these CPUs; between
512-point random subsets it costs ~12 ms. Training therefore solves the assignment exactly on a fresh random
subset of each cloud every step (no gradient through the solver: the assignment is piecewise constant) and
back-propagates through the matched distances. Subsampling both clouds makes this an approximation of the full
EMD that over-estimates it; `python -m model_core.losses.emd` measures the gap against the exact full solver
(`model_core.geometry.metrics.emd_exact`), written down in docs/completion.md.

Shapes: B batch, N points per cloud, S subset size.
"""

from __future__ import annotations

import numpy as np
import torch
from scipy.optimize import linear_sum_assignment


def _assignment(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Column index matched to each row of the (S, S) distance problem a (S, 3), b (S, 3)."""
    cost = np.linalg.norm(a[:, None, :] - b[None, :, :], axis=2)  # (S, S)
    _, cols = linear_sum_assignment(cost)
    return cols


def emd_subset(a: torch.Tensor, b: torch.Tensor, subset: int = 512, generator: torch.Generator | None = None):
    """Approximate EMD per sample (B,): mean matched unsquared distance on random `subset`-point subsets.

    a (B, N, 3), b (B, N', 3); each cloud is subsampled to min(subset, N, N') points independently.
    """
    if a.ndim != 3 or b.ndim != 3 or a.shape[0] != b.shape[0] or a.shape[-1] != 3 or b.shape[-1] != 3:
        raise ValueError(
            f"a, b: expected (B, N, 3) and (B, N', 3), got {tuple(a.shape)} and {tuple(b.shape)}"
        )
    s = min(subset, a.shape[1], b.shape[1])
    losses = []
    for i in range(a.shape[0]):
        ia = torch.randperm(a.shape[1], generator=generator)[:s]
        ib = torch.randperm(b.shape[1], generator=generator)[:s]
        sa, sb = a[i, ia], b[i, ib]  # (S, 3)
        cols = _assignment(sa.detach().cpu().double().numpy(), sb.detach().cpu().double().numpy())
        matched = sb[torch.as_tensor(cols, device=b.device)]  # (S, 3)
        losses.append(((sa - matched) ** 2).sum(-1).add(1e-12).sqrt().mean())
    return torch.stack(losses)


def _measure(n: int = 1024, trials: int = 10, seed: int = 0) -> None:
    """Print the subset approximation's relative error against the exact full EMD, on car-like clouds."""
    import time

    from model_core.geometry.metrics import emd_exact

    rng = np.random.default_rng(seed)
    gen = torch.Generator().manual_seed(seed)
    for subset in (256, 512, 1024):
        errs, times = [], []
        for _ in range(trials):
            a = rng.normal(size=(n, 3)) * [0.25, 0.1, 0.1]
            b = rng.normal(size=(n, 3)) * [0.25, 0.1, 0.1] + [0.02, 0, 0]
            t0 = time.perf_counter()
            approx = float(emd_subset(torch.tensor(a[None]), torch.tensor(b[None]), subset, gen))
            times.append(time.perf_counter() - t0)
            errs.append(approx / emd_exact(a, b) - 1)
        print(
            f"N={n}, subset={subset}: approx/exact - 1 = {np.mean(errs):+.1%} "
            f"(range {np.min(errs):+.1%} .. {np.max(errs):+.1%}), {np.median(times) * 1e3:.0f} ms per sample"
        )


if __name__ == "__main__":
    _measure()
