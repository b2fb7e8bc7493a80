"""Bad input to the training and evaluation commands fails at once with a ValueError (or a usage error) that names
what was wrong and what was expected: config files, dataset folders, checkpoints, resumed run folders."""

from __future__ import annotations

import pytest
import torch

from model_core.data.cars import CarDataConfig, build_cars
from model_core.nets.votenet import VoteNetConfig
from model_core.train import scene
from model_core.train.completion import build_model, load_checkpoint, load_config, train

TOML = """
[train]
steps = 1
batch_size = 2
input_points = 32
gt_points = 64
coarse_subset = 8
emd_subset = 32
checkpoint_every = 1
log_every = 1
threads = 1
{train}
[model]
{model}
"""
S2U = "num_coarse = 32\nup_ratio = 4\nlatent = 64\nchannels = 8\nknn = 4\n"
PCN = "num_coarse = 32\nlatent = 64\ngrid_size = 2\n"


def _set(text: str, lines: str) -> str:
    """`text` with each `key = value` of `lines` replacing the line of that key (or added to its table)."""
    for line in filter(None, lines.splitlines()):
        key = line.split("=")[0].strip()
        old = [row for row in text.splitlines() if row.split("=")[0].strip() == key]
        if old:
            text = text.replace(old[0], line)
        else:
            text = text.replace("{train}", line + "\n{train}") if "{train}" in text else text + line + "\n"
    return text


def _config(tmp_path, train: str = "", model: str = S2U, name: str = "c.toml"):
    path = tmp_path / name
    path.write_text(_set(TOML.replace("{model}", model), train).format(train=""))
    return path


@pytest.fixture(scope="module")
def cars(tmp_path_factory):
    root = tmp_path_factory.mktemp("cars")
    build_cars(root, {"train": 2, "val": 2}, CarDataConfig(lidar_scans=1, depth_views=1, range_max=20.0,
                                                           shard_size=2), workers=1)
    return root


@pytest.mark.parametrize(("line", "match"), [
    ("lr = 'fast'", r"\[train\] lr: expected float, got 'fast'"),
    ("steps = 2.5", r"\[train\] steps: expected int"),
    ("fine_fps = 1", r"\[train\] fine_fps: expected bool"),
    ("gamma_ramp = [0, 1.0]", r"\[train\] gamma_ramp: expected tuple"),
    ("init_from = 3", r"\[train\] init_from: expected str"),
])
def test_config_rejects_a_value_of_the_wrong_type(tmp_path, line, match):
    with pytest.raises(ValueError, match=match):
        load_config(_config(tmp_path, line), "s2unet")


@pytest.mark.parametrize(("line", "match"), [
    ("steps = 0", r"steps: expected an integer >= 1, got 0"),
    ("steps = -5", r"steps: expected an integer >= 1, got -5"),
    ("batch_size = 0", r"batch_size: expected an integer >= 1"),
    ("lr = 0.0", r"lr: expected a number > 0"),
    ("lr = -1e-3", r"lr: expected a number > 0"),
    ("lr = nan", r"lr: expected a number > 0"),
    ("decay_every = 0", r"decay_every: expected an integer >= 1"),
    ("log_every = 0", r"log_every: expected an integer >= 1"),
    ("lr_decay = 1.5", r"lr_decay: expected a number > 0 and <= 1"),
    ("repulsion = -0.3", r"repulsion: expected a number >= 0"),
    ("seed = -1", r"seed: expected an integer >= 0"),
    ("gamma_ramp = []", r"gamma_ramp: expected \[\[step, gamma\]"),
])
def test_config_rejects_out_of_range_train_values(tmp_path, line, match):
    with pytest.raises(ValueError, match=match):
        load_config(_config(tmp_path, line), "s2unet")


@pytest.mark.parametrize(("model", "match"), [
    ("num_coarse = 0\n", r"\[model\] num_coarse: expected an integer >= 1"),
    ("channels = -8\n", r"\[model\] channels: expected an integer >= 1"),
    ("refine = -1\n", r"\[model\] refine: expected an integer >= 0"),
    ("knn = 64\n", r"\[model\] knn: expected <= num_coarse"),
    ("neighbours = 32\n", r"\[model\] neighbours: expected < num_coarse"),
    ("neighbours = -1\n", r"\[model\] neighbours: expected an integer >= 0"),
    ("neighbour_scale = 0.0\n", r"\[model\] neighbour_scale: expected a number > 0"),
    ("num_coarse = 6\n", r"coarse_subset: expected <= \[model\] num_coarse = 6"),
])
def test_config_rejects_out_of_range_model_values(tmp_path, model, match):
    with pytest.raises(ValueError, match=match):
        load_config(_config(tmp_path, model=_set(S2U, model)), "s2unet")


def test_config_file_errors_name_the_file(tmp_path):
    with pytest.raises(ValueError, match="config: no such file"):
        load_config(tmp_path / "missing.toml", "s2unet")
    bad = tmp_path / "bad.toml"
    bad.write_text("[train]\nsteps = [\n")
    with pytest.raises(ValueError, match=r"config: .*bad.toml is not valid TOML"):
        load_config(bad, "s2unet")
    bad.write_text("train = 5\n")
    with pytest.raises(ValueError, match=r"config: 'train' .* must be a \[train\] table"):
        load_config(bad, "s2unet")
    bad.write_text("[modle]\nnum_coarse = 32\n")
    with pytest.raises(ValueError, match=r"unknown tables \['modle'\]"):
        load_config(bad, "s2unet")


def test_train_checks_data_and_init_from_before_creating_the_run(cars, tmp_path):
    cfg = _config(tmp_path)
    out = tmp_path / "run"
    with pytest.raises(ValueError, match="data: no such folder"):
        train("s2unet", tmp_path / "no-data", out, cfg)
    (tmp_path / "empty").mkdir()
    with pytest.raises(ValueError, match="data: no manifest.json"):
        train("s2unet", tmp_path / "empty", out, cfg)
    missing = _config(tmp_path, f'init_from = "{tmp_path / "nope.pt"}"', name="init.toml")
    with pytest.raises(ValueError, match="init_from: no such file"):
        train("s2unet", cars, out, missing)
    (tmp_path / "junk.pt").write_text("not a checkpoint")
    junk = _config(tmp_path, f'init_from = "{tmp_path / "junk.pt"}"', name="junk.toml")
    with pytest.raises(ValueError, match="init_from: .*junk.pt is not a readable torch checkpoint"):
        train("s2unet", cars, out, junk)
    with pytest.raises(ValueError, match="steps: expected an integer >= 1"):
        train("s2unet", cars, out, cfg, steps=0)
    assert not out.exists()  # nothing was started


def test_resume_refuses_a_run_of_another_network_or_model_config(cars, tmp_path):
    out = tmp_path / "run"
    train("s2unet", cars, out, _config(tmp_path))
    before = (out / "last.pt").read_bytes()
    with pytest.raises(ValueError, match="out: .* holds a 's2unet' run; expected a new folder or a 'pcn' run"):
        train("pcn", cars, out, _config(tmp_path, model=PCN, name="pcn.toml"))
    wider = _config(tmp_path, model=S2U.replace("channels = 8", "channels = 16"), name="wide.toml")
    with pytest.raises(ValueError, match=r"another \[model\] config \(channels: 8 -> 16\)"):
        train("s2unet", cars, out, wider)
    assert (out / "last.pt").read_bytes() == before  # the run is untouched
    pcn_init = _config(tmp_path, f'init_from = "{out / "last.pt"}"', model=PCN, name="pcn_init.toml")
    with pytest.raises(ValueError, match="init_from: .* is a 's2unet' checkpoint; expected a 'pcn' one"):
        train("pcn", cars, tmp_path / "pcn", pcn_init)
    train("s2unet", cars, out, _config(tmp_path, "repulsion = 0.3"), steps=2)  # same network: resumes
    assert load_checkpoint(out / "last.pt")[1]["step"] == 2


def test_load_checkpoint_refuses_what_is_not_a_completion_checkpoint(tmp_path):
    with pytest.raises(ValueError, match="checkpoint: no such file"):
        load_checkpoint(tmp_path / "nope.pt")
    with pytest.raises(ValueError, match="is a folder"):
        load_checkpoint(tmp_path)
    (tmp_path / "text.pt").write_text("hello")
    with pytest.raises(ValueError, match="not a readable torch checkpoint"):
        load_checkpoint(tmp_path / "text.pt")
    torch.save({"a": 1}, tmp_path / "dict.pt")
    with pytest.raises(ValueError, match="has no model weights and model_config"):
        load_checkpoint(tmp_path / "dict.pt")
    torch.save({"model": {}, "model_config": {"arch": "votenet"}}, tmp_path / "det.pt")
    with pytest.raises(ValueError, match="is a 'votenet' checkpoint; expected an s2unet or pcn one"):
        load_checkpoint(tmp_path / "det.pt")
    net = build_model("s2unet", {"num_coarse": 16, "up_ratio": 4, "latent": 32, "channels": 8, "knn": 4})
    torch.save({"model": net.state_dict(), "model_config": {**net.config_dict(), "channels": 16}}, tmp_path / "m.pt")
    with pytest.raises(ValueError, match="the weights do not match its own model_config"):
        load_checkpoint(tmp_path / "m.pt")
    torch.save({"model": net.state_dict(), "model_config": {**net.config_dict(), "width": 3}}, tmp_path / "k.pt")
    with pytest.raises(ValueError, match=r"unknown keys \['width'\]"):
        load_checkpoint(tmp_path / "k.pt")


# ---------------------------------------------------------------------------------------------------------------
# scene trainers


DETECTOR_MODEL = """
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


@pytest.mark.parametrize(("train_lines", "match"), [
    ('lr = "fast"', r"\[train\] lr: expected float, got 'fast'"),
    ("steps = -1", r"\[train\] steps: expected an integer >= 1"),
    ("batch_size = 0", r"\[train\] batch_size: expected an integer >= 1"),
    ("num_points = 0", r"\[train\] num_points: expected an integer >= 1"),
    ("scale = 1.5", r"\[train\] scale: expected a number in \[0, 1\)"),
])
def test_detector_config_rejects_bad_values(tmp_path, train_lines, match):
    path = tmp_path / "d.toml"
    path.write_text(f"[train]\n{train_lines}\n{DETECTOR_MODEL}")
    with pytest.raises(ValueError, match=match):
        scene.load_config(path, scene.DetectorTrainConfig, VoteNetConfig)


def test_prior_and_weak_configs_reject_bad_values(tmp_path):
    from model_core.nets.shape_prior import ShapePriorConfig

    path = tmp_path / "p.toml"
    for text, match in (("[train]\nshapes_per_class = 0\n", "shapes_per_class: expected an integer >= 1"),
                        ("[train]\nencoder_points = 99999\n", "encoder_points: expected <= n_surface x pool_factor"),
                        ("[train]\nlr_schedule = [[10, -1.0]]\n", "lr_schedule: expected"),
                        ("[model]\nc_dim = 0\n", r"\[model\] c_dim: expected an integer >= 1")):
        path.write_text(text)
        with pytest.raises(ValueError, match=match):
            scene.load_config(path, scene.ShapePriorTrainConfig, ShapePriorConfig)
    for text, match in (("[train]\nobject_points = 0\n", "object_points: expected an integer >= 1"),
                        ("[train]\nnms_iou = 0.0\n", "nms_iou: expected a number > 0 and <= 1"),
                        ("[model]\nc_dim = 8\n", r"unknown tables \['model'\]")):
        path.write_text(text)
        with pytest.raises(ValueError, match=match):
            scene.load_config(path, scene.WeakTrainConfig, None)


def test_detector_training_refuses_another_networks_run_folder(tmp_path):
    out = tmp_path / "run"
    out.mkdir()
    torch.save({"model": {}, "optimizer": {}, "step": 1, "model_config": {"arch": "s2unet"}}, out / "last.pt")
    (tmp_path / "d.toml").write_text(f"[train]\nsteps = 1\n{DETECTOR_MODEL}")
    scenes = tmp_path / "scenes"
    scenes.mkdir()
    (scenes / "manifest.json").write_text('{"version": "scenes-v1", "files": {"train": ["a.npz"]}}')
    with pytest.raises(ValueError, match="out: .* holds a 's2unet' run; expected a new folder or a 'votenet' run"):
        scene.train_detector(scenes, out, tmp_path / "d.toml")
    with pytest.raises(ValueError, match="data: no such folder"):
        scene.train_detector(tmp_path / "nope", tmp_path / "new", tmp_path / "d.toml")
    assert not (tmp_path / "new").exists()


def test_scene_loaders_name_the_argument(tmp_path):
    with pytest.raises(ValueError, match="detector: no such file"):
        scene.load_detector(tmp_path / "nope.pt")
    (tmp_path / "text.pt").write_text("hello")
    with pytest.raises(ValueError, match="prior: .* is not a readable torch checkpoint"):
        scene.load_shape_prior(tmp_path / "text.pt")
    torch.save({"model": {}, "model_config": {"arch": "votenet"}}, tmp_path / "det.pt")
    with pytest.raises(ValueError, match="weak: .* is not a scene-weak checkpoint"):
        scene.load_weak(tmp_path / "det.pt")
    with pytest.raises(ValueError, match="detector: .* the weights do not match its model_config"):
        scene.load_detector(tmp_path / "det.pt")


# ---------------------------------------------------------------------------------------------------------------
# evaluation command lines


def test_evaluate_completion_checks_its_arguments_before_the_evaluation(cars, tmp_path, capsys):
    from model_core.evaluate.__main__ import main

    out = tmp_path / "report"
    (tmp_path / "real").mkdir()  # an existing --real folder, so that each case is refused for its own reason
    common = ["completion", "--models", "input", "--out", str(out), "--real", str(tmp_path / "real"),
              "--figures-dir", str(tmp_path / "fig")]
    for extra, message in (
            (["--parts", "synthtic"], "invalid choice: 'synthtic'"),  # a typo would silently leave the part out
            (["--parts", "synthetic"], "--parts synthetic: expected --data"),  # else the part would be skipped
            (["--parts", "synthetic", "--data", str(tmp_path / "no-data")], "data: no such folder"),
            (["--parts", "synthetic", "--data", str(cars)], "data: split 'test' has no shards"),
            (["--parts", "registration", "--pairs", "0"], "--pairs: expected an integer >= 1, got '0'"),
            (["--parts", "figures", "--runs", "s2unet"], "--runs: expected NAME=RUN"),  # parsed after the run before
            (["--parts", "figures", "--curve-note", "stage 2"], "--curve-note: expected STEP:TEXT")):
        with pytest.raises(SystemExit) as e:
            main(common + extra)
        assert e.value.code == 2 and message in capsys.readouterr().err, extra
        assert not out.with_suffix(".json").exists(), extra


def test_evaluate_checkpoints_checks_its_arguments(cars, tmp_path):
    from model_core.evaluate.__main__ import main
    from model_core.evaluate.checkpoints import compare

    with pytest.raises(SystemExit):
        main(["checkpoints", str(tmp_path / "c.pt"), "--data", str(cars), "--cars", "0"])
    with pytest.raises(ValueError, match="checkpoint: no such file"):
        compare([str(tmp_path / "nope.pt")], str(cars), split="val")
    net = build_model("pcn", {"num_coarse": 16, "latent": 32, "grid_size": 2})
    torch.save({"model": net.state_dict(), "model_config": net.config_dict(), "step": 0}, tmp_path / "c.pt")
    with pytest.raises(ValueError, match="n_cars: expected an integer >= 1"):
        compare([str(tmp_path / "c.pt")], str(cars), split="val", n_cars=0)
    with pytest.raises(ValueError, match="data: split 'test' has no shards"):
        compare([str(tmp_path / "c.pt")], str(cars), split="test")
