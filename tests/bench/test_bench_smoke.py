"""The benchmark's pure helpers: statistics, target logic, markdown, bodies. No server, nothing timed."""

from __future__ import annotations

import json
import time
from pathlib import Path

import numpy as np
import pytest

from bench.__main__ import parse_args
from bench.clouds import SEMI_AXES, partial_cloud
from bench.load import check_answer, encode_body
from bench.report import cpu_flags, cpu_model, fmt_num, render_markdown
from bench.server import free_port, server_env
from bench.stats import percentile, summarize, throughput
from bench.targets import (
    compute_ratios,
    evaluate_targets,
    find_cell,
    latency_bound_ms,
    overload_facts,
    ratio,
)


def naive_percentile(values, q):
    """Linear interpolation between order statistics, written out."""
    xs = sorted(values)
    pos = (len(xs) - 1) * q / 100
    lo = int(np.floor(pos))
    hi = min(lo + 1, len(xs) - 1)
    return xs[lo] + (xs[hi] - xs[lo]) * (pos - lo)


@pytest.mark.parametrize("q", [0, 50, 95, 99, 100])
def test_percentile_matches_naive_reference(q):
    values = np.random.default_rng(3).exponential(100.0, size=57).tolist()
    assert percentile(values, q) == pytest.approx(naive_percentile(values, q))


def test_percentile_refuses_bad_input():
    with pytest.raises(ValueError, match="values: expected at least one sample"):
        percentile([], 50)
    with pytest.raises(ValueError, match="values: expected finite"):
        percentile([1.0, float("nan")], 50)
    with pytest.raises(ValueError, match=r"q: expected a percentile in \[0, 100\]"):
        percentile([1.0], 101)


def test_summarize_orders_statistics_and_handles_no_samples():
    s = summarize([5.0, 1.0, 3.0, 2.0, 4.0])
    assert s["n"] == 5 and s["p50"] == 3.0 and s["min"] == 1.0 and s["max"] == 5.0
    assert s["min"] <= s["p50"] <= s["p95"] <= s["p99"] <= s["max"]
    empty = summarize([])
    assert empty["n"] == 0 and empty["p50"] is None and empty["p99"] is None


def test_throughput():
    assert throughput(30, 10.0) == 3.0
    with pytest.raises(ValueError, match="wall_s: expected a positive duration"):
        throughput(3, 0.0)
    with pytest.raises(ValueError, match="completed: expected a count >= 0"):
        throughput(-1, 1.0)


def _cell(fmt, points, clients, p50, rps, status=None, p99=None, other=0, transport=0, missing=0):
    return {"format": fmt, "points": points, "clients": clients, "status": status or {"200": 10},
            "latency_ms": {"p50": p50, "p95": p50, "p99": p99 if p99 is not None else p50},
            "throughput_rps": rps, "retry_after_missing": missing, "unexpected_5xx_count": other,
            "transport_error_count": transport, "timed_out": False}


def _run(**over):
    cells = [
        _cell("binary", 2048, 1, 110.0, 9.0), _cell("binary", 2048, 4, 220.0, 16.2),
        _cell("binary", 2048, 16, 500.0, 16.0, {"200": 40, "503": 12}, p99=900.0),
        _cell("json", 2048, 1, 140.0, 7.0), _cell("json", 2048, 4, 260.0, 12.0),
        _cell("json", 2048, 16, 600.0, 12.0, {"200": 40, "503": 9}, p99=1000.0),
    ]
    model_only = {"ort_ms": {"p50": 50.0}, "ort_int8_ms": {"p50": 40.0}, "eager_ms": {"p50": 200.0}}
    in_turn = {"runs": 20, "pipeline_ms": {"p50": 104.0, "p95": 105.0}, "network_ms": {"p50": 100.0, "p95": 101.0},
               "forward_ms": {"p50": 60.0, "p95": 61.0}, "binary_ms": {"p50": 108.0, "p95": 112.0},
               "json_ms": {"p50": 130.0, "p95": 150.0}}  # not the cells' 1-client p50s: the ratios come from here
    for k, v in over.items():
        if k == "model_only":
            model_only = v
        elif k == "cells":
            cells = v
    return model_only, in_turn, cells


def test_ratios_and_targets_met():
    model_only, in_turn, cells = _run()
    r = compute_ratios(model_only, in_turn, cells)
    assert r["ort_speedup"] == pytest.approx(4.0) and r["ort_int8_speedup"] == pytest.approx(5.0)
    # the overhead targets divide by the model (forward + FPS); the pipeline and forward ratios are for reading
    assert r["binary_e2e_over_network"] == pytest.approx(1.08) and r["json_e2e_over_network"] == pytest.approx(1.30)
    assert r["binary_e2e_over_pipeline"] == pytest.approx(108 / 104)
    assert r["json_e2e_over_forward"] == pytest.approx(130 / 60)
    assert r["binary_scaling_4_over_1"] == pytest.approx(1.8)
    ov = overload_facts(cells, capacity=10, max_concurrency=2)
    assert ov["count_503"] == 21 and ov["expect_503"]
    # bound = 2 * ceil(10 / 2) * p50(1 client): binary 1100 ms, json 1400 ms
    assert ov["worst_p99_over_bound"] == pytest.approx(900.0 / 1100.0)
    rows = evaluate_targets(r, ov)
    assert {t["id"] for t in rows} == {"ort_speedup", "ort_int8_speedup", "binary_overhead", "json_overhead", "scaling",
                                       "overload_503", "no_other_5xx", "bounded_latency"}
    assert all(t["met"] is True for t in rows), rows
    by_id = {t["id"]: t for t in rows}
    assert by_id["binary_overhead"]["value"] == pytest.approx(1.08) and by_id["json_overhead"]["value"] == 1.3


def test_targets_missed_and_not_measured():
    slow_ort = {"ort_ms": {"p50": 100.0}, "eager_ms": {"p50": 150.0}}
    model_only, in_turn, cells = _run(model_only=slow_ort)
    cells = [c for c in cells if not (c["format"] == "binary" and c["clients"] == 4)]
    cells[0]["unexpected_5xx_count"] = 1
    for c in cells:
        c["status"].pop("503", None)
    r = compute_ratios(model_only, in_turn, cells)
    rows = {t["id"]: t for t in evaluate_targets(r, overload_facts(cells, 10, 2))}
    assert rows["ort_speedup"]["met"] is False
    assert rows["ort_int8_speedup"]["met"] is None  # no int8 model shipped: not measured, not met
    assert rows["scaling"]["met"] is None and rows["scaling"]["value"] is None
    assert rows["overload_503"]["met"] is False
    assert rows["no_other_5xx"]["met"] is False


def test_no_503_target_when_capacity_holds_every_client():
    _, _, cells = _run()
    rows = evaluate_targets(compute_ratios(*_run()), overload_facts(cells, capacity=32, max_concurrency=2))
    assert "overload_503" not in {t["id"] for t in rows}


def test_small_helpers():
    _, _, cells = _run()
    assert find_cell(cells, "json", 2048, 4)["throughput_rps"] == 12.0
    assert find_cell(cells, "json", 50, 4) is None
    assert ratio(1.0, 0.0) is None and ratio(None, 1.0) is None and ratio(3.0, 2.0) == 1.5
    assert latency_bound_ms(100.0, capacity=10, max_concurrency=2) == 1000.0
    assert latency_bound_ms(100.0, capacity=3, max_concurrency=2, slack=1.0) == 200.0
    with pytest.raises(ValueError, match="capacity, max_concurrency"):
        latency_bound_ms(1.0, 0, 1)
    assert fmt_num(None) == "-" and fmt_num(3) == "3" and fmt_num(1.234, 2) == "1.23"


def test_time_interleaved_calls_each_function_in_turn():
    from bench.model import time_interleaved

    calls = []
    naps = {"a": 0.001, "b": 0.004}  # seconds each call sleeps: its wall time (ms) is at least that

    def nap(k: str) -> None:
        calls.append(k)
        time.sleep(naps[k])

    times = time_interleaved({"a": lambda: nap("a"), "b": lambda: nap("b")}, runs=3, warmup=1)
    assert calls == ["a", "b"] + ["a", "b", "b", "a", "a", "b"]  # warm-up, then rotated rounds
    assert set(times) == {"a", "b"} and all(len(v) == 3 for v in times.values())
    for k, v in times.items():  # milliseconds, timing the call itself (generous upper bound: a loaded machine)
        assert all(1e3 * naps[k] * 0.99 <= t < 1e3 * naps[k] + 2000 for t in v), (k, v)
    with pytest.raises(ValueError, match="runs: expected >= 1"):
        time_interleaved({"a": lambda: None}, runs=0)


def test_cpu_model():
    text = "processor\t: 0\nvendor_id\t: GenuineIntel\nmodel name\t: Intel(R) Xeon(R) CPU @ 2.20GHz\n"
    assert cpu_model(text) == "Intel(R) Xeon(R) CPU @ 2.20GHz"
    assert cpu_model("processor : 0\n") == "unknown"
    amd = ("processor\t: 0\ncpu family\t: 23\nmodel\t\t: 49\nmodel name\t: AMD EPYC\nstepping\t: 0\n"
           "processor\t: 1\nmodel\t: 1\n")
    assert cpu_model(amd) == "AMD EPYC (cpu family 23, model 49, stepping 0)"  # the first processor's ids
    flags = "flags\t\t: fpu sse avx2 avx512f amx_int8 amx_tile\nflags : avx512_vnni\n"
    assert cpu_flags(flags) == ["avx2", "amx_int8"]  # the first flags line, in the order asked for
    assert cpu_flags("processor : 0\n") == []


def _results():
    model_only, in_turn, cells = _run()
    model_only = {"version": "1", "input_points": 2048, "threads": 1, "runs": 20, "weights": "checkpoint x",
                  "max_abs_diff": 1e-7, "ort_ms": {"p50": 50.0, "p95": 52.0, "min": 49.0},
                  "ort_int8_ms": {"p50": 40.0, "p95": 41.0, "min": 39.0},
                  "eager_ms": {"p50": 200.0, "p95": 210.0, "min": 190.0},
                  "int8": {"file": "s2unet_int8.onnx", "mean_abs_diff": 1e-3}}
    ratios = compute_ratios(model_only, in_turn, cells)
    ov = overload_facts(cells, 10, 2)
    return {
        "meta": {"date": "2026-01-01 00:00:00 UTC", "command": "python -m bench", "json_out": "docs/results/b.json",
                 "machine": {"cpu": "Test CPU", "int8_flags": ["avx2"], "usable_cores": 2, "logical_cores": 2,
                             "os": "Linux",
                             "load_average": [0.1, 0.2, 0.3], "python": "3.11.7",
                             "packages": {"onnxruntime": "1.23.2", "torch": "2.13.0"}},
                 "server": {"env": {"PCS_THREADS": "1"}, "capacity": 10, "startup_s": 2.0},
                 "ref_points": 2048, "num_points": 16384, "requests": 40, "requests_10k": 20, "cell_time_s": 20.0,
                 "retry_cap_s": 1.0, "latency_slack": 2.0},
        "model_only": model_only, "pipeline_ms": {"2048": {"p50": 100.0, "p95": 101.0, "p99": 102.0}},
        "overhead_in_turn": in_turn, "http": cells, "ratios": ratios, "overload": ov,
        "targets": evaluate_targets(ratios, ov), "warnings": ["something odd"],
    }


def test_render_markdown_has_every_section_and_is_deterministic():
    res = _results()
    md = render_markdown(res)
    assert md.startswith("# Performance\n") and md.endswith("\n")
    for heading in ("## Targets", "## Server settings", "## Model alone", "## POST /complete, binary",
                    "## POST /complete, JSON", "## Method"):
        assert heading in md
    assert "Test CPU" in md and "int8 instructions: avx2" in md
    assert "onnxruntime 1.23.2" in md and "`python -m bench`" in md
    assert "| ONNX Runtime, int8 | 40.0 |" in md and "s2unet_int8.onnx" in md
    assert "something odd" in md and "| `PCS_THREADS` | `1` |" in md
    assert md.count("| met |") == len(res["targets"])
    # one row per cell in the HTTP tables
    assert md.count("| 2048 | 16 |") == 2
    # e2e over forward, model (forward + FPS: the targets' reference) and pipeline
    assert "| POST /complete, binary | 108.0 | 112.0 | 1.80 | 1.08 | 1.04 |" in md and "timed in turn" in md
    assert render_markdown(res) == md


def test_bodies_and_answer_checks():
    pts = partial_cloud(50, seed=1)
    body, headers = encode_body(pts, "binary")
    assert headers["Content-Type"] == headers["Accept"] == "application/octet-stream"
    assert np.array_equal(np.frombuffer(body, dtype="<f4").reshape(-1, 3), pts)
    body, headers = encode_body(pts, "json")
    assert np.allclose(json.loads(body)["points"], pts, atol=1e-6)
    with pytest.raises(ValueError, match="fmt: expected one of"):
        encode_body(pts, "xml")
    out = np.zeros((16, 3), dtype="<f4")
    assert check_answer("binary", out.tobytes(), {}, 16) is None
    assert "bytes" in check_answer("binary", out.tobytes()[:-12], {}, 16)
    assert check_answer("json", json.dumps({"points": out.tolist()}).encode(), {}, 16) is None
    assert "shape" in check_answer("json", json.dumps({"points": out[:3].tolist()}).encode(), {}, 16)


def test_partial_cloud_is_seeded_and_in_the_canonical_box():
    a, b = partial_cloud(500, seed=7), partial_cloud(500, seed=7)
    assert a.shape == (500, 3) and a.dtype == np.float32 and np.array_equal(a, b)
    assert not np.array_equal(a, partial_cloud(500, seed=8))
    np.testing.assert_allclose(((a / np.asarray(SEMI_AXES)) ** 2).sum(axis=1), 1.0, atol=1e-6)  # on the ellipsoid
    assert (a[:, 2] > -0.05).all()  # the visible half
    assert a[:, 2].min() < -0.04 and a[:, 2].max() > 0.9 * SEMI_AXES[2]  # all of it
    with pytest.raises(ValueError, match="n: expected an integer >= 1"):
        partial_cloud(0)


def test_server_env_and_port():
    env = server_env({"PCS_THREADS": "1"}, base={"PATH": "/bin"})
    assert env == {"PATH": "/bin", "PCS_THREADS": "1"}
    with pytest.raises(ValueError, match="settings: expected PCS_"):
        server_env({"HOME": "/"}, base={})
    assert 0 < free_port() < 65536


def test_parse_args_defaults():
    full, quick = parse_args([]), parse_args(["--quick"])
    assert full.sizes == (50, 500, 2048, 10_000) and full.md.name == "performance.md"
    assert full.out.name == "bench.json" and full.requests == 50 and full.model_runs >= 20
    assert quick.md is None and quick.out.name == "bench-quick.json" and len(quick.sizes) == 2
    assert parse_args(["--threads", "2", "--concurrency", "1"]).threads == 2
    with pytest.raises(SystemExit):
        parse_args(["--threads", "0"])


def test_state_dict_from_onnx_follows_identity_aliases(tmp_path):
    onnx = pytest.importorskip("onnx")
    from onnx import TensorProto, helper, numpy_helper

    from model_core.nets.onnx_weights import state_dict_from_onnx

    w = numpy_helper.from_array(np.array([0.5], dtype=np.float32), name="up0.gamma")
    graph = helper.make_graph(
        [helper.make_node("Identity", ["up0.gamma"], ["up1.gamma"]),
         helper.make_node("Mul", ["x", "up0.gamma"], ["y0"]), helper.make_node("Mul", ["y0", "up1.gamma"], ["y"])],
        "g", [helper.make_tensor_value_info("x", TensorProto.FLOAT, [1])],
        [helper.make_tensor_value_info("y", TensorProto.FLOAT, [1])], initializer=[w])
    path = tmp_path / "m.onnx"
    onnx.save(helper.make_model(graph), str(path))
    template = {"up0.gamma": np.zeros(1), "up1.gamma": np.zeros(1)}
    out = state_dict_from_onnx(path, template)
    assert out["up0.gamma"][0] == out["up1.gamma"][0] == 0.5
    with pytest.raises(ValueError, match=r"onnx_path: no initializer .* \['up2.gamma'\]"):
        state_dict_from_onnx(path, {**template, "up2.gamma": np.zeros(1)})
    with pytest.raises(ValueError, match="up0.gamma"):
        state_dict_from_onnx(path, {"up0.gamma": np.zeros(2)})


def test_time_runs_calls_warmup_then_runs():
    from bench.model import time_runs

    calls = []
    times = time_runs(lambda: (calls.append(1), time.sleep(0.002)), runs=4, warmup=2)
    assert len(calls) == 6 and len(times) == 4
    assert all(2.0 * 0.99 <= t < 2.0 + 2000 for t in times), times  # ms of a 2 ms call
    with pytest.raises(ValueError, match="runs: expected >= 1"):
        time_runs(lambda: None, runs=0)


@pytest.mark.filterwarnings("ignore::DeprecationWarning")
def test_completion_width_reports_each_width_and_pcn_with_its_parameter_count(capsys):
    """One row per network, labelled by its config and with that config's parameter count; two calls (six exported
    networks) cover the width sweep and a grown stage-4 layout. The times themselves are not checked here."""
    from bench.completion_width import main
    from model_core.nets.pcn import PCN
    from model_core.nets.s2unet import S2UNet, S2UNetConfig

    def rows() -> dict[str, tuple[str, float]]:
        lines = [ln for ln in capsys.readouterr().out.splitlines() if ln.startswith(("| S2U", "| PCN"))]
        cells = [ln.strip("| ").split(" | ") for ln in lines]
        assert all(len(c) == 3 for c in cells), lines
        return {name: (params, float(ms)) for name, params, ms in cells}

    def millions(net) -> str:
        return f"{sum(p.numel() for p in net.parameters()) / 1e6:.2f}"

    pcn = millions(PCN())
    assert main(["--runs", "1", "--points", "64", "--threads", "1"]) == 0
    got = rows()
    want = {f"S2U-Net, C = {c}": millions(S2UNet(S2UNetConfig(channels=c, refine=512))) for c in (64, 96, 128)}
    assert list(got) == [*want, "PCN"]
    assert {k: v[0] for k, v in got.items()} == {**want, "PCN": pcn}
    assert all(0 < ms < 60_000 for _, ms in got.values())
    assert main(["--runs", "1", "--points", "64", "--threads", "1", "--fold-head", "16"]) == 0
    got = rows()
    grown = S2UNet(S2UNetConfig(refine=512, head_context=512, fold_head=16))
    assert {k: v[0] for k, v in got.items()} == {"S2U-Net, stage 4 + fold head 16": millions(grown), "PCN": pcn}
    assert main(["--runs", "1", "--points", "64", "--threads", "1", "--local-input", "8", "16"]) == 0
    got = rows()
    want = {f"S2U-Net, stage 4 + observed points {w}": millions(S2UNet(S2UNetConfig(refine=512, head_context=512,
                                                                                     local_input=w)))
            for w in (8, 16)}
    assert {k: v[0] for k, v in got.items()} == {**want, "PCN": pcn} and len(set(want.values())) == 2



def test_gemm_ceiling_times_the_layer_in_three_runtimes():
    pytest.importorskip("torch")
    from bench.gemm import layer_times

    r = layer_times(points=64, threads=1, runs=2)
    assert r["points"] == 64 and abs(r["gmac"] - 512 * 1024 * 64 / 1e9) < 1e-12
    for k in ("eager_ms", "ort_fp32_ms", "ort_int8_ms"):
        assert r[k] > 0, k
    assert r["eager_over_ort_int8"] == pytest.approx(r["eager_ms"] / r["ort_int8_ms"], rel=1e-2)
    with pytest.raises(ValueError, match="points, threads, runs"):
        layer_times(points=0)


def test_overhead_in_turn_alternates_pipeline_and_requests():
    from bench.load import overhead_in_turn
    from tests.bench.local_http import local_server

    calls: list[str] = []

    def answer(method: str, path: str, body: bytes) -> int:  # each request in turn, before its answer goes out
        calls.append(body.decode())
        return 500 if body == b"fail" else 200

    with local_server(answer) as (port, _):
        url = f"http://127.0.0.1:{port}/complete"
        bodies = {"binary": (b"binary", {}), "json": (b"json", {})}
        out = overhead_in_turn(url, bodies, lambda: calls.append("pipeline"), runs=3)
        # 2 warm-up rounds, then 3 timed ones, each starting one further along
        p, b, j = "pipeline", "binary", "json"
        assert calls == [p, b, j] * 3 + [b, j, p, j, p, b]
        assert out["runs"] == 3 and set(out) == {"runs", "pipeline_ms", "binary_ms", "json_ms"}
        assert out["binary_ms"]["p50"] > 0
        with pytest.raises(RuntimeError, match="binary request: expected 200, got 500"):
            overhead_in_turn(url, {"binary": (b"fail", {})}, lambda: None, runs=1)
        # a pipeline returning its timings: the model (forward + FPS) and the forward pass of the timed calls only
        from types import SimpleNamespace

        timings = iter([{"inference": 1000.0, "sampling": 1000.0}] * 2  # the warm-up calls, left out
                       + [{"inference": 50.0 + i, "sampling": 20.0, "fidelity": 3.0} for i in range(3)])
        out = overhead_in_turn(url, {"binary": (b"binary", {})}, lambda: SimpleNamespace(timing_ms=next(timings)),
                               runs=3)
        assert out["network_ms"]["p50"] == 71.0 and out["forward_ms"]["p50"] == 51.0


def test_decode_bench_decodes_every_format_to_the_same_cloud():
    from bench.decode import bodies, decode_times
    from service import codecs

    formats = bodies(16)
    clouds = [codecs.decode_file(b, d[5:], 16) if d.startswith("file:")
              else (codecs.decode_json(b, 16).points if d == "json" else getattr(codecs, f"decode_{d}")(b, 16))
              for d, b in formats.values()]
    for cloud in clouds:  # text formats carry 4 decimals
        assert cloud.shape == (16, 3) and np.allclose(cloud, clouds[1], atol=6e-5)
    rows = decode_times(sizes=(16,), runs=1)
    assert [r["format"] for r in rows] == list(formats) and all(r["median_ms"] > 0 for r in rows)



def test_fuzz_mutations_are_seeded_and_change_the_input():
    import random

    from bench.fuzz import mutate, valid_files

    data = valid_files()["ply ascii"][0]
    a = [mutate(random.Random(3), data) for _ in range(2)]
    assert a[0] == a[1]  # the same seed, the same damage
    assert all(mutate(random.Random(s), data) != data for s in range(20))


def test_fuzz_readers_counts_every_outcome_and_finds_nothing_in_the_fixed_readers():
    import random

    from bench.fuzz import fuzz_readers, main, valid_files

    counts, findings = fuzz_readers(1.0, random.Random(0))
    assert findings == []
    assert {name for name, _ in counts} <= set(valid_files()) and sum(counts.values()) > 100
    assert {outcome for _, outcome in counts} <= {"read", "ValueError"}
    with pytest.raises(SystemExit):
        main(["--seconds", "0"])


def test_fuzz_query_damage_changes_options_and_keeps_the_body():
    import random

    from bench.fuzz import _request_with_damaged_options, valid_requests

    rng = random.Random(0)
    for _, _, kwargs in valid_requests():
        damaged = _request_with_damaged_options(rng, kwargs)
        assert damaged["params"] != kwargs.get("params")
        assert damaged.get("content") == kwargs.get("content") and damaged.get("files") == kwargs.get("files")


@pytest.mark.skipif(not Path("/proc/self/clear_refs").exists(), reason="needs Linux's peak-RSS reset")
def test_one_completion_request_stays_under_the_memory_target():
    """The shipped S2U-Net, cold, at its largest model input (4096 points after the input cap): the whole process's
    peak during the request stays far under issue 3's 1.5 GB, and the request itself allocates something."""
    from bench.memory import TARGET_MB, measure
    from tests.conftest import ROOT

    r = measure(ROOT / "models", "s2unet", 4096, 1)
    assert 0 < r["request_mb"] < r["peak_mb"] < TARGET_MB
    assert r["later_peak_mb"] < TARGET_MB


def test_protocol_bench_times_four_routes_that_agree(capsys):
    """`python -m bench.protocol` on a small cloud: one row per route, ratios to /complete, and it refuses bad
    arguments before starting a server."""
    pytest.importorskip("tritonclient.http")
    from bench.protocol import main

    with pytest.raises(SystemExit):
        main(["--runs", "0"])
    assert main(["--points", "64", "--num-points", "256", "--runs", "2", "--threads", "1"]) == 0
    out = capsys.readouterr().out
    assert "all four answers identical" in out
    rows = [ln.strip("| ").split(" | ") for ln in out.splitlines() if ln.startswith(("| POST", "| infer"))]
    assert [r[0] for r in rows] == ["POST /complete, octet-stream", "infer, binary tensors", "infer, JSON tensors",
                                    "infer, tritonclient (binary)"]
    assert rows[0][2] == "1.00" and all(float(r[1]) > 0 for r in rows)


def test_synth_bench_times_each_step_once_per_seed(capsys):
    """bench.synth calls each step once per seed, in order, and prints one row per step; 0 seeds is refused."""
    from bench.synth import main, time_each

    seen = []

    def nap(seed: int) -> None:  # seed milliseconds long: each time is at least that (no upper bound: a busy machine)
        seen.append(seed)
        time.sleep(seed / 1e3)

    ms = time_each(nap, [30, 10, 20])
    assert seen == [30, 10, 20] and len(ms) == 3
    assert all(t >= 0.99 * s for t, s in zip(ms, seen, strict=True)), ms  # milliseconds of each call, in order
    with pytest.raises(SystemExit) as e:
        main(["--cars", "0"])
    assert e.value.code == 2 and "--cars" in capsys.readouterr().err
    assert main(["--cars", "1", "--scenes", "1"]) == 0
    rows = [ln.strip("| ").split(" | ") for ln in capsys.readouterr().out.splitlines()[2:]]
    assert [r[0].split(" (")[0] for r in rows] == ["vehicle mesh", "car example", "room"]
    assert all(r[1] == "1" and float(r[2]) > 0 for r in rows)


def test_queue_poll_measures_both_schedules_and_refuses_bad_counts(capsys):
    """`python -m bench.queue_poll`: one row per number of waiting requests, a CPU share for each schedule."""
    from bench.queue_poll import main

    assert main(["--waiting", "3", "--seconds", "0.5", "--warmup", "0.2"]) == 0
    rows = [ln for ln in capsys.readouterr().out.splitlines() if ln.startswith("| 3 |")]
    assert len(rows) == 1
    shares = [float(x) for x in rows[0].strip("|").split("|")[1:]]
    assert len(shares) == 2 and all(0 <= s < 2 for s in shares)
    for bad in (["--waiting", "0"], ["--seconds", "0"], ["--warmup", "nan"]):
        with pytest.raises(SystemExit):
            main(bad)
