"""Every shipped training config parses and builds its dataclasses (a broken file would break a documented command)."""

from __future__ import annotations

import pytest

from model_core.nets.pcn import PCNConfig
from model_core.nets.s2unet import S2UNetConfig
from model_core.nets.shape_prior import ShapePriorConfig
from model_core.nets.votenet import VoteNetConfig
from model_core.train import completion, scene
from tests.conftest import ROOT

CONFIGS = sorted((ROOT / "configs").glob("*.toml"))


def _kind(path):
    """(loader arguments, the [train] and [model] dataclasses the file must give) by the file's name."""
    name = path.stem
    if name.startswith("completion_"):
        arch = "pcn" if "_pcn" in name else "s2unet"
        return arch, completion.TrainConfig, PCNConfig if arch == "pcn" else S2UNetConfig
    if name.startswith("scene_detector"):
        return None, scene.DetectorTrainConfig, VoteNetConfig
    if name.startswith("shape_prior"):
        return None, scene.ShapePriorTrainConfig, ShapePriorConfig
    if name.startswith("scene_weak"):
        return None, scene.WeakTrainConfig, type(None)
    raise AssertionError(f"{path.name}: no loader for this config; add it here")


def _load(path):
    arch, train_type, model_type = _kind(path)
    if arch is not None:
        return completion.load_config(path, arch)
    return scene.load_config(path, train_type, None if model_type is type(None) else model_type)


def test_configs_exist():
    assert len(CONFIGS) >= 8


@pytest.mark.parametrize("path", CONFIGS, ids=[p.name for p in CONFIGS])
def test_config_parses(path):
    arch, train_type, model_type = _kind(path)
    train_cfg, model_cfg = _load(path)
    assert type(train_cfg) is train_type and type(model_cfg) is model_type
    assert train_cfg.steps > 0
    if arch is not None:  # the network the file describes can be built (widths, ratios and branches agree)
        net = completion.build_model(arch, model_cfg)
        assert sum(p.numel() for p in net.parameters()) > 0
