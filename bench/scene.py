"""`python -m bench.scene`: POST /reconstruct-scene on a real uvicorn server, one 50,000-point room at a time.

The room is a synthetic scan from the data engine (a seed no dataset split uses) subsampled to 50,000 points;
the answer's object count is reported with the timings. Measured: end-to-end latency of sequential requests
(median, p95) at 32^3 meshing, the pipeline's own stage timings from the answers, and the server process's peak
resident memory (``VmHWM`` of /proc/<pid>/status, Linux) after all requests. Writes docs/results/bench_scene.json
and prints a markdown table (pasted into docs/scene.md with the command and the machine).

Targets (issue 5): median <= 3 s on 2 cores at 32^3, peak memory <= 2 GB.
"""

from __future__ import annotations

import argparse
import datetime as dt
import json
import shlex
import sys
import time
from pathlib import Path

import httpx
import numpy as np

from bench._cli import at_least
from bench.report import machine_info
from bench.server import Server
from bench.stats import summarize

ROOT = Path(__file__).resolve().parents[1]
SEED = 4_242_424  # outside the train / val / test seeds of model_core.data.scenes


def room(points: int = 50_000, seed: int = SEED, min_objects: int = 8) -> np.ndarray:
    """(points, 3) float32: the first scanned room from ``seed`` on with at least ``min_objects`` objects."""
    from model_core.data.scenes import SceneDataConfig, generate_scene

    for s in range(seed, seed + 50):
        scan, _ = generate_scene(s, SceneDataConfig(max_points=points))
        if len(scan.boxes) >= min_objects and len(scan.vert) >= points:
            return scan.vert[:, :3].astype(np.float32)
    raise RuntimeError(f"no room with {min_objects} objects and {points} points among seeds {seed}..{seed + 49}")


def peak_rss_mb(pid: int) -> float | None:
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmHWM:"):
                return int(line.split()[1]) / 1024
    except OSError:
        return None
    return None


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    p = argparse.ArgumentParser(prog="python -m bench.scene", description=__doc__)
    p.add_argument("--requests", type=int, default=10)
    p.add_argument("--points", type=int, default=50_000)
    p.add_argument("--threads", type=int, default=2, help="PCS_THREADS (ONNX Runtime threads per inference)")
    p.add_argument("--mesh-resolution", type=int, default=32)
    p.add_argument("--models", type=Path, default=ROOT / "models")
    p.add_argument("--out", type=Path, default=ROOT / "docs" / "results" / "bench_scene.json")
    a = p.parse_args(argv)
    from model_core.pipelines.scene import MAX_MESH_RESOLUTION, MIN_MESH_RESOLUTION

    at_least(p, a, requests=1, points=1, threads=1, mesh_resolution=MIN_MESH_RESOLUTION)
    if a.mesh_resolution > MAX_MESH_RESOLUTION:
        p.error(f"--mesh-resolution: expected <= {MAX_MESH_RESOLUTION}, got {a.mesh_resolution}")
    xyz = room(a.points)
    body = {"points": np.round(xyz, 4).tolist(), "mesh_resolution": a.mesh_resolution}
    payload = json.dumps(body).encode()
    env = {"PCS_MODEL_DIR": str(a.models.resolve()), "PCS_THREADS": str(a.threads), "PCS_MAX_CONCURRENCY": "1",
           "PCS_LOG_LEVEL": "WARNING", "OMP_NUM_THREADS": str(a.threads)}
    latencies, stages, objects = [], [], []
    with Server(env, cwd=ROOT) as srv, httpx.Client(timeout=120.0) as client:
        assert srv.proc is not None
        rss_ready = peak_rss_mb(srv.proc.pid)
        for i in range(a.requests + 1):
            t0 = time.perf_counter()
            r = client.post(srv.url + "/reconstruct-scene", content=payload,
                            headers={"Content-Type": "application/json"})
            ms = (time.perf_counter() - t0) * 1e3
            if r.status_code != 200:
                raise RuntimeError(f"request {i}: {r.status_code} {r.text[:300]}")
            out = r.json()
            if i == 0:
                continue  # the first request pays for lazy allocations; reported runs start after it
            latencies.append(ms)
            stages.append(out["timing_ms"])
            objects.append(len(out["objects"]))
        rss_peak = peak_rss_mb(srv.proc.pid)
    stage_p50 = {k: float(np.median([s[k] for s in stages])) for k in stages[0]}
    lat = summarize(latencies)
    result = {
        "meta": {"date": dt.datetime.now(dt.UTC).strftime("%Y-%m-%d %H:%M:%S UTC"),
                 "command": "python -m bench.scene" + "".join(" " + shlex.quote(x) for x in argv),
                 "machine": machine_info(), "server_env": env, "points": a.points, "requests": a.requests,
                 "mesh_resolution": a.mesh_resolution, "body_bytes": len(payload)},
        "latency_ms": lat, "stage_ms_p50": stage_p50, "objects": objects,
        "peak_rss_mb": {"after_warmup": rss_ready, "after_requests": rss_peak},
        "targets": {"median_le_3s": lat["p50"] is not None and lat["p50"] <= 3000.0,
                    "peak_memory_le_2gb": rss_peak is not None and rss_peak <= 2048.0},
    }
    a.out.parent.mkdir(parents=True, exist_ok=True)
    a.out.write_text(json.dumps(result, indent=1) + "\n")
    print(f"| points | objects | e2e p50 (ms) | e2e p95 (ms) | detect | encode | mesh | peak RSS (MB) |\n"
          f"|---|---|---|---|---|---|---|---|\n"
          f"| {a.points} | {int(np.median(objects))} | {lat['p50']:.0f} | {lat['p95']:.0f} | "
          f"{stage_p50['detect']:.0f} | {stage_p50['encode']:.0f} | {stage_p50['mesh']:.0f} | {rss_peak:.0f} |")
    print(json.dumps(result["targets"]))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
