"""``python -m tests.uml [options] -- COMMAND...``: run COMMAND in a User-Mode-Linux guest
with a real vcan0, in the caller's directory, and exit with its exit code.

The kernel is chosen at run time (:mod:`tests.uml.kernel`; ``$WMMD_UML_KERNEL`` forces it);
when none boots here the one line saying why is printed and the exit status is 125."""

from __future__ import annotations

import argparse
import logging
import sys
from pathlib import Path

from tests.uml import EXIT_NO_RESULT, NoKernelError, kernel, run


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
                        help="choose the kernel (probe, fetch), print it; exit 0 if one boots")
    parser.add_argument("command", nargs=argparse.REMAINDER)
    args = parser.parse_args(argv)
    command = args.command[1:] if args.command[:1] == ["--"] else args.command
    if not command and not args.check:
        parser.error("no command given (python -m tests.uml -- COMMAND ...)")
    logging.basicConfig(level=logging.INFO, format="tests.uml: %(message)s")
    try:
        kernel()
    except NoKernelError as e:
        print(f"tests.uml: {e}", file=sys.stderr)
        return 1 if args.check else EXIT_NO_RESULT
    if args.check:
        return 0
    extra = dict(e.split("=", 1) for e in args.env)
    return run(command, writable=args.rw, env=extra, timeout=args.timeout, mem_mb=args.mem)


if __name__ == "__main__":
    sys.exit(main())
