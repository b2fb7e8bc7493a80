"""ONNX Runtime and PyTorch agree on the exported completion networks for 1, 37, 2048 and 10000 input points."""

from __future__ import annotations

import json

import pytest
import torch

from export.completion import PARITY_SIZES, export_onnx, parity
from model_core.nets.pcn import PCN, PCNConfig
from model_core.nets.s2unet import S2UNet, S2UNetConfig

_S2U = dict(num_coarse=128, up_ratio=18, latent=256, channels=32)
_BRANCHES = dict(refine=64, head_context=48)


@pytest.mark.parametrize(
    "arch, config",
    [
        ("s2unet", _S2U),
        ("s2unet", _S2U | {"refine": 64}),
        ("s2unet", _S2U | _BRANCHES),
        ("s2unet", _S2U | _BRANCHES | {"fold_head": 40}),
        ("s2unet", _S2U | _BRANCHES | {"local_input": 32, "thickness": 0.02}),
        ("s2unet", _S2U | _BRANCHES | {"neighbours": 4}),
        ("pcn", dict(num_coarse=128, latent=256, fold_width=64)),
    ],
    ids=["s2unet", "s2unet-refine", "s2unet-refine-context", "s2unet-fold", "s2unet-local-thickness",
         "s2unet-neighbours", "pcn"],
)
def test_onnx_matches_pytorch(arch, config, tmp_path):
    # built here under a fixed seed, not at collection: the weights (and so any near-tie in a kNN's ordering)
    # must not depend on which other tests were collected first
    torch.manual_seed(0)
    net = S2UNet(S2UNetConfig(**config)) if arch == "s2unet" else PCN(PCNConfig(**config))
    if getattr(net, "refine", None) is not None:  # a trained branch, not its all-zero start
        torch.nn.init.normal_(net.refine.out.weight, std=0.05)
    if getattr(net, "context", None) is not None:
        torch.nn.init.normal_(net.context.out.weight, std=0.05)
    if getattr(net, "fold", None) is not None:
        torch.nn.init.normal_(net.fold.out.weight, std=0.05)
    if getattr(net, "local", None) is not None:
        for layer in (net.local.to_feat, net.local.to_head):
            torch.nn.init.normal_(layer.weight, std=0.05)
    if getattr(net, "thick", None) is not None:
        torch.nn.init.normal_(net.thick.scale.weight, std=0.5)
    if getattr(net, "neighbours", None) is not None:
        torch.nn.init.normal_(net.neighbours.out.weight, std=0.05)
    path = export_onnx(net.eval(), tmp_path / "m.onnx")
    diffs = parity(net, path, PARITY_SIZES)
    assert set(diffs) == set(PARITY_SIZES)
    assert max(diffs.values()) <= 1e-4, diffs


@pytest.mark.parametrize("arch, config", [
    ("s2unet", _S2U | _BRANCHES | {"fold_head": 40, "local_input": 32, "thickness": 0.02, "neighbours": 3}),
    ("pcn", dict(num_coarse=128, latent=256, fold_width=64)),
], ids=["s2unet", "pcn"])
def test_parameters_come_back_from_the_onnx_file(arch, config, tmp_path):
    """Every parameter is stored under its state_dict name, unchanged: the module rebuilt from the file alone
    (what `python -m bench` does without the training checkpoint) has the same weights."""
    from model_core.nets.onnx_weights import state_dict_from_onnx

    torch.manual_seed(1)
    net = S2UNet(S2UNetConfig(**config)) if arch == "s2unet" else PCN(PCNConfig(**config))
    for p in net.parameters():  # no zero-initialised branch: every weight distinct
        torch.nn.init.normal_(p, std=0.05)
    path = export_onnx(net.eval(), tmp_path / "m.onnx")
    back = state_dict_from_onnx(path, net.state_dict())
    assert set(back) == set(net.state_dict())
    for k, t in net.state_dict().items():
        assert torch.equal(torch.from_numpy(back[k].copy()), t), k


def test_shipped_models_match_their_manifest():
    """Every shipped model's file exists and its sha256 matches models/manifest.json."""
    from model_core.pipelines.manifest import read_manifest, sha256_file
    from tests.conftest import ROOT

    models = ROOT / "models"
    manifest = read_manifest(models)
    for name, entry in manifest["models"].items():
        path = models / entry["file"]
        assert path.exists(), name
        assert sha256_file(path) == entry["sha256"], name
        # what the export recorded (the completion models' parity and the int8 one's are also measured below;
        # the scene models' in tests/export/test_export_scene.py, on models exported there)
        if "quantized_from" in entry:  # int8: close to its fp32 source on car partials (export/quantize.py)
            cars = [d for k, d in entry["parity_vs_fp32"].items() if k.startswith("validation partial")]
            assert cars and max(d["mean_abs"] for d in cars) <= 2e-3, name
        elif entry.get("task") != "completion":
            assert max(entry["parity_max_abs_diff"].values()) <= 1e-4, name
    assert json.loads((models / "manifest.json").read_text())["models"]


def test_shipped_int8_model_stays_close_to_its_fp32_source():
    """Measured, not read from the manifest: on car-sized partial clouds (bench/clouds.py) the shipped int8 graph's
    dense output is within 2e-3 on average (canonical units; ~4-7e-4 seen) and 1e-2 at worst of its fp32 source's."""
    import numpy as np
    import onnxruntime as ort

    from bench.clouds import partial_cloud
    from model_core.pipelines.manifest import read_manifest
    from tests.conftest import ROOT

    entries = {k: e for k, e in read_manifest(ROOT / "models")["models"].items() if "quantized_from" in e}
    assert entries, "no int8 model shipped"
    for entry in entries.values():
        pair = [ort.InferenceSession(str(ROOT / "models" / f), providers=["CPUExecutionProvider"])
                for f in (entry["quantized_from"]["file"], entry["file"])]
        for n in (37, 2048):
            x = partial_cloud(n, seed=n)[None].astype(np.float32)
            fp32, int8 = (sess.run(["dense"], {"points": x})[0] for sess in pair)
            diff = np.abs(int8 - fp32)
            assert diff.mean() <= 2e-3 and diff.max() <= 1e-2, (n, float(diff.mean()), float(diff.max()))


@pytest.mark.parametrize("name", ["s2unet", "pcn"])
def test_shipped_completion_model_matches_torch_rebuilt_from_it(name):
    """The shipped file itself: ONNX Runtime on it and the torch module rebuilt from its initializers alone (as
    bench/model.py `torch_module` does without a checkpoint) agree to 1e-4 at 1, 37 and 2048 input points."""
    from model_core.nets.onnx_weights import state_dict_from_onnx
    from model_core.pipelines.manifest import read_manifest
    from model_core.train.completion import build_model
    from tests.conftest import ROOT

    entry = read_manifest(ROOT / "models")["models"][name]
    assert entry["task"] == "completion" and "quantized_from" not in entry
    path = ROOT / "models" / entry["file"]
    net = build_model(entry["arch"], entry["config"])
    weights = state_dict_from_onnx(path, net.state_dict())
    assert set(weights) == set(net.state_dict())
    net.load_state_dict({k: torch.from_numpy(v.copy()) for k, v in weights.items()})
    diffs = parity(net.eval(), path, (1, 37, 2048))
    assert set(diffs) == {1, 37, 2048}
    assert max(diffs.values()) <= 1e-4, diffs
