"""``python -m tests.uml [options] -- COMMAND...``: run COMMAND in a User-Mode-Linux guest
with a real vcan0, in the caller's directory, and exit with its exit code."""

from __future__ import annotations

import argparse
import logging
import sys
from pathlib import Path

from tests.uml import run, uml_available


def main(argv: list[str] | None = None) -> int:
    """Parse the options, boot the guest, return the command's exit code."""
    parser = argparse.ArgumentParser(prog="python -m tests.uml", description=__doc__)
    parser.add_argument("--timeout", type=float, default=900.0, help="s (default 900)")
    parser.add_argument("--mem", type=int, default=768, help="guest RAM in MiB (default 768)")
    parser.add_argument("--rw", type=Path, action="append", default=None,
                        help="host directory writable in the guest (repeatable; default: cwd)")
    parser.add_argument("--env", action="append", default=[], metavar="KEY=VALUE",
                        help="extra variable for the guest command (repeatable)")
    parser.add_argument("--check", action="store_true",
                        help="exit 0 if linux.uml is installed, 1 otherwise")
    parser.add_argument("command", nargs=argparse.REMAINDER)
    args = parser.parse_args(argv)
    if args.check:
        return 0 if uml_available() else 1
    command = args.command[1:] if args.command[:1] == ["--"] else args.command
    if not command:
        parser.error("no command given (python -m tests.uml -- COMMAND ...)")
    logging.basicConfig(level=logging.INFO, format="tests.uml: %(message)s")
    extra = dict(e.split("=", 1) for e in args.env)
    return run(command, writable=args.rw, env=extra, timeout=args.timeout, mem_mb=args.mem)


if __name__ == "__main__":
    sys.exit(main())
