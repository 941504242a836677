# wmmd on the SocketCAN backend on vcan0 (the emulator's default bus); the bench is
#   wmmd emulate --channel vcan0 --config config/wmmd-vcan.yaml &
#   wmmd run --config config/wmmd-vcan.yaml
# The default configuration (`base: wmmd.yaml`) with the backend switched and the bench's
# bus layout (docs/can.md): wheels on nodes 1 and 2 (CiA 402 cyclic synchronous velocity),
# the LWA4P modules on 3…8 (interpolated position + torque offset).

base: wmmd.yaml

backend: socketcan
autostart: false         # on the bus, move only when told to

socketcan:
  channel: vcan0         # the SYNC period is loop.period_s (20 ms)
  joints:
    # One drive per robot joint (robot.joints, by name); a joint without one is refused.
    # Wheels: CiA 402 cyclic synchronous velocity drives counting 0.001 rad and 0.001 rad/s;
    # the right one is mounted mirrored (it counts against the joint's direction).
    - {name: wheel_l, node_id: 1, profile: cia402_csv, position_scale: 1000.0,
       velocity_scale: 1000.0}
    - {name: wheel_r, node_id: 2, profile: cia402_csv, position_scale: 1000.0,
       velocity_scale: 1000.0, sign: -1}
    # LWA4P modules, base to flange: SCHUNK profile in 0.001° units (the defaults).
    - {name: arm_1, node_id: 3, profile: schunk_lwa4p}
    - {name: arm_2, node_id: 4, profile: schunk_lwa4p}
    - {name: arm_3, node_id: 5, profile: schunk_lwa4p}
    - {name: arm_4, node_id: 6, profile: schunk_lwa4p}
    - {name: arm_5, node_id: 7, profile: schunk_lwa4p}
    - {name: arm_6, node_id: 8, profile: schunk_lwa4p}
