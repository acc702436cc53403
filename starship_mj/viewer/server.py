"""The viewer's HTTP server: the standard library's ``ThreadingHTTPServer`` and five routes.

``GET /`` the page, ``GET /static/<name>`` its files (only the names shipped in the package),
``GET /api/presets``, ``POST /api/solve`` and ``POST /api/fly`` (SPEC section 5), and
``POST /api/envelope`` (``docs/viewer.md``). Every answer of the API is JSON; errors are ``{"error": <one line>}``.

Requests are bounded before any work: a body needs a ``Content-Length`` (411) of at most
:attr:`~starship_mj.viewer.session.Limits.max_body_bytes` (413, not read) and the type
``application/json`` (415; this also makes a cross-site page's request need a CORS pre-flight,
which the server never grants). Bound to a loopback address, the server answers only requests
whose ``Host`` is a loopback name (421), so a DNS-rebinding page cannot reach it either.
"""

from __future__ import annotations

import json
import select
import socket
import sys
import time
import traceback
from http import HTTPStatus
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from importlib import resources
from typing import Any

from starship_mj.errors import ENVIRONMENT_FAULTS, Interrupted, environment_fault
from starship_mj.viewer.session import ClientGone, RequestError, ViewerSession

# Static files of the page, by name, and their content types.
_CONTENT_TYPES = {
    ".html": "text/html; charset=utf-8",
    ".js": "text/javascript; charset=utf-8",
    ".css": "text/css; charset=utf-8",
    ".png": "image/png",
}
LOOPBACK_HOSTS = ("127.0.0.1", "localhost", "::1")
# Seconds a connection may stay silent (reading a request, or idle between keep-alive requests).
SOCKET_TIMEOUT_S = 30.0


def static_files() -> dict[str, tuple[bytes, str]]:
    """The page's files shipped as package data: name -> (bytes, content type)."""
    folder = resources.files("starship_mj.viewer") / "static"
    out = {}
    for entry in folder.iterdir():
        kind = _CONTENT_TYPES.get("." + entry.name.rpartition(".")[2])
        if entry.is_file() and kind is not None:
            out[entry.name] = (entry.read_bytes(), kind)
    return out


class ViewerServer(ThreadingHTTPServer):
    """A threading HTTP server holding one :class:`ViewerSession` (jobs run one at a time)."""

    daemon_threads = True

    def __init__(
        self, address: tuple[str, int], session: ViewerSession, log: Any = sys.stderr
    ) -> None:
        super().__init__(address, ViewerHandler)
        self.session = session
        self.static = static_files()
        self.log = log
        self.loopback = address[0] in LOOPBACK_HOSTS

    def handle_error(self, request: Any, client_address: Any) -> None:
        """A client that hung up (or went silent) is no error of ours; anything else is a bug
        and keeps its traceback."""
        if isinstance(sys.exc_info()[1], ConnectionError | TimeoutError):
            return
        super().handle_error(request, client_address)

    @property
    def url(self) -> str:
        host, port = str(self.server_address[0]), int(self.server_address[1])
        shown = f"[{host}]" if ":" in host else host
        return f"http://{shown}:{port}/"


class ViewerHandler(BaseHTTPRequestHandler):
    """Routes requests to the session; one JSON answer per request (HTTP/1.1 keep-alive)."""

    server: ViewerServer
    protocol_version = "HTTP/1.1"
    server_version = "starship-mj"
    timeout = SOCKET_TIMEOUT_S
    # Headers and body go out as two writes: with Nagle's algorithm the second waits for the
    # client's delayed ACK, 40 ms per answer (measured: a 400 answer took 44 ms, 1 ms without).
    disable_nagle_algorithm = True

    def do_GET(self) -> None:  # noqa: N802 (http.server's name)
        if not self._host_ok():
            return
        path = self.path.split("?", 1)[0]
        if path == "/":
            path = "/static/index.html"
        if path == "/api/presets":
            self._api(lambda: self.server.session.presets())
        elif path.startswith("/static/") and path[len("/static/") :] in self.server.static:
            body, kind = self.server.static[path[len("/static/") :]]
            self._send(HTTPStatus.OK, body, kind)
        else:
            self._error(HTTPStatus.NOT_FOUND, f"no such page: {path}")

    def do_POST(self) -> None:  # noqa: N802
        if not self._host_ok():
            return
        session = self.server.session
        routes: dict[str, Any] = {
            "/api/solve": lambda body: session.solve(body, self._client_gone),
            "/api/fly": lambda body: session.fly(body, self._client_gone),
            "/api/envelope": session.envelope,
        }
        job = routes.get(self.path)
        if job is None:
            self._discard_body()
            self._error(HTTPStatus.NOT_FOUND, f"no such route: POST {self.path}")
            return
        body = self._json_body()
        if body is not None:
            self._api(lambda: job(body[0]))

    # -- helpers --------------------------------------------------------------------------------

    def _host_ok(self) -> bool:
        """False (and 421 sent) when a loopback server gets a request for another host name."""
        if not self.server.loopback:
            return True
        host = (self.headers.get("Host") or "").strip()
        name = host[1:].partition("]")[0] if host.startswith("[") else host.rpartition(":")[0]
        if (name or host) in LOOPBACK_HOSTS:
            return True
        self.close_connection = True
        self._error(HTTPStatus.MISDIRECTED_REQUEST, f"Host {host!r} is not this local server")
        return False

    def _client_gone(self) -> bool:
        """Whether the client has closed the connection (end of stream waiting to be read): the
        page's fetch, aborted, hangs up; a request it pipelined next would be data, not EOF."""
        try:
            readable, _, _ = select.select([self.connection], [], [], 0.0)
            return bool(readable) and self.connection.recv(1, socket.MSG_PEEK) == b""
        except OSError:  # reset by the peer: gone too
            return True

    def _json_body(self) -> tuple[Any] | None:
        """The request's JSON value (in a 1-tuple), or None after an error answer was sent."""
        limit = self.server.session.limits.max_body_bytes
        length_text = self.headers.get("Content-Length")
        if length_text is None:
            self.close_connection = True
            self._error(HTTPStatus.LENGTH_REQUIRED, "request body: Content-Length is required")
            return None
        try:
            length = int(length_text)
        except ValueError:
            length = -1
        if length < 0:
            self.close_connection = True
            self._error(HTTPStatus.BAD_REQUEST, f"Content-Length: not a size: {length_text!r}")
            return None
        if length > limit:
            self.close_connection = True  # the body stays unread
            self._error(
                HTTPStatus.REQUEST_ENTITY_TOO_LARGE,
                f"request body: {length} bytes, larger than the limit of {limit} bytes",
            )
            return None
        data = self.rfile.read(length)
        kind = (self.headers.get("Content-Type") or "").split(";")[0].strip().lower()
        if kind != "application/json":
            self._error(
                HTTPStatus.UNSUPPORTED_MEDIA_TYPE,
                f"request body: Content-Type must be application/json, got {kind or 'none'!r}",
            )
            return None
        try:
            return (json.loads(data.decode("utf-8")),)
        except (UnicodeDecodeError, json.JSONDecodeError) as exc:
            message = " ".join(str(exc).split())
            self._error(HTTPStatus.BAD_REQUEST, f"request body: not valid JSON ({message})")
            return None

    def _discard_body(self) -> None:
        try:
            length = int(self.headers.get("Content-Length") or 0)
        except ValueError:
            length = 0
        if 0 < length <= self.server.session.limits.max_body_bytes:
            self.rfile.read(length)
        elif length:
            self.close_connection = True

    def _api(self, job: Any) -> None:
        t0 = time.perf_counter()
        try:
            doc = job()
        except RequestError as exc:
            self._error(HTTPStatus(exc.status), exc.message, exc.extra, t0)
            return
        except ClientGone:  # nobody to answer
            self.close_connection = True
            self._log(f"{self.command} {self.path} dropped: the client hung up before it ran")
            return
        except Interrupted:  # the server is stopping (a signal reached a solve in this thread)
            self.close_connection = True
            self._error(HTTPStatus.SERVICE_UNAVAILABLE, "starship-mj serve: stopping", None, t0)
            return
        except ENVIRONMENT_FAULTS as exc:  # the machine's failure (exit 6 on the command line)
            fault = environment_fault(exc, f"{self.command} {self.path}")
            assert fault is not None
            self._error(
                HTTPStatus.SERVICE_UNAVAILABLE, f"starship-mj serve: error: {fault}", None, t0
            )
            return
        except Exception as exc:  # a bug: the traceback goes to the log, the page gets one line
            traceback.print_exc(file=self.server.log or sys.stderr)
            message = f"internal error (a bug): {type(exc).__name__}: {' '.join(str(exc).split())}"
            self._error(HTTPStatus.INTERNAL_SERVER_ERROR, message, None, t0)
            return
        doc.setdefault("viewer", {})["server_s"] = time.perf_counter() - t0
        self._send_json(HTTPStatus.OK, doc, t0)

    def _error(
        self,
        status: HTTPStatus,
        message: str,
        extra: dict[str, Any] | None = None,
        t0: float | None = None,
    ) -> None:
        headers = {"Retry-After": "1"} if status == HTTPStatus.SERVICE_UNAVAILABLE else {}
        self._send_json(status, {"error": message, **(extra or {})}, t0, headers)

    def _send_json(
        self,
        status: HTTPStatus,
        doc: dict[str, Any],
        t0: float | None = None,
        headers: dict[str, str] | None = None,
    ) -> None:
        t_encode = time.perf_counter()
        body = json.dumps(doc, allow_nan=False, separators=(",", ":")).encode("utf-8")
        # The page reads the encoding time (a document cannot hold its own encoding's time).
        timing = {"Server-Timing": f"encode;dur={(time.perf_counter() - t_encode) * 1e3:.2f}"}
        self._send(status, body, "application/json", {**(headers or {}), **timing})
        if t0 is not None:
            self._log(f"{self.command} {self.path} {int(status)} {time.perf_counter() - t0:.3f} s")

    def _send(
        self, status: HTTPStatus, body: bytes, kind: str, headers: dict[str, str] | None = None
    ) -> None:
        self.send_response(status)
        self.send_header("Content-Type", kind)
        self.send_header("Content-Length", str(len(body)))
        self.send_header("Cache-Control", "no-store")
        for name, value in (headers or {}).items():
            self.send_header(name, value)
        if self.close_connection:
            self.send_header("Connection", "close")
        self.end_headers()
        self.wfile.write(body)

    def _log(self, line: str) -> None:
        if self.server.log is not None:
            print(f"serve: {line}", file=self.server.log, flush=True)

    def log_message(self, format: str, *args: Any) -> None:  # noqa: A002 (the base's name)
        """http.server's own per-request lines are replaced by :meth:`_log`'s (API calls only)."""
