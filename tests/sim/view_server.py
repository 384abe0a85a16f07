"""Test helper: run `egophi-sim view` / `egophi-learn view` as a subprocess on 127.0.0.1, with
bounded waits, and always stop it (SIGINT, then kill)."""

from __future__ import annotations

import contextlib
import os
import queue
import re
import signal
import socket
import subprocess
import sys
import threading
import time


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class ViewProcess:
    """A running viewer: `.url`, `.seconds_to_url`, `.lines` (stdout so far)."""

    def __init__(self, proc: subprocess.Popen, url: str, seconds: float, lines: list[str]):
        self.proc, self.url, self.seconds_to_url, self.lines = proc, url, seconds, lines

    def interrupt(self, timeout: float = 15.0) -> tuple[int, str]:
        """Ctrl-C; returns (exit status, stderr)."""
        self.proc.send_signal(signal.SIGINT)
        try:
            self.proc.wait(timeout=timeout)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait(timeout=10)
        return self.proc.returncode, self.proc.stderr.read()


@contextlib.contextmanager
def running_viewer(args: list[str], program: str = "egophi.sim.cli", timeout: float = 90.0):
    """Yield a `ViewProcess` once it printed its URL; stopped on exit, whatever happened."""
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    t0 = time.perf_counter()
    proc = subprocess.Popen([sys.executable, "-m", program, "view", *args], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, env=env)
    lines: list[str] = []
    found: queue.Queue = queue.Queue()

    def read():
        for line in proc.stdout:
            lines.append(line)
            m = re.search(r"viewer: (http://\S+)", line)
            if m:
                found.put(m.group(1))

    threading.Thread(target=read, daemon=True).start()
    try:
        try:
            url = found.get(timeout=timeout)
        except queue.Empty:
            proc.kill()
            raise AssertionError(f"no URL within {timeout} s; stdout {lines}, stderr "
                                 f"{proc.communicate()[1][-2000:]}") from None
        yield ViewProcess(proc, url, time.perf_counter() - t0, lines)
    finally:
        if proc.poll() is None:
            proc.send_signal(signal.SIGINT)
            try:
                proc.wait(timeout=10)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait(timeout=10)
