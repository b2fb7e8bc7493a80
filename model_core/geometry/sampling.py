"""Point sampling and neighbourhood queries: farthest point sampling, kNN, ball query, surface sampling.

Shapes: ``N`` reference points, ``M`` samples, ``Q`` queries, ``K`` neighbours, ``V`` vertices, ``F`` faces.
Every fast op has a slow reference beside it (``*_naive``) that the tests compare against.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree

from model_core.geometry.validation import (
    as_array,
    as_metric_points,
    as_points,
    as_rng,
    check_count,
    check_positive,
)

__all__ = [
    "MAX_SAMPLES",
    "farthest_point_sampling",
    "farthest_point_sampling_bucket",
    "farthest_point_sampling_naive",
    "knn",
    "ball_query",
    "sample_surface",
    "resample",
    "resample_indices",
]

# Most points (``ball_query``: Q * k slots) one call of sample_surface, resample(_indices) or ball_query may
# return; larger requests raise ValueError instead of trying to allocate them.
MAX_SAMPLES = 10_000_000


def _check_fps_args(points, m, start_index) -> tuple[np.ndarray, int, int]:
    pts = as_points(points, "points")
    m = check_count(m, "m", 1)
    n = len(pts)
    is_int = isinstance(start_index, int | np.integer) and not isinstance(start_index, bool)
    if not is_int or not 0 <= start_index < n:
        raise ValueError(f"start_index: expected an integer in [0, {n}), got {start_index!r}")
    return pts, min(m, n), int(start_index)


def _normalise_for_fps(pts: np.ndarray) -> np.ndarray:
    """Centre on the bounding box and scale to unit half-extent before fpsample's float32 cast.

    FPS depends only on the order of distances, so the indices are unchanged; without this, squared distances
    of tiny (~1e-20) or huge (~1e20) clouds under- or overflow float32, and far-from-origin clouds lose precision.
    """
    lo, hi = pts.min(axis=0), pts.max(axis=0)
    centred = pts - (lo / 2 + hi / 2)  # halves first: no overflow near the float64 limit
    extent = np.abs(centred).max()
    return centred / extent if extent > 0 else centred


def farthest_point_sampling_naive(points: np.ndarray, m: int, start_index: int = 0) -> np.ndarray:
    """O(N M) reference farthest point sampling in float64.

    Args:
        points: ``(N, 3)`` cloud.
        m: number of samples; ``m >= N`` returns all ``N`` indices (in FPS order), so the result has
            ``min(m, N)`` entries.
        start_index: index of the first sample.
    Returns:
        ``(min(M, N),)`` int64 indices into ``points``, in selection order. Ties in the farthest distance go
        to the **largest** index (the rule fpsample's C++ loop follows, so both agree on grids). Once every
        distinct point is taken (duplicates), the remaining picks repeat an already chosen index.
    """
    pts, m, start = _check_fps_args(points, m, start_index)
    pts = _normalise_for_fps(pts)  # squared distances of 1e-300 (or 1e308) clouds under- (or over-)flow float64
    n = len(pts)
    idx = np.empty(m, dtype=np.int64)
    idx[0] = start
    dist = np.full(n, np.inf)
    for i in range(1, m):
        dist = np.minimum(dist, ((pts - pts[idx[i - 1]]) ** 2).sum(axis=1))
        idx[i] = n - 1 - int(np.argmax(dist[::-1]))  # last maximum
    return idx


def farthest_point_sampling(points: np.ndarray, m: int, start_index: int = 0) -> np.ndarray:
    """Exact farthest point sampling (fpsample's vanilla C++ loop, O(N M)).

    Identical to :func:`farthest_point_sampling_naive` for the same ``start_index`` (tested). fpsample works
    in float32, so the cloud is centred and scaled to unit size first (any scale, any offset works).
    Cost: about 0.5 s for 80k -> 2048 points, 1.4 s for 100k -> 4096 on one core; see
    :func:`farthest_point_sampling_bucket` for a ~40x faster exact variant without a choice of start point.

    Args:
        points: ``(N, 3)`` cloud.
        m: number of samples; ``m >= N`` returns all ``N`` indices in FPS order (``min(M, N)`` entries).
        start_index: index of the first sample (VoteNet's CUDA op starts at 0).
    Returns:
        ``(min(M, N),)`` int64 indices, in selection order (an FPS order: every prefix is itself an FPS).
        A cloud with fewer than ``M`` distinct points yields repeated indices once those are exhausted.
    """
    import fpsample

    pts, m, start = _check_fps_args(points, m, start_index)
    return np.asarray(fpsample.fps_sampling(_normalise_for_fps(pts), m, start_idx=start), dtype=np.int64)


def farthest_point_sampling_bucket(points: np.ndarray, m: int, height: int | None = None) -> np.ndarray:
    """Fast exact FPS (fpsample's QuickFPS, ``bucket_fps_kdline_sampling``), start point chosen by fpsample.

    fpsample 0.3.3 reads ``start_idx`` as a position in its internal KD-tree order, not in the input, so the
    start point cannot be chosen. We pass ``start_idx=0``: the first returned index is a deterministic
    function of the cloud, and the whole sequence equals ``farthest_point_sampling_naive(points, m,
    start_index=idx[0])`` (verified in the tests). Use it where only the FPS property matters, not the start.

    Args:
        points: ``(N, 3)`` cloud.
        m: number of samples; ``m >= N`` returns all ``N`` indices.
        height: KD-tree height (``2**height`` buckets of about ``N / 2**height`` points each); default
            ``clip(log2(N) - 7, 1, 9)``, about 128 points a bucket.
    Returns:
        ``(min(M, N),)`` int64 indices in selection order.
    """
    import fpsample

    pts, m, _ = _check_fps_args(points, m, 0)
    n = len(pts)
    if n < 2:
        return np.zeros(m, dtype=np.int64)
    h = int(np.clip(np.log2(n) - 7, 1, 9)) if height is None else check_count(height, "height", 1)
    h = min(h, int(np.log2(n)))
    normalised = _normalise_for_fps(pts)
    return np.asarray(fpsample.bucket_fps_kdline_sampling(normalised, m, h=h, start_idx=0), dtype=np.int64)


def knn(query: np.ndarray, ref: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]:
    """``k`` nearest neighbours in ``ref`` of every query point (scipy cKDTree).

    Args:
        query: ``(Q, 3)``; ref: ``(N, 3)``; k: ``1 <= k <= N``.
    Returns:
        ``dists (Q, K)`` float64 Euclidean distances (ascending) and ``idx (Q, K)`` int64 indices into
        ``ref``.
    """
    q = as_metric_points(query, "query")
    r = as_metric_points(ref, "ref")
    k = check_count(k, "k", 1)
    if k > len(r):
        raise ValueError(f"k: expected 1 <= k <= N = {len(r)} (number of ref points), got {k}")
    dists, idx = cKDTree(r).query(q, k=k)
    return dists.reshape(len(q), k), idx.reshape(len(q), k).astype(np.int64)


def ball_query(query: np.ndarray, ref: np.ndarray, radius: float, k: int) -> np.ndarray:
    """Up to ``k`` neighbours within ``radius`` of every query, nearest first, padded to ``k``.

    Unlike PointNet++'s CUDA op (first ``k`` by *index*), the hits are the ``k`` *nearest* inside the ball, in
    ascending distance. Rows with fewer than ``k`` hits are padded with their first (nearest) hit; a query
    with no point within ``radius`` gets its nearest neighbour in every slot (so every index is valid for a
    gather). A point at exactly ``radius`` counts as inside.

    Args:
        query: ``(Q, 3)``; ref: ``(N, 3)``; radius: > 0; k: >= 1 (may exceed ``N``), ``Q * k <= MAX_SAMPLES``.
    Returns:
        ``idx (Q, K)`` int64 indices into ``ref``.
    """
    q = as_metric_points(query, "query")
    r = as_metric_points(ref, "ref")
    radius = check_positive(radius, "radius")
    k = check_count(k, "k", 1)
    if len(q) * k > MAX_SAMPLES:
        raise ValueError(f"k: expected Q * k <= MAX_SAMPLES = {MAX_SAMPLES} (Q = {len(q)} queries), got k = {k}")
    tree = cKDTree(r)
    kk = min(k, len(r))
    # distance_upper_bound is strict; nudge it so that points at exactly `radius` count.
    dists, idx = tree.query(q, k=kk, distance_upper_bound=np.nextafter(radius, np.inf))
    dists, idx = dists.reshape(len(q), kk), idx.reshape(len(q), kk)
    miss = ~np.isfinite(dists)  # (Q, kk) slots with no hit (idx == N there)
    no_hit = miss[:, 0]
    if no_hit.any():
        _, nearest = tree.query(q[no_hit], k=1)
        idx[no_hit, 0] = nearest
    idx = np.where(miss, idx[:, :1], idx)
    if kk < k:
        idx = np.concatenate([idx, np.repeat(idx[:, :1], k - kk, axis=1)], axis=1)
    return idx.astype(np.int64)


def sample_surface(
    vertices: np.ndarray, faces: np.ndarray, m: int, seed: int | np.random.Generator | None
) -> tuple[np.ndarray, np.ndarray]:
    """Sample ``m`` points uniformly by area on a triangle mesh.

    Faces are drawn with probability proportional to their area, then a uniform barycentric point inside the
    face (the square-root-free reflection trick). Degenerate faces are never drawn.

    Args:
        vertices: ``(V, 3)``; faces: ``(F, 3)`` integer vertex indices; m: in ``[1, MAX_SAMPLES]``; seed: int or
            Generator.
    Returns:
        ``points (M, 3)`` float64 and ``face_index (M,)`` int64 (the face each point lies on).
    """
    v = as_metric_points(vertices, "vertices", min_points=3)  # face areas of larger ones overflow to inf
    f = as_array(faces, "faces")
    if f.ndim != 2 or f.shape[1] != 3 or len(f) < 1 or not np.issubdtype(f.dtype, np.integer):
        raise ValueError(f"faces: expected an (F, 3) integer array with F >= 1, got {f.shape} {f.dtype}")
    if f.min() < 0 or f.max() >= len(v):
        raise ValueError(f"faces: expected vertex indices in [0, {len(v)}), got [{f.min()}, {f.max()}]")
    m = check_count(m, "m", 1, maximum=MAX_SAMPLES)
    rng = as_rng(seed)
    tri = v[f]  # (F, 3, 3)
    e1, e2 = tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]
    # areas relative to the longest edge coordinate: only their ratios matter, and |e1 x e2|'s squares overflow
    # float64 for edges of ~1e77 (every sample went to the one small face of a mesh with vertices at 1e100)
    scale = max(float(np.abs(e1).max()), float(np.abs(e2).max())) or 1.0
    area = np.linalg.norm(np.cross(e1 / scale, e2 / scale), axis=1)
    cum = np.cumsum(area)
    if not cum[-1] > 0:
        raise ValueError("faces: expected a mesh with positive total area, got 0")
    face_index = np.searchsorted(cum, rng.random(m) * cum[-1], side="right")
    face_index = np.minimum(face_index, len(f) - 1)
    uv = rng.random((m, 2))
    flip = uv.sum(axis=1) > 1.0
    uv[flip] = 1.0 - uv[flip]
    points = tri[face_index, 0] + uv[:, :1] * e1[face_index] + uv[:, 1:] * e2[face_index]
    return points, face_index.astype(np.int64)


def resample_indices(n: int, m: int, seed: int | np.random.Generator | None) -> np.ndarray:
    """Indices that resample ``n`` points to exactly ``m``.

    ``m <= n``: a random subset without replacement. ``m > n``: every point once plus ``m - n`` random
    duplicates (with replacement), shuffled, so no point is lost. ``m <= MAX_SAMPLES``.
    Returns ``(M,)`` int64.
    """
    n = check_count(n, "n", 1, maximum=np.iinfo(np.int64).max)
    m = check_count(m, "m", 1, maximum=MAX_SAMPLES)
    rng = as_rng(seed)
    if m <= n:
        return rng.choice(n, size=m, replace=False).astype(np.int64)
    idx = np.concatenate([np.arange(n), rng.integers(0, n, size=m - n)])
    return rng.permutation(idx).astype(np.int64)


def resample(points: np.ndarray, m: int, seed: int | np.random.Generator | None) -> np.ndarray:
    """Resample an ``(N, 3)`` cloud to ``(M, 3)``, keeping its dtype (see :func:`resample_indices`)."""
    pts = as_points(points, "points")
    return np.asarray(points)[resample_indices(len(pts), m, seed)]
