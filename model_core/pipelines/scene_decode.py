"""Numpy side of the scene detector (no torch: the serving path runs the ONNX graph between these functions).

Before the graph: :func:`height_above_floor` (the extra input feature) and :func:`fps_indices` (the one farthest
point sampling, outside the graph). After it: :func:`decode_boxes` turns head outputs into boxes and
:func:`nms_3d` removes duplicates with ``model_core.geometry.box_iou_3d``.

Heading bins (VoteNet's ``angle2class``): NH bins of width ``2 pi / NH`` centred on ``c * 2 pi / NH``; the residual
is the angle minus the bin centre, in ``[-pi / NH, pi / NH)``. Sizes: one size class per semantic class, residual
= size - the class mean size (``mean_sizes (NS, 3)``, stored with the model's config).

Shapes: N points, M samples, P proposals, NH heading bins, NS size classes, NC classes, K boxes.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np

from model_core.geometry.boxes import Box3D, box_iou_3d
from model_core.geometry.validation import (
    as_array,
    as_points,
    as_rng,
    check_count,
    check_finite,
    check_instance,
    check_positive,
)

__all__ = [
    "DecodedBoxes",
    "height_above_floor",
    "fps_indices",
    "subsample_indices",
    "detector_input",
    "angle_to_class",
    "class_to_angle",
    "decode_boxes",
    "nms_3d",
]


class DecodedBoxes(NamedTuple):
    """P decoded proposals.

    center (P, 3), size (P, 3) (forward, left, up) > 0, heading (P,) in [-pi, pi), label (P,) int64 class id,
    score (P,) objectness probability, class_prob (P,) probability of ``label``, class_probs (P, NC) every class's
    probability (``label`` is its argmax). ``boxes`` gives them as (P, 7) [cx, cy, cz, l, w, h, heading]
    (``Box3D.to_array`` order).
    """

    center: np.ndarray
    size: np.ndarray
    heading: np.ndarray
    label: np.ndarray
    score: np.ndarray
    class_prob: np.ndarray
    class_probs: np.ndarray

    @property
    def boxes(self) -> np.ndarray:
        return np.concatenate([self.center, self.size, self.heading[:, None]], axis=1)


def _numeric(value: object, name: str) -> np.ndarray:
    """``value`` as a float64 array; text, objects or complex numbers are a ValueError naming ``name``."""
    arr = as_array(value, name)
    if arr.size and arr.dtype.kind not in "iuf":
        raise ValueError(f"{name}: expected an array of real numbers, got dtype {arr.dtype}")
    return arr.astype(np.float64)


def height_above_floor(xyz: np.ndarray, percentile: float = 1.0) -> np.ndarray:
    """(N, 1) float32 height above the floor, floor = the ``percentile``-th percentile of z (VoteNet / RfD-Net).

    percentile: in [0, 100]."""
    pts = as_points(xyz, "xyz")
    percentile = check_finite(percentile, "percentile")
    if not 0.0 <= percentile <= 100.0:
        raise ValueError(f"percentile: expected a number in [0, 100], got {percentile}")
    return (pts[:, 2:3] - np.percentile(pts[:, 2], percentile)).astype(np.float32)


def fps_indices(xyz: np.ndarray, m: int) -> np.ndarray:
    """(M,) int64: the first ``m`` indices of an exact FPS over ``xyz (N, 3)``, the detector's ``fps_idx``.

    Uses fpsample's QuickFPS (exact, ~40x faster than the plain loop; its start point is a deterministic function
    of the cloud). A cloud with fewer than ``m`` points is padded by cycling its FPS order, so the graph always
    gets ``m`` centres (duplicated centres give duplicated, harmless groups).
    """
    from model_core.geometry.sampling import MAX_SAMPLES, farthest_point_sampling_bucket

    pts = as_points(xyz, "xyz")
    m = check_count(m, "m", 1, maximum=MAX_SAMPLES)
    idx = farthest_point_sampling_bucket(pts, m)
    if len(idx) < m:
        idx = np.resize(idx, m)  # cycles
    return idx.astype(np.int64)


def detector_input(xyz: np.ndarray, rgb: np.ndarray | None, m1: int) -> tuple[np.ndarray, np.ndarray]:
    """(points (N, 4 or 7) = xyz + height [+ rgb / 255], fps_idx (M1,)) for one scene, as the network reads it.

    xyz (N, 3) finite; rgb None or (N, 3) colours in [0, 255]."""
    xyz = as_points(xyz, "xyz")
    feats = [xyz.astype(np.float32), height_above_floor(xyz)]
    if rgb is not None:
        rgb = as_points(rgb, "rgb")
        if len(rgb) != len(xyz) or rgb.min() < 0 or rgb.max() > 255:
            raise ValueError(f"rgb: expected ({len(xyz)}, 3) colours in [0, 255], got shape {rgb.shape} with values "
                             f"in [{rgb.min():g}, {rgb.max():g}]")
        feats.append((rgb / 255.0).astype(np.float32))
    return np.concatenate(feats, axis=1), fps_indices(xyz, m1)


def subsample_indices(n: int, m: int, rng: int | np.random.Generator) -> np.ndarray:
    """(m,) indices into n points: without replacement when n >= m, else all of them plus random repeats.

    n, m >= 1; rng: a numpy Generator or an int seed (``as_rng``)."""
    from model_core.geometry.sampling import MAX_SAMPLES

    n, m, rng = check_count(n, "n"), check_count(m, "m", maximum=MAX_SAMPLES), as_rng(rng, "rng")
    if n >= m:
        return rng.choice(n, m, replace=False)
    return np.concatenate([rng.permutation(n), rng.choice(n, m - n, replace=True)])


def angle_to_class(angle: np.ndarray, num_bins: int) -> tuple[np.ndarray, np.ndarray]:
    """Finite headings (radians, any range) -> (bin (…,) int64, residual (…,) in [-pi/NH, pi/NH)); num_bins >= 1."""
    num_bins = check_count(num_bins, "num_bins")
    angle = _numeric(angle, "angle")
    if not np.isfinite(angle).all():
        raise ValueError("angle: expected finite headings in radians, got NaN or Inf")
    per = 2 * math.pi / num_bins
    shifted = np.mod(angle + per / 2, 2 * math.pi)
    cls = np.minimum(np.floor(shifted / per).astype(np.int64), num_bins - 1)
    return cls, shifted - (cls * per + per / 2)


def class_to_angle(cls: np.ndarray, residual: np.ndarray, num_bins: int) -> np.ndarray:
    """Inverse of :func:`angle_to_class`, wrapped to [-pi, pi): bins ``cls`` (integers in [0, num_bins)) and finite
    residuals of the same shape; num_bins >= 1."""
    num_bins = check_count(num_bins, "num_bins")
    c = np.asarray(cls)
    if c.dtype.kind not in "iu" or (c.size and (c.min() < 0 or c.max() >= num_bins)):
        raise ValueError(f"cls: expected integer bins in [0, {num_bins}), got dtype {c.dtype}"
                         + (f" with values in [{c.min()}, {c.max()}]" if c.size and c.dtype.kind in "iu" else ""))
    res = np.asarray(residual)
    if res.dtype.kind not in "fiu":
        raise ValueError(f"residual: expected numeric residuals in radians, got dtype {res.dtype}")
    res = res.astype(np.float64)
    if res.shape != c.shape:
        raise ValueError(f"residual: expected the shape of cls {c.shape}, got {res.shape}")
    if not np.isfinite(res).all():
        raise ValueError("residual: expected finite residuals in radians, got NaN or Inf")
    angle = c * (2 * math.pi / num_bins) + res
    return np.mod(angle + math.pi, 2 * math.pi) - math.pi


def _softmax(x: np.ndarray) -> np.ndarray:
    e = np.exp(x - x.max(axis=-1, keepdims=True))
    return e / e.sum(axis=-1, keepdims=True)


def _take(a: np.ndarray, idx: np.ndarray) -> np.ndarray:
    return np.take_along_axis(a, idx[:, None], axis=1)[:, 0]


def decode_boxes(
    center: np.ndarray,
    heading_scores: np.ndarray,
    heading_residuals: np.ndarray,
    size_scores: np.ndarray,
    size_residuals: np.ndarray,
    sem_scores: np.ndarray,
    objectness: np.ndarray,
    mean_sizes: np.ndarray,
    min_size: float = 1e-3,
) -> DecodedBoxes:
    """Head outputs of one scene (the ``VoteNetOutput`` fields without the batch axis) -> boxes.

    Args:
        center: (P, 3); heading_scores, heading_residuals: (P, NH), residuals in radians; size_scores: (P, NS);
        size_residuals: (P, NS, 3) metres; sem_scores: (P, NC) logits; objectness: (P, 2) logits;
        mean_sizes: (NS, 3) > 0; min_size: > 0, sizes are clipped below at this (a residual can push a size to <= 0).
    Returns:
        :class:`DecodedBoxes`; heading = best bin centre + that bin's residual, size = the best size class's mean +
        its residual, label = argmax of the class scores, score = softmax(objectness)[:, 1].
    Raises:
        ValueError naming the argument for a wrong shape or a NaN / Inf value. ``ScenePipeline`` checks the
        network's outputs before they get here: NaN or Inf from the detector is a ``RuntimeError`` (a model fault)
        there; no proposal is dropped silently.
    """
    min_size = check_positive(min_size, "min_size")
    center = as_points(center, "center", min_points=0)
    p = len(center)
    nh = np.asarray(heading_scores).shape[-1] if np.ndim(heading_scores) == 2 else -1
    ms = _numeric(mean_sizes, "mean_sizes")
    ns = len(ms) if ms.ndim == 2 and ms.shape[1] == 3 else -1
    expected = {
        "heading_scores": (p, nh),
        "heading_residuals": (p, nh),
        "size_scores": (p, ns),
        "size_residuals": (p, ns, 3),
        "objectness": (p, 2),
    }
    arrays = {
        "heading_scores": heading_scores,
        "heading_residuals": heading_residuals,
        "size_scores": size_scores,
        "size_residuals": size_residuals,
        "objectness": objectness,
    }
    if nh < 1 or ns < 1:
        raise ValueError(
            f"heading_scores, mean_sizes: expected (P, NH) and (NS, 3) arrays, got shapes "
            f"{np.shape(heading_scores)} and {ms.shape}"
        )
    for name, shape in expected.items():
        if np.shape(arrays[name]) != shape:
            raise ValueError(f"{name}: expected shape {shape} (P = {p} proposals), got {np.shape(arrays[name])}")
    sem = _numeric(sem_scores, "sem_scores")
    if sem.ndim != 2 or len(sem) != p or sem.shape[1] < 1:
        raise ValueError(f"sem_scores: expected a ({p}, NC) array, got shape {sem.shape}")
    hs, hr = _numeric(heading_scores, "heading_scores"), _numeric(heading_residuals, "heading_residuals")
    ss, sr = _numeric(size_scores, "size_scores"), _numeric(size_residuals, "size_residuals")
    obj = _numeric(objectness, "objectness")
    values = {"heading_scores": hs, "heading_residuals": hr, "size_scores": ss, "size_residuals": sr,
              "sem_scores": sem, "objectness": obj, "mean_sizes": ms}
    for name, a in values.items():
        if not np.isfinite(a).all():
            raise ValueError(f"{name}: expected finite values, got {int((~np.isfinite(a)).sum())} NaN or Inf")
    if (ms <= 0).any():
        raise ValueError(f"mean_sizes: expected class mean sizes > 0, got {int((ms <= 0).any(axis=1).sum())} row(s) "
                         "without")
    h_cls = hs.argmax(axis=1)
    heading = class_to_angle(h_cls, _take(hr, h_cls), nh)
    s_cls = ss.argmax(axis=1)
    size = np.maximum(ms[s_cls] + sr[np.arange(p), s_cls], min_size)  # (P, 3)
    sem_p = _softmax(sem)
    label = sem_p.argmax(axis=1)
    score = _softmax(obj)[:, 1]
    return DecodedBoxes(center, size, heading, label.astype(np.int64), score, _take(sem_p, label), sem_p)


def _bev_radius(boxes: np.ndarray) -> np.ndarray:
    return 0.5 * np.hypot(boxes[:, 3], boxes[:, 4])  # (K,) half diagonal of the footprint


def nms_3d(boxes: np.ndarray, scores: np.ndarray, iou: float = 0.25, labels: np.ndarray | None = None) -> np.ndarray:
    """Greedy 3D non-maximum suppression with oriented-box IoU (``geometry.box_iou_3d``).

    Boxes are visited by descending score; a box is dropped when its IoU with an already kept box exceeds
    ``iou``. With ``labels`` only boxes of the same label suppress each other (VoteNet's per-class NMS). Pairs
    whose footprint circles or z ranges do not meet are skipped before the exact IoU (it is 0 there).

    Args:
        boxes: (K, 7) finite [cx, cy, cz, l, w, h, heading], sizes > 0; scores: (K,) finite; iou: threshold in
        [0, 1]; labels: optional (K,) ints.
    Returns:
        (K',) int64 indices of the kept boxes, by descending score.
    """
    b = _numeric(boxes, "boxes")
    if b.ndim != 2 or b.shape[1] != 7:
        raise ValueError(f"boxes: expected a (K, 7) array [cx, cy, cz, l, w, h, heading], got shape {b.shape}")
    s = _numeric(scores, "scores")
    if s.shape != (len(b),):
        raise ValueError(f"scores: expected shape ({len(b)},), got {s.shape}")
    b = as_points(b, "boxes", min_points=0, dims=7)  # finite
    flat = (b[:, 3:6] <= 0).any(axis=1)
    if flat.any():
        raise ValueError(f"boxes: expected sizes l, w, h > 0 in columns 3-5, got {int(flat.sum())} box(es) without")
    if not np.isfinite(s).all():
        raise ValueError(f"scores: expected finite values, got {int((~np.isfinite(s)).sum())} NaN or Inf")
    iou = check_finite(iou, "iou")
    if not 0.0 <= iou <= 1.0:
        raise ValueError(f"iou: expected a threshold in [0, 1], got {iou}")
    lab = np.zeros(len(b), dtype=np.int64) if labels is None else np.asarray(labels)
    if lab.shape != (len(b),):
        raise ValueError(f"labels: expected shape ({len(b)},), got {lab.shape}")
    if lab.size and lab.dtype.kind not in "iu":  # NaN labels never equal each other: overlapping boxes all kept
        raise ValueError(f"labels: expected integer class ids, got dtype {lab.dtype}")
    if len(b) == 0:
        return np.zeros(0, dtype=np.int64)
    order = np.argsort(-s, kind="stable")
    radius = _bev_radius(b)
    cache: dict[int, Box3D] = {}

    def box(i: int) -> Box3D:
        if i not in cache:
            cache[i] = Box3D(center=b[i, :3], size=np.maximum(b[i, 3:6], 1e-9), yaw=float(b[i, 6]))
        return cache[i]

    keep: list[int] = []
    for i in order:
        if keep:
            k = np.asarray(keep)
            near = (
                (lab[k] == lab[i])
                & (np.hypot(*(b[k, :2] - b[i, :2]).T) < radius[k] + radius[i])
                & (np.abs(b[k, 2] - b[i, 2]) < (b[k, 5] + b[i, 5]) / 2)
            )
            if any(box_iou_3d(box(int(j)), box(int(i))) > iou for j in k[near]):
                continue
        keep.append(int(i))
    return np.asarray(keep, dtype=np.int64)


SCORES = ("objectness", "objectness_x_class")
VOTENET_NMS_IOU = 0.25  # VoteNet's per-class NMS, the AP protocol


def select_detections(
    dec: DecodedBoxes, features: np.ndarray, score_threshold: float, max_objects: int, nms_iou: float,
    score: str = "objectness_x_class", per_class_nms: bool = False,
) -> dict[str, np.ndarray]:
    """NMS, threshold and cap over decoded proposals: boxes (K, 7), labels, scores, objectness, class_prob,
    class_probs (K, NC), features (K, C_f), by descending score.

    ``score`` is what ranks, is thresholded and comes back as ``scores``: "objectness" or "objectness_x_class"
    (objectness x the label's probability); ``per_class_nms`` lets only boxes of one label suppress each other.
    features: (P, C_f), one row per proposal; score_threshold: a finite number (kept: score > it); max_objects:
    an integer >= 1; nms_iou: in [0, 1] (``nms_3d``). Anything else is a ValueError naming the argument.
    """
    check_instance(dec, "dec", DecodedBoxes)
    if score not in SCORES:
        raise ValueError(f"score: expected one of {SCORES}, got {score!r}")
    feats = as_array(features, "features")
    if feats.ndim != 2 or len(feats) != len(dec.score):
        raise ValueError(f"features: expected a ({len(dec.score)}, C_f) array, one row per proposal, got shape "
                         f"{feats.shape}")
    score_threshold = check_finite(score_threshold, "score_threshold")  # NaN kept nothing, silently
    max_objects = check_count(max_objects, "max_objects")
    s = dec.score * dec.class_prob if score == "objectness_x_class" else dec.score
    order = nms_3d(dec.boxes, s, nms_iou, labels=dec.label if per_class_nms else None)
    order = order[s[order] > score_threshold][:max_objects]
    return {"boxes": dec.boxes[order], "labels": dec.label[order], "scores": s[order],
            "objectness": dec.score[order], "class_prob": dec.class_prob[order], "class_probs": dec.class_probs[order],
            "features": feats[order]}
