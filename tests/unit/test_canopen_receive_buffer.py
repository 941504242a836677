"""The CAN socket's receive buffer: asked past net.core.rmem_max where the process may,
and the start-up line saying how many seconds of the bus's frames it holds."""

from __future__ import annotations

import logging
import os
import socket
from dataclasses import replace
from pathlib import Path

import pytest

from drivers.canopen.network import FRAME_BUFFER_BYTES, SO_RCVBUFFORCE, enlarge_receive_buffer
from drivers.canopen.options import SocketCanOptions
from drivers.canopen.startup import RECEIVE_GOAL, receive_buffer_note

RMEM_MAX = int(Path("/proc/sys/net/core/rmem_max").read_text())


@pytest.mark.skipif(os.geteuid() != 0, reason="SO_RCVBUFFORCE needs CAP_NET_ADMIN")
def test_root_gets_a_buffer_past_rmem_max() -> None:
    size = 4 * RMEM_MAX  # SO_RCVBUF alone stops at 2 x rmem_max
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as sock:  # any socket: SOL_SOCKET
        assert enlarge_receive_buffer(sock, size) == size
        assert sock.getsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF) == size


class NoCapability:
    """A socket of a process without CAP_NET_ADMIN (this one may run as root)."""

    def __init__(self) -> None:
        self.real = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)

    def setsockopt(self, level: int, option: int, value: int) -> None:
        if option == SO_RCVBUFFORCE:
            raise PermissionError(1, "Operation not permitted")
        self.real.setsockopt(level, option, value)

    def getsockopt(self, level: int, option: int) -> int:
        return int(self.real.getsockopt(level, option))


def test_without_the_capability_the_kernel_caps_the_buffer_at_rmem_max() -> None:
    sock = NoCapability()
    try:
        granted = enlarge_receive_buffer(sock, 4 * RMEM_MAX)  # type: ignore[arg-type]
    finally:
        sock.real.close()
    assert granted == 2 * RMEM_MAX  # what the kernel reports of the capped request


BUS = SocketCanOptions(sync_period=0.02, heartbeat_producer_time=0.04)
RATE = 8 * (2 / 0.02 + 1 / 0.04)  # frames/s the master receives from 8 nodes


def test_the_granted_buffer_is_said_in_seconds_of_the_bus_frames() -> None:
    level, line = receive_buffer_note(BUS.receive_buffer, BUS, 8)
    held = BUS.receive_buffer / FRAME_BUFFER_BYTES / RATE
    assert held >= RECEIVE_GOAL
    assert level == logging.INFO
    assert line == f"CAN receive buffer 4096 KiB: {held:.1f} s of the {RATE:.0f} frames/s " \
                   "the master receives"


def test_a_buffer_capped_below_the_one_asked_is_a_warning_naming_the_remedy() -> None:
    level, line = receive_buffer_note(425_984, BUS, 8)
    assert level == logging.WARNING
    # 425984 B / 750 B a frame / 1000 frames/s
    assert line.startswith("CAN receive buffer 416 KiB: 0.6 s of the 1000 frames/s")
    assert "not the 4096 KiB asked (socketcan.receive_buffer)" in line
    assert "net.core.rmem_max" in line and "CAP_NET_ADMIN" in line


def test_a_buffer_asked_too_small_for_a_second_of_frames_is_a_warning() -> None:
    small = replace(BUS, receive_buffer=1 << 19)
    level, line = receive_buffer_note(1 << 19, small, 8)
    assert level == logging.WARNING
    assert "below 1 s: a receiving thread further behind loses frames" in line
    assert "rmem_max" not in line
