"""Test helpers for the viewer: a server in a thread, and a headless Chromium to drive its page.

The browser is driven through the W3C WebDriver protocol (plain HTTP + JSON, spoken here with
urllib) by Debian's ``chromedriver``: no Python dependency beyond the standard library
(``docs/viewer.md``, "Testing in a real browser"). ``bench/viewer_latency.py`` uses it too.
"""

from __future__ import annotations

import base64
import json
import os
import shutil
import socket
import subprocess
import tempfile
import threading
import time
import urllib.error
import urllib.request
from typing import Any

from child_processes import end_group, start_group

from starship_mj.viewer.server import ViewerServer
from starship_mj.viewer.session import Limits, ViewerSession

# Chromium on a closed network, no GPU, as root (SPEC's CI machine).
CHROMIUM_FLAGS = (
    "--headless",
    "--no-sandbox",
    "--disable-gpu",
    "--disable-quic",
    "--no-first-run",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
    "--disable-dev-shm-usage",
)
# W3C WebDriver's key for an element reference in a JSON answer.
ELEMENT_KEY = "element-6066-11e4-a52e-4f735466cecf"
# The environment variable that turns a missing browser from a skip into a failure (CI).
REQUIRE_BROWSER_ENV = "STARSHIP_MJ_REQUIRE_BROWSER"


# /proc/net/tcp's state code of a connection whose peer has closed it (the kernel's TCP_CLOSE_WAIT).
TCP_CLOSE_WAIT = "08"


class ViewerThread:
    """A viewer server on a free loopback port, served by a daemon thread."""

    def __init__(self, limits: Limits | None = None) -> None:
        self.session = ViewerSession(limits)
        self.httpd = ViewerServer(("127.0.0.1", 0), self.session, log=None)
        self.thread = threading.Thread(target=self.httpd.serve_forever, daemon=True)
        self.thread.start()
        self.url = self.httpd.url.rstrip("/")

    def hung_up_connections(self) -> int:
        """How many of the server's connections the client has closed while the server still
        holds them (TCP CLOSE_WAIT on the server's port): a fetch the page aborted, seen by the
        server's socket. Read from /proc/net/tcp (Linux; the server listens on IPv4 loopback)."""
        port = self.httpd.server_address[1]
        count = 0
        with open("/proc/net/tcp") as table:
            next(table)  # header
            for line in table:
                local, state = line.split()[1], line.split()[3]
                if int(local.rpartition(":")[2], 16) == port and state == TCP_CLOSE_WAIT:
                    count += 1
        return count

    def close(self) -> None:
        self.httpd.shutdown()
        self.httpd.server_close()
        self.session.close()


def browser_binaries() -> tuple[str, str] | str:
    """``(chromium, chromedriver)`` paths, or the reason they are not there."""
    chromium = shutil.which("chromium") or shutil.which("chromium-browser")
    driver = shutil.which("chromedriver")
    if chromium and driver:
        return chromium, driver
    missing = [n for n, p in (("chromium", chromium), ("chromedriver", driver)) if not p]
    return f"{' and '.join(missing)} not installed (apt-get install chromium chromium-driver)"


class WebDriverError(RuntimeError):
    """The WebDriver answered an error."""


class Browser:
    """One headless Chromium session driven over W3C WebDriver by ``chromedriver``.

    Parameters
    ----------
    chromium, chromedriver : str
        Executables.
    width_px, height_px : int
        Window size.
    """

    def __init__(
        self, chromium: str, chromedriver: str, width_px: int = 1400, height_px: int = 900
    ) -> None:
        self.profile = tempfile.mkdtemp(prefix="starship-mj-chromium-")
        port = _free_port()
        self.base = f"http://127.0.0.1:{port}"
        # Its own group: the Chromium it starts goes with it (tests/child_processes.py).
        self.driver = start_group(
            [chromedriver, f"--port={port}"], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL
        )
        try:
            self._wait_ready()
            args = [*CHROMIUM_FLAGS, f"--user-data-dir={self.profile}"]
            args.append(f"--window-size={width_px},{height_px}")
            options = {"binary": chromium, "args": args}
            caps = {"alwaysMatch": {"browserName": "chrome", "goog:chromeOptions": options}}
            value = self._call("POST", "/session", {"capabilities": caps}, session=False)
            self.session = value["sessionId"]
        except BaseException:
            self._stop_driver()
            raise

    def _wait_ready(self, timeout_s: float = 30.0) -> None:
        end = time.monotonic() + timeout_s
        while time.monotonic() < end:
            try:
                if self._call("GET", "/status", session=False).get("ready"):
                    return
            except (OSError, WebDriverError):
                pass
            time.sleep(0.1)
        raise WebDriverError(f"chromedriver not ready after {timeout_s} s")

    def _call(self, method: str, path: str, body: Any = None, session: bool = True) -> Any:
        url = self.base + (f"/session/{self.session}" if session else "") + path
        data = None if body is None else json.dumps(body).encode()
        req = urllib.request.Request(url, data=data, method=method)
        req.add_header("Content-Type", "application/json")
        try:
            with urllib.request.urlopen(req, timeout=120) as r:
                return json.loads(r.read())["value"]
        except urllib.error.HTTPError as exc:
            value = json.loads(exc.read() or b"{}").get("value", {})
            raise WebDriverError(f"{value.get('error')}: {value.get('message')}") from None

    def get(self, url: str) -> None:
        self._call("POST", "/url", {"url": url})

    def execute(self, script: str, *args: Any) -> Any:
        """Run ``script`` (a function body; ``arguments`` holds ``args``) in the page."""
        return self._call("POST", "/execute/sync", {"script": script, "args": list(args)})

    def wait_for(self, script: str, timeout_s: float = 60.0, *args: Any) -> Any:
        """Poll ``script`` until it returns a truthy value; that value."""
        end = time.monotonic() + timeout_s
        while True:
            value = self.execute(script, *args)
            if value:
                return value
            if time.monotonic() > end:
                raise WebDriverError(f"timed out after {timeout_s} s waiting for: {script}")
            time.sleep(0.05)

    def element(self, css: str) -> dict[str, str]:
        """A reference to the first element matching ``css`` (usable as an ``execute`` arg)."""
        return self._call("POST", "/element", {"using": "css selector", "value": css})

    def click(self, element: dict[str, str]) -> None:
        self._call("POST", f"/element/{element[ELEMENT_KEY]}/click", {})

    def drag(self, element: dict[str, str], dx_px: int) -> None:
        """Press the mouse on the element's centre, move ``dx_px`` to the right, release."""
        pointer = {
            "type": "pointer",
            "id": "mouse",
            "parameters": {"pointerType": "mouse"},
            "actions": [
                {"type": "pointerMove", "origin": element, "x": 0, "y": 0, "duration": 0},
                {"type": "pointerDown", "button": 0},
                {"type": "pointerMove", "origin": "pointer", "x": dx_px, "y": 0, "duration": 150},
                {"type": "pointerUp", "button": 0},
            ],
        }
        self._call("POST", "/actions", {"actions": [pointer]})

    def click_at(self, element: dict[str, str], dx_px: float, dy_px: float) -> None:
        """Click ``(dx_px, dy_px)`` from the element's centre (CSS pixels)."""
        pointer = {
            "type": "pointer",
            "id": "mouse",
            "parameters": {"pointerType": "mouse"},
            "actions": [
                {"type": "pointerMove", "origin": element, "x": round(dx_px), "y": round(dy_px)},
                {"type": "pointerDown", "button": 0},
                {"type": "pointerUp", "button": 0},
            ],
        }
        self._call("POST", "/actions", {"actions": [pointer]})

    def screenshot_png(self) -> bytes:
        return base64.b64decode(self._call("GET", "/screenshot"))

    def close(self) -> None:
        try:
            self._call("DELETE", "")
        except (OSError, WebDriverError):
            pass
        self._stop_driver()

    def _stop_driver(self) -> None:
        self.driver.terminate()
        try:
            self.driver.wait(timeout=10)
        except subprocess.TimeoutExpired:
            pass
        end_group(self.driver)  # whatever Chromium process is left
        shutil.rmtree(self.profile, ignore_errors=True)


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def browser_required() -> bool:
    """True when a missing browser must fail the test (CI sets the variable)."""
    return os.environ.get(REQUIRE_BROWSER_ENV) == "1"
