"""Issue 4's targets: the ratios, all from one run, and whether each is met (pure functions over result dicts).

A cell is one HTTP measurement: {"format", "points", "clients", "status", "latency_ms", "throughput_rps", ...}
as written by `bench.load.run_cell` plus its format and size.
"""

from __future__ import annotations

import math

REF_POINTS = 2048
ORT_SPEEDUP_MIN = 3.0
BINARY_OVERHEAD_MAX = 1.15
JSON_OVERHEAD_MAX = 1.5
SCALING_MIN = 1.6
OVERLOAD_CLIENTS = 16
LATENCY_SLACK = 2.0


def find_cell(cells: list[dict], fmt: str, points: int, clients: int) -> dict | None:
    """The cell measured with `fmt`, `points` and `clients`, or None."""
    for c in cells:
        if c["format"] == fmt and c["points"] == points and c["clients"] == clients:
            return c
    return None


def ratio(num: float | None, den: float | None) -> float | None:
    """num / den, or None when either is missing or den is not positive."""
    if num is None or den is None or not math.isfinite(num) or not math.isfinite(den) or den <= 0:
        return None
    return num / den


def _p50(cell: dict | None) -> float | None:
    return None if cell is None else cell["latency_ms"]["p50"]


def _rps(cell: dict | None) -> float | None:
    return None if cell is None else cell["throughput_rps"]


def compute_ratios(model_only: dict, in_turn: dict, cells: list[dict],
                   ref_points: int = REF_POINTS) -> dict[str, float | None]:
    """The targets' ratios at `ref_points` input points (None where a measurement is missing).

    in_turn: `bench.load.overhead_in_turn` at `ref_points` ({"pipeline_ms", "network_ms", "binary_ms", "json_ms"}
    summaries). The overhead targets divide by the network (ONNX forward + FPS to the output size: S2U-Net as the
    paper defines it, FPS being its last stage); the ratios to the whole pipeline and to the forward pass alone are
    there to read beside them.
    """
    pipe = (in_turn.get("pipeline_ms") or {}).get("p50")
    net = (in_turn.get("network_ms") or {}).get("p50")
    fwd = (in_turn.get("forward_ms") or {}).get("p50")
    out = {
        "ort_speedup": ratio(model_only["eager_ms"]["p50"], model_only["ort_ms"]["p50"]),
        "ort_int8_speedup": ratio(model_only["eager_ms"]["p50"], (model_only.get("ort_int8_ms") or {}).get("p50")),
    }
    for fmt in ("binary", "json"):
        e2e = (in_turn.get(f"{fmt}_ms") or {}).get("p50")
        out[f"{fmt}_e2e_over_network"] = ratio(e2e, net)
        out[f"{fmt}_e2e_over_pipeline"] = ratio(e2e, pipe)
        out[f"{fmt}_e2e_over_forward"] = ratio(e2e, fwd)
    for fmt in ("binary", "json"):
        out[f"{fmt}_scaling_4_over_1"] = ratio(_rps(find_cell(cells, fmt, ref_points, 4)),
                                               _rps(find_cell(cells, fmt, ref_points, 1)))
    return out


def latency_bound_ms(p50_one_client: float, capacity: int, max_concurrency: int,
                     slack: float = LATENCY_SLACK) -> float:
    """Bound on an admitted request's latency: it waits behind at most capacity - 1 others, `max_concurrency` at a
    time, so at most ceil(capacity / max_concurrency) service times; times `slack` for the contention of 2 cores."""
    if capacity < 1 or max_concurrency < 1:
        raise ValueError(f"capacity, max_concurrency: expected >= 1, got {capacity}, {max_concurrency}")
    return slack * math.ceil(capacity / max_concurrency) * p50_one_client


def overload_facts(cells: list[dict], capacity: int, max_concurrency: int,
                   clients: int = OVERLOAD_CLIENTS) -> dict:
    """What the heavy cells show: 503s, their Retry-After, other 5xx, transport errors, latency against its bound."""
    heavy = [c for c in cells if c["clients"] == clients]
    n503 = sum(c["status"].get("503", 0) for c in heavy)
    worst = None
    for c in heavy:
        one = _p50(find_cell(cells, c["format"], c["points"], 1))
        p99 = c["latency_ms"]["p99"]
        if one is None or p99 is None:
            continue
        r = p99 / latency_bound_ms(one, capacity, max_concurrency)
        if worst is None or r > worst:
            worst = r
    return {
        "clients": clients,
        "capacity": capacity,
        "expect_503": clients > capacity,
        "count_503": n503,
        "retry_after_missing": sum(c["retry_after_missing"] for c in cells),
        "other_5xx": sum(c["unexpected_5xx_count"] for c in cells),
        "transport_errors": sum(c["transport_error_count"] for c in cells),
        "worst_p99_over_bound": worst,
    }


def _target(tid: str, text: str, value: float | None, op: str, threshold: float) -> dict:
    met = None if value is None else (value >= threshold if op == ">=" else value <= threshold)
    return {"id": tid, "target": text, "value": value, "op": op, "threshold": threshold, "met": met}


def evaluate_targets(ratios: dict[str, float | None], overload: dict) -> list[dict]:
    """One row per target: {id, target, value, op, threshold, met (True / False / None when not measured)}."""
    rows = [
        _target("ort_speedup", "ONNX Runtime vs PyTorch eager speed-up (same S2U-Net, input, threads; fp32 graph)",
                ratios["ort_speedup"], ">=", ORT_SPEEDUP_MIN),
        _target("ort_int8_speedup", "ONNX Runtime vs PyTorch eager speed-up, the same S2U-Net weights quantised "
                "to int8 (export/quantize.py)", ratios.get("ort_int8_speedup"), ">=", ORT_SPEEDUP_MIN),
        _target("binary_overhead", "binary end-to-end median / model-only median (S2U-Net: ONNX forward + FPS to "
                "16384; 1 client, timed in turn)", ratios.get("binary_e2e_over_network"), "<=", BINARY_OVERHEAD_MAX),
        _target("json_overhead", "JSON end-to-end median / model-only median (S2U-Net: ONNX forward + FPS to "
                "16384; 1 client, timed in turn)", ratios.get("json_e2e_over_network"), "<=", JSON_OVERHEAD_MAX),
        _target("scaling", "4-client / 1-client throughput (binary)",
                ratios["binary_scaling_4_over_1"], ">=", SCALING_MIN),
    ]
    n = overload["clients"]
    if overload["expect_503"]:
        saw = float(overload["count_503"] > 0 and overload["retry_after_missing"] == 0)
        rows.append(_target("overload_503", f"{n} clients over an admission capacity of {overload['capacity']}: "
                            "503s seen, all with Retry-After (1 = yes)", saw, ">=", 1.0))
    rows.append(_target("no_other_5xx", "5xx other than 503/504, plus transport errors, in the whole run",
                        float(overload["other_5xx"] + overload["transport_errors"]), "<=", 0.0))
    rows.append(_target("bounded_latency", f"worst p99 at {n} clients / its queue bound (see method)",
                        overload["worst_p99_over_bound"], "<=", 1.0))
    return rows
