"""Helpers of the telemetry tests: derived configurations, a daemon in a subprocess, a
collecting client session, test certificates (what the bench shares with them is in
``wmmd.telemetry.tools``)."""

from __future__ import annotations

import json
import logging
import os
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import yaml
import zenoh

from wmmd.telemetry import keys
from wmmd.telemetry.session import close, undeclare
from wmmd.telemetry.tools import COMMANDS_CONFIG

logger = logging.getLogger(__name__)

ROOT = Path(__file__).resolve().parents[2]
ACL_CONFIG = ROOT / "config" / "wmmd-acl.yaml"


def _merge(base: dict[str, Any], over: Mapping[str, Any]) -> dict[str, Any]:
    out = dict(base)
    for k, v in over.items():
        out[k] = _merge(out[k], v) if isinstance(v, Mapping) and isinstance(
            out.get(k), dict) else v
    return out


def derive_config(out: Path, *, listen: list[str], robot: str = "rcamc1",
                  base: Path = COMMANDS_CONFIG, extra: Mapping[str, Any] | None = None) -> Path:
    """Write a configuration layered on ``base`` with these endpoints and robot id."""
    data: dict[str, Any] = {"base": str(base.resolve()),
                            "telemetry": {"robot": robot, "listen": listen}}
    if extra:
        data = _merge(data, extra)
    out.write_text(yaml.safe_dump(data, sort_keys=False))
    return out


def query(session: zenoh.Session, selector: str, payload: bytes | str | None = None,
          timeout: float = 2.0) -> list[tuple[bool, dict[str, Any]]]:
    """(ok, decoded JSON body) of every reply to one get. An error reply that is not JSON
    (Zenoh's own, e.g. ``Timeout`` when no queryable answered in time) comes as
    ``(False, {"error": text})``."""
    out: list[tuple[bool, dict[str, Any]]] = []
    data = payload.encode() if isinstance(payload, str) else payload
    for reply in session.get(selector, payload=data, timeout=timeout):
        if reply.ok is not None:
            out.append((True, json.loads(reply.ok.payload.to_bytes())))
        elif reply.err is not None:
            text = reply.err.payload.to_bytes().decode("utf-8", "replace")
            try:
                out.append((False, json.loads(text)))
            except json.JSONDecodeError:
                out.append((False, {"error": text}))
    return out


@dataclass(frozen=True)
class Received:
    """One sample a :class:`Collector` received."""

    key: str
    body: dict[str, Any]
    wall: float  # receive time, Unix s
    encoding: str


class Collector:
    """Subscribes to a key expression and keeps every decoded sample (thread-safe)."""

    def __init__(self, session: zenoh.Session, key_expr: str) -> None:
        self.samples: list[Received] = []
        self._cond = threading.Condition()
        self._sub = session.declare_subscriber(key_expr, self._on)

    def _on(self, sample: zenoh.Sample) -> None:
        rec = Received(str(sample.key_expr), json.loads(sample.payload.to_bytes()),
                       time.time(), str(sample.encoding))
        with self._cond:
            self.samples.append(rec)
            self._cond.notify_all()

    def of(self, name: str) -> list[Received]:
        """Samples whose key ends in ``/name``."""
        with self._cond:
            return [s for s in self.samples if s.key.endswith("/" + name)]

    def wait(self, predicate: Callable[[list[Received]], bool], timeout: float) -> bool:
        """Wait until ``predicate(samples)`` holds; False on time-out."""
        with self._cond:
            return self._cond.wait_for(lambda: predicate(self.samples), timeout)

    def close(self) -> None:
        """Stop subscribing."""
        undeclare(self._sub)


READY_TIMEOUT = 180.0
"""s for a daemon subprocess to answer its status query: 3-4 s on a quiet machine, over
30 s seen with two daemons starting at once on a loaded one (imports, MuJoCo, planning)."""


class DaemonProcess:
    """``python -m wmmd.cli run --config CFG ARGS`` in a subprocess, output to files."""

    def __init__(self, config: Path, workdir: Path, *args: str, name: str = "daemon") -> None:
        self.log = workdir / f"{name}.log"
        env = {**os.environ, "PYTHONUNBUFFERED": "1"}
        with self.log.open("wb") as log:
            self.proc = subprocess.Popen(
                [sys.executable, "-m", "wmmd.cli", "run", "--config", str(config), *args],
                stdout=log, stderr=subprocess.STDOUT, cwd=ROOT, env=env)

    def wait_ready(self, session: zenoh.Session, robot: str, timeout: float = READY_TIMEOUT
                   ) -> dict[str, Any]:
        """Poll ``wmm/<robot>/status`` until it answers; return the status."""
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            if self.proc.poll() is not None:
                raise RuntimeError(f"daemon exited with {self.proc.returncode}:\n"
                                   + self.log.read_text()[-3000:])
            replies = query(session, keys.key(robot, keys.STATUS), timeout=2.0)
            if replies and replies[0][0]:
                return replies[0][1]
        raise TimeoutError(f"daemon not ready within {timeout} s:\n"
                           + self.log.read_text()[-3000:])

    def stop(self, timeout: float = 20.0) -> int:
        """SIGTERM and wait; SIGKILL if it does not exit; return the exit code."""
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
            try:
                self.proc.wait(timeout)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(5)
        return int(self.proc.returncode)


def make_test_certs(directory: Path, names: tuple[str, ...] = (
        "daemon", "operator", "intruder")) -> Path:
    """A throw-away CA and one certificate per common name (SAN 127.0.0.1, localhost)
    signed by it, with ``openssl``: ``ca.pem``, ``NAME.pem``, ``NAME.key``."""
    directory.mkdir(parents=True, exist_ok=True)

    def run(*cmd: str) -> None:
        subprocess.run(["openssl", *cmd], cwd=directory, check=True, capture_output=True)

    ec = ("-newkey", "ec", "-pkeyopt", "ec_paramgen_curve:prime256v1", "-nodes")
    run("req", "-x509", *ec, "-keyout", "ca.key", "-out", "ca.pem", "-days", "2",
        "-subj", "/CN=wmmd-test-ca")
    ext = ("subjectAltName=DNS:localhost,IP:127.0.0.1\nbasicConstraints=CA:FALSE\n"
           "keyUsage=digitalSignature,keyEncipherment\n"
           "extendedKeyUsage=serverAuth,clientAuth\n")
    for cn in names:
        (directory / f"{cn}.ext").write_text(ext)
        run("req", *ec, "-keyout", f"{cn}.key", "-out", f"{cn}.csr", "-subj", f"/CN={cn}")
        run("x509", "-req", "-in", f"{cn}.csr", "-CA", "ca.pem", "-CAkey", "ca.key",
            "-CAcreateserial", "-out", f"{cn}.pem", "-days", "2", "-extfile", f"{cn}.ext")
    return directory


def close_all(*things: Collector | zenoh.Session | None) -> None:
    """Close collectors and sessions, ignoring None."""
    for t in things:
        if isinstance(t, Collector):
            t.close()
        elif t is not None:
            close(t)
