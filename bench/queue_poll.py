"""`python -m bench.queue_poll`: what waiting requests' hang-up checks cost the event loop.

Holds the queue's only slot and lets N requests wait for it, each asking whether its client is still there
the way the routes do (Starlette's `Request.is_disconnected` on a connection that stays open). Prints the CPU
share of the process over a measured window (after a warm-up that lets the back-off reach its cap), for a fixed
0.1 s interval (`poll_max_s = poll_s`, the behaviour until 2026-12-25) and for the service's default back-off
(0.1 s doubling to 1 s).

    python -m bench.queue_poll [--waiting 8 100 500] [--seconds 5] [--warmup 3]
"""

from __future__ import annotations

import argparse
import asyncio
import sys
import time

from bench._cli import at_least
from bench.report import machine_info


async def _cpu_share(waiting: int, poll_s: float, poll_max_s: float, seconds: float, warmup: float) -> float:
    from starlette.requests import Request

    from service.metrics import Metrics
    from service.runtime import InferenceQueue

    queue = InferenceQueue(1, waiting, 3600.0, 1, Metrics(), poll_s=poll_s, poll_max_s=poll_max_s)
    never = asyncio.Event()

    async def receive() -> dict:  # a client that neither sends nor hangs up
        await never.wait()
        return {"type": "http.disconnect"}

    await queue._slots.acquire()  # the only slot is taken for the whole run
    tasks = []
    for _ in range(waiting):
        request = Request({"type": "http", "method": "POST", "path": "/complete", "headers": []}, receive)
        ticket = queue.admit(request.is_disconnected)
        tasks.append(asyncio.ensure_future(ticket.run(lambda: None)))
    await asyncio.sleep(warmup)
    cpu0, wall0 = time.process_time(), time.perf_counter()
    await asyncio.sleep(seconds)
    share = (time.process_time() - cpu0) / (time.perf_counter() - wall0)
    for task in tasks:
        task.cancel()
    await asyncio.gather(*tasks, return_exceptions=True)
    queue._slots.release()
    queue.close()
    return share


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m bench.queue_poll", description=__doc__.splitlines()[0])
    p.add_argument("--waiting", type=int, nargs="+", default=[8, 100, 500])
    p.add_argument("--seconds", type=float, default=5.0)
    p.add_argument("--warmup", type=float, default=3.0)
    a = p.parse_args(argv)
    at_least(p, a, waiting=1, seconds=0.5, warmup=0)
    print(f"{machine_info()['cpu']}; {a.warmup:g} s warm-up, then {a.seconds:g} s measured\n")
    print("| requests waiting | fixed 0.1 s: CPU share of a core | back-off 0.1 -> 1 s: CPU share of a core |")
    print("|---|---|---|")
    for n in a.waiting:
        fixed = asyncio.run(_cpu_share(n, 0.1, 0.1, a.seconds, a.warmup))
        backoff = asyncio.run(_cpu_share(n, 0.1, 1.0, a.seconds, a.warmup))
        print(f"| {n} | {fixed:.3f} | {backoff:.3f} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
