# Test configuration of the end-to-end run: one waypoint, reached well within 5 s.
backend: mujoco
autostart: true
task: reach
robot:
  model: sim/models/wmm.xml
  joints:
    - {name: wheel_l, role: wheel_left, mode: velocity, velocity_max: 10.0, effort_max: 20.0, acceleration_max: 5.0, jerk_max: 20.0}
    - {name: wheel_r, role: wheel_right, mode: velocity, velocity_max: 10.0, effort_max: 20.0, acceleration_max: 5.0, jerk_max: 20.0}
    - {name: arm_1, role: arm, mode: position, position_min: -2.947, position_max: 2.947, velocity_max: 1.26, effort_max: 370.0, acceleration_max: 2.0, jerk_max: 10.0}
    - {name: arm_2, role: arm, mode: position, position_min: -2.947, position_max: 2.947, velocity_max: 1.26, effort_max: 370.0, acceleration_max: 2.0, jerk_max: 10.0}
    - {name: arm_3, role: arm, mode: position, position_min: -2.694, position_max: 2.694, velocity_max: 1.26, effort_max: 176.0, acceleration_max: 2.0, jerk_max: 10.0}
    - {name: arm_4, role: arm, mode: position, position_min: -2.947, position_max: 2.947, velocity_max: 1.26, effort_max: 176.0, acceleration_max: 2.0, jerk_max: 10.0}
    - {name: arm_5, role: arm, mode: position, position_min: -2.947, position_max: 2.947, velocity_max: 1.26, effort_max: 41.6, acceleration_max: 2.0, jerk_max: 10.0}
    - {name: arm_6, role: arm, mode: position, position_min: -2.947, position_max: 2.947, velocity_max: 1.26, effort_max: 20.1, acceleration_max: 2.0, jerk_max: 10.0}
controller:
  kind: pd_gravity
  gains:
    wheel_l: {kp: 6.0, lam: 2.0, d: 0.5, delta: 0.5}
    wheel_r: {kp: 6.0, lam: 2.0, d: 0.5, delta: 0.5}
    arm_1: {kp: 60.0, lam: 33.3, d: 2.0, delta: 0.2}
    arm_2: {kp: 60.0, lam: 33.3, d: 2.0, delta: 0.2}
    arm_3: {kp: 30.0, lam: 33.3, d: 1.0, delta: 0.2}
    arm_4: {kp: 15.0, lam: 33.3, d: 1.0, delta: 0.2}
    arm_5: {kp: 3.5, lam: 28.6, d: 0.3, delta: 0.2}
    arm_6: {kp: 3.0, lam: 26.7, d: 0.2, delta: 0.2}
tasks:
  reach:
    dwell_s: 0.0
    waypoints:
      - {arm_1: 0.5, arm_2: 0.4, arm_3: 0.9, arm_4: -0.3, arm_5: 0.6, arm_6: 0.7,
         wheel_l: 2.0, wheel_r: 2.0}
mujoco:
  perturbations:
    friction_loss: {arm_1: 2.0, arm_2: 2.0}
    payload_mass: 1.0
