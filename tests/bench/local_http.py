"""A throwaway HTTP server on 127.0.0.1 for the bench tests: it records each request and answers ``ok``."""

from __future__ import annotations

import threading
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer


@contextmanager
def local_server(status_of: Callable[[str, str, bytes], int | tuple[int, dict[str, str]]]
                 = lambda method, path, body: 200,
                 ) -> Iterator[tuple[int, list[tuple[str, str, bytes]]]]:
    """(port, requests): every GET or POST is recorded as (method, path, body) and answered ``ok`` with the status
    ``status_of(method, path, body)`` (a status, or a status and extra headers); the server stops on exit."""
    requests: list[tuple[str, str, bytes]] = []

    class Handler(BaseHTTPRequestHandler):
        def _answer(self) -> None:
            body = self.rfile.read(int(self.headers.get("Content-Length") or 0))
            requests.append((self.command, self.path, body))
            answer = status_of(self.command, self.path, body)
            status, headers = answer if isinstance(answer, tuple) else (answer, {})
            self.send_response(status)
            for k, v in headers.items():
                self.send_header(k, v)
            self.send_header("Content-Length", "2")
            self.end_headers()
            self.wfile.write(b"ok")

        do_GET = do_POST = _answer  # noqa: N815 (http.server's names)

        def log_message(self, *args):
            pass

    srv = ThreadingHTTPServer(("127.0.0.1", 0), Handler)
    threading.Thread(target=srv.serve_forever, daemon=True).start()
    try:
        yield srv.server_address[1], requests
    finally:
        srv.shutdown()
        srv.server_close()
