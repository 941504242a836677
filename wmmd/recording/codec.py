"""The recording's messages: one cycle's controller inputs and outputs, encoded exactly.

Every float array is IEEE 754 binary64, little-endian, base64 (a ``F64`` string): NaN,
infinities and every bit of a value survive, which JSON numbers cannot promise; the
cycle's time ``t`` is a JSON number (Python writes the shortest repr that reads back to
the same float). The writer (:mod:`wmmd.recording.writer`) encodes, the replay
(:mod:`wmmd.recording.replay`) decodes; both through this module only.
"""

from __future__ import annotations

import base64
import math
from collections.abc import Iterable, Mapping
from typing import Any, Protocol

import numpy as np

from drivers.base import FloatArray, Pose2D, Snapshot
from wmmd.plan.moves import BaseRef, Sample
from wmmd.records import Event
from wmmd.sinks import Cycle


def pack(a: FloatArray | list[float] | tuple[float, ...]) -> str:
    """``a`` as an ``F64`` string (binary64 little-endian, base64)."""
    return base64.b64encode(np.asarray(a, dtype="<f8").tobytes()).decode("ascii")


def unpack(s: str) -> FloatArray:
    """The float64 array of an ``F64`` string (ValueError when it is not one)."""
    raw = base64.b64decode(s, validate=True)
    if len(raw) % 8:
        raise ValueError(f"F64 string of {len(raw)} bytes is not a whole number of float64")
    return np.frombuffer(raw, dtype="<f8").astype(np.float64)


def _pose(p: Pose2D | None) -> str | None:
    return None if p is None else pack((p.x, p.y, p.theta))


def _unpose(s: str | None) -> Pose2D | None:
    if s is None:
        return None
    x, y, theta = (float(v) for v in unpack(s))
    return Pose2D(x, y, theta)


def encode_cycle(n: int, cycle: Cycle, learner: Mapping[str, Any] | None) -> dict[str, Any]:
    """The ``wmmd.Cycle`` message of cycle ``n`` (counted from the recording's start);
    ``learner``: the learning controller's counters after the cycle (None: it does not
    learn)."""
    snap, ref, call = cycle.snap, cycle.ref, cycle.control
    base = ref.base
    return {
        "cycle": n,
        "t": snap.t,
        "state": cycle.state.value,
        "task": cycle.task,
        "commanded": cycle.out is not None,
        "snapshot": {
            "position": pack(snap.position), "velocity": pack(snap.velocity),
            "effort": pack(snap.effort), "status": [int(s) for s in snap.status],
            "odometry": _pose(snap.odometry), "true_pose": _pose(snap.true_pose)},
        "reference": {
            "q": pack(ref.q), "v": pack(ref.v), "a": pack(ref.a),
            "base": None if base is None else pack(
                (base.x, base.y, base.theta, base.v, base.omega))},
        "control": None if call is None else {
            "paused": call.paused,
            "setpoint": pack(call.out.setpoint),
            "effort_offset": pack(call.out.effort_offset),
            "terms": {k: pack(v) for k, v in call.out.terms.items()}},
        "learner": None if learner is None else dict(learner),
    }


def decode_snapshot(msg: Mapping[str, Any]) -> Snapshot:
    """The snapshot a ``wmmd.Cycle`` message holds, bit for bit."""
    s = msg["snapshot"]
    odometry = _unpose(s["odometry"])
    return Snapshot(t=float(msg["t"]), position=unpack(s["position"]),
                    velocity=unpack(s["velocity"]), effort=unpack(s["effort"]),
                    status=np.array(s["status"], dtype=np.int32),
                    odometry=odometry if odometry is not None else Pose2D(),
                    true_pose=_unpose(s["true_pose"]))


def decode_reference(msg: Mapping[str, Any]) -> Sample:
    """The reference a ``wmmd.Cycle`` message holds, bit for bit."""
    r = msg["reference"]
    base = None
    if r["base"] is not None:
        x, y, theta, v, omega = (float(b) for b in unpack(r["base"]))
        base = BaseRef(x, y, theta, v, omega)
    return Sample(unpack(r["q"]), unpack(r["v"]), unpack(r["a"]), base)


def decode_output(msg: Mapping[str, Any]) -> dict[str, FloatArray]:
    """The controller's answer a ``wmmd.Cycle`` message holds: ``setpoint``,
    ``effort_offset`` and every term by name (``term.NAME``); empty when not called."""
    c = msg["control"]
    if c is None:
        return {}
    out = {"setpoint": unpack(c["setpoint"]), "effort_offset": unpack(c["effort_offset"])}
    out.update({f"term.{k}": unpack(v) for k, v in c["terms"].items()})
    return out


class Frame(Protocol):
    """A CAN frame as a driver's frame tap hands it on (drivers/tap.py)."""

    @property
    def timestamp(self) -> float: ...
    @property
    def arbitration_id(self) -> int: ...
    @property
    def is_extended_id(self) -> bool: ...
    @property
    def is_remote_frame(self) -> bool: ...
    @property
    def is_error_frame(self) -> bool: ...
    @property
    def dlc(self) -> int: ...
    @property
    def data(self) -> bytes: ...
    @property
    def rx(self) -> bool: ...


def encode_frames(frames: Iterable[Frame]) -> dict[str, Any]:
    """The ``wmmd.CanFrames`` message of some tapped CAN frames, in the order seen."""
    return {"frames": [{
        "t": f.timestamp, "id": f.arbitration_id, "extended": f.is_extended_id,
        "remote": f.is_remote_frame, "error": f.is_error_frame, "dlc": f.dlc,
        "data": f.data.hex(), "rx": f.rx} for f in frames]}


def _stamp(ns: int) -> dict[str, int]:
    return {"sec": ns // 1_000_000_000, "nsec": ns % 1_000_000_000}


LOG_LEVELS = {"fault": 4, "violation": 3, "warning": 3}
"""foxglove.LogLevel of an event kind (WARNING 3, ERROR 4); every other kind is INFO (2)."""


def encode_event(event: Event, wall_ns: int) -> dict[str, Any]:
    """A daemon event as a ``foxglove.Log`` message (the event's own fields beside)."""
    return {
        "timestamp": _stamp(wall_ns), "level": LOG_LEVELS.get(event.kind, 2),
        "message": f"{event.kind}: {event.reason}" + (f" ({event.joint})" if event.joint
                                                         else ""),
        "name": "wmmd", "file": "", "line": 0,
        "event": {"t": event.t, "kind": event.kind, "state": event.state,
                  "reason": event.reason, "joint": event.joint, "code": event.code},
    }


def encode_odometry(pose: Pose2D, wall_ns: int) -> dict[str, Any]:
    """The odometry pose as a ``foxglove.FrameTransform`` from ``odom`` to ``base_link``
    (m; a rotation about z by θ)."""
    half = 0.5 * pose.theta
    return {
        "timestamp": _stamp(wall_ns), "parent_frame_id": "odom",
        "child_frame_id": "base_link",
        "translation": {"x": pose.x, "y": pose.y, "z": 0.0},
        "rotation": {"x": 0.0, "y": 0.0, "z": math.sin(half), "w": math.cos(half)},
    }


_F64 = {"type": "string", "contentEncoding": "base64",
        "description": "float64 array, IEEE 754 binary64 little-endian, base64"}
_F64_OR_NULL = {"oneOf": [_F64, {"type": "null"}]}
_TIME = {"type": "object", "title": "time", "required": ["sec", "nsec"], "properties": {
    "sec": {"type": "integer", "minimum": 0},
    "nsec": {"type": "integer", "minimum": 0, "maximum": 999999999}}}
_XYZ = {"type": "object", "required": ["x", "y", "z"],
        "properties": {k: {"type": "number"} for k in "xyz"}}

SCHEMAS: dict[str, dict[str, Any]] = {
    "wmmd.Cycle": {
        "title": "wmmd.Cycle", "type": "object",
        "description": "One control cycle: what the controller was given and answered "
                       "(driver joint order, SI units; joint names in the `wmmd` metadata)",
        "required": ["cycle", "t", "state", "task", "commanded", "snapshot", "reference",
                     "control", "learner"],
        "properties": {
            "cycle": {"type": "integer", "minimum": 0},
            "t": {"type": "number", "description": "driver clock (s)"},
            "state": {"type": "string"}, "task": {"type": "string"},
            "commanded": {"type": "boolean",
                          "description": "the answer was written to the drives"},
            "snapshot": {"type": "object", "required": [
                "position", "velocity", "effort", "status", "odometry", "true_pose"],
                "properties": {
                    "position": _F64, "velocity": _F64, "effort": _F64,
                    "status": {"type": "array", "items": {"type": "integer"}},
                    "odometry": _F64_OR_NULL, "true_pose": _F64_OR_NULL}},
            "reference": {"type": "object", "required": ["q", "v", "a", "base"],
                          "properties": {"q": _F64, "v": _F64, "a": _F64,
                                         "base": _F64_OR_NULL}},
            "control": {"oneOf": [{"type": "null"}, {
                "type": "object", "required": ["paused", "setpoint", "effort_offset", "terms"],
                "properties": {"paused": {"type": "boolean"}, "setpoint": _F64,
                               "effort_offset": _F64,
                               "terms": {"type": "object", "additionalProperties": _F64}}}]},
            "learner": {"oneOf": [{"type": "null"}, {"type": "object"}]},
        },
    },
    "wmmd.CanFrames": {
        "title": "wmmd.CanFrames", "type": "object", "required": ["frames"],
        "description": "CAN frames as the bus saw them (t: the kernel's stamp, s)",
        "properties": {"frames": {"type": "array", "items": {
            "type": "object",
            "required": ["t", "id", "extended", "remote", "error", "dlc", "data", "rx"],
            "properties": {
                "t": {"type": "number"}, "id": {"type": "integer", "minimum": 0},
                "extended": {"type": "boolean"}, "remote": {"type": "boolean"},
                "error": {"type": "boolean"}, "dlc": {"type": "integer", "minimum": 0},
                "data": {"type": "string", "description": "hex"},
                "rx": {"type": "boolean", "description": "received (false: sent)"}}}}},
    },
    "wmmd.Config": {
        "title": "wmmd.Config", "type": "object", "required": ["after_cycle", "controller"],
        "description": "controller options taken at a reload, before cycle after_cycle + 1",
        "properties": {"after_cycle": {"type": "integer"},
                       "controller": {"type": "object"}}},
    "foxglove.Log": {
        "title": "foxglove.Log", "type": "object",
        "required": ["timestamp", "level", "message", "name", "file", "line"],
        "properties": {"timestamp": _TIME, "level": {"type": "integer", "enum": [0, 1, 2, 3, 4, 5]},
                       "message": {"type": "string"}, "name": {"type": "string"},
                       "file": {"type": "string"}, "line": {"type": "integer", "minimum": 0}}},
    "foxglove.FrameTransform": {
        "title": "foxglove.FrameTransform", "type": "object",
        "required": ["timestamp", "parent_frame_id", "child_frame_id", "translation",
                     "rotation"],
        "properties": {
            "timestamp": _TIME, "parent_frame_id": {"type": "string"},
            "child_frame_id": {"type": "string"}, "translation": _XYZ,
            "rotation": {"type": "object", "required": ["x", "y", "z", "w"],
                         "properties": {k: {"type": "number"} for k in "xyzw"}}}},
}
"""The JSON schema of every channel's messages, by schema name (the ``foxglove.*`` two as
Foxglove defines them: a test validates our messages against Foxglove's own)."""

TOPICS = {"/wmmd/cycle": "wmmd.Cycle", "/wmmd/can": "wmmd.CanFrames",
          "/wmmd/config": "wmmd.Config", "/wmmd/events": "foxglove.Log",
          "/tf": "foxglove.FrameTransform"}
"""Every channel of a recording and its schema."""
