"""`python -m bench.isolated [--threads 1 2] [--blocks 6] [--per-block 5]`: ONNX Runtime against PyTorch eager with
each runtime in a process of its own.

`bench.model.ort_vs_eager` times the runtimes in turn inside one process. With more than one thread that measures
the neighbours too: after a call, a runtime's worker threads keep spinning for a while (torch's OpenMP pool,
ONNX Runtime's intra-op pool) and, on a 2-core machine, take a core from the next call of the other runtime. Here
every (runtime, threads) pair lives in its own worker process (started with `spawn`, so an ONNX Runtime worker never
imports torch; each worker reports whether it did). The parent asks the workers for blocks of timed calls in
rotation, with a pause between blocks so that the previous worker's threads are parked; only one worker runs at a
time, and a drift in the machine's load is shared by all of them because their blocks alternate.

The input is `bench.clouds.partial_cloud(2048, seed=2048)`, the same as `python -m bench`'s model-only part; the
eager module's weights are checked against the ONNX graph (bench.model.torch_module) before anything is timed.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import multiprocessing as mp
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

from bench._cli import at_least

ROOT = Path(__file__).resolve().parents[1]
RUNTIMES = ("eager", "ort", "ort_int8")


def _worker(conn, runtime: str, models_dir: str, threads: int, points: np.ndarray, name: str) -> None:
    """Load one runtime, answer `k` (a block size) with k wall times in ms, stop on None."""
    try:
        from bench.model import _ort_session

        entries = json.loads((Path(models_dir) / "manifest.json").read_text())["models"]
        x = points[None].astype(np.float32)
        if runtime == "eager":
            import torch

            from bench.model import torch_module

            torch.set_num_threads(threads)
            path = Path(models_dir) / entries[name]["file"]
            ref = _ort_session(path, 1)  # parity check only; one thread, so it owns no worker threads
            net, source, diff = torch_module(entries[name], path, ref, x, ROOT)
            del ref
            tx = torch.from_numpy(x)

            def call() -> None:
                with torch.inference_mode():
                    net(tx)

            info: dict[str, Any] = {"weights": source, "max_abs_diff": diff, "torch_threads": torch.get_num_threads()}
        else:
            key = name if runtime == "ort" else f"{name}_int8"
            if key not in entries:
                raise ValueError(f"model {key!r} is not in {models_dir}/manifest.json")
            session = _ort_session(Path(models_dir) / entries[key]["file"], threads)

            def call() -> None:
                session.run(["coarse", "dense"], {"points": x})

            info = {"file": entries[key]["file"]}
        for _ in range(2):  # warm-up
            call()
        conn.send(("ready", {**info, "torch_imported": "torch" in sys.modules}))
        while (k := conn.recv()) is not None:
            out = []
            for _ in range(k):
                t0 = time.perf_counter()
                call()
                out.append((time.perf_counter() - t0) * 1e3)
            conn.send(("times", out))
    except Exception as e:  # reported to the parent, which raises it
        conn.send(("error", f"{runtime}: {type(e).__name__}: {e}"))


def time_isolated(models_dir: Path, points: np.ndarray, threads: tuple[int, ...], blocks: int, per_block: int,
                  pause_s: float = 0.3, name: str = "s2unet", runtimes: tuple[str, ...] = RUNTIMES) -> dict:
    """{'<runtime>@<threads>': {times, info}} from one worker process per pair, blocks of `per_block` calls in
    rotation (block b starts at the b-th pair), `pause_s` of idle machine before each block."""
    if blocks < 1 or per_block < 1:
        raise ValueError(f"blocks, per_block: expected >= 1, got {blocks}, {per_block}")
    ctx = mp.get_context("spawn")
    workers: dict[str, tuple[Any, Any]] = {}
    try:
        for t in threads:
            for r in runtimes:
                parent, child = ctx.Pipe()
                proc = ctx.Process(target=_worker, args=(child, r, str(models_dir), t, points, name), daemon=True)
                proc.start()
                workers[f"{r}@{t}"] = (parent, proc)
        info = {}
        for key, (conn, _) in workers.items():  # started together, waited for one by one (nothing timed yet)
            kind, payload = conn.recv()
            if kind == "error":
                raise RuntimeError(payload)
            info[key] = payload
        keys = list(workers)
        times: dict[str, list[float]] = {k: [] for k in keys}
        block_medians: dict[str, list[float]] = {k: [] for k in keys}
        for b in range(blocks):
            for key in keys[b % len(keys):] + keys[:b % len(keys)]:
                time.sleep(pause_s)
                conn = workers[key][0]
                conn.send(per_block)
                kind, payload = conn.recv()
                if kind == "error":
                    raise RuntimeError(payload)
                times[key] += payload
                block_medians[key].append(float(np.median(payload)))
        return {k: {"p50": float(np.median(times[k])), "block_p50": block_medians[k], "n": len(times[k]),
                    **info[k]} for k in keys}
    finally:
        for conn, proc in workers.values():
            with contextlib.suppress(OSError):  # a worker that died already
                conn.send(None)
            proc.join(timeout=10)
            if proc.is_alive():
                proc.kill()


def ratios(res: dict, threads: tuple[int, ...]) -> dict[str, float]:
    """eager / ORT median ratios per thread count (fp32 and int8), from `time_isolated`'s result."""
    out = {}
    for t in threads:
        for r in ("ort", "ort_int8"):
            if f"{r}@{t}" in res:
                out[f"eager/{r}@{t}"] = res[f"eager@{t}"]["p50"] / res[f"{r}@{t}"]["p50"]
    return out


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m bench.isolated", description=__doc__.split("\n\n")[0])
    p.add_argument("--models", type=Path, default=ROOT / "models")
    p.add_argument("--threads", type=int, nargs="+", default=[1, 2])
    p.add_argument("--blocks", type=int, default=6, help="blocks per worker (default 6)")
    p.add_argument("--per-block", type=int, default=5, help="timed calls per block (default 5)")
    p.add_argument("--pause", type=float, default=0.3, help="idle seconds before each block (default 0.3)")
    p.add_argument("--points", type=int, default=2048)
    p.add_argument("--in-process", action="store_true",
                   help="afterwards, bench.model.ort_vs_eager in this process at the same thread counts, to compare")
    a = p.parse_args(argv)
    at_least(p, a, threads=1, blocks=1, per_block=1, pause=0, points=1)
    from bench.clouds import partial_cloud

    threads = tuple(a.threads)
    pts = partial_cloud(a.points, seed=a.points)
    t0 = time.strftime("%Y-%m-%d %H:%M:%S")
    shipped = json.loads((a.models / "manifest.json").read_text())["models"]
    runtimes = RUNTIMES if "s2unet_int8" in shipped else ("eager", "ort")
    res = time_isolated(a.models, pts, threads, a.blocks, a.per_block, a.pause, runtimes=runtimes)
    print(f"# {t0}, {a.points} points, {a.blocks} blocks x {a.per_block} calls per worker, pause {a.pause} s")
    for k, v in res.items():
        extra = {x: v[x] for x in ("torch_imported", "max_abs_diff") if x in v}
        print(f"{k:12s} p50 {v['p50']:7.1f} ms  blocks {[round(m, 1) for m in v['block_p50']]}  {extra}")
    for k, v in ratios(res, threads).items():
        print(f"{k:16s} {v:.2f}x")
    if a.in_process:
        from bench.model import ort_vs_eager

        for t in threads:
            r = ort_vs_eager(a.models, ROOT, pts, t, a.blocks * a.per_block)
            ort, eager = r["ort_ms"]["p50"], r["eager_ms"]["p50"]
            line = f"in one process, {t} thread(s): ORT {ort:.1f}, eager {eager:.1f} ms -> eager/ORT {eager / ort:.2f}x"
            if "ort_int8_ms" in r:  # the int8 model is shipped
                int8 = r["ort_int8_ms"]["p50"]
                line += f"; int8 {int8:.1f} ms -> eager/int8 {eager / int8:.2f}x"
            print(line)
    return 0


if __name__ == "__main__":
    sys.exit(main())
