"""`python -m bench.completion_width`: what a wider S2U-Net expansion would cost at serving time.

S2U-Net is built at expansion widths C = 64 (shipped), 96 and 128 with the stage-3 layout otherwise (refinement
branch of 512, random weights: the cost of a graph does not depend on its weights), and PCN for reference; each is
exported to ONNX in a temporary folder and timed in ONNX Runtime on one 2048-point input, the models interleaved run
by run so that a drift in the machine's load hits them alike. Prints the median per model (ms).

`--fold-head W [W ...]` times the shipped stage-4 layout (C = 64, refinement and head context of 512) grown by a
folding head of each width W instead (0 = the shipped network; docs/completion_experiments.md, stage 5), and
`--local-input W [W ...]` the same layout grown by the observed-points branch of each width W (stage 6).
"""

from __future__ import annotations

import argparse
import tempfile
import warnings
from pathlib import Path

import numpy as np

from bench._cli import at_least


def main(argv: list[str] | None = None) -> int:
    import onnxruntime as ort
    import torch

    from bench.model import time_interleaved
    from model_core.nets.pcn import PCN
    from model_core.nets.s2unet import S2UNet, S2UNetConfig

    p = argparse.ArgumentParser(prog="python -m bench.completion_width", description=__doc__.splitlines()[0])
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--runs", type=int, default=7)
    p.add_argument("--points", type=int, default=2048)
    grow = p.add_mutually_exclusive_group()
    grow.add_argument("--fold-head", type=int, nargs="+", default=None, metavar="W")
    grow.add_argument("--local-input", type=int, nargs="+", default=None, metavar="W")
    a = p.parse_args(argv)
    at_least(p, a, threads=1, runs=1, points=1, fold_head=0, local_input=0)
    torch.manual_seed(0)
    x = np.random.default_rng(0).normal(scale=[0.25, 0.1, 0.1], size=(1, a.points, 3)).astype(np.float32)
    if a.fold_head is not None:
        models = {f"S2U-Net, stage 4 + fold head {w}": S2UNet(S2UNetConfig(refine=512, head_context=512, fold_head=w))
                  for w in a.fold_head}
    elif a.local_input is not None:
        models = {f"S2U-Net, stage 4 + observed points {w}": S2UNet(S2UNetConfig(refine=512, head_context=512,
                                                                                local_input=w))
                  for w in a.local_input}
    else:
        models = {f"S2U-Net, C = {c}": S2UNet(S2UNetConfig(channels=c, refine=512)) for c in (64, 96, 128)}
    models["PCN"] = PCN()
    so = ort.SessionOptions()
    so.intra_op_num_threads = a.threads
    sessions = {}
    with tempfile.TemporaryDirectory() as tmp, warnings.catch_warnings():
        warnings.simplefilter("ignore")  # the TorchScript exporter's deprecation notice
        for i, (name, net) in enumerate(models.items()):
            path = Path(tmp) / f"m{i}.onnx"
            torch.onnx.export(net.eval(), (torch.from_numpy(x),), str(path), input_names=["points"],
                              dynamic_axes={"points": {1: "N"}}, opset_version=17, dynamo=False)
            sessions[name] = ort.InferenceSession(str(path), so, providers=["CPUExecutionProvider"])
        times = time_interleaved({name: lambda s=s: s.run(None, {"points": x}) for name, s in sessions.items()},
                                 a.runs, warmup=1)
    print(f"{a.points} input points, {a.threads} ONNX Runtime threads, median of {a.runs} runs\n")
    print("| model | parameters (M) | ms |\n|---|---|---|")
    for name, t in times.items():
        n = sum(q.numel() for q in models[name].parameters()) / 1e6
        print(f"| {name} | {n:.2f} | {np.median(t):.1f} |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
