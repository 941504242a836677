"""JSON payloads of every telemetry key, their JSON Schemas, and the Zenoh encoding.

Every payload is one JSON object with ``"schema": SCHEMA_VERSION``; numbers are SI (s, rad,
rad/s, N·m, m) except loop timing, in µs as its field names say. A non-finite number is
sent as ``null`` (JSON has no NaN). Encoding runs in the publisher thread, never in the
control thread; it is kept to one ``tolist`` per array and one ``json.dumps``.
"""

from __future__ import annotations

import json
import logging
import math
from collections.abc import Mapping, Sequence
from typing import Any

from wmmd.records import CycleRecord, Event

logger = logging.getLogger(__name__)

SCHEMA_VERSION = 1
ENCODING = "application/json"
"""The Zenoh encoding set on every sample and reply (``zenoh.Encoding.APPLICATION_JSON``)."""


def _pose(p: Any) -> dict[str, float] | None:
    return None if p is None else {"x": p.x, "y": p.y, "theta": p.theta}


def _base_ref(b: Any) -> dict[str, float] | None:
    return None if b is None else {"x": b.x, "y": b.y, "theta": b.theta, "v": b.v,
                                   "omega": b.omega}


def state_payload(rec: CycleRecord, joints: Sequence[str], wall: float) -> dict[str, Any]:
    """The ``wmm/<robot>/state`` object of one cycle record.

    ``wall`` is the Unix time (s) at which the control thread handed the record over."""
    q, q_ref = rec.q, rec.q_ref
    return {
        "schema": SCHEMA_VERSION,
        "t": rec.t,
        "seq": rec.seq,
        "wall": wall,
        "state": rec.state,
        "joints": list(joints),
        "q": q.tolist(),
        "v": rec.v.tolist(),
        "effort": rec.effort.tolist(),
        "q_ref": q_ref.tolist(),
        "v_ref": rec.v_ref.tolist(),
        "q_error": (q_ref - q).tolist(),
        "v_error": (rec.v_ref - rec.v).tolist(),
        "setpoint": rec.setpoint.tolist(),
        "effort_offset": rec.effort_offset.tolist(),
        "terms": {name: value.tolist() for name, value in rec.terms.items()},
        "odometry": _pose(rec.odometry),
        "true_pose": _pose(rec.true_pose),
        "base_ref": _base_ref(rec.base_ref),
    }


def loop_payload(summary: Mapping[str, Any], telemetry: Mapping[str, int],
                 t: float, wall: float) -> dict[str, Any]:
    """The ``wmm/<robot>/loop`` object: ``LoopStats.summary()`` plus the publisher's
    counters (``dropped``: state samples lost to the drop-oldest queue)."""
    return {"schema": SCHEMA_VERSION, "t": t, "wall": wall, **summary,
            "telemetry": dict(telemetry)}


def fnn_payload(stats: Mapping[str, Any], t: float, wall: float) -> dict[str, Any]:
    """The ``wmm/<robot>/fnn`` object: the controller's ``stats()`` as given."""
    return {"schema": SCHEMA_VERSION, "t": t, "wall": wall, **stats}


def diag_payload(diagnostics: Mapping[str, Any], t: float, wall: float) -> dict[str, Any]:
    """The ``wmm/<robot>/diag`` object: the driver's ``diagnostics()`` as given."""
    return {"schema": SCHEMA_VERSION, "t": t, "wall": wall, **diagnostics}


def event_payload(ev: Event, wall: float) -> dict[str, Any]:
    """The ``wmm/<robot>/events`` object of one state change or fault."""
    return {"schema": SCHEMA_VERSION, "t": ev.t, "wall": wall, "kind": ev.kind,
            "state": ev.state, "reason": ev.reason, "node": ev.joint, "code": ev.code}


def _finite(obj: Any) -> Any:
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    if isinstance(obj, dict):
        return {k: _finite(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [_finite(v) for v in obj]
    return obj


def encode(obj: Mapping[str, Any]) -> bytes:
    """Compact JSON bytes; non-finite numbers become ``null`` (slow path only then)."""
    try:
        return json.dumps(obj, separators=(",", ":"), allow_nan=False).encode()
    except ValueError:
        return json.dumps(_finite(obj), separators=(",", ":"), allow_nan=False).encode()


# -- JSON Schemas (draft 2020-12), one per key, for recordings and documentation --------
_NUM = {"type": ["number", "null"]}
_ARR = {"type": "array", "items": _NUM}
_POSE = {"type": ["object", "null"], "properties": {
    "x": {"type": "number", "description": "m"}, "y": {"type": "number", "description": "m"},
    "theta": {"type": "number", "description": "rad, counter-clockwise"}}}
_HEAD = {"schema": {"const": SCHEMA_VERSION},
         "t": {"type": "number", "description": "driver clock, s"},
         "wall": {"type": "number", "description": "Unix time of the hand-over, s"}}
_PCT = {"type": "object", "properties": {k: {"type": "number"} for k in ("p50", "p99", "max")}}


def _arr(doc: str) -> dict[str, Any]:
    return {**_ARR, "description": doc}


SCHEMAS: dict[str, dict[str, Any]] = {
    "state": {
        "$schema": "https://json-schema.org/draft/2020-12/schema", "title": "wmm.state",
        "type": "object",
        "required": ["schema", "t", "seq", "state", "joints", "q", "v", "effort"],
        "properties": {
            **_HEAD,
            "seq": {"type": "integer", "description": "one more each cycle"},
            "state": {"type": "string", "description": "daemon state"},
            "joints": {"type": "array", "items": {"type": "string"},
                       "description": "joint names; every array is in this order"},
            "q": _arr("measured position, rad"), "v": _arr("measured velocity, rad/s"),
            "effort": _arr("measured effort, N·m"), "q_ref": _arr("reference position, rad"),
            "v_ref": _arr("reference velocity, rad/s"),
            "q_error": _arr("position error q_ref − q, rad"),
            "v_error": _arr("velocity error v_ref − v, rad/s"),
            "setpoint": _arr("sent to each drive: rad (position), rad/s (velocity) or N·m "
                             "(torque drive)"),
            "effort_offset": _arr("total loop-side torque offset sent, N·m"),
            "terms": {"type": "object", "additionalProperties": _ARR,
                      "description": "loop-side torque terms by name (gravity, feedback, "
                                     "fnn, robust, ...), N·m"},
            "odometry": _POSE, "true_pose": _POSE,
            "base_ref": {"type": ["object", "null"], "description": "the platform's "
                         "reference pose (x, y m; theta rad) and twist (v m/s, omega "
                         "rad/s), where the trajectory plans one"},
        },
    },
    "loop": {
        "$schema": "https://json-schema.org/draft/2020-12/schema", "title": "wmm.loop",
        "type": "object", "required": ["schema", "cycles", "overruns", "lateness_us"],
        "properties": {
            **_HEAD, "cycles": {"type": "integer"}, "overruns": {"type": "integer"},
            "missed_cycles": {"type": "integer"},
            **{k: {**_PCT, "description": "µs over the stats window; max all-time"}
               for k in ("lateness_us", "compute_us", "read_us", "update_us", "write_us")},
            "telemetry": {"type": "object", "properties": {
                k: {"type": "integer"} for k in ("published", "dropped", "events_dropped",
                                                 "errors")}},
        },
    },
    "fnn": {
        "$schema": "https://json-schema.org/draft/2020-12/schema", "title": "wmm.fnn",
        "type": "object", "required": ["schema"], "properties": {**_HEAD},
        "additionalProperties": {"type": ["number", "integer"]},
        "description": "rules, last_gf, trace_p_weight, trace_p_premise, counters",
    },
    "diag": {
        "$schema": "https://json-schema.org/draft/2020-12/schema", "title": "wmm.diag",
        "type": "object", "required": ["schema", "t"],
        "properties": {
            **_HEAD,
            "drives": {"type": "object", "description": "per joint of a drive read by the "
                       "diagnostics channel: node, temperature (°C, assumed), age (s), "
                       "reads, timeouts, refused"},
        },
        "description": "the driver's diagnostics: on the bus its counters (docs/telemetry.md, "
                       "'bus') and each drive's readings",
    },
    "events": {
        "$schema": "https://json-schema.org/draft/2020-12/schema", "title": "wmm.event",
        "type": "object", "required": ["schema", "t", "kind", "state", "reason"],
        "properties": {
            **_HEAD,
            "kind": {"enum": ["state", "fault", "violation", "warning", "command",
                              "autostart", "config", "recovery"]},
            "state": {"type": "string", "description": "daemon state after the event"},
            "reason": {"type": "string"}, "node": {"type": "string",
                                                   "description": "joint or '' (bus)"},
            "code": {"type": "integer", "description": "fault code (CiA 402 / EMCY)"},
        },
    },
}
