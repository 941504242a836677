"""``wmmd snapshot`` frames the whole robot: no pixel of it on the picture's edge."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path
from typing import Any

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


def rendered(script: str, timeout: float) -> Any:
    """The JSON that ``script`` prints last, run in a fresh process rendering with EGL
    (MuJoCo picks its OpenGL platform when imported); skipped where EGL is unavailable."""
    env = {**os.environ, "MUJOCO_GL": "egl"}
    out = subprocess.run([sys.executable, "-c", script], env=env, cwd=ROOT,
                         capture_output=True, text=True, timeout=timeout, check=False)
    if out.returncode == 3:
        pytest.skip(f"offscreen rendering (EGL) unavailable: {out.stdout.strip()}")
    assert out.returncode == 0, out.stderr
    return json.loads(out.stdout.strip().splitlines()[-1])


def test_the_default_picture_holds_the_whole_robot() -> None:
    result = rendered(SCRIPT, 120.0)
    assert result["geoms"] > 10  # the base, casters, wheels, the arm's links, the payload
    for picture in result["pictures"]:
        height, width = picture["size"]
        top, bottom = picture["rows"]
        left, right = picture["cols"]
        assert top > 0 and left > 0 and bottom < height - 1 and right < width - 1, picture
        # large enough to see: the robot spans most of the picture's narrower side
        assert max((bottom - top) / height, (right - left) / width) > 0.5, picture
        assert set(result["tip"]) & set(picture["seen"]), picture  # the arm's last link


DOOR_SCRIPT = """
import json, sys
import mujoco
import numpy as np
from wmmd.build import build_app
from wmmd.options import DEFAULT_CONFIG, load_config
from wmmd.requests import StartTask
from wmmd.snapshot import render, robot_geoms
app = build_app(load_config(DEFAULT_CONFIG), lockstep=True)
app.daemon.start()
app.daemon.submit(StartTask("open_door"))
app.run(max_cycles=800)  # 16 s: the door half open
driver = app.daemon.driver
model = driver.model
robot = robot_geoms(model, driver.joints[0].name)
door = np.flatnonzero(model.body_rootid[model.geom_bodyid] == model.body("door_frame").id)
try:
    seg = render(driver, 800, 500, segmentation=True)
except Exception as exc:
    print("unavailable", exc)
    sys.exit(3)
geom = seg[..., 1] == int(mujoco.mjtObj.mjOBJ_GEOM)
out = {}
for name, ids in (("robot", robot), ("door", door)):
    mask = np.isin(seg[..., 0], ids) & geom
    rows, cols = np.flatnonzero(mask.any(axis=1)), np.flatnonzero(mask.any(axis=0))
    out[name] = [int(rows[0]), int(rows[-1]), int(cols[0]), int(cols[-1])] if rows.size else []
app.daemon.close()
print(json.dumps(out))
"""


def test_the_picture_of_the_task_frames_robot_and_door() -> None:
    result = rendered(DOOR_SCRIPT, 180.0)
    for name in ("robot", "door"):
        assert result[name], name  # seen
        top, bottom, left, right = result[name]
        assert top > 0 and left > 0 and bottom < 500 - 1 and right < 800 - 1, (name, result)
