"""Options of the SocketCAN / CANopen backend, one frozen dataclass per concept.

Everything about the bus is configuration: channel, node ID, drive profile and scaling per
joint, PDO layout, SYNC period, heartbeat times and timeouts. The bitrate is documented here
but set by the system (``ip link set can0 type can bitrate 500000`` or systemd-networkd's
``[CAN] BitRate=``), never by the daemon. Units are SI (s, rad, N·m) unless a field says
it is in device units.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Literal

ProfileName = Literal["schunk_lwa4p", "cia402_csv", "cia402_cst"]

DEG_MILLI_PER_RAD = 180_000.0 / math.pi
"""LWA4 position / velocity units: 0.001° (57295.7795 per rad)."""


@dataclass(frozen=True, slots=True)
class JointBusOptions:
    """One joint's drive on the bus: node, profile, scaling and loop gains.

    Device value = ``sign · scale · (SI value − zero offset)`` (the offset for positions
    only). The torque scale of 0x6077 / 0x60B2 / 0x6071 is calibration: the LWA4's torque
    units are not published, a CiA 402 drive's are thousandths of its rated torque.
    """

    name: str = field(metadata={"doc": "joint name, as in robot.joints"})
    node_id: int = field(metadata={"doc": "CANopen node ID", "min": 1, "max": 127})
    profile: ProfileName = field(metadata={
        "doc": "drive profile: schunk_lwa4p (position + effort_offset, mode 7), "
               "cia402_csv (velocity + effort_offset, mode 9), cia402_cst (effort, mode 10)"})
    position_scale: float = field(default=DEG_MILLI_PER_RAD, metadata={
        "doc": "position units per rad (0x6064, 0x60C1)", "unit": "1/rad", "min": 1e-9})
    velocity_scale: float = field(default=DEG_MILLI_PER_RAD, metadata={
        "doc": "velocity units per rad/s (0x606C, 0x60FF)", "unit": "s/rad", "min": 1e-9})
    torque_scale: float = field(default=50.0, metadata={
        "doc": "torque units per N·m (0x6077, 0x60B2, 0x6071): calibration",
        "unit": "1/(N·m)", "min": 1e-9})
    sign: int = field(default=1, metadata={
        "doc": "+1, or -1 when the drive counts against the joint's direction",
        "min": -1, "max": 1})
    zero_offset: float = field(default=0.0, metadata={
        "doc": "joint position at the drive's zero", "unit": "rad"})
    gains: tuple[float, ...] = field(default=(), metadata={
        "doc": "the drive's own loop gains where they cannot be written (write_gains: "
               "false): position loop (kp N·m/rad, kd N·m·s/rad) or velocity loop (kv "
               "N·m·s/rad, ki N·m/rad); check-config refuses a controller whose law assumes "
               "others. Empty where the gains are written: they are derived from "
               "controller.gains (docs/can.md)"})
    write_gains: bool = field(default=True, metadata={
        "doc": "write the loop gains derived from controller.gains at start-up (0x60FB "
               "sub1/2 position loop, 0x60F9 sub1/2 velocity loop, as thousandths); false: "
               "the drive's gains are fixed and stated in gains"})
    rpdo: tuple[str, ...] = field(default=(), metadata={
        "doc": "RPDO1 layout as 'index:sub' entries, e.g. ['6040:00', '60C1:01', '60B2:00']; "
               "empty: the profile's default"})
    tpdo1: tuple[str, ...] = field(default=(), metadata={
        "doc": "TPDO1 layout; empty: the profile's default ('6041:00', '6077:00', '6064:00')"})
    tpdo2: tuple[str, ...] = field(default=(), metadata={
        "doc": "TPDO2 layout; empty: the profile's default (velocity 0x606C)"})

    def __post_init__(self) -> None:
        if self.sign not in (-1, 1):
            raise ValueError(f"joint {self.name}: sign must be +1 or -1, not {self.sign}")


@dataclass(frozen=True, slots=True)
class DiagnosticsOptions:
    """The SDO side channel reading the LWA4 modules' board temperature (0x200D:1) during
    operation, at most one exchange a cycle in its slack (docs/can.md, "Diagnostics
    channel"), and the temperatures that warn and hold."""

    enabled: bool = field(default=True, metadata={
        "doc": "read every LWA4 module's board temperature while INACTIVE or ACTIVE, and a "
               "faulted module's error details (0x200B) once per fault; false: no "
               "diagnostics read (the wheel drives never are: they offer neither)"})
    interval: float = field(default=5.0, metadata={
        "doc": "time between two reads of one module's temperature (the module refreshes "
               "it every 0x200D:2 ms, 20 s from the factory: a reading is up to that much "
               "older than its age)", "unit": "s", "min": 0.05, "max": 3600.0})
    answer_time: float = field(default=0.004, metadata={
        "doc": "the longest a module may take to answer: a request goes out only when this "
               "much remains before sync_margin ahead of the next SYNC; an answer later than "
               "that is dropped and counted as a timeout", "unit": "s", "min": 0.0005,
        "max": 0.5})
    sync_margin: float = field(default=0.002, metadata={
        "doc": "how long before the next SYNC is due every answer must be in", "unit": "s",
        "min": 0.0, "max": 0.5})
    warning_temperature: float = field(default=65.0, metadata={
        "doc": "a module's board this hot or hotter: a warning event, once per crossing "
               "(an assumption: SCHUNK publishes no limit)", "unit": "°C", "min": -40.0,
        "max": 200.0})
    hold_temperature: float = field(default=75.0, metadata={
        "doc": "this hot or hotter: a warning event and the daemon to HOLD, once per "
               "crossing (an assumption)", "unit": "°C", "min": -40.0, "max": 200.0})
    hysteresis: float = field(default=3.0, metadata={
        "doc": "a crossing ends when the board is this much below its level; the next one "
               "warns again", "unit": "K", "min": 0.1, "max": 50.0})

    def __post_init__(self) -> None:
        if self.warning_temperature >= self.hold_temperature:
            raise ValueError(
                f"socketcan.diagnostics: warning_temperature ({self.warning_temperature:g} °C) "
                f"must be below hold_temperature ({self.hold_temperature:g} °C)")


@dataclass(frozen=True, slots=True)
class SocketCanOptions:
    """The SocketCAN backend: bus, timing, start-up and per-joint drives."""

    channel: str = field(default="can0", metadata={"doc": "SocketCAN interface"})
    interface: str = field(default="socketcan", metadata={
        "doc": "python-can interface: socketcan; 'virtual' only for in-process unit tests"})
    bitrate: int = field(default=500_000, metadata={
        "doc": "bus bitrate, for documentation and the bus-load estimate: it is set by the "
               "system (ip link / systemd-networkd), not by the daemon", "unit": "bit/s",
        "min": 10_000, "max": 1_000_000})
    receive_buffer: int = field(default=4 << 20, metadata={
        "doc": "socket receive buffer asked of the kernel (SO_RCVBUFFORCE with "
               "CAP_NET_ADMIN, else SO_RCVBUF up to net.core.rmem_max): how far the "
               "receiving thread may fall behind the bus before the kernel drops frames "
               "(~750 bytes a frame; the kernel's default 208 KiB held 0.4 s of the bench's "
               "traffic)", "unit": "B", "min": 65_536, "max": 1 << 30})
    master_node_id: int = field(default=127, metadata={
        "doc": "node ID of the master's heartbeat (0x700 + id), consumed by the drives",
        "min": 1, "max": 127})
    sync_period: float = field(default=0.02, metadata={
        "doc": "SYNC period = cycle period; also written as interpolation period 0x60C2 "
               "and communication cycle 0x1006", "unit": "s", "min": 0.001, "max": 0.5})
    tpdo_deadline: float = field(default=0.008, metadata={
        "doc": "how long after SYNC the cycle waits for the TPDOs before flagging a node "
               "STALE", "unit": "s", "min": 0.0005, "max": 0.5})
    heartbeat_producer_time: float = field(default=0.04, metadata={
        "doc": "heartbeat period written to every drive (0x1017)", "unit": "s",
        "min": 0.005, "max": 10.0})
    heartbeat_loss_periods: float = field(default=3.0, metadata={
        "doc": "a node is lost after this many producer periods without a heartbeat",
        "min": 1.5, "max": 20.0})
    master_heartbeat_timeout: float = field(default=0.08, metadata={
        "doc": "consumer time written to the drives (0x1016) for the master's heartbeat, "
               "which the cycle sends after every SYNC: a drive stops on its own (0x6007 "
               "quick stop where offered) when it is missing this long; 0 disables",
        "unit": "s", "min": 0.0, "max": 60.0})
    rpdo_deadline: float = field(default=0.1, metadata={
        "doc": "RPDO1 deadline written where the drive offers it (0x1400 sub5 event "
               "timer): a drive stops on its own when no RPDO came this long; 0 disables",
        "unit": "s", "min": 0.0, "max": 60.0})
    sync_timeout_factor: int = field(default=4, metadata={
        "doc": "LWA4 0x200E: missed SYNC periods before a module quick-stops on its own; "
               "0 disables", "min": 0, "max": 255})
    allow_unsupervised_drives: bool = field(default=False, metadata={
        "doc": "start drives that accepted none of 0x1016, 0x200E, 0x1400 sub5 (they would "
               "not stop on their own when the master is gone), with a WARNING each; "
               "false: such a drive fails the start-up"})
    sdo_timeout: float = field(default=0.3, metadata={
        "doc": "SDO response timeout", "unit": "s", "min": 0.01, "max": 10.0})
    boot_timeout: float = field(default=2.0, metadata={
        "doc": "time for every node to answer its first SDO at start-up", "unit": "s",
        "min": 0.1, "max": 60.0})
    state_timeout: float = field(default=1.0, metadata={
        "doc": "time for a drive's CiA 402 state machine to reach the requested state",
        "unit": "s", "min": 0.05, "max": 30.0})
    commutation_timeout: float = field(default=10.0, metadata={
        "doc": "time for an LWA4 commutation search (0x2050 bit 0)", "unit": "s",
        "min": 0.1, "max": 120.0})
    reset_timeout: float = field(default=30.0, metadata={
        "doc": "the longest a fault reset may keep the control thread (a re-configuration by "
               "SDO and a commutation search among it): the systemd watchdog is extended to "
               "it meanwhile; at least boot_timeout + commutation_timeout + 2 x state_timeout",
        "unit": "s", "min": 1.0, "max": 600.0})
    hold_cycles: int = field(default=5, metadata={
        "doc": "cycles the setpoint is held at the measured position after enabling",
        "min": 1, "max": 1000})
    stall_cycles: int = field(default=3, metadata={
        "doc": "while ACTIVE, once the control loop has read, cycles the bus may run "
               "without it (holding) before the backend faults", "min": 1, "max": 1000})
    send_error_limit: int = field(default=5, metadata={
        "doc": "consecutive failed sends that fault the backend (a full transmit queue, "
               "ENOBUFS, among them: counted, not fatal before this many in a row; half a "
               "cycle's frames at the bench's 8 nodes)", "min": 1, "max": 1000})
    bus_error_limit: int = field(default=20, metadata={
        "doc": "more than this many bus errors (error frames of a protocol violation, bus "
               "error or missing ACK) within error_window fault the backend; fewer are "
               "counted and logged once per episode: docs/can.md (\"CAN errors\")",
        "min": 0, "max": 100_000})
    tx_timeout_limit: int = field(default=0, metadata={
        "doc": "more than this many TX-timeout error frames within error_window fault the "
               "backend (0: the first): a frame the controller could not send in time",
        "min": 0, "max": 100_000})
    error_window: float = field(default=1.0, metadata={
        "doc": "the window of bus_error_limit and tx_timeout_limit; also how long an error "
               "episode must be quiet to end (its summary logged) and a reset waits after a "
               "rate past its limit", "unit": "s", "min": 0.01, "max": 60.0})
    stop_deceleration: float = field(default=2.0, metadata={
        "doc": "controlled stop at shutdown: deceleration limit", "unit": "rad/s²",
        "min": 0.01})
    stop_jerk: float = field(default=20.0, metadata={
        "doc": "controlled stop at shutdown: jerk limit", "unit": "rad/s³", "min": 0.1})
    stop_timeout: float = field(default=2.0, metadata={
        "doc": "longest controlled stop at shutdown before the drives are disabled",
        "unit": "s", "min": 0.0, "max": 30.0})
    diagnostics: DiagnosticsOptions = field(default_factory=DiagnosticsOptions, metadata={
        "doc": "the SDO side channel reading the LWA4 modules' board temperature during "
               "operation, and its thresholds"})
    joints: tuple[JointBusOptions, ...] = field(default=(), metadata={
        "doc": "the drive of every robot joint (the bench's: config/wmmd-vcan.yaml); a "
               "robot joint without an entry is refused"})

    def __post_init__(self) -> None:
        ids = [j.node_id for j in self.joints]
        dup = sorted({i for i in ids if ids.count(i) > 1})
        if dup:
            raise ValueError(f"socketcan.joints: node ID(s) {dup} used twice")
        if self.master_node_id in ids:
            raise ValueError(f"socketcan.master_node_id {self.master_node_id} is a drive's ID")
        least = self.boot_timeout + self.commutation_timeout + 2 * self.state_timeout
        if self.reset_timeout < least:
            raise ValueError(f"socketcan.reset_timeout ({self.reset_timeout:g} s) must be at "
                             f"least boot_timeout + commutation_timeout + 2 x state_timeout "
                             f"({least:g} s)")

    def joint(self, name: str) -> JointBusOptions:
        """The bus options of joint ``name``."""
        for j in self.joints:
            if j.name == name:
                return j
        raise KeyError(f"socketcan.joints: no entry for joint {name!r}")
