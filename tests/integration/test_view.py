"""``wmmd view`` in a real browser: a daemon on MuJoCo (real time, its open-door task
moving the arm), the view as a subprocess on free ports, Debian's headless ``chromium``
rendering the page in software (SwiftShader). The 3D panel must show the robot (not blank)
and change while the arm moves; the page's data comes from loopback only.

Skipped with a loud reason where chromium or the ``view`` extra is missing; with
``CI=true`` that fails instead (``.ci/run`` installs chromium, ``make setup`` the extra).
"""

from __future__ import annotations

import importlib.util
import os
import re
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from tests.integration.browser import CHROMIUM, Browser, start_view, stop_view
from tests.integration.harness import DaemonProcess, derive_config
from wmmd.options import DEFAULT_CONFIG
from wmmd.telemetry.tools import client, free_port

pytestmark = pytest.mark.slow

MISSING = [what for what, there in (
    ("Debian's chromium (apt-get install chromium)", CHROMIUM is not None),
    ("the view extra (pip install -e '.[view]')", importlib.util.find_spec("rerun") is not None),
) if not there]
if MISSING:
    REASON = "test_view: needs " + " and ".join(MISSING)
    print(f"\n!!! {REASON}: the browser tests are SKIPPED", file=sys.stderr)
    if os.environ.get("CI") == "true":
        raise RuntimeError(REASON + " (CI=true: a skip is a failure)")
    pytest.skip(REASON, allow_module_level=True)

PAGE = (1280, 800)
PANEL = (0.02, 0.10, 0.56, 0.70)
"""The 3D panel's region of the page, fractions of width and height (left, top, right,
bottom): the blueprint gives it the left 3/5 and the top 4/5 of the left column."""
FIRST_ROBOT_TIMEOUT = 180.0
"""s for the page to show the robot: the daemon's and the viewer's start (imports, MuJoCo),
Chromium's, the 43 MB WebAssembly viewer compiled on two loaded cores."""
BLANK_STD = 8.0
"""Grey levels: the panel's pixel standard deviation above which it is not blank (an
empty Rerun 3D view, its grid on white, is about 3)."""
KNOWN_EXTERNAL = ("https://fonts.googleapis.com/", "https://api.github.com/repos/rerun-io/",
                  "https://tel.rerun.io/")
"""What Rerun 0.41's page itself asks the internet for (a font, its release check, its
analytics: docs/view.md); refused on a closed machine, the page needs none of it."""


def panel(path: Path) -> np.ndarray:
    """The 3D panel of a screenshot, as grey levels."""
    im = Image.open(path).convert("L")
    w, h = im.size
    box = (int(PANEL[0] * w), int(PANEL[1] * h), int(PANEL[2] * w), int(PANEL[3] * h))
    return np.asarray(im.crop(box), dtype=np.float64)


def test_the_page_shows_the_robot_moving(tmp_path: Path) -> None:
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    cfg = derive_config(tmp_path / "wmmd.yaml", listen=[endpoint], base=DEFAULT_CONFIG)
    daemon = DaemonProcess(cfg, tmp_path, "--duration", "600")
    session = client([endpoint])
    view = browser = None
    try:
        daemon.wait_ready(session, "rcamc1")
        start = time.monotonic()
        view, url = start_view(tmp_path, endpoint, FIRST_ROBOT_TIMEOUT)
        browser = Browser(tmp_path, *PAGE)
        browser.open(url)
        first = tmp_path / "first.png"
        std = 0.0
        while time.monotonic() - start < FIRST_ROBOT_TIMEOUT:
            browser.screenshot(first)
            std = float(panel(first).std())
            if std > BLANK_STD:
                break
        shown_after = time.monotonic() - start
        print(f"\ntest_view: the robot shown {shown_after:.1f} s after wmmd view started "
              f"(panel std {std:.1f}); screenshots in {tmp_path}", file=sys.stderr)
        assert std > BLANK_STD, f"the 3D panel stayed blank (std {std:.1f}): {first}"
        a, b = tmp_path / "a.png", tmp_path / "b.png"
        browser.screenshot(a)
        time.sleep(1.0)  # the brief: two screenshots a second apart
        browser.screenshot(b)
        changed = np.abs(panel(a) - panel(b)) > 16
        assert changed.mean() > 0.001, f"the 3D panel did not change while the arm moves: {a} {b}"
        external = [u for u in browser.requests
                    if not re.match(r"(http://127\.0\.0\.1:|data:|blob:)", u)]
        unknown = [u for u in external if not u.startswith(KNOWN_EXTERNAL)]
        assert not unknown, f"the page fetched from elsewhere: {unknown}"
        assert view.poll() is None, (tmp_path / "view.err").read_text()
    finally:
        stop_view(browser, view)
        session.close()  # type: ignore[no-untyped-call]
        daemon.stop()
    assert view.returncode == 0, (tmp_path / "view.err").read_text()
