"""Headless Chromium driven over the DevTools protocol, for the viewer's browser tests
(test_viewer*.py, docs/img/viewer_screenshots.py); they skip where Chromium is missing."""

from __future__ import annotations

import json
import shutil
import socket
import subprocess
import tempfile
from pathlib import Path

import numpy as np
import pytest

CHROMIUM_FLAGS = (
    "--headless",
    "--no-sandbox",
    "--disable-gpu",
    "--disable-quic",
    "--no-first-run",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
    "--window-size=800,600",
)


def find_chromium() -> str:
    """Debian's Chromium (`.ci/run` installs it); the browser tests skip without it."""
    found = shutil.which("chromium") or ("/usr/bin/chromium" if Path("/usr/bin/chromium").exists() else None)
    if not found:
        pytest.skip("chromium is not installed (`apt-get install chromium`; .ci/run does it)")
    return found


def free_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


class Browser:
    """Headless Chromium on a page, driven over the DevTools protocol (mouse, keys, page script,
    screenshots): what the browser tests use to act as a user."""

    def __init__(self, url: str, width: int = 800, height: int = 600) -> None:
        import time
        import urllib.request

        from websockets.sync.client import connect

        chromium = find_chromium()
        debug_port = free_port()
        # Chromium's helper processes can still be writing the profile as the browser exits.
        self.profile = tempfile.TemporaryDirectory(ignore_cleanup_errors=True)
        flags = [flag for flag in CHROMIUM_FLAGS if not flag.startswith("--window-size")]
        self.process = subprocess.Popen(
            [
                chromium,
                *flags,
                f"--window-size={width},{height}",
                f"--user-data-dir={self.profile.name}",
                f"--remote-debugging-port={debug_port}",
                url,
            ],
            stdout=subprocess.DEVNULL,
            stderr=subprocess.DEVNULL,
        )
        page = None
        deadline = time.time() + 90
        while page is None and time.time() < deadline:
            try:
                with urllib.request.urlopen(f"http://127.0.0.1:{debug_port}/json/list", timeout=5) as response:
                    targets = json.load(response)
                page = next((t["webSocketDebuggerUrl"] for t in targets if t.get("type") == "page"), None)
            except OSError:
                time.sleep(0.3)
        if page is None:
            self.close()
            raise AssertionError("Chromium's DevTools endpoint did not come up")
        self.ws = connect(page, max_size=None)
        self.counter = 0

    def call(self, method: str, **params):
        self.counter += 1
        number = self.counter
        self.ws.send(json.dumps({"id": number, "method": method, "params": params}))
        while True:
            message = json.loads(self.ws.recv(timeout=60))
            if message.get("id") == number:
                return message.get("result", {})

    def evaluate(self, expression: str):
        return self.call("Runtime.evaluate", expression=expression, returnByValue=True)["result"].get("value")

    def click(self, x: float, y: float) -> None:
        self.call("Input.dispatchMouseEvent", type="mouseMoved", x=x, y=y, button="none")
        for kind in ("mousePressed", "mouseReleased"):
            self.call("Input.dispatchMouseEvent", type=kind, x=x, y=y, button="left", clickCount=1)

    def drag(self, start: tuple[float, float], end: tuple[float, float], steps: int = 8) -> None:
        self.call("Input.dispatchMouseEvent", type="mouseMoved", x=start[0], y=start[1], button="none")
        # `buttons` (held) on the press too: viser starts a drag gesture only from a held button.
        self.call(
            "Input.dispatchMouseEvent",
            type="mousePressed",
            x=start[0],
            y=start[1],
            button="left",
            buttons=1,
            clickCount=1,
        )
        for t in np.linspace(0, 1, steps)[1:]:
            x, y = start[0] + t * (end[0] - start[0]), start[1] + t * (end[1] - start[1])
            self.call("Input.dispatchMouseEvent", type="mouseMoved", x=x, y=y, button="left", buttons=1)
        self.call("Input.dispatchMouseEvent", type="mouseReleased", x=end[0], y=end[1], button="left", clickCount=1)

    def press_button(self, text: str) -> None:
        """Click the page's button labelled ``text`` where it is on the screen."""
        found = json.dumps(text)
        rect = self.evaluate(
            "(() => { const b = [...document.querySelectorAll('button')].find("
            f"b => b.innerText.trim() === {found}); if (!b) return null; b.scrollIntoView();"
            " const r = b.getBoundingClientRect(); return [r.x + r.width / 2, r.y + r.height / 2]; })()"
        )
        assert rect is not None, f"no button {text!r} on the page"
        self.click(*rect)

    def hide_notifications(self) -> None:
        """Hide viser's toasts (in headless Chromium: "Software WebGL rendering detected"), which
        sit over the canvas's top left and would take the mouse events meant for the canvas."""
        self.evaluate(
            "(() => { const style = document.createElement('style');"
            " style.textContent = '.mantine-Notifications-root { display: none !important; }';"
            " document.head.appendChild(style); })()"
        )

    def canvas(self) -> tuple[float, float, float, float]:
        """The 3D canvas on the page: ``(x, y, width, height)`` in CSS pixels."""
        return tuple(
            self.evaluate(
                "(() => { const r = document.querySelector('canvas').getBoundingClientRect();"
                " return [r.x, r.y, r.width, r.height]; })()"
            )
        )

    def text(self) -> str:
        return self.evaluate("document.body.innerText") or ""

    def screenshot(self) -> np.ndarray:
        import base64

        import cv2

        data = base64.b64decode(self.call("Page.captureScreenshot", format="png")["data"])
        return cv2.cvtColor(cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB)

    def close(self) -> None:
        if getattr(self, "ws", None) is not None:
            self.ws.close()
        self.process.terminate()
        self.process.wait(timeout=30)
        self.profile.cleanup()
