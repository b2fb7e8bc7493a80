"""A real uvicorn server with the shipped models, as a subprocess on 127.0.0.1 and a free port."""

from __future__ import annotations

import os
import re
import signal
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import httpx

READY = "/v2/health/ready"
_EXCEPTION_LINE = re.compile(r"[A-Za-z_][\w.]*(?:Error|Exception): .+")


def free_port(host: str = "127.0.0.1") -> int:
    """A TCP port nobody listens on right now (the OS picks it)."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind((host, 0))
        return int(s.getsockname()[1])


def listen(host: str = "127.0.0.1", port: int = 0) -> socket.socket:
    """A TCP socket listening on `host`:`port` (0: a free port the OS picks); a clear error when it is taken."""
    sock = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
    if sys.platform != "win32":  # as uvicorn binds: a port left in TIME_WAIT by a finished server is free again
        # (on POSIX a port another socket listens on still fails, which the message below is for)
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    try:
        sock.bind((host, port))
        sock.listen(2048)  # uvicorn's default backlog
    except OSError as e:
        sock.close()
        raise RuntimeError(f"server: cannot listen on {host}:{port}: {e.strerror or e} (is another server "
                           "running there? pass another port, or none to let the OS pick a free one)") from e
    return sock


def server_env(settings: dict[str, str], base: dict[str, str] | None = None) -> dict[str, str]:
    """The subprocess environment: `base` (default os.environ) with the PCS_* `settings` on top."""
    env = dict(os.environ if base is None else base)
    bad = [k for k in settings if not k.startswith("PCS_") and k not in ("OMP_NUM_THREADS",)]
    if bad:
        raise ValueError(f"settings: expected PCS_* variables (or OMP_NUM_THREADS), got {bad}")
    env.update({k: str(v) for k, v in settings.items()})
    return env


def failure_reason(log: str) -> str | None:
    """The last exception line of a server log (`package.SomeError: why`), or None."""
    lines = [ln.strip() for ln in log.splitlines() if _EXCEPTION_LINE.fullmatch(ln.strip())]
    return lines[-1] if lines else None


class Server:
    """`with Server(settings) as srv:` starts uvicorn on `srv.url`, waits for readiness, and always stops it.

    The listening socket is bound here, before the server process starts, and handed to it (bench._server_process):
    the port is this server's from the start, so the readiness probe cannot reach another process that took it
    meanwhile, and a taken `port` fails at once. On Linux the server also stops when the thread that started it
    dies, however it dies (start it from the thread that outlives it, as the bench commands do).
    """

    def __init__(self, settings: dict[str, str], cwd: str | Path, host: str = "127.0.0.1",
                 ready_timeout_s: float = 180.0, port: int | None = None) -> None:
        self.settings = dict(settings)
        self.cwd = Path(cwd)
        self.host = host
        self.port = port or 0  # the real one once started
        self.url = f"http://{host}:{self.port}"
        self.ready_timeout_s = ready_timeout_s
        self.proc: subprocess.Popen[bytes] | None = None
        self._fd: int | None = None
        self._log = tempfile.NamedTemporaryFile(prefix="bench-server-", suffix=".log", delete=False)  # noqa: SIM115
        self.startup_s: float | None = None

    @property
    def command(self) -> list[str]:
        return [sys.executable, "-m", "bench._server_process", "service.app:app", "--fd", str(self._fd),
                "--parent", str(os.getpid()), "--log-level", "warning"]

    def log_tail(self, chars: int = 4000) -> str:
        self._log.flush()
        return Path(self._log.name).read_text(errors="replace")[-chars:]

    def _not_ready(self, why: str) -> RuntimeError:
        log = self.log_tail()
        reason = failure_reason(log)
        return RuntimeError(f"server: {why}" + (f": {reason}" if reason else "") + f"; log:\n{log}")

    def start(self) -> None:
        t0 = time.perf_counter()
        sock = listen(self.host, self.port)
        try:
            self.port = int(sock.getsockname()[1])
            self.url = f"http://{self.host}:{self.port}"
            self._fd = sock.fileno()
            self.proc = subprocess.Popen(self.command, cwd=self.cwd, env=server_env(self.settings),
                                         stdout=self._log, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL,
                                         pass_fds=(self._fd,))
        finally:
            sock.close()  # the server holds the only copy now: the port is free when it exits
        deadline = t0 + self.ready_timeout_s
        with httpx.Client(timeout=2.0) as client:
            while time.perf_counter() < deadline:
                if self.proc.poll() is not None:
                    raise self._not_ready(f"exited with {self.proc.returncode} before it was ready")
                try:
                    if client.get(self.url + READY).status_code == 200:
                        self.startup_s = time.perf_counter() - t0
                        return
                except httpx.TransportError:
                    pass
                time.sleep(0.2)
        self.stop()
        raise self._not_ready(f"not ready after {self.ready_timeout_s:g} s")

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
