"""How far ``wmmd view``'s page lags the robot (docs/view.md): a daemon in real time on
MuJoCo running its open-door task, the view, Debian's headless ``chromium`` rendering the
page in software; prints JSON.

Screenshots one after the other (each takes 1-3 s in software): the time readout of each
is read by ``tesseract`` (``t = 12.34 s``, the driver time of the state sample shown) and
matched to the state sample that carried that ``t``, received here from the daemon too;
its ``wall`` is when the daemon handed it over. The frame captured was drawn while the
screenshot was taken, so its lag lies between the capture's start − wall and its end −
wall: the latter, an upper bound, is the figure (``lag_s``), the former is given too
(``lower_s``). Also reported: the time from the view's start to the first readout.

    python -m tests.integration.view_lag [--seconds 60] [--json]
"""

from __future__ import annotations

import argparse
import io
import json
import re
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np
import zenoh
from PIL import Image

from tests.integration.browser import CHROMIUM, Browser, start_view, stop_view
from tests.integration.harness import DaemonProcess, derive_config
from wmmd.options import DEFAULT_CONFIG
from wmmd.telemetry import keys
from wmmd.telemetry.tools import client, free_port

ROBOT = "rcamc1"
READOUT = (0.0, 0.84, 0.2, 0.92)
"""The time readout's region of a frame (left, top, right, bottom; fractions): the
blueprint's "time" panel, bottom left."""
START_TIMEOUT = 180.0
"""s for the view to print its URL."""


def readout(png: Path) -> float | None:
    """The ``t`` (s) a screenshot's time readout shows, by tesseract; None where unread."""
    im = Image.open(png).convert("L")
    w, h = im.size
    crop = im.crop((int(READOUT[0] * w), int(READOUT[1] * h), int(READOUT[2] * w),
                    int(READOUT[3] * h)))
    crop = crop.resize((crop.width * 3, crop.height * 3))
    buf = io.BytesIO()
    crop.save(buf, format="PNG")
    text = subprocess.run(["tesseract", "stdin", "stdout", "--psm", "7"], input=buf.getvalue(),
                          capture_output=True, check=False).stdout.decode(errors="replace")
    m = re.search(r"t\s*=\s*(\d+[.,]\d\d)\b", text)
    return float(m.group(1).replace(",", ".")) if m else None


def measure(seconds: float, tmp: Path) -> dict[str, Any]:
    """The daemon, the view and the browser for ``seconds`` s of screenshots."""
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    cfg = derive_config(tmp / "wmmd.yaml", listen=[endpoint], base=DEFAULT_CONFIG)
    daemon = DaemonProcess(cfg, tmp, "--duration", "600")
    session = client([endpoint])
    walls: dict[float, float] = {}

    def on_state(sample: zenoh.Sample) -> None:
        body = json.loads(sample.payload.to_bytes())
        walls[round(body["t"], 2)] = body["wall"]

    view = browser = None
    lags: list[float] = []
    lower: list[float] = []
    unread = unmatched = 0
    first: float | None = None
    try:
        daemon.wait_ready(session, ROBOT)
        session.declare_subscriber(keys.key(ROBOT, keys.STATE), on_state)
        start = time.monotonic()
        view, url = start_view(tmp, endpoint, START_TIMEOUT)
        browser = Browser(tmp)
        browser.open(url)
        shot = tmp / "shot.png"
        while time.monotonic() - start < seconds:
            begin, end = browser.screenshot(shot)
            t = readout(shot)
            if t is None:
                unread += 1
                continue
            first = time.monotonic() - start if first is None else first
            wall = walls.get(round(t, 2))
            if wall is None:
                unmatched += 1
                continue
            lags.append(end - wall)
            lower.append(begin - wall)
            print(f"t = {t:.2f} s shown {begin - wall:.2f} to {end - wall:.2f} s after it "
                  "was published", file=sys.stderr, flush=True)
    finally:
        stop_view(browser, view)
        session.close()  # type: ignore[no-untyped-call]
        daemon.stop()
    a = np.array(lags)
    return {"seconds": seconds, "readouts": len(lags), "unread": unread,
            "unmatched": unmatched, "first_readout_s": first,
            "lag_s": {"p50": float(np.median(a)), "max": float(a.max()),
                      "min": float(a.min()), "all": [round(v, 3) for v in lags]}
            if lags else None, "lower_s": [round(v, 3) for v in lower]}


def main() -> int:
    """Entry point; exit 2 naming what is missing."""
    parser = argparse.ArgumentParser(prog="python -m tests.integration.view_lag",
                                     description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--seconds", type=float, default=60.0,
                        help="s of screenshots after the view started (default 60)")
    parser.add_argument("--json", action="store_true", help="print one JSON object")
    args = parser.parse_args()
    missing = [n for n, ok in (("chromium", CHROMIUM), ("tesseract", shutil.which("tesseract")))
               if not ok]
    if missing:
        print(f"view_lag: needs {' and '.join(missing)} (apt-get install chromium "
              "tesseract-ocr)", file=sys.stderr)
        return 2
    with tempfile.TemporaryDirectory(prefix="wmmd-view-lag-") as tmp:
        result = measure(args.seconds, Path(tmp))
    if args.json:
        print(json.dumps(result))
    else:
        lag = result["lag_s"]
        print(f"first readout {result['first_readout_s']} s after the view started; "
              f"lag p50 {lag['p50']:.2f} s, max {lag['max']:.2f} s over {result['readouts']} "
              "readouts" if lag else "no readout matched")
    return 0


if __name__ == "__main__":
    sys.exit(main())
