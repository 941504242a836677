"""``python -m tests.systemd.canprobe IFACE``: open a CAN_RAW socket on IFACE, send a frame
and read it back on a second socket, then tell systemd READY=1 and wait for SIGTERM (exit 0);
exit 1 at once when the socket fails.

Started under the shipped unit's hardening (a copy of wmmd.service with only ExecStart
overridden) to show that the sandbox keeps AF_CAN."""

from __future__ import annotations

import os
import signal
import socket
import struct
import sys

FRAME = struct.Struct("=IB3x8s")


def main(argv: list[str]) -> int:
    """Probe ``argv[0]``; print one line saying what happened."""
    iface = argv[0] if argv else "vcan0"
    signal.pthread_sigmask(signal.SIG_BLOCK, {signal.SIGTERM})
    try:
        rx = socket.socket(socket.AF_CAN, socket.SOCK_RAW, socket.CAN_RAW)
        tx = socket.socket(socket.AF_CAN, socket.SOCK_RAW, socket.CAN_RAW)
        rx.bind((iface,))
        tx.bind((iface,))
        rx.settimeout(2.0)
        tx.send(FRAME.pack(0x123, 2, b"\x2a\x07" + bytes(6)))
        can_id, dlc, data = FRAME.unpack(rx.recv(FRAME.size))
    except OSError as exc:
        print(f"canprobe: FAILED on {iface}: {type(exc).__name__}: {exc}", flush=True)
        return 1
    print(f"canprobe: ok on {iface} as uid {os.getuid()}: id 0x{can_id:x} dlc {dlc} "
          f"data {data[:dlc].hex()}", flush=True)
    address = os.environ.get("NOTIFY_SOCKET", "")
    if not address:
        return 0
    target = "\0" + address[1:] if address.startswith("@") else address
    ping = int(os.environ.get("WATCHDOG_USEC", "0")) / 2e6 or 3600.0
    with socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM) as s:
        s.sendto(b"READY=1", target)
        while signal.sigtimedwait({signal.SIGTERM}, ping) is None:
            s.sendto(b"WATCHDOG=1", target)
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
