"""How the served post-processing of detections (score, NMS, threshold) trades precision for recall.

The served answer is one list of objects, so what matters to a caller is not AP but how many of the boxes above
the threshold are real objects (precision) and how many of the objects get a box (recall), both counted with
:func:`model_core.evaluate.scene.match_detections` (right class, IoU >= 0.25, one box per object). Each variant
post-processes the same proposals (``ScenePipeline.proposals``, ONNX Runtime) of held-out synthetic rooms; the
AP column ranks the variant's class-agnostic list by its own score (VoteNet's AP uses per-class NMS instead).

    python -m model_core.evaluate scene-served --models-dir models --data data/scenes-v1 --split val --scenes 20
"""

from __future__ import annotations

from itertools import product
from pathlib import Path
from typing import Any

import numpy as np

from model_core.evaluate.scene import detection_ap, match_detections
from model_core.geometry.validation import check_count
from model_core.pipelines.scene_decode import SCORES, select_detections


def served_variants(
    models_dir: str | Path, data_dir: str | Path, split: str = "val", scenes: int = 20, seeds: tuple[int, ...] = (0,),
    nms_ious: tuple[float, ...] = (0.25, 0.1, 0.05), thresholds: tuple[float, ...] = (0.5, 0.7),
    scores: tuple[str, ...] = SCORES,
) -> dict[str, Any]:
    """One row per (score, NMS IoU, threshold): boxes, matched boxes and objects per room, precision, recall, F1,
    and AP@0.25 of the class-agnostic list, over ``scenes`` rooms of ``split`` and the input draws ``seeds``."""
    from model_core.data.scenes import SceneShards
    from model_core.pipelines.scene import ScenePipeline

    pipe = ScenePipeline(models_dir, threads=2)
    data = SceneShards(data_dir, split)
    n = min(check_count(scenes, "scenes"), len(data))
    rooms = []  # (proposals, features, gt boxes, gt labels) per room and draw
    for i in range(n):
        vert, gt, _, _ = data[i]
        for seed in seeds:
            dec, feats = pipe.proposals(vert[:, :3].astype(np.float32), seed=int(seed))
            rooms.append((dec, feats, gt[:, :7], gt[:, 7].astype(np.int64)))
    rows = []
    for score, iou in product(scores, nms_ious):
        listed = [select_detections(dec, f, 0.0, 256, iou, score=score) for dec, f, _, _ in rooms]
        ap = detection_ap([(d["boxes"], d["labels"], d["scores"]) for d in listed],
                          [(g, gl) for _, _, g, gl in rooms], 0.25, len(pipe.classes))["mAP"]
        for th in thresholds:
            boxes = matched = objects = 0
            for d, (_, _, g, gl) in zip(listed, rooms, strict=True):
                k = d["scores"] > th
                boxes += int(k.sum())
                matched += len(match_detections(d["boxes"][k], d["labels"][k], d["scores"][k], g, gl))
                objects += len(g)
            precision, recall = matched / max(boxes, 1), matched / max(objects, 1)
            f1 = 2 * precision * recall / (precision + recall) if precision + recall else 0.0
            rows.append({"score": score, "nms_iou": iou, "threshold": th, "boxes_per_room": boxes / len(rooms),
                         "matched_per_room": matched / len(rooms), "objects_per_room": objects / len(rooms),
                         "precision": precision, "recall": recall, "f1": f1, "ap25_class_agnostic": ap})
    return {"models_dir": str(models_dir), "model": pipe.model_versions, "split": split, "scenes": n,
            "seeds": list(seeds), "rows": rows}


def markdown_served(result: dict[str, Any]) -> str:
    head = (f"{result['scenes']} {result['split']} rooms x {len(result['seeds'])} draw(s), models "
            f"{', '.join(result['model'].values())}\n\n"
            "| score | NMS IoU | threshold | boxes / room | matched / room | objects / room | precision | recall | F1 "
            "| AP@0.25 (class-agnostic list) |\n|---|---|---|---|---|---|---|---|---|---|\n")
    return head + "".join(
        f"| {r['score']} | {r['nms_iou']} | {r['threshold']} | {r['boxes_per_room']:.1f} | {r['matched_per_room']:.1f} "
        f"| {r['objects_per_room']:.1f} | {r['precision']:.2f} | {r['recall']:.2f} | {r['f1']:.2f} "
        f"| {r['ap25_class_agnostic']:.3f} |\n" for r in result["rows"])
