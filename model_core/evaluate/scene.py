"""Scene reconstruction metrics and the synthetic evaluation: detection AP, shape quality per class and method.

Detection (VoteNet's ``eval_det``): per class, all detections of all scenes sorted by score (objectness x class
probability); each takes the GT box of its scene and class with the highest 3D IoU, taken or not, and is a true
positive when that IoU > threshold (strictly, as VoteNet) and the box is still free, else a false positive (a
duplicate whose best box is taken does not fall back to another one). AP is the VOC
all-points area under the precision / recall curve (precision made monotone from the right). Classes without
GT boxes get NaN and are left out of the mean.

Shape quality (per matched detection; metres, unsquared unless said otherwise):
- :func:`point_to_mesh_distance`: mean distance from the scan points inside the predicted box to the mesh
  surface (the main figure, also computable on real scans);
- :func:`mesh_chamfer`: symmetric Chamfer (mean of the two one-way mean distances) between surface samples of
  the predicted and the ground-truth mesh (synthetic only);
- :func:`volumetric_iou`: IoU of the two solids, by uniform samples in their joint bounds and ray-parity
  occupancy (synthetic only);
- :func:`paper_cd_x1000`: **the paper's own form, not a standard Chamfer** (REFERENCES.md §2): squared distance
  from each scan point inside the 1.2x enlarged box to the nearest mesh *vertex*, x1000, averaged over the
  points (or over a zero-padded array of ``pad_to`` slots, as the paper's code does). Reported in its own
  column only.

:func:`run` evaluates a detector, the class-mean and box baselines and any number of weakly supervised encoders on
held-out synthetic scenes, with ground-truth meshes rebuilt from the scene seeds (``synth.scenes.make_scene``).

Shapes: N points, K boxes, P detections, V vertices, F faces.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import numpy as np
import trimesh

from model_core.cli import write_report
from model_core.geometry.boxes import Box3D, box_iou_3d, points_in_box
from model_core.geometry.validation import as_array, as_points, as_rng, as_vector, check_count, check_finite

# ----------------------------------------------------------------------------------------------------------
# detection


def average_precision(recall: np.ndarray, precision: np.ndarray) -> float:
    """VOC all-points AP: area under the monotone (from the right) precision envelope of ``recall (D,)``."""
    rec = np.concatenate([[0.0], np.asarray(recall, dtype=np.float64), [1.0]])
    prec = np.concatenate([[0.0], np.asarray(precision, dtype=np.float64), [0.0]])
    prec = np.maximum.accumulate(prec[::-1])[::-1]
    i = np.flatnonzero(rec[1:] != rec[:-1])
    return float(((rec[i + 1] - rec[i]) * prec[i + 1]).sum())


def _check_scene_lists(pred: list, gt: list) -> None:
    if not isinstance(pred, list | tuple) or not isinstance(gt, list | tuple) or len(pred) != len(gt):
        raise ValueError("pred, gt: expected two lists with one entry per scene, of the same length")


def _scene_entry(entry: Any, name: str, num_classes: int, with_scores: bool) -> tuple[np.ndarray, ...]:
    """One scene of :func:`detection_ap`'s ``pred`` (boxes, labels, scores) or ``gt`` (boxes, labels), checked:
    boxes (P, 7) finite with sizes > 0, labels (P,) class ids in [0, num_classes), scores (P,) finite."""
    fields = "(boxes, labels, scores)" if with_scores else "(boxes, labels)"
    if not isinstance(entry, tuple | list) or len(entry) != 2 + with_scores:
        raise ValueError(f"{name}: expected a tuple {fields}, got {type(entry).__name__}"
                         + (f" of {len(entry)}" if isinstance(entry, tuple | list) else ""))
    boxes = as_array(entry[0], f"{name} boxes")
    boxes = as_points(np.zeros((0, 7)) if boxes.size == 0 else boxes, f"{name} boxes", min_points=0, dims=7)
    flat = (boxes[:, 3:6] <= 0).any(axis=1)
    if flat.any():
        raise ValueError(f"{name} boxes: expected sizes l, w, h > 0 in columns 3-5, got {int(flat.sum())} box(es) "
                         "without")
    labels = as_array(entry[1], f"{name} labels")
    if labels.shape != (len(boxes),) and not (labels.size == 0 == len(boxes)):
        raise ValueError(f"{name} labels: expected shape ({len(boxes)},), one per box, got {labels.shape}")
    whole = labels.dtype.kind in "iu" or (labels.dtype.kind == "f" and bool(np.isfinite(labels).all())
                                          and bool((labels == np.round(labels)).all()))
    if labels.size and (not whole or labels.min() < 0 or labels.max() >= num_classes):
        raise ValueError(f"{name} labels: expected class ids in [0, {num_classes}), got dtype {labels.dtype}"
                         + (f" with values in [{labels.min()}, {labels.max()}]" if labels.dtype.kind in "iuf" else ""))
    out = (boxes, labels.astype(np.int64).reshape(len(boxes)))
    if not with_scores:
        return out
    scores = as_array(entry[2], f"{name} scores")
    if scores.size == 0 == len(boxes):
        scores = np.zeros(0)
    return (*out, as_vector(scores, f"{name} scores", len(boxes)))


def detection_ap(
    pred: list[tuple[np.ndarray, np.ndarray, np.ndarray]],
    gt: list[tuple[np.ndarray, np.ndarray]],
    iou_threshold: float = 0.25,
    num_classes: int = 8,
) -> dict[str, Any]:
    """Per-class AP and mAP over scenes.

    Args:
        pred: per scene (boxes (P, 7) [cx, cy, cz, l, w, h, heading], labels (P,), scores (P,));
        gt: per scene (boxes (K, 7), labels (K,)); labels are class ids in [0, num_classes), sizes > 0, every value
        finite; iou_threshold: in [0, 1], a match needs IoU > this; num_classes: >= 1.
    Returns:
        {"ap": [NC floats, NaN without GT], "mAP": mean over classes with GT, "num_gt": [NC], "num_pred": [NC]}.
    Raises:
        ValueError naming the argument (and the scene, ``pred[s]`` / ``gt[s]``) for anything else.
    """
    _check_scene_lists(pred, gt)
    num_classes = check_count(num_classes, "num_classes")
    iou_threshold = check_finite(iou_threshold, "iou_threshold")
    if not 0.0 <= iou_threshold <= 1.0:
        raise ValueError(f"iou_threshold: expected a number in [0, 1], got {iou_threshold}")
    preds = [_scene_entry(p, f"pred[{s}]", num_classes, True) for s, p in enumerate(pred)]
    gts_all = [_scene_entry(g, f"gt[{s}]", num_classes, False) for s, g in enumerate(gt)]
    aps, n_gt, n_pred = [], [], []
    for c in range(num_classes):
        dets: list[tuple[float, int, np.ndarray]] = []
        gts: list[list[Box3D]] = []
        for s, ((pb, pl, ps), (gb, gl)) in enumerate(zip(preds, gts_all, strict=True)):
            dets += [(float(sc), s, b) for b, sc in zip(pb[pl == c], ps[pl == c], strict=True)]
            gts.append([Box3D.from_array(b) for b in gb[gl == c]])
        npos = sum(len(g) for g in gts)
        n_gt.append(npos)
        n_pred.append(len(dets))
        if npos == 0:
            aps.append(math.nan)
            continue
        dets.sort(key=lambda d: -d[0])
        used = [np.zeros(len(g), dtype=bool) for g in gts]
        tp = np.zeros(len(dets))
        for j, (_, s, b) in enumerate(dets):
            if not gts[s]:
                continue
            box = Box3D.from_array(b)
            ious = np.array([box_iou_3d(box, g) for g in gts[s]])
            k = int(ious.argmax())
            if ious[k] > iou_threshold and not used[s][k]:
                tp[j], used[s][k] = 1.0, True
        ctp, cfp = np.cumsum(tp), np.cumsum(1.0 - tp)
        rec = ctp / npos
        prec = ctp / np.maximum(ctp + cfp, np.finfo(np.float64).eps)
        aps.append(average_precision(rec, prec))
    valid = [a for a in aps if not math.isnan(a)]
    return {"ap": aps, "mAP": float(np.mean(valid)) if valid else math.nan, "num_gt": n_gt, "num_pred": n_pred}


AP_PROTOCOLS = ("votenet", "argmax")
MIN_POINTS_IN_BOX = 5  # VoteNet's evaluation drops proposals with fewer input points inside


def ap_predictions(boxes: np.ndarray, scores: np.ndarray, class_probs: np.ndarray, points: np.ndarray,
                   protocol: str) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """One scene's (boxes, labels, scores) for :func:`detection_ap` from its detections: boxes (K, 7), objectness
    scores (K,), class_probs (K, NC) and the detector's input points (N, 3).

    "votenet" is the protocol VoteNet's published numbers use (its ``parse_predictions`` with
    ``per_class_proposal`` and ``remove_empty_box``): proposals with fewer than ``MIN_POINTS_IN_BOX`` of the
    detector's input points inside are dropped, and every other box is a candidate of *every* class c with score
    objectness x p(c). "argmax" is stricter: each box counts once, for its argmax class, with objectness x p(label).
    """
    boxes, scores, probs = np.asarray(boxes).reshape(-1, 7), np.asarray(scores), np.asarray(class_probs)
    if protocol == "argmax":
        return boxes, probs.argmax(axis=1), scores * probs.max(axis=1)
    if protocol != "votenet":
        raise ValueError(f"protocol: expected one of {AP_PROTOCOLS}, got {protocol!r}")
    full = np.array([points_in_box(points, Box3D.from_array(b)).sum() >= MIN_POINTS_IN_BOX for b in boxes],
                    dtype=bool).reshape(-1)
    k, nc = probs[full].shape
    return (np.repeat(boxes[full], nc, axis=0), np.tile(np.arange(nc), k),
            (scores[full, None] * probs[full]).reshape(-1))


def protocol_aps(pred: dict[str, list], gts: list, num_classes: int) -> dict[str, Any]:
    """{"ap25", "ap50"} for the "argmax" predictions and {"ap25_votenet", "ap50_votenet"} for "votenet"."""
    out = {}
    for protocol in AP_PROTOCOLS:
        suffix = "" if protocol == "argmax" else f"_{protocol}"
        out[f"ap25{suffix}"] = detection_ap(pred[protocol], gts, 0.25, num_classes)
        out[f"ap50{suffix}"] = detection_ap(pred[protocol], gts, 0.5, num_classes)
    return out


# ----------------------------------------------------------------------------------------------------------
# shape metrics


def _closest_on_triangles(p: np.ndarray, a: np.ndarray, b: np.ndarray, c: np.ndarray) -> np.ndarray:
    """Closest points (m, F, 3) on triangles (F, 3) x3 to points (m, 1, 3) (Ericson, Real-Time Collision Det.)."""
    ab, ac, ap = b - a, c - a, p - a
    d1, d2 = (ab * ap).sum(-1), (ac * ap).sum(-1)
    bp = p - b
    d3, d4 = (ab * bp).sum(-1), (ac * bp).sum(-1)
    cp = p - c
    d5, d6 = (ab * cp).sum(-1), (ac * cp).sum(-1)
    va, vb, vc = d3 * d6 - d5 * d4, d5 * d2 - d1 * d6, d1 * d4 - d3 * d2
    denom = va + vb + vc
    with np.errstate(divide="ignore", invalid="ignore"):
        v = vb / denom
        w = vc / denom
        out = a + ab * v[..., None] + ac * w[..., None]  # interior
        t_ab = d1 / (d1 - d3)
        t_ac = d2 / (d2 - d6)
        t_bc = (d4 - d3) / ((d4 - d3) + (d5 - d6))
    cases = [  # Ericson's early returns in reverse order: a later case takes precedence
        ((va <= 0) & (d4 - d3 >= 0) & (d5 - d6 >= 0), b + (c - b) * np.nan_to_num(t_bc)[..., None]),  # edge bc
        ((vb <= 0) & (d2 >= 0) & (d6 <= 0), a + ac * np.nan_to_num(t_ac)[..., None]),  # edge ac
        ((d6 >= 0) & (d5 <= d6), np.broadcast_to(c, out.shape)),  # vertex c
        ((vc <= 0) & (d1 >= 0) & (d3 <= 0), a + ab * np.nan_to_num(t_ab)[..., None]),  # edge ab
        ((d3 >= 0) & (d4 <= d3), np.broadcast_to(b, out.shape)),  # vertex b
        ((d1 <= 0) & (d2 <= 0), np.broadcast_to(a, out.shape)),  # vertex a
    ]
    for mask, value in cases:
        out = np.where(mask[..., None], value, out)
    return out


def point_to_mesh_distance_naive(points: np.ndarray, mesh: trimesh.Trimesh, chunk: int = 64) -> np.ndarray:
    """(N,) exact unsigned distance from ``points (N, 3)`` to the triangles of ``mesh``, brute force (reference)."""
    pts = as_points(points, "points", min_points=0)
    tri = np.asarray(mesh.triangles, dtype=np.float64)  # (F, 3, 3)
    a, b, c = tri[:, 0][None], tri[:, 1][None], tri[:, 2][None]
    out = np.empty(len(pts))
    for s in range(0, len(pts), chunk):
        p = pts[s : s + chunk, None, :]  # (m, 1, 3)
        q = _closest_on_triangles(p, a, b, c)  # (m, F, 3)
        out[s : s + chunk] = np.sqrt(((q - p) ** 2).sum(-1).min(axis=1))
    return out


def point_to_mesh_distances(points: np.ndarray, mesh: trimesh.Trimesh) -> np.ndarray:
    """(N,) exact unsigned distance from each point to the mesh surface (Open3D's BVH ray-casting scene)."""
    import open3d as o3d

    pts = as_points(points, "points", min_points=0)
    if not isinstance(mesh, trimesh.Trimesh) or len(mesh.faces) == 0:
        raise ValueError("mesh: expected a non-empty trimesh.Trimesh")
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(np.asarray(mesh.vertices, np.float32), np.asarray(mesh.faces, np.uint32))
    return scene.compute_distance(o3d.core.Tensor(pts.astype(np.float32))).numpy().astype(np.float64)


def point_to_mesh_distance(points: np.ndarray, mesh: trimesh.Trimesh) -> float:
    """Mean unsquared distance (metres) from ``points (N, 3)``, N >= 1, to the surface of ``mesh``."""
    return float(point_to_mesh_distances(as_points(points, "points", min_points=1), mesh).mean())


def mesh_chamfer(a: trimesh.Trimesh, b: trimesh.Trimesh, n: int = 10_000, seed: int = 0) -> float:
    """Symmetric Chamfer distance (metres, unsquared): (mean_p d(p, B) + mean_q d(q, A)) / 2, ``n`` samples each.

    Distances are from surface samples of one mesh to the exact surface of the other.
    """
    n = check_count(n, "n")
    rng = as_rng(seed)
    pa, _ = trimesh.sample.sample_surface(a, n, seed=int(rng.integers(2**31)))
    pb, _ = trimesh.sample.sample_surface(b, n, seed=int(rng.integers(2**31)))
    return float((point_to_mesh_distances(pa, b).mean() + point_to_mesh_distances(pb, a).mean()) / 2)


def _occupancy(mesh: trimesh.Trimesh, points: np.ndarray) -> np.ndarray:
    import open3d as o3d

    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(np.asarray(mesh.vertices, np.float32), np.asarray(mesh.faces, np.uint32))
    occ = scene.compute_occupancy(o3d.core.Tensor(points.astype(np.float32)), nsamples=3)
    return occ.numpy() > 0.5


def volumetric_iou(a: trimesh.Trimesh, b: trimesh.Trimesh, n: int = 100_000, seed: int = 0) -> float:
    """Volume IoU of two closed meshes from ``n`` uniform samples in their joint bounding box (ray parity, 3 rays)."""
    n = check_count(n, "n")
    for name, m in (("a", a), ("b", b)):
        if not isinstance(m, trimesh.Trimesh) or len(m.faces) == 0:
            raise ValueError(f"{name}: expected a non-empty trimesh.Trimesh")
    lo = np.minimum(a.bounds[0], b.bounds[0])
    hi = np.maximum(a.bounds[1], b.bounds[1])
    pts = as_rng(seed).uniform(lo, hi, size=(n, 3))
    ia, ib = _occupancy(a, pts), _occupancy(b, pts)
    union = (ia | ib).sum()
    return float((ia & ib).sum() / union) if union else 0.0


def paper_cd_x1000(
    points: np.ndarray, box: np.ndarray, vertices: np.ndarray, scale: float = 1.2, pad_to: int | None = None
) -> float:
    """**The paper's metric, not a standard Chamfer**: squared distance from each scan point inside the ``scale``
    (1.2x) enlarged box to the nearest mesh *vertex*, x1000.

    Averaged over those points, or with ``pad_to`` summed and divided by ``pad_to`` (the paper's code averages a
    zero-padded array of 50,000 slots). It grows with point density and rewards coarse meshes near the scan;
    report it only in its own, labelled column. 0 when no point is inside.
    """
    from scipy.spatial import cKDTree

    pts = as_points(points, "points", min_points=0)
    verts = as_points(vertices, "vertices", min_points=1)
    inside = pts[points_in_box(pts, Box3D.from_array(box), scale)]
    if len(inside) == 0:
        return 0.0
    d2 = cKDTree(verts).query(inside)[0] ** 2
    denom = len(d2) if pad_to is None else check_count(pad_to, "pad_to", minimum=len(d2))
    return float(1000.0 * d2.sum() / denom)


# ----------------------------------------------------------------------------------------------------------
# evaluation on held-out synthetic scenes


def match_detections(
    boxes: np.ndarray, labels: np.ndarray, scores: np.ndarray, gt_boxes: np.ndarray, gt_labels: np.ndarray,
    iou_threshold: float = 0.25,
) -> list[tuple[int, int]]:
    """Greedy one-to-one (detection, GT) pairs of the same class with IoU >= ``iou_threshold``, by score."""
    used: set[int] = set()
    pairs = []
    for i in np.argsort(-np.asarray(scores), kind="stable"):
        box = Box3D.from_array(boxes[i])
        best, best_iou = -1, iou_threshold
        for k in np.flatnonzero(np.asarray(gt_labels) == labels[i]):
            if int(k) in used:
                continue
            iou = box_iou_3d(box, Box3D.from_array(gt_boxes[k]))
            if iou >= best_iou:
                best, best_iou = int(k), iou
        if best >= 0:
            used.add(best)
            pairs.append((int(i), best))
    return pairs


def _decode_mesh(prior: Any, z: Any, box: np.ndarray, resolution: int, extent: float) -> trimesh.Trimesh:
    import torch

    from model_core.pipelines.scene_objects import grid_points, mesh_from_grid

    grid = torch.from_numpy(grid_points(resolution, extent))[None]
    with torch.no_grad():
        values = prior.decoder(grid, z.reshape(1, -1)).numpy()[0]
    return mesh_from_grid(values, box, extent)


def _shape_metrics(mesh: trimesh.Trimesh, gt_mesh: trimesh.Trimesh, xyz: np.ndarray, box: np.ndarray,
                   n_samples: int, seed: int) -> dict[str, float]:
    if len(mesh.faces) == 0:
        return {"point_to_mesh": math.nan, "chamfer": math.nan, "iou": 0.0, "paper_cd_x1000": math.nan,
                "empty_mesh": 1.0}
    in_box = xyz[points_in_box(xyz, Box3D.from_array(box))]
    return {
        "point_to_mesh": point_to_mesh_distance(in_box, mesh) if len(in_box) else math.nan,
        "chamfer": mesh_chamfer(mesh, gt_mesh, n_samples, seed),
        "iou": volumetric_iou(mesh, gt_mesh, 10 * n_samples, seed),
        "paper_cd_x1000": paper_cd_x1000(xyz, box, mesh.vertices),
        "empty_mesh": 0.0,
    }


def _detector_points(det_ckpt: dict, num_points: int | None = None) -> int:
    """Input points per room the evaluation feeds the detector: ``num_points``, or by default as many as it was
    trained on."""
    if num_points is not None:
        return check_count(num_points, "num_points")
    return int(det_ckpt.get("train_config", {}).get("num_points", 16384))


def _detect_room(detector: Any, num_points: int, vert: np.ndarray, seed: int, room: int, score_threshold: float) -> Any:
    """The evaluation's detections of one room: input points drawn by the room's own generator ``(seed, room)``,
    per-class NMS at 0.25, up to 256 boxes (VoteNet's protocol)."""
    from model_core.pipelines.scene_decode import VOTENET_NMS_IOU
    from model_core.train.scene import detect_scene

    return detect_scene(detector, vert[:, :3], None, num_points, np.random.default_rng([seed, room]),
                        score_threshold, VOTENET_NMS_IOU, 256)


def _object_meshes(prior, prior_points: int | None, encoders: dict, xyz: np.ndarray, box: np.ndarray, label: int,
                   features: np.ndarray, rng_seed: list[int], mesh_resolution: int, extent: float) -> dict:
    """{method: mesh} for one matched detection: the box itself, the prior's class mean, the prior's own encoder on
    the grouped scan points (when ``prior_points`` is given) and each weak encoder. Each encoder groups the points
    with a generator of its own from ``rng_seed``, so no method's points depend on which others run, and as it was
    trained (``train.scene.train_weak``): its ``object_points`` within its ``group_radius``, cropped to the box
    enlarged by its ``crop_scale`` when that is > 0 (such an encoder can be evaluated here, not exported)."""
    import torch

    from model_core.pipelines.scene_objects import box_mesh, group_object_points

    meshes = {"box": box_mesh(box),
              "class_mean": _decode_mesh(prior, prior.class_means[label], box, mesh_resolution, extent)}
    if prior_points is not None:  # the prior's own encoder on the scan, no weak supervision (a reference row)
        rng = np.random.default_rng(rng_seed)
        pts = torch.from_numpy(group_object_points(xyz, box, prior_points, 1.0, rng))[None]
        with torch.no_grad():
            meshes["prior_encoder"] = _decode_mesh(prior, prior.encoder(pts), box, mesh_resolution, extent)
    for name, (enc, enc_prior, ckpt) in encoders.items():
        wcfg = ckpt.get("train_config", {})
        rng = np.random.default_rng(rng_seed)
        crop = float(wcfg.get("crop_scale") or 0.0)
        pts = torch.from_numpy(group_object_points(xyz, box, int(wcfg.get("object_points", 2048)),
                                                   float(wcfg.get("group_radius", 1.0)), rng,
                                                   crop if crop > 0 else None))[None]
        with torch.no_grad():
            z = enc(pts, torch.from_numpy(features)[None]) if ckpt["weak"]["variant"] == "sp" else enc(pts)
        meshes[name] = _decode_mesh(enc_prior, z, box, mesh_resolution, extent)
    return meshes


def run(
    detector_ckpt: str | Path,
    prior_ckpt: str | Path,
    weak: dict[str, str | Path],
    data_dir: str | Path,
    out: str | Path,
    scenes: int = 50,
    split: str = "test",
    mesh_resolution: int = 32,
    extent: float = 0.55,
    ap_score_threshold: float = 0.05,
    mesh_score_threshold: float = 0.5,
    n_samples: int = 2000,
    seed: int = 0,
    prior_encoder: bool = True,
    num_points: int | None = None,
) -> dict[str, Any]:
    """Detection AP and per-class shape quality on ``scenes`` held-out synthetic scenes; writes out.json / out.md.

    Methods: "box" (the predicted box as a mesh), "class_mean" (the prior's class-mean embedding decoded into the
    box), "prior_encoder" (the prior's own encoder on the grouped scan points: no weak supervision, a reference
    row; ``prior_encoder=False`` leaves it out) and each ``weak`` entry name -> checkpoint of
    ``train.scene.train_weak``. Shapes are scored on
    detections with objectness > ``mesh_score_threshold`` matched to a GT object (same class, IoU >= 0.25).
    ``num_points``: detector input points per room (default: as many as the detector was trained on).
    """
    from model_core.data.scenes import SceneShards
    from model_core.synth.furniture import CLASSES
    from model_core.synth.scenes import make_scene
    from model_core.train.scene import load_detector, load_shape_prior, load_weak

    detector, det_ckpt = load_detector(detector_ckpt)
    prior, prior_ck = load_shape_prior(prior_ckpt)
    ptc = prior_ck.get("train_config", {})
    prior_points = int(ptc.get("encoder_points") or ptc.get("n_surface", 2048))
    encoders = {name: load_weak(path) for name, path in weak.items()}
    num_points = _detector_points(det_ckpt, num_points)
    data = SceneShards(data_dir, split)
    n = min(check_count(scenes, "scenes"), len(data))
    pred_ap: dict[str, list] = {p: [] for p in AP_PROTOCOLS}
    gts, rows = [], []
    for i in range(n):
        vert, gt_boxes, _, _ = data[i]
        xyz = vert[:, :3].astype(np.float64)
        # one generator per scene (in _detect_room) and one per (scene, detection, method): a scene's detections and
        # each method's grouped points do not depend on which other methods are evaluated, or in which order
        det = _detect_room(detector, num_points, vert, seed, i, ap_score_threshold)
        for protocol in AP_PROTOCOLS:
            pred_ap[protocol].append(ap_predictions(det.boxes, det.scores, det.class_probs, det.points, protocol))
        gts.append((gt_boxes[:, :7], gt_boxes[:, 7].astype(np.int64)))
        keep = np.flatnonzero(det.scores > mesh_score_threshold)
        pairs = match_detections(det.boxes[keep], det.labels[keep], det.scores[keep], gt_boxes[:, :7],
                                 gt_boxes[:, 7].astype(np.int64))
        if not pairs:
            continue
        scene = make_scene(int(data.seeds[i]))
        for j, k in pairs:
            d = int(keep[j])
            rng_seed = [seed, i, d]
            meshes = _object_meshes(prior, prior_points if prior_encoder else None, encoders, xyz, det.boxes[d],
                                    int(det.labels[d]), det.features[d], rng_seed, mesh_resolution, extent)
            for method, mesh in meshes.items():
                rows.append({"scene": i, "class": CLASSES[int(det.labels[d])], "method": method,
                             **_shape_metrics(mesh, scene.objects[k].mesh, xyz, det.boxes[d], n_samples, seed)})
    result = {
        "scenes": n,
        "split": split,
        "seed": seed,
        "detector": str(detector_ckpt),
        "num_points": num_points,
        "classes": list(CLASSES),
        **protocol_aps(pred_ap, gts, len(CLASSES)),
        "shapes": _aggregate(rows, list(CLASSES)),
        "weak": {name: str(path) for name, path in weak.items()},
        "rows": rows,
    }
    write_report(out, result, markdown_report(result), indent=1, default=float)
    return result


def ap_over_draws(
    detector_ckpt: str | Path, data_dir: str | Path, scenes: int = 20, split: str = "val",
    seeds: tuple[int, ...] = (0, 1, 2, 3, 4), ap_score_threshold: float = 0.05, num_points: int | None = None,
) -> dict[str, Any]:
    """Detection AP@0.25 / @0.5 for several draws of the detector's input points (``run``'s draw for each seed),
    under both protocols of :func:`ap_predictions` ("ap25" etc.: argmax; "ap25_votenet" etc.: VoteNet's).
    ``num_points``: input points per room (default: as many as the detector was trained on).

    The detector sees a random subset of each room; on 20 rooms, mAP@0.25 moves by a few hundredths from one draw to
    the next, so detectors are compared on the mean over draws. Returns per-seed mAPs, their mean and sample std.
    """
    from model_core.data.scenes import SceneShards
    from model_core.synth.furniture import CLASSES
    from model_core.train.scene import load_detector

    detector, det_ckpt = load_detector(detector_ckpt)
    num_points = _detector_points(det_ckpt, num_points)
    data = SceneShards(data_dir, split)
    rooms = [data[i] for i in range(min(check_count(scenes, "scenes"), len(data)))]
    out: dict[str, Any] = {"detector": str(detector_ckpt), "split": split, "scenes": len(rooms), "seeds": list(seeds),
                           "num_points": num_points}
    keys = ("ap25", "ap50", "ap25_votenet", "ap50_votenet")
    out.update({key: [] for key in keys})
    for seed in seeds:
        pred: dict[str, list] = {p: [] for p in AP_PROTOCOLS}
        gts = []
        for i, (vert, gt_boxes, _, _) in enumerate(rooms):
            det = _detect_room(detector, num_points, vert, seed, i, ap_score_threshold)
            for protocol in AP_PROTOCOLS:
                pred[protocol].append(ap_predictions(det.boxes, det.scores, det.class_probs, det.points,
                                                     protocol))
            gts.append((gt_boxes[:, :7], gt_boxes[:, 7].astype(np.int64)))
        for key, ap in protocol_aps(pred, gts, len(CLASSES)).items():
            out[key].append(ap["mAP"])
    for key in keys:
        v = np.asarray(out[key], dtype=np.float64)
        out[f"{key}_mean"] = float(v.mean())
        out[f"{key}_std"] = float(v.std(ddof=1)) if len(v) > 1 else 0.0
    return out


def _aggregate(rows: list[dict], classes: list[str]) -> dict[str, dict[str, dict[str, float]]]:
    """method -> metric -> class (and 'overall') -> mean over matched detections (NaN-free means)."""
    out: dict[str, dict[str, dict[str, float]]] = {}
    metrics = ("point_to_mesh", "chamfer", "iou", "paper_cd_x1000", "empty_mesh")  # empty meshes: NaN distances
    for method in dict.fromkeys(r["method"] for r in rows):
        out[method] = {}
        for m in metrics:
            per = {}
            for c in [*classes, "overall"]:
                vals = [r[m] for r in rows if r["method"] == method and (c == "overall" or r["class"] == c)]
                vals = [v for v in vals if not math.isnan(v)]
                per[c] = float(np.mean(vals)) if vals else math.nan
            out[method][m] = per
    return out


def _fmt(v: float, scale: float = 1.0) -> str:
    return "-" if v is None or math.isnan(v) else f"{v * scale:.3f}"


def markdown_report(result: dict[str, Any]) -> str:
    """Tables: AP per class at 0.25 / 0.5, then one table per shape metric (methods x classes)."""
    classes = result["classes"]
    lines = [f"# Scene reconstruction, {result['scenes']} synthetic {result['split']} scenes "
             f"(seed {result.get('seed', 0)}"
             + (f", {result['num_points']} detector input points" if "num_points" in result else "") + ")", "",
             "| | " + " | ".join(classes) + " | mAP |", "|---" * (len(classes) + 2) + "|"]
    for key, name in (("ap25_votenet", "AP@0.25, VoteNet protocol"), ("ap50_votenet", "AP@0.5, VoteNet protocol"),
                      ("ap25", "AP@0.25, argmax label"), ("ap50", "AP@0.5, argmax label")):
        if key not in result:  # results written before the VoteNet protocol was added
            continue
        ap = result[key]
        lines.append(f"| {name} | " + " | ".join(_fmt(a) for a in ap["ap"]) + f" | {_fmt(ap['mAP'])} |")
    titles = {
        "point_to_mesh": "Mean distance from in-box scan points to the mesh surface (mm)",
        "chamfer": "Mesh-to-GT-mesh Chamfer, unsquared, symmetric mean (mm)",
        "iou": "Volumetric IoU with the GT mesh",
        "paper_cd_x1000": "The paper's form (NOT a Chamfer distance): squared distance from scan points in the 1.2x "
        "box "
        "to the nearest mesh vertex, x1000",
    }
    scale = {"point_to_mesh": 1000.0, "chamfer": 1000.0, "iou": 1.0, "paper_cd_x1000": 1.0}
    for m, title in titles.items():
        lines += ["", f"## {title}", "", "| method | " + " | ".join(classes) + " | overall |",
                  "|---" * (len(classes) + 2) + "|"]
        for method, per in result["shapes"].items():
            vals = " | ".join(_fmt(per[m][c], scale[m]) for c in [*classes, "overall"])
            lines.append(f"| {method} | {vals} |")
    return "\n".join(lines) + "\n"
