"""``python -m tests.vcan [PYTEST ARGS]``: run the vcan tests where they can run.

On a host with a usable vcan (or root on a kernel with CAN: it is created) they run here;
otherwise, when User-Mode-Linux is installed, inside a guest with a real vcan0; otherwise they
are skipped with one loud line. Extra arguments go to pytest (default:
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
    if uml.uml_available():
        print(f"tests.vcan: {why}: running in User-Mode-Linux", file=sys.stderr)
        return uml.run(command, timeout=GUEST_TIMEOUT)
    print(f"!!! vcan tests SKIPPED: {why} and no linux.uml; {HOW_TO}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
