"""Request-body decoding alone: every body format /complete reads, at 2048 and 200,000 points.

    python -m bench.decode [--runs 9]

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


def decode_times(sizes: tuple[int, ...] = (2048, 200_000), runs: int = 9) -> list[dict]:
    from service import codecs

    if runs < 1:
        raise ValueError(f"runs: expected >= 1, got {runs}")
    rows = []
    for n in sizes:
        for name, (decoder, body) in bodies(n).items():
            if decoder.startswith("file:"):
                def call(b=body, f=decoder[5:], n=n):
                    return codecs.decode_file(b, f, n)
            else:
                fn = getattr(codecs, f"decode_{decoder}")

                def call(b=body, fn=fn, n=n):
                    return fn(b, n)
            call()  # warm-up, and a check that it decodes
            times = []
            for _ in range(runs):
                t0 = time.perf_counter()
                call()
                times.append(time.perf_counter() - t0)
            rows.append({"format": name, "points": n, "body_mib": len(body) / 2**20,
                         "median_ms": float(np.median(times)) * 1e3})
    return rows


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m bench.decode", description=__doc__.split("\n\n")[0])
    p.add_argument("--runs", type=int, default=9)
    a = p.parse_args(argv)
    if a.runs < 1:
        p.error("--runs: expected >= 1")
    info = machine_info()
    print(f"{time.strftime('%Y-%m-%d %H:%M UTC', time.gmtime())}, {info['cpu']}, median of {a.runs}\n")
    print("| format | points | body MiB | decode ms |\n|---|---|---|---|")
    for r in decode_times(runs=a.runs):
        print(f"| {r['format']} | {r['points']} | {r['body_mib']:.2f} | {r['median_ms']:.1f} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
