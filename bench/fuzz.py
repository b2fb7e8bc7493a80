"""`python -m bench.fuzz`: mutated copies of valid files through the readers, and of valid requests through the app.

    python -m bench.fuzz [--target readers|app|query] [--seconds 120] [--seed 0]

Each round takes one valid input, changes one to eight random places in it (a byte, a spliced-in token that means
something to one of the formats, a deletion, a cut, a copied chunk) and feeds it in:

- `readers`: every format `model_core.data` reads (.npy, PLY points and meshes, PCD in all three encodings, text
  tables, KITTI .bin, labels and calibration). A finding is any exception but ValueError, or a read (refused or
  not) that takes over 2 s.
- `app`: the real app in-process (FastAPI's TestClient over the repository's `models/`): `/complete` with every
  body type and multipart upload, `/complete/batch`, `/complete/kitti` (one of its three files damaged),
  `/v2/models/s2unet/infer` (JSON and binary tensors) and `/reconstruct-scene`. A finding is a 5xx, or an error
  answer not in the service's error shape (the protocol's on the infer route).
- `query`: the same valid requests with one or two query options set to a damaged value (or an unknown option
  added) and, half the time, an odd Accept header; findings as for `app`.

Run it under a memory limit (`ulimit -v 8000000; python -m bench.fuzz ...`): a header that makes a reader allocate
terabytes then raises MemoryError, a finding, instead of getting the process killed. Prints the counts of outcomes
per input and the first findings (with the start of the input that caused each); exit status 2 when there is any.
"""

from __future__ import annotations

import argparse
import io
import json
import random
import sys
import time
import warnings
from collections import Counter
from collections.abc import Callable
from pathlib import Path

import numpy as np

from bench.report import machine_info

# Fragments that mean something to one of the formats (PLY and PCD header lines, .npy magic, numbers out of every
# range), spliced into valid inputs
TOKENS = [b"\x00", b"\xff", b"nan", b"-", b"1e999", b"\n", b" ", b"[", b"]", b"{", b"}", b",", b'"',
          b"end_header\n", b"element vertex 5\n", b"element face 3\n", b"property float x\n",
          b"property list uchar int vertex_indices\n",
          b"DATA binary\n", b"DATA ascii\n", b"POINTS 3\n", b"WIDTH 99\n", b"SIZE 8 4 4 4\n", b"TYPE U F F F\n",
          b"COUNT 1 1 99999\n", b"\x93NUMPY", b"9" * 40, b"-0", b"inf", b"\r\n", "\u00e9".encode(), b"99999999999",
          b"-1", b"0", b"935", b"#", b"\t", b"e", b":", b"("]
SLOW_S = 2.0
ROOT = Path(__file__).resolve().parents[1]

KITTI_LABEL = (b"Car 0.00 0 -1.58 587.01 173.33 614.12 200.12 1.65 1.67 3.64 -0.65 1.71 46.70 -1.59\n"
               b"Van 0.00 0 0.21 423.17 173.67 433.17 224.03 1.87 1.50 4.90 -5.87 1.63 23.11 -0.03\n"
               b"DontCare -1 -1 -10 503.89 169.71 590.61 190.13 -1 -1 -1 -1000 -1000 -1000 -10\n")
KITTI_CALIB = (  # values of KITTI object frame 000000, shortened (the reader needs P2, R0_rect and Tr_velo_to_cam)
    b"P0: 721.5 0 609.6 0 0 721.5 172.9 0 0 0 1 0\n"
    b"P2: 721.5 0 609.6 44.86 0 721.5 172.9 0.2164 0 0 1 0.002746\n"
    b"R0_rect: 0.99992 0.009838 -0.007445 -0.00987 0.99994 -0.004278 0.007403 0.004352 0.99996\n"
    b"Tr_velo_to_cam: 0.007534 -0.99997 -0.000617 -0.00407 0.014802 0.000728 -0.99989 -0.07632 0.99986 0.007524 "
    b"0.014808 -0.27178\n")


def mutate(rng: random.Random, data: bytes) -> bytes:
    """``data`` with one to eight random changes."""
    b = bytearray(data)
    for _ in range(rng.choice([1, 1, 2, 3, 8])):
        if not b:
            b += rng.choice(TOKENS)
            continue
        i = rng.randrange(min(len(b), 128)) if rng.random() < 0.5 else rng.randrange(len(b))  # headers are in front
        op = rng.random()
        if op < 0.3:
            b[i] = rng.randrange(256)
        elif op < 0.5:
            b[i:i] = rng.choice(TOKENS)
        elif op < 0.65:
            del b[i:i + rng.randrange(1, 20)]
        elif op < 0.72:
            del b[i:]
        elif op < 0.85:
            j = rng.randrange(len(b))
            b[j:j] = b[i:i + rng.randrange(1, 50)]
        elif chr(b[i]).isdigit():
            b[i] = ord(rng.choice("0123456789.-e"))
    return bytes(b)


def _cloud(n: int = 40, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    return (rng.normal(size=(n, 3)) * 0.3).astype(np.float32), rng.integers(0, 256, size=(n, 3)).astype(np.uint8)


def _npy(a: np.ndarray) -> bytes:
    """.npy bytes, written here rather than by model_core.data.npy.npy_bytes: this command is also run from
    checkouts older than that module, to measure the readers before a change (docs/data.md)."""
    buf = io.BytesIO()
    np.save(buf, a)
    return buf.getvalue()


def valid_files() -> dict[str, tuple[bytes, Callable[[bytes], object]]]:
    """{name: (a valid file's bytes, the reader that reads it)} for every format model_core.data reads."""
    from model_core.data.formats import load_points
    from model_core.data.kitti import read_kitti_calib, read_kitti_labels
    from model_core.data.pcd import pcd_bytes
    from model_core.data.ply import ply_bytes, read_ply_mesh

    points, colors = _cloud()

    def load(fmt: str) -> Callable[[bytes], object]:
        return lambda data: load_points(data, fmt)

    mesh = (b"ply\nformat ascii 1.0\nelement vertex 3\nproperty float x\nproperty float y\nproperty float z\n"
            b"element face 1\nproperty list uchar int vertex_indices\nend_header\n0 0 0\n1 0 0\n0 1 0\n3 0 1 2\n")
    return {
        "npy": (_npy(points), load("npy")),
        "npy xyzrgb": (_npy(np.hstack([points, colors.astype(np.float32)])), load("npy")),
        "ply ascii": (ply_bytes(points, colors, binary=False), load("ply")),
        "ply binary": (ply_bytes(points, colors), load("ply")),
        "ply mesh": (mesh, read_ply_mesh),
        "pcd ascii": (pcd_bytes(points, colors, encoding="ascii"), load("pcd")),
        "pcd binary": (pcd_bytes(points, colors), load("pcd")),
        "pcd binary_compressed": (pcd_bytes(points, colors, encoding="binary_compressed"), load("pcd")),
        "xyz": (b"\n".join(b" ".join(b"%.6g" % v for v in p) for p in points), load("xyz")),
        "csv": (b"# x,y,z\n" + b"\n".join(b",".join(b"%.6g" % v for v in p) for p in points), load("csv")),
        "kitti bin": (np.hstack([points, np.ones((len(points), 1), np.float32)]).tobytes(), load("bin")),
        "kitti label": (KITTI_LABEL, read_kitti_labels),
        "kitti calib": (KITTI_CALIB, read_kitti_calib),
    }


def fuzz_readers(seconds: float, rng: random.Random) -> tuple[Counter, list[str]]:
    cases = valid_files()
    for data, read in cases.values():
        read(data)  # the unmutated input is valid
    counts: Counter = Counter()
    findings: list[str] = []
    end = time.monotonic() + seconds
    while time.monotonic() < end:
        name = rng.choice(list(cases))
        data, read = cases[name]
        mutated = mutate(rng, data)
        start = time.perf_counter()
        try:
            read(mutated)
            outcome = "read"
        except ValueError:
            outcome = "ValueError"
        except Exception as e:  # noqa: BLE001 -- any other exception is what this looks for
            outcome = type(e).__name__
            findings.append(f"{name}: {outcome}: {str(e)[:120]} <- {mutated[:160]!r}")
        if time.perf_counter() - start > SLOW_S:
            findings.append(f"{name}: took {time.perf_counter() - start:.1f} s <- {mutated[:160]!r}")
        counts[(name, outcome)] += 1
    return counts, findings


def valid_requests() -> list[tuple[str, str, dict]]:
    """(name, route, httpx keyword arguments) of valid requests; the bytes under "content" or in "files" mutate."""
    from model_core.data.pcd import pcd_bytes
    from model_core.data.ply import ply_bytes

    points, colors = _cloud(30)
    box = {"center": [10, 3, 0], "size": [4, 1.8, 1.5], "yaw": 0.3}
    small = {"num_points": 16}

    def body(data: bytes, kind: str, params: dict | None = None) -> dict:
        return {"content": data, "headers": {"Content-Type": kind}, "params": params}

    oip = {"inputs": [{"name": "points", "datatype": "FP32", "shape": [len(points), 3],
                       "data": points.reshape(-1).tolist()},
                      {"name": "box", "datatype": "FP32", "shape": [7], "data": [0, 0, 0, 4, 1.8, 1.5, 0.3]}],
           "parameters": {"num_points": 16}}
    head = json.dumps({"inputs": [{"name": "points", "datatype": "FP32", "shape": [len(points), 3],
                                   "parameters": {"binary_data_size": points.nbytes}}],
                       "outputs": [{"name": "points", "parameters": {"binary_data": True}}],
                       "parameters": {"num_points": 16}}).encode()
    velodyne = np.hstack([points * 2 + [10, 0, -1], np.ones((len(points), 1))]).astype("<f4").tobytes()
    return [
        ("json", "/complete", body(json.dumps({"points": points.tolist(), **small}).encode(), "application/json")),
        ("json box", "/complete", body(json.dumps({"points": (points + [10, 3, 0]).tolist(), "box": box, **small})
                                       .encode(), "application/json")),
        ("float32", "/complete", body(points.tobytes(), "application/octet-stream",
                                      {**small, "box": "10,3,0,4,1.8,1.5,0.3"})),
        ("npy", "/complete", body(_npy(points), "application/x-npy", small)),
        ("ply ascii", "/complete", body(ply_bytes(points, colors, binary=False), "application/x-ply", small)),
        ("ply binary", "/complete", body(ply_bytes(points, colors), "application/x-ply", small)),
        ("upload pcd", "/complete", {"files": {"file": ("s.pcd", pcd_bytes(points))}, "params": small}),
        ("upload pcd compressed", "/complete",
         {"files": {"file": ("s.pcd", pcd_bytes(points, encoding="binary_compressed"))}, "params": small}),
        ("upload npy", "/complete", {"files": {"file": ("s.npy", _npy(points))}, "params": small}),
        ("upload xyz", "/complete", {"files": {"file": ("s.xyz", b"\n".join(b"%.5f %.5f %.5f" % tuple(p)
                                                                             for p in points))}, "params": small}),
        ("batch", "/complete/batch", body(json.dumps({"items": [{"points": points.tolist(), **small}] * 2}).encode(),
                                          "application/json")),
        ("kitti", "/complete/kitti", {"files": {"velodyne": ("v.bin", velodyne), "label": ("l.txt", KITTI_LABEL),
                                                "calib": ("c.txt", KITTI_CALIB)},
                                      "params": {"num_points": 16, "min_points": 1}}),
        ("oip json", "/v2/models/s2unet/infer", body(json.dumps(oip).encode(), "application/json")),
        ("oip binary", "/v2/models/s2unet/infer", {"content": head + points.tobytes(),
                                                   "headers": {"Inference-Header-Content-Length": str(len(head))}}),
        ("scene json", "/reconstruct-scene", body(json.dumps({"points": (points * 3).tolist(), "mesh_resolution": 8,
                                                              "max_objects": 2}).encode(), "application/json")),
        ("scene ply", "/reconstruct-scene", body(ply_bytes(points * 3, colors), "application/x-ply",
                                                 {"mesh_resolution": 8, "max_objects": 2})),
    ]


def _mutated_request(rng: random.Random, kwargs: dict) -> dict:
    out = dict(kwargs)
    if "content" in out:
        out["content"] = mutate(rng, out["content"])
    else:
        files = dict(out["files"])
        field = rng.choice(list(files))
        files[field] = (files[field][0], mutate(rng, files[field][1]))
        out["files"] = files
    return out


def fuzz_app(seconds: float, rng: random.Random, damage: str = "body") -> tuple[Counter, list[str]]:
    """Mutated requests through the app: their bodies (``damage="body"``) or their query options and Accept
    header (``"query"``)."""
    from fastapi.testclient import TestClient

    from service.app import create_app
    from service.settings import Settings

    requests = valid_requests()
    settings = Settings(model_dir=ROOT / "models", threads=1, max_concurrency=2, queue_size=4, log_level="CRITICAL",
                        request_timeout_s=60)
    counts: Counter = Counter()
    findings: list[str] = []
    with TestClient(create_app(settings), raise_server_exceptions=False) as client:
        for name, route, kwargs in requests:
            r = client.post(route, **kwargs)
            if r.status_code != 200:
                raise RuntimeError(f"{name}: the unmutated request got {r.status_code}: {r.text[:200]}")
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            name, route, kwargs = rng.choice(requests)
            sent = _mutated_request(rng, kwargs) if damage == "body" else _request_with_damaged_options(rng, kwargs)
            r = client.post(route, **sent)
            counts[(name, r.status_code)] += 1
            shaped = r.status_code < 400 or _error_shaped(r, route)
            if r.status_code >= 500 or not shaped:
                data = _sent_bytes(sent)
                findings.append(f"{name}: {r.status_code} {r.text[:160]} <- {data[:160]!r}, query "
                                f"{sent.get('params')}, Accept {(sent.get('headers') or {}).get('Accept')!r}")
    return counts, findings


def _sent_bytes(sent: dict) -> bytes:
    """The bytes a request sent: its body, or its first uploaded file's (a body a mutation emptied is still the
    body: b"" is not a missing one)."""
    if "content" in sent:
        return sent["content"]
    return next(iter(sent["files"].values()))[1]


# Query values and Accept headers for the `query` target: numbers out of every range, wrong types, separators
QUERY_VALUES = ["", "0", "-1", "1e999", "nan", "inf", "-0", "99999999999999999999", "1,2,3", "abc", "\x00", "%00",
                " 16", "16 ", "1.5", "true", "[1]", "18432", "18433", "16384", "1e2", "0x10", "1,2,3,4,5,6,nan"]
QUERY_KEYS = ["num_points", "model", "box", "score_threshold", "max_objects", "mesh_resolution", "include_van",
              "min_points", "num_points[]", ""]
ACCEPTS = ["", "*/*", "application/*", "text/*", "application/x-ply;q=0.5, application/json;q=0.4",
           "application/json;q=abc", "application/json;q=-1", ";;;", ",", "model/gltf-binary",
           "application/octet-stream;q=1e999", "x" * 5000]


def _request_with_damaged_options(rng: random.Random, kwargs: dict) -> dict:
    out = dict(kwargs)
    params = dict(out.get("params") or {})
    for _ in range(rng.randrange(1, 3)):
        key = rng.choice(QUERY_KEYS + list(params))
        params[key] = rng.choice(QUERY_VALUES) if rng.random() < 0.8 else \
            mutate(rng, str(params.get(key, "16")).encode()).decode("latin-1")
    out["params"] = params
    if rng.random() < 0.5:
        out["headers"] = {**(out.get("headers") or {}), "Accept": rng.choice(ACCEPTS)}
    return out


def _error_shaped(r, route: str) -> bool:
    """The service's error shape, or on the Open Inference Protocol's routes the protocol's."""
    try:
        body = r.json()
        if "/v2/models/" in route:
            return isinstance(body["error"], str) and isinstance(body["code"], str)
        return isinstance(body["error"]["code"], str) and isinstance(body["error"]["message"], str)
    except (ValueError, KeyError, TypeError):
        return False


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m bench.fuzz", description=__doc__.split("\n\n")[0])
    p.add_argument("--target", choices=["readers", "app", "query"], default="readers",
                   help="readers; app: damaged bodies; query: damaged query options and Accept headers")
    p.add_argument("--seconds", type=float, default=120.0)
    p.add_argument("--seed", type=int, default=0)
    a = p.parse_args(argv)
    if a.seconds <= 0:
        p.error("--seconds: expected > 0")
    warnings.simplefilter("ignore")  # numpy's parsers warn about the damage they then refuse
    rng = random.Random(a.seed)
    started = time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime())
    if a.target == "readers":
        counts, findings = fuzz_readers(a.seconds, rng)
    else:
        counts, findings = fuzz_app(a.seconds, rng, damage="body" if a.target == "app" else "query")
    print(f"{started}, {machine_info()['cpu']}; target {a.target}, seed {a.seed}, {a.seconds:.0f} s: "
          f"{sum(counts.values())} mutated inputs, {len(findings)} findings\n")
    print("| input | outcome | count |\n|---|---|---|")
    for (name, outcome), n in sorted(counts.items(), key=lambda kv: (kv[0][0], str(kv[0][1]))):
        print(f"| {name} | {outcome} | {n} |")
    for f in findings[:20]:
        print(f"\nFINDING {f}")
    return 2 if findings else 0


if __name__ == "__main__":
    sys.exit(main())
