"""A progress bar on stderr for the long benchmarks (only on a terminal)."""

from __future__ import annotations

import sys
import time


def progress(done: int, total: int, label: str, t0: float) -> None:
    """Redraw the bar: ``done`` of ``total`` steps, the current step's ``label``, the
    seconds since ``t0`` (``time.monotonic``); a newline after the last step."""
    if not sys.stderr.isatty():
        return
    width = 30
    filled = width * done // total
    print(f"\r[{'#' * filled}{'.' * (width - filled)}] {done}/{total} {label:<16} "
          f"{time.monotonic() - t0:5.0f} s", end="" if done < total else "\n",
          file=sys.stderr, flush=True)
