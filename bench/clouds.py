"""The benchmark's input: a seeded partial scan of a car-sized ellipsoid in the canonical object frame."""

from __future__ import annotations

import numpy as np

# canonical frame (docs/conventions.md): x forward (car length 1), y up, z across; a car is ~1 x 0.4 x 0.4
SEMI_AXES = (0.5, 0.2, 0.2)


def partial_cloud(n: int, seed: int = 0) -> np.ndarray:
    """(N, 3) float32 points on the half of an ellipsoid seen from one side (z > -0.05), canonical frame."""
    if not isinstance(n, int | np.integer) or n < 1:
        raise ValueError(f"n: expected an integer >= 1, got {n!r}")
    rng = np.random.default_rng(seed)
    out = np.empty((0, 3))
    while len(out) < n:
        d = rng.normal(size=(2 * n + 16, 3))
        d /= np.linalg.norm(d, axis=1, keepdims=True)
        p = d * SEMI_AXES  # (K, 3) on the surface
        out = np.concatenate([out, p[p[:, 2] > -0.05]])
    return out[:n].astype(np.float32)
