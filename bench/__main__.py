"""`python -m bench [--quick] [--out docs/results/bench.json] [--md docs/performance.md]`: see bench/__init__.py."""

from __future__ import annotations

import argparse
import datetime as dt
import functools
import json
import math
import shlex
import sys
import time
from pathlib import Path

from bench._cli import at_least
from bench.clouds import partial_cloud
from bench.load import FORMATS, check_answer, encode_body, overhead_in_turn, run_cell
from bench.model import load_pipeline, ort_vs_eager, time_pipeline
from bench.report import machine_info, render_markdown
from bench.server import Server
from bench.targets import LATENCY_SLACK, REF_POINTS, compute_ratios, evaluate_targets, overload_facts

ROOT = Path(__file__).resolve().parents[1]
SIZES = (50, 500, 2048, 10_000)
QUICK_SIZES = (50, 2048)
CLIENTS = (1, 4, 16)
NUM_POINTS = 16384


def parse_args(argv: list[str]) -> argparse.Namespace:
    p = argparse.ArgumentParser(prog="python -m bench", description=__doc__)
    p.add_argument("--quick", action="store_true", help="a < 1 min smoke run: 2 sizes, few requests and runs")
    p.add_argument("--out", type=Path, default=None,
                   help="results JSON (default docs/results/bench.json; with --quick docs/results/bench-quick.json)")
    p.add_argument("--md", type=Path, default=None,
                   help="markdown report to (re)write (default docs/performance.md; with --quick none)")
    p.add_argument("--models", type=Path, default=ROOT / "models", help="models folder (manifest.json + .onnx)")
    p.add_argument("--threads", type=int, default=1,
                   help="PCS_THREADS of the server, and the threads of the model-only runs (default 1)")
    p.add_argument("--concurrency", type=int, default=2, help="PCS_MAX_CONCURRENCY of the server (default 2)")
    p.add_argument("--queue-size", type=int, default=8, help="PCS_QUEUE_SIZE of the server (default 8)")
    p.add_argument("--requests", type=int, default=None, help="answers per cell (default 50, quick 6)")
    p.add_argument("--requests-10k", type=int, default=None, help="answers per 10,000-point cell (default 25, quick 6)")
    p.add_argument("--cell-time", type=float, default=None, help="time limit of a cell in s (default 15, quick 6)")
    p.add_argument("--model-runs", type=int, default=None,
                   help="timed runs of the model-only parts (default 20, quick 5)")
    p.add_argument("--retry-cap", type=float, default=1.0, help="longest wait on a 503's Retry-After, s")
    a = p.parse_args(argv)
    a.sizes = QUICK_SIZES if a.quick else SIZES
    # `is None`, not `or`: an explicit 0 is refused below, not silently replaced by the default
    if a.requests is None:
        a.requests = 6 if a.quick else 50
    if a.requests_10k is None:
        a.requests_10k = 6 if a.quick else 25
    if a.cell_time is None:
        a.cell_time = 6.0 if a.quick else 15.0
    if a.model_runs is None:
        a.model_runs = 5 if a.quick else 20
    if a.out is None:
        a.out = ROOT / "docs" / "results" / ("bench-quick.json" if a.quick else "bench.json")
    if a.md is None and not a.quick:
        a.md = ROOT / "docs" / "performance.md"
    # (--retry-cap: a client sleeps min(Retry-After, cap) after a 503, so 0 is allowed)
    at_least(p, a, threads=1, concurrency=1, requests=1, requests_10k=1, model_runs=1, queue_size=0, retry_cap=0)
    if not (math.isfinite(a.cell_time) and a.cell_time > 0):
        p.error(f"--cell-time: expected a duration > 0 s, got {a.cell_time:g}")
    if not (a.models / "manifest.json").is_file():  # before minutes of model-only timing, not in the server's log
        p.error(f"--models: no manifest.json in {a.models} (expected the shipped models: manifest.json + .onnx)")
    return a


def answer_problems(cell: dict, first_ok: tuple | None, num_points: int) -> list[str]:
    """What is wrong with a cell's answers (`bench.load.run_cell`'s result with its "format"; `first_ok` its first
    200 answer): answers that are neither 200 nor an overload status (503, 504; 5xx are counted apart, as
    unexpected_5xx), no 200 answer at all, or a first 200 answer that does not hold `num_points` finite points."""
    odd = {k: v for k, v in cell["status"].items() if k not in ("200", "503", "504") and not k.startswith("5")}
    out = [f"{sum(odd.values())} answers neither 200 nor 5xx: {odd}"] if odd else []
    if first_ok is None:
        out.append("no 200 answer")
    else:
        problem = check_answer(cell["format"], first_ok[0], first_ok[1], num_points)
        if problem:
            out.append(problem)
    return out


def log(msg: str) -> None:
    print(f"[bench {time.strftime('%H:%M:%S')}] {msg}", file=sys.stderr, flush=True)


def _rel(path: Path) -> str:
    try:
        return str(path.resolve().relative_to(ROOT))
    except ValueError:
        return str(path)


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    a = parse_args(argv)
    t_all = time.perf_counter()
    clouds = {n: partial_cloud(n, seed=n) for n in a.sizes}
    ref = clouds.get(REF_POINTS, partial_cloud(REF_POINTS, seed=REF_POINTS))
    warnings: list[str] = []
    bad_answers = 0

    log(f"model alone: ONNX Runtime vs PyTorch eager, {REF_POINTS} points, {a.threads} thread(s), "
        f"{a.model_runs} runs")
    model_only = ort_vs_eager(a.models, ROOT, ref, a.threads, a.model_runs)
    int8 = f", ORT int8 p50 {model_only['ort_int8_ms']['p50']:.1f} ms" if "ort_int8_ms" in model_only else ""
    log(f"  ORT p50 {model_only['ort_ms']['p50']:.1f} ms{int8}, eager p50 {model_only['eager_ms']['p50']:.1f} ms "
        f"({model_only['weights']})")
    pipeline = load_pipeline(a.models, a.threads)
    pipe: dict[str, dict] = {}
    in_turn: dict = {}

    # the server runs in the repository root, so a models folder inside it is given relative to it
    env = {"PCS_MODEL_DIR": _rel(a.models), "PCS_THREADS": str(a.threads),
           "PCS_MAX_CONCURRENCY": str(a.concurrency), "PCS_QUEUE_SIZE": str(a.queue_size),
           "PCS_LOG_LEVEL": "WARNING", "OMP_NUM_THREADS": str(a.threads)}
    cells: list[dict] = []
    with Server(env, cwd=ROOT) as srv:
        log(f"server ready at {srv.url} after {srv.startup_s:.1f} s")
        for n in a.sizes:
            # the reference right before the HTTP cells of the same size (the server idles meanwhile), so that
            # a drift in the machine's load hits both sides of the end-to-end ratio alike
            pipe[str(n)] = time_pipeline(pipeline, clouds[n], a.model_runs, NUM_POINTS)
            log(f"  pipeline alone {n:5d} pts: p50 {pipe[str(n)]['p50']:7.1f} ms")
            if n == REF_POINTS:  # the overhead targets' measurement: pipeline and requests in turn, with twice
                # the rounds of the other model-only timings (their ratios' margins are ~10% on a noisy machine)
                in_turn = overhead_in_turn(srv.url + "/complete", {f: encode_body(clouds[n], f) for f in FORMATS},
                                           functools.partial(pipeline.complete, clouds[n], num_points=NUM_POINTS),
                                           2 * a.model_runs)
                log("  in turn: " + ", ".join(f"{k} p50 {v['p50']:.1f}" for k, v in in_turn.items() if k != "runs"))
            for fmt in FORMATS:
                body, headers = encode_body(clouds[n], fmt)
                for c in CLIENTS:
                    # every client sends at least once, so C clients really are C requests at once
                    budget = max(c, a.requests_10k if n >= 10_000 else a.requests)
                    cell = run_cell(srv.url + "/complete", body, headers, c, budget, a.cell_time, a.retry_cap)
                    first = cell.pop("_first_ok")
                    cell = {"format": fmt, "points": n, "body_bytes": len(body), **cell}
                    for problem in answer_problems(cell, first, NUM_POINTS):
                        bad_answers += 1
                        warnings.append(f"{fmt} {n} pts {c} clients: {problem}")
                    lat = cell["latency_ms"]
                    log(f"  {fmt:6s} {n:5d} pts {c:2d} clients: p50 {lat['p50'] or 0:7.1f} ms "
                        f"p99 {lat['p99'] or 0:7.1f} ms {cell['throughput_rps']:5.2f} req/s {cell['status']}")
                    if cell["unexpected_5xx_count"] or cell["transport_error_count"]:
                        msg = (f"{fmt} {n} pts {c} clients: {cell['unexpected_5xx_count']} unexpected 5xx "
                               f"{cell['unexpected_5xx'][:3]}, {cell['transport_error_count']} transport errors "
                               f"{cell['transport_errors'][:3]}")
                        warnings.append(msg)
                        log("!!! " + msg)
                    if cell["timed_out"]:
                        warnings.append(f"{fmt} {n} pts {c} clients: hit the {a.cell_time:g} s cell limit")
                    if cell.get("attempts_capped"):
                        warnings.append(f"{fmt} {n} pts {c} clients: stopped at the attempt cap (mostly 503s)")
                    cells.append(cell)
        server = {"env": env, "capacity": a.concurrency + a.queue_size, "startup_s": srv.startup_s,
                  "command": " ".join(srv.command[1:])}

    ratios = compute_ratios(model_only, in_turn, cells, REF_POINTS)
    overload = overload_facts(cells, a.concurrency + a.queue_size, a.concurrency)
    targets = evaluate_targets(ratios, overload)
    results = {
        "meta": {"date": dt.datetime.now(dt.UTC).strftime("%Y-%m-%d %H:%M:%S UTC"),
                 "command": "python -m bench" + "".join(" " + shlex.quote(x) for x in argv),
                 "machine": machine_info(), "server": server, "quick": a.quick, "sizes": list(a.sizes),
                 "clients": list(CLIENTS), "requests": a.requests, "requests_10k": a.requests_10k,
                 "cell_time_s": a.cell_time, "retry_cap_s": a.retry_cap, "num_points": NUM_POINTS,
                 "ref_points": REF_POINTS, "latency_slack": LATENCY_SLACK, "json_out": _rel(a.out),
                 "duration_s": time.perf_counter() - t_all},
        "model_only": model_only, "pipeline_ms": pipe, "overhead_in_turn": in_turn, "http": cells,
        "ratios": ratios, "overload": overload,
        "targets": targets, "warnings": warnings,
    }
    a.out.parent.mkdir(parents=True, exist_ok=True)
    a.out.write_text(json.dumps(results, indent=2) + "\n")
    log(f"wrote {a.out}")
    if a.md is not None:
        a.md.parent.mkdir(parents=True, exist_ok=True)
        a.md.write_text(render_markdown(results))
        log(f"wrote {a.md}")
    for t in targets:
        v = "-" if t["value"] is None else f"{t['value']:.2f}"
        log(f"target {t['id']:16s} {v:>7s} {t['op']} {t['threshold']:g}: "
            f"{ {True: 'met', False: 'MISSED', None: 'not measured'}[t['met']] }")
    log(f"done in {results['meta']['duration_s']:.0f} s")
    bad = overload["other_5xx"] + overload["transport_errors"] + bad_answers
    return 2 if bad else 0


if __name__ == "__main__":
    sys.exit(main())
