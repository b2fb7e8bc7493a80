"""Request-body decoding alone: every body format /complete reads, at 2048 and 200,000 points.

    python -m bench.decode [--runs 9] [--memory [--match TEXT]]

Times the service's own decoders (`service.codecs`: the functions a request's body goes through before it reaches
the pipeline) on a synthetic cloud written in each format, median of `--runs` after one warm-up. Decoding runs in
the event loop's thread pool, outside the inference slots, so a slow decoder is CPU the queue does not see. Run it
from another checkout (`cd /tmp/old && python -m bench.decode`) to compare two versions of the decoders.
"""

from __future__ import annotations

import argparse
import io
import json
import sys
import time

import numpy as np

from bench._cli import at_least
from bench.report import machine_info


def bodies(points: int, seed: int = 0) -> dict[str, tuple[str, bytes]]:
    """{format: (decoder, body)} for one cloud of ``points`` points."""
    from model_core.data.pcd import pcd_bytes
    from model_core.data.ply import ply_bytes

    cloud = np.random.default_rng(seed).normal(size=(points, 3)).astype(np.float32)
    npy, text = io.BytesIO(), io.BytesIO()
    np.save(npy, cloud)
    np.savetxt(text, cloud, fmt="%.4f")
    return {
        "JSON": ("json", json.dumps({"points": cloud.round(4).tolist()}).encode()),
        "float32 octet-stream": ("octet", cloud.tobytes()),
        ".npy": ("npy", npy.getvalue()),
        "binary PLY": ("ply", ply_bytes(cloud, binary=True)),
        "ASCII PLY": ("ply", ply_bytes(cloud, binary=False)),
        ".xyz file": ("file:s.xyz", text.getvalue()),
        "binary PCD file": ("file:s.pcd", pcd_bytes(cloud)),
    }


def decode(kind: str, body: bytes, max_points: int = 200_000) -> None:
    """``body`` through the service's decoder for ``kind``: "json", "octet", "npy", "ply", "batch" (/complete/batch,
    64 clouds at most), "scene" (/reconstruct-scene JSON, 500,000 points) or "file:<name>" (a multipart upload)."""
    from service import codecs, scene_io

    if kind.startswith("file:"):
        codecs.decode_file(body, kind[5:], max_points)
    elif kind == "batch":
        codecs.decode_batch(body, max_points, 64)
    elif kind == "scene":
        scene_io.decode_scene_json(body, 500_000)
    else:
        getattr(codecs, f"decode_{kind}")(body, max_points)


def decode_times(sizes: tuple[int, ...] = (2048, 200_000), runs: int = 9) -> list[dict]:
    if runs < 1:
        raise ValueError(f"runs: expected >= 1, got {runs}")
    rows = []
    for n in sizes:
        for name, (kind, body) in bodies(n).items():
            decode(kind, body, n)  # warm-up, and a check that it decodes
            times = []
            for _ in range(runs):
                t0 = time.perf_counter()
                decode(kind, body, n)
                times.append(time.perf_counter() - t0)
            rows.append({"format": name, "points": n, "body_mib": len(body) / 2**20,
                         "median_ms": float(np.median(times)) * 1e3})
    return rows


def _three_million_rows() -> bytes:
    text = io.BytesIO()
    np.savetxt(text, np.random.default_rng(0).normal(size=(3_000_000, 3)), fmt="%.3f")
    return text.getvalue()


def _wide_binary_ply() -> bytes:
    props = "".join(f"property float {n}\n" for n in ["x", "y", "z"] + [f"p{i}" for i in range(57)])
    header = f"ply\nformat binary_little_endian 1.0\nelement vertex 250000\n{props}end_header\n".encode()
    return header + np.random.default_rng(0).normal(size=(250_000, 60)).astype("<f4").tobytes()


def _json_points(values: np.ndarray) -> bytes:
    return json.dumps({"points": values.tolist()}).encode()


def _json_batch() -> bytes:
    item = b'{"points": [' + b",".join([b"[0,0,0]"] * 200_000) + b"]}"
    return b'{"items": [' + b",".join([item] * 40) + b"]}"


def _one_long_row() -> bytes:
    return b" 0.1" * (59 * 2**20 // 4)  # 15.5 M values on one line: a 59 MiB row


def _wide_rows_bad_last() -> bytes:
    text = io.BytesIO()
    np.savetxt(text, np.random.default_rng(0).normal(size=(100_000, 100)), fmt="%.3f")
    return text.getvalue() + b"1 2 x\n"  # numpy refuses it at the end: the line-by-line path reads it all again


# (name, decoder kind, body builder): bodies whose parsing the size guards bound (docs/service.md#errors)
MEMORY_CASES = [
    ("JSON, 200,000 points (the largest valid /complete body)", "json",
     lambda: _json_points(np.random.default_rng(0).normal(size=(200_000, 3)).round(4))),
    ("JSON batch, 40 clouds x 200,000 points (61 MiB)", "batch", _json_batch),
    ("JSON, one flat array of 15 M numbers (57 MiB)", "json",
     lambda: b'{"points": [[' + b",".join([b"0.5"] * 15_000_000) + b"]]}"),
    ("JSON scene, 500,000 points xyz + rgb (the largest valid scene body)", "scene",
     lambda: _json_points(np.random.default_rng(0).uniform(0, 5, size=(500_000, 6)).round(3))),
    (".xyz upload, 3 M lines", "file:s.xyz", _three_million_rows),
    ("ASCII PLY, 3 M vertices", "ply",
     lambda: b"ply\nformat ascii 1.0\nelement vertex 3000000\nproperty float x\nproperty float y\n"
             b"property float z\nend_header\n" + _three_million_rows()),
    ("binary PLY, 250,000 vertices x 60 float properties", "ply", _wide_binary_ply),
    ("ASCII PCD, 3 M points", "file:s.pcd",
     lambda: b"VERSION .7\nFIELDS x y z\nSIZE 4 4 4\nTYPE F F F\nCOUNT 1 1 1\nWIDTH 3000000\nHEIGHT 1\n"
             b"VIEWPOINT 0 0 0 1 0 0 0\nPOINTS 3000000\nDATA ascii\n" + _three_million_rows()),
    ("ASCII PLY, 1 vertex declared, one 59 MiB row", "ply",
     lambda: b"ply\nformat ascii 1.0\nelement vertex 1\nproperty float x\nproperty float y\nproperty float z\n"
             b"end_header\n" + _one_long_row() + b"\n"),
    (".xyz upload, one 59 MiB line", "file:s.xyz", lambda: b"1 2 3\n" + _one_long_row() + b"\n"),
    ("ASCII PCD, POINTS 1, one 59 MiB row", "file:s.pcd",
     lambda: b"VERSION .7\nFIELDS x y z\nSIZE 4 4 4\nTYPE F F F\nCOUNT 1 1 1\nWIDTH 1\nHEIGHT 1\nPOINTS 1\nDATA ascii\n"
             + _one_long_row() + b"\n"),
    (".xyz upload, 100,000 lines of 100 values, a bad one last", "file:s.xyz", _wide_rows_bad_last),
]

_MEASURE = """
import sys, time
from bench.decode import decode
from service import codecs, scene_io  # noqa: F401 -- decode() imports them: before the baseline, not in it
def peak_mb():  # this process's high-water RSS (ru_maxrss can carry the parent's across exec)
    line = next(l for l in open("/proc/self/status") if l.startswith("VmHWM:"))
    return int(line.split()[1]) / 1024
body = open(sys.argv[1], "rb").read()
base = peak_mb()
t0 = time.perf_counter()
try:
    decode(sys.argv[2], body)
    status = "decoded"
except Exception as e:
    status = type(e).__name__
print(status, time.perf_counter() - t0, peak_mb() - base)
"""


def decode_memory(match: str = "") -> list[dict]:
    """Peak RSS growth (MB, Linux VmHWM) of decoding each MEMORY_CASES body whose name holds ``match``, each in a
    fresh process that reads the body from a file first (so building the body does not count)."""
    import subprocess
    import tempfile

    rows = []
    for name, kind, build in (case for case in MEMORY_CASES if match in case[0]):
        with tempfile.NamedTemporaryFile(suffix=".json") as f:
            body = build()
            f.write(body)
            f.flush()
            out = subprocess.run([sys.executable, "-c", _MEASURE, f.name, kind], capture_output=True, text=True,
                                 check=True).stdout.split()
        rows.append({"body": name, "body_mib": len(body) / 2**20, "result": out[0], "seconds": float(out[1]),
                     "peak_growth_mb": float(out[2])})
    return rows


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m bench.decode", description=__doc__.split("\n\n")[0])
    p.add_argument("--runs", type=int, default=9)
    p.add_argument("--memory", action="store_true", help="also time and peak memory of decoding large bodies")
    p.add_argument("--match", default="", help="with --memory: only the bodies whose name holds this text")
    a = p.parse_args(argv)
    at_least(p, a, runs=1)
    info = machine_info()
    print(f"{time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime())}, {info['cpu']}, median of {a.runs}\n")
    print("| format | points | body MiB | decode ms |\n|---|---|---|---|")
    for r in decode_times(runs=a.runs):
        print(f"| {r['format']} | {r['points']} | {r['body_mib']:.2f} | {r['median_ms']:.1f} |")
    if a.memory:
        print("\n| body | MiB | result | s | peak RSS growth MB |\n|---|---|---|---|---|")
        for r in decode_memory(a.match):
            print(f"| {r['body']} | {r['body_mib']:.1f} | {r['result']} | {r['seconds']:.2f} | "
                  f"{r['peak_growth_mb']:.0f} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
