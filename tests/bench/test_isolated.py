"""bench.isolated times each runtime in a process of its own: ONNX Runtime workers never import torch, every
worker answers every block, and a worker that cannot load its model stops the run with its reason."""

from __future__ import annotations

import pytest

from bench.clouds import partial_cloud
from bench.isolated import ROOT, ratios, time_isolated

MODELS = ROOT / "models"


def test_each_runtime_in_its_own_process():
    res = time_isolated(MODELS, partial_cloud(64, seed=1), threads=(1,), blocks=2, per_block=1, pause_s=0.0)
    assert set(res) == {"eager@1", "ort@1", "ort_int8@1"}
    assert res["eager@1"]["torch_imported"] and res["eager@1"]["max_abs_diff"] <= 1e-4
    assert not res["ort@1"]["torch_imported"] and not res["ort_int8@1"]["torch_imported"]
    for v in res.values():
        assert v["n"] == 2 and len(v["block_p50"]) == 2 and v["p50"] > 0
    r = ratios(res, (1,))
    assert set(r) == {"eager/ort@1", "eager/ort_int8@1"}
    assert r["eager/ort@1"] == pytest.approx(res["eager@1"]["p50"] / res["ort@1"]["p50"])


def test_a_worker_that_cannot_load_reports_why():
    with pytest.raises(RuntimeError, match="not_a_model"):
        time_isolated(MODELS, partial_cloud(8), threads=(1,), blocks=1, per_block=1, pause_s=0.0,
                      name="not_a_model", runtimes=("ort",))


@pytest.mark.parametrize("blocks, per_block", [(0, 1), (1, 0)])
def test_bad_block_counts(blocks, per_block):
    with pytest.raises(ValueError, match="blocks, per_block"):
        time_isolated(MODELS, partial_cloud(8), threads=(1,), blocks=blocks, per_block=per_block)
