"""The daemon on the SocketCAN backend against the emulator, as separate processes on a vcan.

``wmmd emulate`` plays the drives, ``wmmd run`` drives them, candump records the bus; every
check of the bus is made from the record (``out/can/<test>.log``), not from the daemon's
own counters. On a host vcan the bench is ``config/wmmd-vcan.yaml`` (20 ms, MuJoCo physics
in the emulator) and the issue's targets are asserted; under User-Mode-Linux it is
``tests/vcan/wmmd-vcan-uml.yaml`` (50 ms, the ideal plant: MuJoCo steps ~200x slower there)
and the figures are measured, recorded in ``out/can/figures.txt`` and held to looser bounds.
"""

from __future__ import annotations

import bisect
import json
import math
import signal
import subprocess
import sys
import time
from collections.abc import Callable, Iterator
from pathlib import Path

import can
import pytest

from tests.vcan.conftest import CHANNEL
from tests.vcan.procs import (
    BENCH,
    NODES,
    PERIOD,
    PLANT,
    RECORD_DIR,
    START_TIMEOUT,
    TARGETS,
    DaemonProcess,
    EmulatorProcess,
    figure,
)
from tests.vcan.record import (
    BusRecorder,
    assert_shutdown,
    frames_between_syncs,
    sync_period_stats,
)

pytestmark = pytest.mark.vcan

EXIT_TIMEOUT = 120.0
"""s: from the end of a run to the process's exit (normally 1-3 s; a walk that fails takes
state_timeout, 10 s, each)."""



def config(tmp_path: Path, name: str, text: str) -> Path:
    """A configuration in ``tmp_path`` on top of the bench's."""
    path = tmp_path / f"{name}.yaml"
    path.write_text(f"base: {BENCH}\n{text}")
    return path


def mujoco_lap_rms(tmp_path: Path) -> float:
    """Arm RMS error (rad) of the same task and controller on the MuJoCo backend (lockstep):
    the baseline."""
    cfg = config(tmp_path, "mujoco", "backend: mujoco\nautostart: true\nlaps: 1\n"
                                     "telemetry: {enabled: false}\n")
    summary = tmp_path / "mujoco.json"
    wmmd = Path(sys.executable).with_name("wmmd")
    subprocess.run([str(wmmd), "run", "--config", str(cfg), "--lockstep", "--duration", "25",
                    "--summary-json", str(summary)], check=True, capture_output=True,
                   timeout=600)
    laps = json.loads(summary.read_text())["laps"]
    assert laps, "the MuJoCo baseline ran no lap"
    return float(laps[0]["arm_rms_rad"])


def test_daemon_tracks_the_open_door_task_over_the_bus(
        emulator_factory: Callable[..., EmulatorProcess], recorder: BusRecorder,
        tmp_path: Path) -> None:
    emulator_factory(plant=PLANT)
    summary = tmp_path / "summary.json"
    recording = tmp_path / "open-door.mcap"
    daemon = DaemonProcess(config(tmp_path, "run", "autostart: true\nlaps: 1\n"),
                           RECORD_DIR / "daemon-open-door.log", "--summary-json", str(summary),
                           "--record", str(recording))
    try:
        daemon.expect("state IDLE -> HOLD", START_TIMEOUT)
        daemon.expect("state HOLD -> RUNNING", 30)
        t_run = time.time()
        daemon.expect("task open_door done", 120)
        t_done = time.time()
    finally:
        rc = daemon.stop(timeout=60)
    assert rc == 0, f"wmmd run exited {rc}; log {daemon.log}"
    frames = recorder.stop()
    bus_rms = float(json.loads(summary.read_text())["laps"][0]["arm_rms_rad"])
    mujoco_rms = mujoco_lap_rms(tmp_path)
    ratio = bus_rms / mujoco_rms
    figure(f"open door over the bus ({PLANT} plant, {PERIOD * 1e3:.0f} ms): arm RMS "
           f"{bus_rms:.5f} rad vs MuJoCo backend {mujoco_rms:.5f} rad: {ratio:.2f}x")
    # Under UML the guest's share of the host decides these (2.9x quiet, 13.6x beside four
    # busy processes: the loop then takes 110 ms of a 50 ms period): figures, held only to
    # bounds a hang or a broken bus path would break. The targets hold on a host vcan.
    assert ratio <= (1.5 if TARGETS else 100.0), f"tracking {ratio:.2f}x the MuJoCo backend's"

    running = [m for m in frames if t_run <= m.timestamp <= t_done]
    stats = sync_period_stats(running, PERIOD)
    figure(f"SYNC while the task ran: {stats}")
    assert abs(stats.mean - PERIOD) <= (0.0002 if TARGETS else PERIOD), stats
    if TARGETS:
        assert stats.p99_deviation <= 0.002, stats
    missed = {}
    for node in NODES:
        counts = frames_between_syncs(running, 0x200 + node)
        missed[node] = sum(1 for c in counts if c == 0)
        assert missed[node] <= (0 if TARGETS else len(counts) // 2), \
            f"node {node} missed its RPDO in {missed[node]} of {len(counts)} cycles"
    figure(f"SYNC periods without a node's RPDO while the task ran (node: count): {missed}")
    assert_shutdown(frames, NODES, path=DISABLE_FROM_ENABLED)
    assert_recorded_as_the_bus_saw_it(recording, frames)


def assert_recorded_as_the_bus_saw_it(recording: Path, frames: list[can.Message]) -> None:
    """The daemon's own recording (docs/recording.md) holds every TPDO candump saw while it
    recorded, each with the kernel's receive stamp, and its replay is exact."""
    from mcap.reader import make_reader

    with recording.open("rb") as f:
        tapped = [fr for _, _, m in make_reader(f).iter_messages(topics=["/wmmd/can"])
                  for fr in json.loads(m.data)["frames"]]
    rx = [fr for fr in tapped if fr["rx"] and 0x181 <= fr["id"] <= 0x188]
    t0, t1 = rx[0]["t"] - 0.01, rx[-1]["t"] + 0.01  # candump's stamps: whole microseconds
    seen = [m for m in frames if 0x181 <= m.arbitration_id <= 0x188 and t0 <= m.timestamp <= t1]
    stamps: dict[tuple[int, str], list[float]] = {}
    for m in seen:
        stamps.setdefault((m.arbitration_id, bytes(m.data).hex()), []).append(m.timestamp)
    worst = max(_nearest(stamps.get((fr["id"], fr["data"]), []), fr["t"]) for fr in rx)
    figure(f"recording over the bus: {len(tapped)} frames, {len(rx)} TPDOs of candump's "
           f"{len(seen)} in that time, each found there within {worst * 1e3:.3f} ms")
    assert worst < 0.005, "a recorded TPDO candump did not see (id, data, kernel stamp)"
    assert len(rx) >= 0.99 * len(seen), f"recorded {len(rx)} TPDOs, candump saw {len(seen)}"
    replay = subprocess.run([str(Path(sys.executable).with_name("wmmd")), "replay",
                             str(recording), "--json"], capture_output=True, text=True,
                            timeout=600, check=False)
    assert replay.returncode == 0, replay.stderr
    assert json.loads(replay.stdout)["exact"] is True


def _nearest(times: list[float], t: float) -> float:
    """|t − the nearest of ``times``| (sorted ascending; inf when empty)."""
    k = bisect.bisect_left(times, t)
    return min((abs(times[i] - t) for i in (k - 1, k) if 0 <= i < len(times)), default=math.inf)


@pytest.fixture(scope="module")
def emulator_process() -> Iterator[EmulatorProcess]:
    """One emulator process for the daemon runs below (its start-up costs seconds)."""
    emu = EmulatorProcess(CHANNEL, RECORD_DIR / "daemon-shared.emulator.log", plant=PLANT)
    yield emu
    emu.stop()


@pytest.fixture
def shared_emulator(emulator_process: EmulatorProcess) -> EmulatorProcess:
    """The shared emulator with every injected fault cleared: each test starts as after a
    power cycle of the faults' causes, whatever the test before it left (a drive left in
    FAULT is reset by the daemon's start-up, as on the robot)."""
    for node in NODES:
        emulator_process.inject(f"clear {node}")
    return emulator_process


DISABLE_FROM_ENABLED = (0x0007, 0x0006)
"""The controlwords from Operation Enabled before disable voltage: disable operation, shut
down (the drives hold the joint while the brakes engage)."""
DISABLE_FROM_QUICK_STOP = (0x0002,)
"""A latched quick stop ends in disable voltage (once every joint rests)."""


def end_by_duration(daemon: DaemonProcess, emu: EmulatorProcess, cfg: Path) -> None:
    """Nothing to do: ``--duration`` ends the run (in HOLD: autostart is off)."""


def end_by_sigint(daemon: DaemonProcess, emu: EmulatorProcess, cfg: Path) -> None:
    """SIGINT while a task runs: the daemon ramps to rest (STOPPING), then HOLD."""
    daemon.expect("state HOLD -> RUNNING", 30)
    daemon.proc.send_signal(signal.SIGINT)
    daemon.expect("state RUNNING -> STOPPING", 30)
    daemon.expect("state STOPPING -> HOLD", 60)


def end_by_sigterm(daemon: DaemonProcess, emu: EmulatorProcess, cfg: Path) -> None:
    """SIGTERM in HOLD."""
    daemon.proc.send_signal(signal.SIGTERM)


def end_after_a_drive_fault(daemon: DaemonProcess, emu: EmulatorProcess, cfg: Path) -> None:
    """A drive falls into FAULT (its cause kept until cleared): every drive quick-stopped,
    the daemon in FAULT; then SIGTERM."""
    emu.inject("fault 5")
    line = daemon.expect("-> FAULT", 10)
    assert "node 5" in line, line
    daemon.proc.send_signal(signal.SIGTERM)


ENDINGS = {  # way: (configuration, extra arguments, ending, controlwords before 0, faulted)
    "duration": ("", ("--duration", "3"), end_by_duration, DISABLE_FROM_ENABLED, ()),
    "sigint": ("autostart: true\nlaps: 1\n", (), end_by_sigint, DISABLE_FROM_ENABLED, ()),
    "sigterm": ("", (), end_by_sigterm, DISABLE_FROM_ENABLED, ()),
    "fault": ("", (), end_after_a_drive_fault, DISABLE_FROM_QUICK_STOP, (5,)),
}


@pytest.mark.parametrize("way", list(ENDINGS))
def test_every_way_a_run_ends_leaves_the_drives_disabled(
        way: str, shared_emulator: EmulatorProcess, recorder: BusRecorder,
        tmp_path: Path) -> None:
    text, extra, end, path, faulted = ENDINGS[way]
    cfg = config(tmp_path, way, text)
    daemon = DaemonProcess(cfg, RECORD_DIR / f"daemon-end-{way}.log", *extra)
    try:
        daemon.expect("state IDLE -> HOLD", START_TIMEOUT)
        t_end = time.time()
        end(daemon, shared_emulator, cfg)
        if way == "duration":
            t_end += 3.0  # --duration counts from the first cycle: about then
        rc = daemon.wait(EXIT_TIMEOUT)
        t_exit = time.time()
    finally:
        daemon.stop(timeout=60)
    log = daemon.log.read_text()
    assert rc == 0, f"wmmd run exited {rc} after its {way}; log {daemon.log}"
    assert "wmmd run summary" in log, log[-3000:]
    assert "Traceback" not in log and "ERROR drivers.canopen.backend: shutdown" not in log, \
        log[-3000:]
    frames = recorder.stop()
    t_stop = assert_shutdown(frames, NODES, path=path, faulted=faulted)
    figure(f"run ended by {way}: NMT stop {(t_stop - t_end) * 1e3:.0f} ms after the "
           f"request, process exit {(t_exit - t_end) * 1e3:.0f} ms")
