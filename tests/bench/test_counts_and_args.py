"""The bench commands count what they report and refuse bad arguments at once: medians (not means), a cell's odd
answers, the soak's kinds of request that were never really checked, a fuzz finding whose body a mutation emptied,
the profiler's cold run, and a bad value of any option as one usage line (exit status 2) before any work starts.
Local throwaway HTTP servers and monkeypatched work functions; nothing timed."""

from __future__ import annotations

import os
import random
import threading
import time

import numpy as np
import pytest

from bench.stats import summarize
from tests.bench.local_http import local_server


def test_summary_p50_is_the_median_not_the_mean():
    s = summarize([1.0, 2.0, 3.0, 4.0, 100.0])  # mean 22
    assert s["p50"] == 3.0 and s["mean"] == 22.0
    assert summarize([10.0, 10.0, 10.0, 1000.0])["p50"] == 10.0


@pytest.mark.parametrize("args", [["--requests", "0"], ["--requests-10k", "0"], ["--model-runs", "0"],
                                  ["--cell-time", "0"], ["--cell-time", "-1"], ["--cell-time", "nan"],
                                  ["--retry-cap", "-1"], ["--quick", "--requests", "0"]])
def test_bench_refuses_zero_and_negative_values_instead_of_taking_the_default(args, capsys):
    from bench.__main__ import parse_args

    with pytest.raises(SystemExit) as e:
        parse_args(args)
    assert e.value.code == 2 and args[-2] in capsys.readouterr().err
    assert parse_args(["--quick", "--requests", "3", "--retry-cap", "0"]).requests == 3


def test_a_cell_without_200_answers_or_with_4xx_is_a_problem():
    from bench.__main__ import answer_problems

    ok = np.zeros((16, 3), "<f4").tobytes()
    good = {"format": "binary", "status": {"200": 5, "503": 3, "504": 1, "500": 1}}  # 5xx are counted elsewhere
    assert answer_problems(good, (ok, {}), 16) == []
    refused = {"format": "binary", "status": {"413": 6}}
    problems = answer_problems(refused, None, 16)
    assert len(problems) == 2 and "413" in problems[0] and problems[1] == "no 200 answer"
    assert "bytes" in answer_problems(good, (ok[:-12], {}), 16)[0]


def test_run_cell_counts_503s_retry_after_and_unexpected_5xx():
    from bench.load import run_cell

    answers = iter([(503, {"Retry-After": "5"}), 503, 500, 504, 200, 200])
    lock = threading.Lock()

    def status_of(method, path, body):
        if method == "GET":
            return 200
        with lock:
            return next(answers)

    with local_server(status_of) as (port, asked):
        t0 = time.perf_counter()
        cell = run_cell(f"http://127.0.0.1:{port}/complete", b"body", {}, clients=1, requests=4, time_limit_s=30,
                        retry_cap_s=0.05)
        took = time.perf_counter() - t0
    assert cell["status"] == {"200": 2, "500": 1, "503": 2, "504": 1}
    assert cell["attempts"] == 6 and not cell["timed_out"]  # the two 503s did not use the budget of 4
    assert cell["retry_after_missing"] == 1 and cell["unexpected_5xx_count"] == 1 and "500" in cell["unexpected_5xx"][0]
    assert cell["latency_ms"]["n"] == 2 and cell["latency_all_ms"]["n"] == 6  # latency percentiles: 200s only
    assert cell["_first_ok"][0] == b"ok" and cell["throughput_rps"] > 0
    assert took < 4.0  # the Retry-After of 5 s was capped at 0.05 s
    assert sum(m == "POST" for m, _, _ in asked) == 6


def test_run_cell_says_whether_the_attempt_cap_or_the_time_limit_stopped_it():
    """A server answering only 503 stops a cell at its attempt cap (4 x requests + 4 x clients), not its time limit."""
    from bench.load import run_cell

    with local_server(lambda method, path, body: 200 if method == "GET" else 503) as (port, _):
        cell = run_cell(f"http://127.0.0.1:{port}/complete", b"body", {}, clients=1, requests=2, time_limit_s=30,
                        retry_cap_s=0.0)
    assert cell["attempts"] == 4 * 2 + 4 * 1 and cell["attempts_capped"] and not cell["timed_out"]
    with local_server(lambda method, path, body: (time.sleep(0.3), 200)[1] if method == "POST" else 200) as (port, _):
        cell = run_cell(f"http://127.0.0.1:{port}/complete", b"body", {}, clients=1, requests=50, time_limit_s=0.5)
    assert cell["timed_out"] and not cell["attempts_capped"] and cell["status"].get("200", 0) < 50


def _soak_server(expected_of):
    return local_server(lambda method, path, body: 200 if method == "GET" else expected_of(body))


def test_soak_rounds_fail_when_every_request_only_got_503():
    """A 503 is no surprise under load, but a server that answers 503 to everything checked nothing."""
    from bench.soak import GOOD, bad_bodies, soak, soak_problems

    with _soak_server(lambda body: 503) as (port, _):
        res = soak(f"http://127.0.0.1:{port}", os.getpid(), rounds=1, requests=40, clients=2)
    assert res["surprise_count"] == 0 and all(r["ready"] for r in res["rounds"])
    assert res["growth_mb"] is None  # one round: no growth measured (it was 0.0, a pass of the memory check)
    assert res["never_expected"] == sorted([GOOD] + [b[0] for b in bad_bodies()])
    assert any("only 503s" in p for p in soak_problems(res, max_growth_mb=1e9))


def test_soak_rounds_pass_when_every_kind_gets_its_status():
    from bench.clouds import partial_cloud
    from bench.soak import bad_bodies, soak, soak_problems

    expected = {body: status for _, body, _, status in bad_bodies()}
    expected[partial_cloud(2048, seed=2048).astype("<f4").tobytes()] = 200
    with _soak_server(lambda body: expected[body]) as (port, _):
        res = soak(f"http://127.0.0.1:{port}", os.getpid(), rounds=1, requests=40, clients=2)
    assert res["never_expected"] == [] and soak_problems(res, max_growth_mb=1e9) == []
    with _soak_server(lambda body: 500) as (port, _):
        res = soak(f"http://127.0.0.1:{port}", os.getpid(), rounds=1, requests=40, clients=2)
    assert res["surprise_count"] == 40 and soak_problems(res, max_growth_mb=1e9)


def test_fuzz_reports_a_5xx_for_a_body_a_mutation_emptied(monkeypatch):
    """A mutation can cut a body to b"": the finding must still be reported (it was a KeyError on "files")."""
    from starlette.applications import Starlette
    from starlette.responses import JSONResponse
    from starlette.routing import Route

    import bench.fuzz
    import service.app

    async def complete(request):
        body = await request.body()
        return JSONResponse({"ok": True}) if body == b"x" else JSONResponse({"detail": "boom"}, status_code=500)

    app = Starlette(routes=[Route("/complete", complete, methods=["POST"])])

    monkeypatch.setattr(service.app, "create_app", lambda settings: app)
    monkeypatch.setattr(bench.fuzz, "valid_requests", lambda: [("raw", "/complete", {"content": b"x"})])
    monkeypatch.setattr(bench.fuzz, "mutate", lambda rng, data: b"")
    counts, findings = bench.fuzz.fuzz_app(0.2, random.Random(0))
    assert counts[("raw", 500)] >= 1 and findings and findings[0].startswith("raw: 500") and "<- b''" in findings[0]


def test_profile_means_leave_out_the_sessions_cold_first_run():
    from bench.ort_profile import kernel_ms

    runs = [{"cat": "Session", "name": "model_run", "ts": t, "dur": 9} for t in (0, 100, 110)]
    node = [{"cat": "Node", "name": "conv_kernel_time", "ts": t, "dur": d, "args": {"op_name": "Conv"}}
            for t, d in ((1, 90_000), (101, 1000), (111, 3000))]
    by_op, by_node = kernel_ms(runs + node)
    assert by_op == {"Conv": 2.0} and by_node == {"conv": 2.0}  # (1000 + 3000) us / 2 runs
    with pytest.raises(ValueError, match="model_run"):
        kernel_ms(runs[:1] + node)


def _no_work(*args, **kwargs):
    raise AssertionError("started work before checking its arguments")


# (module, the work it would start, bad arguments); each bad value must stop the command at once
BAD_ARGUMENTS = [
    ("bench.gemm", "bench.gemm.layer_times", ["--runs", "0"]),
    ("bench.gemm", "bench.gemm.layer_times", ["--threads", "0"]),
    ("bench.isolated", "bench.isolated.time_isolated", ["--blocks", "0"]),
    ("bench.isolated", "bench.isolated.time_isolated", ["--threads", "1", "0"]),
    ("bench.isolated", "bench.isolated.time_isolated", ["--pause", "-1"]),
    ("bench.ort_profile", "bench.ort_profile.profile", ["m.onnx", "--runs", "0"]),
    ("bench.memory", "bench.memory.measure", ["--threads", "0"]),
    ("bench.memory", "bench.memory.measure", ["--sizes", "0"]),
    ("bench.memory", "bench.memory.measure", ["--models", "not_a_model"]),
    ("bench.layout", "bench.model.torch_module", ["--runs", "0"]),
    ("bench.layout", "bench.model.torch_module", ["--threads", "0"]),
    ("bench.completion_width", "model_core.nets.s2unet.S2UNet", ["--runs", "0"]),
    ("bench.completion_width", "model_core.nets.s2unet.S2UNet", ["--threads", "0"]),
    ("bench.scene", "bench.scene.room", ["--requests", "0"]),
    ("bench.scene", "bench.scene.room", ["--mesh-resolution", "1000"]),
    ("bench.mesh_band", "bench.mesh_band.ScenePipeline", ["--resolution", "0"]),
]


@pytest.mark.parametrize("module, work, args", BAD_ARGUMENTS, ids=[f"{m} {' '.join(a)}" for m, _, a in BAD_ARGUMENTS])
def test_bad_arguments_are_one_usage_line_before_any_work(module, work, args, monkeypatch, capsys):
    import importlib

    main = importlib.import_module(module).main
    monkeypatch.setattr(work, _no_work)
    with pytest.raises(SystemExit) as e:
        main(args)
    err = capsys.readouterr().err.strip().splitlines()
    assert e.value.code == 2 and err[-1].startswith(f"python -m {module}: error: --"), err
