"""The int8 ceiling of this CPU: S2U-Net's largest layer alone in PyTorch eager, ONNX Runtime fp32 and int8.

    python -m bench.gemm [--points 2048] [--threads 1] [--runs 20]

The encoder's last layer (a 1x1 convolution 512 -> 1024 channels over every input point, then the max over points;
1.07 GMAC at 2048 points, about a third of the network's work) is pure GEMM. Its eager / int8 ratio is roughly
the most that int8 kernels can give on this CPU for the GEMM-bound part of the model: the whole network's ratio
(`python -m bench`, model alone) can only pass it where ONNX Runtime also saves on the non-GEMM work. Random weights
and inputs (GEMM time does not depend on the values); the int8 graph is quantised the way export/quantize.py
quantises the model (static QDQ, uint8 activations, int8 weights, min-max ranges), calibrated on the input itself.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
from pathlib import Path

from bench._cli import at_least
from bench.model import _ort_session, time_interleaved
from bench.report import machine_info
from bench.stats import summarize


def layer_times(points: int = 2048, threads: int = 1, runs: int = 20, seed: int = 0) -> dict:
    """Median times (ms) of the layer in the three runtimes, timed in turn, and the eager / runtime ratios."""
    import torch
    from onnxruntime.quantization import CalibrationMethod, QuantFormat, QuantType, quantize_static
    from torch import nn

    from export.quantize import _Reader

    if points < 1 or threads < 1 or runs < 1:
        raise ValueError(f"points, threads, runs: expected >= 1, got {points}, {threads}, {runs}")

    class Layer(nn.Module):
        def __init__(self) -> None:
            super().__init__()
            self.conv = nn.Conv1d(512, 1024, 1)

        def forward(self, x: torch.Tensor) -> torch.Tensor:  # (1, 512, N) -> (1, 1024)
            return self.conv(x).max(dim=2).values

    torch.manual_seed(seed)
    torch.set_num_threads(threads)
    net = Layer().eval()
    x = torch.relu(torch.randn(1, 512, points))
    xn = x.numpy()
    with tempfile.TemporaryDirectory() as tmp:
        fp32, int8 = Path(tmp) / "layer.onnx", Path(tmp) / "layer_int8.onnx"
        torch.onnx.export(net, (x,), str(fp32), input_names=["points"], output_names=["y"], opset_version=17,
                          dynamo=False)
        quantize_static(str(fp32), str(int8), _Reader([xn[0]]), quant_format=QuantFormat.QDQ,
                        activation_type=QuantType.QUInt8, weight_type=QuantType.QInt8,
                        calibrate_method=CalibrationMethod.MinMax)
        s32, s8 = _ort_session(fp32, threads), _ort_session(int8, threads)

    def eager() -> None:
        with torch.inference_mode():
            net(x)

    times = time_interleaved({"eager_ms": eager, "ort_fp32_ms": lambda: s32.run(None, {"points": xn}),
                              "ort_int8_ms": lambda: s8.run(None, {"points": xn})}, runs)
    med = {k: summarize(v)["p50"] for k, v in times.items()}
    return {"points": points, "threads": threads, "runs": runs, "gmac": 512 * 1024 * points / 1e9,
            **med,
            "eager_over_ort_fp32": med["eager_ms"] / med["ort_fp32_ms"],
            "eager_over_ort_int8": med["eager_ms"] / med["ort_int8_ms"],
            "int8_flags": machine_info().get("int8_flags")}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m bench.gemm", description=__doc__.splitlines()[0])
    p.add_argument("--points", type=int, default=2048)
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--runs", type=int, default=20)
    a = p.parse_args(sys.argv[1:] if argv is None else argv)
    at_least(p, a, points=1, threads=1, runs=1)
    print(json.dumps(layer_times(a.points, a.threads, a.runs), indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
