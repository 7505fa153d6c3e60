"""The headless browser the browser tests drive (report.html, `dshgs view`, the --web
viewer): Debian's chromium, which CI installs with apt (.ci/run). Where none is installed,
the test asking is skipped with the reason. `devtools_page` starts one with WebGL through
SwiftShader and drives it over the DevTools protocol (`Page`)."""
import base64
import contextlib
import json
import shutil
import subprocess
import time
import urllib.request
from pathlib import Path

import cv2
import numpy as np
import pytest

GL_FLAGS = ["--headless=new", "--no-sandbox", "--use-gl=swiftshader", "--enable-unsafe-swiftshader",
            "--ignore-gpu-blocklist", "--enable-webgl", "--no-first-run", "--disable-background-networking",
            "--disable-component-update", "--disable-sync", "--disable-dev-shm-usage", "--hide-scrollbars",
            "--window-size=960,640"]


def chromium() -> str:
    for name in ("chromium", "chromium-browser", "google-chrome"):
        path = shutil.which(name)
        if path:
            return path
    pytest.skip("chromium not installed (CI installs Debian's chromium with apt: .ci/run); "
                "the browser tests need it")


class Page:
    """The smallest DevTools-protocol client: one page target, blocking calls."""

    def __init__(self, ws_url: str):
        websockets_sync = pytest.importorskip("websockets.sync.client", reason="websockets comes with viser")
        self.ws = websockets_sync.connect(ws_url, max_size=64 * 2 ** 20, open_timeout=30)
        self.n = 0

    def call(self, method: str, timeout: float = 60, **params):
        self.n += 1
        self.ws.send(json.dumps({"id": self.n, "method": method, "params": params}))
        end = time.monotonic() + timeout
        while True:
            msg = json.loads(self.ws.recv(timeout=max(end - time.monotonic(), 0.1)))
            if msg.get("id") == self.n:
                assert "error" not in msg, (method, msg["error"])
                return msg.get("result", {})

    def js(self, expr: str):
        r = self.call("Runtime.evaluate", expression=expr, returnByValue=True, awaitPromise=True)
        return r.get("result", {}).get("value")

    def screenshot(self) -> np.ndarray:
        data = base64.b64decode(self.call("Page.captureScreenshot", format="png")["data"])
        return cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)

    def click(self, x: float, y: float) -> None:
        self.call("Input.dispatchMouseEvent", type="mouseMoved", x=x, y=y)
        for kind in ("mousePressed", "mouseReleased"):
            self.call("Input.dispatchMouseEvent", type=kind, x=x, y=y, button="left", clickCount=1)


@contextlib.contextmanager
def devtools_page(profile: Path, flags: list[str] = GL_FLAGS):
    """A started chromium (software GL) and its page, closed on exit."""
    port_file = Path(profile) / "DevToolsActivePort"
    port_file.unlink(missing_ok=True)  # a reused profile's stale port
    proc = subprocess.Popen([chromium(), *flags, f"--user-data-dir={profile}", "--remote-debugging-port=0",
                             "about:blank"], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        end = time.monotonic() + 60
        while not port_file.is_file() or not port_file.read_text().strip():
            assert proc.poll() is None and time.monotonic() < end, "chromium did not start"
            time.sleep(0.2)
        port = int(port_file.read_text().split()[0])
        targets = json.loads(urllib.request.urlopen(f"http://127.0.0.1:{port}/json", timeout=30).read())
        page = Page(next(t for t in targets if t["type"] == "page")["webSocketDebuggerUrl"])
        page.call("Page.enable")
        page.call("Runtime.enable")
        yield page
    finally:
        proc.terminate()
        try:
            proc.wait(10)
        except subprocess.TimeoutExpired:
            proc.kill()
