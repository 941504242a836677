"""Law (73): its terms and their mapping onto the drives against hand-computed values."""

from __future__ import annotations

import math

import numpy as np
import pytest

from drivers.base import DriveMode, JointRole, JointSpec, Pose2D, Snapshot
from wmmd.control.options import JointGains, TrackingOptions, drive_gains
from wmmd.control.tracking import (
    FnnEkf,
    LawController,
    ModelTerms,
    make_controller,
)
from wmmd.fnn import FnnConfig
from wmmd.plan.moves import BaseRef, Sample

NAMES = ["wheel_l", "wheel_r"] + [f"arm_{i}" for i in range(1, 7)]
JOINTS = [JointSpec(n, DriveMode.VELOCITY, -math.inf, math.inf, 10.0, 20.0, role)
          for n, role in zip(NAMES[:2], (JointRole.WHEEL_LEFT, JointRole.WHEEL_RIGHT), strict=True)]
JOINTS += [JointSpec(n, DriveMode.POSITION, -2.9, 2.9, 1.26, 100.0, JointRole.ARM)
           for n in NAMES[2:]]
GAINS = {n: JointGains(kp=6.0, lam=2.0, kd=0.5, d=0.4, delta=0.5, fnn_limit=3.0)
         for n in NAMES[:2]}
GAINS |= {n: JointGains(kp=50.0, lam=20.0, kd=2.0, d=1.0, delta=0.2, fnn_limit=4.0)
          for n in NAMES[2:]}
GRAVITY = np.array([10.0, -20.0, 5.0, 0.0, 1.0, 0.0])
INERTIA = np.array([0.4, 0.4, 0.7, 1.9, 0.45, 0.15, 0.1, 0.1])  # kg·m²


def controller(kind: str, **opts: object) -> LawController:
    options = TrackingOptions(gains=GAINS, kind=kind, **opts)  # type: ignore[arg-type]
    terms = ModelTerms(gravity=lambda q: GRAVITY, inverse_dynamics=None)
    return make_controller(JOINTS, options, terms, (0.1, 0.5), "digest",
                           inertia=INERTIA, period_s=0.02)


def learner(kind: str, **opts: object) -> FnnEkf:
    c = controller(kind, **opts)
    assert isinstance(c, FnnEkf)
    return c


def state(effort: float = 0.0) -> Snapshot:
    q = np.array([1.0, 2.0, 0.10, 0.20, 0.30, 0.0, 0.0, 0.0])
    v = np.array([0.5, 0.5, 0.10, 0.0, -0.05, 0.0, 0.0, 0.0])
    return Snapshot(0.0, q, v, np.full(8, effort), np.zeros(8, dtype=np.int32), Pose2D())


REF = Sample(q=np.array([1.1, 1.9, 0.11, 0.20, 0.25, 0.0, 0.0, 0.0]),
             v=np.array([0.6, 0.4, 0.20, 0.0, -0.10, 0.0, 0.0, 0.0]),
             a=np.array([0.0, 0.0, 0.50, 0.0, 0.0, 0.0, 0.0, 0.0]))


def test_drive_gains_realise_kp_xi() -> None:
    g = drive_gains(JOINTS, GAINS)
    assert g["arm_1"] == (50.0 * 20.0, 50.0)  # stiffness K_P·Λ, damping K_P
    assert g["wheel_l"] == (6.0, 0.0)  # gain K_P on the rate error, no integral
    with_i = drive_gains(JOINTS, GAINS | {"wheel_r": JointGains(kp=6.0, ki=30.0)})
    assert with_i["wheel_r"] == (6.0, 30.0)  # a PI when configured


def test_pd_terms_by_hand() -> None:
    out = controller("pd").update(state(), REF, 0.02)
    # arm_1: v_d = 0.2 + 20·(0.11 − 0.10) = 0.4; ξ = 0.4 − 0.1 = 0.3; v̇_d = 0.5 + 20·0.1 = 2.5
    # robust = 1.0·sat(0.3/0.2) = 1.0; K_D v̇_d = 5.0; servo feed-forward K_P q̇_ref = 10.0
    assert out.setpoint[2] == pytest.approx(0.11)
    assert out.terms["robust"][2] == pytest.approx(1.0)
    assert out.terms["feedforward"][2] == pytest.approx(5.0)
    assert out.effort_offset[2] == pytest.approx(10.0 + 5.0 + 1.0)
    assert out.terms["feedback"][2] == pytest.approx(50.0 * 0.3)
    # arm_3: v_d = −0.1 + 20·(0.25 − 0.30) = −1.1; ξ = −1.05; robust saturates at −1.0
    assert out.terms["robust"][4] == pytest.approx(-1.0)
    assert out.effort_offset[4] == pytest.approx(50.0 * -0.1 + 2.0 * (0.0 + 20.0 * -0.05) - 1.0)
    # wheel_l (no base path): v_d = 0.6 + 2·(1.1 − 1.0) = 0.8 is the velocity setpoint;
    # ξ = 0.3, robust = 0.4·sat(0.6) = 0.24, K_D v̇_d = 0.5·(0 + 2·0.1) = 0.1
    assert out.setpoint[0] == pytest.approx(0.8)
    assert out.effort_offset[0] == pytest.approx(0.24 + 0.1)


def test_position_drive_plus_offset_is_exactly_kp_xi() -> None:
    snap = state()
    out = controller("pd").update(snap, REF, 0.02)
    stiffness, damping = drive_gains(JOINTS, GAINS)["arm_1"]
    i = 2
    drive = stiffness * (out.setpoint[i] - snap.position[i]) - damping * snap.velocity[i]
    servo_ff = 50.0 * REF.v[i]
    assert drive + servo_ff == pytest.approx(out.terms["feedback"][i])


def test_pd_gravity_adds_the_nominal_gravity() -> None:
    pd = controller("pd").update(state(), REF, 0.02)
    pdg = controller("pd_gravity").update(state(), REF, 0.02)
    assert pdg.effort_offset[2:] - pd.effort_offset[2:] == pytest.approx(GRAVITY)
    assert pdg.effort_offset[:2] == pytest.approx(pd.effort_offset[:2])


def test_base_pose_tracking_by_hand() -> None:
    """Kanayama: base at the origin heading +x, reference 0.1 m ahead and 0.05 m left."""
    ref = Sample(REF.q, REF.v, REF.a, base=BaseRef(0.1, 0.05, 0.0, 0.2, 0.1))
    out = controller("pd").update(state(), ref, 0.02)
    v = 0.2 * 1.0 + 1.0 * 0.1  # v_r cos e_θ + k_x e_x
    w = 0.1 + 0.2 * (4.0 * 0.05 + 2.0 * 0.0)  # ω_r + v_r (k_y e_y + k_θ sin e_θ)
    assert out.setpoint[0] == pytest.approx((v - 0.25 * w) / 0.1)
    assert out.setpoint[1] == pytest.approx((v + 0.25 * w) / 0.1)


def test_torques_clipped_to_the_effort_limits() -> None:
    big = Sample(REF.q, REF.v * 100.0, REF.a * 100.0)
    out = controller("pd").update(state(), big, 0.02)
    assert np.all(np.abs(out.effort_offset[2:]) <= 100.0)
    assert np.all(np.abs(out.effort_offset[:2]) <= 20.0)


def test_fnn_output_bounded_and_learning_counted() -> None:
    c = learner("fnn_ekf", fnn=FnnConfig(e_max=0.1, e_min=0.01))
    for _ in range(30):  # a large, constant torque to learn: the FNN saturates at its bound
        out = c.update(state(effort=50.0), REF, 0.02)
    assert c.fnn is not None and c.fnn.rules >= 1
    assert np.all(np.abs(out.terms["fnn"]) <= np.array([3.0] * 2 + [4.0] * 6) + 1e-12)
    assert np.abs(out.terms["fnn"]).max() > 0.0
    assert c.fallbacks == 0


def test_rejected_update_falls_back_to_feedback() -> None:
    c = learner("fnn_ekf")
    c.update(state(), REF, 0.02)
    nan = state(effort=float("nan"))
    out = c.update(nan, REF, 0.02)
    assert c.fallbacks == 1
    assert np.all(out.terms["fnn"] == 0.0)
    assert np.all(np.isfinite(out.effort_offset))


def test_paper_inputs_hold_no_joint_position() -> None:
    paper = learner("fnn_ekf_paper")
    ours = learner("fnn_ekf")
    assert paper.fnn is not None and ours.fnn is not None
    assert paper.fnn.n_inputs == 24
    assert ours.fnn.n_inputs == 30
    assert not any(n.startswith("q.") for n in paper.fnn.input_names)



def test_robust_term_that_would_chatter_is_refused() -> None:
    """d·T/(δ·λ) ≥ 2: arm_6 (λ = 0.1 kg·m²) with d = 4 N·m needs δ > 0.4 rad/s."""
    gains = GAINS | {"arm_6": JointGains(kp=50.0, lam=20.0, d=4.0, delta=0.2, fnn_limit=4.0)}
    options = TrackingOptions(gains=gains, kind="pd")
    terms = ModelTerms(gravity=lambda q: GRAVITY, inverse_dynamics=None)
    with pytest.raises(ValueError, match=r"controller.gains.arm_6.delta: d·T/\(δ·λ\) = 4.00 ≥ 2"):
        make_controller(JOINTS, options, terms, (0.1, 0.5), "d", inertia=INERTIA,
                        period_s=0.02)


def test_retune_keeps_the_network_and_refuses_what_it_cannot_take() -> None:
    c = learner("fnn_ekf")
    c.update(state(effort=5.0), REF, 0.02)
    c.update(state(effort=5.0), REF, 0.02)
    network = c.fnn
    c.retune(TrackingOptions(gains=GAINS | {"arm_1": JointGains(
        kp=50.0, lam=20.0, kd=2.0, d=3.0, delta=0.3, fnn_limit=4.0)}, kind="fnn_ekf"))
    assert c.d[2] == 3.0 and c.fnn is network
    before = c.d.copy()
    for bad, message in (
            (GAINS | {"arm_1": JointGains(kp=51.0, lam=20.0, fnn_limit=4.0)}, "kp, lam and ki"),
            (GAINS | {"arm_6": JointGains(kp=50.0, lam=20.0, d=19.0, delta=0.2,
                                          fnn_limit=4.0)}, "arm_6.delta")):
        with pytest.raises(ValueError, match=message):
            c.retune(TrackingOptions(gains=bad, kind="fnn_ekf"))
        assert np.array_equal(c.d, before)


def test_fnn_kinds_need_a_bound() -> None:
    gains = GAINS | {"arm_2": JointGains(kp=50.0, lam=20.0)}
    with pytest.raises(ValueError, match=r"controller\.gains\.arm_2\.fnn_limit"):
        make_controller(JOINTS, TrackingOptions(gains=gains, kind="fnn_ekf"),
                        ModelTerms(gravity=lambda q: GRAVITY, inverse_dynamics=None),
                        (0.1, 0.5), "d", inertia=INERTIA, period_s=0.02)


def test_fnn_bound_is_declared_for_the_supervisor() -> None:
    out = controller("fnn_ekf").update(state(), REF, 0.02)
    assert np.array_equal(out.bounds["fnn"], np.array([3.0] * 2 + [4.0] * 6))
    assert controller("pd").update(state(), REF, 0.02).bounds == {}


def test_learning_pairs_never_span_a_gap() -> None:
    """After a gap (a hold, a fault) the first cycle only predicts: no stale pair learnt."""
    c = learner("fnn_ekf")
    c.update(state(effort=5.0), REF, 0.02)
    assert c.fnn is not None
    samples = c.fnn.stats()["samples"]
    later = state(effort=5.0)
    gap = Snapshot(1.0, later.position, later.velocity, later.effort, later.status,
                   later.odometry)
    c.update(gap, REF, 0.02)
    assert c.fnn.stats()["samples"] == samples


def test_one_class_per_kind_and_its_capabilities_declared() -> None:
    """Each controller.kind builds its own class; every kind is Retunable, the FNN kinds
    are Learning (a network and its statistics), the others are not."""
    from typing import get_args

    from wmmd.control.base import Learning, Retunable, learning_stats
    from wmmd.control.options import Kind
    from wmmd.control.tracking import CONTROLLERS

    assert set(CONTROLLERS) == set(get_args(Kind))
    for kind in ("pd", "pd_gravity", "fnn_ekf", "fnn_ekf_paper"):
        c = controller(kind)
        assert type(c) is CONTROLLERS[kind] and c.name == kind
        assert isinstance(c, Retunable)
        assert isinstance(c, Learning) is kind.startswith("fnn")
        assert (learning_stats(c) != {}) is kind.startswith("fnn")


def test_the_model_kinds_need_inverse_dynamics() -> None:
    for kind in ("fnn_ekf_ff", "computed_torque"):
        with pytest.raises(ValueError, match=f"controller.kind {kind} needs the model's inverse"):
            controller(kind)


def test_the_bench_finds_the_arm_columns_by_role() -> None:
    from wmmd.bench.tracking import arm_columns

    assert arm_columns(JOINTS) == slice(2, 8)
    with pytest.raises(ValueError, match="not contiguous"):
        arm_columns([JOINTS[2], JOINTS[0], *JOINTS[3:], JOINTS[1]])
