"""A fork server for the kill harness (tests/test_kill_harness.py).

Killing ``calib`` hundreds of times would spend most of its time starting Python and
importing the command line (seconds each on 2 cores). This process imports it once, then
runs each command it is given in a forked child: a real process, running the real entry
point (``calib.__main__.main``) with its stdout and stderr in a log file, that the harness
kills with a real signal. The server is a fresh interpreter (not pytest's), so no thread
pool was started before a fork.

Protocol, one JSON object a line: ``{"op": "run", "argv": [...], "log": PATH, "cwd": DIR}``
answers ``{"pid": PID}`` when the child is about to call the entry point; ``{"op": "wait", "pid": PID}`` answers ``{"code": EXIT}`` once the
child has ended (negative: killed by that signal).
"""

from __future__ import annotations

import json
import os
import select
import signal
import subprocess
import sys
import time
import traceback
from pathlib import Path


def _child(req: dict, ready: int) -> None:
    from calib.__main__ import exit_now  # imported by the server already: no cost here

    code = 1
    try:
        fd = os.open(req["log"], os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o644)
        os.dup2(fd, 1)
        os.dup2(fd, 2)
        os.close(fd)
        os.chdir(req["cwd"])
        signal.signal(signal.SIGINT, signal.default_int_handler)
        sys.argv = ["calib", *req["argv"]]
        from calib.__main__ import main

        os.write(ready, b"1")  # the harness's clock starts now: what comes before is not the command's
        os.close(ready)
        main()
        code = 0
    except SystemExit as e:
        code = e.code if isinstance(e.code, int) else (0 if e.code is None else 1)
    except BaseException:
        traceback.print_exc()
        code = 1
    finally:
        exit_now(code)


def serve() -> None:
    import calib.__main__  # noqa: F401  (the command line and what its commands import)
    import calib.cli  # noqa: F401
    for name in sys.argv[1:]:
        __import__(name)
    print(json.dumps({"ready": os.getpid()}), flush=True)
    for line in sys.stdin:
        req = json.loads(line)
        if req["op"] == "run":
            r, w = os.pipe()
            pid = os.fork()
            if pid == 0:
                os.close(r)
                _child(req, w)
            os.close(w)
            os.read(r, 1)  # the child is about to run the command (or has ended)
            os.close(r)
            print(json.dumps({"pid": pid}), flush=True)
        elif req["op"] == "wait":
            _, status = os.waitpid(req["pid"], 0)
            print(json.dumps({"code": os.waitstatus_to_exitcode(status)}), flush=True)


class ForkServer:
    """The harness's end: start the server, run a command in a child, kill it, wait for it."""

    def __init__(self, cwd: Path, preload: tuple[str, ...] = ()) -> None:
        self.cwd = cwd
        self.proc = subprocess.Popen([sys.executable, __file__, *preload], cwd=cwd, stdin=subprocess.PIPE,
                                     stdout=subprocess.PIPE, text=True)
        assert "ready" in self._answer(300.0)

    def _answer(self, timeout: float) -> dict:
        assert self.proc.stdout is not None
        ready, _, _ = select.select([self.proc.stdout], [], [], timeout)
        if not ready:
            raise TimeoutError("the fork server did not answer")
        line = self.proc.stdout.readline()
        if not line:
            raise RuntimeError(f"the fork server ended ({self.proc.wait()})")
        return json.loads(line)

    def _ask(self, req: dict, timeout: float = 60.0) -> dict:
        assert self.proc.stdin is not None
        self.proc.stdin.write(json.dumps(req) + "\n")
        self.proc.stdin.flush()
        return self._answer(timeout)

    def start(self, argv: list[str], log: Path) -> int:
        return int(self._ask({"op": "run", "argv": [str(a) for a in argv], "log": str(log), "cwd": str(self.cwd)})["pid"])

    def wait(self, pid: int, timeout: float = 120.0) -> int:
        try:
            return int(self._ask({"op": "wait", "pid": pid}, timeout)["code"])
        except TimeoutError:
            os.kill(pid, signal.SIGKILL)  # a run that hangs: killed, reaped, and reported
            self._answer(30.0)
            raise

    def run(self, argv: list[str], log: Path, *, signal_at: float | None = None,
            sig: int = signal.SIGKILL) -> tuple[int, str, float]:
        """Run ``argv``; ``signal_at`` s after its start send ``sig`` unless it has ended.
        Its exit code, its output, and the seconds it ran."""
        t0 = time.monotonic()
        pid = self.start(argv, log)
        if signal_at is not None:
            while time.monotonic() - t0 < signal_at and _running(pid):
                time.sleep(0.002)
            if _running(pid):
                os.kill(pid, sig)
        code = self.wait(pid)
        return code, log.read_text(errors="replace"), time.monotonic() - t0

    def close(self) -> None:
        if self.proc.stdin is not None:
            self.proc.stdin.close()
        try:
            self.proc.wait(timeout=30)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait()


def _running(pid: int) -> bool:
    try:
        with open(f"/proc/{pid}/stat", "rb") as f:
            return f.read().rsplit(b")", 1)[1].split()[0] not in (b"Z", b"X")
    except (OSError, IndexError):
        return False


if __name__ == "__main__":
    serve()
