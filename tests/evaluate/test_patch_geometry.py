"""patch_thickness (model_core/evaluate/checkpoints.py): 0 for flat patches, 1 for round blobs, any orientation."""

from __future__ import annotations

import numpy as np
import pytest

from model_core.evaluate.checkpoints import patch_thickness
from model_core.geometry.transforms import rotation_z


def test_flat_patches_are_thin_and_round_blobs_are_thick():
    rng = np.random.default_rng(0)
    flat = rng.normal(size=(8, 50, 3)) * [0.01, 0.02, 0.0]
    tilted = flat @ rotation_z(0.7).T + rng.normal(size=(8, 1, 3))  # turned and moved, still flat
    blob = rng.normal(size=(8, 4000, 3)) * 0.01
    assert patch_thickness(tilted.reshape(-1, 3), 8) == pytest.approx(0.0, abs=1e-6)
    assert patch_thickness(blob.reshape(-1, 3), 8) == pytest.approx(1.0, abs=0.1)
    half = rng.normal(size=(8, 4000, 3)) * [0.02, 0.02, 0.01]
    assert patch_thickness(half.reshape(-1, 3), 8) == pytest.approx(0.5, abs=0.05)


def test_rows_must_split_into_the_coarse_points():
    with pytest.raises(ValueError, match="multiple of num_coarse"):
        patch_thickness(np.zeros((10, 3)), 3)
