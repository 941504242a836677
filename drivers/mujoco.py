"""MuJoCo backend: the simulated WMM behind the driver interface.

Every ``read()`` advances the simulation by exactly one control period (``substeps`` physics
steps of the model's timestep), the last command held over it like a SYNC-driven bus: the
same in lockstep and in real time, where the loop, not the driver, paces the wall clock.
Each joint's drive is modelled at the physics rate as its mode declares: a torque drive
(``effort``), a position servo (PD on the position error + ``effort_offset``) or a velocity
servo (PI on the velocity error + ``effort_offset``), all saturated at the joint's effort
limit. A brake is a stiff joint constraint at the position latched when the drive was
disabled. Perturbations of the simulated "truth" (friction, damping, armature, payload,
disturbance torques) are applied after loading the file, never written in it, so the nominal
model built from the same file differs from the truth by exactly them. ``change_truth``
changes the payload, the dry friction and the disturbance at run time, between two reads
(``wmmd bench adapt``): only the simulator's truth, nothing on the driver interface, and no
model built from the configuration (the controller's, an oracle's) learns of it; a new
``configure`` starts from the configured truth again. With ``options.door`` on, the scene
also holds the open-door task's door, a tree of its own that touches nothing:
``place_door``, ``grasp`` and ``release`` are simulation events (the application's
``wmmd/door.py`` ties them to the task's phases), ``door_state`` what a bench measures.
"""

from __future__ import annotations

import ctypes
import logging
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import mujoco
import numpy as np
import numpy.typing as npt

from drivers.base import (
    BaseGeometry,
    Command,
    DiffDriveOdometry,
    DriveMode,
    Driver,
    DriverError,
    FaultEvent,
    FaultKind,
    JointSpec,
    JointStatus,
    LifecycleState,
    Pose2D,
    Snapshot,
)
from drivers.mujoco_options import Disturbance, DoorOptions, DriveGains, MujocoOptions

logger = logging.getLogger(__name__)

BRAKE_SOLREF = (0.002, 1.0)
"""Brake constraint: time constant 2 ms (twice the 1 ms step), critically damped."""
BRAKE_SOLIMP = (0.99, 0.999, 0.001, 0.5, 2.0)
"""Brake constraint impedance: stiff (holds an arm joint under gravity to ~1e-5 rad)."""

PERIOD_TOLERANCE = 1e-6
"""How far the period may be from a whole number of physics steps, in steps."""

DOOR_LEAF = (0.30, 0.75, 0.03, 0.05, 1.25)
"""m: the door leaf's radial extent from the hinge axis (inner, outer edge), thickness, and
its bottom and top edge above the floor. The hinge axis is the centre of the platform's turn
while the door opens, so the leaf starts clear of the base and the wheels (0.27 m out)."""
DOOR_LEAF_ALPHA = 0.6
"""Opacity of the leaf once shown: translucent, so that pictures show the hand behind it."""
DOOR_STANDOFF = 0.06
"""m: the leaf's mid-plane ahead of the handle bar, on the side the door opens to."""
DOOR_BAR = (0.012, 0.15)
"""m: the handle bar's radius and half length (vertical)."""
GRIP_MASS = 0.1
"""kg: the part of the handle that slides along the bar with the gripper (gravity
compensated: it stays where it is put until grasped)."""
GRASP_SOLREF = (0.004, 1.0)
"""The grasp constraint: time constant 4 ms, critically damped."""
RELEASE_S = 0.5
"""s: how long the gripper takes to let go. Over it the grasp's time constant grows
geometrically, step by step, to :data:`RELEASE_TIMECONST` (its stiffness falls by
(0.5 / 0.004)² ≈ 16 000), then the constraint is off: an arm the door had deflected relaxes
smoothly instead of springing back (let go at once, a 43 N load snapped the wrist to
1.8 rad/s, past its limit)."""
RELEASE_TIMECONST = 0.5
"""s: the grasp's time constant at the end of the release."""

_BAD_STATE_WARNINGS = (mujoco.mjtWarning.mjWARN_BADQACC, mujoco.mjtWarning.mjWARN_BADQVEL,
                       mujoco.mjtWarning.mjWARN_BADQPOS)


@dataclass(frozen=True, slots=True)
class DoorState:
    """The door in the simulated truth: hinge angle (rad, opening positive), the grasp
    constraint's force on the handle (N) and its residual, the distance between the
    flange and its grip on the handle (m); both 0 while not grasped (releasing: not)."""

    angle: float
    force: float
    residual: float
    grasped: bool


class MujocoDriver(Driver):
    """The WMM simulated by MuJoCo; see the module docstring for the drive models."""

    INACTIVE_BEHAVIOUR = (
        "every joint holds on its brake (a stiff constraint at the position latched when "
        "its drive was disabled) and its drive applies no torque; no command survives "
        "leaving ACTIVE. On activation position and velocity drives hold the measured "
        "position (a position drive starts with the torque its brake held as offset); "
        "torque drives stay on their brakes until the first command."
    )

    def __init__(self, joints: Sequence[JointSpec], geometry: BaseGeometry,
                 options: MujocoOptions) -> None:
        super().__init__(joints, geometry)
        self.options = options
        _check_options(self.joints, self.options)
        self._model: mujoco.MjModel | None = None
        self._data: mujoco.MjData | None = None
        self._injected: dict[str, FaultEvent] = {}
        self._renderers: dict[tuple[int, int], mujoco.Renderer] = {}
        self.substeps = 0
        """Physics steps per read (set at configure)."""
        self.has_door = options.door.enabled
        """The scene holds the door (``options.door.enabled``)."""
        self.grasp_offset = math.nan
        """m between the flange and the handle's grip point at the last :meth:`grasp`."""
        self._release_steps = -1

    # -- access to the simulated truth (tests, rendering; never for a controller) ----
    @property
    def model(self) -> mujoco.MjModel:
        """The perturbed MjModel (after configure)."""
        if self._model is None:
            raise DriverError("not configured")
        return self._model

    @property
    def data(self) -> mujoco.MjData:
        """The simulation state (after configure)."""
        if self._data is None:
            raise DriverError("not configured")
        return self._data

    # -- lifecycle hooks -------------------------------------------------------------
    def _configure(self) -> None:
        stop_engine_timers()
        model = _build_model(self.options, self.joint_names)
        steps = self.options.period / model.opt.timestep
        self.substeps = round(steps)
        if self.substeps < 1 or abs(steps - self.substeps) > PERIOD_TOLERANCE:
            raise DriverError(f"period {self.options.period} s is not a multiple of the "
                              f"model's timestep {model.opt.timestep} s")
        data = mujoco.MjData(model)
        self._index(model)
        for name, q in self.options.initial_positions.items():
            data.qpos[model.joint(name).qposadr[0]] = q
        mujoco.mj_forward(model, data)
        self._model, self._data = model, data
        self._reset_commands()
        self._brake_all()
        self._bad_warnings = self._warning_count()
        q = data.qpos[self._qadr]
        self._odometry = DiffDriveOdometry(self.geometry)
        self._odometry.reset(float(q[self.wheels[0]]), float(q[self.wheels[1]]))
        logger.info("MuJoCo model %s: %d joints, %d substeps of %g s per read",
                    self.options.model, len(self.joints), self.substeps, model.opt.timestep)

    def _index(self, model: mujoco.MjModel) -> None:
        """Index arrays of the driver's joints into qpos, qvel, ctrl and the brakes."""
        names = self.joint_names
        self._qadr = np.array([model.joint(n).qposadr[0] for n in names])
        self._dadr = np.array([model.joint(n).dofadr[0] for n in names])
        self._act = np.array([_actuator_of(model, n) for n in names])
        self._brake = np.array([model.equality(f"brake_{n}").id for n in names])
        self._qpos0 = model.qpos0[self._qadr].copy()
        self._inv_gear = 1.0 / model.actuator_gear[self._act, 0]
        self._base_qadr = int(model.joint(model.body("base").jntadr[0]).qposadr[0])
        modes = [j.mode for j in self.joints]
        gains = [self.options.gains.get(n, DriveGains()) for n in names]
        pos = np.array([m is DriveMode.POSITION for m in modes])
        vel = np.array([m is DriveMode.VELOCITY for m in modes])
        self._kp = np.where(pos, [g.kp for g in gains], 0.0)
        self._kv = np.where(vel, [g.kv for g in gains], 0.0)
        self._kdamp = np.where(pos, [g.kd for g in gains], self._kv)
        self._ki = np.where(vel, [g.ki for g in gains], 0.0)
        self._emax = np.array([j.effort_max for j in self.joints])
        self._integral_max = np.divide(self._emax, self._ki, out=np.full(len(names), np.inf),
                                       where=self._ki > 0)
        self._torque_drive = np.array([m is DriveMode.EFFORT for m in modes])
        act = self._act
        model.actuator_gaintype[act] = mujoco.mjtGain.mjGAIN_FIXED
        model.actuator_gainprm[act, 0] = 1.0
        model.actuator_biastype[act] = mujoco.mjtBias.mjBIAS_AFFINE
        model.actuator_ctrllimited[act] = 0
        model.actuator_forcelimited[act] = 1
        limit = self._emax * self._inv_gear  # actuator space: joint torque = gear · force
        model.actuator_forcerange[act] = np.column_stack([-limit, limit])
        self._friction0 = model.dof_frictionloss[self._dadr].copy()
        self._payload = model.body("payload").id
        self._index_door(model)
        self._set_disturbance(model, self.options.perturbations.disturbance)

    def _index_door(self, model: mujoco.MjModel) -> None:
        """Addresses of the door's mocap frame, hinge, handle slide and grasp (if any)."""
        self._release_steps = -1
        if not self.has_door:
            return
        self._door_mocap = int(model.body("door_frame").mocapid[0])
        self._door_grip = model.body("door_grip").id
        hinge, slide = model.joint("door_hinge"), model.joint("door_grip_slide")
        self._door_q = (int(hinge.qposadr[0]), int(slide.qposadr[0]))
        self._door_v = (int(hinge.dofadr[0]), int(slide.dofadr[0]))
        self._grasp = model.equality("door_grasp").id
        root = model.body("door_frame").id
        self._door_geoms = np.flatnonzero(model.body_rootid[model.geom_bodyid] == root)
        leaf = self._door_geoms == model.geom("door_leaf_geom").id
        self._door_alpha = np.where(leaf, DOOR_LEAF_ALPHA, 1.0)

    def _set_disturbance(self, model: mujoco.MjModel, dist: Mapping[str, Disturbance]) -> None:
        """The disturbance torques per joint from the next step on."""
        self._dist_dof = np.array([model.joint(n).dofadr[0] for n in dist], dtype=np.int64)
        self._dist_amp = np.array([d.amplitude for d in dist.values()])
        self._dist_omega = np.array([d.omega for d in dist.values()])

    # -- run-time changes of the simulated truth (benches; never on the bus) ----------
    def change_truth(self, *, payload_mass: float | None = None,
                     friction_scale: float | None = None,
                     disturbance: Mapping[str, Disturbance] | None = None) -> None:
        """Change the simulated truth from the next read on (call it between reads, from
        the control thread; after configure). ``payload_mass`` (kg): the point mass at the
        flange, in place of the present one; ``friction_scale``: every joint's dry friction
        as that multiple of the configured truth's; ``disturbance``: the disturbance
        torques per joint, in place of the present ones. The derived constants of the model
        (subtree masses, inverse weights of the constraints) are recomputed after a payload
        change, as compiling with that mass would have set them. ValueError on a negative
        value or an unknown joint."""
        if payload_mass is not None and not 0.0 <= payload_mass < math.inf:
            raise ValueError(f"payload_mass {payload_mass} kg: expected a finite mass >= 0")
        if friction_scale is not None and not 0.0 <= friction_scale < math.inf:
            raise ValueError(f"friction_scale {friction_scale}: expected a finite scale >= 0")
        if disturbance and not all(math.isfinite(d.amplitude) and math.isfinite(d.omega)
                                   for d in disturbance.values()):
            raise ValueError(f"disturbance {disturbance}: amplitudes and rates must be finite")
        unknown = sorted(set(disturbance or ()) - set(self.joint_names))
        if unknown:
            raise ValueError(f"disturbance: unknown joint(s) {unknown}")
        with self._lock:
            model = self.model
            if payload_mass is not None:
                model.body_mass[self._payload] = payload_mass
                anchors = model.eq_data.copy()  # mj_setConst re-anchors a connect at qpos0
                mujoco.mj_setConst(model, mujoco.MjData(model))  # scratch data: ours stays
                model.eq_data[:] = anchors  # the grasp keeps the anchor it engaged with
            if friction_scale is not None:
                model.dof_frictionloss[self._dadr] = friction_scale * self._friction0
            if disturbance is not None:
                self.data.qfrc_applied[self._dist_dof] = 0.0  # the joints left undisturbed
                self._set_disturbance(model, disturbance)
        logger.info("simulated truth changed: payload %s kg, friction ×%s, disturbance on %s",
                    payload_mass, friction_scale,
                    sorted(disturbance) if disturbance is not None else None)

    # -- the door of the open-door task (simulation events; never on the bus) ---------
    def place_door(self, hinge: tuple[float, float], heading: float, radius: float,
                   handle_z: float) -> None:
        """Show the door and put it, closed and at rest, with its hinge axis vertical
        through ``hinge`` (x, y in the world, m), the handle ``radius`` m from it in the
        direction ``heading`` (rad, ccw from the world's x) at ``handle_z`` m above the
        floor; the grasp released.
        Call it between reads (control thread). DriverError without a door."""
        with self._lock:
            model, data = self.model, self._door_data()
            self._end_release()
            data.mocap_pos[self._door_mocap] = (hinge[0], hinge[1], 0.0)
            data.mocap_quat[self._door_mocap] = (math.cos(heading / 2), 0.0, 0.0,
                                                 math.sin(heading / 2))
            model.body_pos[self._door_grip] = (radius, 0.0, 0.0)
            model.geom_rgba[self._door_geoms, 3] = self._door_alpha  # shown from now on
            data.qpos[list(self._door_q)] = (0.0, handle_z)
            data.qvel[list(self._door_v)] = 0.0
            mujoco.mj_forward(model, data)
        logger.info("door placed: hinge at (%.3f, %.3f) m, handle %.3f m out at %.1f°, "
                    "%.3f m high", hinge[0], hinge[1], radius, math.degrees(heading), handle_z)

    def grasp(self) -> None:
        """The gripper closes on the handle where the flange is now: the grasp constraint
        (a ball joint, orientation free) engages with its anchor on the handle set to the
        flange's present position, so it starts with zero residual and drags nothing; how
        far the flange was from the handle's grip point then is :attr:`grasp_offset` (m:
        a hand that did not reach the handle grasps it all the same, through a lever).
        Call it between reads. DriverError without a door."""
        with self._lock:
            model, data = self.model, self._door_data()
            mujoco.mj_kinematics(model, data)
            flange = data.xpos[self._payload]
            grip = self._door_grip
            self.grasp_offset = float(np.linalg.norm(flange - data.xpos[grip]))
            model.eq_data[self._grasp, :6] = 0.0
            model.eq_data[self._grasp, 3:6] = data.xmat[grip].reshape(3, 3).T @ (
                flange - data.xpos[grip])
            self._end_release()
            data.eq_active[self._grasp] = 1
        logger.info("door grasped %.1f mm from the handle's axis point", 1e3 * self.grasp_offset)

    def release(self) -> None:
        """The gripper starts letting go of the handle, over the next :data:`RELEASE_S`
        s of simulated time (between reads; nothing while not grasped). DriverError
        without a door."""
        with self._lock:
            if self._door_data().eq_active[self._grasp] and self._release_steps < 0:
                self._release_steps = 0
                logger.info("door released")

    @property
    def releasing(self) -> bool:
        """The gripper is letting go of the handle (:meth:`release`)."""
        return self.has_door and self._release_steps >= 0

    def _release_step(self) -> None:
        """One physics step further into the release: the grasp softer, or off at its end."""
        model = self.model
        total = round(RELEASE_S / model.opt.timestep)
        self._release_steps += 1
        if self._release_steps >= total:
            self._end_release()
            return
        ratio = RELEASE_TIMECONST / GRASP_SOLREF[0]
        model.eq_solref[self._grasp, 0] = GRASP_SOLREF[0] * ratio ** (self._release_steps / total)

    def _end_release(self) -> None:
        """The grasp off and stiff again for the next one."""
        self.data.eq_active[self._grasp] = 0
        self.model.eq_solref[self._grasp] = GRASP_SOLREF
        self._release_steps = -1

    def door_state(self) -> DoorState:
        """The door now (after the last read). DriverError without a door."""
        model, data = self.model, self._door_data()
        angle = float(data.qpos[self._door_q[0]])
        if not data.eq_active[self._grasp] or self._release_steps >= 0:
            return DoorState(angle, 0.0, 0.0, False)
        grip = self._door_grip
        anchor = data.xpos[grip] + data.xmat[grip].reshape(3, 3) @ model.eq_data[self._grasp, 3:6]
        residual = float(np.linalg.norm(data.xpos[self._payload] - anchor))
        rows = (data.efc_type == mujoco.mjtConstraint.mjCNSTR_EQUALITY) & (
            data.efc_id == self._grasp)
        force = float(np.linalg.norm(data.efc_force[rows]))
        return DoorState(angle, force, residual, True)

    def _door_data(self) -> mujoco.MjData:
        if not self.options.door.enabled:
            raise DriverError("the scene has no door (mujoco.door.enabled is off)")
        return self.data

    def _reset_commands(self) -> None:
        n = len(self.joints)
        self._q_ref = np.zeros(n)
        self._v_ref = np.zeros(n)
        self._feedforward = np.zeros(n)
        self._integral = np.zeros(n)
        self._enable(np.zeros(n))

    def _enable(self, enabled: npt.NDArray[np.float64]) -> None:
        """Power stages on (1) or off (0) per joint: a drive that is off applies no force,
        neither its command nor its own feedback."""
        self._enabled = enabled
        scale = enabled * self._inv_gear
        bias = self.model.actuator_biasprm
        bias[self._act, 1] = -self._kp * scale
        bias[self._act, 2] = -self._kdamp * scale

    def _activate(self) -> None:
        data = self.data
        self._reset_commands()
        self._q_ref = data.qpos[self._qadr].copy()
        # bumpless: position drives take over the torque their brake was holding
        self._feedforward = np.where(self._kp > 0, data.qfrc_constraint[self._dadr], 0.0)
        self._enable((~self._torque_drive).astype(np.float64))
        self._set_brakes(self._torque_drive)
        self._commanded = False

    def _deactivate(self) -> None:
        self._brake_all()

    def _on_fault(self, event: FaultEvent) -> None:
        if self._data is not None:
            self._brake_all()

    def _reset_fault(self) -> None:
        if self._injected:
            raise DriverError(f"fault still present on {sorted(self._injected)}")
        data = self.data
        if not (np.all(np.isfinite(data.qpos)) and np.all(np.isfinite(data.qvel))):
            raise DriverError("simulation state is not finite")
        self._brake_all()
        self.step("brakes engaged, fault cleared")

    def _clock(self) -> float:
        return float(self._data.time) if self._data is not None else 0.0

    def _shutdown(self) -> None:
        for renderer in self._renderers.values():
            renderer.close()
        self._renderers.clear()
        self._model = self._data = None

    def _brake_all(self) -> None:
        """Drives off, every joint on its brake at its present position, commands dropped."""
        self._reset_commands()
        self._set_brakes(np.ones(len(self.joints), dtype=bool))
        self.data.ctrl[self._act] = 0.0

    def _set_brakes(self, on: npt.NDArray[np.bool_]) -> None:
        """Engage the brakes of the joints where ``on`` at their present position, release
        the others."""
        model, data = self.model, self.data
        model.eq_data[self._brake, 0] = data.qpos[self._qadr] - self._qpos0
        data.eq_active[self._brake] = on

    # -- fault injection (the contract suite provokes faults through it) -------------
    def inject_fault(self, joint: str, cause: str = "injected fault", code: int = 0) -> None:
        """Make ``joint`` report a fault (JointStatus.FAULT) until cleared; drives the
        backend to FAULT."""
        if joint not in self.joint_names:
            raise ValueError(f"unknown joint {joint!r}")
        t = float(self._data.time) if self._data is not None else 0.0
        event = FaultEvent(joint, cause, code, t, frozenset((FaultKind.INJECTED,)))
        self._injected[joint] = event
        self.fault(event)

    def clear_injected_fault(self) -> None:
        """Remove every injected fault's cause; ``reset_fault`` then succeeds."""
        self._injected.clear()

    # -- cyclic exchange -------------------------------------------------------------
    def _read(self) -> Snapshot:
        with self._lock:
            t_end = self.data.time + self.substeps * self.model.opt.timestep
            self._step_period()
            self._check_state(t_end)
            return self._snapshot()

    def _step_period(self) -> None:
        """Advance one control period. The drive laws run inside MuJoCo at every physics
        step: each actuator is an affine servo, force = ctrl − kp·q − kd·q̇ (saturated at
        the effort limit), with ctrl = offset + kp·q_ref + kv·v_ref (+ the velocity drive's
        integral term, updated once per period); the physics steps run in C."""
        model, data = self.model, self.data
        data.ctrl[self._act] = self._enabled * self._inv_gear * (
            self._feedforward + self._kp * self._q_ref + self._kv * self._v_ref
            + self._ki * self._integral)
        if self._dist_dof.size or self.releasing:
            for _ in range(self.substeps):
                self._apply_disturbance()
                if self.releasing:
                    self._release_step()
                mujoco.mj_step(model, data)
        else:
            mujoco.mj_step(model, data, nstep=self.substeps)
        if self._ki.any():
            period = self.substeps * model.opt.timestep
            self._integral += period * (self._v_ref - data.qvel[self._dadr])
            np.clip(self._integral, -self._integral_max, self._integral_max,
                    out=self._integral)

    def _apply_disturbance(self) -> None:
        """Disturbance torques amplitude·sin(ω t) at the present sim time."""
        data = self.data
        data.qfrc_applied[self._dist_dof] = self._dist_amp * np.sin(self._dist_omega * data.time)

    def _warning_count(self) -> int:
        return sum(int(self.data.warning[w].number) for w in _BAD_STATE_WARNINGS)

    def _check_state(self, t_end: float) -> None:
        """Fault when the simulation blew up. MuJoCo then resets its state to the model's
        reference pose; time continues from ``t_end`` and odometry from where it was."""
        data = self.data
        count = self._warning_count()
        finite = bool(np.all(np.isfinite(data.qpos)) and np.all(np.isfinite(data.qvel)))
        if count == self._bad_warnings and finite:
            return
        self._bad_warnings = count
        data.time = t_end
        q = data.qpos[self._qadr]
        self._odometry.reset(float(q[self.wheels[0]]), float(q[self.wheels[1]]),
                             self._odometry.pose)
        self.fault(FaultEvent("", "simulation state not finite (diverged)", 0, t_end,
                              frozenset((FaultKind.DIVERGED,))))

    def _snapshot(self) -> Snapshot:
        data = self.data
        q = data.qpos[self._qadr]
        odometry = self._odometry.update(float(q[self.wheels[0]]), float(q[self.wheels[1]]))
        return Snapshot(
            t=float(data.time),
            position=q,
            velocity=data.qvel[self._dadr],
            effort=data.qfrc_actuator[self._dadr],
            status=self._status(),
            odometry=odometry,
            true_pose=self._true_pose(),
        )

    def _status(self) -> npt.NDArray[np.int32]:
        status = np.zeros(len(self.joints), dtype=np.int32)
        if self.state is LifecycleState.ACTIVE:
            return status
        status |= JointStatus.NOT_ENABLED
        fault = self.last_fault
        if self.state is LifecycleState.FAULT and fault is not None and not fault.joint:
            status |= JointStatus.FAULT
        for joint in self._injected:
            status[self.joint_names.index(joint)] |= JointStatus.FAULT
        return status

    def _true_pose(self) -> Pose2D:
        p = self.data.qpos[self._base_qadr:self._base_qadr + 7]
        w, x, y, z = p[3:7]
        yaw = math.atan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))
        return Pose2D(float(p[0]), float(p[1]), yaw)

    def _write(self, command: Command) -> None:
        with self._lock:
            for i, joint in enumerate(self.joints):
                jc = command[joint.name]
                value = jc.setpoint(joint.mode)
                if joint.mode is DriveMode.EFFORT:
                    self._feedforward[i] = value
                    continue
                reference = self._q_ref if joint.mode is DriveMode.POSITION else self._v_ref
                reference[i], self._feedforward[i] = value, jc.effort_offset or 0.0
            if not self._commanded and self._torque_drive.any():
                self._enable(np.ones(len(self.joints)))
                self._set_brakes(np.zeros(len(self.joints), dtype=bool))
            self._commanded = True

    # -- pictures (off the control path) ---------------------------------------------
    def render(self, width: int = 640, height: int = 480,
               camera: str = "overview") -> npt.NDArray[np.uint8]:
        """An RGB image (height × width × 3, uint8) of the present state, offscreen.

        Needs an OpenGL context (``MUJOCO_GL=egl`` headless); call it from one thread.
        """
        key = (width, height)
        renderer = self._renderers.get(key)
        if renderer is None:
            renderer = self._renderers[key] = mujoco.Renderer(self.model, height, width)
        with self._lock:
            renderer.update_scene(self.data, camera=camera)
        return np.asarray(renderer.render(), dtype=np.uint8)

    def open_viewer(self) -> Any:
        """Open MuJoCo's passive viewer on the simulation (needs a display); call the
        returned handle's ``sync()`` after each ``read()`` from the same thread."""
        import mujoco.viewer

        return mujoco.viewer.launch_passive(self.model, self.data)


def _actuator_of(model: mujoco.MjModel, joint: str) -> int:
    """The id of the single actuator driving ``joint``."""
    jid = model.joint(joint).id
    found = [a for a in range(model.nu)
             if model.actuator_trntype[a] == mujoco.mjtTrn.mjTRN_JOINT
             and model.actuator_trnid[a, 0] == jid]
    if len(found) != 1:
        raise DriverError(f"joint {joint!r}: expected one actuator, found {len(found)}")
    return found[0]


def _check_options(joints: Sequence[JointSpec], options: MujocoOptions) -> None:
    """Raise ValueError on options that do not fit the joints."""
    if not options.model:
        raise ValueError("no robot description (MujocoOptions.model) given")
    names = {j.name for j in joints}
    p = options.perturbations
    keyed: dict[str, Mapping[str, object]] = {
        "initial_positions": options.initial_positions, "friction_loss": p.friction_loss,
        "damping": p.damping, "armature": p.armature, "disturbance": p.disturbance}
    for what, keys in keyed.items():  # gains may name more joints than the driver has
        unknown = set(keys) - names
        if unknown:
            raise ValueError(f"{what}: unknown joint(s) {sorted(unknown)}")
    for j in joints:
        g = options.gains.get(j.name, DriveGains())
        if j.mode is DriveMode.POSITION and g.kp <= 0:
            raise ValueError(f"joint {j.name!r}: a position drive needs kp > 0")
        if j.mode is DriveMode.VELOCITY and g.kv <= 0:
            raise ValueError(f"joint {j.name!r}: a velocity drive needs kv > 0")


def stop_engine_timers() -> bool:
    """Clear MuJoCo's timer callback ``mjcb_time`` (idempotent); True once it is clear.

    MuJoCo 4 installs a default timer that reads the clock about 80 times per physics step
    for the ``mjData.timer`` profile, which nothing here reads. Where a clock read is a
    system call (a User-Mode-Linux guest has no vDSO: ~45 us each) it made 50 steps take
    61 ms instead of 1.8 ms. The Python bindings cannot clear a callback they did not set,
    so the library's global is written through ctypes; a library without the symbol keeps
    its timer (logged)."""
    try:
        library = next(Path(mujoco.__file__).parent.glob("libmujoco.so*"))
        callback = ctypes.c_void_p.in_dll(ctypes.CDLL(str(library)), "mjcb_time")
    except (StopIteration, OSError, ValueError) as exc:
        logger.info("MuJoCo's engine timers stay on (%s)", exc)
        return False
    callback.value = None
    return True


def _build_model(options: MujocoOptions, joints: Sequence[str]) -> mujoco.MjModel:
    """Load the file, add a brake per joint and apply the perturbations; compile."""
    try:
        spec = mujoco.MjSpec.from_file(options.model)
        missing = [n for n in joints if spec.joint(n) is None]
        if missing:
            raise DriverError(f"{options.model}: no joint(s) {missing}")
        for name in joints:
            spec.add_equality(name=f"brake_{name}", type=mujoco.mjtEq.mjEQ_JOINT, name1=name,
                              active=False, solref=BRAKE_SOLREF, solimp=BRAKE_SOLIMP)
        p = options.perturbations
        for name, value in p.friction_loss.items():
            spec.joint(name).frictionloss += value
        for name, value in p.damping.items():
            joint = spec.joint(name)
            joint.damping = joint.damping + np.array([value, 0.0, 0.0])
        for name, value in p.armature.items():
            spec.joint(name).armature += value
        spec.body("payload").mass = p.payload_mass
        if options.door.enabled:
            _add_door(spec, options.door)
        return spec.compile()
    except (ValueError, mujoco.FatalError) as exc:
        raise DriverError(f"cannot load {options.model}: {exc}") from exc


def _add_door(spec: mujoco.MjSpec, door: DoorOptions) -> None:
    """The door, a tree of its own: a mocap frame on the floor (placed at run time), the
    leaf on a vertical hinge through the frame's origin (the leaf along the frame's x),
    the handle's grip sliding freely along a vertical bar, and the grasp constraint between
    the flange (body ``payload``) and the grip, off. No geom of it collides with anything;
    all are transparent (not drawn) until the door is first placed."""
    inner, outer, thick, bottom, top = DOOR_LEAF
    size = np.array([outer - inner, thick, top - bottom])
    centre = [(inner + outer) / 2, DOOR_STANDOFF, (bottom + top) / 2]
    frame = spec.worldbody.add_body(name="door_frame", mocap=True)
    sq = size ** 2
    leaf = frame.add_body(name="door_leaf", mass=door.mass, ipos=centre, explicitinertial=True,
                          inertia=door.mass / 12 * np.array([sq[1] + sq[2], sq[0] + sq[2],
                                                             sq[0] + sq[1]]))
    leaf.add_joint(name="door_hinge", type=mujoco.mjtJoint.mjJNT_HINGE, axis=[0, 0, 1],
                   frictionloss=door.hinge_friction, stiffness=[door.stiffness, 0, 0],
                   springref=0.0, damping=[door.damping, 0, 0])
    invisible = {"contype": 0, "conaffinity": 0}
    leaf.add_geom(name="door_leaf_geom", type=mujoco.mjtGeom.mjGEOM_BOX, pos=centre,
                  size=size / 2, rgba=[0.62, 0.45, 0.28, 0.0], **invisible)
    grip = leaf.add_body(name="door_grip", mass=GRIP_MASS, ipos=[0, 0, 0],
                         inertia=[1e-4, 1e-4, 1e-4], explicitinertial=True, gravcomp=1.0)
    grip.add_joint(name="door_grip_slide", type=mujoco.mjtJoint.mjJNT_SLIDE, axis=[0, 0, 1])
    radius, half = DOOR_BAR
    metal = [0.85, 0.80, 0.55, 0.0]
    grip.add_geom(name="door_handle_bar", type=mujoco.mjtGeom.mjGEOM_CYLINDER,
                  size=[radius, half, 0], rgba=metal, **invisible)
    for z in (-0.8 * half, 0.8 * half):
        grip.add_geom(type=mujoco.mjtGeom.mjGEOM_BOX, pos=[0, DOOR_STANDOFF / 2, z],
                      size=[radius, DOOR_STANDOFF / 2, radius], rgba=metal, **invisible)
    spec.add_equality(name="door_grasp", type=mujoco.mjtEq.mjEQ_CONNECT,
                      objtype=mujoco.mjtObj.mjOBJ_BODY, name1="payload", name2="door_grip",
                      active=False, solref=GRASP_SOLREF)
