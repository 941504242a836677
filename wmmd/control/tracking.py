"""The paper's tracking control law (73) for the 8 DOF of the WMM, and its baselines.

    τ = ŵᵀφ(θ) + K_P ξ + K_D ξ̇ + d·sat(ξ/δ),   ξ = v_d − v

v_d comes from a kinematic layer with position feedback: arm joints (and wheels without a
base path) ``v_d = q̇_ref + Λ (q_ref − q)``; with a base path, a pose-tracking controller
(Kanayama) turns the base pose error into wheel-rate references.

The law is split across two rates, as the drives allow, and the split is exact for K_P ξ:

* arm joints on position drives with stiffness K_P·Λ and damping K_P, setpoint q_ref, and
  K_P·q̇_ref added to the torque offset: the drive then applies K_PΛ(q_ref − q) +
  K_P(q̇_ref − q̇) = K_P ξ at its own 1 kHz rate;
* wheels on velocity drives with gain K_P on the rate error and setpoint v_d.

K_D ξ̇ = K_D v̇_d − K_D q̈: the first part goes into the feed-forward; the second is added
inertia that no drive offers, and a q̈ by backward difference at 20 ms is not realisable
(docs/tracking.md), so it is left out. The FNN output (bounded per joint) and the robust
term go out as the torque offset. The FNN learns online every cycle by feedback-error
learning: the target is the torque the drive applied over the last cycle (the mean of the
measured efforts at its two ends) less the robust term and any model feed-forward, with θ
of that cycle. If it produces anything non-finite or rejects an update the cycle falls back
to feedback + robust term, and the event is counted.

Controllers of this module, one class per ``controller.kind`` (:data:`CONTROLLERS`, built by
:func:`make_controller`), each a :class:`LawController`: ``pd`` (same feedback, nothing
else), ``pd_gravity`` (+ nominal gravity), ``fnn_ekf`` (θ = [v_d, v̇_d, v, q_arm]),
``fnn_ekf_paper`` (the paper's θ = [v_d, v̇_d, v]), ``fnn_ekf_ff`` (+ nominal M̃v̇_d + C̃v_d +
G̃, the FNN learns the residual), ``computed_torque`` (the oracle model of the simulator's
truth but not its disturbance). All are retunable; the three FNN kinds are learning
(:class:`wmmd.control.base.Learning`).
"""

from __future__ import annotations

import collections
import logging
import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import ClassVar

import numpy as np

from drivers.base import (
    BaseGeometry,
    FloatArray,
    JointSpec,
    Pose2D,
    Snapshot,
    wheel_indices,
)
from wmmd.control.base import ControlOutput, JointLayout
from wmmd.control.options import Kind, TrackingOptions
from wmmd.fnn import Fnn
from wmmd.plan.base_path import wheel_rates
from wmmd.plan.moves import BaseRef, Sample

__all__ = [
    "CONTROLLERS",
    "ROBUST_STEP_LIMIT",
    "ComputedTorque",
    "FnnEkf",
    "FnnEkfFf",
    "FnnEkfPaper",
    "LawController",
    "ModelTerms",
    "Pd",
    "PdGravity",
    "make_controller",
    "sat",
]

logger = logging.getLogger(__name__)

ROBUST_STEP_LIMIT = 2.0
"""d·T/(δ·λ) at or above which the sampled robust term d·sat(ξ/δ) overshoots its boundary
layer every cycle (chatters): the explicit step's stability limit."""



@dataclass
class ModelTerms:
    """Model feed-forward functions of the controller (N·m, driver order)."""

    gravity: Callable[[FloatArray], FloatArray]  # arm q (6) → arm torques (6)
    inverse_dynamics: Callable[[Pose2D, FloatArray, FloatArray, FloatArray], FloatArray] | None
    friction: Callable[[FloatArray], FloatArray] | None = None  # v (8) → torques (8)


def sat(x: FloatArray) -> FloatArray:
    """The boundary-layer saturation: x clipped to [−1, 1]."""
    return np.clip(x, -1.0, 1.0)


class LawController:
    """Law (73): the kinematic layer, feedback and robust term every kind shares; a kind
    adds its model feed-forward (:meth:`_model_feedforward`) and, learning, its network
    (:class:`FnnEkf`). Built from ``controller.kind`` by :func:`make_controller`."""

    kind: ClassVar[Kind]
    needs_inverse_dynamics: ClassVar[bool] = False
    learns: ClassVar[bool] = False  # its FNN needs a bound (gains.*.fnn_limit > 0)

    def __init__(self, joints: Sequence[JointSpec], options: TrackingOptions,
                 model: ModelTerms, geometry: tuple[float, float], *,
                 inertia: FloatArray, period_s: float) -> None:
        """``inertia``: each joint's own inertia λ (kg·m², M̃'s diagonal), against which the
        robust term's boundary layer is checked at the loop period ``period_s`` (s), before
        any cycle runs; each ``update`` is then handed that same period as ``dt``."""
        kind = self.kind
        missing = sorted({j.name for j in joints} - set(options.gains))
        if missing:
            raise ValueError(f"controller.gains: no gains for joint(s) {', '.join(missing)}")
        if self.needs_inverse_dynamics and model.inverse_dynamics is None:
            raise ValueError(f"controller.kind {kind} needs the model's inverse dynamics")
        self.name: str = kind
        self.layout = JointLayout(joints)
        self.model = model
        self.inertia = np.asarray(inertia, dtype=np.float64)
        self.period = period_s
        self.geometry = BaseGeometry(*geometry)
        self._set_gains(options)
        self.wheels = wheel_indices(joints)

    def _check_gains(self, options: TrackingOptions) -> None:
        """Raise ValueError naming the key unless every joint's robust term can be realised
        at the loop period (d·T/(δ·λ) < 2) and, for a learning kind, its FNN is bounded."""
        for name, lam in zip(self.layout.names, self.inertia, strict=True):
            g = options.gains[name]
            ratio = g.d * self.period / (g.delta * lam)
            if ratio >= ROBUST_STEP_LIMIT:
                raise ValueError(
                    f"controller.gains.{name}.delta: d·T/(δ·λ) = {ratio:.2f} ≥ "
                    f"{ROBUST_STEP_LIMIT:g} with d = {g.d} N·m, T = {self.period} s, "
                    f"λ = {lam:.4f} kg·m²: the robust term chatters; widen δ above "
                    f"{g.d * self.period / (ROBUST_STEP_LIMIT * lam):.3g} rad/s")
            if self.learns and not g.fnn_limit > 0.0:
                raise ValueError(f"controller.gains.{name}.fnn_limit: {g.fnn_limit} N·m; "
                                 f"{options.kind} needs a bound > 0 on the FNN torque")

    def _set_gains(self, options: TrackingOptions) -> None:
        self._check_gains(options)
        g = [options.gains[n] for n in self.layout.names]
        self.kp = np.array([x.kp for x in g])
        self.lam = np.array([x.lam for x in g])
        self.kd = np.array([x.kd for x in g])
        self.d = np.array([x.d for x in g])
        self.delta = np.array([x.delta for x in g])
        self.fnn_limit = np.array([x.fnn_limit for x in g])
        self.options = options

    def retune(self, options: TrackingOptions) -> None:
        """Take new gains and thresholds at a cycle boundary, keeping what was learned.

        Raises ValueError, changing nothing, for what a running controller cannot take:
        another kind, new K_P or Λ (they set the drives' own loops) or another network
        shape (rule cap, GF window, premise mode)."""
        if options.kind != self.kind:
            raise ValueError(f"controller.kind {self.kind} → {options.kind} needs a restart")
        for name in self.layout.names:
            old, new = self.options.gains[name], options.gains[name]
            if (old.kp, old.lam, old.ki) != (new.kp, new.lam, new.ki):
                raise ValueError(f"controller.gains.{name}: kp, lam and ki set the drive's "
                                 "own loop; changing them needs a restart")
        self._check_gains(options)
        self._retune_network(options)
        self._set_gains(options)

    def _retune_network(self, options: TrackingOptions) -> None:
        """A learning kind's part of :meth:`retune` (none here)."""

    # -- the law ---------------------------------------------------------------------
    def desired_velocity(self, snap: Snapshot, ref: Sample) -> tuple[FloatArray, FloatArray]:
        """v_d and v̇_d of the kinematic layer (rad/s, rad/s²)."""
        v_d = ref.v + self.lam * (ref.q - snap.position)
        dv_d = ref.a + self.lam * (ref.v - snap.velocity)
        if ref.base is not None:  # the wheels follow the pose-tracking layer instead
            wheels = list(self.wheels)
            v_d[wheels] = self._wheel_rates(snap.odometry, ref.base)
            dv_d[wheels] = ref.a[wheels]
        return v_d, dv_d

    def _wheel_rates(self, pose: Pose2D, ref: BaseRef) -> FloatArray:
        """Kanayama's law: wheel-rate references from the base pose error (rad/s)."""
        x_r, y_r, th_r, v_r, w_r = ref.x, ref.y, ref.theta, ref.v, ref.omega
        o = self.options.base
        dx, dy = x_r - pose.x, y_r - pose.y
        c, s = math.cos(pose.theta), math.sin(pose.theta)
        e_x, e_y = c * dx + s * dy, -s * dx + c * dy
        e_th = math.atan2(math.sin(th_r - pose.theta), math.cos(th_r - pose.theta))
        v = v_r * math.cos(e_th) + o.k_x * e_x
        w = w_r + v_r * (o.k_y * e_y + o.k_theta * math.sin(e_th))
        return np.array(wheel_rates(v, w, self.geometry))

    def update(self, snap: Snapshot, ref: Sample, dt: float) -> ControlOutput:
        """This cycle's command; ``dt`` is the loop period (s)."""
        lay = self.layout
        v_d, dv_d = self.desired_velocity(snap, ref)
        xi = v_d - snap.velocity
        robust = self.d * sat(xi / self.delta)
        ff = self._model_feedforward(snap, v_d, dv_d) + self.kd * dv_d
        fnn = self._fnn_term(snap, v_d, dv_d, robust + ff, dt)
        servo_ff = np.where(lay.position, self.kp * ref.v, 0.0)
        torque = np.clip(servo_ff + ff + robust + fnn, -lay.effort_max, lay.effort_max)
        setpoint = np.where(lay.position, ref.q, 0.0)
        setpoint = np.where(lay.velocity, v_d, setpoint)
        feedback = self.kp * xi
        setpoint = np.where(lay.effort, np.clip(torque + feedback, -lay.effort_max,
                                                lay.effort_max), setpoint)
        offset = np.where(lay.effort, 0.0, torque)
        terms = {"feedforward": ff, "robust": robust, "fnn": fnn, "feedback": feedback}
        return ControlOutput(setpoint, offset, terms, self._bounds())

    def _model_feedforward(self, snap: Snapshot, v_d: FloatArray,
                           dv_d: FloatArray) -> FloatArray:
        """The kind's model torque (N·m, driver order): none here."""
        return np.zeros_like(v_d)

    def _fnn_term(self, snap: Snapshot, v_d: FloatArray, dv_d: FloatArray,
                  other: FloatArray, dt: float) -> FloatArray:
        """The network's torque (N·m): none here."""
        return np.zeros_like(v_d)

    def _bounds(self) -> dict[str, FloatArray]:
        """The bounds the supervisor checks, by term name: none here."""
        return {}


class Pd(LawController):
    """``pd``: the feedback and robust term alone."""

    kind = "pd"


class PdGravity(LawController):
    """``pd_gravity``: + the nominal model's gravity on the arm."""

    kind = "pd_gravity"

    def _model_feedforward(self, snap: Snapshot, v_d: FloatArray,
                           dv_d: FloatArray) -> FloatArray:
        out = np.zeros_like(v_d)
        out[self.layout.arm] = self.model.gravity(snap.position[self.layout.arm])
        return out


def _inverse_dynamics(model: ModelTerms, snap: Snapshot, v_d: FloatArray,
                      dv_d: FloatArray) -> FloatArray:
    """M̃v̇_d + C̃v_d + G̃ of ``model`` at the measured pose (N·m, driver order)."""
    assert model.inverse_dynamics is not None  # checked when the controller was built
    return model.inverse_dynamics(snap.odometry, snap.position, v_d, dv_d)


class ComputedTorque(LawController):
    """``computed_torque``: + the oracle model's inverse dynamics and friction (the
    simulator's truth, not its disturbance)."""

    kind = "computed_torque"
    needs_inverse_dynamics = True

    def _model_feedforward(self, snap: Snapshot, v_d: FloatArray,
                           dv_d: FloatArray) -> FloatArray:
        out = _inverse_dynamics(self.model, snap, v_d, dv_d)
        if self.model.friction is not None:
            out = out + self.model.friction(v_d)
        return out


class FnnEkf(LawController):
    """``fnn_ekf``: + the FNN, learning online, θ = [v_d, v̇_d, v, q_arm]."""

    kind: ClassVar[Kind] = "fnn_ekf"  # the base of the two kinds below
    learns = True
    with_q: ClassVar[bool] = True  # θ holds the arm's positions

    def __init__(self, joints: Sequence[JointSpec], options: TrackingOptions,
                 model: ModelTerms, geometry: tuple[float, float], *, model_digest: str,
                 inertia: FloatArray, period_s: float, command_latency: int = 0) -> None:
        """``model_digest`` names the model the network learns against (its state file
        keeps it); ``command_latency``: the cycles by which the driver's measured effort
        lags the command beyond MuJoCo's (``Driver.command_latency_cycles``: 0 there, 1 on
        CAN), so that each training pair's target, the mean of two consecutive measured
        efforts, holds the one its θ's command produced (beside the command before's, as
        on MuJoCo); the rest as :class:`LawController`."""
        super().__init__(joints, options, model, geometry, inertia=inertia,
                         period_s=period_s)
        if command_latency < 0:
            raise ValueError(f"command latency {command_latency} cycles: must be >= 0")
        self.fallbacks = 0
        self.paused = 0
        """Cycles the daemon paused learning in (:meth:`pause_learning`)."""
        self._pause = False
        self.fnn = self._make_fnn(joints, model_digest)
        self._pending: collections.deque[tuple[FloatArray, FloatArray]] = collections.deque(
            maxlen=command_latency + 1)
        """θ and the other terms of the last cycles, oldest first: the oldest is trained
        once the efforts its command produced are measured."""
        self._effort_prev: FloatArray | None = None  # the last cycle's measured effort
        self._last_t = -math.inf
        self.theta: FloatArray | None = None
        """The network's input in the last update (θ, SI units; None: none was computed, as
        before the first or when the update fell back after a rejected training step)."""

    def _make_fnn(self, joints: Sequence[JointSpec], digest: str) -> Fnn:
        names = self.layout.names
        vmax = np.array([j.velocity_max for j in joints]) * 1.5
        amax = np.array([j.velocity_max for j in joints]) * 4.0
        low = [-vmax, -amax, -vmax]
        high = [vmax, amax, vmax]
        in_names = ([f"v_d.{n}" for n in names] + [f"dv_d.{n}" for n in names]
                    + [f"v.{n}" for n in names])
        if self.with_q:
            arm = [joints[i] for i in self.layout.arm]
            low.append(np.array([j.position_min for j in arm]))
            high.append(np.array([j.position_max for j in arm]))
            in_names += [f"q.{j.name}" for j in arm]
        lo, hi = np.concatenate(low), np.concatenate(high)
        return Fnn(self.options.fnn, lo.size, len(names), lo, hi, in_names,
                   [f"tau.{n}" for n in names], digest)

    def _retune_network(self, options: TrackingOptions) -> None:
        shape = ("max_rules", "gf_window", "premise_mode")
        for key in shape:
            if getattr(self.fnn.config, key) != getattr(options.fnn, key):
                raise ValueError(f"controller.fnn.{key} shapes the network; changing it "
                                 "needs a restart")
        self.fnn.config = options.fnn

    def stats(self) -> dict[str, float | int]:
        """Learning statistics for telemetry and the exit summary."""
        return {**self.fnn.stats(), "fallbacks": self.fallbacks, "paused": self.paused}

    def pause_learning(self) -> None:
        """No learning in the next update, and no training pair spanning it."""
        self._pause = True

    def _theta(self, snap: Snapshot, v_d: FloatArray, dv_d: FloatArray) -> FloatArray:
        parts = [v_d, dv_d, snap.velocity]
        if self.with_q:
            parts.append(snap.position[self.layout.arm])
        return np.concatenate(parts)

    def _fnn_term(self, snap: Snapshot, v_d: FloatArray, dv_d: FloatArray,
                  other: FloatArray, dt: float) -> FloatArray:
        fnn = self.fnn
        self.theta = None
        if snap.t - self._last_t > 1.5 * dt:
            self._forget()  # a gap (hold, fault, reset): the pair would span it
        self._last_t = snap.t
        paused, self._pause = self._pause, False
        if paused:
            self.paused += 1
            self._forget()
        pending = self._pending
        if (len(pending) == pending.maxlen and self._effort_prev is not None
                and self.options.learn):
            theta_old, other_old = pending[0]
            target = 0.5 * (self._effort_prev + snap.effort) - other_old
            if fnn.learn(theta_old, target).rejected:
                self.fallbacks += 1
                self._forget()
                return np.zeros_like(v_d)
        theta = self.theta = self._theta(snap, v_d, dv_d)
        y = fnn.predict(theta)
        if not np.isfinite(y).all():
            self.fallbacks += 1
            y = np.zeros_like(v_d)
        y = np.clip(y, -self.fnn_limit, self.fnn_limit)
        if not paused:
            pending.append((theta, other))
            self._effort_prev = snap.effort.copy()
        return y

    def _forget(self) -> None:
        """No training pair spans what came before."""
        self._pending.clear()
        self._effort_prev = None

    def _bounds(self) -> dict[str, FloatArray]:
        return {"fnn": self.fnn_limit}


class FnnEkfPaper(FnnEkf):
    """``fnn_ekf_paper``: the paper's θ = [v_d, v̇_d, v]."""

    kind = "fnn_ekf_paper"
    with_q = False


class FnnEkfFf(FnnEkf):
    """``fnn_ekf_ff``: + the nominal M̃v̇_d + C̃v_d + G̃; the FNN learns the residual."""

    kind = "fnn_ekf_ff"
    needs_inverse_dynamics = True

    def _model_feedforward(self, snap: Snapshot, v_d: FloatArray,
                           dv_d: FloatArray) -> FloatArray:
        return _inverse_dynamics(self.model, snap, v_d, dv_d)


CONTROLLERS: dict[str, type[LawController]] = {
    c.kind: c for c in (Pd, PdGravity, FnnEkf, FnnEkfPaper, FnnEkfFf, ComputedTorque)}
"""The controller class of each ``controller.kind``."""


def make_controller(joints: Sequence[JointSpec], options: TrackingOptions,
                    model: ModelTerms, geometry: tuple[float, float], model_digest: str, *,
                    inertia: FloatArray, period_s: float,
                    command_latency: int = 0) -> LawController:
    """The controller of ``options.kind`` (ValueError naming the key when the options or
    the model do not fit it); arguments as :class:`LawController` and :class:`FnnEkf`."""
    cls = CONTROLLERS[options.kind]
    if issubclass(cls, FnnEkf):
        return cls(joints, options, model, geometry, model_digest=model_digest,
                   inertia=inertia, period_s=period_s, command_latency=command_latency)
    return cls(joints, options, model, geometry, inertia=inertia, period_s=period_s)
