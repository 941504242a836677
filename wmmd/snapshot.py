"""``wmmd snapshot``: the simulated robot rendered offscreen, framed whole.

The camera looks from the direction of the model's ``overview`` camera but is placed so
that the bounding sphere of every geom of the robot (the base, the wheels, the arm and
its payload, wherever the run took them) and of the door, once the open-door task placed
it, fits the picture with a margin.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import mujoco
import numpy as np
import numpy.typing as npt

from drivers.mujoco import MujocoDriver
from wmmd.build import build_app
from wmmd.options import WmmdConfig

VIEW_FROM = "overview"
"""The model camera whose viewing direction the picture keeps."""
MARGIN = 1.02
"""Camera distance over the distance at which the bounding sphere just fits."""


class SnapshotError(ValueError):
    """A configuration that cannot be rendered (refused before anything is built)."""


@dataclass(frozen=True, slots=True)
class Sphere:
    """A bounding sphere: centre (m, world frame) and radius (m)."""

    centre: npt.NDArray[np.float64]
    radius: float


def robot_geoms(model: mujoco.MjModel, joint: str) -> npt.NDArray[np.int_]:
    """The ids of every geom in the kinematic tree that holds ``joint`` (the robot)."""
    root = model.body_rootid[model.jnt_bodyid[model.joint(joint).id]]
    return np.flatnonzero(model.body_rootid[model.geom_bodyid] == root)


def scene_geoms(model: mujoco.MjModel, joint: str) -> npt.NDArray[np.int_]:
    """The geoms a picture frames: the robot's (:func:`robot_geoms`) and the door's once
    it is shown (placed by the open-door task; drivers/mujoco.py)."""
    geoms = robot_geoms(model, joint)
    if mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, "door_frame") < 0:
        return geoms
    root = model.body("door_frame").id
    door = np.flatnonzero((model.body_rootid[model.geom_bodyid] == root)
                          & (model.geom_rgba[:, 3] > 0))
    return np.concatenate([geoms, door])


def bounds(model: mujoco.MjModel, data: mujoco.MjData, geoms: npt.NDArray[np.int_]) -> Sphere:
    """A sphere holding each geom's bounding sphere, at the present pose (after a forward
    pass: ``data.geom_xpos`` current)."""
    centres = data.geom_xpos[geoms]
    radii = model.geom_rbound[geoms]
    centre = 0.5 * ((centres - radii[:, None]).min(axis=0) + (centres + radii[:, None]).max(axis=0))
    radius = float((np.linalg.norm(centres - centre, axis=1) + radii).max())
    return Sphere(centre, radius)


def framing(model: mujoco.MjModel, data: mujoco.MjData, sphere: Sphere,
            aspect: float) -> mujoco.MjvCamera:
    """A free camera looking along :data:`VIEW_FROM`'s axis at ``sphere``, far enough
    for it to fit an image of ``aspect`` = width / height."""
    forward = -data.cam_xmat[model.camera(VIEW_FROM).id].reshape(3, 3)[:, 2]
    half_v = math.radians(model.vis.global_.fovy) / 2
    half = min(half_v, math.atan(math.tan(half_v) * aspect))
    cam = mujoco.MjvCamera()
    cam.type = mujoco.mjtCamera.mjCAMERA_FREE
    cam.lookat[:] = sphere.centre
    cam.distance = MARGIN * sphere.radius / math.sin(half)
    cam.azimuth = math.degrees(math.atan2(forward[1], forward[0]))
    cam.elevation = math.degrees(math.asin(float(np.clip(forward[2], -1.0, 1.0))))
    return cam


def render(driver: MujocoDriver, width: int, height: int, *,
           segmentation: bool = False) -> npt.NDArray[np.uint8] | npt.NDArray[np.int32]:
    """The robot (and the door, once shown) framed whole: RGB (height × width × 3,
    uint8), or with ``segmentation`` each pixel's (object id, object type) (height × width
    × 2, int32)."""
    model, data = driver.model, driver.data
    mujoco.mj_forward(model, data)  # geom and camera poses of the present state
    cam = framing(model, data, bounds(model, data, scene_geoms(model, driver.joints[0].name)),
                  width / height)
    with mujoco.Renderer(model, height, width) as renderer:
        if segmentation:
            renderer.enable_segmentation_rendering()
        renderer.update_scene(data, camera=cam)
        return np.asarray(renderer.render())


def snapshot(cfg: WmmdConfig, *, at: float, out: Path, width: int, height: int) -> None:
    """Run the configuration in lockstep for ``at`` s (autostart's task started) and
    render the robot, framed whole, to the PNG ``out``. Only the MuJoCo backend: any other
    is refused before it is built (on socketcan that would enable the robot's drives)."""
    if cfg.backend != "mujoco":
        raise SnapshotError(f"backend {cfg.backend}: a snapshot renders the MuJoCo simulation "
                            "(backend: mujoco) and never opens the drives")
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    app = build_app(cfg, lockstep=True)
    daemon = app.daemon
    try:
        daemon.start()
        if cfg.autostart and at > 0:
            from wmmd.requests import StartTask

            daemon.submit(StartTask(cfg.task, autostart=True))
        if at > 0:
            app.run(max_cycles=round(at / cfg.loop.period_s))
        assert isinstance(daemon.driver, MujocoDriver)  # backend mujoco
        image = render(daemon.driver, width, height)
    finally:
        daemon.close()
    if image.size == 0 or not image.any():
        raise RuntimeError("the renderer returned an empty image")
    plt.imsave(out, image)
