"""Options of the controllers (``controller`` in ``wmmd.yaml``): which law runs and its gains.

Imports only the standard library, the driver interface and the FNN's own options, so
that loading a configuration does not load the controllers (Ruckig, the network).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Literal

from drivers.base import DriveMode, JointSpec
from wmmd.fnn.config import FnnConfig

Kind = Literal["pd", "pd_gravity", "fnn_ekf", "fnn_ekf_paper", "fnn_ekf_ff", "computed_torque"]


@dataclass(frozen=True)
class JointGains:
    """Gains of law (73) for one joint."""

    kp: float = field(metadata={"doc": "K_P: velocity-error gain", "unit": "N·m·s/rad",
                                "min": 0.0})
    lam: float = field(default=0.0, metadata={
        "doc": "Λ: position feedback of the kinematic layer", "unit": "1/s", "min": 0.0})
    kd: float = field(default=0.0, metadata={
        "doc": "K_D: its K_D·v̇_d part as feed-forward", "unit": "N·m·s²/rad", "min": 0.0})
    ki: float = field(default=0.0, metadata={
        "doc": "velocity drives: integral gain of the drive's PI on the rate error (0: the "
               "drive realises K_P ξ exactly)", "unit": "N·m/rad", "min": 0.0})
    d: float = field(default=0.0, metadata={
        "doc": "robust gain (bound on the approximation error and disturbance)",
        "unit": "N·m", "min": 0.0})
    delta: float = field(default=0.1, metadata={
        "doc": "boundary layer of sat(ξ/δ)", "unit": "rad/s", "min": 1e-6})
    fnn_limit: float = field(default=0.0, metadata={
        "doc": "bound on the FNN torque", "unit": "N·m", "min": 0.0})


@dataclass(frozen=True)
class BaseTrackingOptions:
    """Kanayama pose-tracking gains of the platform's kinematic layer."""

    k_x: float = field(default=1.0, metadata={
        "doc": "along-track gain", "unit": "1/s", "min": 0.0})
    k_y: float = field(default=4.0, metadata={
        "doc": "cross-track gain", "unit": "1/m²", "min": 0.0})
    k_theta: float = field(default=2.0, metadata={
        "doc": "heading gain", "unit": "1/m", "min": 0.0})


@dataclass(frozen=True)
class TrackingOptions:
    """Which controller runs; law (73)'s gains per joint, base tracking, the network."""

    gains: dict[str, JointGains] = field(metadata={"doc": "gains by joint name"})
    kind: Kind = field(default="fnn_ekf", metadata={
        "doc": "pd | pd_gravity | fnn_ekf | fnn_ekf_paper | fnn_ekf_ff | computed_torque "
               "(see docs/tracking.md)"})
    base: BaseTrackingOptions = field(default_factory=BaseTrackingOptions, metadata={
        "doc": "platform pose tracking"})
    fnn: FnnConfig = field(default_factory=FnnConfig, metadata={
        "doc": "the FNN's thresholds and filters (docs/fnn.md)"})
    learn: bool = field(default=True, metadata={"doc": "learn online every cycle"})


def drive_gains(joints: Sequence[JointSpec], gains: Mapping[str, JointGains]
                ) -> dict[str, tuple[float, float]]:
    """Each drive's own loop gains that realise K_P ξ exactly.

    Position drives: (stiffness K_P·Λ in N·m/rad, damping K_P in N·m·s/rad); velocity
    drives: (gain K_P on the rate error, the configured integral gain, 0 by default);
    torque drives: none."""
    out: dict[str, tuple[float, float]] = {}
    for j in joints:
        g = gains[j.name]
        if j.mode is DriveMode.POSITION:
            out[j.name] = (g.kp * g.lam, g.kp)
        elif j.mode is DriveMode.VELOCITY:
            out[j.name] = (g.kp, g.ki)
    return out
