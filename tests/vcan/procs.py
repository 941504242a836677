"""Separate processes of the vcan tests: the emulator (and the daemon), with a line
protocol on stdin/stdout and a log file each."""

from __future__ import annotations

import os
import queue
import signal
import subprocess
import sys
import threading
from collections.abc import Sequence
from pathlib import Path


class LineProcess:
    """A child process whose stdout lines are queued; stderr goes to ``log``."""

    def __init__(self, argv: Sequence[str], log: Path, env: dict[str, str] | None = None,
                 cwd: Path | None = None) -> None:
        log.parent.mkdir(parents=True, exist_ok=True)
        self.log = log
        self._log = log.open("w")
        self.proc = subprocess.Popen(list(argv), stdin=subprocess.PIPE, stdout=subprocess.PIPE,
                                     stderr=self._log, text=True, bufsize=1,
                                     env={**os.environ, **(env or {})}, cwd=cwd)
        self.lines: queue.Queue[str] = queue.Queue()
        threading.Thread(target=self._pump, daemon=True).start()

    def _pump(self) -> None:
        assert self.proc.stdout is not None
        for line in self.proc.stdout:
            self.lines.put(line.rstrip("\n"))

    def expect(self, prefix: str, timeout: float) -> str:
        """Wait for a stdout line starting with ``prefix``; AssertionError on timeout."""
        try:
            while True:
                line = self.lines.get(timeout=timeout)
                if line.startswith(prefix):
                    return line
                if line.startswith("error"):
                    raise AssertionError(f"{line} (log {self.log})")
        except queue.Empty:
            raise AssertionError(f"no {prefix!r} within {timeout} s from "
                                 f"{self.proc.args!r}; log {self.log}:\n"
                                 f"{self.log.read_text()[-3000:]}") from None

    def send(self, line: str) -> None:
        """One line to stdin."""
        assert self.proc.stdin is not None
        self.proc.stdin.write(line + "\n")
        self.proc.stdin.flush()

    def stop(self, timeout: float = 10.0) -> int:
        """SIGTERM, wait, then SIGKILL (idempotent); returns the exit status."""
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
            try:
                self.proc.wait(timeout)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()
        self._log.close()
        return self.proc.returncode


class EmulatorProcess(LineProcess):
    """``python -m sim.emulator`` on ``channel``."""

    def __init__(self, channel: str, log: Path, *extra: str, plant: str = "mujoco") -> None:
        super().__init__([sys.executable, "-m", "sim.emulator", "--channel", channel,
                          "--plant", plant, *extra], log)
        self.expect("ready", 60.0)

    def inject(self, command: str) -> None:
        """A fault-injection line; waits for its ``ok``."""
        self.send(command)
        self.expect(f"ok {command}", 5.0)
