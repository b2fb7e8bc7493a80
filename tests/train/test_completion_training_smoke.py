"""Smoke test of the completion trainer: a tiny S2U-Net with the repulsion term trains 2 steps on 3 tiny cars,
logs every loss term, checkpoints, and resumes where it stopped (CPU, one thread)."""

from __future__ import annotations

import csv

import pytest
import torch

from model_core.data.cars import CarDataConfig, build_cars
from model_core.train.completion import load_checkpoint, load_config, train

TOML = """
[train]
steps = {steps}
batch_size = 2
input_points = 32
gt_points = 64
coarse_subset = 8
emd_subset = 32
checkpoint_every = 1
log_every = 1
threads = 1
repulsion = 0.3

[model]
num_coarse = 32
up_ratio = 4
latent = 64
channels = 8
knn = 4
"""


@pytest.fixture(scope="module")
def cars(tmp_path_factory):
    root = tmp_path_factory.mktemp("cars")
    build_cars(root, {"train": 3}, CarDataConfig(lidar_scans=1, depth_views=1, range_max=20.0, shard_size=3),
               workers=1)
    return root


def test_s2unet_trains_with_repulsion_and_resumes(cars, tmp_path):
    cfg = tmp_path / "c.toml"
    cfg.write_text(TOML.format(steps=2))
    out = tmp_path / "run"
    train("s2unet", cars, out, cfg)
    rows = list(csv.DictReader((out / "train_log.csv").open()))
    assert [int(r["step"]) for r in rows] == [1, 2]
    assert all(float(r["repulsion"]) < 0 for r in rows)  # the PU-Net term is negative by construction
    cfg.write_text(TOML.format(steps=3))
    train("s2unet", cars, out, cfg)  # resumes at step 2, runs one more step
    model, ckpt = load_checkpoint(out / "last.pt")
    assert ckpt["step"] == 3 and ckpt["train_config"]["repulsion"] == 0.3
    assert [int(r["step"]) for r in csv.DictReader((out / "train_log.csv").open())] == [1, 2, 3]
    assert model.cfg.up_ratio == 4


def test_warm_start_grows_a_trained_network(cars, tmp_path):
    """init_from copies a checkpoint into a grown network (refinement branch) and starts a new run at step 0."""
    from model_core.train.completion import build_model, warm_start

    base_cfg = tmp_path / "base.toml"
    base_cfg.write_text(TOML.format(steps=1))
    base = train("s2unet", cars, tmp_path / "base", base_cfg)
    old, ckpt = load_checkpoint(base)
    grown = build_model("s2unet", {**ckpt["model_config"], "refine": 16})
    added = warm_start(base, grown)
    assert added and all(k.startswith("refine.") for k in added)
    for k, v in old.state_dict().items():
        assert torch.equal(grown.state_dict()[k], v), k
    with pytest.raises(ValueError, match="does not fit"):  # a smaller network cannot take a grown one's weights
        torch.save({"model": grown.state_dict()}, tmp_path / "grown.pt")
        warm_start(tmp_path / "grown.pt", build_model("s2unet", ckpt["model_config"]))

    grown_cfg = tmp_path / "grown.toml"
    grown_cfg.write_text(TOML.format(steps=1).replace("[model]", f'init_from = "{base}"\n\n[model]\nrefine = 16'))
    model, ckpt = load_checkpoint(train("s2unet", cars, tmp_path / "grown", grown_cfg))
    assert ckpt["step"] == 1 and model.cfg.refine == 16


def test_warm_start_widens_the_expansion(cars, tmp_path):
    """init_from a checkpoint with a narrower expansion (channels) widens it: the new network's outputs are the old
    one's at step 0; a narrower target than the checkpoint is refused."""
    from model_core.train.completion import build_model, warm_start

    base_cfg = tmp_path / "base.toml"
    base_cfg.write_text(TOML.format(steps=1))
    base = train("s2unet", cars, tmp_path / "base", base_cfg)
    old, ckpt = load_checkpoint(base)
    wide = build_model("s2unet", {**ckpt["model_config"], "channels": 12}).eval()
    assert warm_start(base, wide) == []
    x = torch.randn(1, 20, 3)
    with torch.no_grad():
        torch.testing.assert_close(wide(x)[1], old(x)[1], atol=1e-5, rtol=0)
    torch.save({"model": wide.state_dict(), "model_config": wide.config_dict()}, tmp_path / "wide.pt")
    with pytest.raises(ValueError, match="does not fit"):
        warm_start(tmp_path / "wide.pt", build_model("s2unet", ckpt["model_config"]))


def test_warm_start_from_an_exported_model(cars, tmp_path):
    """init_from may name a shipped .onnx file: the network is rebuilt from the manifest beside it and its weights
    come back by name, exactly; a file without a manifest entry is a clear error."""
    from export.completion import export_onnx, manifest_entry, update_manifest
    from model_core.train.completion import build_model, warm_start

    base_cfg = tmp_path / "base.toml"
    base_cfg.write_text(TOML.format(steps=1))
    old, ckpt = load_checkpoint(train("s2unet", cars, tmp_path / "base", base_cfg))
    models = tmp_path / "models"
    models.mkdir()
    path = export_onnx(old.eval(), models / "s2unet.onnx")
    update_manifest(models, "s2unet", manifest_entry("s2unet", old, path, ckpt, "1", None, {}))
    grown = build_model("s2unet", {**ckpt["model_config"], "fold_head": 12})
    added = warm_start(path, grown)
    assert added and all(k.startswith("fold.") for k in added)
    for k, v in old.state_dict().items():
        assert torch.equal(grown.state_dict()[k], v), k
    # a wider expansion from the exported file: widened as from a checkpoint, the same output at step 0
    wide = build_model("s2unet", {**ckpt["model_config"], "channels": 2 * ckpt["model_config"]["channels"]}).eval()
    assert warm_start(path, wide) == []
    x = torch.randn(1, 20, 3)
    with torch.no_grad():
        torch.testing.assert_close(wide(x)[1], old.eval()(x)[1], atol=1e-5, rtol=0)
    (models / "other.onnx").write_bytes(path.read_bytes())
    with pytest.raises(ValueError, match="no entry"):
        warm_start(models / "other.onnx", grown)


@pytest.mark.slow
def test_torchrun_trains_with_two_processes_and_no_code_change(cars, tmp_path):
    """DDP on CPU (gloo): `torchrun --nproc_per_node=2 -m model_core.train ...` trains, rank 0 alone logs and
    checkpoints, and the checkpoint is a normal one (it resumes in a single process)."""
    import os
    import subprocess
    import sys

    from tests.conftest import ROOT

    cfg = tmp_path / "c.toml"
    cfg.write_text(TOML.format(steps=2))
    out = tmp_path / "ddp"
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node=2",
           "-m", "model_core.train", "completion", "--model", "s2unet", "--data", str(cars), "--out", str(out),
           "--config", str(cfg)]
    done = subprocess.run(cmd, cwd=ROOT, env=env, capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr[-2000:]
    assert [int(r["step"]) for r in csv.DictReader((out / "train_log.csv").open())] == [1, 2]
    model, ckpt = load_checkpoint(out / "last.pt")
    assert ckpt["step"] == 2 and not any(k.startswith("module.") for k in ckpt["model"])
    cfg.write_text(TOML.format(steps=3))
    train("s2unet", cars, out, cfg)  # a single process resumes the two-process run
    assert load_checkpoint(out / "last.pt")[1]["step"] == 3


def test_config_rejects_unknown_repulsion_key(tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text("[train]\nrepulsion_weight = 1.0\n")
    with pytest.raises(ValueError, match="repulsion_weight"):
        load_config(bad, "s2unet")


def _check_against_brute_force(summary, ckpt, cars, n_cars):
    """The distance metrics of `compare`'s 'all' row, recomputed with all-pairs distances (no k-d tree) on the same
    picks and the checkpoint's own outputs (the tiny net's 128 dense points need no FPS to 16384)."""
    import numpy as np
    from scipy.spatial.distance import cdist

    from model_core.data.cars import CarShards
    from model_core.evaluate.completion import pick_test_partials

    data = CarShards(str(cars), split="train")
    net = load_checkpoint(ckpt)[0]
    rows = []
    for car, partial in pick_test_partials(data, n_cars, 0):
        assert len(partial) <= 4096  # compare's max_input_points: the input goes in as it is
        with torch.inference_mode():
            coarse, dense = net(torch.from_numpy(np.asarray(partial, np.float32))[None])
        out, gt = dense[0].numpy().astype(np.float64), data.gt[car].astype(np.float64)
        d, d_coarse = cdist(out, gt), cdist(coarse[0].numpy().astype(np.float64), gt)
        near_other = cdist(out, out) + np.diag(np.full(len(out), np.inf))
        rows.append({"out_to_gt": d.min(1).mean(), "gt_to_out": d.min(0).mean(),
                     "coarse_cd_l1": (d_coarse.min(1).mean() + d_coarse.min(0).mean()) / 2,
                     "spacing": near_other.min(1).mean(), "input_to_out": cdist(partial, out).min(1).mean()})
    want = {k: 1e3 * np.mean([r[k] for r in rows]) for k in rows[0]}
    want["cd_l1"] = (want["out_to_gt"] + want["gt_to_out"]) / 2
    assert {k: summary[k] for k in want} == pytest.approx(want, rel=1e-5)
    assert min(want.values()) > 0


def test_checkpoint_comparison_scores_a_trained_checkpoint(cars, tmp_path):
    from model_core.evaluate.checkpoints import METRICS, compare, markdown

    cfg = tmp_path / "c.toml"
    cfg.write_text(TOML.format(steps=1))
    ckpt = str(train("s2unet", cars, tmp_path / "run", cfg))
    result = compare([ckpt], str(cars), split="train", n_cars=3)
    assert result[ckpt]["all"]["count"] == 3
    assert sum(m["count"] for g, m in result[ckpt].items() if g != "all") == 3  # each car in one bucket
    assert set(METRICS) <= set(result[ckpt]["all"])
    _check_against_brute_force(result[ckpt]["all"], ckpt, cars, n_cars=3)
    assert ckpt in markdown(result)
    split = compare([ckpt], str(cars), split="train", n_cars=3, split_halves=(0.0, 0.003))
    assert set(split) == {ckpt, f"{ckpt} split 0 mm", f"{ckpt} split 3 mm"}
    assert split[f"{ckpt} split 0 mm"]["all"] == pytest.approx(split[ckpt]["all"])  # a zero split changes nothing
    merged = compare([ckpt], str(cars), split="train", n_cars=3, merge=True)
    assert set(merged) == {ckpt, f"{ckpt} merge input"}
    assert "patch_thickness" not in merged[f"{ckpt} merge input"]["all"]  # the merged cloud has no patches
    assert merged[f"{ckpt} merge input"]["all"]["input_to_out"] == pytest.approx(0.0, abs=1e-6)  # inputs kept
    assert result[ckpt]["all"]["input_to_out"] > 1e-3  # ... which the network's own output does not hold
    with pytest.raises(ValueError, match="checkpoints"):
        compare([], str(cars))


def test_ball_regions_with_fps_scored_chamfer_train_both_networks(cars, tmp_path):
    """Stage 11's options: per-sample ball subsets and the Chamfer term on the FPS-kept points train and log."""
    for arch, model in (("s2unet", ""), ("pcn", "grid_size = 2\n")):
        text = TOML.format(steps=2).replace("repulsion = 0.3", 'coarse_region = "ball"\nfine_fps = true')
        if arch == "pcn":  # PCN's config has no expansion keys
            text = text.split("[model]")[0] + "[model]\nnum_coarse = 32\nlatent = 64\n" + model
        cfg = tmp_path / f"{arch}.toml"
        cfg.write_text(text)
        train(arch, cars, tmp_path / arch, cfg)
        rows = list(csv.DictReader((tmp_path / arch / "train_log.csv").open()))
        assert [int(r["step"]) for r in rows] == [1, 2] and all(float(r["cd_fine"]) > 0 for r in rows)


def test_config_rejects_an_unknown_coarse_region(cars, tmp_path):
    cfg = tmp_path / "c.toml"
    cfg.write_text(TOML.format(steps=1).replace("repulsion = 0.3", 'coarse_region = "everywhere"'))
    with pytest.raises(ValueError, match="coarse_region"):
        train("s2unet", cars, tmp_path / "run", cfg)


def test_a_log_from_before_the_repulsion_column_keeps_its_columns(tmp_path):
    """Resuming appends rows under the log's own header: a log written before the repulsion column stays 8 wide."""
    from model_core.train.completion import LOG_COLUMNS, _open_log

    path = tmp_path / "train_log.csv"
    f, writer, columns = _open_log(path, write_header=True)
    f.close()
    assert columns == LOG_COLUMNS and path.read_text().strip() == ",".join(LOG_COLUMNS)
    before = LOG_COLUMNS[:LOG_COLUMNS.index("repulsion")]  # the 8 columns of the first runs' logs
    path.write_text(",".join(before) + "\n")
    f, writer, columns = _open_log(path, write_header=True)
    writer.writerow(range(len(columns)))
    f.close()
    assert columns == before
    assert path.read_text().splitlines() == [",".join(before), "0,1,2,3,4,5,6,7"]


def test_trim_log_drops_the_rows_past_the_resumed_step(tmp_path):
    from model_core.train.run import trim_log

    path = tmp_path / "train_log.csv"
    assert trim_log(path, 5) == 0 and not path.exists()  # no log yet: nothing to do, nothing written
    path.write_text("step,loss\n10,1\n20,2\n30,3\n")  # a run killed at 30, after its step-20 checkpoint
    assert trim_log(path, 20) == 1
    assert path.read_text() == "step,loss\n10,1\n20,2\n"
    assert trim_log(path, 20) == 0 and trim_log(path, 0) == 2
    assert path.read_text() == "step,loss\n"
    path.write_text("step,loss\n10,1\nx,2\n20,2\n2")  # a damaged row, and a last one cut short mid-write
    assert trim_log(path, 20) == 2 and path.read_text() == "step,loss\n10,1\n20,2\n"


def test_logged_wall_s_reads_the_last_row(tmp_path):
    from model_core.train.run import logged_wall_s

    path = tmp_path / "train_log.csv"
    assert logged_wall_s(path) == 0.0
    path.write_text("step,wall_s\n")
    assert logged_wall_s(path) == 0.0
    path.write_text("step,lr,wall_s\n10,0.1,12.5\n20,0.1,30.25\n")
    assert logged_wall_s(path) == 30.25
    path.write_text("step,lr,wall_s\n10,0.1,12.5\n20,0.1\n")  # a row cut short
    assert logged_wall_s(path) == 0.0
    path.write_text("step,loss\n10,1\n")  # a log without the column
    assert logged_wall_s(path) == 0.0


def test_a_resumed_run_continues_exactly_as_an_uninterrupted_one(cars, tmp_path):
    """Stopped at a checkpoint and resumed, a run ends with the weights, optimiser state and logged losses of the
    same run never stopped: the checkpoint carries the random state (data order, subsets), not only the step."""
    cfg = tmp_path / "c.toml"
    text = TOML.replace("checkpoint_every = 1", "checkpoint_every = 2")
    cfg.write_text(text.format(steps=4))
    train("s2unet", cars, tmp_path / "straight", cfg)
    cfg.write_text(text.format(steps=2))
    train("s2unet", cars, tmp_path / "resumed", cfg)
    with (tmp_path / "resumed" / "train_log.csv").open("a") as f:  # a step logged, then killed before its checkpoint
        f.write("3,0.001,1.0,9.9,9.9,9.9,1.0,1.0,-0.1,0.0\n")
    cfg.write_text(text.format(steps=4))
    train("s2unet", cars, tmp_path / "resumed", cfg)  # picks up the step-2 checkpoint; the lost step's row goes
    a, b = (torch.load(tmp_path / d / "last.pt", weights_only=False) for d in ("straight", "resumed"))
    assert a["step"] == b["step"] == 4
    for k, v in a["model"].items():
        assert torch.equal(v, b["model"][k]), k
    for k, st in a["optimizer"]["state"].items():
        for name, v in st.items():
            assert torch.equal(v, b["optimizer"]["state"][k][name]), (k, name)
    rows = [list(csv.DictReader((tmp_path / d / "train_log.csv").open())) for d in ("straight", "resumed")]
    assert [r["step"] for r in rows[1]] == ["1", "2", "3", "4"]
    walls = [float(r["wall_s"]) for r in rows[1]]
    assert walls == sorted(walls) and walls[2] >= walls[1]  # the resumed run's clock goes on from step 2's
    assert [(r["loss"], r["cd_fine"]) for r in rows[0]] == [(r["loss"], r["cd_fine"]) for r in rows[1]]
    load_checkpoint(tmp_path / "resumed" / "last.pt")  # the random state does not stop a weights-only load

    # A continuation with another seed asks for a new data order: the saved state is not put back
    import shutil

    shutil.copytree(tmp_path / "straight", tmp_path / "reseeded")
    (tmp_path / "reseeded" / "last.pt").unlink()
    cfg.write_text(text.format(steps=2))
    train("s2unet", cars, tmp_path / "reseeded", cfg)
    (tmp_path / "reseeded" / "train_log.csv").unlink()
    cfg.write_text(text.format(steps=4).replace("[train]", "[train]\nseed = 5"))
    train("s2unet", cars, tmp_path / "reseeded", cfg)
    c = torch.load(tmp_path / "reseeded" / "last.pt", weights_only=False)
    assert c["step"] == 4 and c["train_config"]["seed"] == 5
    assert any(not torch.equal(v, c["model"][k]) for k, v in a["model"].items())
    reseeded = list(csv.DictReader((tmp_path / "reseeded" / "train_log.csv").open()))
    assert [r["step"] for r in reseeded] == ["3", "4"]
    assert [r["cd_fine"] for r in reseeded] != [r["cd_fine"] for r in rows[0][2:]]


@pytest.mark.slow
def test_a_two_process_run_resumes_exactly(cars, tmp_path):
    """DDP (gloo, 2 CPU processes): rank 0's checkpoint carries both ranks' random states, so two processes
    resuming it end where two processes never stopped end."""
    import os
    import subprocess
    import sys

    from tests.conftest import ROOT

    text = TOML.replace("checkpoint_every = 1", "checkpoint_every = 2")
    env = {**os.environ, "OMP_NUM_THREADS": "1"}

    def run(out, steps):
        cfg = tmp_path / f"c{steps}.toml"
        cfg.write_text(text.format(steps=steps))
        cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node=2",
               "-m", "model_core.train", "completion", "--model", "s2unet", "--data", str(cars), "--out", str(out),
               "--config", str(cfg)]
        done = subprocess.run(cmd, cwd=ROOT, env=env, capture_output=True, text=True, timeout=300)
        assert done.returncode == 0, done.stderr[-2000:]

    run(tmp_path / "straight", 4)
    run(tmp_path / "resumed", 2)
    run(tmp_path / "resumed", 4)
    a, b = (torch.load(tmp_path / d / "last.pt", weights_only=False) for d in ("straight", "resumed"))
    assert a["step"] == b["step"] == 4
    for k, v in a["model"].items():
        assert torch.equal(v, b["model"][k]), k
    assert len(a["rng"]) == 2  # one state per rank


def test_the_fine_emd_term_adds_its_weight_times_the_emd_of_the_expanded_points(monkeypatch):
    """With `fine_emd` the loss gains exactly weight x EMD(expanded points, their GT region), every other term the
    same for the same random state, and the term's gradient reaches the expansion."""
    import numpy as np

    from model_core.nets.s2unet import S2UNet, S2UNetConfig
    from model_core.train import completion
    from model_core.train.completion import TrainConfig, step_losses

    regions, emd_calls = [], []
    region_of, emd_of = completion.expanded_region, completion.emd_subset
    monkeypatch.setattr(completion, "expanded_region", lambda *a, **k: regions.append(region_of(*a, **k)) or
                        regions[-1])
    monkeypatch.setattr(completion, "emd_subset", lambda a, b, n: emd_calls.append((a, b)) or emd_of(a, b, n))
    torch.manual_seed(0)
    net = S2UNet(S2UNetConfig(num_coarse=32, up_ratio=4, latent=64, channels=8, knn=4))
    inputs, gt = torch.randn(2, 40, 3) * 0.2, torch.randn(2, 256, 3) * 0.2
    terms = {}
    for weight in (0.0, 0.5):
        cfg = TrainConfig(gt_points=64, coarse_subset=8, emd_subset=32, fine_emd=weight)
        torch.manual_seed(0)
        terms[weight] = step_losses(net, net, inputs, gt, cfg, 1.0, 1.0, np.random.default_rng(0))
    # the term's EMD is between the 8 x 4 expanded points and the GT region the Chamfer term used, not the GT subset
    assert len(emd_calls) == 3  # the coarse term without the fine one, then the coarse and the fine term
    fine_a, fine_b = emd_calls[2]
    assert fine_a.shape == (2, 32, 3) and fine_b is regions[-1]
    assert emd_calls[1][0].shape == (2, 32, 3) and emd_calls[1][1].shape == (2, 64, 3)  # the coarse term's
    off, on = terms[0.0], terms[0.5]
    assert off["emd_fine"] == 0 and on["emd_fine"] > 0
    for k in ("emd_coarse", "cd_fine", "repulsion"):
        assert torch.equal(on[k], off[k]), k
    torch.testing.assert_close(on["loss"], off["loss"] + 0.5 * on["emd_fine"])
    on["emd_fine"].backward()
    assert net.head[2].weight.grad.abs().sum() > 0


def test_the_completeness_weight_reweights_only_the_gt_to_output_half_of_the_fine_chamfer_term(monkeypatch):
    """`completeness` = w makes the fine term (accuracy + w completeness) / (1 + w) of the two Chamfer halves of the
    expanded points against their GT region (accuracy: output -> GT, completeness: GT -> output): w = 1 is the
    plain CD-L1 the paper trains with, the logged cd_fine stays CD-L1 whatever w, and the other terms do not move."""
    import numpy as np

    from model_core.losses.chamfer import chamfer, chamfer_halves
    from model_core.nets.s2unet import S2UNet, S2UNetConfig
    from model_core.train import completion
    from model_core.train.completion import TrainConfig, step_losses

    calls = []  # (expanded points, GT region) of each step's fine term
    monkeypatch.setattr(completion, "chamfer_halves", lambda a, b: calls.append((a, b)) or chamfer_halves(a, b))
    torch.manual_seed(0)
    net = S2UNet(S2UNetConfig(num_coarse=32, up_ratio=4, latent=64, channels=8, knn=4))
    inputs, gt = torch.randn(2, 40, 3) * 0.2, torch.randn(2, 256, 3) * 0.2
    terms = {}
    for w in (1.0, 3.0):
        torch.manual_seed(0)
        terms[w] = step_losses(net, net, inputs, gt, TrainConfig(gt_points=64, coarse_subset=8, completeness=w),
                               0.5, 1.0, np.random.default_rng(0))
    plain, weighted = terms[1.0], terms[3.0]
    for k in ("emd_coarse", "cd_fine", "repulsion"):
        assert torch.equal(plain[k], weighted[k]), k
    fine, region = calls[-1]  # the same points both times (same seeds): the halves, computed here on their own
    assert torch.equal(fine, calls[0][0]) and torch.equal(region, calls[0][1])
    assert fine.shape == (2, 8 * 4, 3) and region.shape[1] > 0
    accuracy = torch.cdist(fine, region).min(2).values.mean()  # output -> GT
    completeness = torch.cdist(region, fine).min(2).values.mean()  # GT -> output
    assert not torch.isclose(accuracy, completeness)  # so that weighting the wrong half would show
    emd = plain["emd_coarse"]
    torch.testing.assert_close(plain["cd_fine"], (accuracy + completeness) / 2)
    torch.testing.assert_close(plain["loss"], emd + 0.5 * (accuracy + completeness) / 2)
    torch.testing.assert_close(weighted["loss"], emd + 0.5 * (accuracy + 3 * completeness) / 4)
    # and chamfer is the halves' mean
    x, y = torch.randn(2, 50, 3), torch.randn(2, 70, 3)
    ab, ba = chamfer_halves(x, y)
    torch.testing.assert_close(chamfer(x, y), (ab + ba) / 2)
    torch.testing.assert_close(ab, torch.cdist(x, y).min(2).values.mean(1))
    with pytest.raises(ValueError, match="completeness"):
        TrainConfig(completeness=0)
