"""Prometheus metrics of one app instance (own registry, so several apps can live in one process)."""

from __future__ import annotations

from dataclasses import dataclass, field

from prometheus_client import CollectorRegistry, Counter, Gauge, Histogram

_LATENCY_BUCKETS = (0.005, 0.01, 0.025, 0.05, 0.1, 0.2, 0.3, 0.5, 0.75, 1.0, 1.5, 2.5, 5.0, 10.0, 30.0, 60.0)


@dataclass
class Metrics:
    registry: CollectorRegistry = field(default_factory=CollectorRegistry)

    def __post_init__(self) -> None:
        r = self.registry
        self.requests = Counter("pcs_requests_total", "HTTP requests by route, method and status",
                                ["route", "method", "status"], registry=r)
        self.latency = Histogram("pcs_request_duration_seconds", "HTTP request latency by route",
                                 ["route"], buckets=_LATENCY_BUCKETS, registry=r)
        self.inference = Histogram("pcs_inference_duration_seconds", "time in the completion pipeline by model",
                                   ["model"], buckets=_LATENCY_BUCKETS, registry=r)
        self.queue_depth = Gauge("pcs_queue_depth", "admitted requests not running yet: waiting for an inference "
                                 "slot or still uploading their body", registry=r)
        self.in_flight = Gauge("pcs_inference_in_flight", "inferences running now", registry=r)
        self.http_in_flight = Gauge("pcs_http_requests_in_flight", "HTTP requests being served now", registry=r)
        self.rejected = Counter("pcs_rejected_total", "requests the queue did not answer: queue_full, timeout, "
                                "client_gone", ["reason"], registry=r)
        # up to PCS_MAX_SCENE_POINTS' default: every scene over 200,000 points fell in +Inf alone
        self.points_in = Histogram("pcs_input_points", "points per input cloud or scene",
                                   buckets=(1, 16, 64, 256, 1024, 2048, 4096, 10_000, 50_000, 200_000, 500_000),
                                   registry=r)
        self.model_info = Gauge("pcs_model_info", "loaded models (value 1)", ["name", "version", "sha256"],
                                registry=r)
        self.ready = Gauge("pcs_ready", "1 when the models are loaded and warmed up", registry=r)
