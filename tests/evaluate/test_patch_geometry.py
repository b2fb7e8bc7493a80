"""patch_thickness (model_core/evaluate/checkpoints.py): 0 for flat patches, 1 for round blobs, any orientation;
split_patches: two layers either side of each flat patch; merge_input: the observed points join the FPS pool."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from model_core.evaluate.checkpoints import merge_input, patch_thickness, split_patches
from model_core.geometry.sampling import farthest_point_sampling_bucket
from model_core.geometry.transforms import rotation_z


def test_flat_patches_are_thin_and_round_blobs_are_thick():
    rng = np.random.default_rng(0)
    turns = Rotation.random(8, random_state=1).as_matrix()  # one 3-D rotation per patch: out of every axis plane
    flat = rng.normal(size=(8, 50, 3)) * [0.01, 0.02, 0.0]
    tilted = np.einsum("pij,pnj->pni", turns, flat) + rng.normal(size=(8, 1, 3))  # turned and moved, still flat
    assert patch_thickness(tilted.reshape(-1, 3), 8) == pytest.approx(0.0, abs=1e-6)
    assert patch_thickness((flat @ rotation_z(0.7).T).reshape(-1, 3), 8) == pytest.approx(0.0, abs=1e-6)
    blob = rng.normal(size=(8, 4000, 3)) * 0.01
    assert patch_thickness(blob.reshape(-1, 3), 8) == pytest.approx(1.0, abs=0.1)
    half = np.einsum("pij,pnj->pni", turns, rng.normal(size=(8, 4000, 3)) * [0.02, 0.02, 0.01])
    assert patch_thickness(half.reshape(-1, 3), 8) == pytest.approx(0.5, abs=0.05)


def test_rows_must_split_into_the_coarse_points():
    with pytest.raises(ValueError, match="multiple of num_coarse"):
        patch_thickness(np.zeros((10, 3)), 3)


def test_split_patches_moves_half_the_copies_each_way_along_the_patch_normal():
    """Flat 3 x 6 grids of copies (the layout of the grid codes), turned and moved: every copy moves by `half`
    along the normal of its patch, a checkerboard of them each way, and the patch becomes thick."""
    rng = np.random.default_rng(1)
    rows, cols = np.meshgrid(np.arange(3) * 0.01, np.arange(6) * 0.01, indexing="ij")
    grid = np.stack([rows.ravel(), cols.ravel(), np.zeros(18)], 1)  # (18, 3) in the plane z = 0
    turn = rotation_z(0.4) @ np.array([[1, 0, 0], [0, 0, -1], [0, 1, 0]])  # the plane stands upright
    normal = turn @ [0.0, 0.0, 1.0]
    dense = np.concatenate([grid @ turn.T + rng.normal(size=3) for _ in range(4)])  # (72, 3)
    out = split_patches(dense, 4, 0.003)
    shift = (out - dense).reshape(4, 18, 3)
    along = shift @ normal  # (4, 18)
    np.testing.assert_allclose(np.abs(along), 0.003, atol=1e-12)
    np.testing.assert_allclose(shift - along[..., None] * normal, 0.0, atol=1e-12)  # along the normal only
    assert (along > 0).sum(axis=1).tolist() == [9] * 4
    assert patch_thickness(out, 4) > patch_thickness(dense, 4) + 0.1
    with pytest.raises(ValueError, match="multiple of num_coarse"):
        split_patches(dense, 5, 0.003)


def test_merge_input_puts_the_observed_points_in_the_pool_the_final_fps_draws_from():
    """Observed points away from a dense output are all kept by the FPS of the merged cloud (each is farther from
    every other point than the sampled cloud's spacing), so their distance to the output becomes 0."""
    rng = np.random.default_rng(2)
    dense = rng.uniform(-0.5, 0.5, size=(4000, 3)).astype(np.float32)
    observed = np.array([[2.0, 0, 0], [0, 2.0, 0], [0, 0, 2.0]])
    merged = merge_input(dense, observed)
    assert merged.shape == (4003, 3) and merged.dtype == np.float32
    np.testing.assert_array_equal(merged[:4000], dense)
    np.testing.assert_allclose(merged[4000:], observed)
    kept = merged[farthest_point_sampling_bucket(merged, 2000)]
    for p in observed.astype(np.float32):
        assert np.abs(kept - p).sum(axis=1).min() == 0.0
    with pytest.raises(ValueError, match="dense, points"):
        merge_input(dense, observed[:, :2])
