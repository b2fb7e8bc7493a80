"""The real-scan loader of the scene evaluation: what ground truth it reads from ../shared/real-data (skipped when
absent), the GT boxes hold the labelled scan points, and a missing folder is reported, not fatal."""

from __future__ import annotations

import numpy as np
import pytest

from model_core.evaluate.scene_real import found_one_to_one, load_real_scenes
from model_core.geometry.boxes import Box3D, box_iou_3d, points_in_box
from model_core.synth.furniture import CLASSES
from model_core.synth.lidar_stats import real_data_root

ROOT = real_data_root()


def test_found_counts_each_detection_for_one_gt_box_at_most():
    """Two GT chairs side by side and one detection straddling both (IoU >= 0.25 with each): one chair found, not
    two; a second detection on the other chair makes it two; a detection of another class finds nothing."""
    gt = np.array([[0.0, 0, 0.4, 0.6, 0.6, 0.8, 0], [0.5, 0, 0.4, 0.6, 0.6, 0.8, 0]])
    labels = np.array([1, 1])
    straddle = np.array([[0.25, 0, 0.4, 0.6, 0.6, 0.8, 0]])
    assert min(box_iou_3d(Box3D.from_array(straddle[0]), Box3D.from_array(g)) for g in gt) >= 0.25
    assert found_one_to_one(straddle, np.array([1]), gt, labels) == {1: 1}
    both = np.concatenate([straddle, gt[1:]])
    assert found_one_to_one(both, np.array([1, 1]), gt, labels) == {1: 2}
    assert found_one_to_one(gt, np.array([0, 0]), gt, labels) == {1: 0}


def test_missing_folder_skips_every_scan(tmp_path):
    scenes, skipped = load_real_scenes(tmp_path, list(CLASSES))
    assert scenes == [] and skipped == ["scene0470_00", "scene0000_00", "scene0000_01", "scene0000_02"]


@pytest.mark.skipif(not (ROOT / "scannet").exists(), reason="../shared/real-data/scannet absent")
def test_real_scenes_ground_truth():
    scenes, skipped = load_real_scenes(ROOT, list(CLASSES))
    by_name = {s["name"]: s for s in scenes}
    assert not skipped and set(by_name) == {"scene0470_00", "scene0000_00", "scene0000_01", "scene0000_02"}
    s = by_name["scene0470_00"]
    names = sorted(CLASSES[k] for k in s["gt_labels"])
    assert names == ["chair"] * 5 + ["table", "trash_bin"]
    for box in s["gt"]:  # every Scan2CAD box holds part of the scan
        assert points_in_box(s["xyz"], Box3D.from_array(box)).sum() > 50
    for name in ("scene0000_00", "scene0000_01", "scene0000_02"):
        sc = by_name[name]
        assert len(sc["xyz"]) == 50_000 and sc["gt"].shape[1] == 7 and np.all(sc["gt"][:, 6] == 0)
        assert CLASSES.index("display") not in sc["gt_labels"]  # no display class in ScanNet's NYU40 boxes
