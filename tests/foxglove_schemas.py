"""Fetch Foxglove's own JSON schemas of the messages the recording uses (set-up time).

``python -m tests.foxglove_schemas OUT.json``: ``npm pack`` of ``@foxglove/schemas``
(the version pinned below, from the npm registry), its ``dist/jsonschema`` module read by
Node.js, ``foxglove.Log`` and ``foxglove.FrameTransform`` written to OUT.json. The tests
validate the recording's messages against them (tests/unit/test_recording.py); they are
never copied into the code.
"""

from __future__ import annotations

import json
import subprocess
import sys
import tarfile
import tempfile
from pathlib import Path

PACKAGE = "@foxglove/schemas@2.1.0"
NAMES = ("Log", "FrameTransform")


def fetch(out: Path) -> None:
    """Write Foxglove's schemas of :data:`NAMES` to ``out`` (CalledProcessError on failure)."""
    with tempfile.TemporaryDirectory() as tmp:
        name = subprocess.run(["npm", "pack", "--silent", PACKAGE], cwd=tmp, check=True,
                              capture_output=True, text=True).stdout.strip().splitlines()[-1]
        with tarfile.open(Path(tmp) / name) as tar:
            tar.extractall(tmp, filter="data")
        module = Path(tmp) / "package" / "dist" / "jsonschema" / "index.js"
        fields = ", ".join(f"{n}: s.{n}" for n in NAMES)
        script = (f"const s = require({json.dumps(str(module))});"
                  f"process.stdout.write(JSON.stringify({{{fields}}}))")
        text = subprocess.run(["node", "-e", script], check=True, capture_output=True,
                              text=True).stdout
    schemas = json.loads(text)
    out.write_text(json.dumps({s["title"]: s for s in schemas.values()}, indent=1) + "\n")


if __name__ == "__main__":
    target = Path(sys.argv[1])
    try:
        fetch(target)
    except (OSError, subprocess.CalledProcessError) as exc:
        print(f"foxglove_schemas: cannot fetch {PACKAGE} ({exc}); the test that validates "
              "the recording against Foxglove's schemas will say so", file=sys.stderr)
        raise SystemExit(0) from exc
    print(f"foxglove_schemas: {', '.join(NAMES)} of {PACKAGE} written to {target}")
