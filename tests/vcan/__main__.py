"""``python -m tests.vcan [PYTEST ARGS]``: run the vcan tests where they can run.

On a host with a usable vcan (or root on a kernel with CAN: it is created) they run here;
otherwise inside a User-Mode-Linux guest with a real vcan0 (the kernel chosen at run time:
:mod:`tests.uml.kernel`); when no kernel boots here they are skipped with one loud line, and in
CI (``CI=true``) the run fails with that line instead. Extra arguments go to pytest (default:
``-m vcan tests/vcan tests/contract``).
"""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

from tests import uml
from tests.vcan.conftest import HOW_TO, vcan_unavailable

GUEST_TIMEOUT = 2400.0
"""s: the whole vcan job in one guest (about 15 min here)."""


def main(argv: list[str]) -> int:
    """Run pytest on the host, in UML, or skip loudly; return pytest's exit code."""
    argv = argv[1:] if argv[:1] == ["--"] else argv
    pytest_args = argv or ["-m", "vcan", "tests/vcan", "tests/contract"]
    python = str(Path(sys.executable))
    command = [python, "-m", "pytest", *pytest_args]
    why = vcan_unavailable()
    if why is None:
        return subprocess.call(command)
    try:
        uml.kernel()
    except uml.NoKernelError as e:
        if uml.in_ci():
            print(f"!!! vcan tests FAILED (CI=true): {why}, and {e}", file=sys.stderr)
            return 1
        print(f"!!! vcan tests SKIPPED: {why}, and {e}; {HOW_TO}", file=sys.stderr)
        return 0
    print(f"tests.vcan: {why}: running in User-Mode-Linux", file=sys.stderr)
    return uml.run(command, timeout=GUEST_TIMEOUT)


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
