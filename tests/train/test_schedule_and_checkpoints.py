"""The completion trainer's learning-rate schedule and gamma ramp do what docs/completion.md says; a checkpoint write
that fails part way leaves the previous checkpoint; a warm start from a shipped model of another network is refused
with a one-line error."""

from __future__ import annotations

import pytest
import torch

from model_core.train import run
from model_core.train.completion import TrainConfig, gamma_at, lr_at


def test_lr_decays_by_lr_decay_every_decay_every_steps_down_to_lr_min():
    """Stage 2 of docs/completion.md: 3e-4 x0.7 every 640 steps is 5.0e-5 at step 3200 and 1.7e-5 at its last
    step (5199); the rate is constant between decays and never goes below lr_min."""
    cfg = TrainConfig(lr=3e-4, lr_decay=0.7, decay_every=640)
    assert lr_at(0, cfg) == pytest.approx(3e-4)
    assert lr_at(639, cfg) == pytest.approx(3e-4)
    assert lr_at(640, cfg) == pytest.approx(3e-4 * 0.7)
    assert f"{lr_at(3200, cfg):.2g}" == "5e-05" and f"{lr_at(5199, cfg):.2g}" == "1.7e-05"
    floor = TrainConfig(lr=1e-4, lr_decay=0.5, decay_every=10, lr_min=2e-5)
    assert [lr_at(s, floor) for s in (0, 10, 20, 30, 1000)] == pytest.approx([1e-4, 5e-5, 2.5e-5, 2e-5, 2e-5])


def test_gamma_follows_the_ramp_from_each_step_on():
    """The default ramp: gamma 0.1 from step 0, 0.5 from step 300, 1.0 from step 800 (PCN's alpha)."""
    ramp = TrainConfig().gamma_ramp
    assert [gamma_at(s, ramp) for s in (0, 299, 300, 799, 800, 10_000)] == [0.1, 0.1, 0.5, 0.5, 1.0, 1.0]


@pytest.mark.parametrize(("changes", "match"), [
    ({"gamma_ramp": ((800, 1.0), (0, 0.1), (300, 0.5))}, r"gamma_ramp: expected steps in increasing order"),
    ({"gamma_ramp": ((0, 0.1), (300, 0.5), (300, 1.0))}, r"gamma_ramp: expected steps in increasing order"),
    ({"lr": 1e-6, "lr_min": 1e-5}, r"lr_min: expected a number <= lr = 1e-06"),
])
def test_a_schedule_that_would_not_do_what_it_says_is_refused(changes, match):
    """An unordered ramp would be read as a different one (gamma_at takes the last entry whose step is reached);
    a floor above the starting rate would raise the rate instead of bounding its decay."""
    with pytest.raises(ValueError, match=match):
        TrainConfig(**changes)


def test_a_checkpoint_write_that_fails_part_way_leaves_the_previous_checkpoint(tmp_path, monkeypatch):
    path = tmp_path / "last.pt"
    run.save_atomic(path, {"step": 1})
    real = torch.save

    def full_disk(obj, f, *args, **kwargs):
        real(obj, f, *args, **kwargs)
        with open(f, "r+b") as fh:  # what a full disk or a kill leaves: a truncated file
            fh.truncate(20)
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(run.torch, "save", full_disk)
    with pytest.raises(OSError, match="No space"):
        run.save_atomic(path, {"step": 2})
    monkeypatch.undo()
    assert torch.load(path, weights_only=True) == {"step": 1}


def test_a_warm_start_from_a_shipped_model_of_another_network_is_refused(tmp_path):
    pytest.importorskip("onnxruntime")
    from export.completion import export_onnx, manifest_entry, update_manifest
    from model_core.train.completion import build_model, warm_start

    pcn = build_model("pcn", {"num_coarse": 16, "latent": 32, "grid_size": 2}).eval()
    path = export_onnx(pcn, tmp_path / "pcn.onnx")
    update_manifest(tmp_path, "pcn", manifest_entry("pcn", pcn, path, {}, "1", None, {}))
    s2u = build_model("s2unet", {"num_coarse": 16, "up_ratio": 4, "latent": 32, "channels": 8, "knn": 4})
    with pytest.raises(ValueError, match=r"init_from: .*pcn.onnx is a 'pcn' model; expected a 's2unet' one"):
        warm_start(path, s2u)
    for text in ("{not json", '{"models": []}'):
        (tmp_path / "manifest.json").write_text(text)
        with pytest.raises(ValueError, match=r"init_from: .*manifest.json"):
            warm_start(path, s2u)


def test_a_run_folder_with_a_truncated_or_foreign_checkpoint_is_a_one_line_error(tmp_path):
    """What a resumed run finds in last.pt is checked before anything else: a truncated file or a checkpoint of
    another trainer is a ValueError naming the folder, never a traceback from inside torch."""
    from model_core.train.checks import check_resume

    out = tmp_path / "run"
    out.mkdir()
    torch.save({"model": {}, "optimizer": {}, "step": 3, "model_config": {"arch": "pcn"}}, out / "last.pt")
    data = (out / "last.pt").read_bytes()
    for cut in (0, 30, len(data) // 2):
        (out / "last.pt").write_bytes(data[:cut])
        with pytest.raises(ValueError, match=r"out: .*last.pt is not a readable torch checkpoint"):
            check_resume(out, {"arch": "pcn"})
    torch.save({"model": {}, "optimizer": {}, "step": 3, "model_config": {"arch": "votenet"}}, out / "last.pt")
    with pytest.raises(ValueError, match=r"out: .* holds a 'votenet' run; expected a new folder or a 'pcn' run"):
        check_resume(out, {"arch": "pcn"})


def test_a_checkpoint_damaged_after_saving_is_refused(tmp_path):
    """torch reads a checkpoint whose tensor bytes were flipped without a word; the sha256 beside it does not."""
    from model_core.train import checks

    path = tmp_path / "last.pt"
    weights = torch.arange(4096, dtype=torch.float32)
    run.save_atomic(path, {"model": {"w": weights}, "step": 3})
    assert checks.digest_path(path).read_text().strip() == __import__("hashlib").sha256(path.read_bytes()).hexdigest()
    assert torch.equal(checks.load_torch(path, "init_from", "a checkpoint")["model"]["w"], weights)
    data = bytearray(path.read_bytes())
    at = data.find(weights.numpy().tobytes()[4000:4016])  # inside the tensor's bytes, not the zip's structure
    assert at > 0
    data[at] ^= 0x40
    path.write_bytes(bytes(data))
    assert not torch.equal(torch.load(path, weights_only=True)["model"]["w"], weights)  # torch alone: no error
    with pytest.raises(ValueError, match=r"init_from: .*last.pt does not match its checksum in last.pt.sha256"):
        checks.load_torch(path, "init_from", "a checkpoint")
    model = torch.nn.Linear(2, 2)
    with pytest.raises(ValueError, match="out: .*does not match its checksum"):
        run.resume(path, model, torch.optim.Adam(model.parameters()), torch.device("cpu"))
    checks.digest_path(path).unlink()  # a checkpoint without its .sha256 (older, or copied alone) loads as before
    assert checks.load_torch(path, "init_from", "a checkpoint")["step"] == 3
