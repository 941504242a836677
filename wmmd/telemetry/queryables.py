"""The status queryable and the one command queryable on ``wmm/<robot>/cmd/*``.

Payload validation is plain Python (:func:`parse_payload`, :func:`to_request`), checked
before anything reaches the daemon; the daemon's ``submit`` then checks the state and its
limits. Whatever either refuses gets ``reply_err`` with ``{"error": message}`` and changes
nothing. An accepted command's reply waits (up to :data:`APPLY_TIMEOUT_S`) for the control
thread to apply it at the next cycle boundary and carries the state after it took effect.
Handlers run on Zenoh's threads, never on the control thread.
"""

from __future__ import annotations

import json
import logging
import math
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Any

import zenoh

from wmmd.daemon import Daemon
from wmmd.requests import (
    WHEEL_ROLES,
    BaseVelocity,
    EStop,
    MoveJoints,
    Request,
    RequestError,
    Reset,
    StartTask,
    Stop,
)
from wmmd.telemetry import keys, schema
from wmmd.telemetry.session import undeclare

logger = logging.getLogger(__name__)

MAX_PAYLOAD = 4096
"""Largest command payload accepted (bytes)."""
MAX_REASON_CHARS = 200
"""The longest e-stop reason a command may carry."""
APPLY_TIMEOUT_S = 1.0
"""How long a command's reply waits for the control thread to apply it (s)."""


class CommandError(ValueError):
    """A command payload that is malformed, out of range or names an unknown thing."""


@dataclass(frozen=True)
class CommandContext:
    """What validation needs to know of the daemon: task names, joint limits (rad) and
    the wheel joints (which move_joints refuses: the base moves through base_velocity)."""

    tasks: frozenset[str]
    limits: Mapping[str, tuple[float, float]]
    wheels: frozenset[str] = frozenset()

    @classmethod
    def of(cls, daemon: Daemon) -> CommandContext:
        """The context of a built daemon."""
        joints = daemon.driver.joints
        return cls(frozenset(daemon.tasks),
                   {j.name: (j.position_min, j.position_max) for j in joints},
                   frozenset(j.name for j in joints if j.role in WHEEL_ROLES))


def _reject_constant(name: str) -> float:
    raise CommandError(f"payload holds {name}, which is not a finite number (JSON has no "
                       "NaN or Infinity): send finite numbers only")


def _unique_keys(pairs: list[tuple[str, Any]]) -> dict[str, Any]:
    """A JSON object's members as a dict; a key given twice is refused, named."""
    out: dict[str, Any] = {}
    for name, value in pairs:
        if name in out:
            raise CommandError(f"payload gives key {name!r} twice")
        out[name] = value
    return out


def parse_payload(raw: bytes | None) -> dict[str, Any]:
    """A command payload as a JSON object; empty means ``{}``. NaN / Infinity and a key
    given twice in one object refused."""
    if not raw or not raw.strip():
        return {}
    if len(raw) > MAX_PAYLOAD:
        raise CommandError(f"payload of {len(raw)} bytes exceeds {MAX_PAYLOAD}")
    try:
        value = json.loads(raw, parse_constant=_reject_constant,
                           object_pairs_hook=_unique_keys)
    except UnicodeDecodeError as exc:
        raise CommandError("payload is not UTF-8 text") from exc
    except json.JSONDecodeError as exc:
        raise CommandError(f"payload is not JSON: {exc.msg} at column {exc.colno}") from exc
    if not isinstance(value, dict):
        raise CommandError(f"payload must be a JSON object, got {type(value).__name__}")
    return value


def _number(payload: Mapping[str, Any], name: str, where: str) -> float:
    if name not in payload:
        raise CommandError(f"{where}: missing {name!r}")
    value = payload[name]
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise CommandError(f"{where}: {name} must be a number, got {json.dumps(value)}")
    if not math.isfinite(value):
        raise CommandError(f"{where}: {name} must be finite")
    return float(value)


def _only(payload: Mapping[str, Any], verb: str, allowed: tuple[str, ...]) -> None:
    extra = sorted(set(payload) - set(allowed))
    if extra:
        known = ", ".join(allowed) or "none"
        raise CommandError(f"{verb}: unknown field {extra[0]!r} (fields: {known})")


def to_request(verb: str, payload: Mapping[str, Any], ctx: CommandContext) -> Request:
    """The daemon request for one command, or CommandError saying what is wrong."""
    if verb == "start":
        _only(payload, verb, ("task",))
        task = payload.get("task")
        if not isinstance(task, str):
            raise CommandError('start: payload must be {"task": NAME} with a string NAME')
        if task not in ctx.tasks:
            raise CommandError(f"start: unknown task {task!r}; known: "
                               f"{', '.join(sorted(ctx.tasks)) or 'none'}")
        return StartTask(task)
    if verb == "stop":
        _only(payload, verb, ())
        return Stop()
    if verb == "estop":
        _only(payload, verb, ("reason",))
        reason = payload.get("reason", "e-stop (command)")
        if not isinstance(reason, str) or len(reason) > MAX_REASON_CHARS:
            raise CommandError(f"estop: reason must be a string of at most {MAX_REASON_CHARS} "
                               "characters")
        return EStop(reason)
    if verb == "reset":
        _only(payload, verb, ())
        return Reset()
    if verb == "move_joints":
        _only(payload, verb, ("goal",))
        goal = payload.get("goal")
        if not isinstance(goal, dict) or not goal:
            raise CommandError('move_joints: payload must be {"goal": {JOINT: rad, ...}} '
                               "with at least one joint")
        out: dict[str, float] = {}
        for name in goal:
            if name not in ctx.limits:
                raise CommandError(f"move_joints: unknown joint {name!r}; joints: "
                                   f"{', '.join(ctx.limits)}")
            if name in ctx.wheels:
                raise CommandError(f"move_joints: {name} is a wheel: the base moves only "
                                   "through base_velocity or a task")
            value = _number(goal, name, "move_joints")
            lo, hi = ctx.limits[name]
            if not lo <= value <= hi:
                raise CommandError(f"move_joints: {name} goal {value} rad outside "
                                   f"[{lo}, {hi}] rad")
            out[name] = value
        return MoveJoints(out)
    if verb == "base_velocity":
        _only(payload, verb, ("v", "omega"))
        return BaseVelocity(_number(payload, "v", verb), _number(payload, "omega", verb))
    raise CommandError(f"unknown verb {verb!r}; verbs: {', '.join(keys.VERBS)}")


def _bytes(z: zenoh.ZBytes | None) -> bytes | None:
    return None if z is None else z.to_bytes()


class Queryables:
    """Declares ``wmm/<robot>/status`` and, when enabled, ``wmm/<robot>/cmd/*``."""

    def __init__(self, session: zenoh.Session, daemon: Daemon, robot: str, *,
                 commands: bool, status: Callable[[], Mapping[str, Any]]) -> None:
        """``status``: the body of a status reply (any thread)."""
        self.daemon = daemon
        self.robot = robot
        self.ctx = CommandContext.of(daemon)
        self._status_body = status
        self.accepted = 0
        self.refused = 0
        self._status = session.declare_queryable(keys.key(robot, keys.STATUS), self._on_status)
        self._cmd = (session.declare_queryable(keys.cmd_all(robot), self._on_cmd)
                     if commands else None)

    def close(self) -> None:
        """Undeclare the queryables."""
        for q in (self._cmd, self._status):
            if q is not None:
                undeclare(q)
        self._cmd = None

    def _on_status(self, query: zenoh.Query) -> None:
        try:
            body = {"schema": schema.SCHEMA_VERSION, "robot": self.robot,
                    **self._status_body()}
            query.reply(keys.key(self.robot, keys.STATUS), schema.encode(body),
                        encoding=zenoh.Encoding.APPLICATION_JSON)
        except Exception as exc:  # a reply is owed even when status fails
            logger.exception("status query failed")
            query.reply_err(schema.encode({"error": f"status failed: {exc}"}),
                            encoding=zenoh.Encoding.APPLICATION_JSON)

    def handle(self, verb: str, raw: bytes | None) -> tuple[bool, dict[str, Any]]:
        """Validate and submit one command, then wait for the control thread to apply it:
        (accepted, reply body with the state after it took effect)."""
        base = {"schema": schema.SCHEMA_VERSION, "robot": self.robot, "verb": verb}
        try:
            request = to_request(verb, parse_payload(raw), self.ctx)
            self.daemon.submit(request)
        except (CommandError, RequestError) as exc:
            return self._refused(verb, base, str(exc), self.daemon.state.value)
        done = request.done
        if not done.wait(APPLY_TIMEOUT_S):
            self.accepted += 1
            logger.info("command %s accepted, not applied yet: %s", verb, request)
            return True, {**base, "accepted": True, "applied": False,
                          "state": self.daemon.state.value,
                          "note": f"not applied within {APPLY_TIMEOUT_S:g} s: the control "
                                  "loop is late or stopping; see events for its outcome"}
        assert done.state is not None  # set with the outcome
        if done.error:
            return self._refused(verb, base, done.error, done.state.value)
        self.accepted += 1
        logger.info("command %s applied: %s", verb, request)
        return True, {**base, "accepted": True, "applied": True, "state": done.state.value}

    def _refused(self, verb: str, base: dict[str, Any], error: str,
                 state: str) -> tuple[bool, dict[str, Any]]:
        self.refused += 1
        logger.warning("command %s refused: %s", verb, error)
        return False, {**base, "error": error, "state": state}

    def _on_cmd(self, query: zenoh.Query) -> None:
        verb = str(query.key_expr).rsplit("/", 1)[-1]
        try:
            ok, body = self.handle(verb, _bytes(query.payload))
        except Exception as exc:  # never leave a query without an answer
            logger.exception("command %s failed", verb)
            ok, body = False, {"verb": verb, "error": f"internal error: {exc}"}
        enc = zenoh.Encoding.APPLICATION_JSON
        if ok:
            query.reply(keys.cmd(self.robot, verb), schema.encode(body), encoding=enc)
        else:
            query.reply_err(schema.encode(body), encoding=enc)
