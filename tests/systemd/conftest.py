"""Real-systemd tests: skipped, with one loud line, where User-Mode-Linux is missing."""

from __future__ import annotations

from pathlib import Path

import pytest

from tests.uml import uml_available

HOW_TO = ("apt-get install -y --no-install-recommends user-mode-linux kmod systemd, then "
          "`.venv/bin/pytest -m systemd tests/systemd`")
_SKIPPED = pytest.StashKey[str]()


def systemd_unavailable() -> str | None:
    """None when a systemd guest can boot here, else why not."""
    if not uml_available():
        return "linux.uml (User-Mode-Linux) is not installed"
    if not Path("/lib/systemd/systemd").exists():
        return "the host has no /lib/systemd/systemd to boot in the guest"
    return None


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    """Skip the systemd tests loudly where they cannot run."""
    marked = [i for i in items if i.get_closest_marker("systemd") is not None]
    why = systemd_unavailable() if marked else None
    if why is None:
        return
    for item in marked:
        item.add_marker(pytest.mark.skip(reason=f"systemd tests skipped: {why}; {HOW_TO}"))
    config.stash[_SKIPPED] = f"{len(marked)} systemd tests SKIPPED: {why}; {HOW_TO}"


def pytest_terminal_summary(terminalreporter: pytest.TerminalReporter,
                            config: pytest.Config) -> None:
    """The one loud line."""
    line = config.stash.get(_SKIPPED, None)
    if line:
        terminalreporter.write_line(f"!!! {line}", red=True, bold=True)
