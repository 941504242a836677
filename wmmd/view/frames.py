"""What the view takes from a telemetry sample: pure functions of the JSON payloads
(docs/telemetry.md) and of the daemon's own recording's messages (docs/recording.md), no
Rerun, no Zenoh."""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from typing import Any

from wmmd.recording import codec
from wmmd.telemetry import keys

Pose2D = tuple[float, float, float]
"""x, y (m), θ (rad)."""

LEVELS = {"fault": "ERROR", "violation": "WARN", "warning": "WARN"}
"""The Rerun text-log level of an event kind; every other kind is INFO."""


def robot_of(key_expr: str) -> tuple[str, str]:
    """(robot, key name) of a concrete telemetry key ``wmm/<robot>/<name>``."""
    return keys.split(key_expr)


def wanted(robot: str, selector: str) -> bool:
    """Whether a sample of ``robot`` belongs to ``--robot selector`` (``*``: every robot)."""
    return selector in ("*", robot)


def per_joint(body: Mapping[str, Any], name: str) -> dict[str, float]:
    """The finite values of the per-joint array ``name``, by joint name (``null``, i.e. a
    non-finite number, left out)."""
    joints: Sequence[str] = body.get("joints") or ()
    values: Sequence[Any] = body.get(name) or ()
    return {j: float(v) for j, v in zip(joints, values, strict=False)
            if isinstance(v, int | float) and math.isfinite(v)}


def series(body: Mapping[str, Any], name: str) -> list[float]:
    """The per-joint array ``name`` in joint order, ``null`` as NaN (a gap in a plot)."""
    return [float(v) if isinstance(v, int | float) else math.nan
            for v in body.get(name) or ()]


def _pose(obj: Any) -> Pose2D | None:
    if not isinstance(obj, Mapping):
        return None
    try:
        pose = (float(obj["x"]), float(obj["y"]), float(obj["theta"]))
    except (KeyError, TypeError, ValueError):
        return None
    return pose if all(math.isfinite(v) for v in pose) else None


def measured_pose(body: Mapping[str, Any]) -> Pose2D:
    """The base pose the robot is drawn at: the odometry (the origin when it has none)."""
    return _pose(body.get("odometry")) or (0.0, 0.0, 0.0)


def reference_pose(body: Mapping[str, Any]) -> Pose2D:
    """The ghost's base pose: ``base_ref`` where the trajectory plans the platform, else
    the measured pose (an arm-only task leaves the base where it is)."""
    return _pose(body.get("base_ref")) or measured_pose(body)


def readout(robot: str, body: Mapping[str, Any]) -> str:
    """The page's time readout (Markdown): the published ``t`` of the state shown."""
    t = body.get("t")
    t_text = f"{t:.2f}" if isinstance(t, int | float) else "?"
    return f"### t = {t_text} s\n\n{robot} {body.get('state', '?')}, seq {body.get('seq', '?')}"


def event_line(body: Mapping[str, Any]) -> tuple[str, str]:
    """(text, level) of an ``events`` sample for the text log."""
    kind = str(body.get("kind", "?"))
    node = body.get("node") or ""
    code = body.get("code") or 0
    text = f"[{kind}] {body.get('state', '?')}: {body.get('reason', '')}"
    if node:
        text += f" (node {node})"
    if code:
        text += f" code {code:#06x}" if isinstance(code, int) else f" code {code}"
    return text, LEVELS.get(kind, "INFO")


def percentiles(body: Mapping[str, Any], name: str) -> dict[str, float]:
    """``{p50, p99, max}`` of a loop statistic (µs), the numeric ones only."""
    stat = body.get(name)
    if not isinstance(stat, Mapping):
        return {}
    return {k: float(v) for k, v in stat.items() if isinstance(v, int | float)}


def from_cycle(msg: Mapping[str, Any], robot: str, joints: Sequence[str],
               wall: float) -> list[tuple[str, dict[str, Any]]]:
    """What one ``/wmmd/cycle`` message of the daemon's own recording (docs/recording.md)
    shows, as the telemetry would have: a ``state`` sample and, for a learning controller,
    an ``fnn`` one, keyed ``wmm/<robot>/<name>``; ``wall``: its log time (s)."""
    snap, ref = codec.decode_snapshot(msg), codec.decode_reference(msg)
    out = codec.decode_output(msg)
    base = ref.base
    state: dict[str, Any] = {
        "t": snap.t, "wall": wall, "seq": msg["cycle"], "state": msg["state"],
        "joints": list(joints), "q": snap.position.tolist(), "q_ref": ref.q.tolist(),
        "q_error": (ref.q - snap.position).tolist(),
        "effort_offset": out["effort_offset"].tolist() if out else [],
        "odometry": {"x": snap.odometry.x, "y": snap.odometry.y,
                     "theta": snap.odometry.theta},
        "base_ref": None if base is None else {"x": base.x, "y": base.y, "theta": base.theta},
    }
    samples = [(keys.key(robot, keys.STATE), state)]
    learner = msg.get("learner")
    if isinstance(learner, Mapping):
        samples.append((keys.key(robot, keys.FNN), {
            "t": snap.t, "wall": wall, "rules": learner.get("rules"),
            "fallbacks": learner.get("fallbacks")}))
    return samples


def from_recorded_event(msg: Mapping[str, Any], robot: str
                        ) -> tuple[str, dict[str, Any]]:
    """A ``/wmmd/events`` message (foxglove.Log with the event's own fields) as an
    ``events`` sample."""
    return keys.key(robot, keys.EVENTS), dict(msg.get("event") or {})
