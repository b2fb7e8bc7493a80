"""`python -m bench.protocol`: what the Open Inference Protocol route costs against `POST /complete`.

Starts a real uvicorn server (bench.server) and completes the same cloud through `/complete` (float32
octet-stream in and out) and through `/v2/models/s2unet/infer` with binary tensors, with JSON tensors, and through
`tritonclient.http` (binary tensors), one after the other in rotation (bench.model.time_interleaved). Prints the
median wall time of each (ms) and its ratio to `/complete`, and checks that all four return the same points.
A time is what the client sees, from sending the request to holding the points as a numpy array: the JSON path's
includes the client's encoding and parsing of the numbers, as it would for any client of that path.

    python -m bench.protocol [--points 2048] [--num-points 16384] [--runs 20] [--threads 2]
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

from bench._cli import at_least
from bench.clouds import partial_cloud
from bench.model import time_interleaved
from bench.report import machine_info
from bench.server import Server

ROOT = Path(__file__).resolve().parents[1]
HEADER = "Inference-Header-Content-Length"


def _binary_body(points: np.ndarray, num_points: int) -> tuple[bytes, dict[str, str]]:
    head = json.dumps({"inputs": [{"name": "points", "datatype": "FP32", "shape": list(points.shape),
                                   "parameters": {"binary_data_size": points.nbytes}}],
                       "outputs": [{"name": "points", "parameters": {"binary_data": True}}],
                       "parameters": {"num_points": num_points}}).encode()
    return head + points.tobytes(), {HEADER: str(len(head))}


def main(argv: list[str] | None = None) -> int:
    import httpx
    import tritonclient.http as th

    p = argparse.ArgumentParser(prog="python -m bench.protocol", description=__doc__.splitlines()[0])
    p.add_argument("--points", type=int, default=2048)
    p.add_argument("--num-points", type=int, default=16384)
    p.add_argument("--runs", type=int, default=20)
    p.add_argument("--threads", type=int, default=2)
    a = p.parse_args(argv)
    at_least(p, a, points=1, num_points=1, runs=1, threads=1)
    points = np.ascontiguousarray(partial_cloud(a.points, seed=a.points), dtype="<f4")
    settings = {"PCS_MODEL_DIR": str(ROOT / "models"), "PCS_THREADS": str(a.threads), "PCS_LOG_LEVEL": "WARNING"}
    with Server(settings, cwd=ROOT) as srv, httpx.Client(base_url=srv.url, timeout=60) as http:
        triton = th.InferenceServerClient(srv.url.removeprefix("http://"), network_timeout=60)
        binary, headers = _binary_body(points, a.num_points)
        as_json = {"inputs": [{"name": "points", "datatype": "FP32", "shape": list(points.shape),
                               "data": points.reshape(-1).tolist()}], "parameters": {"num_points": a.num_points}}
        tensor = th.InferInput("points", list(points.shape), "FP32")
        tensor.set_data_from_numpy(points, binary_data=True)
        wanted = [th.InferRequestedOutput("points", binary_data=True)]

        def complete() -> np.ndarray:
            r = http.post(f"/complete?num_points={a.num_points}", content=points.tobytes(),
                          headers={"Content-Type": "application/octet-stream", "Accept": "application/octet-stream"})
            r.raise_for_status()
            return np.frombuffer(r.content, "<f4").reshape(-1, 3)

        def infer_binary() -> np.ndarray:
            r = http.post("/v2/models/s2unet/infer", content=binary, headers=headers)
            r.raise_for_status()
            return np.frombuffer(r.content[int(r.headers[HEADER]):], "<f4").reshape(-1, 3)

        def infer_json() -> np.ndarray:
            r = http.post("/v2/models/s2unet/infer", json=as_json)
            r.raise_for_status()
            return np.array(r.json()["outputs"][0]["data"], np.float32).reshape(-1, 3)

        def infer_triton() -> np.ndarray:
            return triton.infer("s2unet", [tensor], outputs=wanted,
                                parameters={"num_points": a.num_points}).as_numpy("points")

        calls = {"POST /complete, octet-stream": complete, "infer, binary tensors": infer_binary,
                 "infer, JSON tensors": infer_json, "infer, tritonclient (binary)": infer_triton}
        answers = {k: f() for k, f in calls.items()}
        base = answers["POST /complete, octet-stream"]
        for k, v in answers.items():
            if not np.array_equal(v, base):
                raise SystemExit(f"{k}: a different answer than POST /complete for the same cloud")
        times = time_interleaved(calls, a.runs)
        triton.close()
    ref = float(np.median(times["POST /complete, octet-stream"]))
    print(f"{machine_info()['cpu']}; {a.points} input points -> {a.num_points}, PCS_THREADS={a.threads}, "
          f"median of {a.runs} calls each in rotation; all four answers identical\n")
    print("| route | median ms | / POST /complete |\n|---|---|---|")
    for k, v in times.items():
        med = float(np.median(v))
        print(f"| {k} | {med:.1f} | {med / ref:.2f} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
