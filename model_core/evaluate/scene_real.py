"""The served scene pipeline (ONNX) on real ScanNet scans, for evaluation only (``../shared/real-data``).

- ``scannet/scene0470_00``: the reconstructed mesh's vertices (raw ScanNet frame, z up) and the 7 oriented
  Scan2CAD-derived boxes (5 chairs, 1 table, 1 trash bin): AP@0.25 per class present, and for each GT box the
  best same-class detection's IoU (found = IoU >= 0.25); over 5 draws of the detector's input points, how many GT
  boxes of each class are found one-to-one.
- ``scannet/scene0000_00/01/02``: VoteNet's 50,000-point exports with axis-aligned boxes labelled by NYU40 id;
  the ids of our classes (table 7, chair 5, bookshelf 10, sofa 6, cabinet 3, bathtub 36, garbage bin 39 ->
  trash bin; no display class exists there) are kept, the rest ignored.

Per scan and class: point-to-mesh distance (mean unsquared distance from the scan points inside each confident
detection's box to its mesh). A picture of each scan with boxes and meshes. Missing data -> the scan is skipped
and listed under ``skipped``. Nothing here is used for training or tuning.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import numpy as np

from model_core.geometry.boxes import Box3D, box_iou_3d, points_in_box

NYU40_TO_CLASS = {7: "table", 5: "chair", 10: "bookshelf", 6: "sofa", 39: "trash_bin", 3: "cabinet", 36: "bathtub"}
SCENE0000 = ("scene0000_00", "scene0000_01", "scene0000_02")


def load_real_scenes(root: str | Path, classes: list[str]) -> tuple[list[dict[str, Any]], list[str]]:
    """[{name, xyz (N, 3), gt (K, 7), gt_labels (K,)}], skipped names. ``root`` is ``real-data``."""
    from model_core.data.ply import read_ply_mesh
    from model_core.data.scannet import read_scan2cad_boxes, read_votenet_scene

    scannet = Path(root) / "scannet"
    scenes, skipped = [], []
    d = scannet / "scene0470_00"
    mesh_path, box_path = d / "scene0470_00_vh_clean_2.ply", d / "gt_boxes_scene0470_00_derived.json"
    if mesh_path.exists() and box_path.exists():
        boxes = read_scan2cad_boxes(box_path)
        scenes.append({"name": "scene0470_00", "xyz": np.asarray(read_ply_mesh(mesh_path)[0].points, np.float64),
                       "gt": np.array([[*b.center, *b.size, b.heading] for b in boxes]),
                       "gt_labels": np.array([classes.index(b.class_name) for b in boxes], dtype=np.int64)})
    else:
        skipped.append("scene0470_00")
    for name in SCENE0000:
        prefix = scannet / name / name
        if not Path(f"{prefix}_vert.npy").exists():
            skipped.append(name)
            continue
        s = read_votenet_scene(prefix)
        keep = [i for i, k in enumerate(s.bbox[:, 6].astype(int)) if k in NYU40_TO_CLASS]
        gt = np.array([[*s.bbox[i, :6], 0.0] for i in keep]).reshape(-1, 7)
        labels = np.array([classes.index(NYU40_TO_CLASS[int(s.bbox[i, 6])]) for i in keep], dtype=np.int64)
        scenes.append({"name": name, "xyz": s.vert[:, :3].astype(np.float64), "gt": gt, "gt_labels": labels})
    return scenes, skipped


def _best_matches(boxes: np.ndarray, labels: np.ndarray, gt: np.ndarray, gt_labels: np.ndarray) -> list[dict]:
    out = []
    for k in range(len(gt)):
        g = Box3D.from_array(gt[k])
        ious = [box_iou_3d(Box3D.from_array(boxes[i]), g) for i in np.flatnonzero(labels == gt_labels[k])]
        any_iou = [box_iou_3d(Box3D.from_array(b), g) for b in boxes]
        out.append({"gt": k, "best_iou_same_class": float(max(ious, default=0.0)),
                    "best_iou_any_class": float(max(any_iou, default=0.0)),
                    "found": bool(max(ious, default=0.0) >= 0.25)})
    return out


def found_one_to_one(boxes: np.ndarray, labels: np.ndarray, gt: np.ndarray, gt_labels: np.ndarray,
                     iou: float = 0.25) -> dict[int, int]:
    """Per GT class id: how many of its GT boxes get a detection of their class at IoU >= ``iou``, each detection
    used for at most one GT box (a maximum matching, so two GT boxes one detection straddles count once)."""
    from scipy.optimize import linear_sum_assignment

    out = {}
    for c in sorted(set(np.asarray(gt_labels).tolist())):
        g = [Box3D.from_array(b) for b in gt[gt_labels == c]]
        d = [Box3D.from_array(b) for b in boxes[labels == c]]
        ok = np.array([[box_iou_3d(a, b) >= iou for b in g] for a in d], dtype=float).reshape(len(d), len(g))
        rows, cols = linear_sum_assignment(-ok)
        out[int(c)] = int(ok[rows, cols].sum())
    return out


def run_real(models_dir: str | Path, root: str | Path, figures_dir: str | Path | None = "docs/img",
             mesh_resolution: int = 32, ap_score_threshold: float = 0.05,
             mesh_score_threshold: float = 0.5, threads: int = 2,
             seeds: tuple[int, ...] = (0, 1, 2, 3, 4)) -> dict[str, Any]:
    """AP@0.25 (classes present), GT matches and point-to-mesh distance per class on the real scans (the answer of
    seed 0, what the service gives), and AP@0.25 and the GT boxes found (:func:`found_one_to_one`) for each of
    ``seeds``, the draws of the detector's input points."""
    from model_core.evaluate.scene import AP_PROTOCOLS, ap_predictions, detection_ap, point_to_mesh_distance
    from model_core.pipelines.scene import ScenePipeline

    pipe = ScenePipeline(models_dir, threads=threads)
    classes = pipe.classes
    scenes, skipped = load_real_scenes(root, classes)
    out: dict[str, Any] = {"skipped": skipped, "scenes": {}, "classes": classes}
    for sc in scenes:
        xyz = sc["xyz"]
        det = pipe.detect(xyz, ap_score_threshold, 128, per_class_nms=True)  # VoteNet's AP protocol
        points = pipe.detector_points(xyz)[:, :3]
        gts = [(sc["gt"], sc["gt_labels"])]
        aps = {p: detection_ap([ap_predictions(det["boxes"], det["scores"], det["class_probs"], points, p)], gts,
                               0.25, len(classes)) for p in AP_PROTOCOLS}
        ap = aps["argmax"]
        draws = []
        for seed in seeds:  # seed 0 is the detection above (the pipeline's default draw)
            d = det if seed == 0 else pipe.detect(xyz, ap_score_threshold, 128, per_class_nms=True, seed=seed)
            pd = ap_predictions(d["boxes"], d["scores"], d["class_probs"], pipe.detector_points(xyz, seed)[:, :3],
                                "argmax")
            ap_d = detection_ap([pd], gts, 0.25, len(classes))["ap"]
            found = found_one_to_one(d["boxes"], d["labels"], sc["gt"], sc["gt_labels"])
            draws.append({"seed": int(seed), "ap25": {classes[c]: float(ap_d[c]) for c in found},
                          "found": {classes[c]: n for c, n in found.items()}})
        res = pipe.reconstruct(xyz, mesh_score_threshold, 64, mesh_resolution)
        p2m: dict[str, list[float]] = {}
        for o in res.objects:
            inside = xyz[points_in_box(xyz, Box3D.from_array(o.box))]
            if len(inside):
                p2m.setdefault(o.label, []).append(point_to_mesh_distance(inside, o.mesh))
        present = sorted({classes[k] for k in sc["gt_labels"]})
        entry = {
            "points": int(len(xyz)),
            "gt_per_class": {c: int((sc["gt_labels"] == classes.index(c)).sum()) for c in present},
            "ap25": {c: float(ap["ap"][classes.index(c)]) for c in present},
            "mAP25_present": float(np.nanmean([ap["ap"][classes.index(c)] for c in present])) if present else math.nan,
            "ap25_votenet": {c: float(aps["votenet"]["ap"][classes.index(c)]) for c in present},
            "mAP25_present_votenet": (float(np.nanmean([aps["votenet"]["ap"][classes.index(c)] for c in present]))
                                      if present else math.nan),
            "matches": [{**m, "class": classes[int(sc["gt_labels"][m["gt"]])]}
                        for m in _best_matches(det["boxes"], det["labels"], sc["gt"], sc["gt_labels"])],
            "detections_over_threshold": {c: sum(o.label == c for o in res.objects) for c in classes},
            "point_to_mesh_m": {c: float(np.mean(v)) for c, v in p2m.items()},
            "draws": draws,
            "timing_ms": res.timing_ms,
        }
        if figures_dir is not None:
            from model_core.synth.render_scene import plot_reconstruction

            path = plot_reconstruction(xyz, [(o.box, o.label_id, o.mesh) for o in res.objects],
                                       Path(figures_dir) / f"scene_real_{sc['name']}.png", classes,
                                       gt_boxes=sc["gt"], title=sc["name"])
            entry["figure"] = str(path)
        out["scenes"][sc["name"]] = entry
    return out


def markdown_real(result: dict[str, Any]) -> str:
    lines = ["## Real ScanNet scans (evaluation only)", ""]
    if result["skipped"]:
        lines += [f"Skipped (not found): {', '.join(result['skipped'])}", ""]
    lines += ["| scan | GT boxes (our classes) | AP@0.25 per class present, VoteNet protocol | mean | "
              "AP@0.25, argmax label | mean | point-to-mesh (mm) |", "|---|---|---|---|---|---|---|"]
    for name, e in result["scenes"].items():
        gt = ", ".join(f"{c} {n}" for c, n in e["gt_per_class"].items())
        ap_v = ", ".join(f"{c} {v:.2f}" for c, v in e["ap25_votenet"].items())
        ap = ", ".join(f"{c} {v:.2f}" for c, v in e["ap25"].items())
        p2m = ", ".join(f"{c} {v * 1000:.0f}" for c, v in e["point_to_mesh_m"].items()) or "-"
        lines.append(f"| {name} | {gt} | {ap_v} | {e['mAP25_present_votenet']:.3f} | {ap} | "
                     f"{e['mAP25_present']:.3f} | {p2m} |")
    for name, e in result["scenes"].items():
        if name != "scene0470_00":
            continue
        lines += ["", "scene0470_00, each GT box and the best detection of its class (found = IoU >= 0.25):", "",
                  "| GT | class | best IoU, same class | best IoU, any class | found |", "|---|---|---|---|---|"]
        for m in e["matches"]:
            lines.append(f"| {m['gt']} | {m['class']} | {m['best_iou_same_class']:.2f} | "
                         f"{m['best_iou_any_class']:.2f} | {'yes' if m['found'] else 'no'} |")
    lines += ["", "Each draw of the detector's input points: GT boxes found (a detection of the class at IoU >= 0.25, "
              "each detection for one GT box at most) and AP@0.25 (argmax label):", "",
              "| scan | draw | found | AP@0.25 |", "|---|---|---|---|"]
    for name, e in result["scenes"].items():
        for d in e.get("draws", []):
            found = ", ".join(f"{c} {n}/{e['gt_per_class'][c]}" for c, n in d["found"].items())
            ap = ", ".join(f"{c} {v:.2f}" for c, v in d["ap25"].items())
            lines.append(f"| {name} | {d['seed']} | {found} | {ap} |")
    return "\n".join(lines) + "\n"


def synthetic_figures(models_dir: str | Path, data_dir: str | Path, figures_dir: str | Path = "docs/img",
                      scenes: tuple[int, ...] = (0, 1, 2), split: str = "test", mesh_resolution: int = 32,
                      threads: int = 2) -> list[Path]:
    """Pictures of held-out synthetic scenes through the served pipeline, GT boxes dashed."""
    from model_core.data.scenes import SceneShards
    from model_core.pipelines.scene import ScenePipeline
    from model_core.synth.render_scene import plot_reconstruction

    pipe = ScenePipeline(models_dir, threads=threads)
    data = SceneShards(data_dir, split)
    paths = []
    for i in scenes:
        vert, boxes, _, _ = data[i]
        res = pipe.reconstruct(vert[:, :3], 0.5, 64, mesh_resolution)
        paths.append(plot_reconstruction(vert[:, :3], [(o.box, o.label_id, o.mesh) for o in res.objects],
                                         Path(figures_dir) / f"scene_synthetic_{split}_{i}.png", pipe.classes,
                                         gt_boxes=boxes[:, :7], title=f"synthetic {split} scene {i}"))
    return paths
