"""Headless Chromium for the report tests, driven over the DevTools protocol through a pipe
(``--remote-debugging-pipe``: JSON messages ending in NUL on fds 3 and 4), standard library
only. ``ensure_chromium()`` installs Debian's ``chromium`` with apt-get when it is absent."""

from __future__ import annotations

import base64
import fcntl
import json
import os
import queue
import shutil
import subprocess
import tempfile
import threading
import time
from pathlib import Path

CHROMIUM = "/usr/bin/chromium"
#: What headless Chromium needs on these machines (root, no GPU, closed network): no sandbox,
#: no background connections, WebGL on SwiftShader (the CPU).
FLAGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
         "--disable-background-networking", "--disable-component-update", "--disable-sync",
         "--disable-extensions", "--disable-default-apps", "--mute-audio",
         "--use-angle=swiftshader", "--enable-unsafe-swiftshader", "--hide-scrollbars",
         "--window-size=1280,900", "--remote-debugging-pipe"]


def ensure_chromium() -> str | None:
    """Path of Chromium, installing Debian's package when absent; None (with the reason in
    ``ensure_chromium.reason``) when it cannot be installed here."""
    for cand in (CHROMIUM, shutil.which("chromium") or ""):
        if cand and os.access(cand, os.X_OK):
            return cand
    if not shutil.which("apt-get"):
        ensure_chromium.reason = "no /usr/bin/chromium and no apt-get to install it"
        return None
    if os.geteuid() != 0 and not shutil.which("sudo"):
        ensure_chromium.reason = "no /usr/bin/chromium, and apt-get needs root"
        return None
    sudo = [] if os.geteuid() == 0 else ["sudo", "-n"]
    env = dict(os.environ, DEBIAN_FRONTEND="noninteractive")
    try:
        for cmd in (["apt-get", "update"], ["apt-get", "install", "-y", "chromium"]):
            r = subprocess.run(sudo + cmd, env=env, capture_output=True, text=True,
                               timeout=900)
            if r.returncode != 0:
                ensure_chromium.reason = (f"`{' '.join(cmd)}` failed: "
                                          f"{(r.stderr or r.stdout).strip()[-300:]}")
                return None
    except (OSError, subprocess.TimeoutExpired) as e:
        ensure_chromium.reason = f"apt-get could not run: {e}"
        return None
    if os.access(CHROMIUM, os.X_OK):
        return CHROMIUM
    ensure_chromium.reason = "apt-get installed chromium but /usr/bin/chromium is missing"
    return None


ensure_chromium.reason = ""


class Browser:
    """One headless Chromium; ``open(url)`` gives a :class:`Tab`."""

    def __init__(self, exe: str = CHROMIUM):
        self.profile = tempfile.mkdtemp(prefix="shapegen-chromium-")
        cmd_r, cmd_w = os.pipe()
        res_r, res_w = os.pipe()
        # Move the child's ends above 9 first so that dup2 onto 3 and 4 cannot clobber them.
        child_in = fcntl.fcntl(cmd_r, fcntl.F_DUPFD_CLOEXEC, 10)
        child_out = fcntl.fcntl(res_w, fcntl.F_DUPFD_CLOEXEC, 10)

        def child():
            os.dup2(child_in, 3)
            os.dup2(child_out, 4)

        self.proc = subprocess.Popen([exe, *FLAGS, f"--user-data-dir={self.profile}",
                                      "about:blank"], preexec_fn=child, close_fds=False,
                                     stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
        for fd in (cmd_r, res_w, child_in, child_out):
            os.close(fd)
        self._w = os.fdopen(cmd_w, "wb", buffering=0)
        self._r = os.fdopen(res_r, "rb", buffering=0)
        self._id = 0
        self._replies: dict[int, queue.Queue] = {}
        self.events: queue.Queue = queue.Queue()
        self._lock = threading.Lock()
        self.stderr_lines: list[str] = []
        threading.Thread(target=self._read, daemon=True).start()
        threading.Thread(target=self._drain_stderr, daemon=True).start()

    def _drain_stderr(self) -> None:
        for line in self.proc.stderr:
            self.stderr_lines.append(line.decode(errors="replace").rstrip())

    def _read(self) -> None:
        buf = b""
        while True:
            chunk = self._r.read(1 << 16)
            if not chunk:
                return
            buf += chunk
            while b"\0" in buf:
                msg, buf = buf.split(b"\0", 1)
                m = json.loads(msg)
                if "id" in m and m["id"] in self._replies:
                    self._replies[m["id"]].put(m)
                else:
                    self.events.put(m)

    def send(self, method: str, params: dict | None = None, session: str | None = None,
             timeout: float = 60.0) -> dict:
        with self._lock:
            self._id += 1
            i = self._id
            q: queue.Queue = queue.Queue()
            self._replies[i] = q
            msg = {"id": i, "method": method, "params": params or {}}
            if session:
                msg["sessionId"] = session
            self._w.write(json.dumps(msg).encode() + b"\0")
        try:
            reply = q.get(timeout=timeout)
        except queue.Empty:
            raise TimeoutError(f"Chromium did not answer {method} in {timeout} s; stderr: "
                               + " | ".join(self.stderr_lines[-5:])) from None
        if "error" in reply:
            raise RuntimeError(f"{method}: {reply['error']}")
        return reply.get("result", {})

    def open(self, url: str, timeout: float = 60.0) -> "Tab":
        target = self.send("Target.createTarget", {"url": "about:blank"})["targetId"]
        session = self.send("Target.attachToTarget", {"targetId": target,
                                                      "flatten": True})["sessionId"]
        tab = Tab(self, session)
        for domain in ("Page", "Runtime", "Log"):
            tab.send(f"{domain}.enable")
        tab.send("Page.navigate", {"url": url})
        tab.wait_event("Page.loadEventFired", timeout)
        return tab

    def close(self) -> None:
        try:
            self.send("Browser.close", timeout=10)
        except Exception:  # noqa: BLE001 - it may be gone already
            pass
        try:
            self.proc.wait(timeout=10)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait()
        shutil.rmtree(self.profile, ignore_errors=True)

    def __enter__(self) -> "Browser":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


class Tab:
    """One page: its console errors, JavaScript evaluation and screenshots."""

    def __init__(self, browser: Browser, session: str):
        self.browser, self.session = browser, session
        self.errors: list[str] = []
        self.messages: list[str] = []
        self._seen: list[dict] = []

    def send(self, method: str, params: dict | None = None, timeout: float = 60.0) -> dict:
        return self.browser.send(method, params, self.session, timeout)

    def _pump(self, timeout: float) -> dict | None:
        try:
            m = self.browser.events.get(timeout=timeout)
        except queue.Empty:
            return None
        if m.get("sessionId") != self.session:
            return m
        method, p = m.get("method"), m.get("params", {})
        if method == "Runtime.consoleAPICalled":
            text = " ".join(str(a.get("value", a.get("description", ""))) for a in
                            p.get("args", []))
            self.messages.append(f"{p.get('type')}: {text}")
            if p.get("type") in ("error", "assert"):
                self.errors.append(f"console.{p.get('type')}: {text}")
        elif method == "Runtime.exceptionThrown":
            d = p.get("exceptionDetails", {})
            self.errors.append("exception: " + str(d.get("exception", {}).get(
                "description", d.get("text"))))
        elif method == "Log.entryAdded":
            e = p.get("entry", {})
            self.messages.append(f"log {e.get('level')}: {e.get('text')} {e.get('url', '')}")
            if e.get("level") == "error":
                self.errors.append(f"log: {e.get('text')} {e.get('url', '')}")
        self._seen.append(m)
        return m

    def wait_event(self, method: str, timeout: float) -> dict:
        end = time.monotonic() + timeout
        for m in self._seen:
            if m.get("method") == method:
                return m
        while time.monotonic() < end:
            m = self._pump(max(0.01, end - time.monotonic()))
            if m and m.get("method") == method and m.get("sessionId") == self.session:
                return m
        raise TimeoutError(f"no {method} within {timeout} s")

    def settle(self, seconds: float = 0.5) -> None:
        """Collect events for ``seconds``."""
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            self._pump(max(0.01, end - time.monotonic()))

    def eval(self, expression: str):
        r = self.send("Runtime.evaluate", {"expression": expression, "returnByValue": True,
                                           "awaitPromise": True})
        if "exceptionDetails" in r:
            raise RuntimeError(f"{expression}: {r['exceptionDetails']}")
        return r["result"].get("value")

    def wait_for(self, expression: str, timeout: float = 30.0) -> None:
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            if self.eval(expression):
                return
            self.settle(0.2)
        raise TimeoutError(f"{expression} still false after {timeout} s")

    def screenshot(self, path: Path, selector: str | None = None, full: bool = False) -> Path:
        """A PNG of the viewport, the whole page (``full``) or one element."""
        self.send("Page.bringToFront")  # a background tab never paints
        params: dict = {"format": "png"}
        if selector:
            rect = self.eval(f"(() => {{ const e = document.querySelector({json.dumps(selector)});"
                             " e.scrollIntoView(); const r = e.getBoundingClientRect();"
                             " return [r.x + scrollX, r.y + scrollY, r.width, r.height]; })()")
            params["clip"] = {"x": rect[0], "y": rect[1], "width": rect[2],
                              "height": rect[3], "scale": 1}
            params["captureBeyondViewport"] = True
        elif full:
            h = self.eval("document.documentElement.scrollHeight")
            params["clip"] = {"x": 0, "y": 0, "width": 1280, "height": min(int(h), 4000),
                              "scale": 1}
            params["captureBeyondViewport"] = True
        data = self.send("Page.captureScreenshot", params)["data"]
        path = Path(path)
        path.write_bytes(base64.b64decode(data))
        return path
