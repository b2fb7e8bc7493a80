"""bench.ort_profile reads ONNX Runtime's profile of a completion graph: every node of the graph ONNX Runtime runs
is counted once, under its own op type."""

from __future__ import annotations

import onnx
import onnxruntime as ort
import pytest
import torch

from bench.ort_profile import profile
from export.completion import export_onnx
from model_core.nets.s2unet import S2UNet, S2UNetConfig


def test_profile_counts_the_graphs_ops(tmp_path):
    torch.manual_seed(0)
    path = export_onnx(S2UNet(S2UNetConfig(num_coarse=32, up_ratio=18, latent=64, channels=16, knn=4)).eval(),
                       tmp_path / "s.onnx")
    by_op, by_node = profile(str(path), threads=1, runs=2, points=100)
    # the graph ONNX Runtime runs after its optimisations, written out by the same session options
    opts = ort.SessionOptions()
    opts.intra_op_num_threads = 1
    opts.optimized_model_filepath = str(tmp_path / "optimized.onnx")
    ort.InferenceSession(str(path), opts, providers=["CPUExecutionProvider"])
    nodes = onnx.load(str(tmp_path / "optimized.onnx")).graph.node
    assert set(by_node) <= {n.name for n in nodes}, "a profiled node that is not in the graph"
    assert len(by_node) >= 0.9 * len(nodes)  # nearly every node runs a kernel (a few are folded into others)
    assert set(by_op) <= {n.op_type for n in nodes} and {"Conv", "MatMul"} <= set(by_op)
    # each node's time is counted under its own op type: an op's total is the sum over that op's nodes
    op_of = {n.name: n.op_type for n in nodes}
    summed: dict[str, float] = {}
    for name, ms in by_node.items():
        summed[op_of[name]] = summed.get(op_of[name], 0.0) + ms
    assert set(summed) == set(by_op)
    for op, ms in by_op.items():
        assert ms == pytest.approx(summed[op], rel=1e-9, abs=1e-12), op
    assert sum(by_op.values()) > 0  # kernels took time: the profile's events were read
