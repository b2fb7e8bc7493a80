"""`python -m bench.soak`: bad input under load against a real server, and what it does to the server's memory.

Starts the same uvicorn subprocess as `python -m bench`, then sends rounds of requests from several clients at
once: nine in ten are malformed or invalid bodies of every kind the service reads (`BAD_BODIES`), one in ten is a
real 2048-point completion. After each round it reads the server's resident memory (VmRSS, Linux /proc). A healthy
server answers every bad body with its 4xx, never a 5xx or a dropped connection, stays ready, and its memory levels
off after the first round (allocator and ONNX Runtime arenas warm up there) instead of growing round after round.
Then as many clients as the queue has places start an upload and stop sending mid-body (`stalled_uploads`):
while they stall others get 503; after the server's body timeout each stalled one gets 408 and the places are free.
Last, as many clients send a real completion each and hang up at once (`hung_up_requests`): those still waiting
for a slot leave the queue without an inference (`pcs_rejected_total{reason="client_gone"}`), and the queue is
empty again.

Prints one markdown row per round; exit status 2 on a 5xx, a transport error, an unexpected status, a kind of
request that was never answered with its expected status (only ever 503), stalled uploads or hung-up clients not
handled as above, or more than `--max-growth-mb` growth from the end of the first round to the end of the last.
"""

from __future__ import annotations

import argparse
import json
import socket
import sys
import time
from collections import Counter
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import httpx
import numpy as np

from bench._cli import at_least
from bench.clouds import partial_cloud
from bench.report import machine_info
from bench.server import Server
from model_core.data.npy import npy_bytes
from model_core.data.ply import ply_bytes

ROOT = Path(__file__).resolve().parents[1]
OCTET, NPY, PLY, JSON = "application/octet-stream", "application/x-npy", "application/x-ply", "application/json"
STALL_TIMEOUT_S = 3.0  # the soak server's PCS_BODY_TIMEOUT_S, short so the stalled-upload phase is short
SOAK_CONCURRENCY = 2  # the soak server's PCS_MAX_CONCURRENCY (one inference per core on the 2-core machine)


def bad_bodies(seed: int = 0) -> list[tuple[str, bytes, str, int]]:
    """(name, body, Content-Type, expected status) for POST /complete: one of each kind of bad input."""
    rng = np.random.default_rng(seed)
    nan = np.array([[0.1, 0.2, 0.0], [np.nan, 0.0, 0.0]], np.float32)
    return [
        ("truncated JSON", b'{"points": [[0.1, 0.2', JSON, 400),
        ("JSON nested 5000 deep", b'{"points": ' + b"[" * 5000 + b"]" * 5000 + b"}", JSON, 400),
        ("JSON without points", b'{"box": {"center": [0, 0, 0], "size": [4, 2, 1.5], "yaw": 0}}', JSON, 422),
        ("JSON empty cloud", b'{"points": []}', JSON, 422),
        ("JSON NaN", b'{"points": [[0.1, NaN, 0.3]]}', JSON, 422),
        ("JSON 1e30 coordinate", b'{"points": [[1e30, 0, 0]]}', JSON, 422),
        ("JSON zero-size box", b'{"points": [[0, 0, 0]], "box": {"center": [0, 0, 0], "size": [4, 0, 1], "yaw": 0}}',
         JSON, 422),
        ("float32 body of 13 bytes", b"\x00" * 13, OCTET, 400),
        ("float32 NaN cloud", nan.tobytes(), OCTET, 422),
        ("random bytes as .npy", rng.bytes(300), NPY, 400),
        (".npy with a damaged header", npy_bytes(nan).replace(b"(2, 3), }", b"(2, 3), \x8e"), NPY, 400),
        (".npy declaring 1e12 rows", npy_bytes(nan).replace(b"(2, 3)", b"(1000000000000, 3)"), NPY, 413),
        ("ASCII PLY colour 935 for a uchar", ply_bytes(nan[:1], np.full((1, 3), 7, np.uint8), binary=False)
         .replace(b" 7 7 7", b" 935 7 7"), PLY, 400),
        ("random bytes as PLY", b"ply\n" + rng.bytes(300), PLY, 400),
        ("PLY claiming 1e9 vertices", b"ply\nformat binary_little_endian 1.0\nelement vertex 1000000000\n"
         b"property float x\nproperty float y\nproperty float z\nend_header\n" + rng.bytes(120), PLY, 413),
        ("2 MiB of text/plain", b"x" * (2 << 20), "text/plain", 415),
    ]


def _rss_mb(pid: int) -> float:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024
    raise RuntimeError(f"pid {pid}: no VmRSS in /proc")


GOOD = "real 2048-point completion"


def soak(url: str, pid: int, rounds: int, requests: int, clients: int, seed: int = 0) -> dict:
    """`rounds` rounds of `requests` requests from `clients` threads; statuses, surprises and RSS per round, and
    `never_expected`: the kinds of request (`GOOD` or a `bad_bodies` name) sent but never answered with their expected
    status in any round (a 503 is no surprise under load, but a kind only ever answered 503 was never checked).
    growth_mb: RSS at the end of the last round minus at the end of the first; None with one round."""
    bad = bad_bodies(seed)
    good = (GOOD, partial_cloud(2048, seed=2048).astype("<f4").tobytes(), OCTET, 200)
    plan = [good if i % 10 == 0 else bad[i % len(bad)] for i in range(requests)]
    surprises: list[str] = []
    checked: set[str] = set()  # the kinds answered with their expected status at least once

    def send(item: tuple[str, bytes, str, int]) -> str:
        name, body, kind, expected = item
        with httpx.Client(timeout=120.0) as c:
            try:
                r = c.post(url + "/complete", content=body, headers={"Content-Type": kind, "Accept": OCTET})
            except httpx.TransportError as e:
                surprises.append(f"transport error: {type(e).__name__}")
                return "transport"
        if r.status_code == expected:
            checked.add(name)
        elif r.status_code != 503:  # 503: a full queue is a valid answer under load
            surprises.append(f"{name} ({kind}) expected {expected}, got {r.status_code}: {r.text[:120]}")
        return str(r.status_code)

    rows = []
    for k in range(rounds):
        t0 = time.perf_counter()
        with ThreadPoolExecutor(clients) as ex:
            statuses = Counter(ex.map(send, plan))
        ready = httpx.get(url + "/v2/health/ready", timeout=10).status_code == 200
        rows.append({"round": k + 1, "seconds": time.perf_counter() - t0, "rss_mb": _rss_mb(pid),
                     "statuses": dict(sorted(statuses.items())), "ready": ready})
    sent = {name for name, *_ in plan}
    return {"rounds": rows, "surprises": surprises[:20], "surprise_count": len(surprises),
            "growth_mb": rows[-1]["rss_mb"] - rows[0]["rss_mb"] if rounds > 1 else None,  # one round: no growth
            "never_expected": sorted(sent - checked)}


def soak_problems(res: dict, max_growth_mb: float) -> list[str]:
    """Why the rounds of `soak` failed (empty: they passed): surprises, a round that ended not ready, a kind of
    request never answered with its expected status, or more RSS growth than `max_growth_mb`."""
    out = []
    if res["surprise_count"]:
        out.append(f"{res['surprise_count']} unexpected answers or transport errors")
    if not all(r["ready"] for r in res["rounds"]):
        out.append("not ready after a round")
    if res["never_expected"]:
        out.append(f"never answered with the expected status (only 503s): {res['never_expected']}")
    if res["growth_mb"] is not None and res["growth_mb"] > max_growth_mb:
        out.append(f"RSS grew {res['growth_mb']:.1f} MB > {max_growth_mb:g} MB")
    return out


def stalled_uploads(url: str, capacity: int, body_timeout_s: float) -> dict:
    """`capacity` raw connections that send headers and the start of a body, then nothing: they hold every queue
    place until the server's body timeout answers them 408. Statuses seen meanwhile, by them and after."""
    host, port = url.removeprefix("http://").split(":")
    head = (f"POST /complete HTTP/1.1\r\nHost: {host}\r\nContent-Type: {JSON}\r\nContent-Length: 1000\r\n\r\n"
            '{"points": [[0.1, 0.0, 0.0], ').encode()
    small = {"points": [[0.1, 0.0, 0.0], [0.0, 0.1, 0.0]], "num_points": 16}
    socks = [socket.create_connection((host, int(port)), timeout=body_timeout_s + 10) for _ in range(capacity)]
    try:
        for s in socks:
            s.sendall(head)
        time.sleep(min(1.0, body_timeout_s / 3))  # let the server admit them all
        during = httpx.post(url + "/complete", json=small, timeout=30).status_code
        answers = []
        for s in socks:
            try:
                answers.append(s.recv(64).split(b"\r\n")[0].decode(errors="replace"))
            except OSError as e:
                answers.append(type(e).__name__)
    finally:
        for s in socks:
            s.close()
    after = httpx.post(url + "/complete", json=small, timeout=30).status_code
    return {"uploads": capacity, "status_while_stalled": during, "answers": dict(Counter(answers)),
            "status_after": after}


def _metric(url: str, name: str, **labels: str) -> float:
    """The sum of the server's /metrics samples called `name` whose labels include `labels`; 0 if none."""
    from prometheus_client.parser import text_string_to_metric_families

    text = httpx.get(url + "/metrics", timeout=30).text
    return sum(s.value for family in text_string_to_metric_families(text) for s in family.samples
               if s.name == name and all(s.labels.get(k) == v for k, v in labels.items()))


def hung_up_requests(url: str, capacity: int, wait_s: float = 0.3) -> dict:
    """`capacity` raw connections that each send a whole 2048-point completion and close `wait_s` later, without
    reading the answer: how many of them ran an inference and how many left the queue unanswered, and the queue
    afterwards (depth and in-flight back to 0, a normal request answered 200)."""
    host, port = url.removeprefix("http://").split(":")
    body = json.dumps({"points": partial_cloud(2048, seed=7).tolist()}).encode()
    head = (f"POST /complete HTTP/1.1\r\nHost: {host}\r\nContent-Type: {JSON}\r\n"
            f"Content-Length: {len(body)}\r\n\r\n").encode()
    ok = {"method": "POST", "route": "/complete", "status": "200"}
    ran_before = _metric(url, "pcs_inference_duration_seconds_count")
    ok_before = _metric(url, "pcs_requests_total", **ok)
    gone_before = _metric(url, "pcs_rejected_total", reason="client_gone")
    socks = [socket.create_connection((host, int(port)), timeout=30) for _ in range(capacity)]
    for s in socks:
        s.sendall(head + body)
    time.sleep(wait_s)
    for s in socks:
        s.close()
    end = time.monotonic() + 30
    while time.monotonic() < end and (_metric(url, "pcs_queue_depth") or _metric(url, "pcs_inference_in_flight")):
        time.sleep(0.1)
    after = httpx.post(url + "/complete", json={"points": [[0.1, 0.0, 0.0], [0.0, 0.1, 0.0]], "num_points": 16},
                       timeout=30).status_code
    # the normal request after them is one inference and one 200
    return {"requests": capacity, "ran": int(_metric(url, "pcs_inference_duration_seconds_count") - ran_before) - 1,
            "answered": int(_metric(url, "pcs_requests_total", **ok) - ok_before) - 1,
            "left_unanswered": int(_metric(url, "pcs_rejected_total", reason="client_gone") - gone_before),
            "queue_depth": _metric(url, "pcs_queue_depth"), "status_after": after}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m bench.soak", description=__doc__.split("\n\n")[0])
    p.add_argument("--rounds", type=int, default=5)
    p.add_argument("--requests", type=int, default=600, help="requests per round (default 600)")
    p.add_argument("--clients", type=int, default=8, help="concurrent clients (default 8)")
    p.add_argument("--max-growth-mb", type=float, default=32.0,
                   help="largest RSS growth from the first round's end to the last's (default 32 MB)")
    p.add_argument("--models", type=Path, default=ROOT / "models")
    p.add_argument("--out", type=Path, default=None, help="results JSON (default: none)")
    a = p.parse_args(argv)
    at_least(p, a, rounds=1, requests=1, clients=1)
    env = {"PCS_MODEL_DIR": str(a.models), "PCS_THREADS": "1", "PCS_LOG_LEVEL": "WARNING", "OMP_NUM_THREADS": "1",
           "PCS_MAX_CONCURRENCY": str(SOAK_CONCURRENCY), "PCS_QUEUE_SIZE": "8",
           "PCS_BODY_TIMEOUT_S": str(STALL_TIMEOUT_S)}
    started = time.strftime("%Y-%m-%d %H:%M:%S UTC", time.gmtime())
    with Server(env, cwd=ROOT) as srv:
        assert srv.proc is not None
        start_mb = _rss_mb(srv.proc.pid)
        res = soak(srv.url, srv.proc.pid, a.rounds, a.requests, a.clients)
        res["stalled"] = stalled_uploads(srv.url, SOAK_CONCURRENCY + 8, STALL_TIMEOUT_S)
        res["hung_up"] = hang = hung_up_requests(srv.url, SOAK_CONCURRENCY + 8)
    stall_ok = res["stalled"] == {"uploads": 10, "status_while_stalled": 503,
                                  "answers": {"HTTP/1.1 408 Request Timeout": 10}, "status_after": 200}
    # every request was answered before its client left or left unanswered; of those left unanswered, only the ones
    # running at the hang-up (at most the 2 slots) ran an inference: a slot that comes later is not used for nobody.
    # (How many were answered first depends on the machine's speed; the old check, at least 5 of 10 never ran,
    # assumed ~0.15 s an inference.)
    hang_ok = (hang["answered"] + hang["left_unanswered"] == hang["requests"]
               and hang["ran"] - hang["answered"] <= SOAK_CONCURRENCY
               and hang["queue_depth"] == 0 and hang["status_after"] == 200)
    res.update({"rss_ready_mb": start_mb, "requests": a.requests, "clients": a.clients, "started": started,
                "date": time.strftime("%Y-%m-%d %H:%M:%S UTC", time.gmtime())})
    print(f"{started} - {res['date']}, {machine_info()['cpu']}\n")
    print(f"RSS when ready: {start_mb:.0f} MB; {a.requests} requests a round, {a.clients} clients, 1 in 10 a real "
          "2048-point completion\n")
    print("| round | s | RSS MB | statuses | ready |\n|---|---|---|---|---|")
    for r in res["rounds"]:
        print(f"| {r['round']} | {r['seconds']:.1f} | {r['rss_mb']:.0f} | {r['statuses']} | {r['ready']} |")
    problems = soak_problems(res, a.max_growth_mb)
    bad = problems or not stall_ok or not hang_ok
    growth = "not measured (one round)" if res["growth_mb"] is None else f"{res['growth_mb']:+.1f} MB"
    print(f"\ngrowth from round 1 to {a.rounds}: {growth} (limit {a.max_growth_mb:g}); "
          f"surprises: {res['surprise_count']} {res['surprises'][:3]}; rounds: {'; '.join(problems) or 'as expected'}")
    verdict = "as expected" if stall_ok else "NOT as expected"
    print(f"stalled uploads (body timeout {STALL_TIMEOUT_S:g} s): {res['stalled']} -> {verdict}")
    print(f"clients that hang up at once: {hang} -> {'as expected' if hang_ok else 'NOT as expected'}")
    if a.out is not None:
        a.out.write_text(json.dumps(res, indent=2) + "\n")
    return 2 if bad else 0


if __name__ == "__main__":
    sys.exit(main())
