import numpy as np
import pytest

from model_core.geometry.sampling import (
    ball_query,
    farthest_point_sampling,
    farthest_point_sampling_bucket,
    farthest_point_sampling_naive,
    knn,
    resample,
    resample_indices,
    sample_surface,
)


@pytest.mark.parametrize(("n", "m", "start"), [(50, 10, 0), (500, 100, 7), (3000, 256, 2999), (200, 200, 3)])
def test_fps_equals_naive(n, m, start):
    pts = np.random.default_rng(n).standard_normal((n, 3))
    fast = farthest_point_sampling(pts, m, start_index=start)
    assert fast.dtype == np.int64 and fast.shape == (m,)
    np.testing.assert_array_equal(fast, farthest_point_sampling_naive(pts, m, start_index=start))


def test_fps_far_from_origin_and_float32():
    pts = np.random.default_rng(1).uniform(0, 4, (800, 3)) + np.array([60.0, 15.0, -1.7])
    ref = farthest_point_sampling_naive(pts, 64, 5)
    np.testing.assert_array_equal(farthest_point_sampling(pts, 64, 5), ref)
    np.testing.assert_array_equal(farthest_point_sampling(pts.astype(np.float32), 64, 5)[:8], ref[:8])


def test_fps_grid_ties_match_naive():
    g = np.stack(np.meshgrid(np.arange(5), np.arange(5), np.arange(3), indexing="ij"), -1).reshape(-1, 3)
    for start in (0, 7, 74):
        np.testing.assert_array_equal(
            farthest_point_sampling(g, 75, start), farthest_point_sampling_naive(g, 75, start)
        )


def test_fps_m_at_least_n_returns_all_in_fps_order():
    pts = np.random.default_rng(2).standard_normal((30, 3))
    idx = farthest_point_sampling(pts, 100, start_index=4)
    assert len(idx) == 30 and sorted(idx.tolist()) == list(range(30)) and idx[0] == 4
    np.testing.assert_array_equal(idx, farthest_point_sampling_naive(pts, 100, 4))
    assert farthest_point_sampling(np.zeros((1, 3)), 5).tolist() == [0]


def test_fps_prefix_property():
    pts = np.random.default_rng(3).standard_normal((1000, 3))
    idx = farthest_point_sampling(pts, 256)
    sub = farthest_point_sampling(pts[idx], 64)
    np.testing.assert_array_equal(idx[sub], idx[:64])


def test_fps_bucket_is_exact_fps_from_its_first_index():
    pts = np.random.default_rng(4).standard_normal((5000, 3))
    idx = farthest_point_sampling_bucket(pts, 512)
    assert idx.dtype == np.int64 and len(set(idx.tolist())) == 512
    np.testing.assert_array_equal(idx, farthest_point_sampling_naive(pts, 512, int(idx[0])))
    np.testing.assert_array_equal(idx, farthest_point_sampling_bucket(pts.copy(), 512))  # deterministic
    assert farthest_point_sampling_bucket(pts[:3], 10).shape == (3,)


@pytest.mark.parametrize("height", [3, 6, 9])
def test_fps_bucket_is_exact_for_any_tree_height(height):
    """The KD-tree height is a speed knob (the completion pipeline sets its own): the samples are an exact FPS."""
    pts = np.random.default_rng(5).standard_normal((3000, 3))
    idx = farthest_point_sampling_bucket(pts, 2500, height=height)  # most points kept, as for the dense output
    assert len(set(idx.tolist())) == 2500
    np.testing.assert_array_equal(idx, farthest_point_sampling_naive(pts, 2500, int(idx[0])))


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"points": np.zeros((0, 3)), "m": 4}, r"points: expected an \(N, 3\) array with N >= 1"),
        ({"points": np.full((4, 3), np.nan), "m": 4}, "points: expected finite values"),
        ({"points": np.zeros((4, 2)), "m": 4}, r"got shape \(4, 2\)"),
        ({"points": np.zeros((4, 3)), "m": 0}, "m: expected an integer >= 1"),
        (
            {"points": np.zeros((4, 3)), "m": 2, "start_index": 4},
            r"start_index: expected an integer in \[0, 4\)",
        ),
        ({"points": np.zeros((4, 3)), "m": 2, "start_index": -1}, "start_index"),
    ],
)
@pytest.mark.parametrize("fn", [farthest_point_sampling, farthest_point_sampling_naive])
def test_fps_errors(fn, kwargs, match):
    with pytest.raises(ValueError, match=match):
        fn(**kwargs)


def test_knn_vs_brute_force():
    rng = np.random.default_rng(5)
    q, r = rng.standard_normal((40, 3)), rng.standard_normal((300, 3))
    d, idx = knn(q, r, 8)
    assert d.shape == idx.shape == (40, 8) and idx.dtype == np.int64
    full = np.linalg.norm(q[:, None] - r[None], axis=-1)
    np.testing.assert_array_equal(idx, np.argsort(full, axis=1)[:, :8])
    np.testing.assert_allclose(d, np.sort(full, axis=1)[:, :8])
    d1, i1 = knn(q, r, 1)
    assert d1.shape == (40, 1) and i1.shape == (40, 1)


def test_knn_errors():
    with pytest.raises(ValueError, match=r"k: expected 1 <= k <= N = 5"):
        knn(np.zeros((2, 3)), np.zeros((5, 3)), 6)
    with pytest.raises(ValueError, match="query: expected finite values"):
        knn(np.full((2, 3), np.nan), np.zeros((5, 3)), 1)
    with pytest.raises(ValueError, match=r"ref: expected an \(N, 3\) array with N >= 1"):
        knn(np.zeros((2, 3)), np.zeros((0, 3)), 1)


def _ball_query_brute(q, r, radius, k):
    full = np.linalg.norm(q[:, None] - r[None], axis=-1)
    out = np.empty((len(q), k), dtype=np.int64)
    for i, row in enumerate(full):
        order = np.argsort(row)
        hits = order[row[order] <= radius][:k]
        if len(hits) == 0:
            hits = order[:1]
        out[i] = np.concatenate([hits, np.repeat(hits[:1], k - len(hits))])
    return out


def test_ball_query_vs_brute_force():
    rng = np.random.default_rng(6)
    q, r = rng.uniform(-1, 1, (100, 3)), rng.uniform(-1, 1, (400, 3))
    q[0] = [10.0, 10.0, 10.0]  # no hit: nearest neighbour everywhere
    for radius, k in [(0.2, 16), (0.5, 8), (0.05, 4)]:
        np.testing.assert_array_equal(ball_query(q, r, radius, k), _ball_query_brute(q, r, radius, k))


def test_ball_query_padding_and_boundary():
    ref = np.array([[0.0, 0, 0], [1.0, 0, 0], [5.0, 0, 0]])
    idx = ball_query(np.array([[0.0, 0, 0], [4.0, 0, 0], [20.0, 0, 0]]), ref, 1.0, 5)
    assert idx.tolist() == [[0, 1, 0, 0, 0], [2, 2, 2, 2, 2], [2, 2, 2, 2, 2]]  # |1 - 0| == r counts


def test_ball_query_errors():
    with pytest.raises(ValueError, match="radius: expected a positive number"):
        ball_query(np.zeros((1, 3)), np.zeros((3, 3)), 0.0, 2)
    with pytest.raises(ValueError, match="k: expected an integer >= 1"):
        ball_query(np.zeros((1, 3)), np.zeros((3, 3)), 1.0, 0)


def _unit_square():
    v = np.array([[0.0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0], [0, 0, 5]])
    f = np.array([[0, 1, 2], [0, 2, 3], [0, 0, 4]])  # last face degenerate
    return v, f


def test_sample_surface_on_mesh_uniform_and_seeded():
    v, f = _unit_square()
    pts, fi = sample_surface(v, f, 20000, seed=0)
    assert pts.shape == (20000, 3) and fi.shape == (20000,) and fi.dtype == np.int64
    assert set(np.unique(fi).tolist()) == {0, 1}  # the zero-area face is never drawn
    assert np.all(pts[:, 2] == 0) and pts[:, :2].min() >= 0 and pts[:, :2].max() <= 1
    # lies on its own triangle: face 0 has x >= y, face 1 has y >= x
    assert np.all(pts[fi == 0, 0] >= pts[fi == 0, 1] - 1e-12)
    assert np.all(pts[fi == 1, 1] >= pts[fi == 1, 0] - 1e-12)
    hist = np.histogram2d(pts[:, 0], pts[:, 1], bins=4, range=[[0, 1], [0, 1]])[0]
    assert np.abs(hist / hist.mean() - 1).max() < 0.1
    p2, f2 = sample_surface(v, f, 20000, seed=0)
    np.testing.assert_array_equal(pts, p2)
    np.testing.assert_array_equal(fi, f2)


def test_sample_surface_area_weighting():
    v = np.array([[0.0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1], [3, 0, 1], [0, 3, 1]])
    f = np.array([[0, 1, 2], [3, 4, 5]])  # areas 0.5 and 4.5
    _, fi = sample_surface(v, f, 50000, seed=1)
    assert abs((fi == 1).mean() - 0.9) < 0.01


def test_sample_surface_errors():
    v, f = _unit_square()
    with pytest.raises(ValueError, match=r"faces: expected an \(F, 3\) integer array"):
        sample_surface(v, f.astype(float), 10, 0)
    with pytest.raises(ValueError, match=r"faces: expected vertex indices in \[0, 5\)"):
        sample_surface(v, f + 3, 10, 0)
    with pytest.raises(ValueError, match="faces: expected a mesh with positive total area"):
        sample_surface(v, f[2:], 10, 0)
    with pytest.raises(ValueError, match=r"vertices: expected an \(N, 3\) array with N >= 3"):
        sample_surface(v[:2], f, 10, 0)
    with pytest.raises(ValueError, match="vertices: expected finite values"):
        sample_surface(np.full((5, 3), np.nan), f, 10, 0)


def test_resample():
    pts = np.arange(30, dtype=np.float32).reshape(10, 3)
    down = resample(pts, 6, seed=0)
    assert down.shape == (6, 3) and down.dtype == np.float32
    assert len({tuple(p) for p in down}) == 6  # no replacement
    up = resample(pts, 25, seed=0)
    assert up.shape == (25, 3) and {tuple(p) for p in up} == {tuple(p) for p in pts}  # every point kept
    np.testing.assert_array_equal(resample(pts, 25, seed=3), resample(pts, 25, seed=3))
    assert sorted(resample_indices(10, 10, 0).tolist()) == list(range(10))
    with pytest.raises(ValueError, match=r"points: expected an \(N, 3\) array with N >= 1"):
        resample(np.zeros((0, 3)), 4, 0)
    with pytest.raises(ValueError, match="m: expected an integer >= 1"):
        resample(pts, 0, 0)
