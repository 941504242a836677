# wmmd default configuration: the daemon on the MuJoCo backend (the demo).
# Every key is documented in docs/configuration.md; units are SI
# (m, s, rad, rad/s, N·m). `wmmd check-config config/wmmd.yaml` validates a file.

backend: mujoco          # mujoco: the simulated WMM (sim/models/wmm.xml)
autostart: true          # demo: start `task` at once (the service's configuration keeps it off)
task: open_door          # the task autostart runs: the paper's open-door task (Table 1)
laps: 3                  # autostart runs it three times back to back (the FNN keeps learning)

loop:
  period_s: 0.02         # 20 ms control cycle
  switch_interval_s: 0.0002   # interpreter lock hand-over; see docs/loop.md
  stats_window: 8192     # cycles kept for p50/p99 (bounded memory, cheap percentiles)
  gc_collect_every: 1    # young-generation collection after every cycle's write

robot:
  model: sim/models/wmm.xml
  wheel_radius: 0.10     # m (as in the model)
  track: 0.50            # m (as in the model)
  joints:
    # role (required): wheel_left / wheel_right (the base's drive wheels: odometry and base
    # paths) or arm; never inferred from the name.
    # Wheels: velocity drives (CiA 402 cyclic synchronous velocity + torque offset).
    # 10 rad/s at r = 0.10 m is 1.0 m/s of base speed.
    - {name: wheel_l, role: wheel_left, mode: velocity, velocity_max: 10.0,
       effort_max: 20.0, acceleration_max: 5.0, jerk_max: 20.0}
    - {name: wheel_r, role: wheel_right, mode: velocity, velocity_max: 10.0,
       effort_max: 20.0, acceleration_max: 5.0, jerk_max: 20.0}
    # LWA4P modules: position drives (interpolated position mode + torque offset 0x60B2).
    # Public limits: ±(2.967 − 0.02) rad (±2.714 − 0.02 for joint 3), 1.26 rad/s.
    - {name: arm_1, role: arm, mode: position, position_min: -2.947, position_max: 2.947,
       velocity_max: 1.26, effort_max: 370.0, acceleration_max: 2.0, jerk_max: 10.0}
    - {name: arm_2, role: arm, mode: position, position_min: -2.947, position_max: 2.947,
       velocity_max: 1.26, effort_max: 370.0, acceleration_max: 2.0, jerk_max: 10.0}
    - {name: arm_3, role: arm, mode: position, position_min: -2.694, position_max: 2.694,
       velocity_max: 1.26, effort_max: 176.0, acceleration_max: 2.0, jerk_max: 10.0}
    - {name: arm_4, role: arm, mode: position, position_min: -2.947, position_max: 2.947,
       velocity_max: 1.26, effort_max: 176.0, acceleration_max: 2.0, jerk_max: 10.0}
    - {name: arm_5, role: arm, mode: position, position_min: -2.947, position_max: 2.947,
       velocity_max: 1.26, effort_max: 41.6, acceleration_max: 2.0, jerk_max: 10.0}
    - {name: arm_6, role: arm, mode: position, position_min: -2.947, position_max: 2.947,
       velocity_max: 1.26, effort_max: 20.1, acceleration_max: 2.0, jerk_max: 10.0}

safety:
  position_margin: 0.01      # rad beyond a joint limit before it trips
  velocity_factor: 1.25      # × velocity_max
  following_error_arm: 0.2   # rad
  following_error_wheel: 10.0  # rad of wheel angle
  stale_cycles: 3
  on_violation: hold         # hold | fault

controller:
  # Law (73) of the paper (docs/tracking.md). kind: pd | pd_gravity | fnn_ekf |
  # fnn_ekf_paper | fnn_ekf_ff | computed_torque.
  kind: fnn_ekf
  # Per joint: kp = K_P (N·m·s/rad) and lam = Λ (1/s) set the drives' own loops (position
  # drives: stiffness K_P·Λ, damping K_P; velocity drives: gain K_P); kd = K_D (its K_D·v̇_d
  # part, N·m·s²/rad); d (N·m) and delta (rad/s) the robust term d·sat(ξ/δ); fnn_limit (N·m)
  # the bound on the FNN torque.
  gains:
    wheel_l: {kp: 6.0, lam: 2.0, d: 0.5, delta: 0.5, fnn_limit: 10.0}
    wheel_r: {kp: 6.0, lam: 2.0, d: 0.5, delta: 0.5, fnn_limit: 10.0}
    arm_1: {kp: 60.0, lam: 33.3, d: 2.0, delta: 0.2, fnn_limit: 100.0}
    arm_2: {kp: 60.0, lam: 33.3, d: 2.0, delta: 0.2, fnn_limit: 100.0}
    arm_3: {kp: 30.0, lam: 33.3, d: 1.0, delta: 0.2, fnn_limit: 50.0}
    arm_4: {kp: 15.0, lam: 33.3, d: 1.0, delta: 0.2, fnn_limit: 30.0}
    arm_5: {kp: 3.5, lam: 28.6, d: 0.3, delta: 0.2, fnn_limit: 10.0}
    arm_6: {kp: 3.0, lam: 26.7, d: 0.2, delta: 0.2, fnn_limit: 5.0}
  fnn:
    # every threshold of the network: docs/configuration.md (controller.fnn.*), docs/fnn.md
    max_rules: 64          # the cap; at the cap growth stops (cap_policy: stop)
    gf_interval: 10        # the growth test's QR at most every 10 cycles (0.2 s)

tasks:
  open_door:               # Table 1 of the paper; reading and planning in docs/open_door.md
    kind: open_door
    file: config/tasks/open_door.yaml
  open_door_quick:         # the same, 1.5 times faster (wmmd bench tracking --quick)
    kind: open_door
    file: config/tasks/open_door.yaml
    speed: 1.5
  demo:
    dwell_s: 0.5
    waypoints:
      # arm joints absolute (rad); wheels relative to the previous waypoint (rad)
      - {arm_2: 0.6, arm_3: 1.2, arm_5: 0.8, wheel_l: 6.0, wheel_r: 6.0}     # reach, drive 0.6 m
      - {arm_1: 0.8, arm_6: 1.5, wheel_l: -3.0, wheel_r: 3.0}                 # turn 1.2 rad
      - {arm_1: 0.0, arm_2: 0.3, arm_3: 0.6, arm_5: 0.5, arm_6: 0.0,
         wheel_l: 3.0, wheel_r: -3.0}                                         # turn back

mujoco:
  initial_positions: {arm_2: 0.3, arm_3: 0.6, arm_5: 0.5}
  # How the simulated truth differs from the nominal model the controller uses.
  perturbations:
    friction_loss: {arm_1: 2.0, arm_2: 2.0, arm_3: 1.0, arm_4: 1.0, arm_5: 0.3, arm_6: 0.2}
    damping: {arm_1: 1.0, arm_2: 1.0, arm_3: 0.5, arm_4: 0.5, arm_5: 0.1, arm_6: 0.1}
    payload_mass: 1.5
    disturbance:           # amplitude·sin(omega·t), N·m and rad/s
      arm_1: {amplitude: 3.0, omega: 0.3}
      arm_2: {amplitude: 8.0, omega: 0.5}
      arm_3: {amplitude: 4.0, omega: 0.7}

telemetry:
  # Zenoh telemetry on loopback (keys wmm/rcamc1/...: docs/telemetry.md); commands are off
  # here (config/wmmd-commands.yaml turns them on). Where a Zenoh router already holds
  # 7447, join it instead: mode: client, listen: [], connect: [tcp/127.0.0.1:7447].
  enabled: true
  robot: rcamc1
  mode: peer
  listen: [tcp/127.0.0.1:7447]
  multicast_scouting: false
