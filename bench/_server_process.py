"""The process of `bench.server.Server`: uvicorn serving an app on a listening socket that it inherits.

    python -m bench._server_process service.app:app --fd FD --parent PID [--log-level warning]

`Server` binds and listens on the socket before it starts this process, so nobody can take the port in between and
a readiness probe on it can only reach this server (with `uvicorn --host --port` the port is bound only after the
lifespan has loaded the models, seconds later, and a probe meanwhile reaches whoever holds the port then). On Linux
the process asks to be sent SIGTERM when the thread that started it dies (prctl PR_SET_PDEATHSIG), so a benchmark
that is killed, even with SIGKILL, does not leave its server running. Exit status 3 when the app's start-up fails
(uvicorn's own), 1 when the parent was gone before the request took effect.
"""

from __future__ import annotations

import argparse
import ctypes
import os
import signal
import socket
import sys

PR_SET_PDEATHSIG = 1  # linux/prctl.h
STARTUP_FAILURE = 3  # uvicorn.main.STARTUP_FAILURE


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m bench._server_process", description=__doc__.splitlines()[0])
    p.add_argument("app", help="the ASGI app, module:attribute")
    p.add_argument("--fd", type=int, required=True, help="a listening TCP socket's file descriptor")
    p.add_argument("--parent", type=int, required=True, help="the pid of the process that started this one")
    p.add_argument("--log-level", default="warning")
    a = p.parse_args(argv)
    if sys.platform.startswith("linux"):
        ctypes.CDLL(None, use_errno=True).prctl(PR_SET_PDEATHSIG, int(signal.SIGTERM))
    if os.getppid() != a.parent:  # the parent died before prctl took effect: nobody will stop this server
        return 1
    import uvicorn

    sock = socket.socket(fileno=a.fd)  # family and type read from the descriptor (AF_INET: TCP_NODELAY is set)
    host, port = sock.getsockname()[:2]
    server = uvicorn.Server(uvicorn.Config(a.app, host=host, port=port, access_log=False, log_level=a.log_level))
    server.run(sockets=[sock])
    return 0 if server.started else STARTUP_FAILURE


if __name__ == "__main__":
    sys.exit(main())
