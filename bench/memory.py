"""`python -m bench.memory`: peak memory of one completion request, per model and input size.

Each cell runs in a fresh process: the pipeline loads the one model (ONNX Runtime with `--threads` threads, default
2, the machine's cores; the service's own default is 1) with no warm-up and the input cloud is built; then the
process's peak resident set (Linux VmHWM) is reset and one `CompletionPipeline.complete` call runs (input FPS cap,
ONNX Runtime, output FPS, fidelity), cold, so that everything the request needs is allocated within it; three more
calls of the same input are measured the same way (ONNX Runtime's arena grows once more in the second call, then
stays). Reported: the resident set before the first call (interpreter, libraries and the loaded model), the peak
during it, their difference (the request's own memory) and the highest peak of the later calls. Target (issue 3): at
most 1.5 GB for one request.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
from pathlib import Path

from bench._cli import at_least

SIZES = (1, 50, 2048, 4096, 200_000)
MODELS = ("s2unet", "s2unet_int8", "pcn")
TARGET_MB = 1536.0
ROOT = Path(__file__).resolve().parents[1]

_MEASURE = """
import json, sys
import numpy as np
from bench.clouds import partial_cloud
from model_core.pipelines.completion import CompletionPipeline

def status(key):
    return int(next(l for l in open("/proc/self/status") if l.startswith(key)).split()[1]) / 1024

models_dir, name, n, threads = sys.argv[1], sys.argv[2], int(sys.argv[3]), int(sys.argv[4])
pipe = CompletionPipeline(models_dir, threads=threads, names=(name,))
x = partial_cloud(n, seed=n).astype(np.float64)
before = status("VmRSS:")
peaks = []
for _ in range(4):
    with open("/proc/self/clear_refs", "w") as f:
        f.write("5")  # resets VmHWM to the current resident set
    result = pipe.complete(x, model=name, num_points=16384)
    peaks.append(status("VmHWM:"))
    assert len(result.points) == 16384
print(json.dumps({"rss_before_mb": before, "peak_mb": peaks[0], "later_peak_mb": max(peaks[1:])}))
"""


def measure(models_dir: Path, name: str, n: int, threads: int) -> dict:
    """One cell, in a fresh process (see the module docstring)."""
    out = subprocess.run([sys.executable, "-c", _MEASURE, str(models_dir), name, str(n), str(threads)],
                         capture_output=True, text=True, cwd=ROOT, timeout=600)
    if out.returncode:
        raise RuntimeError(f"{name} at {n} points failed: {out.stderr.strip()[-500:]}")
    row = json.loads(out.stdout.strip().splitlines()[-1])
    return {"model": name, "points": n, **row, "request_mb": row["peak_mb"] - row["rss_before_mb"]}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m bench.memory", description=__doc__.split("\n\n")[0])
    p.add_argument("--models-dir", default=str(ROOT / "models"))
    p.add_argument("--models", nargs="+", default=list(MODELS))
    p.add_argument("--sizes", type=int, nargs="+", default=list(SIZES))
    p.add_argument("--threads", type=int, default=2)
    a = p.parse_args(argv)
    at_least(p, a, sizes=1, threads=1)
    manifest = Path(a.models_dir) / "manifest.json"
    if not manifest.is_file():
        p.error(f"--models-dir: no manifest.json in {a.models_dir}")
    unknown = sorted(set(a.models) - set(json.loads(manifest.read_text())["models"]))
    if unknown:
        p.error(f"--models: {unknown} not in {manifest}")
    if not Path("/proc/self/clear_refs").exists():
        print("bench.memory needs Linux's /proc/self/clear_refs (peak RSS reset)", file=sys.stderr)
        return 1
    print(f"one request per cell, fresh process each, {a.threads} ONNX Runtime threads; MB = 2^20 bytes\n")
    print("| model | input points | RSS before, MB | peak during the first request, MB | its own, MB "
          "| highest peak of 3 more, MB |")
    print("|---|---|---|---|---|---|")
    worst = 0.0
    for name in a.models:
        for n in a.sizes:
            r = measure(Path(a.models_dir), name, n, a.threads)
            worst = max(worst, r["peak_mb"], r["later_peak_mb"])
            print(f"| {name} | {n} | {r['rss_before_mb']:.0f} | {r['peak_mb']:.0f} | {r['request_mb']:.0f} "
                  f"| {r['later_peak_mb']:.0f} |")
    print(f"\nworst peak of the whole process: {worst:.0f} MB (target for one request: <= {TARGET_MB:.0f} MB)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
