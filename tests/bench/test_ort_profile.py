"""bench.ort_profile reads ONNX Runtime's profile of a completion graph: every node is counted, per op type."""

from __future__ import annotations

import torch

from bench.ort_profile import profile
from export.completion import export_onnx
from model_core.nets.s2unet import S2UNet, S2UNetConfig


def test_profile_counts_the_graphs_ops(tmp_path):
    torch.manual_seed(0)
    path = export_onnx(S2UNet(S2UNetConfig(num_coarse=32, up_ratio=18, latent=64, channels=16, knn=4)).eval(),
                       tmp_path / "s.onnx")
    by_op, by_node = profile(str(path), threads=1, runs=2, points=100)
    assert "Conv" in by_op and all(ms >= 0 for ms in by_op.values())
    assert abs(sum(by_op.values()) - sum(by_node.values())) < 1e-6
