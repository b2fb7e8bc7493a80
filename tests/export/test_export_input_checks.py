"""Bad input to `python -m export completion | quantize | scene` fails before anything is written, with a ValueError
naming what was wrong; a failed export leaves the models folder and its manifest as they were."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch

from export.completion import export_completion
from model_core.train.completion import build_model

pytest.importorskip("onnxruntime")
pytestmark = pytest.mark.filterwarnings("ignore::DeprecationWarning")  # the TorchScript exporter

S2U = {"num_coarse": 16, "up_ratio": 4, "latent": 32, "channels": 8, "knn": 4}
PCN = {"num_coarse": 16, "latent": 32, "grid_size": 2, "fold_width": 16}


def _checkpoint(path, arch, cfg, **override):
    torch.manual_seed(0)
    net = build_model(arch, cfg)
    torch.save({"model": net.state_dict(), "model_config": {**net.config_dict(), **override}, "step": 1,
                "train_config": {}, "data": {"version": "cars-test"}}, path)
    return path


@pytest.fixture(scope="module")
def ckpts(tmp_path_factory):
    root = tmp_path_factory.mktemp("ckpt")
    return {"s2unet": _checkpoint(root / "s2unet.pt", "s2unet", S2U), "pcn": _checkpoint(root / "pcn.pt", "pcn", PCN)}


@pytest.fixture
def models(ckpts, tmp_path):
    out = tmp_path / "models"
    export_completion(ckpts["s2unet"], out / "s2unet.onnx", version="4")
    return out


def _state(models):
    return {p.name: p.read_bytes() for p in sorted(models.iterdir())}


def test_a_missing_metrics_file_is_refused_before_the_model_is_overwritten(ckpts, models):
    before = _state(models)
    with pytest.raises(ValueError, match="metrics: no such file"):
        export_completion(ckpts["pcn"], models / "s2unet.onnx", name="s2unet", metrics_file=models / "none.json")
    with pytest.raises(ValueError, match="metrics: no such file"):
        export_completion(ckpts["s2unet"], models / "s2unet.onnx", metrics_file=models / "none.json")
    assert _state(models) == before


def test_another_models_file_or_entry_is_not_overwritten(ckpts, models):
    before = _state(models)
    with pytest.raises(ValueError, match="out: .*s2unet.onnx is the file of manifest entry 's2unet'"):
        export_completion(ckpts["pcn"], models / "s2unet.onnx")
    with pytest.raises(ValueError, match="name: manifest entry 's2unet' is a completion model \\(arch 's2unet'\\)"):
        export_completion(ckpts["pcn"], models / "other.onnx", name="s2unet")
    assert _state(models) == before
    export_completion(ckpts["pcn"], models / "pcn.onnx")  # its own file and entry
    assert set(json.loads((models / "manifest.json").read_text())["models"]) == {"s2unet", "pcn"}


def test_a_checkpoint_whose_config_does_not_match_its_weights_is_refused(ckpts, models, tmp_path):
    before = _state(models)
    bad = _checkpoint(tmp_path / "bad.pt", "s2unet", S2U, channels=16)
    with pytest.raises(ValueError, match="checkpoint: .*bad.pt: the weights do not match its own model_config"):
        export_completion(bad, models / "s2unet.onnx")
    unknown = _checkpoint(tmp_path / "unknown.pt", "s2unet", S2U, width=3)
    with pytest.raises(ValueError, match=r"unknown keys \['width'\]"):
        export_completion(unknown, models / "s2unet.onnx")
    with pytest.raises(ValueError, match="checkpoint: no such file"):
        export_completion(tmp_path / "nope.pt", models / "s2unet.onnx")
    (tmp_path / "text.pt").write_text("not a checkpoint")
    with pytest.raises(ValueError, match="not a readable torch checkpoint"):
        export_completion(tmp_path / "text.pt", models / "s2unet.onnx")
    assert _state(models) == before


def test_quantize_checks_model_name_and_data_before_reading_the_data(models, tmp_path, monkeypatch):
    import export.quantize as q

    def no_data(*args, **kwargs):
        raise AssertionError("the calibration data were read before the arguments were checked")

    monkeypatch.setattr(q, "calibration_inputs", no_data)
    monkeypatch.setattr(q, "parity_clouds", no_data)
    cars = tmp_path / "cars"
    cars.mkdir()
    (cars / "manifest.json").write_text(json.dumps({"shards": {"train": ["a.npz"], "val": ["b.npz"]}}))
    with pytest.raises(ValueError, match="source: expected a completion model .* got 's2unett'"):
        q.quantize_cli(str(models), "s2unett", str(cars), None, 4, None, None)
    with pytest.raises(ValueError, match="data: no such folder"):
        q.quantize_cli(str(models), "s2unet", str(tmp_path / "no-data"), None, 4, None, None)
    with pytest.raises(ValueError, match="data: split 'val' has no shards"):
        (tmp_path / "train-only").mkdir()
        (tmp_path / "train-only" / "manifest.json").write_text(json.dumps({"shards": {"train": ["a.npz"]}}))
        q.quantize_cli(str(models), "s2unet", str(tmp_path / "train-only"), None, 4, None, None)
    with pytest.raises(ValueError, match="models: no manifest.json"):
        q.quantize_cli(str(tmp_path / "no-models"), "s2unet", str(cars), None, 4, None, None)
    with pytest.raises(ValueError, match="calibration: expected an integer >= 1"):
        q.quantize_cli(str(models), "s2unet", str(cars), None, 0, None, None)
    with pytest.raises(ValueError, match="metrics: no such file"):
        q.quantize_cli(str(models), "s2unet", str(cars), None, 4, None, str(tmp_path / "none.json"))


def test_quantize_does_not_overwrite_its_source(models):
    from export.quantize import quantize_completion

    before = _state(models)
    clouds = [np.random.default_rng(0).normal(scale=0.1, size=(50, 3))]
    with pytest.raises(ValueError, match="name: expected a name other than the source's 's2unet'"):
        quantize_completion(models, clouds, source="s2unet", name="s2unet")
    (models / "s2unet.onnx").rename(models / "moved.onnx")
    with pytest.raises(ValueError, match="source: .*s2unet.onnx \\(the file of 's2unet'\\) does not exist"):
        quantize_completion(models, clouds, source="s2unet")
    (models / "moved.onnx").rename(models / "s2unet.onnx")
    assert _state(models) == before


def test_scene_export_refuses_a_weak_encoder_of_another_prior(tmp_path):
    from export.scene import export_scene, metrics_for
    from model_core.nets.shape_prior import ShapePrior, ShapePriorConfig
    from model_core.nets.skip_propagation import SkipPropagationConfig, SkipPropagationEncoder
    from model_core.nets.votenet import VoteNet, VoteNetConfig

    cfg = ShapePriorConfig(c_dim=8, encoder_hidden=16, decoder_hidden=16, decoder_blocks=2)
    torch.manual_seed(0)
    priors = [ShapePrior(cfg).eval() for _ in range(2)]
    for i, p in enumerate(priors):
        torch.save({"model": p.state_dict(), "model_config": p.config_dict(), "step": 1,
                    "train_config": {"n_surface": 64}}, tmp_path / f"prior{i}.pt")
    sp = SkipPropagationEncoder(SkipPropagationConfig(16, 16, 8))
    torch.save({"model": sp.state_dict(), "model_config": sp.config_dict(), "step": 1,
                "prior": {"model": priors[0].state_dict(), "model_config": priors[0].config_dict()},
                "weak": {"variant": "sp", "target": "mean", "prior_ckpt": str(tmp_path / "prior0.pt")}},
               tmp_path / "weak.pt")
    det = VoteNet(VoteNetConfig(sa_points=(64, 32, 16, 8), sa_radii=(0.3, 0.5, 0.8, 1.2), sa_samples=(16, 8, 8, 8),
                                sa_mlps=((8, 8, 16), (16, 16, 16), (16, 16, 16), (16, 16, 16)),
                                fp_mlps=((16, 16), (16, 16)), num_proposals=16, agg_mlp=(16, 16), head_width=16))
    torch.save({"model": det.state_dict(), "model_config": det.config_dict(), "step": 1,
                "train_config": {"num_points": 600}}, tmp_path / "det.pt")
    out = tmp_path / "models"
    with pytest.raises(ValueError, match="weak: .*weak.pt was trained on another shape prior than --prior"):
        export_scene(tmp_path / "det.pt", tmp_path / "prior1.pt", tmp_path / "weak.pt", out)
    with pytest.raises(ValueError, match="detector: no such file"):
        export_scene(tmp_path / "nope.pt", tmp_path / "prior0.pt", None, out)
    with pytest.raises(ValueError, match="prior: .*det.pt is not a shape-prior checkpoint"):
        export_scene(tmp_path / "det.pt", tmp_path / "det.pt", None, out)
    assert not out.exists() or not any(out.iterdir())
    with pytest.raises(ValueError, match="metrics: expected the JSON written by"):
        metrics_for({"a": 1}, None)


def test_a_manifest_write_that_fails_leaves_the_old_manifest(ckpts, models, request):
    """A manifest write that fails part way (a full disk) leaves the manifest as it was, every entry readable,
    never a truncated file that would stop the service loading any model."""
    from export.completion import update_manifest

    before = (models / "manifest.json").read_text()
    full_disk = request.getfixturevalue("full_disk")
    with pytest.raises(OSError, match="No space"):
        update_manifest(models, "pcn", {"task": "completion", "file": "pcn.onnx"})
    full_disk.undo()
    assert (models / "manifest.json").read_text() == before
    assert [p.name for p in models.iterdir() if p.name.endswith(".tmp")] == []


@pytest.mark.parametrize("text", ['{"models": []}', '[1, 2]', '{"models": {"a": 1}, "x": 0}'])
def test_a_folder_whose_manifest_is_not_one_is_refused_before_anything_is_written(ckpts, tmp_path, text):
    out = tmp_path / "m"
    out.mkdir()
    (out / "manifest.json").write_text(text)
    if text.startswith('{"models": {'):  # entries that are not objects are someone else's business, not an error
        export_completion(ckpts["pcn"], out / "pcn.onnx")
        assert set(json.loads((out / "manifest.json").read_text())["models"]) == {"a", "pcn"}
        return
    with pytest.raises(ValueError, match='models: .*manifest.json is not a manifest'):
        export_completion(ckpts["pcn"], out / "pcn.onnx")
    assert sorted(p.name for p in out.iterdir()) == ["manifest.json"]
    assert (out / "manifest.json").read_text() == text


def test_an_export_whose_manifest_write_fails_leaves_the_old_model_and_manifest(ckpts, models, request):
    """The new graph is moved over the old one only together with its manifest entry: when the manifest write
    fails (a full disk), the old file is put back, so the file and its entry's sha256 still agree (a mismatch
    would stop the service loading the model)."""
    from model_core.pipelines.manifest import read_manifest, sha256_file

    before = _state(models)
    torch.manual_seed(1)
    other = build_model("s2unet", S2U)
    torch.save({"model": other.state_dict(), "model_config": other.config_dict(), "step": 2, "train_config": {},
                "data": {"version": "cars-test"}}, models.parent / "other.pt")
    request.getfixturevalue("full_disk")
    with pytest.raises(OSError, match="No space"):
        export_completion(models.parent / "other.pt", models / "s2unet.onnx", version="5")
    with pytest.raises(OSError, match="No space"):
        export_completion(ckpts["pcn"], models / "pcn.onnx")  # a new file: removed again
    request.getfixturevalue("monkeypatch").undo()
    assert _state(models) == before
    entry = read_manifest(models)["models"]["s2unet"]
    assert sha256_file(models / entry["file"]) == entry["sha256"]


def _write_entries(models_dir: str, prefix: str, n: int) -> None:
    from export.completion import update_manifest

    for i in range(n):
        update_manifest(Path(models_dir), f"{prefix}{i}", {"task": "completion", "file": f"{prefix}{i}.onnx"})


def test_two_exports_into_one_folder_keep_both_entries(tmp_path):
    """Manifest updates from two processes at once: none is lost (the read-modify-write is locked)."""
    import multiprocessing as mp

    ctx = mp.get_context("spawn")
    procs = [ctx.Process(target=_write_entries, args=(str(tmp_path), p, 40)) for p in ("a", "b")]
    for p in procs:
        p.start()
    for p in procs:
        p.join(60)
    assert all(p.exitcode == 0 for p in procs)
    names = set(json.loads((tmp_path / "manifest.json").read_text())["models"])
    assert names == {f"{p}{i}" for p in "ab" for i in range(40)}
