"""Every shipped training config parses and builds its dataclasses (a broken file would break a documented command)."""

from __future__ import annotations

import pytest

from model_core.nets.shape_prior import ShapePriorConfig
from model_core.nets.votenet import VoteNetConfig
from model_core.train import completion, scene
from tests.conftest import ROOT

CONFIGS = sorted((ROOT / "configs").glob("*.toml"))


def _load(path):
    name = path.stem
    if name.startswith("completion_"):
        return completion.load_config(path, "pcn" if "_pcn" in name else "s2unet")
    if name.startswith("scene_detector"):
        return scene.load_config(path, scene.DetectorTrainConfig, VoteNetConfig)
    if name.startswith("shape_prior"):
        return scene.load_config(path, scene.ShapePriorTrainConfig, ShapePriorConfig)
    if name.startswith("scene_weak"):
        return scene.load_config(path, scene.WeakTrainConfig, None)
    raise AssertionError(f"{path.name}: no loader for this config; add it here")


def test_configs_exist():
    assert len(CONFIGS) >= 8


@pytest.mark.parametrize("path", CONFIGS, ids=[p.name for p in CONFIGS])
def test_config_parses(path):
    train_cfg, model_cfg = _load(path)
    assert train_cfg.steps > 0
