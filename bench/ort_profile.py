"""`python -m bench.ort_profile MODEL.onnx [--threads 1 2]`: where ONNX Runtime spends a completion graph's time.

Runs the graph on one Gaussian 2048-point cloud (as `python -m bench.layout`) with ONNX Runtime's profiler on, per
thread count, and prints the mean kernel time per run (the session's first, cold run left out) by op type and for
the slowest nodes. The profiler adds its own overhead; compare shares and thread counts, not the totals with timed
runs.
"""

from __future__ import annotations

import argparse
import collections
import json
import tempfile

import numpy as np

from bench._cli import at_least


def kernel_ms(events: list[dict], skip: int = 1) -> tuple[dict[str, float], dict[str, float]]:
    """(mean ms per run by op type, by node) of an ONNX Runtime profile's kernel events, leaving out the kernels of
    its first `skip` runs (`model_run` events; a session's first run is cold: arena growth, weight pre-packing)."""
    model_runs = sorted((e for e in events if e.get("cat") == "Session" and e.get("name") == "model_run"),
                        key=lambda e: e["ts"])
    if len(model_runs) <= skip:
        raise ValueError(f"events: expected more than {skip} model_run events, got {len(model_runs)}")
    start = model_runs[skip]["ts"]  # kernels of the runs before this one are left out
    runs = len(model_runs) - skip
    by_op: collections.Counter = collections.Counter()
    by_node: collections.Counter = collections.Counter()
    for e in events:
        if e.get("cat") == "Node" and e["name"].endswith("_kernel_time") and e["ts"] >= start:
            by_op[e["args"]["op_name"]] += e["dur"] / runs / 1e3
            by_node[e["name"].removesuffix("_kernel_time")] += e["dur"] / runs / 1e3
    return dict(by_op.most_common()), dict(by_node.most_common())


def profile(path: str, threads: int, runs: int, points: int = 2048) -> tuple[dict[str, float], dict[str, float]]:
    """(mean ms per run by op type, by node) of `runs` runs of the graph at `path`, after one untimed run of the same
    session (it is profiled too, and left out: `kernel_ms`)."""
    import onnxruntime as ort

    if runs < 1:
        raise ValueError(f"runs: expected >= 1, got {runs}")
    x = (np.random.default_rng(0).normal(size=(1, points, 3)) * [0.25, 0.1, 0.1]).astype(np.float32)
    with tempfile.TemporaryDirectory() as tmp:
        opts = ort.SessionOptions()
        opts.intra_op_num_threads = threads
        opts.enable_profiling = True
        opts.profile_file_prefix = f"{tmp}/profile"
        session = ort.InferenceSession(path, opts, providers=["CPUExecutionProvider"])
        for _ in range(1 + runs):
            session.run(None, {"points": x})
        with open(session.end_profiling()) as f:
            events = json.load(f)
    return kernel_ms(events, skip=1)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m bench.ort_profile", description=__doc__.splitlines()[0])
    p.add_argument("model")
    p.add_argument("--threads", type=int, nargs="+", default=[1, 2])
    p.add_argument("--runs", type=int, default=13)
    p.add_argument("--top", type=int, default=10)
    a = p.parse_args(argv)
    at_least(p, a, threads=1, runs=1, top=1)
    for threads in a.threads:
        by_op, by_node = profile(a.model, threads, a.runs)
        total = sum(by_op.values())
        print(f"\n{a.model}, {threads} thread(s): {total:.1f} ms of kernel time per run")
        for op, ms in list(by_op.items())[: a.top]:
            print(f"  {op:28s} {100 * ms / total:5.1f}%  {ms:6.2f} ms")
        print("  slowest nodes:")
        for node, ms in list(by_node.items())[: a.top]:
            print(f"    {node[:60]:60s} {ms:6.2f} ms")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
