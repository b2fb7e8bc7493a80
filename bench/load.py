"""HTTP load: C client threads (one keep-alive httpx connection each) sending POST /complete, bounded in count and time.

A request's latency is measured from just before the request is sent to the last byte of the answer read (the
answer is not parsed inside the timed span; one answer per cell is parsed afterwards to check it). A 503 is
counted, its `Retry-After` checked, and the client waits that long (capped) before its next request, as a
well-behaved client would; 503s do not count toward the cell's request budget.
"""

from __future__ import annotations

import contextlib
import json
import threading
import time
from dataclasses import dataclass, field

import httpx
import numpy as np

from bench.model import time_interleaved
from bench.stats import summarize, throughput

OCTET = "application/octet-stream"
JSON = "application/json"
FORMATS = ("json", "binary")


def encode_body(points: np.ndarray, fmt: str) -> tuple[bytes, dict[str, str]]:
    """(body, headers) for POST /complete of `points` (N, 3): JSON in/out or float32 octet-stream in/out."""
    if fmt == "json":
        body = json.dumps({"points": np.round(points.astype(np.float64), 6).tolist()}).encode()
        return body, {"Content-Type": JSON, "Accept": JSON}
    if fmt == "binary":
        return np.ascontiguousarray(points, dtype="<f4").tobytes(), {"Content-Type": OCTET, "Accept": OCTET}
    raise ValueError(f"fmt: expected one of {FORMATS}, got {fmt!r}")


def check_answer(fmt: str, content: bytes, headers: httpx.Headers, expect_points: int) -> str | None:
    """None when a 200 answer holds `expect_points` finite points, else what is wrong."""
    if fmt == "binary":
        if len(content) != expect_points * 12:
            return f"binary answer has {len(content)} bytes, expected {expect_points * 12}"
        pts = np.frombuffer(content, dtype="<f4")
    else:
        doc = json.loads(content)
        pts = np.asarray(doc.get("points", []), dtype=np.float64)
        if pts.shape != (expect_points, 3):
            return f"JSON answer has points of shape {pts.shape}, expected ({expect_points}, 3)"
    if not np.isfinite(pts).all():
        return "answer holds NaN or Inf"
    return None


@dataclass
class _Tally:
    lock: threading.Lock = field(default_factory=threading.Lock)
    budget_used: int = 0
    attempts: int = 0
    latencies_ok: list[float] = field(default_factory=list)
    latencies_all: list[float] = field(default_factory=list)
    status: dict[str, int] = field(default_factory=dict)
    retry_after_missing: int = 0
    transport_errors: list[str] = field(default_factory=list)
    unexpected: list[str] = field(default_factory=list)
    first_ok: tuple[bytes, httpx.Headers] | None = None
    first_start: float | None = None
    last_end: float | None = None


def run_cell(url: str, body: bytes, headers: dict[str, str], clients: int, requests: int, time_limit_s: float,
             retry_cap_s: float = 1.0, timeout_s: float = 120.0) -> dict:
    """Send POST `url` with `clients` concurrent clients until `requests` non-503 answers or `time_limit_s`.

    Returns {clients, requests, attempts, status {code: count}, retry_after_missing, transport_errors,
    unexpected_5xx, latency_ms (200s), latency_all_ms, throughput_rps (200s per second of the window), wall_s,
    timed_out (stopped by `time_limit_s` short of `requests` answers), attempts_capped (stopped short of them by the
    cap of 4 x requests + 4 x clients attempts: a server answering mostly 503)}.
    """
    if clients < 1:
        raise ValueError(f"clients: expected >= 1, got {clients}")
    if requests < 1:
        raise ValueError(f"requests: expected >= 1, got {requests}")
    base = url.rsplit("/", 1)[0]
    tally = _Tally()
    barrier = threading.Barrier(clients + 1)
    stop_at: list[float] = [0.0]
    cap = 4 * requests + 4 * clients  # attempts, 503s included

    def take() -> bool:
        with tally.lock:
            if tally.budget_used >= requests or tally.attempts >= cap:
                return False
            if time.perf_counter() >= stop_at[0]:
                return False
            tally.budget_used += 1
            tally.attempts += 1
            return True

    def worker() -> None:
        with httpx.Client(timeout=timeout_s, limits=httpx.Limits(max_connections=1)) as client:
            with contextlib.suppress(httpx.TransportError):
                client.get(base + "/v2/health/live")  # opens the keep-alive connection outside the timed span
            barrier.wait()
            while take():
                t0 = time.perf_counter()
                try:
                    r = client.post(url, content=body, headers=headers)
                except httpx.TransportError as e:
                    with tally.lock:
                        tally.transport_errors.append(f"{type(e).__name__}: {e}")
                    continue
                t1 = time.perf_counter()
                ms = (t1 - t0) * 1e3
                code = r.status_code
                wait = 0.0
                with tally.lock:
                    tally.first_start = t0 if tally.first_start is None else min(tally.first_start, t0)
                    tally.last_end = t1 if tally.last_end is None else max(tally.last_end, t1)
                    tally.status[str(code)] = tally.status.get(str(code), 0) + 1
                    tally.latencies_all.append(ms)
                    if code == 200:
                        tally.latencies_ok.append(ms)
                        if tally.first_ok is None:
                            tally.first_ok = (r.content, r.headers)
                    elif code == 503:
                        tally.budget_used -= 1  # a 503 is not an answer: it does not use the budget
                        ra = r.headers.get("Retry-After")
                        if ra is None or not ra.strip().isdigit():
                            tally.retry_after_missing += 1
                        else:
                            wait = min(float(ra), retry_cap_s)
                    if code >= 500 and code not in (503, 504):
                        tally.unexpected.append(f"{code}: {r.text[:300]}")
                if wait:
                    time.sleep(wait)

    threads = [threading.Thread(target=worker, daemon=True) for _ in range(clients)]
    for t in threads:
        t.start()
    stop_at[0] = time.perf_counter() + time_limit_s
    barrier.wait()
    t_start = time.perf_counter()
    stop_at[0] = t_start + time_limit_s
    for t in threads:
        t.join()
    wall = (tally.last_end or time.perf_counter()) - (tally.first_start or t_start)
    ok = tally.status.get("200", 0)
    return {
        "clients": clients,
        "requests": requests,
        "attempts": tally.attempts,
        "status": dict(sorted(tally.status.items())),
        "retry_after_missing": tally.retry_after_missing,
        "transport_errors": tally.transport_errors[:10],
        "transport_error_count": len(tally.transport_errors),
        "unexpected_5xx": tally.unexpected[:10],
        "unexpected_5xx_count": len(tally.unexpected),
        "latency_ms": summarize(tally.latencies_ok),
        "latency_all_ms": summarize(tally.latencies_all),
        "throughput_rps": throughput(ok, wall) if wall > 0 else 0.0,
        "wall_s": wall,
        "timed_out": tally.budget_used < requests and tally.attempts < cap,
        "attempts_capped": tally.budget_used < requests and tally.attempts >= cap,
        "_first_ok": tally.first_ok,
    }


def overhead_in_turn(url: str, bodies: dict[str, tuple[bytes, dict[str, str]]], pipeline_fn, runs: int) -> dict:
    """The end-to-end overhead's two sides timed in turn: one in-process pipeline call, then one request per
    format (`bodies`: format -> (body, headers)), `runs` rounds, one client, so that a drift in the machine's load
    hits both sides of the ratio alike. Returns {"runs", "pipeline_ms", "<format>_ms", ...} summaries (ms), and,
    when `pipeline_fn` returns a CompletionResult, "network_ms": of each of those pipeline calls, the ONNX forward
    pass plus the FPS to the output size (its timing_ms "inference" + "sampling"), S2U-Net as the paper defines it,
    and "forward_ms", the ONNX forward pass alone ("inference")."""
    clients = {fmt: httpx.Client(timeout=120.0, limits=httpx.Limits(max_connections=1)) for fmt in bodies}
    network: list[float] = []
    forward: list[float] = []

    def pipeline() -> None:
        result = pipeline_fn()
        timing = getattr(result, "timing_ms", None)
        if timing:
            network.append(timing["inference"] + timing["sampling"])
            forward.append(timing["inference"])

    def request(fmt: str) -> None:
        body, headers = bodies[fmt]
        r = clients[fmt].post(url, content=body, headers=headers)
        if r.status_code != 200:
            raise RuntimeError(f"{fmt} request: expected 200, got {r.status_code}: {r.text[:200]}")

    try:
        fns = {"pipeline_ms": pipeline, **{f"{fmt}_ms": (lambda f=fmt: request(f)) for fmt in bodies}}
        times = time_interleaved(fns, runs)
    finally:
        for c in clients.values():
            c.close()
    out = {"runs": runs, **{k: summarize(v) for k, v in times.items()}}
    if network:  # the timed rounds' calls only (time_interleaved's warm-up calls come first)
        out["network_ms"] = summarize(network[-len(times["pipeline_ms"]):])
        out["forward_ms"] = summarize(forward[-len(times["pipeline_ms"]):])
    return out
