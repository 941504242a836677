"""Start-up: the nodes' notifier callbacks, the steps by SDO (in a pool of one thread per
node: before SYNC at the start-up; while the cycle runs for a node a reset configures again),
the check that every drive stops on its own when the master is gone, and the LWA4
commutation search.

The sequence itself (docs/can.md "Start-up") is :meth:`SocketCanDriver._startup`; every
step here raises :class:`NodeError` naming the node, the joint and the object.
"""

from __future__ import annotations

import logging
import math
import time
from collections.abc import Callable, Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass

from canopen.sdo.exceptions import SdoAbortedError, SdoCommunicationError

from drivers.base import DriverError
from drivers.canopen import cia402, od
from drivers.canopen.cia402 import State
from drivers.canopen.cycle import BusCycle
from drivers.canopen.errordetails import MEMBERS, FaultDetails
from drivers.canopen.heartbeat import (
    HEARTBEAT_BASE,
    NMT_OPERATIONAL,
    HeartbeatConsumer,
    describe,
)
from drivers.canopen.network import (
    FRAME_BUFFER_BYTES,
    SDO_RX_BASE,
    SDO_TX_BASE,
    SYNC_ID,
    CanNetwork,
)
from drivers.canopen.node import DriveNode, StopOnLoss
from drivers.canopen.options import SocketCanOptions

logger = logging.getLogger(__name__)

FrameCallback = Callable[[int, bytearray, float], None]
"""A notifier callback: COB-ID, payload, kernel stamp (wall clock, s)."""

FAULT_RESET_POLL = 0.02
"""s between two statusword reads of a fault reset by SDO."""


@dataclass(frozen=True, slots=True)
class NodeStartup:
    """What a node's start-up by SDO found."""

    stops: StopOnLoss
    uncommutated: bool
    """An LWA4 module whose commutation search is not done (0x2050 bit 0 clear)."""
    details: FaultDetails | None = None
    """An LWA4 module found in FAULT: its 0x200B as read before the fault reset (its
    ``t`` NaN: the driver's clock is the caller's)."""


def subscribe(net: CanNetwork, nodes: Sequence[DriveNode], hb: HeartbeatConsumer,
              cycle: BusCycle, on_emcy: FrameCallback) -> None:
    """Attach every node to the network with its notifier callbacks (heartbeat, EMCY,
    TPDOs), and tell the bus monitor every COB-ID it may expect."""
    for node in nodes:
        node.attach(net.network)
        net.network.subscribe(HEARTBEAT_BASE + node.id, hb.on_frame)
        net.network.subscribe(node.emcy_id, on_emcy)
        for cob in (node.tpdo1_id, node.tpdo2_id):
            net.network.subscribe(cob, cycle.on_tpdo)
    net.monitor.known = frozenset(
        {SYNC_ID, HEARTBEAT_BASE + cycle.options.master_node_id}
        | {c for n in nodes for c in (n.tpdo1_id, n.tpdo2_id, n.emcy_id, n.rpdo_id,
                                      SDO_TX_BASE + n.id, SDO_RX_BASE + n.id,
                                      HEARTBEAT_BASE + n.id)})


def not_operational(nodes: Sequence[DriveNode], hb: HeartbeatConsumer,
                    received_once: Sequence[bool]) -> list[str]:
    """Why each node that is not yet (or no longer) NMT operational with TPDOs is not."""
    out = []
    for n, received in zip(nodes, received_once, strict=True):
        known = hb.snapshot(n.id)
        if known.state != NMT_OPERATIONAL:
            out.append(f"node {n.id} ({n.name}): {describe(known.state)} (0x1017 heartbeat)")
        elif not received:
            out.append(f"node {n.id} ({n.name}): no TPDO (0x1800/0x1801) on SYNC")
    return out


def configure_nodes(nodes: Sequence[DriveNode], options: SocketCanOptions
                    ) -> list[NodeStartup]:
    """Every node's start-up by SDO, in parallel; their errors as :func:`raise_each`."""
    with ThreadPoolExecutor(max_workers=len(nodes),
                            thread_name_prefix="canopen-startup") as pool:
        futures = [pool.submit(configure_node, n, options) for n in nodes]
        errors = [f.exception() for f in futures]
    raise_each([e for e in errors if e is not None])
    return [f.result() for f in futures]


def raise_each(errors: Sequence[BaseException]) -> None:
    """Raise a node's error as it is, the errors of several nodes as one DriverError naming
    each (in node order); nothing when there are none."""
    if len(errors) == 1:
        raise errors[0]
    if errors:
        raise DriverError(f"start-up failed on {len(errors)} nodes: "
                          + "; ".join(str(e) for e in errors)) from errors[0]


def configure_node(node: DriveNode, options: SocketCanOptions) -> NodeStartup:
    """One node's start-up by SDO (a pool thread; touches this node only: its feedback
    position and state are single assignments the cycle reads). 0x2050 is read here, before
    SYNC at the start-up: SDO answers get lost or late among the cycle's frames on a loaded
    machine (a reset's re-configuration runs beside the cycle, with the same timeouts)."""
    node.wait_present(options.boot_timeout)
    node.read_identity()
    node.check_modes()
    node.configure_pdos()
    stops = node.configure_drive(options.master_node_id)
    node.feedback.position = node.from_device(
        node.read(od.POSITION_ACTUAL), node.opts.position_scale, node.opts.zero_offset)
    sw = node.read_statusword()
    node.state = cia402.decode(sw)
    details = None
    if node.state in (State.FAULT, State.FAULT_REACTION_ACTIVE):
        details = read_error_details(node) if node.profile.lwa4 else None
        fault_reset_sdo(node, sw, options.state_timeout, details)
    return NodeStartup(stops, node.profile.lwa4 and not node.commutation_done(), details)


def read_error_details(node: DriveNode) -> FaultDetails:
    """An LWA4 module's 0x200B:1 and :3 by SDO while it is in FAULT, before a fault reset
    that may clear them; a sub the module refuses or does not answer is given up, named as
    the diagnostics channel names it."""
    details = FaultDetails(math.nan)
    for member in MEMBERS:
        try:
            data = node.upload(*member.obj)
        except SdoAbortedError as exc:
            details.refused(member, f"not supported (SDO abort 0x{exc.code:08X})")
        except SdoCommunicationError as exc:
            details.refused(member, f"no answer ({exc})")
        else:
            if len(data) == member.size:
                details.took(member, member.decode(data))
            else:
                details.refused(member, f"{len(data)} bytes, not {member.size}")
    return details


def fault_reset_sdo(node: DriveNode, statusword: int, timeout: float,
                    details: FaultDetails | None = None) -> None:
    """Fault reset by SDO before SYNC: 0x6040 = 0, then bit 7 rising, then poll 0x6041;
    ``details``: the module's 0x200B read before, named in the log line."""
    read = "" if details is None else f", error details 0x200B: {details.describe()}"
    logger.warning("node %d (%s) came up in FAULT (statusword 0x%04X%s): resetting",
                   node.id, node.name, statusword, read)
    deadline = time.monotonic() + timeout
    while True:
        node.write(od.CONTROLWORD, 0, cia402.CW_DISABLE_VOLTAGE)
        node.write(od.CONTROLWORD, 0, cia402.CW_FAULT_RESET)
        sw = node.read_statusword()
        node.state = cia402.decode(sw)
        if node.state not in (State.FAULT, State.FAULT_REACTION_ACTIVE):
            node.write(od.CONTROLWORD, 0, cia402.CW_SHUTDOWN)
            return
        if time.monotonic() > deadline:
            raise node.error(f"still in FAULT after fault reset by SDO (0x6041 statusword "
                             f"0x{sw:04X})")
        time.sleep(FAULT_RESET_POLL)


def check_stop_on_loss(nodes: Sequence[DriveNode], found: Sequence[NodeStartup],
                       allow_unsupervised: bool) -> None:
    """Log per node which stop-on-master-loss objects it accepted; the nodes that accepted
    none fail the start-up, named in one error, or with ``allow_unsupervised`` get a
    WARNING each."""
    refused: list[DriveNode] = []
    for node, result in zip(nodes, found, strict=True):
        if result.stops.any:
            logger.info("node %d (%s) stops on its own when the master is gone: %s",
                        node.id, node.name, result.stops.describe())
        elif allow_unsupervised:
            logger.warning("node %d (%s) %s: running it anyway "
                           "(socketcan.allow_unsupervised_drives)", node.id, node.name,
                           UNSUPERVISED)
        else:
            refused.append(node)
    if len(refused) == 1:
        raise refused[0].error(f"{UNSUPERVISED}; refusing to enable it (socketcan."
                               "allow_unsupervised_drives: true runs it anyway)")
    if refused:
        raise DriverError(", ".join(f"node {n.id} ({n.name})" for n in refused)
                          + f": {UNSUPERVISED}; refusing to enable them (socketcan."
                          "allow_unsupervised_drives: true runs them anyway)")


UNSUPERVISED = ("accepted none of the objects that stop a drive on its own when the master "
                "is gone (0x1016 consumer heartbeat time, 0x200E sync timeout factor, "
                "0x1400 sub5 RPDO deadline)")
"""What a node that cannot stop on its own when the master is gone did at start-up."""


STOP_GOAL = 0.1
"""s: how soon after the master's last cycle a drive should stop by itself (issue 13)."""


def slow_stops(o: SocketCanOptions) -> list[str]:
    """The configured stop-on-master-loss times above :data:`STOP_GOAL`, each named with
    its option (the RPDO deadline, a second layer, is not held to it)."""
    times = (("0x1016 master heartbeat consumer (socketcan.master_heartbeat_timeout)",
              o.master_heartbeat_timeout),
             (f"LWA4 0x200E SYNC timeout (socketcan.sync_timeout_factor {o.sync_timeout_factor}"
              f" x {o.sync_period * 1e3:g} ms)", o.sync_timeout_factor * o.sync_period))
    return [f"{what}: {t * 1e3:.0f} ms, above the {STOP_GOAL * 1e3:.0f} ms goal for a drive's "
            "own stop when the master is gone" for what, t in times if t > STOP_GOAL + 1e-9]


RECEIVE_GOAL = 1.0
"""s of the bus's frames the receive buffer should hold: a receiving thread that far
behind loses nothing."""


def receive_buffer_note(granted: int, o: SocketCanOptions, nodes: int) -> tuple[int, str]:
    """The log level and line saying how many seconds of the frames the master receives
    (each node's two TPDOs a period and its heartbeats) the ``granted`` receive buffer
    (bytes) holds: WARNING below :data:`RECEIVE_GOAL` or the ``receive_buffer`` asked."""
    rate = nodes * (2.0 / o.sync_period + 1.0 / o.heartbeat_producer_time)
    held = granted / FRAME_BUFFER_BYTES / rate
    line = (f"CAN receive buffer {granted >> 10} KiB: {held:.1f} s of the "
            f"{rate:.0f} frames/s the master receives")
    if granted < o.receive_buffer:
        return logging.WARNING, (f"{line}, not the {o.receive_buffer >> 10} KiB asked "
                                 "(socketcan.receive_buffer): raise net.core.rmem_max or give "
                                 "the daemon CAP_NET_ADMIN")
    if held < RECEIVE_GOAL:
        return logging.WARNING, (f"{line}, below {RECEIVE_GOAL:g} s: a receiving thread "
                                 "further behind loses frames (socketcan.receive_buffer)")
    return logging.INFO, line


def commutate(todo: list[DriveNode], cycle: BusCycle, options: SocketCanOptions,
              walk: Callable[[State, list[DriveNode]], None],
              check_pending: Callable[[], None]) -> None:
    """LWA4: enable the uncommutated modules ``todo`` (mode 7, setpoint held, SYNC
    running) until the search sets 0x2050 bit 0 (polled by SDO)."""
    if not todo:
        return
    logger.info("commutation search on nodes %s", [n.id for n in todo])
    walk(State.OPERATION_ENABLED, todo)
    deadline = time.monotonic() + options.commutation_timeout
    while todo:
        todo = [n for n in todo if not n.commutation_done()]
        if todo and time.monotonic() > deadline:
            raise todo[0].error(
                f"commutation search not done after {options.commutation_timeout:g} s"
                f" (0x2050 extended status bit 0 clear)")
        check_pending()
        time.sleep(cycle.period * 2.5)
