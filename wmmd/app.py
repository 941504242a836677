"""What the application around a daemon does once per process (``wmmd run``, the benchmarks)."""

from __future__ import annotations

import sys

from wmmd.options import LoopOptions


def apply_interpreter_settings(loop: LoopOptions) -> None:
    """Set the process-wide interpreter settings of ``loop``: the thread switch interval
    ``loop.switch_interval_s`` (s), the longest a helper thread keeps the interpreter lock
    from the control thread. At start-up and after each accepted reload."""
    sys.setswitchinterval(loop.switch_interval_s)
