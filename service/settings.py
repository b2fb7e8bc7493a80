"""Service settings, read once from environment variables with the ``PCS_`` prefix (pydantic-settings).

Bad values are refused when the app is created, not on the first request. The table of variables is in
``docs/service.md``.
"""

from __future__ import annotations

import os
from collections.abc import Mapping
from pathlib import Path

from pydantic import Field, SecretStr, ValidationError, field_validator
from pydantic_settings import BaseSettings, SettingsConfigDict

MIB = 1024 * 1024
SECRETS = frozenset({"api_key"})  # never echoed, in an error message or anywhere else


def _cpu_count() -> int:
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:  # not on Linux
        return max(1, os.cpu_count() or 1)


class Settings(BaseSettings):
    """Every knob of the service; ``PCS_<NAME>`` in the environment (e.g. ``PCS_MAX_POINTS=50000``)."""

    # hide_input_in_errors: a ValidationError's text (a traceback, a log line) never shows a value, the API key's
    # included; ``describe`` shows those that are not secret
    model_config = SettingsConfigDict(env_prefix="PCS_", env_file=None, extra="ignore", frozen=True,
                                      hide_input_in_errors=True)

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
    api_key: SecretStr | None = Field(None,
                                      description="when set, /complete*, /reconstruct-scene and /v2/models* need it")
    host: str = Field("127.0.0.1", description="bind address of `pcserve serve`")
    port: int = Field(8000, ge=1, le=65535, description="port of `pcserve serve`")
    log_level: str = Field("INFO", pattern="^(DEBUG|INFO|WARNING|ERROR|CRITICAL)$", description="log level")
    warmup: bool = Field(True, description="run every model once before readiness turns true")
    default_model: str | None = Field(None, min_length=1, description="completion model for requests that name "
                                      "none (unset: s2unet); e.g. s2unet_int8 on a CPU with int8 dot products")

    @field_validator("model_dir", mode="before")
    @classmethod
    def _a_folder_name(cls, value: object) -> object:
        if isinstance(value, str) and not value.strip():  # Path("") is the working directory, taken without a word
            raise ValueError("is empty; expected the models folder (e.g. models)")
        return value

    @field_validator("host")
    @classmethod
    def _a_bind_address(cls, value: str) -> str:
        # empty: asyncio's create_server (uvicorn) binds every interface for host ''
        if not value.strip():
            raise ValueError("expected a bind address (e.g. 127.0.0.1 or 0.0.0.0), got an empty one")
        return value.strip()

    @field_validator("api_key")
    @classmethod
    def _a_usable_key(cls, value: SecretStr | None) -> SecretStr | None:
        # An empty key let in any request that sent an empty X-API-Key; one with a trailing newline (read from a
        # secret file) or other characters an HTTP header cannot carry as they are could never be matched.
        if value is None:
            return None
        key = value.get_secret_value()
        if not key:
            raise ValueError("is empty; unset it to serve without a key")
        if key != key.strip():
            raise ValueError("starts or ends with whitespace (a trailing newline from a secret file?); "
                             "remove it")
        if not (key.isascii() and key.isprintable()):
            raise ValueError("expected printable ASCII characters (it travels in an HTTP header)")
        return value


class SettingsError(ValueError):
    """Bad ``PCS_*`` variables; the message names each one, and shows its value unless it is a secret."""


def describe(error: ValidationError) -> str:
    """``'PCS_MAX_CONCURRENCY='0': Input should be ...; ...'`` for ``error`` of ``Settings()`` from the environment
    (the API key's value never shown)."""
    parts = []
    for err in error.errors():
        field = str(err["loc"][0]) if err.get("loc") else ""
        name = "PCS_" + field.upper()
        msg = str(err.get("msg", "invalid")).removeprefix("Value error, ")
        if field in SECRETS:
            parts.append(f"{name} (value not shown): {msg}")
            continue
        value = repr(os.environ.get(name, err.get("input")))
        value = value if len(value) <= 80 else f"{value[:80]}... ({len(value)} characters)"
        parts.append(f"{name}={value}: {msg}")
    return "; ".join(parts)


# PCS_ variables read elsewhere: the evaluation's and the tests' real-data folder
OTHER_VARIABLES = frozenset({"PCS_REAL_DATA"})


def unknown_variables(environ: Mapping[str, str] | None = None) -> list[str]:
    """One message for each ``PCS_*`` variable of ``environ`` (default: this process's) that is no setting: a typo
    (``PCS_MODELS_DIR``) would otherwise be ignored without a word, the default used in its place."""
    import difflib

    names = {f"PCS_{name.upper()}" for name in Settings.model_fields} | OTHER_VARIABLES
    out = []
    for var in sorted(v for v in (os.environ if environ is None else environ) if v.upper().startswith("PCS_")):
        if var.upper() in names:
            continue
        close = difflib.get_close_matches(var.upper(), sorted(names), n=1, cutoff=0.8)
        out.append(f"{var} is not a setting and is ignored" + (f" (did you mean {close[0]}?)" if close else ""))
    return out


def from_env() -> Settings:
    """The settings of the environment; SettingsError naming every bad ``PCS_*`` variable."""
    try:
        return Settings()
    except ValidationError as e:
        raise SettingsError(f"bad settings in the environment: {describe(e)}") from None
