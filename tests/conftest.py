"""Shared fixtures: where the real evaluation data lives (skipped when absent), small exported models."""

from __future__ import annotations

import os
from pathlib import Path

import pytest
from hypothesis import settings

# Property tests draw the same examples on every run ("ci", the default), so a CI failure is always reproducible
# and never a new random draw; HYPOTHESIS_PROFILE=explore draws new ones each run, to look for failures.
settings.register_profile("ci", derandomize=True, deadline=None)
settings.register_profile("explore", derandomize=False, deadline=None)
settings.load_profile(os.environ.get("HYPOTHESIS_PROFILE", "ci"))

ROOT = Path(__file__).resolve().parents[1]
REAL_DATA = Path(os.environ.get("PCS_REAL_DATA", ROOT.parent / "shared" / "real-data"))


@pytest.fixture(scope="session")
def real_data() -> Path:
    if not REAL_DATA.exists():
        pytest.skip(f"real data not found at {REAL_DATA}")
    return REAL_DATA


@pytest.fixture(scope="session")
def tiny_models_dir(tmp_path_factory) -> Path:
    """A models folder with small randomly initialised S2U-Net and PCN exports (real export path, fast)."""
    import torch

    from export.completion import export_onnx, manifest_entry, parity, update_manifest
    from model_core.nets.pcn import PCN, PCNConfig
    from model_core.nets.s2unet import S2UNet, S2UNetConfig

    out = tmp_path_factory.mktemp("models")
    torch.manual_seed(0)
    nets = {
        "s2unet": S2UNet(S2UNetConfig(num_coarse=64, up_ratio=16, latent=128, channels=16)),
        "pcn": PCN(PCNConfig(num_coarse=64, grid_size=4, latent=128, fold_width=32)),
    }
    for name, net in nets.items():
        path = export_onnx(net.eval(), out / f"{name}.onnx")
        diffs = parity(net, path, sizes=(1, 37))
        update_manifest(out, name, manifest_entry(name, net, path, {"step": 0}, "test", None, diffs))
    return out


@pytest.fixture
def full_disk(monkeypatch):
    """Every file opened through ``os.fdopen`` (``model_core.cli.write_atomic``'s temporary files) takes half of
    what is written to it, then raises ENOSPC, as a full disk does; ``full_disk.undo()`` ends it."""
    import os

    real_fdopen = os.fdopen

    class HalfWritten:
        def __init__(self, f):
            self.f = f

        def __enter__(self):
            return self

        def __exit__(self, *exc):
            self.f.close()

        def write(self, text):
            self.f.write(text[: len(text) // 2])
            raise OSError(28, "No space left on device")

    monkeypatch.setattr(os, "fdopen", lambda fd, *args, **kwargs: HalfWritten(real_fdopen(fd, *args, **kwargs)))
    return monkeypatch
