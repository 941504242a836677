"""Compare two figure files of the deterministic lockstep benchmarks, timing keys excluded.

``python -m tests.compare_figures BEFORE.json AFTER.json`` prints ``IDENTICAL`` and exits 0
when the two JSON documents (e.g. ``wmmd paper --json`` or ``wmmd bench tracking --json``
before and after a behaviour-preserving change) agree in every key but the timings
(``*_us``, ``*_ms``, ``wall_s``, ``seconds``, ``elapsed*``); otherwise it prints each path
that differs with both values and exits 1.
"""

from __future__ import annotations

import json
import sys
from collections.abc import Iterator
from pathlib import Path
from typing import Any

TIMING_SUFFIXES = ("_us", "_ms")
TIMING_KEYS = frozenset({"wall_s", "seconds"})


def is_timing(key: str) -> bool:
    """A key whose value is a measured time (it differs from run to run)."""
    return key.endswith(TIMING_SUFFIXES) or key in TIMING_KEYS or key.startswith("elapsed")


def without_timings(value: Any) -> Any:
    """``value`` with every timing key removed, at any depth."""
    if isinstance(value, dict):
        return {k: without_timings(v) for k, v in value.items() if not is_timing(k)}
    if isinstance(value, list):
        return [without_timings(v) for v in value]
    return value


def differences(a: Any, b: Any, path: str = "") -> Iterator[str]:
    """Every path at which ``a`` and ``b`` differ, with both values."""
    if type(a) is not type(b):
        yield f"{path or '.'}: {a!r} != {b!r}"
    elif isinstance(a, dict):
        for key in sorted(set(a) | set(b)):
            yield from differences(a.get(key), b.get(key), f"{path}.{key}")
    elif isinstance(a, list):
        if len(a) != len(b):
            yield f"{path or '.'}: {len(a)} items != {len(b)} items"
        for i, (x, y) in enumerate(zip(a, b, strict=False)):
            yield from differences(x, y, f"{path}[{i}]")
    elif a != b:
        yield f"{path or '.'}: {a!r} != {b!r}"


def main(argv: list[str]) -> int:
    """Compare the two files named in ``argv``; 0 when identical, 1 when not, 2 on misuse."""
    if len(argv) != 2:
        print(__doc__, file=sys.stderr)
        return 2
    a, b = (without_timings(json.loads(Path(p).read_text())) for p in argv)
    found = list(differences(a, b))
    print("\n".join(found) if found else "IDENTICAL")
    return 1 if found else 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
