"""A minimal Chrome DevTools Protocol client over ``--remote-debugging-pipe`` (standard library only).

Chromium reads commands on fd 3 and writes replies and events on fd 4, each a JSON message ended by
a NUL byte. This is just enough to open a page, run JavaScript in it and take a screenshot, for the
tests that drive the API page in headless Chromium ("Try it out"), with no browser-automation
package to install.
"""

from __future__ import annotations

import base64
import json
import os
import subprocess
import time
from pathlib import Path
from typing import Any, Optional


class CDPError(RuntimeError):
    pass


def _high(fd: int) -> int:
    """The same pipe end on a descriptor >= 10 (the original closed)."""
    import fcntl

    new = fcntl.fcntl(fd, fcntl.F_DUPFD, 10)
    os.close(fd)
    return new


class Browser:
    def __init__(self, chromium: str, profile: Path, *, extra_args: tuple[str, ...] = ()) -> None:
        cmd_r, self._cmd_w = (_high(fd) for fd in os.pipe())  # we write commands; Chromium reads fd 3
        self._out_r, out_w = (_high(fd) for fd in os.pipe())  # Chromium writes fd 4; we read
        # bash (dash takes one-digit fds only) puts the two pipe ends on fds 3 and 4, then becomes Chromium (fds >= 10 here,
        # so neither redirection overwrites the other's source)
        self._proc = subprocess.Popen(
            ["bash", "-c", f'exec "$0" "$@" 3<&{cmd_r} 4>&{out_w}', chromium, "--headless", "--no-sandbox",
             "--disable-gpu", "--remote-debugging-pipe", f"--user-data-dir={profile}", "--window-size=1400,1800",
             *extra_args, "about:blank"],
            pass_fds=(cmd_r, out_w), stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL,
            stderr=subprocess.DEVNULL)
        os.close(cmd_r)
        os.close(out_w)
        self._buf = b""
        self._id = 0
        self.session: Optional[str] = None

    # ------------------------------------------------------------------ wire
    def _send(self, method: str, params: Optional[dict] = None, session: Optional[str] = None) -> int:
        self._id += 1
        msg = {"id": self._id, "method": method, "params": params or {}}
        if session:
            msg["sessionId"] = session
        os.write(self._cmd_w, json.dumps(msg).encode() + b"\0")
        return self._id

    def _read(self, deadline: float) -> dict:
        while b"\0" not in self._buf:
            if time.monotonic() > deadline:
                raise CDPError("no reply from Chromium before the deadline")
            chunk = os.read(self._out_r, 1 << 20)
            if not chunk:
                raise CDPError(f"Chromium closed the pipe (exit status {self._proc.poll()})")
            self._buf += chunk
        raw, self._buf = self._buf.split(b"\0", 1)
        return json.loads(raw)

    def call(self, method: str, params: Optional[dict] = None, *, session: Optional[str] = None,
             timeout_s: float = 120.0) -> dict:
        want = self._send(method, params, session)
        deadline = time.monotonic() + timeout_s
        while True:
            msg = self._read(deadline)
            if msg.get("id") == want:
                if "error" in msg:
                    raise CDPError(f"{method}: {msg['error']}")
                return msg.get("result", {})

    # ------------------------------------------------------------------ page
    def open(self, url: str) -> None:
        target = self.call("Target.createTarget", {"url": url})["targetId"]
        self.session = self.call("Target.attachToTarget", {"targetId": target, "flatten": True})["sessionId"]

    def evaluate(self, expression: str, *, timeout_s: float = 120.0) -> Any:
        """The value of a JavaScript expression (awaited when it is a promise)."""
        r = self.call("Runtime.evaluate", {"expression": expression, "awaitPromise": True, "returnByValue": True},
                      session=self.session, timeout_s=timeout_s)
        if "exceptionDetails" in r:
            raise CDPError(f"JavaScript failed: {r['exceptionDetails'].get('exception', {}).get('description')}")
        return r.get("result", {}).get("value")

    def wait_for(self, expression: str, timeout_s: float = 120.0) -> Any:
        """Poll a JavaScript expression until it is truthy; its value."""
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            v = self.evaluate(expression)
            if v:
                return v
            time.sleep(0.2)
        raise CDPError(f"not true within {timeout_s} s: {expression}")

    def screenshot(self, path: Path, top: Optional[str] = None, bottom: Optional[str] = None) -> Path:
        """A PNG of the page; with CSS selectors, only from ``top``'s top edge to ``bottom``'s
        bottom edge (``bottom`` defaults to ``top``), at the page's full width."""
        params: dict = {"format": "png", "captureBeyondViewport": True}
        if top is not None:
            box = self.evaluate(f"""(() => {{
              const a = document.querySelector({json.dumps(top)}).getBoundingClientRect();
              const b = document.querySelector({json.dumps(bottom or top)}).getBoundingClientRect();
              return [window.scrollX, window.scrollY + a.top, document.documentElement.scrollWidth,
                      b.bottom - a.top]; }})()""")
            params["clip"] = {"x": box[0], "y": box[1], "width": box[2], "height": box[3], "scale": 1}
        data = self.call("Page.captureScreenshot", params, session=self.session)["data"]
        path.write_bytes(base64.b64decode(data))
        return path

    def close(self) -> None:
        try:
            self.call("Browser.close", timeout_s=10)
        except (CDPError, OSError):
            pass
        try:
            self._proc.wait(20)
        except subprocess.TimeoutExpired:
            self._proc.kill()
            self._proc.wait(20)
        for fd in (self._cmd_w, self._out_r):
            try:
                os.close(fd)
            except OSError:
                pass

    def __enter__(self) -> "Browser":
        return self

    def __exit__(self, *exc) -> None:
        self.close()
