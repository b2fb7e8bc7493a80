"""bench.layout's channels-last formulation computes what the S2U-Net module computes, in eager and in ONNX."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from bench.layout import ChannelsLast
from model_core.nets.s2unet import S2UNet, S2UNetConfig

SMALL = dict(num_coarse=32, up_ratio=18, latent=64, channels=16, knn=4)


@pytest.mark.parametrize("branches", [{}, {"refine": 32}, {"refine": 32, "head_context": 24}],
                         ids=["paper", "refine", "refine+context"])
@pytest.mark.parametrize("n", [1, 37])
def test_channels_last_equals_the_module(branches, n):
    torch.manual_seed(0)
    net = S2UNet(S2UNetConfig(**SMALL, **branches)).eval()
    for p in net.parameters():  # the zero-initialised layers and gammas too, so every path carries a signal
        torch.nn.init.normal_(p, std=0.1)
    x = torch.randn(1, n, 3)
    with torch.no_grad():
        for a, b in zip(net(x), ChannelsLast(net)(x), strict=True):
            torch.testing.assert_close(b, a, atol=1e-5, rtol=0)


def test_channels_last_exports_and_agrees_in_onnx_runtime(tmp_path):
    import onnxruntime as ort

    from export.completion import export_onnx

    torch.manual_seed(0)
    net = S2UNet(S2UNetConfig(**SMALL, refine=32, head_context=24)).eval()
    path = export_onnx(ChannelsLast(net).eval(), tmp_path / "cl.onnx")
    x = np.random.default_rng(0).normal(size=(1, 50, 3)).astype(np.float32)
    dense = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"]).run(["dense"], {"points": x})[0]
    with torch.no_grad():
        np.testing.assert_allclose(dense, net(torch.from_numpy(x))[1].numpy(), atol=1e-5, rtol=0)


def test_channels_last_refuses_a_branch_it_does_not_write_out():
    with pytest.raises(ValueError, match="fold_head"):
        ChannelsLast(S2UNet(S2UNetConfig(**SMALL, fold_head=8)))
