"""The daemon's own recording: an MCAP file written by a thread of its own.

The control thread only hands references on (:meth:`Recording.on_cycle`, ``on_event``,
``on_retune``: a ``put_nowait`` into a bounded queue; when it is full the item is dropped
and counted, the cycle never waits). The writer thread encodes (:mod:`wmmd.recording.codec`),
drains the driver's CAN frame tap and writes; compression works in small chunks so that no
call keeps the interpreter lock for long.

What a file holds (docs/recording.md): the attachments ``config.json`` (the whole
configuration as plain data) and, for a learning controller, ``learner.wmmdfnn`` (its
learned state when the recording started, in the state file's format); the metadata
``wmmd`` (robot, backend, controller, joints, period, the numeric libraries) and, at the
end, ``wmmd.counts`` (messages written and dropped); the channels of
:data:`wmmd.recording.codec.TOPICS`.
"""

from __future__ import annotations

import collections
import dataclasses
import datetime
import hashlib
import json
import logging
import math
import platform
import queue
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import IO, TYPE_CHECKING, Any, cast

import numpy as np
from mcap.writer import CompressionType, Writer

from wmmd.control.base import Controller, Learning
from wmmd.fnn import persist
from wmmd.recording import codec
from wmmd.recording.options import RecordingOptions
from wmmd.records import Event
from wmmd.sinks import Cycle

if TYPE_CHECKING:
    from drivers.tap import FrameTap
    from wmmd.app import Application
    from wmmd.options import WmmdConfig

logger = logging.getLogger(__name__)

CHUNK_BYTES = 64 * 1024
"""MCAP chunk size: each chunk is compressed in one call (about a millisecond or less)."""
TAP_POLL_S = 0.05
"""How often the writer drains the CAN frame tap when nothing else arrives (s)."""
CLOSE_TIMEOUT_S = 30.0
"""How long :meth:`Recording.close` waits for the writer thread to write what is queued."""
FORMAT = "1"
"""The recording's layout version (metadata ``wmmd.format``); the replay checks it."""


class RecordingError(Exception):
    """The recording cannot be made (the file exists, its directory is not writable)."""


def resolve_path(template: str, now: datetime.datetime | None = None) -> Path:
    """The file a ``recording.path`` names: ``{utc}`` → the UTC time like 20261221T183000Z."""
    when = now or datetime.datetime.now(datetime.UTC)
    return Path(template.replace("{utc}", when.strftime("%Y%m%dT%H%M%SZ")))


def config_data(cfg: WmmdConfig) -> dict[str, Any]:
    """The whole configuration as plain data (what ``wmmd.config.build`` reads back)."""
    data = dataclasses.asdict(cfg)
    for key in ("source", "digest"):
        data.pop(key)
    return data


def numeric_platform(model: Path) -> dict[str, str]:
    """What a bit-for-bit replay needs to be the same (metadata strings): Python, numpy
    and its BLAS, MuJoCo, Pinocchio, the CPU and its SIMD level, the robot description's
    SHA-256 (the replay compares each with its own)."""
    import mujoco
    import pinocchio

    deps = cast(dict[str, Any], np.show_config(mode="dicts"))
    blas = deps.get("Build Dependencies", {}).get("blas", {})
    simd = deps.get("SIMD Extensions", {}).get("found", [])
    cpu = ""
    try:
        with open("/proc/cpuinfo", encoding="utf-8") as f:
            cpu = next((line.split(":", 1)[1].strip() for line in f
                        if line.startswith("model name")), "")
    except OSError:
        pass
    return {"python": platform.python_version(), "numpy": np.__version__,
            "blas": f"{blas.get('name', '?')} {blas.get('version', '?')}",
            "mujoco": mujoco.__version__, "pinocchio": pinocchio.__version__,
            "machine": platform.machine(), "cpu": cpu, "simd": " ".join(simd),
            "model_sha256": hashlib.sha256(model.read_bytes()).hexdigest()}


def _learner_probe(controller: Controller) -> Callable[[], tuple[Any, ...]] | None:
    """What the cycle's message tells of a learning controller (control thread, cheap)."""
    if not isinstance(controller, Learning):
        return None
    fnn = controller.fnn

    def probe() -> tuple[Any, ...]:
        c = fnn.counters
        return (fnn.rules, c["samples"], c["rejected"], getattr(controller, "fallbacks", 0),
                getattr(controller, "theta", None))

    return probe


def _learner(item: tuple[Any, ...] | None) -> dict[str, Any] | None:
    if item is None:
        return None
    rules, samples, rejected, fallbacks, theta = item
    return {"rules": rules, "samples": samples, "rejected": rejected, "fallbacks": fallbacks,
            "theta": None if theta is None else codec.pack(theta)}


class Recording:
    """One MCAP file the daemon records into; :meth:`close` (idempotent) finishes it."""

    def __init__(self, path: Path, options: RecordingOptions, cfg: WmmdConfig,
                 controller: Controller, joints: tuple[str, ...], robot: str, *,
                 tap: FrameTap | None = None, command_latency: int = 0) -> None:
        """Open ``path`` (RecordingError when it exists or cannot be made) and write the
        header: the configuration, the controller's learned state now, the metadata."""
        try:
            self._file: IO[bytes] = path.open("xb")
        except OSError as exc:
            raise RecordingError(f"recording.path: cannot create {path}: {exc.strerror}"
                                 + (" (a recording is never overwritten)"
                                    if isinstance(exc, FileExistsError) else "")) from exc
        self.path = path
        self._probe = _learner_probe(controller)
        self._tap = tap
        self._queue: queue.Queue[tuple[str, int, Any]] = queue.Queue(options.queue)
        self._configs: collections.deque[tuple[int, int, dict[str, Any]]] = collections.deque()
        """Reloads' controller options (never dropped: they are rare and the replay needs
        every one): after which cycle, when, what."""
        self.counts = {"cycles": 0, "events": 0, "configs": 0, "can_frames": 0,
                       "dropped_cycles": 0, "dropped_events": 0, "errors": 0}
        self._n = 0
        """Cycles handed over so far (control thread): the next cycle's number, counted
        whether its message is written or dropped, so that a drop leaves a gap."""
        self._failed: str | None = None  # why the writer stopped (the file cannot be written)
        self._writer = Writer(self._file, chunk_size=CHUNK_BYTES,
                              compression=CompressionType.ZSTD)
        self._writer.start(profile="", library="wmmd")
        self._channels = {topic: self._writer.register_channel(
            topic=topic, message_encoding="json",
            schema_id=self._writer.register_schema(
                name=name, encoding="jsonschema", data=json.dumps(codec.SCHEMAS[name]).encode()))
            for topic, name in codec.TOPICS.items()}
        self._header(cfg, controller, joints, robot, command_latency)
        self._closed = False
        self._thread = threading.Thread(target=self._run, name="wmmd-recording", daemon=True)
        self._thread.start()
        logger.info("recording to %s", path)

    def _header(self, cfg: WmmdConfig, controller: Controller, joints: tuple[str, ...],
                robot: str, command_latency: int) -> None:
        now = time.time_ns()
        w = self._writer
        w.add_attachment(now, now, "config.json", "application/json", json.dumps(
            {"source": cfg.source, "config": config_data(cfg)}).encode())
        if isinstance(controller, Learning):
            w.add_attachment(now, now, "learner.wmmdfnn", "application/octet-stream",
                             persist.encode(*controller.fnn.export_state()))
        w.add_metadata("wmmd", {
            "format": FORMAT, "robot": robot, "backend": cfg.backend,
            "controller": controller.name, "joints": json.dumps(list(joints)),
            "period_s": repr(cfg.loop.period_s), "command_latency_cycles": str(command_latency),
            "started_ns": str(now), **numeric_platform(cfg.robot.model_path())})

    # -- the control thread ------------------------------------------------------------
    def _put(self, kind: str, item: Any) -> None:
        try:
            self._queue.put_nowait((kind, time.time_ns(), item))
        except queue.Full:
            self.counts[f"dropped_{kind}s"] += 1

    def on_cycle(self, cycle: Cycle) -> None:
        """A cycle sink (control thread): hand the cycle on, numbered, or count it
        dropped (its number then missing in the file)."""
        n, self._n = self._n, self._n + 1
        self._put("cycle", (n, cycle, None if self._probe is None else self._probe()))

    def on_event(self, event: Event) -> None:
        """An event sink (control thread)."""
        self._put("event", event)

    def on_retune(self, cfg: WmmdConfig) -> None:
        """A reload's controller options, taken before the next cycle (control thread;
        never dropped)."""
        self._configs.append((self._n - 1, time.time_ns(), dataclasses.asdict(cfg.controller)))

    def status(self) -> dict[str, object]:
        """The file and what was written and dropped so far (any thread)."""
        return {"path": str(self.path), **self.counts,
                "dropped_can_frames": 0 if self._tap is None else self._tap.dropped,
                "failed": self._failed}

    # -- the writer thread -------------------------------------------------------------
    def _add(self, topic: str, wall_ns: int, body: dict[str, Any]) -> None:
        self._writer.add_message(self._channels[topic], log_time=wall_ns,
                                 publish_time=wall_ns, data=json.dumps(body).encode())

    def _write(self, kind: str, wall_ns: int, item: Any) -> None:
        if kind == "cycle":
            n, cycle, learner = item
            self._add("/wmmd/cycle", wall_ns, codec.encode_cycle(n, cycle, _learner(learner)))
            pose = cycle.snap.odometry
            if math.isfinite(pose.x) and math.isfinite(pose.y) and math.isfinite(pose.theta):
                self._add("/tf", wall_ns, codec.encode_odometry(pose, wall_ns))
        else:
            self._add("/wmmd/events", wall_ns, codec.encode_event(item, wall_ns))
        self.counts[f"{kind}s"] += 1

    def _write_configs(self) -> None:
        while self._configs:
            after, wall_ns, options = self._configs.popleft()
            self._add("/wmmd/config", wall_ns, {"after_cycle": after, "controller": options})
            self.counts["configs"] += 1

    def _drain_tap(self) -> None:
        if self._tap is None:
            return
        frames = self._tap.drain()
        if frames:
            self._add("/wmmd/can", int(frames[0].timestamp * 1e9), codec.encode_frames(frames))
            self.counts["can_frames"] += len(frames)

    def _run(self) -> None:
        """Write until the end is queued; a file that cannot be written (OSError: the disk
        full, say) ends the recording, logged once: the queue is then only drained."""
        ended = False
        while not ended:
            try:
                item: tuple[str, int, Any] | None = self._queue.get(timeout=TAP_POLL_S)
            except queue.Empty:
                item = None
            ended = item is not None and item[0] == "end"
            if self._failed is not None:
                continue
            try:
                if item is not None and not ended:
                    self._write(*item)
                self._write_configs()
                self._drain_tap()
            except OSError as exc:
                self._failed = f"{self.path}: {exc.strerror or exc}"
                logger.error("recording stopped, the file cannot be written: %s (the cycles "
                             "after are not recorded)", self._failed)
            except Exception:  # a bug in encoding must not stop the recording of the rest
                self.counts["errors"] += 1
                if self.counts["errors"] == 1:
                    logger.exception("recording %s: a message could not be written "
                                     "(further failures counted)", self.path)

    def close(self) -> None:
        """Write what is queued, the counts, and finish the file (idempotent)."""
        if self._closed:
            return
        self._closed = True
        if self._tap is not None:
            self._tap.close()  # the frames queued so far are still drained
        try:
            self._queue.put(("end", 0, None), timeout=CLOSE_TIMEOUT_S)
        except queue.Full:  # the writer thread is gone or stuck: end without it
            logger.error("recording %s: the writer did not take the end in %.0f s",
                         self.path, CLOSE_TIMEOUT_S)
        self._thread.join(CLOSE_TIMEOUT_S)
        counts = self.status()
        try:
            if self._failed is None and not self._thread.is_alive():
                self._writer.add_metadata("wmmd.counts",
                                          {k: str(v) for k, v in counts.items()})
                cast(Any, self._writer).finish()
        except OSError as exc:
            logger.error("recording %s: cannot finish the file: %s", self.path, exc)
        finally:
            self._file.close()
        dropped = {k: v for k, v in counts.items()
                   if (k.startswith("dropped") or k == "errors") and v}
        if dropped:
            logger.warning("recording %s: dropped %s", self.path, dropped)
        logger.info("recording %s: %d cycles, %d events, %d CAN frames", self.path,
                    self.counts["cycles"], self.counts["events"], self.counts["can_frames"])


def attach(app: Application, cfg: WmmdConfig, path: Path) -> Recording:
    """Record ``app``'s cycles, events and reloads into ``path`` (main thread, after the
    learned state was loaded and before the first cycle); RecordingError as
    :class:`Recording`. The caller closes it after the daemon closed."""
    daemon = app.daemon
    driver = daemon.driver
    options = cfg.recording
    tap = driver.open_frame_tap(options.can_queue) if options.can_frames else None
    try:
        rec = Recording(path, options, cfg, daemon.controller,
                        tuple(j.name for j in driver.joints), cfg.telemetry.robot, tap=tap,
                        command_latency=driver.command_latency_cycles)
    except BaseException:
        if tap is not None:
            tap.close()  # nobody will drain it
        raise
    app.cycle_sinks.append(rec.on_cycle)
    app.event_sinks.append(rec.on_event)
    app.reconfigure_hooks.append(rec.on_retune)
    app.status_parts["recording"] = rec.status
    return rec
