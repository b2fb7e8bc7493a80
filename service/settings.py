"""Service settings, read once from environment variables with the ``PCS_`` prefix (pydantic-settings).

Bad values are refused when the app is created, not on the first request. The table of variables is in
``docs/service.md``.
"""

from __future__ import annotations

import os
from pathlib import Path

from pydantic import Field, SecretStr
from pydantic_settings import BaseSettings, SettingsConfigDict

MIB = 1024 * 1024


def _cpu_count() -> int:
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:  # not on Linux
        return max(1, os.cpu_count() or 1)


class Settings(BaseSettings):
    """Every knob of the service; ``PCS_<NAME>`` in the environment (e.g. ``PCS_MAX_POINTS=50000``)."""

    model_config = SettingsConfigDict(env_prefix="PCS_", env_file=None, extra="ignore", frozen=True)

    model_dir: Path = Field(Path("models"), description="folder holding manifest.json and the .onnx files")
    threads: int = Field(1, ge=1, le=256, description="ONNX Runtime intra-op threads per inference")
    max_concurrency: int = Field(default_factory=_cpu_count, ge=1, le=256,
                                 description="inferences running at once (default: CPU count)")
    queue_size: int = Field(8, ge=0, le=10_000, description="requests allowed to wait for a slot; more get 503")
    request_timeout_s: float = Field(30.0, gt=0, le=3600, description="per-request deadline, queue + inference "
                                     "(from the decoded input on)")
    retry_after_s: int = Field(1, ge=1, le=3600, description="Retry-After seconds sent with 503")
    max_body_bytes: int = Field(64 * MIB, ge=1024, description="largest request body, counted on the stream")
    body_timeout_s: float = Field(30.0, gt=0, le=3600,
                                  description="longest wait for the rest of a request body; an upload holds its "
                                              "queue place, so a stalled one gets 408 instead of holding it")
    max_points: int = Field(200_000, ge=1, description="most input points in one request: one cloud, one KITTI "
                                                       "scan, or all clouds of a batch together")
    max_scene_points: int = Field(500_000, ge=1, description="most points in one /reconstruct-scene scan")
    max_batch_items: int = Field(64, ge=1, le=10_000,
                                 description="most clouds in one /complete/batch request or cars in one KITTI frame")
    api_key: SecretStr | None = Field(None, description="when set, /complete* and /v2/models* need it")
    host: str = Field("127.0.0.1", description="bind address of `pcserve serve`")
    port: int = Field(8000, ge=1, le=65535, description="port of `pcserve serve`")
    log_level: str = Field("INFO", pattern="^(DEBUG|INFO|WARNING|ERROR|CRITICAL)$", description="log level")
    warmup: bool = Field(True, description="run every model once before readiness turns true")
