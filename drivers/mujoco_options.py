"""Options of the MuJoCo backend (``mujoco`` in ``wmmd.yaml``): drive models, the
perturbations of the simulated truth and the door of the open-door task.

Imports only the standard library, so that loading a configuration does not load MuJoCo.
"""

from __future__ import annotations

from dataclasses import dataclass, field


@dataclass(frozen=True, slots=True)
class DriveGains:
    """Servo gains of one simulated drive (the ones its mode does not use are ignored)."""

    kp: float = field(default=0.0, metadata={
        "doc": "position servo: stiffness", "unit": "N·m/rad", "min": 0.0})
    kd: float = field(default=0.0, metadata={
        "doc": "position servo: damping", "unit": "N·m·s/rad", "min": 0.0})
    kv: float = field(default=0.0, metadata={
        "doc": "velocity servo: proportional gain", "unit": "N·m·s/rad", "min": 0.0})
    ki: float = field(default=0.0, metadata={
        "doc": "velocity servo: integral gain", "unit": "N·m/rad", "min": 0.0})


@dataclass(frozen=True, slots=True)
class Disturbance:
    """A disturbance torque ``amplitude · sin(omega · t)`` on one joint, t the sim time."""

    amplitude: float = field(default=0.0, metadata={"doc": "amplitude", "unit": "N·m"})
    omega: float = field(default=0.0, metadata={"doc": "angular frequency", "unit": "rad/s"})


@dataclass(frozen=True, slots=True)
class Perturbations:
    """How the simulated truth differs from the file (and so from the nominal model)."""

    friction_loss: dict[str, float] = field(default_factory=dict, metadata={
        "doc": "dry friction per joint", "unit": "N·m", "min": 0.0})
    damping: dict[str, float] = field(default_factory=dict, metadata={
        "doc": "viscous damping added per joint", "unit": "N·m·s/rad", "min": 0.0})
    armature: dict[str, float] = field(default_factory=dict, metadata={
        "doc": "rotor inertia added per joint", "unit": "kg·m²", "min": 0.0})
    payload_mass: float = field(default=0.0, metadata={
        "doc": "point mass at the flange", "unit": "kg", "min": 0.0})
    disturbance: dict[str, Disturbance] = field(default_factory=dict, metadata={
        "doc": "disturbance torque per joint"})


@dataclass(frozen=True, slots=True)
class DoorOptions:
    """The hinged door of the open-door task, in the simulation only (docs/tracking.md,
    "The door"): a leaf on a vertical hinge with dry friction, a closing spring and
    damping, and a vertical handle bar the gripper holds during the pull."""

    enabled: bool = field(default=True, metadata={
        "doc": "add the door to the scene (off: the robot alone, the scene before the door)"})
    mass: float = field(default=5.0, metadata={
        "doc": "mass of the leaf (a uniform box 0.45 × 0.03 × 1.2 m)", "unit": "kg",
        "min": 0.01})
    hinge_friction: float = field(default=2.0, metadata={
        "doc": "dry friction of the hinge", "unit": "N·m", "min": 0.0})
    stiffness: float = field(default=5.0, metadata={
        "doc": "closing spring of the hinge (torque per angle opened)", "unit": "N·m/rad",
        "min": 0.0})
    damping: float = field(default=1.0, metadata={
        "doc": "viscous damping of the hinge", "unit": "N·m·s/rad", "min": 0.0})


@dataclass(frozen=True, slots=True)
class MujocoOptions:
    """Options of the MuJoCo backend."""

    model: str = field(default="", metadata={
        "doc": "MJCF robot description (the daemon sets it from robot.model)"})
    period: float = field(default=0.02, metadata={
        "doc": "control period: simulated time advanced per read (a multiple of the "
               "model's timestep)", "unit": "s", "min": 1e-4})
    gains: dict[str, DriveGains] = field(default_factory=dict, metadata={
        "doc": "servo gains per joint (the daemon derives them from controller.gains)"})
    initial_positions: dict[str, float] = field(default_factory=dict, metadata={
        "doc": "joint positions at configure (others at the file's zero)", "unit": "rad"})
    perturbations: Perturbations = field(default_factory=Perturbations, metadata={
        "doc": "perturbations of the simulated truth"})
    door: DoorOptions = field(default_factory=DoorOptions, metadata={
        "doc": "the door the open-door task opens (simulation only)"})
