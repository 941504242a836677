"""``wmmd snapshot`` frames the whole robot: no pixel of it on the picture's edge."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
SCRIPT = """
import json, sys
import mujoco
import numpy as np
from wmmd.build import build_app
from wmmd.options import DEFAULT_CONFIG, load_config
from wmmd.snapshot import render, robot_geoms
app = build_app(load_config(DEFAULT_CONFIG), lockstep=True)
app.daemon.start()
driver = app.daemon.driver
geoms = robot_geoms(driver.model, driver.joints[0].name)
tip = np.flatnonzero(driver.model.geom_bodyid == driver.model.body("arm_link_6").id)
out = {"geoms": len(geoms), "tip": tip.tolist(), "pictures": []}
for width, height in ((800, 600), (300, 500)):
    try:
        seg = render(driver, width, height, segmentation=True)
    except Exception as exc:
        print("unavailable", exc)
        sys.exit(3)
    robot = np.isin(seg[..., 0], geoms) & (seg[..., 1] == int(mujoco.mjtObj.mjOBJ_GEOM))
    rows, cols = np.flatnonzero(robot.any(axis=1)), np.flatnonzero(robot.any(axis=0))
    out["pictures"].append({"size": [height, width], "rows": [int(rows[0]), int(rows[-1])],
                            "cols": [int(cols[0]), int(cols[-1])],
                            "seen": sorted(set(seg[..., 0][robot].tolist()))})
app.daemon.close()
print(json.dumps(out))
"""


def test_the_default_picture_holds_the_whole_robot() -> None:
    # MuJoCo picks its OpenGL platform when imported: render in a fresh process with EGL
    env = {**os.environ, "MUJOCO_GL": "egl"}
    out = subprocess.run([sys.executable, "-c", SCRIPT], env=env, cwd=ROOT,
                         capture_output=True, text=True, timeout=120, check=False)
    if out.returncode == 3:
        pytest.skip(f"offscreen rendering (EGL) unavailable: {out.stdout.strip()}")
    assert out.returncode == 0, out.stderr
    result = json.loads(out.stdout.strip().splitlines()[-1])
    assert result["geoms"] > 10  # the base, casters, wheels, the arm's links, the payload
    for picture in result["pictures"]:
        height, width = picture["size"]
        top, bottom = picture["rows"]
        left, right = picture["cols"]
        assert top > 0 and left > 0 and bottom < height - 1 and right < width - 1, picture
        # large enough to see: the robot spans most of the picture's narrower side
        assert max((bottom - top) / height, (right - left) / width) > 0.5, picture
        assert set(result["tip"]) & set(picture["seen"]), picture  # the arm's last link
