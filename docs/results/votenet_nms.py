"""How far this project's detection AP protocol is from VoteNet's own code (docs/scene.md; results in
docs/results/votenet_nms.md). Diagnostic only: the evaluation and the service are unchanged.

Run from the repository root after
`.venv/bin/python -m model_core.data scenes --count 1 --val 1 --test 60 --out /tmp/scenes-test --workers 2`
(the 60 test rooms of data/scenes-v1; test seeds do not depend on --count). The served ONNX detector
(`models/votenet.onnx` through `ScenePipeline`), the first 50 test rooms, two draws of each room's points:

- "evaluation": the draw `python -m model_core.evaluate scene` makes for seed 0 (a generator per room, [0, room]),
  so the first row must give back results/scene.json's numbers (made with the torch checkpoint) up to float rounding;
- "served": the draw the service makes (seed 0 for every room), the one the 2026-12-18 review used.

Each draw is scored three ways, from the same proposals:

- "as evaluated": per-class NMS at IoU 0.25 on the oriented boxes, ranked by objectness, objectness > 0.05, at
  most 256 boxes; boxes with under 5 input points dropped after NMS (VoteNet protocol only);
- "empty first": the same, with the boxes under 5 points dropped before NMS (VoteNet's order);
- "empty first, AABB NMS": also NMS on each box's axis-aligned bounds, as VoteNet's `nms_3d_faster_samecls` does.

mAP@0.25 and @0.5 under both protocols of `model_core.evaluate.scene.ap_predictions` (argmax label; VoteNet's,
every box a candidate of every class). Last, the GT objects with no point among the room's own points (which no
detector can find; ScanNet's GT boxes always have points) are counted, and the "as evaluated" rows scored once more
without them, per class.
"""

import sys

import numpy as np

from model_core.data.scenes import SceneShards
from model_core.evaluate.scene import MIN_POINTS_IN_BOX, ap_predictions, detection_ap
from model_core.geometry.boxes import Box3D, points_in_box
from model_core.pipelines.scene import ScenePipeline
from model_core.pipelines.scene_decode import VOTENET_NMS_IOU, nms_3d, subsample_indices
from model_core.synth.furniture import CLASSES

ROOMS, SCORE_THRESHOLD, MAX_BOXES = 50, 0.05, 256


def aabb(boxes: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(K, 3) lower and upper corners of each oriented box's axis-aligned bounds."""
    c, s = np.abs(np.cos(boxes[:, 6])), np.abs(np.sin(boxes[:, 6]))
    half = np.stack([c * boxes[:, 3] + s * boxes[:, 4], s * boxes[:, 3] + c * boxes[:, 4], boxes[:, 5]], 1) / 2
    return boxes[:, :3] - half, boxes[:, :3] + half


def nms_aabb(boxes: np.ndarray, scores: np.ndarray, labels: np.ndarray, iou: float) -> np.ndarray:
    """Greedy per-class NMS with IoU of the axis-aligned bounds (VoteNet's nms_3d_faster_samecls)."""
    lo, hi = aabb(boxes)
    vol = np.prod(hi - lo, axis=1)
    keep: list[int] = []
    for i in np.argsort(-scores, kind="stable"):
        k = np.asarray([j for j in keep if labels[j] == labels[i]], dtype=np.int64)
        if len(k):
            inter = np.prod(np.clip(np.minimum(hi[k], hi[i]) - np.maximum(lo[k], lo[i]), 0, None), axis=1)
            if (inter / (vol[k] + vol[i] - inter) > iou).any():
                continue
        keep.append(int(i))
    return np.asarray(keep, dtype=np.int64)


def detections(dec, points: np.ndarray, variant: str) -> dict[str, np.ndarray]:
    """boxes, objectness and class_probs kept by one variant, by descending objectness."""
    idx = np.arange(len(dec.boxes))
    if variant != "as evaluated":
        full = np.array([points_in_box(points, Box3D.from_array(b)).sum() >= MIN_POINTS_IN_BOX for b in dec.boxes])
        idx = idx[full]
    b, s, lab = dec.boxes[idx], dec.score[idx], dec.label[idx]
    order = nms_aabb(b, s, lab, VOTENET_NMS_IOU) if variant.endswith("AABB NMS") else nms_3d(b, s,
                                                                                              VOTENET_NMS_IOU, lab)
    order = order[s[order] > SCORE_THRESHOLD][:MAX_BOXES]
    kept = idx[order]
    return {"boxes": dec.boxes[kept], "scores": dec.score[kept], "class_probs": dec.class_probs[kept]}


def main(data_dir: str) -> None:
    pipe = ScenePipeline("models", threads=2)
    data = SceneShards(data_dir, "test")
    variants = ("as evaluated", "empty first", "empty first, AABB NMS")
    draws = {"evaluation": lambda room: np.random.default_rng([0, room]),
             "served": lambda room: np.random.default_rng(0)}
    pred = {(d, v, p): [] for d in draws for v in variants for p in ("argmax", "votenet")}
    gts, seen = [], []  # seen: the GT objects with at least one of the room's points inside
    for i in range(min(ROOMS, len(data))):
        vert, gt, _, _ = data[i]
        xyz = vert[:, :3].astype(np.float32)
        gts.append((gt[:, :7], gt[:, 7].astype(np.int64)))
        seen.append(np.array([points_in_box(vert[:, :3], Box3D.from_array(b)).any() for b in gt[:, :7]], dtype=bool))
        for d, rng in draws.items():
            sub = xyz[subsample_indices(len(xyz), pipe.num_points, rng(i))]
            dec, _ = pipe.proposals_of_subset(sub)
            for v in variants:
                det = detections(dec, sub.astype(np.float64), v)
                for p in ("argmax", "votenet"):
                    pred[d, v, p].append(ap_predictions(det["boxes"], det["scores"], det["class_probs"],
                                                        sub.astype(np.float64), p))
    print(f"{len(gts)} test rooms, {pipe.num_points} detector input points, served ONNX detector")
    print("| draw | scoring | mAP@0.25 argmax | mAP@0.5 argmax | mAP@0.25 VoteNet protocol "
          "| mAP@0.5 VoteNet protocol |")
    print("|---|---|---|---|---|---|")
    for d in draws:
        for v in variants:
            cells = [detection_ap(pred[d, v, p], gts, t, len(CLASSES))["mAP"]
                     for p in ("argmax", "votenet") for t in (0.25, 0.5)]
            print(f"| {d} | {v} | " + " | ".join(f"{c:.4f}" for c in cells) + " |")
    labels, has_points = np.concatenate([g[1] for g in gts]), np.concatenate(seen)
    hidden = {CLASSES[c]: int(n) for c, n in enumerate(np.bincount(labels[~has_points], minlength=len(CLASSES))) if n}
    print(f"\nGT objects with no point of their room: {int((~has_points).sum())} of {len(labels)}", hidden)
    print("| draw | GT | protocol | mAP@0.25 | mAP@0.5 | " + " | ".join(f"{c} @0.25" for c in CLASSES) + " |")
    print("|---|---|---|---|---|" + "---|" * len(CLASSES))
    kept = [(b[s], lab[s]) for (b, lab), s in zip(gts, seen, strict=True)]
    for d in draws:
        for name, g in (("all", gts), ("with points", kept)):
            for p in ("argmax", "votenet"):
                a25 = detection_ap(pred[d, "as evaluated", p], g, 0.25, len(CLASSES))
                a50 = detection_ap(pred[d, "as evaluated", p], g, 0.5, len(CLASSES))
                print(f"| {d} | {name} | {p} | {a25['mAP']:.4f} | {a50['mAP']:.4f} | "
                      + " | ".join(f"{a:.3f}" for a in a25["ap"]) + " |")


if __name__ == "__main__":
    main(sys.argv[1] if len(sys.argv) > 1 else "/tmp/scenes-test")
