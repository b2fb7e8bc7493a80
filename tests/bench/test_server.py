"""bench.server.Server: the server it measures is its own (a port someone else holds is never probed, a taken port
fails at once), it stops cleanly even when the benchmark is killed, and a failed start-up says why in its first
line. Real uvicorn servers over the shipped models; nothing timed."""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import httpx
import pytest

import bench.server
from bench.__main__ import parse_args
from bench.server import Server
from tests.bench.local_http import local_server

ROOT = Path(__file__).resolve().parents[2]
SETTINGS = {"PCS_MODEL_DIR": str(ROOT / "models"), "PCS_THREADS": "1", "PCS_LOG_LEVEL": "WARNING",
            "PCS_WARMUP": "false", "OMP_NUM_THREADS": "1"}


@pytest.fixture
def other_server():
    """Another HTTP server on 127.0.0.1 that answers 200 to everything and records what it was asked."""
    with local_server() as (port, asked):
        yield port, asked


def _alive(pid: int) -> bool:
    """The process exists and is not a zombie (a reparented child may stay unreaped in a container)."""
    try:
        return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0] != "Z"
    except (FileNotFoundError, ProcessLookupError):
        return False


def _port_free(port: int) -> bool:
    with socket.socket() as s:
        try:
            s.bind(("127.0.0.1", port))
        except OSError:
            return False
    return True


def test_a_port_someone_else_took_is_never_probed_and_the_port_is_freed(other_server, monkeypatch):
    """The race of choosing a free port and binding it seconds later (uvicorn binds only after the lifespan has
    loaded the models): here another server holds the port that was chosen. The readiness probe must not take
    that server's 200 for this one's readiness, and what is measured must be the bench's own uvicorn."""
    port, asked = other_server
    monkeypatch.setattr(bench.server, "free_port", lambda host="127.0.0.1": port)
    with Server(SETTINGS, cwd=ROOT) as srv:
        assert asked == [], "the readiness probe reached another process"
        assert srv.port != port and srv.proc is not None and srv.proc.poll() is None
        models = httpx.get(srv.url + "/v2/models", timeout=30).json()["models"]
        assert "s2unet" in {m["name"] for m in models}
        assert not _port_free(srv.port)  # held by the server while it runs
        pid, own_port = srv.proc.pid, srv.port
    assert srv.proc.returncode is not None and not _alive(pid)
    assert _port_free(own_port)


def test_a_taken_port_fails_at_once_with_a_clear_message(other_server):
    port, asked = other_server
    srv = Server(SETTINGS, cwd=ROOT, port=port)
    with pytest.raises(RuntimeError, match=rf"cannot listen on 127\.0\.0\.1:{port}: .*in use"):
        srv.__enter__()
    assert srv.proc is None and asked == []  # no server started, nothing else probed


def test_a_port_a_finished_server_used_can_be_listened_on_again():
    """A port whose last server closed its connections first (TIME_WAIT, for a minute on Linux) is free to listen
    on, as uvicorn's own --port binds it (SO_REUSEADDR): a rerun on the same port must not fail as 'in use'."""
    first = bench.server.listen("127.0.0.1", 0)
    port = first.getsockname()[1]
    client = socket.create_connection(("127.0.0.1", port))
    accepted, _ = first.accept()
    accepted.close()  # the server's side closes first: the port's connection waits in TIME_WAIT
    client.recv(1)
    client.close()
    first.close()
    bench.server.listen("127.0.0.1", port).close()


def test_missing_models_say_so_in_the_first_line(tmp_path):
    with pytest.raises(RuntimeError) as err, Server({**SETTINGS, "PCS_MODEL_DIR": str(tmp_path)}, cwd=ROOT):
        pass
    first = str(err.value).splitlines()[0]
    assert "exited with 3" in first and f"no manifest.json in {tmp_path}" in first, first
    with pytest.raises(SystemExit):  # python -m bench refuses such a folder before anything runs
        parse_args(["--models", str(tmp_path)])


def test_failure_reason_is_the_last_exception_line():
    from bench.server import failure_reason

    log = ("ERROR:    Traceback (most recent call last):\n  File \"x.py\", line 1\n"
           "ValueError: first\nDuring handling ...\n"
           "model_core.pipelines.manifest.ModelLoadError: models: no manifest.json in /m\n"
           "ERROR:    Application startup failed. Exiting.\n")
    assert failure_reason(log) == "model_core.pipelines.manifest.ModelLoadError: models: no manifest.json in /m"
    assert failure_reason("ERROR:    Application startup failed. Exiting.\n") is None


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="the parent-death signal is Linux's")
def test_a_killed_benchmark_leaves_no_server_behind():
    """A benchmark killed outright (SIGKILL: no finally, no atexit) must not leave its uvicorn running, holding
    its port and hundreds of MB."""
    script = ("import sys, time\nfrom bench.server import Server\n"
              f"with Server({SETTINGS!r}, cwd={str(ROOT)!r}) as s:\n"
              "    print(s.proc.pid, s.port, flush=True)\n    time.sleep(600)\n")
    bench_proc = subprocess.Popen([sys.executable, "-c", script], cwd=ROOT, stdout=subprocess.PIPE,
                                  stderr=subprocess.PIPE, text=True)
    pid = None
    try:
        line = bench_proc.stdout.readline()
        assert line, bench_proc.stderr.read()[-2000:]
        pid, port = map(int, line.split())
        assert _alive(pid)
        bench_proc.kill()
        bench_proc.wait(timeout=30)
        deadline = time.monotonic() + 60  # how long a graceful shutdown may take on a loaded machine
        while _alive(pid) and time.monotonic() < deadline:
            time.sleep(0.1)
        assert not _alive(pid), "the server outlived the benchmark that started it"
        while not _port_free(port) and time.monotonic() < deadline:
            time.sleep(0.1)
        assert _port_free(port)
    finally:
        if bench_proc.poll() is None:
            bench_proc.kill()
            bench_proc.wait(timeout=30)
        if pid is not None and _alive(pid):  # the old behaviour: stop the orphan this test made
            os.kill(pid, signal.SIGKILL)
