"""Scene export and the ONNX scene pipeline: tiny random-weight checkpoints in the trainers' format are exported,
the manifest entries carry what serving needs, the ONNX pipeline agrees with the PyTorch detector and encoder, and
bad inputs or a tampered model are refused with a clear error."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest
import torch
import trimesh

from model_core.nets.shape_prior import ShapePrior, ShapePriorConfig
from model_core.nets.skip_propagation import SkipPropagationConfig, SkipPropagationEncoder
from model_core.nets.votenet import VoteNet, VoteNetConfig
from model_core.pipelines.manifest import ModelLoadError

pytest.importorskip("onnxruntime")
pytestmark = pytest.mark.filterwarnings("ignore::DeprecationWarning")  # the TorchScript exporter

TINY = VoteNetConfig(sa_points=(64, 32, 16, 8), sa_radii=(0.3, 0.5, 0.8, 1.2), sa_samples=(16, 8, 8, 8),
                     sa_mlps=((8, 8, 16), (16, 16, 16), (16, 16, 16), (16, 16, 16)), fp_mlps=((16, 16), (16, 16)),
                     num_proposals=16, agg_mlp=(16, 16), head_width=16)
TINY_PRIOR = ShapePriorConfig(c_dim=8, encoder_hidden=16, decoder_hidden=16, decoder_blocks=2)


def _room(seed: int = 0, n: int = 3000) -> np.ndarray:
    """A 4 m x 4 m floor and three boxes of points: (n, 3)."""
    rng = np.random.default_rng(seed)
    parts = [rng.uniform([-2, -2, 0], [2, 2, 0.01], (n // 2, 3))]
    for c in ([-1, -1, 0.4], [1, 0.5, 0.35], [0, 1.2, 0.6]):
        parts.append(np.asarray(c) + rng.uniform(-0.35, 0.35, (n // 6, 3)))
    return np.concatenate(parts)


@pytest.fixture(scope="module")
def checkpoints(tmp_path_factory):
    torch.manual_seed(0)
    root = tmp_path_factory.mktemp("ckpt")
    det = VoteNet(TINY).eval()
    torch.save({"model": det.state_dict(), "model_config": det.config_dict(), "step": 1,
                "train_config": {"num_points": 600, "use_color": False}}, root / "det.pt")
    prior = ShapePrior(TINY_PRIOR).eval()
    prior.class_means.copy_(torch.randn(8, 8))
    state = {"model": prior.state_dict(), "model_config": prior.config_dict()}
    torch.save({**state, "step": 1, "train_config": {"n_surface": 64, "encoder_points": 48}}, root / "prior.pt")
    sp = SkipPropagationEncoder(SkipPropagationConfig(16, 16, 8)).eval()
    torch.nn.init.normal_(sp.fc_feat_out.weight)  # so that the features matter
    torch.save({"model": sp.state_dict(), "model_config": sp.config_dict(), "step": 1, "prior": state,
                "weak": {"variant": "sp", "target": "mean"},
                "train_config": {"object_points": 40, "group_radius": 1.0}}, root / "weak_sp.pt")
    return root


@pytest.fixture(scope="module")
def models(checkpoints, tmp_path_factory):
    from export.scene import export_scene

    out = tmp_path_factory.mktemp("models")
    entries = export_scene(checkpoints / "det.pt", checkpoints / "prior.pt", checkpoints / "weak_sp.pt", out)
    return out, entries


def test_manifest_entries_carry_what_serving_needs(models):
    out, entries = models
    manifest = json.loads((out / "manifest.json").read_text())["models"]
    assert {m["task"] for m in manifest.values()} == {"scene-detector", "scene-encoder", "scene-decoder"}
    det, enc, dec = manifest["votenet"], manifest["shape-encoder"], manifest["shape-decoder"]
    assert det["config"]["num_points"] == 600 and det["config"]["sa_points"][0] == 64
    assert len(det["config"]["classes"]) == 8 and len(det["config"]["mean_sizes"]) == 8
    assert enc["config"] == {"variant": "sp", "num_points": 40, "group_radius": 1.0, "c_dim": 8}
    assert np.asarray(dec["config"]["class_means"]).shape == (8, 8)
    for e in manifest.values():  # the parity itself is measured in test_pipeline_detections_match_pytorch
        assert (out / e["file"]).exists() and e["parity_max_abs_diff"]
        assert all(np.isfinite(v) and v >= 0 for v in e["parity_max_abs_diff"].values())


def test_the_served_detector_density_is_set_at_export_and_read_by_the_pipeline(checkpoints, tmp_path):
    """``detector_points`` changes how many scan points the served detector reads, not the graph; the training
    density stays on record; fewer points than the detector's first FPS layer takes are refused."""
    from export.scene import export_scene
    from model_core.pipelines.scene import ScenePipeline

    entries = export_scene(checkpoints / "det.pt", checkpoints / "prior.pt", None, tmp_path, detector_points=1500)
    cfg = entries["votenet"]["config"]
    assert (cfg["num_points"], cfg["train_num_points"]) == (1500, 600)
    assert set(entries["votenet"]["parity_max_abs_diff"]) == {"600", "1500", "2500"}
    pipe = ScenePipeline(tmp_path, threads=1)
    assert pipe.num_points == 1500 and len(pipe.detector_points(_room(0), seed=0)) == 1500
    with pytest.raises(ValueError, match="detector_points"):
        export_scene(checkpoints / "det.pt", checkpoints / "prior.pt", None, tmp_path / "x", detector_points=63)


def test_pipeline_detections_match_pytorch(models, checkpoints):
    from model_core.pipelines.scene import ScenePipeline
    from model_core.train.scene import detect_scene, load_detector

    pipe = ScenePipeline(models[0], threads=1)
    xyz = _room(1)
    got = pipe.detect(xyz, score_threshold=0.0, max_objects=64, seed=3, per_class_nms=True)
    ref = detect_scene(load_detector(checkpoints / "det.pt")[0], xyz, None, 600, np.random.default_rng(3),
                       score_threshold=0.0, nms_iou=0.25, max_objects=64)
    assert len(got["boxes"]) == len(ref.boxes) > 0
    np.testing.assert_allclose(got["boxes"], ref.boxes, atol=1e-3)
    np.testing.assert_array_equal(got["labels"], ref.labels)
    np.testing.assert_allclose(got["features"], ref.features, atol=1e-3)


def test_served_detections_are_scored_by_objectness_times_class_prob_and_do_not_overlap(models):
    from model_core.geometry.boxes import Box3D, box_iou_3d
    from model_core.pipelines.scene import SERVED_NMS_IOU, ScenePipeline

    pipe = ScenePipeline(models[0], threads=1)
    xyz = _room(4)
    got = pipe.detect(xyz, score_threshold=0.0, max_objects=64, seed=1)
    assert len(got["boxes"]) > 1
    np.testing.assert_allclose(got["scores"], got["objectness"] * got["class_prob"], rtol=1e-9)
    assert (np.diff(got["scores"]) <= 0).all()
    boxes = [Box3D.from_array(b) for b in got["boxes"]]
    worst = max(box_iou_3d(a, b) for i, a in enumerate(boxes) for b in boxes[i + 1:])
    assert worst <= SERVED_NMS_IOU + 1e-9  # class-agnostic: whatever the labels
    above = pipe.detect(xyz, score_threshold=float(np.median(got["scores"])), max_objects=64, seed=1)
    assert (above["scores"] > np.median(got["scores"])).all() and 0 < len(above["scores"]) < len(got["scores"])


def test_pipeline_embeddings_match_pytorch(models, checkpoints):
    from model_core.pipelines.scene import ScenePipeline
    from model_core.pipelines.scene_objects import group_object_points
    from model_core.train.scene import load_weak

    pipe = ScenePipeline(models[0], threads=1)
    xyz = _room(2)
    boxes = np.array([[-1, -1, 0.4, 0.7, 0.7, 0.7, 0.3], [1, 0.5, 0.35, 0.7, 0.7, 0.7, -2.0]])
    feats = np.random.default_rng(0).normal(size=(2, 16)).astype(np.float32)
    z = pipe.embed(xyz, boxes, feats, seed=5)
    enc, _, _ = load_weak(checkpoints / "weak_sp.pt")
    rng = np.random.default_rng(5)
    pts = np.stack([group_object_points(xyz, b, 40, 1.0, rng) for b in boxes])
    with torch.no_grad():
        ref = enc(torch.from_numpy(pts), torch.from_numpy(feats)).numpy()
    np.testing.assert_allclose(z, ref, atol=1e-4)


def test_reconstruct_gives_closed_meshes_inside_their_boxes(models):
    from model_core.pipelines.scene import ScenePipeline
    from model_core.pipelines.scene_objects import to_unit_box

    pipe = ScenePipeline(models[0], threads=1)
    res = pipe.reconstruct(_room(3), score_threshold=0.0, max_objects=5, mesh_resolution=12)
    assert 1 <= len(res.objects) <= 5 and res.num_points == 3000 and res.detector_points == 600
    assert set(res.timing_ms) == {"detect", "encode", "mesh", "total"}
    for obj in res.objects:
        assert obj.label in pipe.classes and 0.0 <= obj.score <= 1.0
        assert obj.mesh_source in ("encoder", "class_mean", "box") and len(obj.mesh.faces) > 0
        closed = trimesh.Trimesh(obj.mesh.vertices, obj.mesh.faces)  # merged vertices: no open edge, one winding
        assert closed.is_watertight and closed.is_winding_consistent, obj.mesh_source
        assert closed.volume > 0  # outward normals
        if obj.mesh_source == "box":  # the fallback is the box itself
            assert closed.volume == pytest.approx(float(np.prod(obj.box[3:6])), rel=1e-6)
        local = to_unit_box(obj.mesh.vertices, obj.box)
        assert np.all(np.abs(local) <= 0.55 + 1e-6)  # the grid's extent, scaled to the box
    again = pipe.reconstruct(_room(3), score_threshold=0.0, max_objects=5, mesh_resolution=12)
    np.testing.assert_array_equal([o.box for o in again.objects], [o.box for o in res.objects])  # reproducible


def test_reconstruct_stops_between_objects_when_asked(models):
    from model_core.pipelines.scene import ScenePipeline

    pipe = ScenePipeline(models[0], threads=1)
    polls = []

    def stop_after_two() -> bool:
        polls.append(1)
        return len(polls) > 3  # before the codes, before object 0, before object 1: then stop

    with pytest.raises(TimeoutError, match="after 2 of 5 objects"):
        pipe.reconstruct(_room(3), score_threshold=0.0, max_objects=5, mesh_resolution=12, stop=stop_after_two)
    with pytest.raises(TimeoutError, match="after 0 of"):
        pipe.reconstruct(_room(3), score_threshold=0.0, max_objects=5, mesh_resolution=12, stop=lambda: True)
    done = pipe.reconstruct(_room(3), score_threshold=0.0, max_objects=5, mesh_resolution=12, stop=lambda: False)
    assert len(done.objects) == 5


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [({"points": np.zeros((10, 4))}, "shape"), ({"points": np.full((10, 3), np.nan)}, "finite"),
     ({"points": np.zeros((0, 3))}, "1 to"), ({"mesh_resolution": 65}, "mesh_resolution"),
     ({"mesh_resolution": 4}, "mesh_resolution"), ({"max_objects": 0}, "max_objects"),
     ({"max_objects": 10_000}, "max_objects"), ({"score_threshold": 1.5}, "score_threshold"),
     ({"score_threshold": "high"}, "score_threshold"), ({"points": [["a", "b", "c"]]}, "numeric")],
)
def test_reconstruct_rejects_bad_input(models, kwargs, match):
    from model_core.pipelines.scene import ScenePipeline

    pipe = ScenePipeline(models[0], threads=1, max_input_points=5000)
    args = {"points": _room(0)[:100], **kwargs}
    with pytest.raises(ValueError, match=match):
        pipe.reconstruct(args.pop("points"), **args)


def test_too_many_points_is_refused(models):
    from model_core.pipelines.scene import ScenePipeline

    with pytest.raises(ValueError, match="1 to 2000"):
        ScenePipeline(models[0], threads=1, max_input_points=2000).reconstruct(_room(0, 3000))


def test_tampered_or_missing_models_are_refused(models, tmp_path):
    from model_core.pipelines.scene import ScenePipeline

    bad = tmp_path / "m"
    shutil.copytree(models[0], bad)
    with (bad / "shape_decoder.onnx").open("ab") as f:
        f.write(b"\0")
    with pytest.raises(ModelLoadError, match="sha256"):
        ScenePipeline(bad)
    manifest = json.loads((bad / "manifest.json").read_text())
    del manifest["models"]["votenet"]
    (bad / "manifest.json").write_text(json.dumps(manifest))
    with pytest.raises(ModelLoadError, match="scene-detector"):
        ScenePipeline(bad)



def test_a_weak_encoder_trained_on_cropped_points_is_not_exported(checkpoints, tmp_path):
    """``crop_scale > 0`` trains the encoder on the points inside each (enlarged) box; the served pipeline feeds it
    the whole ball of ``group_radius``, so such an encoder would be served other inputs than it learned from."""
    from export.scene import export_scene

    weak = torch.load(checkpoints / "weak_sp.pt", weights_only=False)
    weak["train_config"] = {**weak["train_config"], "crop_scale": 1.2}
    torch.save(weak, tmp_path / "weak_crop.pt")
    with pytest.raises(ValueError, match=r"weak: .*weak_crop.pt was trained on points cropped to each box "
                                         r"\(crop_scale = 1.2\)"):
        export_scene(checkpoints / "det.pt", checkpoints / "prior.pt", tmp_path / "weak_crop.pt", tmp_path / "m")
    assert not (tmp_path / "m").exists()


def test_a_scene_export_whose_manifest_write_fails_leaves_the_models_folder_as_it_was(checkpoints, tmp_path,
                                                                                     request):
    """The three graphs go in with their entries or not at all: a failed manifest write (a full disk) puts back the
    old files, so every file still matches its entry's sha256."""
    from export.scene import export_scene
    from model_core.pipelines.manifest import sha256_file

    out = tmp_path / "models"
    export_scene(checkpoints / "det.pt", checkpoints / "prior.pt", None, out)
    before = {p.name: p.read_bytes() for p in out.iterdir()}
    full_disk = request.getfixturevalue("full_disk")
    with pytest.raises(OSError, match="No space"):  # with the SP encoder: another shape_encoder.onnx
        export_scene(checkpoints / "det.pt", checkpoints / "prior.pt", checkpoints / "weak_sp.pt", out)
    full_disk.undo()
    assert {p.name: p.read_bytes() for p in out.iterdir()} == before
    manifest = json.loads((out / "manifest.json").read_text())["models"]
    assert all(sha256_file(out / e["file"]) == e["sha256"] for e in manifest.values())
