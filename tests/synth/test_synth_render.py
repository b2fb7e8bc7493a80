"""Smoke test of the quick-look renderer: meshes and point clouds go to one PNG."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh

from model_core.synth.render import render_mesh_grid, view_rotation


def test_view_rotation_is_a_rotation() -> None:
    for az, el in ((-90.0, 0.0), (-40.0, 22.0), (130.0, 60.0)):
        r = view_rotation(az, el)
        np.testing.assert_allclose(r @ r.T, np.eye(3), atol=1e-12)
        assert np.linalg.det(r) == pytest.approx(1.0)


def test_render_mesh_and_points(tmp_path) -> None:
    mesh = trimesh.creation.box(extents=(4.0, 1.6, 1.5))
    pts = np.random.default_rng(0).normal(size=(500, 3))
    out = render_mesh_grid([mesh, pts], ["box", "cloud"], tmp_path / "grid.png", cols=2, n_samples=5000)
    assert out.exists() and out.stat().st_size > 1000
    with pytest.raises(ValueError, match="titles"):
        render_mesh_grid([mesh], ["a", "b"], tmp_path / "x.png")
    with pytest.raises(ValueError, match="views"):
        render_mesh_grid([mesh], None, tmp_path / "x.png", views=("nowhere",))
