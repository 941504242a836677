"""Real-systemd tests: skipped, with one loud line, where no User-Mode-Linux kernel boots
(or the host has no systemd); in CI (``CI=true``) the run fails with that line instead."""

from __future__ import annotations

from pathlib import Path

import pytest

from tests import uml

HOW_TO = ("apt-get install -y --no-install-recommends user-mode-linux kmod systemd patchelf, "
          "then `.venv/bin/pytest -m systemd tests/systemd` (docs/can.md: which UML kernel runs)")
_SKIPPED = pytest.StashKey[str]()
_KERNEL = pytest.StashKey[str]()


def systemd_unavailable() -> str | None:
    """None when a systemd guest can boot here, else why not (one line)."""
    if not Path("/lib/systemd/systemd").exists():
        return "the host has no /lib/systemd/systemd to boot in the guest"
    try:
        uml.kernel()
    except uml.NoKernelError as e:
        return str(e)
    return None


@pytest.hookimpl(trylast=True)  # after `-m` deselection: a unit run never probes a kernel
def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    """Skip the systemd tests loudly where they cannot run; in CI, fail the run."""
    marked = [i for i in items if i.get_closest_marker("systemd") is not None]
    why = systemd_unavailable() if marked else None
    if why is None:
        if marked:
            config.stash[_KERNEL] = uml.kernel().line()
        return
    if uml.in_ci():
        pytest.exit(f"systemd tests FAILED (CI=true): {why}", returncode=1)
    for item in marked:
        item.add_marker(pytest.mark.skip(reason=f"systemd tests skipped: {why}; {HOW_TO}"))
    config.stash[_SKIPPED] = f"{len(marked)} systemd tests SKIPPED: {why}; {HOW_TO}"


def pytest_terminal_summary(terminalreporter: pytest.TerminalReporter,
                            config: pytest.Config) -> None:
    """The one loud line, or which kernel ran."""
    ran = config.stash.get(_KERNEL, None)
    if ran:
        terminalreporter.write_line(ran)
    line = config.stash.get(_SKIPPED, None)
    if line:
        terminalreporter.write_line(f"!!! {line}", red=True, bold=True)
