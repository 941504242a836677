"""The web page: a Rerun recording served over gRPC and Rerun's web viewer (the one
shipped inside the ``rerun-sdk`` wheel) on local ports; nothing is fetched at run time.

Entities: ``world/<robot>/{robot,ghost}/<kind>`` (one Boxes3D, Cylinders3D or
Ellipsoids3D per kind of primitive, every geom of that kind an instance: static sizes, a
pose per frame), ``world/<robot>/paths`` (traced, static), ``world/<robot>/label``,
``plots/<robot>/...`` (scalars), ``events/<robot>`` (text log), ``readout/<robot>`` (the
time readout). Timelines: ``wall`` (the sample's hand-over time) and ``t`` (driver time).
"""

from __future__ import annotations

import logging
import math
from collections import deque
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field
from typing import Any
from urllib.parse import quote

import numpy as np
import rerun as rr
import rerun.blueprint as rrb

from wmmd.view import frames
from wmmd.view.scene import Posed, Scene, ShapeGroup

logger = logging.getLogger(__name__)

FLUSH_TICK_S = 0.25
"""Rerun's batcher sends what was logged every this many seconds: one chunk per entity per
flush, and the web viewer's cost is per chunk. Its default (8 ms), and 0.05 s, made so
many small chunks that a software-rendered page fell behind without bound (13-50 s after a
minute here); at 0.25 s it keeps up (docs/view.md)."""
SERVER_MEMORY = "512MiB"
"""What the gRPC server keeps for a page that connects late (the oldest dropped first)."""
FLEET_SPACING_M = 2.5
"""Robots of a fleet drawn side by side this far apart along y: each odometry starts at
its own origin, so their frames share no common one."""
TRAIL_POINTS = 2000
TRAIL_STEP_M = 0.005
"""A path gets a point when it moved this far since its last one (m)."""
PATH_PERIOD_S = 0.5
"""How often the paths are sent again (s)."""
PLOT_WINDOW_S = 30.0
"""The time series show the last this many seconds."""
GHOST_RGBA = (255, 150, 40, 90)
GHOST_FILL = "TransparentFillMajorWireframe"
PATH_COLORS = {"platform": (60, 60, 200), "platform_ref": (255, 150, 40),
               "flange": (40, 160, 60), "flange_ref": (255, 150, 40)}
EYE = ((1.5, -1.8, 1.25), (-0.15, 0.0, 0.5))
"""The 3D camera's start: position and target (m) beside and above the robot."""


@dataclass
class Trail:
    """A path traced point by point (m)."""

    points: deque[tuple[float, float, float]] = field(
        default_factory=lambda: deque(maxlen=TRAIL_POINTS))

    def add(self, p: Iterable[float]) -> None:
        """Append ``p`` when it is ``TRAIL_STEP_M`` from the last point."""
        x, y, z = (float(v) for v in p)
        if not self.points or math.dist(self.points[-1], (x, y, z)) >= TRAIL_STEP_M:
            self.points.append((x, y, z))


@dataclass
class Robot:
    """What the page keeps of one robot."""

    name: str
    offset: float
    trails: dict[str, Trail] = field(default_factory=lambda: {k: Trail() for k in PATH_COLORS})
    paths_sent: float = -math.inf
    joints: list[str] = field(default_factory=list)


def url(web_port: int, grpc_uri: str) -> str:
    """The address of the page that shows the recording served at ``grpc_uri`` (without
    Rerun's welcome screen, whose examples it would fetch from app.rerun.io)."""
    return f"http://127.0.0.1:{web_port}/?url={quote(grpc_uri, safe='')}&hide_welcome_screen"


def _shape(group: ShapeGroup, rgba: Any, fill: rr.components.FillMode) -> Any:
    """The static part of a group: sizes, colours, fill mode."""
    if group.kind == "box":
        return rr.Boxes3D(half_sizes=group.size[:, :3], colors=rgba, fill_mode=fill)
    if group.kind == "cylinder":
        return rr.Cylinders3D(radii=group.size[:, 0], lengths=2 * group.size[:, 1],
                              colors=rgba, fill_mode=fill)
    return rr.Ellipsoids3D(half_sizes=np.repeat(group.size[:, :1], 3, axis=1),
                           colors=rgba, fill_mode=fill)


def _moved(group: ShapeGroup, posed: Posed) -> Any:
    """The per-frame part of a group: where each geom is."""
    c, q = posed.position, posed.quat_xyzw
    if group.kind == "box":
        return rr.Boxes3D.from_fields(centers=c, quaternions=q)
    if group.kind == "cylinder":
        return rr.Cylinders3D.from_fields(centers=c, quaternions=q)
    return rr.Ellipsoids3D.from_fields(centers=c, quaternions=q)


def blueprint(robots: list[str]) -> rrb.Blueprint:
    """The layout: 3D, time readout and events on the left, each robot's plots right."""
    track = f"/world/{robots[0]}/robot" if len(robots) == 1 else None
    window = rrb.VisibleTimeRange(
        "wall", start=rrb.TimeRangeBoundary.cursor_relative(seconds=-PLOT_WINDOW_S),
        end=rrb.TimeRangeBoundary.cursor_relative())

    def plot(name: str, *contents: str) -> rrb.TimeSeriesView:
        return rrb.TimeSeriesView(name=name, contents=list(contents), time_ranges=window,
                                  plot_legend=rrb.Corner2D.LeftTop)

    def plots(r: str) -> rrb.Vertical:
        p = f"/plots/{r}"
        return rrb.Vertical(
            plot(f"{r}: joint error q_ref − q (rad); events", f"{p}/q_error", f"{p}/events"),
            plot(f"{r}: torque offset (N·m)", f"{p}/effort_offset"),
            plot(f"{r}: FNN rules, fallbacks", f"{p}/fnn/**"),
            plot(f"{r}: loop lateness, compute (µs)", f"{p}/loop/**"),
            name=r)

    spatial = rrb.Spatial3DView(
        name="robot (solid: measured; orange: reference)", origin="/world",
        eye_controls=rrb.EyeControls3D(position=EYE[0], look_target=EYE[1],
                                       eye_up=(0.0, 0.0, 1.0), tracking_entity=track),
        line_grid=rrb.LineGrid3D(visible=True, spacing=0.5))
    side = plots(robots[0]) if len(robots) == 1 else rrb.Tabs(*(plots(r) for r in robots))
    left = rrb.Vertical(
        spatial,
        rrb.Horizontal(rrb.TextDocumentView(origin="/readout", name="time"),
                       rrb.TextLogView(origin="/events", name="events"), column_shares=[1, 2]),
        row_shares=[4, 1])
    return rrb.Blueprint(rrb.Horizontal(left, side, column_shares=[3, 2]),
                         rrb.TimePanel(timeline="wall", play_state="following",
                                       state="collapsed"),
                         rrb.BlueprintPanel(state="collapsed"),
                         rrb.SelectionPanel(state="collapsed"))


class Page:
    """The served recording; every method runs on the viewer's one thread."""

    def __init__(self, scene: Scene, *, web_port: int, grpc_port: int) -> None:
        self.scene = scene
        self.robots: dict[str, Robot] = {}
        self.rec = rr.RecordingStream(
            "wmmd_view", batcher_config=rr.ChunkBatcherConfig(flush_tick=FLUSH_TICK_S))
        grpc = self.rec.serve_grpc(grpc_port=grpc_port, server_memory_limit=SERVER_MEMORY)
        rr.serve_web_viewer(web_port=web_port, open_browser=False, connect_to=grpc)
        self.url = url(web_port, grpc)
        self.rec.log("world", rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)

    def _robot(self, name: str) -> Robot:
        robot = self.robots.get(name)
        if robot is not None:
            return robot
        robot = self.robots[name] = Robot(name, FLEET_SPACING_M * len(self.robots))
        w, p = f"world/{name}", f"plots/{name}"
        self.rec.log(w, rr.Transform3D(translation=(0.0, robot.offset, 0.0)), static=True)
        for g in self.scene.groups:
            solid = _shape(g, g.rgba, rr.components.FillMode.Solid)
            self.rec.log(f"{w}/robot/{g.kind}", solid, static=True)
            ghost = _shape(g, GHOST_RGBA, rr.components.FillMode[GHOST_FILL])
            self.rec.log(f"{w}/ghost/{g.kind}", ghost, static=True)
        self.rec.log(f"{p}/events", rr.SeriesPoints(names=["event"], markers=["cross"],
                                                     marker_sizes=[6.0]), static=True)
        self.rec.send_blueprint(blueprint(list(self.robots)))
        logger.info("showing robot %s", name)
        return robot

    def _time(self, body: Mapping[str, Any]) -> None:
        wall, t = body.get("wall"), body.get("t")
        if isinstance(wall, int | float):
            self.rec.set_time("wall", timestamp=wall)
        if isinstance(t, int | float):
            self.rec.set_time("t", duration=t)

    def _posed(self, base: str, joints: Mapping[str, float], pose: frames.Pose2D
               ) -> np.ndarray:
        self.scene.pose(joints, pose)
        for g in self.scene.groups:
            self.rec.log(f"{base}/{g.kind}", _moved(g, self.scene.posed(g)))
        return self.scene.flange()

    def state(self, name: str, body: Mapping[str, Any], now: float) -> None:
        """Show one state sample: the robot, its ghost, the paths, the plots, the readout;
        ``now``: a monotonic time (s) for the paths' rate."""
        robot = self._robot(name)
        self._time(body)
        w, p = f"world/{name}", f"plots/{name}"
        q = frames.per_joint(body, "q")
        pose, ref = frames.measured_pose(body), frames.reference_pose(body)
        flange = self._posed(f"{w}/robot", q, pose)
        flange_ref = self._posed(f"{w}/ghost", {**q, **frames.per_joint(body, "q_ref")}, ref)
        joints = list(body.get("joints") or ())
        if joints != robot.joints:
            robot.joints = joints
            for key in ("q_error", "effort_offset"):
                self.rec.log(f"{p}/{key}", rr.SeriesLines(names=joints), static=True)
        for key in ("q_error", "effort_offset"):
            values = frames.series(body, key)
            if values:
                self.rec.log(f"{p}/{key}", rr.Scalars(values))
        self.rec.log(f"{w}/label", rr.Points3D([(pose[0], pose[1], 1.45)], labels=[name],
                                               radii=[0.0], show_labels=True))
        self.rec.log(f"readout/{name}", rr.TextDocument(frames.readout(name, body),
                                                        media_type="text/markdown"))
        self._trace(robot, pose, ref, flange, flange_ref, now)

    def _trace(self, robot: Robot, pose: frames.Pose2D, ref: frames.Pose2D,
               flange: np.ndarray, flange_ref: np.ndarray, now: float) -> None:
        t = robot.trails
        t["platform"].add((pose[0], pose[1], 0.005))
        t["platform_ref"].add((ref[0], ref[1], 0.01))
        t["flange"].add(flange)
        t["flange_ref"].add(flange_ref)
        if now - robot.paths_sent < PATH_PERIOD_S:
            return
        robot.paths_sent = now
        names = [k for k in PATH_COLORS if len(t[k].points) > 1]
        if names:
            self.rec.log(f"world/{robot.name}/paths", rr.LineStrips3D(
                [list(t[k].points) for k in names], colors=[PATH_COLORS[k] for k in names],
                radii=[0.004 if k.endswith("_ref") else 0.006 for k in names]), static=True)

    def loop(self, name: str, body: Mapping[str, Any]) -> None:
        """Show a ``loop`` sample: lateness and compute, p99 and max (µs)."""
        self._robot(name)
        self._time(body)
        for stat in ("lateness_us", "compute_us"):
            values = frames.percentiles(body, stat)
            for k in ("p99", "max"):
                if k in values:
                    self.rec.log(f"plots/{name}/loop/{stat[:-3]}_{k}", rr.Scalars(values[k]))

    def fnn(self, name: str, body: Mapping[str, Any]) -> None:
        """Show an ``fnn`` sample: the rule count and the fallbacks so far."""
        self._robot(name)
        self._time(body)
        for key in ("rules", "fallbacks"):
            value = body.get(key)
            if isinstance(value, int | float):
                self.rec.log(f"plots/{name}/fnn/{key}", rr.Scalars(value))

    def event(self, name: str, body: Mapping[str, Any]) -> None:
        """Show an event: a text-log line and a marker on the joint-error plot."""
        self._robot(name)
        self._time(body)
        text, level = frames.event_line(body)
        self.rec.log(f"events/{name}", rr.TextLog(text, level=level))
        self.rec.log(f"plots/{name}/events", rr.Scalars(0.0))
