"""A headless Chromium driven through the Chrome DevTools Protocol, for the tests that need a
page running live (calib view): tabs opened and closed, the console, the exceptions and every
request the page makes recorded, expressions evaluated, screenshots taken.

The browser is started with ``--remote-debugging-port=0`` in a fresh profile; the port it chose
is read from ``DevToolsActivePort`` in that profile, and the browser-wide websocket is used
with flattened sessions (one per tab)."""

from __future__ import annotations

import base64
import itertools
import json
import os
import queue
import shutil
import signal
import subprocess
import tempfile
import threading
import time
from pathlib import Path


class CDPError(Exception):
    pass


class Browser:
    """``with Browser(exe) as b: tab = b.new_tab(url)``."""

    def __init__(self, exe: str, *, width: int = 1400, height: int = 900, timeout_s: float = 20.0) -> None:
        self.exe, self.width, self.height, self.timeout_s = exe, width, height, timeout_s
        self._ids = itertools.count(1)
        self._pending: dict[int, queue.Queue] = {}
        self._lock = threading.Lock()
        self.events: list[dict] = []  # every event, with its sessionId

    def __enter__(self) -> Browser:
        from websockets.sync.client import connect

        self.profile = tempfile.mkdtemp(prefix="calib-cdp-")
        argv = [self.exe, "--headless=new", "--remote-debugging-port=0", f"--user-data-dir={self.profile}",
                "--no-sandbox", "--disable-gpu", "--disable-dev-shm-usage", "--no-first-run",
                "--no-default-browser-check", "--disable-extensions", "--disable-background-networking",
                "--disable-sync", "--mute-audio", "--disable-background-timer-throttling",
                "--disable-renderer-backgrounding", "--disable-backgrounding-occluded-windows",
                "--host-resolver-rules=MAP * ~NOTFOUND, EXCLUDE 127.0.0.1", f"--window-size={self.width},{self.height}", "about:blank"]
        self.proc = subprocess.Popen(argv, stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL,
                                     stderr=subprocess.DEVNULL, start_new_session=True)
        port_file = Path(self.profile) / "DevToolsActivePort"
        deadline = time.monotonic() + self.timeout_s
        while True:
            if port_file.exists():
                lines = port_file.read_text().split()
                if len(lines) >= 2:
                    break
            if self.proc.poll() is not None or time.monotonic() > deadline:
                self.__exit__()
                raise CDPError(f"{self.exe} did not open its DevTools port")
            time.sleep(0.05)
        self.ws = connect(f"ws://127.0.0.1:{lines[0]}{lines[1]}", max_size=None,
                          open_timeout=self.timeout_s).__enter__()
        self._reader = threading.Thread(target=self._read, daemon=True)
        self._reader.start()
        return self

    def _read(self) -> None:
        try:
            for text in self.ws:
                m = json.loads(text)
                if "id" in m:
                    with self._lock:
                        q = self._pending.pop(m["id"], None)
                    if q is not None:
                        q.put(m)
                else:
                    self.events.append(m)
        except Exception:
            pass

    def send(self, method: str, params: dict | None = None, *, session: str | None = None) -> dict:
        i = next(self._ids)
        q: queue.Queue = queue.Queue()
        with self._lock:
            self._pending[i] = q
        msg = {"id": i, "method": method, "params": params or {}}
        if session:
            msg["sessionId"] = session
        self.ws.send(json.dumps(msg))
        try:
            r = q.get(timeout=self.timeout_s)
        except queue.Empty:
            raise CDPError(f"{method}: no answer in {self.timeout_s:g} s") from None
        if "error" in r:
            raise CDPError(f"{method}: {r['error']}")
        return r.get("result", {})

    def new_tab(self, url: str) -> Tab:
        target = self.send("Target.createTarget", {"url": "about:blank"})["targetId"]
        session = self.send("Target.attachToTarget", {"targetId": target, "flatten": True})["sessionId"]
        tab = Tab(self, target, session)
        for domain in ("Runtime", "Log", "Network", "Page"):
            self.send(f"{domain}.enable", session=session)
        self.send("Emulation.setDeviceMetricsOverride", {"width": self.width, "height": self.height,
                                                         "deviceScaleFactor": 1, "mobile": False}, session=session)
        self.send("Page.navigate", {"url": url}, session=session)
        return tab

    def __exit__(self, *exc) -> None:
        try:
            if getattr(self, "ws", None) is not None:
                self.ws.close()
        finally:
            if getattr(self, "proc", None) is not None:
                try:
                    os.killpg(self.proc.pid, signal.SIGKILL)
                except (ProcessLookupError, PermissionError):
                    self.proc.kill()
                self.proc.wait(timeout=10)
            shutil.rmtree(self.profile, ignore_errors=True)


class Tab:
    def __init__(self, browser: Browser, target: str, session: str) -> None:
        self.b, self.target, self.session = browser, target, session

    def eval(self, expression: str):
        r = self.b.send("Runtime.evaluate", {"expression": expression, "returnByValue": True}, session=self.session)
        if "exceptionDetails" in r:
            raise CDPError(f"{expression}: {r['exceptionDetails'].get('text')}")
        return r["result"].get("value")

    def wait_for(self, expression: str, timeout_s: float = 5.0, poll_s: float = 0.05):
        """Poll ``expression`` until it is truthy; its value, or None after ``timeout_s``."""
        deadline = time.monotonic() + timeout_s
        while True:
            try:
                v = self.eval(expression)
            except CDPError:
                v = None
            if v:
                return v
            if time.monotonic() > deadline:
                return None
            time.sleep(poll_s)

    def _events(self) -> list[dict]:
        return [e for e in list(self.b.events) if e.get("sessionId") == self.session]

    def console_errors(self) -> list[str]:
        out = []
        for e in self._events():
            m, p = e["method"], e.get("params", {})
            if m == "Runtime.consoleAPICalled" and p.get("type") in ("error", "assert"):
                out.append("console: " + " ".join(str(a.get("value", a.get("description", ""))) for a in p.get("args", [])))
            elif m == "Runtime.exceptionThrown":
                d = p.get("exceptionDetails", {})
                out.append("exception: " + str(d.get("exception", {}).get("description") or d.get("text")))
            elif m == "Log.entryAdded" and p.get("entry", {}).get("level") == "error":
                out.append("log: " + p["entry"].get("text", "") + " " + p["entry"].get("url", ""))
        return out

    def requests(self) -> list[str]:
        return [e["params"]["request"]["url"] for e in self._events() if e["method"] == "Network.requestWillBeSent"]

    def websockets(self) -> list[str]:
        return [e["params"]["url"] for e in self._events() if e["method"] == "Network.webSocketCreated"]

    def screenshot(self, path) -> Path:
        data = self.b.send("Page.captureScreenshot", {"format": "png"}, session=self.session)["data"]
        Path(path).write_bytes(base64.b64decode(data))
        return Path(path)

    def close(self) -> None:
        self.b.send("Target.closeTarget", {"targetId": self.target})
