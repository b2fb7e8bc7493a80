"""Smoke tests of the scene trainers: each runs 2 steps on 2 tiny scenes / a few tiny shapes and writes a checkpoint
that reloads (tiny configs, CPU, one thread)."""

from __future__ import annotations

import csv
import json
import math

import numpy as np
import pytest
import torch

from model_core.data.scenes import VERSION, SceneShards
from model_core.nets.shape_prior import ResPointNetEncoder
from model_core.nets.skip_propagation import SkipPropagationEncoder
from model_core.synth.scenes import ScanData, save_scene_npz
from model_core.train.scene import (
    DetectorTrainConfig,
    augment_scene,
    load_detector,
    load_shape_prior,
    load_weak,
    train_detector,
    train_shape_prior,
    train_weak,
)

DETECTOR_TOML = """
[train]
steps = 2
batch_size = 2
num_points = 600
checkpoint_every = 1
log_every = 1
threads = 1

[model]
sa_points = [64, 32, 16, 8]
sa_radii = [0.3, 0.5, 0.8, 1.2]
sa_samples = [16, 8, 8, 8]
sa_mlps = [[8, 8, 16], [16, 16, 16], [16, 16, 16], [16, 16, 16]]
fp_mlps = [[16, 16], [16, 16]]
num_proposals = 16
agg_mlp = [16, 16]
head_width = 16
"""

PRIOR_TOML = """
[train]
steps = 2
batch_size = 2
lr_schedule = [[1, 5e-4]]
encoder_points = 48
shapes_per_class = 1
classes = ["table", "chair", "bookshelf", "sofa", "trash_bin", "cabinet", "display", "bathtub"]
n_surface = 64
n_near = 32
n_uniform = 32
pool_factor = 1
log_every = 1
threads = 1

[model]
c_dim = 8
encoder_hidden = 16
decoder_hidden = 16
decoder_blocks = 2
"""

WEAK_TOML = """
[train]
steps = 2
batch_size = 3
score_threshold = 0.0
object_points = 32
cache_points = 48
log_every = 1
threads = 1
"""


def _tiny_scene(rng: np.random.Generator) -> ScanData:
    """A 4 m x 4 m floor with 3 boxes of points (random classes, headings), 600 points in all."""
    boxes = np.array([[-1.0, -1.0, 0.4, 0.6, 0.5, 0.8, 0.3, 1], [1.0, 0.5, 0.35, 1.2, 0.7, 0.7, -1.0, 0],
                      [0.0, 1.2, 0.6, 0.4, 1.0, 1.2, 2.0, 2]], dtype=np.float32)
    xyz, ins = [rng.uniform([-2, -2, 0], [2, 2, 0.01], (300, 3))], [np.full(300, -1)]
    for k, b in enumerate(boxes):
        local = rng.uniform(-0.5, 0.5, (100, 3)) * b[3:6]
        c, s = math.cos(b[6]), math.sin(b[6])
        xyz.append(local @ np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]]).T + b[:3])
        ins.append(np.full(100, k))
    xyz, ins = np.concatenate(xyz), np.concatenate(ins)
    sem = np.where(ins >= 0, boxes[np.maximum(ins, 0), 7], -1).astype(np.int64)
    vert = np.concatenate([xyz, rng.uniform(0, 255, (len(xyz), 3))], axis=1).astype(np.float32)
    return ScanData(vert=vert, ins_label=ins.astype(np.int64), sem_label=sem, boxes=boxes)


@pytest.fixture(scope="module")
def scenes(tmp_path_factory):
    root = tmp_path_factory.mktemp("scenes")
    (root / "train").mkdir()
    rng = np.random.default_rng(0)
    files = []
    for seed in (0, 1):
        save_scene_npz(root / f"train/{seed:07d}.npz", _tiny_scene(rng), room_size=np.array([4, 4, 2.5]))
        files.append(f"train/{seed:07d}.npz")
    manifest = {"version": VERSION, "config": {}, "files": {"train": files},
                "scenes": {"train": [{"file": f, "seed": i} for i, f in enumerate(files)]}}
    (root / "manifest.json").write_text(json.dumps(manifest))
    return root


@pytest.fixture(scope="module")
def detector_run(scenes, tmp_path_factory):
    torch.set_num_threads(1)
    out = tmp_path_factory.mktemp("det")
    (out / "c.toml").write_text(DETECTOR_TOML)
    return train_detector(scenes, out / "run", out / "c.toml")


@pytest.fixture(scope="module")
def prior_run(tmp_path_factory):
    torch.set_num_threads(1)
    out = tmp_path_factory.mktemp("prior")
    (out / "c.toml").write_text(PRIOR_TOML)
    return train_shape_prior(out / "run", out / "c.toml")


def test_augment_keeps_points_in_their_boxes(scenes):
    vert, boxes, ins, _ = SceneShards(scenes)[0]
    cfg = DetectorTrainConfig()
    for seed in range(4):
        xyz, b = augment_scene(vert[:, :3], boxes, cfg, np.random.default_rng(seed))
        for k in range(len(b)):
            local = (xyz[ins == k] - b[k, :3]) @ np.array(
                [[math.cos(b[k, 6]), -math.sin(b[k, 6]), 0], [math.sin(b[k, 6]), math.cos(b[k, 6]), 0], [0, 0, 1]]
            )
            assert np.all(np.abs(local) <= b[k, 3:6] / 2 + 1e-4)


def test_detector_checkpoint_reloads(detector_run):
    model, ckpt = load_detector(detector_run)
    assert ckpt["step"] == 2 and model.cfg.sa_points == (64, 32, 16, 8)
    log = (detector_run.parent / "train_log.csv").read_text().splitlines()
    assert log[0].startswith("step,lr,loss") and len(log) == 3
    assert np.isfinite([float(x) for x in log[-1].split(",")]).all()


def test_detector_resumes(scenes, detector_run, tmp_path):
    """A copy of the 2-step run resumed to 3 steps (a copy: the module's other tests use the 2-step run)."""
    import shutil

    cfg = detector_run.parent.parent / "c.toml"
    run = shutil.copytree(detector_run.parent, tmp_path / "run")
    with (run / "train_log.csv").open("a") as f:  # a step logged, then killed before its checkpoint
        f.write("3,0.001,9.9\n")
    path = train_detector(scenes, run, cfg, steps=3)
    assert load_detector(path)[1]["step"] == 3
    log = (run / "train_log.csv").read_text().splitlines()
    assert [row.split(",")[0] for row in log[1:]] == ["1", "2", "3"] and "9.9" not in log[-1]  # the lost row went
    assert load_detector(detector_run)[1]["step"] == 2


def test_shape_prior_checkpoint_has_class_means(prior_run):
    prior, ckpt = load_shape_prior(prior_run)
    assert ckpt["step"] == 2 and prior.cfg.c_dim == 8
    assert prior.class_means.shape == (8, 8) and prior.class_means.abs().sum() > 0
    log = (prior_run.parent / "train_log.csv").read_text().splitlines()
    assert [row.split(",")[1] for row in log[1:]] == ["0.0001", "0.0005"]  # lr, then the schedule from step 1
    emb = torch.load(prior_run.parent / "embeddings.pt", weights_only=False)
    assert emb["embeddings"].shape == (8, 8)
    torch.testing.assert_close(prior.class_means, emb["embeddings"][emb["labels"].argsort()])  # 1 shape per class


@pytest.mark.parametrize(("variant", "target"), [("pe", "mean"), ("sp", "random")])
def test_weak_checkpoint_reloads(variant, target, detector_run, prior_run, scenes, tmp_path):
    (tmp_path / "c.toml").write_text(WEAK_TOML)
    path = train_weak(variant, target, detector_run, prior_run, scenes, tmp_path / "run", tmp_path / "c.toml")
    encoder, prior, ckpt = load_weak(path)
    assert ckpt["step"] == 2 and ckpt["weak"]["variant"] == variant and ckpt["weak"]["detections"] > 0
    assert isinstance(encoder, SkipPropagationEncoder if variant == "sp" else ResPointNetEncoder)
    ref, _ = load_shape_prior(prior_run)
    for name, value in ref.decoder.state_dict().items():  # the decoder is the prior's, untouched
        torch.testing.assert_close(prior.decoder.state_dict()[name], value)
    dets = np.load(tmp_path / "run" / "detections.npz")
    assert dets["points"].shape[1:] == (48, 3) and dets["features"].shape[1] == 16


def test_weak_resume_refuses_another_variant_target_or_detector(detector_run, prior_run, scenes, tmp_path):
    """A weak run folder is resumed only by the same variant, target, detector and prior, never mixed."""
    import shutil

    (tmp_path / "c.toml").write_text(WEAK_TOML)
    out = tmp_path / "run"
    train_weak("pe", "mean", detector_run, prior_run, scenes, out, tmp_path / "c.toml")
    with pytest.raises(ValueError, match="out: .* holds a 'respointnet' run; expected a new folder or a "
                                         "'skip_propagation' run"):
        train_weak("sp", "mean", detector_run, prior_run, scenes, out, tmp_path / "c.toml")
    with pytest.raises(ValueError, match="holds another run \\(target: 'mean' -> 'random'\\)"):
        train_weak("pe", "random", detector_run, prior_run, scenes, out, tmp_path / "c.toml")
    other = tmp_path / "other_det.pt"
    shutil.copy(detector_run, other)
    with pytest.raises(ValueError, match="was trained with detector .*, not .*other_det.pt"):
        train_weak("pe", "mean", other, prior_run, scenes, out, tmp_path / "c.toml")
    with pytest.raises(ValueError, match="data: no such folder"):
        train_weak("pe", "mean", detector_run, prior_run, tmp_path / "no-data", tmp_path / "new", tmp_path / "c.toml")
    with pytest.raises(ValueError, match="detector: no such file"):
        train_weak("pe", "mean", tmp_path / "nope.pt", prior_run, scenes, tmp_path / "new", tmp_path / "c.toml")
    lone = tmp_path / "lone" / "last.pt"  # a prior checkpoint without the embeddings.pt written beside it
    lone.parent.mkdir()
    shutil.copy(prior_run, lone)
    with pytest.raises(ValueError, match="target='random' needs .*embeddings.pt"):
        train_weak("pe", "random", detector_run, lone, scenes, tmp_path / "new", tmp_path / "c.toml")
    assert not (tmp_path / "new").exists()
    assert train_weak("pe", "mean", detector_run, prior_run, scenes, out, tmp_path / "c.toml", steps=3).exists()


def test_weak_run_refuses_detections_cached_with_other_settings(detector_run, prior_run, scenes, tmp_path):
    """The detections cached in a run folder are reused only by a run with the settings that made them (a changed
    threshold or grouping radius used to train silently on the old detections)."""
    (tmp_path / "c.toml").write_text(WEAK_TOML)
    out = tmp_path / "run"
    train_weak("pe", "mean", detector_run, prior_run, scenes, out, tmp_path / "c.toml")
    (tmp_path / "d.toml").write_text(WEAK_TOML.replace("score_threshold = 0.0", "score_threshold = 0.2"))
    with pytest.raises(ValueError, match=r"holds detections made with other settings \(score_threshold = 0.0 there, "
                                         r"0.2 here\)"):
        train_weak("pe", "mean", detector_run, prior_run, scenes, out, tmp_path / "d.toml", steps=3)
    (tmp_path / "e.toml").write_text(WEAK_TOML + "group_radius = 2.0\n")
    with pytest.raises(ValueError, match="group_radius = 1.0 there, 2.0 here"):
        train_weak("pe", "mean", detector_run, prior_run, scenes, out, tmp_path / "e.toml", steps=3)
    # the same settings reuse them, and more steps resume the run
    assert train_weak("pe", "mean", detector_run, prior_run, scenes, out, tmp_path / "c.toml", steps=3).exists()
    with np.load(out / "detections.npz") as z:
        assert "settings" in z.files and z["points"].shape[1:] == (48, 3)


def test_batch_norm_recalibration_matches_batch_statistics():
    """After re-estimating the statistics on one batch, eval mode computes what train mode computes on it."""
    from model_core.nets.shape_prior import ShapePrior, ShapePriorConfig
    from model_core.train.scene import recalibrate_batch_norm

    torch.manual_seed(0)
    prior = ShapePrior(ShapePriorConfig(c_dim=8, encoder_hidden=16, decoder_hidden=16, decoder_blocks=2))
    with torch.no_grad():
        for p in prior.parameters():
            p.add_(0.3 * torch.randn_like(p))  # away from the CBN identity init, so that the statistics matter
    batch = (torch.rand(4, 64, 3) - 0.5, torch.rand(4, 512, 3) - 0.5, torch.ones(4, 512))
    with torch.no_grad():
        prior.train()
        ref = prior(batch[0], batch[1])[1]
        prior.eval()
        stale = prior(batch[0], batch[1])[1]  # fresh running stats (0 mean, 1 var) differ from the batch's
    recalibrate_batch_norm(prior, lambda rng: batch, 3, torch.device("cpu"))
    assert not prior.training
    with torch.no_grad():
        got = prior(batch[0], batch[1])[1]
    # up to the unbiased (running) vs biased (batch) variance, compounded over the layers
    assert (got - ref).abs().mean() < 0.05 * (stale - ref).abs().mean()
    assert (got - ref).abs().max() < 0.05


def test_scene_evaluation_rows_do_not_depend_on_the_other_methods(detector_run, prior_run, scenes, tmp_path,
                                                                    monkeypatch):
    """Adding a method (the prior's encoder, a weak encoder) leaves the detections and every other method's rows as
    they were: each scene and each (detection, method) draws from its own generator."""
    from model_core.evaluate import scene as scene_eval
    from model_core.synth.furniture import CLASSES

    # the 2-step detector's boxes are not good enough for a match, so the room's top detections take the GT boxes
    # and labels (scores, features and input points stay the detector's); the real matcher then pairs each with
    # its GT object and the shape rows exist; the metrics are computed as usual
    real_detect, rooms = scene_eval._detect_room, SceneShards(scenes, "train")
    substituted = {}

    def detect_with_gt_boxes(detector, num_points, vert, seed, room, score_threshold):
        det = real_detect(detector, num_points, vert, seed, room, score_threshold)
        gt = rooms[room][1]
        m = min(len(det.boxes), len(gt))
        boxes, labels = det.boxes.copy(), det.labels.copy()
        boxes[:m], labels[:m] = gt[:m, :7], gt[:m, 7]
        substituted[room] = m
        return det._replace(boxes=boxes, labels=labels)

    monkeypatch.setattr(scene_eval, "_detect_room", detect_with_gt_boxes)
    (tmp_path / "c.toml").write_text(WEAK_TOML)
    weak = train_weak("pe", "random", detector_run, prior_run, scenes, tmp_path / "weak", tmp_path / "c.toml")
    kw = dict(data_dir=scenes, split="train", scenes=2, mesh_resolution=8, n_samples=200, mesh_score_threshold=-1.0)
    alone = scene_eval.run(detector_run, prior_run, {}, out=tmp_path / "a", prior_encoder=False, **kw)
    more = scene_eval.run(detector_run, prior_run, {"pe_random": weak}, out=tmp_path / "b", **kw)
    assert alone["ap25"] == more["ap25"]
    base = [r for r in more["rows"] if r["method"] in ("box", "class_mean")]
    assert min(substituted.values()) >= 1
    for i, m in substituted.items():  # every substituted detection found its GT object: (box, class mean) rows each
        assert sum(r["scene"] == i for r in alone["rows"]) == 2 * m, (i, m)
        got = [r["class"] for r in alone["rows"] if r["scene"] == i and r["method"] == "box"]
        assert got == [CLASSES[int(c)] for c in rooms[i][1][:m, 7]]  # by score: the GT order
    assert len(alone["rows"]) == len(base) == 2 * sum(substituted.values())
    for a, b in zip(alone["rows"], base, strict=True):
        assert a.keys() == b.keys()
        for k in a:
            assert a[k] == b[k] or (a[k] != a[k] and b[k] != b[k]), (k, a[k], b[k])  # equal, or both NaN
    assert {r["method"] for r in more["rows"]} == {"box", "class_mean", "prior_encoder", "pe_random"}


def test_ap_over_draws_repeats_the_evaluations_draws(detector_run, prior_run, scenes, tmp_path):
    """Draw s of ``ap_over_draws`` is the detection of ``run(seed=s)``: same input points, same mAP."""
    from model_core.evaluate import scene as scene_eval

    draws = scene_eval.ap_over_draws(detector_run, scenes, scenes=2, split="train", seeds=(0, 3))
    assert draws["seeds"] == [0, 3] and len(draws["ap25"]) == 2 and draws["scenes"] == 2
    for k, seed in enumerate((0, 3)):
        full = scene_eval.run(detector_run, prior_run, {}, scenes, tmp_path / f"r{seed}", scenes=2, split="train",
                              mesh_resolution=8, n_samples=100, seed=seed, prior_encoder=False)
        for key in ("ap25", "ap50", "ap25_votenet", "ap50_votenet"):
            assert draws[key][k] == full[key]["mAP"] or (draws[key][k] != draws[key][k] and full[key]["mAP"] !=
                                                        full[key]["mAP"]), key  # equal, or both NaN
    assert draws["ap25_mean"] == np.mean(draws["ap25"])


def test_served_variants_count_boxes_and_matches_consistently(detector_run, prior_run, scenes, tmp_path):
    """The served post-processing study on exported models: precision x boxes = recall x objects = matches, and a
    higher threshold on the same NMS list never keeps more boxes."""
    from export.scene import export_scene
    from model_core.evaluate.scene_served import markdown_served, served_variants

    export_scene(detector_run, prior_run, None, tmp_path / "models")
    res = served_variants(tmp_path / "models", scenes, split="train", scenes=2, seeds=(0, 1),
                          nms_ious=(0.5, 0.1), thresholds=(0.0, 0.3))
    assert res["scenes"] == 2 and len(res["rows"]) == 2 * 2 * 2
    rows = {(r["score"], r["nms_iou"], r["threshold"]): r for r in res["rows"]}
    for r in res["rows"]:
        assert r["objects_per_room"] == 3.0 and r["matched_per_room"] <= min(r["boxes_per_room"], 3.0)
        assert math.isclose(r["precision"] * r["boxes_per_room"], r["matched_per_room"], abs_tol=1e-9)
        assert math.isclose(r["recall"] * r["objects_per_room"], r["matched_per_room"], abs_tol=1e-9)
    for score in ("objectness", "objectness_x_class"):
        for iou in (0.5, 0.1):
            assert rows[(score, iou, 0.0)]["boxes_per_room"] >= rows[(score, iou, 0.3)]["boxes_per_room"]
            assert rows[(score, iou, 0.0)]["boxes_per_room"] > 0
    assert markdown_served(res).count("\n| objectness") == 8


def _weights(path):
    return torch.load(path, map_location="cpu", weights_only=False)["model"]


def test_detector_initialisation_follows_the_config_seed(scenes, tmp_path):
    """Two runs of the same config start from the same weights whatever torch's global state was before them
    (the config's seed fixes the initialisation)."""
    (tmp_path / "c.toml").write_text(DETECTOR_TOML.replace("steps = 2", "steps = 1"))
    runs = []
    for k, before in enumerate((1, 2)):
        torch.manual_seed(before)  # e.g. whatever an earlier run in the same process left
        runs.append(_weights(train_detector(scenes, tmp_path / f"run{k}", tmp_path / "c.toml")))
    for name, v in runs[0].items():
        assert torch.equal(v, runs[1][name]), name


def test_detector_resumed_run_continues_exactly(scenes, tmp_path):
    """Stopped at its step-1 checkpoint and resumed, the detector run ends with the weights of the same run never
    stopped (the checkpoint carries the random state: the scenes and augmentations drawn next)."""
    (tmp_path / "c2.toml").write_text(DETECTOR_TOML)
    (tmp_path / "c1.toml").write_text(DETECTOR_TOML.replace("steps = 2", "steps = 1"))
    torch.manual_seed(0)
    straight = _weights(train_detector(scenes, tmp_path / "straight", tmp_path / "c2.toml"))
    torch.manual_seed(0)
    train_detector(scenes, tmp_path / "resumed", tmp_path / "c1.toml")
    resumed = _weights(train_detector(scenes, tmp_path / "resumed", tmp_path / "c2.toml"))
    for name, v in straight.items():
        assert torch.equal(v, resumed[name]), name


def test_a_log_left_empty_gets_its_header(scenes, tmp_path):
    """A train_log.csv that exists but is empty (a run stopped before its first row, or opened by another rank
    first) gets the header before the first row."""
    (tmp_path / "c.toml").write_text(DETECTOR_TOML)
    out = tmp_path / "run"
    out.mkdir()
    (out / "train_log.csv").write_text("")
    train_detector(scenes, out, tmp_path / "c.toml")
    rows = list(csv.DictReader((out / "train_log.csv").open()))
    assert [int(r["step"]) for r in rows] == [1, 2] and all(float(r["loss"]) > 0 for r in rows)


def test_two_processes_building_the_same_sdf_pool_do_not_collide(tmp_path, monkeypatch):
    """Under torchrun every rank builds the same pool cache at once: two writers of one pool (made to write at the
    same time) each finish, and the cached file is whole."""
    import threading
    from concurrent.futures import ThreadPoolExecutor

    from model_core.train import scene
    from model_core.train.scene import ShapePriorTrainConfig

    cfg = ShapePriorTrainConfig(n_surface=64, n_near=32, n_uniform=32, pool_factor=1)
    both = threading.Barrier(2, timeout=60)
    real = np.savez

    def savez(*args, **kwargs):
        both.wait()  # the two writers write together ...
        real(*args, **kwargs)
        both.wait()  # ... and both have written before either renames its file into place

    monkeypatch.setattr(scene.np, "savez", savez)
    with ThreadPoolExecutor(2) as pool:
        runs = [pool.submit(scene._shape_pool, "chair", 5, cfg, tmp_path) for _ in range(2)]
        pools = [r.result() for r in runs]
    monkeypatch.undo()
    (cached,) = tmp_path.iterdir()  # one file, no temporary left behind
    with np.load(cached) as z:
        for k, v in pools[0].items():
            np.testing.assert_array_equal(z[k], v)
