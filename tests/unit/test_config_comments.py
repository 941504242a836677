"""The configuration files' comments point at documents and sections that exist."""

from __future__ import annotations

import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
CONFIGS = sorted((ROOT / "config").rglob("*.yaml"))
POINTER = re.compile(r"((?:README|docs/[\w.-]+)\.md)(?: \(\"([^\"]+)\"\)|, \"([^\"]+)\")?")
"""``docs/X.md`` or ``README.md``, optionally followed by ``("Section title")`` or
``, "Section title"``."""


def headings(doc: Path) -> set[str]:
    """The Markdown headings of ``doc``, without their ``#``."""
    return {line.lstrip("#").strip() for line in doc.read_text().splitlines()
            if line.startswith("#")}


@pytest.mark.parametrize("config", CONFIGS, ids=lambda p: str(p.relative_to(ROOT)))
def test_every_pointer_in_a_comment_resolves(config: Path) -> None:
    comments = [line.partition("#")[2] for line in config.read_text().splitlines()
                if "#" in line]
    for doc, paren, comma in (m.groups() for c in comments for m in POINTER.finditer(c)):
        section = paren or comma
        assert (ROOT / doc).is_file(), f"{config.name}: {doc} does not exist"
        if section:
            assert section in headings(ROOT / doc), \
                f"{config.name}: {doc} has no section {section!r}"


def test_the_pointer_pattern_catches_a_missing_section() -> None:
    found = POINTER.findall('Keys: README.md ("Configuration reference"), docs/service.md, '
                            '"Reload".')
    assert found == [("README.md", "Configuration reference", ""),
                     ("docs/service.md", "", "Reload")]
    assert "Configuration reference" not in headings(ROOT / "README.md")
