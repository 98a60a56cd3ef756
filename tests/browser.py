"""Headless Chromium driven through the Chrome DevTools Protocol over a pipe
(``--remote-debugging-pipe``: NUL-separated JSON on file descriptors 3 and 4), so that tests
need nothing beyond the standard library and Debian's ``chromium`` package (installed by
``make test``'s set-up)."""

from __future__ import annotations

import base64
import fcntl
import json
import os
import select
import shutil
import signal
import subprocess
import tempfile
import time
from pathlib import Path

INSTALL_HINT = (
    "headless Chromium is missing (no chromium on PATH): run `make test`, whose set-up "
    "installs Debian's chromium package"
)


def chromium_executable() -> str:
    """The Chromium on PATH; an AssertionError saying how to install it otherwise."""
    for name in ("chromium", "chromium-browser", "google-chrome"):
        found = shutil.which(name)
        if found:
            return found
    raise AssertionError(INSTALL_HINT)


class BrowserError(RuntimeError):
    """Chromium exited, answered an error, or did not answer in time."""


class Page:
    """One tab, attached with a flat CDP session."""

    def __init__(self, browser: Browser, session_id: str):
        self.browser, self.session_id = browser, session_id

    def send(self, method: str, params: dict | None = None, timeout_s: float = 30.0) -> dict:
        return self.browser.send(method, params, session_id=self.session_id, timeout_s=timeout_s)

    def navigate(self, url: str) -> None:
        self.send("Page.navigate", {"url": url})

    def evaluate(self, expression: str):
        """The JSON value of a JavaScript expression (promises awaited); exceptions raise."""
        result = self.send(
            "Runtime.evaluate",
            {"expression": expression, "returnByValue": True, "awaitPromise": True},
        )
        if "exceptionDetails" in result:
            details = result["exceptionDetails"]
            text = details.get("exception", {}).get("description") or details.get("text")
            raise BrowserError(f"{expression[:80]!r} raised: {text}")
        return result["result"].get("value")

    def expose_instances(self, prototype: str, name: str) -> int:
        """Make the live objects whose prototype is the JavaScript value ``prototype`` reachable
        as ``window[name]`` (an array), even when the page keeps them in local variables
        (DevTools' ``Runtime.queryObjects``); returns how many there are."""
        proto = self.send("Runtime.evaluate", {"expression": prototype})["result"]
        if "objectId" not in proto:
            raise BrowserError(f"{prototype!r} is not an object: {proto}")
        found = self.send("Runtime.queryObjects", {"prototypeObjectId": proto["objectId"]})
        result = self.send(
            "Runtime.callFunctionOn",
            {
                "objectId": found["objects"]["objectId"],
                "functionDeclaration": f"function() {{ window[{name!r}] = this; "
                "return this.length; }",
                "returnByValue": True,
            },
        )
        return int(result["result"]["value"])

    def wait_for(self, expression: str, timeout_s: float, poll_s: float = 0.5):
        """Poll ``expression`` until it is truthy; returns its value, or raises with the last
        value (or error) seen."""
        deadline, last = time.monotonic() + timeout_s, None
        while True:
            try:
                last = self.evaluate(expression)
                if last:
                    return last
            except BrowserError as exc:
                last = str(exc)
            if time.monotonic() > deadline:
                raise BrowserError(f"{expression!r} not true within {timeout_s:.0f} s: {last!r}")
            time.sleep(poll_s)

    def screenshot(self) -> bytes:
        """The viewport as PNG bytes."""
        return base64.b64decode(self.send("Page.captureScreenshot", {"format": "png"})["data"])


class Browser:
    """Headless Chromium with software WebGL (SwiftShader) in its own temporary profile and
    its own process group; a context manager that always stops it."""

    def __init__(self, width: int = 1280, height: int = 800):
        self.width, self.height = width, height
        self._next_id, self._buffer = 0, b""

    def __enter__(self) -> Browser:
        self._profile = tempfile.TemporaryDirectory(prefix="chromium-profile-")
        to_chrome_r, self._write = os.pipe()
        self._read, from_chrome_w = os.pipe()

        self.log = tempfile.TemporaryFile()
        # --remote-debugging-pipe talks on fds 3 and 4; bash puts the pipes there, so that Popen
        # needs no preexec_fn and spawns with vfork (a plain fork of a large test process can
        # fail with ENOMEM). Both ends are above 4 first, so that no redirection overwrites one.
        chrome_in, chrome_out = (
            fcntl.fcntl(fd, fcntl.F_DUPFD, 10) for fd in (to_chrome_r, from_chrome_w)
        )
        os.close(to_chrome_r)
        os.close(from_chrome_w)
        as_fds_3_and_4 = (
            f'exec "$0" "$@" 3<&{chrome_in} 4>&{chrome_out} {chrome_in}<&- {chrome_out}>&-'
        )
        self.process = subprocess.Popen(
            [
                "bash",
                "-c",
                as_fds_3_and_4,
                chromium_executable(),
                "--headless=new",
                "--no-sandbox",
                "--use-angle=swiftshader",
                "--enable-unsafe-swiftshader",
                "--disable-gpu-sandbox",
                "--no-first-run",
                "--no-default-browser-check",
                "--disable-extensions",
                "--disable-background-networking",
                "--no-proxy-server",
                f"--window-size={self.width},{self.height}",
                f"--user-data-dir={self._profile.name}",
                "--remote-debugging-pipe",
                "about:blank",
            ],
            stdin=subprocess.DEVNULL,
            stdout=self.log,
            stderr=self.log,
            pass_fds=(chrome_in, chrome_out),
            start_new_session=True,
        )
        os.close(chrome_in)
        os.close(chrome_out)
        return self

    def __exit__(self, *exc) -> None:
        try:
            if self.process.poll() is None:
                self.send("Browser.close", timeout_s=5)
                self.process.wait(timeout=10)
        except (BrowserError, OSError, subprocess.TimeoutExpired):
            pass
        finally:
            if self.process.poll() is None:
                os.killpg(self.process.pid, signal.SIGKILL)
                self.process.wait()
            os.close(self._write)
            os.close(self._read)
            self.log.close()
            self._profile.cleanup()

    def chrome_log(self) -> str:
        self.log.seek(0)
        return self.log.read().decode(errors="replace")[-2000:]

    def send(
        self,
        method: str,
        params: dict | None = None,
        session_id: str | None = None,
        timeout_s: float = 30.0,
    ) -> dict:
        self._next_id += 1
        message = {"id": self._next_id, "method": method, "params": params or {}}
        if session_id:
            message["sessionId"] = session_id
        try:
            os.write(self._write, json.dumps(message).encode() + b"\0")
        except BrokenPipeError as exc:
            raise BrowserError(f"chromium is gone: {self.chrome_log()}") from exc
        deadline = time.monotonic() + timeout_s
        while True:
            while b"\0" in self._buffer:
                raw, self._buffer = self._buffer.split(b"\0", 1)
                reply = json.loads(raw)
                if reply.get("id") == self._next_id:  # events are dropped
                    if "error" in reply:
                        raise BrowserError(f"{method}: {reply['error']}")
                    return reply.get("result", {})
            left = deadline - time.monotonic()
            if left <= 0:
                raise BrowserError(f"{method}: no answer within {timeout_s:.0f} s")
            ready, _, _ = select.select([self._read], [], [], min(left, 1.0))
            if ready:
                chunk = os.read(self._read, 1 << 20)
                if not chunk:
                    raise BrowserError(f"chromium exited: {self.chrome_log()}")
                self._buffer += chunk

    def new_page(self) -> Page:
        target = self.send("Target.createTarget", {"url": "about:blank"})["targetId"]
        session = self.send("Target.attachToTarget", {"targetId": target, "flatten": True})
        page = Page(self, session["sessionId"])
        page.send(
            "Emulation.setDeviceMetricsOverride",
            {"width": self.width, "height": self.height, "deviceScaleFactor": 1, "mobile": False},
        )
        return page


def save(data: bytes, path: Path) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_bytes(data)
    return path
