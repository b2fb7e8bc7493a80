"""A real uvicorn server with the shipped models, as a subprocess on 127.0.0.1 and a free port."""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import httpx

READY = "/v2/health/ready"


def free_port(host: str = "127.0.0.1") -> int:
    """A TCP port nobody listens on right now (the OS picks it)."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind((host, 0))
        return int(s.getsockname()[1])


def server_env(settings: dict[str, str], base: dict[str, str] | None = None) -> dict[str, str]:
    """The subprocess environment: `base` (default os.environ) with the PCS_* `settings` on top."""
    env = dict(os.environ if base is None else base)
    bad = [k for k in settings if not k.startswith("PCS_") and k not in ("OMP_NUM_THREADS",)]
    if bad:
        raise ValueError(f"settings: expected PCS_* variables (or OMP_NUM_THREADS), got {bad}")
    env.update({k: str(v) for k, v in settings.items()})
    return env


class Server:
    """`with Server(settings) as srv:` starts uvicorn on `srv.url`, waits for readiness, and always stops it."""

    def __init__(self, settings: dict[str, str], cwd: str | Path, host: str = "127.0.0.1",
                 ready_timeout_s: float = 180.0) -> None:
        self.settings = dict(settings)
        self.cwd = Path(cwd)
        self.host = host
        self.port = free_port(host)
        self.url = f"http://{host}:{self.port}"
        self.ready_timeout_s = ready_timeout_s
        self.proc: subprocess.Popen[bytes] | None = None
        self._log = tempfile.NamedTemporaryFile(prefix="bench-server-", suffix=".log", delete=False)  # noqa: SIM115
        self.startup_s: float | None = None

    @property
    def command(self) -> list[str]:
        return [sys.executable, "-m", "uvicorn", "service.app:app", "--host", self.host, "--port", str(self.port),
                "--no-access-log", "--log-level", "warning"]

    def log_tail(self, chars: int = 4000) -> str:
        self._log.flush()
        return Path(self._log.name).read_text(errors="replace")[-chars:]

    def start(self) -> None:
        t0 = time.perf_counter()
        self.proc = subprocess.Popen(self.command, cwd=self.cwd, env=server_env(self.settings),
                                     stdout=self._log, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL)
        deadline = t0 + self.ready_timeout_s
        with httpx.Client(timeout=2.0) as client:
            while time.perf_counter() < deadline:
                if self.proc.poll() is not None:
                    raise RuntimeError(f"server: exited with {self.proc.returncode} before it was ready; "
                                       f"log:\n{self.log_tail()}")
                try:
                    if client.get(self.url + READY).status_code == 200:
                        self.startup_s = time.perf_counter() - t0
                        return
                except httpx.TransportError:
                    pass
                time.sleep(0.2)
        self.stop()
        raise RuntimeError(f"server: not ready after {self.ready_timeout_s:g} s; log:\n{self.log_tail()}")

    def stop(self) -> None:
        """SIGTERM (graceful lifespan shutdown), then SIGKILL after 10 s; only this server's own process."""
        if self.proc is None or self.proc.poll() is not None:
            return
        self.proc.send_signal(signal.SIGTERM)
        try:
            self.proc.wait(timeout=10)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait(timeout=10)

    def __enter__(self) -> Server:
        try:
            self.start()
        except BaseException:
            self.stop()
            raise
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()
        self._log.close()
        if exc[0] is None:
            Path(self._log.name).unlink(missing_ok=True)
