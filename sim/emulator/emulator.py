"""The emulator: the drives of the WMM on one CAN bus, physics from a plant.

Frames are received by python-can's notifier (through the canopen network, whose callbacks
only latch data or queue the SYNC); one worker thread handles each SYNC: TPDOs out (the
state as it is), RPDOs applied, one period of physics with the drives' servo gains. A
watchdog thread plays the drives' own timers (end of a quick stop or fault reaction, SYNC
timeout, master-heartbeat consumer, RPDO deadline), counting silence on the bus as a
drive's timer does: by the frames' receive times converted to the monotonic clock
(:mod:`sim.emulator.clock`: a wall-clock step changes nothing), and while frames still wait
in this process's socket (the process was not scheduled: a loaded machine, SIGSTOP), only up
to the newest frame handled. Faults are injected with :meth:`Emulator.inject`. Nothing of the
master's CiA 402, dictionary, PDO or EMCY code is used (docs/emulator.md).
"""

from __future__ import annotations

import contextlib
import functools
import logging
import queue
import select
import threading
import time
from collections.abc import Sequence
from dataclasses import dataclass, field, replace
from typing import Any

import can
import canopen
from can.interfaces.socketcan.socketcan import SocketcanBus

from drivers.base import BaseGeometry, JointSpec
from drivers.canopen.network import FrameSender, enlarge_receive_buffer, frame_sender
from drivers.canopen.options import SocketCanOptions
from drivers.mujoco_options import MujocoOptions
from sim.emulator.clock import Clock, StampConverter
from sim.emulator.device import (
    NMT_ENTER_PRE_OPERATIONAL,
    NMT_RESET_COMMUNICATION,
    NMT_RESET_NODE,
    REGISTER_FAULT,
    SCHUNK_ERROR,
    EmulatedDrive,
)
from sim.emulator.dictionary import PRODUCER_HEARTBEAT, PROFILES, TEMPERATURE_PERIOD_MS
from sim.emulator.ds402 import Command
from sim.emulator.plant import IdealPlant, MujocoPlant, Plant, gains_by_joint
from wmmd.options import DEFAULT_CONFIG, RobotOptions, WmmdConfig, load_config

logger = logging.getLogger(__name__)

FAULT_KINDS = ("heartbeat-stop", "heartbeat-start", "emcy", "fault", "silence", "flood",
               "disable", "quickstop", "reboot", "sto", "sto-release", "heat", "tpdo-skip",
               "tpdo-short", "clear")
"""Faults :meth:`Emulator.inject` knows (``clear`` undoes the others but ``sto``, which
``sto-release`` ends, and ``heat``, which cools off by itself)."""
ERROR_CLASS_MASK = 0x1FFFFFFF
"""The bits of an error frame's CAN ID that carry its classes."""
ERROR_DLC = 8
"""bytes of an error frame (CAN_ERR_DLC)."""
BUS_KINDS = ("error-frame",)
"""Faults of the bus, not of a node (:meth:`Emulator.inject_bus`)."""
NMT_COB_ID = 0x000
SYNC_COB_ID = 0x080
RPDO1_BASE = 0x200
SDO_REQUEST_BASE = 0x600
HEARTBEAT_BASE = 0x700
BOOT_UP = bytes((0,))
WATCHDOG_SHARE = 0.5
"""Of the SYNC period between two runs of the drives' timers (10 ms at the 20 ms bench): a
timeout is acted on within half a period of its expiry. Each run costs ~1 ms of CPU under
User-Mode-Linux (8 drives, a clock read and a ``select`` per run)."""
STANDARD_ID_MASK = 0x7FF
NMT_COMMAND_BYTES = 2
NMT_RESETS = frozenset((NMT_RESET_NODE, NMT_RESET_COMMUNICATION))


BENCH_CONFIG = DEFAULT_CONFIG.parent / "wmmd-vcan.yaml"
"""The SocketCAN bench's daemon configuration: the bus the emulator plays by default."""


def mirrored_bus(cfg: WmmdConfig) -> SocketCanOptions:
    """``cfg``'s bus options, the SYNC period its loop's (as the daemon runs them)."""
    return replace(cfg.socketcan, sync_period=cfg.loop.period_s)


@functools.cache
def bench_bus() -> SocketCanOptions:
    """The bench's bus options (:data:`BENCH_CONFIG`, read once): channel, drives."""
    return mirrored_bus(load_config(BENCH_CONFIG))


@dataclass(frozen=True)
class EmulatorOptions:
    """How the emulator starts: the bus options it mirrors, the plant, initial faults."""

    bus: SocketCanOptions = field(default_factory=bench_bus)
    plant: str = "mujoco"  # mujoco | ideal
    start_in_fault: tuple[int, ...] = ()
    """Node IDs that come up in FAULT (a fault reset clears it)."""
    commutated: bool = False
    """LWA4 modules come up with the commutation search done (0x2050 bit 0)."""
    period: float = 0.0
    """Physics advanced per SYNC (s); 0: the bus options' SYNC period."""
    offset_shift: float = 0.0
    """Ideal plant: the shift of a joint's rest point (rad) by a torque offset at its peak
    torque (see :class:`IdealPlant`)."""
    temperature_period_ms: int = TEMPERATURE_PERIOD_MS
    """0x200D:2 of the LWA4 modules as they come up: how often each refreshes its board
    temperature (ms; SCHUNK's factory value 20 000, a module may be set to 1000)."""


class Receipts(can.Listener):
    """Converts every frame's receive time to the monotonic clock (the newest handled in
    ``stamps.latest``); runs in the notifier thread."""

    def __init__(self, stamps: StampConverter) -> None:
        self.stamps = stamps

    def on_message_received(self, msg: can.Message) -> None:
        """Note the frame's receive time."""
        self.stamps.convert(msg.timestamp)

    def stop(self) -> None:
        """Nothing to release."""


@functools.cache
def default_robot() -> RobotOptions:
    """The WMM as the default configuration (config/wmmd.yaml) declares it (read once)."""
    return load_config(DEFAULT_CONFIG).robot


def default_joints() -> tuple[JointSpec, ...]:
    """The default robot's joints, in driver order."""
    return tuple(j.spec() for j in default_robot().joints)


class Emulator:
    """The drives of ``options.bus.joints`` on ``options.bus.channel``."""

    def __init__(self, options: EmulatorOptions, joints: Sequence[JointSpec] | None = None,
                 geometry: BaseGeometry | None = None, plant: Plant | None = None,
                 mujoco_options: MujocoOptions | None = None, clock: Clock | None = None
                 ) -> None:
        self.options = options
        self.clock = clock or Clock()
        bus = options.bus
        self.period = options.period or bus.sync_period
        specs = {j.name: j for j in (joints or default_joints())}
        self.joints: list[JointSpec] = []
        for jb in bus.joints:
            spec = specs[jb.name]
            mode = PROFILES[jb.profile].drive_mode
            if spec.mode is not mode:
                spec = replace(spec, mode=mode)
            self.joints.append(spec)
        self.drives = [EmulatedDrive(jb, i, start_in_fault=jb.node_id in options.start_in_fault,
                                     commutated=options.commutated, period=self.period,
                                     clock=self.clock, peak_torque=spec.effort_max,
                                     temperature_period_ms=options.temperature_period_ms)
                       for i, (jb, spec) in enumerate(zip(bus.joints, self.joints,
                                                          strict=True))]
        self._by_id = {d.id: d for d in self.drives}
        self._answering = threading.Lock()  # a SYNC's TPDOs, or one injection into many
        self._gains = [d.gains() for d in self.drives]
        self.plant = plant or self._plant(geometry or default_robot().geometry(),
                                          mujoco_options)
        for d, q in zip(self.drives, self.plant.position, strict=True):
            d.update_actuals(float(q), 0.0, 0.0)
        self.network = canopen.Network()
        self.stamps = StampConverter(self.clock)
        self.receipts = Receipts(self.stamps)
        self.network.listeners.append(self.receipts)  # type: ignore[arg-type]
        self._syncs: queue.SimpleQueue[float | None] = queue.SimpleQueue()
        self._threads: list[threading.Thread] = []
        self._stop = threading.Event()
        self._floods: dict[int, threading.Event] = {}
        self.sync_count = 0
        self.late_syncs = 0
        """SYNCs whose physics was skipped because the plant fell behind real time."""
        self._closed = False
        self._send: FrameSender | None = None

    def _plant(self, geometry: BaseGeometry, mujoco_options: MujocoOptions | None) -> Plant:
        """The plant of the options, with the drives' factory servo gains."""
        if self.options.plant == "ideal":
            plant = IdealPlant(self.joints, self.period, offset_shift=self.options.offset_shift)
            plant.set_gains(self._gains)
            return plant
        base = mujoco_options or MujocoOptions(model=str(default_robot().model_path()))
        return MujocoPlant(self.joints, geometry, replace(
            base, gains=gains_by_joint(self.joints, self._gains)))

    # -- running -----------------------------------------------------------------------
    def start(self, bus: can.BusABC | None = None) -> None:
        """Open the bus, boot every drive (boot-up message, pre-operational), serve."""
        o = self.options.bus
        if bus is not None:
            self.network.bus = bus
            self.network.connect()
        else:
            self.network.connect(interface=o.interface, channel=o.channel,
                                 receive_own_messages=False, can_filters=self._filters())
        assert self.network.bus is not None
        if isinstance(self.network.bus, SocketcanBus):  # a drive loses no frame either
            granted = enlarge_receive_buffer(self.network.bus.socket, o.receive_buffer)
            logger.info("CAN receive buffer %d KiB (%d asked)", granted >> 10,
                        o.receive_buffer >> 10)
        self._send = frame_sender(self.network.bus)
        for d in self.drives:
            self.network.add_node(d.local)
            self.network.subscribe(RPDO1_BASE + d.id, self._rpdo_callback(d))
            d.send = self.network.send_message
        self.network.subscribe(NMT_COB_ID, self._on_nmt)
        self.network.subscribe(SYNC_COB_ID, self._on_sync)
        self.network.subscribe(HEARTBEAT_BASE + o.master_node_id, self._on_master_heartbeat)
        for d in self.drives:
            d.local.nmt.send_command(NMT_ENTER_PRE_OPERATIONAL)  # from INITIALISING
            self.network.send_message(HEARTBEAT_BASE + d.id, BOOT_UP)
        for target, name in ((self._worker, "emulator-sync"),
                             (self._watchdog, "emulator-watchdog")):
            t = threading.Thread(target=target, name=name, daemon=True)
            t.start()
            self._threads.append(t)
        logger.info("emulating nodes %s on %s (%s plant, %.0f ms per SYNC)",
                    [d.id for d in self.drives], o.channel, type(self.plant).__name__,
                    self.period * 1e3)

    def _filters(self) -> list[can.typechecking.CanFilter]:
        """Kernel receive filters: only what a drive consumes (NMT, SYNC, its RPDO and SDO
        requests, the master's heartbeat). Not the other drives' heartbeats, TPDOs or SDO
        responses: under User-Mode-Linux each frame costs the notifier ~0.15 ms of CPU."""
        ids = [NMT_COB_ID, SYNC_COB_ID, HEARTBEAT_BASE + self.options.bus.master_node_id]
        for d in self.drives:
            ids += [RPDO1_BASE + d.id, SDO_REQUEST_BASE + d.id]
        return [{"can_id": i, "can_mask": STANDARD_ID_MASK, "extended": False} for i in ids]

    def close(self) -> None:
        """Stop serving, heartbeats and the bus (idempotent)."""
        if self._closed:
            return
        self._closed = True
        self._stop.set()
        for ev in self._floods.values():
            ev.set()
        self._syncs.put(None)
        for t in self._threads:
            t.join(timeout=2.0)
        for d in self.drives:
            d.local.nmt.stop_heartbeat()  # type: ignore[no-untyped-call]
        try:
            self.network.disconnect()
        except (can.CanError, OSError, RuntimeError) as exc:
            logger.warning("closing the bus: %s", exc)
        self.plant.close()

    def _rpdo_callback(self, drive: EmulatedDrive):  # type: ignore[no-untyped-def]
        def on_rpdo(can_id: int, data: bytearray, timestamp: float) -> None:
            if drive.rpdo_cob_id() == can_id:
                drive.on_rpdo(bytes(data), self.stamps.convert(timestamp))
        return on_rpdo

    def _on_nmt(self, can_id: int, data: bytearray, timestamp: float) -> None:
        """Notifier thread (after the NMT slaves took the command): reset node reboots a
        drive, reset communication resets its communication objects (both boot up)."""
        if len(data) != NMT_COMMAND_BYTES or data[0] not in NMT_RESETS:
            return
        for d in self.drives:
            if data[1] in (0, d.id):
                d.reboot(application=data[0] == NMT_RESET_NODE)

    def _on_sync(self, can_id: int, data: bytearray, timestamp: float) -> None:
        """Notifier thread: the TPDOs go out at once (the state as of this SYNC: packing
        them is all the work done here); the rest of the SYNC's work is queued to the
        worker."""
        send = self._send
        if send is not None:
            with self._answering:
                for d in self.drives:
                    for cob, payload in d.tpdo_frames():
                        try:
                            send(cob, payload)
                        except (can.CanError, OSError) as exc:
                            logger.warning("node %d: TPDO 0x%03X not sent: %s", d.id, cob,
                                           exc)
        t = self.stamps.convert(timestamp)
        for d in self.drives:
            d.on_sync_received(t)  # the sync timeout watches reception, not the physics
        self._syncs.put(t)

    def _on_master_heartbeat(self, can_id: int, data: bytearray, timestamp: float) -> None:
        t = self.stamps.convert(timestamp)
        for d in self.drives:
            d.on_master_heartbeat(t, can_id - HEARTBEAT_BASE)

    def _worker(self) -> None:
        while True:
            t = self._syncs.get()
            while t is not None and not self._syncs.empty():  # physics behind: coalesce
                self.late_syncs += 1
                t = self._syncs.get()
            if t is None or self._stop.is_set():
                return
            try:
                self._handle_sync(t)
            except Exception:
                logger.exception("SYNC handling failed")

    def _handle_sync(self, now: float) -> None:
        self.sync_count += 1
        for d in self.drives:
            d.on_sync()
        gains = [d.gains() for d in self.drives]
        if gains != self._gains:
            self._gains = gains
            self.plant.set_gains(gains)
        self.plant.step([d.command() for d in self.drives])
        p, v, e = self.plant.position, self.plant.velocity, self.plant.effort
        for i, d in enumerate(self.drives):
            d.update_actuals(float(p[i]), float(v[i]), float(e[i]))

    def _watchdog(self) -> None:
        period = WATCHDOG_SHARE * self.options.bus.sync_period
        while not self._stop.wait(period):
            now = self.bus_time()
            for d in self.drives:
                d.poll(now)

    def bus_time(self) -> float:
        """Now on the frames' time (monotonic s); while received frames still wait in the
        socket, the receive time of the newest frame handled (the drives' timeouts count
        silence on the bus, not this process's lateness)."""
        now = self.clock.monotonic()
        bus = self.network.bus
        if isinstance(bus, SocketcanBus):
            try:
                if select.select([bus.socket], [], [], 0.0)[0]:
                    return self.stamps.latest
            except (OSError, ValueError):  # closing
                pass
        return now

    # -- fault injection -----------------------------------------------------------------
    def drive(self, node_id: int) -> EmulatedDrive:
        """The drive on ``node_id``."""
        try:
            return self._by_id[node_id]
        except KeyError:
            raise ValueError(f"no emulated node {node_id} (nodes: {sorted(self._by_id)})") \
                from None

    def inject_all(self, kind: str, node_ids: Sequence[int], **kw: Any) -> None:
        """:meth:`inject` into each of ``node_ids`` between the same two SYNCs (no SYNC's
        TPDOs go out in between): several nodes failing in one cycle. Every node and
        argument is checked first: a ValueError injects into none."""
        for node_id in node_ids:
            self._check(kind, self.drive(node_id), kw.get("cycles", -1))
        with self._answering:
            for node_id in node_ids:
                self.inject(kind, node_id, **kw)

    @staticmethod
    def _check(kind: str, d: EmulatedDrive, cycles: int) -> None:
        """ValueError where ``kind`` cannot be injected into ``d`` with ``cycles``."""
        if kind not in FAULT_KINDS:
            raise ValueError(f"unknown fault {kind!r}; one of {', '.join(FAULT_KINDS)}")
        if kind == "heat" and d.board is None:
            raise ValueError(f"node {d.id} is no LWA4 module: it has no 0x200D")
        if kind in ("tpdo-skip", "tpdo-short") and (cycles == 0 or cycles < -1):
            raise ValueError(f"{kind}: cycles must be at least 1 (or -1: until cleared)")

    def status(self) -> str:
        """``syncs=N`` and each node's CiA 402 state, e.g. ``3=operation_enabled``."""
        states = " ".join(f"{d.id}={d.state.name.lower()}" for d in self.drives)
        return f"syncs={self.sync_count} {states}"

    def inject_bus(self, kind: str, *, classes: int = 0x080, data: bytes = b"",
                   count: int = 1) -> None:
        """A fault of the bus (:data:`BUS_KINDS`): ``error-frame`` sends ``count``
        synthetic error frames of ``classes`` (the bits of linux/can/error.h) with
        ``data`` (padded to 8 bytes, as the kernel sends them) from the emulator's socket:
        on vcan they reach every other socket asking for error frames, as a controller's
        driver's would (no controller makes any on vcan)."""
        if kind not in BUS_KINDS:
            raise ValueError(f"unknown bus fault {kind!r}; one of {', '.join(BUS_KINDS)}")
        if not 0 < classes <= ERROR_CLASS_MASK or len(data) > ERROR_DLC or count < 1:
            raise ValueError("error-frame: classes 1...0x1FFFFFFF, data at most 8 bytes, "
                             "count at least 1")
        bus = self.network.bus
        if bus is None:
            raise ValueError("the emulator is not on a bus")
        frame = can.Message(arbitration_id=classes, is_error_frame=True, is_extended_id=False,
                            data=data.ljust(ERROR_DLC, b"\0"))
        logger.warning("injecting %d error frame(s) of classes 0x%03X", count, classes)
        for _ in range(count):
            bus.send(frame, timeout=1.0)

    def inject(self, kind: str, node_id: int, *, code: int = 0xFF00, schunk_code: int = 0xDD,
               duration: float = 1.0, persistent: bool = True,
               operational: bool = False, celsius: float = 25.0, cycles: int = -1) -> None:
        """Inject a fault into a node (see :data:`FAULT_KINDS`; ``operational``: a reboot
        comes back NMT operational; ``celsius``: ``heat``'s board temperature, °C;
        ``cycles``: how many SYNCs ``tpdo-skip`` / ``tpdo-short`` last, -1 until
        cleared). From another thread than the bus's, call :meth:`inject_all`: it holds
        the lock the SYNC's TPDOs are built under."""
        d = self.drive(node_id)
        self._check(kind, d, cycles)
        logger.warning("injecting %s into node %d", kind, node_id)
        if kind == "heartbeat-stop":
            d.injected.heartbeat_stopped = True
            d.local.nmt.stop_heartbeat()  # type: ignore[no-untyped-call]
        elif kind == "heartbeat-start":
            d.injected.heartbeat_stopped = False
            d.local.nmt.start_heartbeat(d.value(PRODUCER_HEARTBEAT))
        elif kind == "emcy":
            d.send_emcy(code, REGISTER_FAULT,
                        bytes((SCHUNK_ERROR, schunk_code)) if schunk_code else b"")
        elif kind == "fault":
            d.fall_into_fault(code, schunk_code, persistent=persistent)
        elif kind == "silence":
            d.injected.silent = True
            d.local.nmt.stop_heartbeat()  # type: ignore[no-untyped-call]
            self.network.unsubscribe(d.local.sdo.rx_cobid, d.local.sdo.on_request)
        elif kind == "flood":
            self._flood(d, duration)
        elif kind == "disable":
            d.local_command(Command.DISABLE_VOLTAGE, "injected: enable input lost")
        elif kind == "quickstop":
            d.local_command(Command.QUICK_STOP, "injected: quick-stop input")
        elif kind == "reboot":
            d.reboot(operational)
        elif kind == "sto":
            d.cut_power()
        elif kind == "sto-release":
            d.restore_power()
        elif kind == "heat":
            d.heat(celsius)
        elif kind in ("tpdo-skip", "tpdo-short"):
            if kind == "tpdo-skip":
                d.injected.tpdo_skip = cycles
            else:
                d.injected.tpdo_short = cycles
        elif kind == "clear":
            d.injected.tpdo_skip = d.injected.tpdo_short = 0
            if d.injected.silent:
                self.network.subscribe(d.local.sdo.rx_cobid, d.local.sdo.on_request)
            d.injected.silent = False
            d.injected.fault_cause = False
            if d.injected.heartbeat_stopped or d.local.nmt._send_task is None:
                d.injected.heartbeat_stopped = False
                d.local.nmt.start_heartbeat(d.value(PRODUCER_HEARTBEAT))
            ev = self._floods.pop(node_id, None)
            if ev is not None:
                ev.set()

    def _flood(self, d: EmulatedDrive, duration: float) -> None:
        """Malformed and unexpected frames from node ``d`` for ``duration`` s (1 kHz)."""
        stop = threading.Event()
        self._floods[d.id] = stop
        frames = [(0x180 + d.id, b"\x01\x02"), (0x280 + d.id, b""),
                  (0x700 + d.id, b"\x05\x05\x05"), (0x80 + d.id, b"\x00\x10"),
                  (0x6F0, b"\xde\xad\xbe\xef")]

        def run() -> None:
            bus = self.network.bus
            assert bus is not None
            end = time.monotonic() + duration
            k = 0
            while time.monotonic() < end and not stop.is_set():
                cob, data = frames[k % len(frames)]
                k += 1
                with contextlib.suppress(can.CanError):
                    bus.send(can.Message(arbitration_id=cob, data=data, is_extended_id=False),
                             timeout=0.0)
                stop.wait(0.001)

        t = threading.Thread(target=run, name=f"emulator-flood-{d.id}", daemon=True)
        t.start()
