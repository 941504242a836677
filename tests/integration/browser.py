"""Debian's ``chromium``, headless, driven over the DevTools protocol (CDP) for the view's
tests: a page opened, screenshots taken, every network request the page made noted.

Rendering is in software (SwiftShader, through ANGLE: there is no GPU); the flags that keep
a headless Chromium off the network (no background traffic, no component updates) are the
ones a closed machine needs anyway.
"""

from __future__ import annotations

import base64
import contextlib
import json
import logging
import os
import re
import shutil
import signal
import subprocess
import sys
import time
import urllib.request
from pathlib import Path
from typing import Any

from websockets.sync.client import ClientConnection, connect

from tests.integration.harness import ROOT
from wmmd.telemetry.tools import free_port

logger = logging.getLogger(__name__)

CHROMIUM = shutil.which("chromium")
FLAGS = ("--headless=new", "--no-sandbox", "--use-angle=swiftshader",
         "--enable-unsafe-swiftshader", "--no-first-run", "--disable-background-networking",
         "--disable-component-update", "--disable-sync", "--disable-default-apps",
         "--mute-audio", "--hide-scrollbars", "--remote-debugging-port=0",
         "--host-resolver-rules=MAP * ~NOTFOUND, EXCLUDE 127.0.0.1")
"""``--host-resolver-rules``: no name but loopback resolves, so nothing the page asks
elsewhere leaves the machine (the tests use loopback only)."""
START_TIMEOUT = 60.0
"""s for Chromium to open its DevTools port."""
CALL_TIMEOUT = 60.0
"""s for one DevTools call (a screenshot in software takes 1-6 s on two loaded cores)."""


class Browser:
    """One headless Chromium with one page; :attr:`requests` lists every URL it asked for."""

    def __init__(self, workdir: Path, width: int = 1280, height: int = 800) -> None:
        if CHROMIUM is None:
            raise RuntimeError("chromium is not installed")
        profile = workdir / "chromium-profile"
        self.log = workdir / "chromium.log"
        with self.log.open("wb") as log:
            self.proc = subprocess.Popen(
                [CHROMIUM, *FLAGS, f"--user-data-dir={profile}",
                 f"--window-size={width},{height}", "about:blank"],
                stdout=log, stderr=subprocess.STDOUT, start_new_session=True)
        self.requests: list[str] = []
        self._id = 0
        self._stack = contextlib.ExitStack()
        self._ws = self._connect(profile / "DevToolsActivePort")
        self.call("Network.enable")
        self.call("Page.enable")

    def _connect(self, port_file: Path) -> ClientConnection:
        end = time.monotonic() + START_TIMEOUT
        while not port_file.is_file() or not port_file.read_text().strip():
            if self.proc.poll() is not None or time.monotonic() > end:
                raise RuntimeError("chromium did not start:\n" + self.log.read_text()[-2000:])
            time.sleep(0.1)
        port = int(port_file.read_text().split()[0])
        with urllib.request.urlopen(f"http://127.0.0.1:{port}/json/list", timeout=10) as r:
            pages = [t for t in json.load(r) if t["type"] == "page"]
        return self._stack.enter_context(connect(pages[0]["webSocketDebuggerUrl"],
                                                 max_size=None, open_timeout=CALL_TIMEOUT))

    def _next(self) -> dict[str, Any]:
        msg: dict[str, Any] = json.loads(self._ws.recv(timeout=CALL_TIMEOUT))
        if msg.get("method") == "Network.requestWillBeSent":
            self.requests.append(msg["params"]["request"]["url"])
        return msg

    def call(self, method: str, **params: Any) -> dict[str, Any]:
        """One DevTools command; its result (the events before it are looked at)."""
        self._id += 1
        self._ws.send(json.dumps({"id": self._id, "method": method, "params": params}))
        while True:
            msg = self._next()
            if msg.get("id") == self._id:
                if "error" in msg:
                    raise RuntimeError(f"{method}: {msg['error']}")
                return dict(msg.get("result", {}))

    def open(self, url: str) -> None:
        """Navigate the page to ``url`` and wait for its load event."""
        self.call("Page.navigate", url=url)
        while self._next().get("method") != "Page.loadEventFired":
            pass

    def screenshot(self, path: Path) -> tuple[float, float]:
        """Write a PNG of the page; returns the Unix times (s) the capture began and
        ended (the picture is of a frame drawn in between)."""
        begin = time.time()
        data = self.call("Page.captureScreenshot", format="png")["data"]
        end = time.time()
        path.write_bytes(base64.b64decode(data))
        return begin, end

    def evaluate(self, expression: str) -> Any:
        """The value of a JavaScript expression in the page."""
        return self.call("Runtime.evaluate", expression=expression,
                         returnByValue=True)["result"].get("value")

    def close(self) -> None:
        """End the browser: every process of it (its own process group)."""
        try:
            self._stack.close()
        finally:
            for sig, wait in ((signal.SIGTERM, 10.0), (signal.SIGKILL, 5.0)):
                with contextlib.suppress(ProcessLookupError):
                    os.killpg(self.proc.pid, sig)
                try:
                    self.proc.wait(wait)
                    break
                except subprocess.TimeoutExpired:
                    continue


def start_view(tmp: Path, endpoint: str, timeout: float, *args: str
               ) -> tuple[subprocess.Popen[bytes], str]:
    """``wmmd view --connect endpoint`` (plus ``args``) on free ports, its Rerun analytics
    off in a home of its own under ``tmp``; returns the process and the page's URL (its
    first stdout line), waiting up to ``timeout`` s for it."""
    out = tmp / "view.out"
    cmd = [sys.executable, "-m", "wmmd.cli", "view", "--connect", endpoint,
           "--port", str(free_port()), "--grpc-port", str(free_port()), "--wait", "120", *args]
    env = {**os.environ, "XDG_CONFIG_HOME": str(tmp / "config"), "HOME": str(tmp)}
    rerun = Path(sys.executable).with_name("rerun")
    subprocess.run([str(rerun), "analytics", "disable"], env=env, check=True,
                   capture_output=True, timeout=60)
    with out.open("wb") as f, (tmp / "view.err").open("wb") as err:
        proc = subprocess.Popen(cmd, stdout=f, stderr=err, cwd=ROOT, env=env)
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        m = re.search(r"^(http://\S+)$", out.read_text(), re.M)
        if m:
            return proc, m.group(1)
        if proc.poll() is not None:
            break
        time.sleep(0.1)
    raise AssertionError(f"no URL from wmmd view: {(tmp / 'view.err').read_text()[-2000:]}")


def stop_view(browser: Browser | None, view: subprocess.Popen[bytes] | None) -> None:
    """End the browser and the view (each where it was started)."""
    if browser is not None:
        browser.close()
    if view is not None:
        view.terminate()
        view.wait(30)
