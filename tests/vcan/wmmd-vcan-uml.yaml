# The bench of config/wmmd-vcan.yaml with the margins User-Mode-Linux needs (tests/vcan):
# there a system call costs ~50 us (0.3 us on the host) and the daemon, the emulator and the
# recorder share one CPU, so the bus runs at 50 ms instead of 20 ms and every start-up step
# gets more time. On a host vcan the tests use config/wmmd-vcan.yaml unchanged.

base: ../../config/wmmd-vcan.yaml

loop:
  period_s: 0.05           # the SYNC period too

controller:
  gains:
    arm_5: {delta: 0.25}   # keeps d·T/(δ·λ) < 2 at T = 50 ms (0.20 at 20 ms)

socketcan:
  tpdo_deadline: 0.03      # the emulator's 16 TPDOs take 4-10 ms to arrive here
  sdo_timeout: 5.0         # a shared host stalls this guest for seconds at times (4 s seen)
  boot_timeout: 10.0
  state_timeout: 30.0      # a walk took over 10 s on a slow host (SYNC at 89 ms mean)
  reset_timeout: 90.0      # at least boot + commutation + 2 x state timeout (80 s)
  # Every supervision time 2 s: the guest's speed follows the host's, which varied 2x within
  # minutes (session 7: SYNC gaps of 0.5-0.9 s, the daemon's receiving thread seconds behind;
  # with 1 s the drives timed out on a live master and healthy nodes were named lost).
  master_heartbeat_timeout: 2.0
  rpdo_deadline: 2.0       # the wheel drives' RPDO deadline (0x1400 sub5), as generous
  heartbeat_producer_time: 0.2   # lost after 2 s, like the SYNC and master timeouts
  heartbeat_loss_periods: 10.0
  sync_timeout_factor: 40  # 2 s without SYNC quick-stops an LWA4 module
  stall_cycles: 40         # 2 s without the loop's read() faults it as stalled

safety:
  # Between a setpoint and the position that answers it lie two to three SYNCs here (the
  # RPDO applied at the next SYNC, the ideal plant's 40 ms lag, the TPDO at the one after):
  # 0.15 s x 1.26 rad/s = 0.19 rad during the approach move at top speed, against 0.2 rad
  # on the 20 ms bench (0.06 s: 0.08 rad). A cycle this guest's loop overruns skips its
  # period, and the next setpoint takes two periods' step in one SYNC: the measured rate
  # doubles for a cycle. Twice the margins: a hang still trips them.
  following_error_arm: 0.4
  velocity_factor: 2.5
  stale_cycles: 40         # TPDOs missing 2 s (a stalled guest), as stall_cycles

telemetry:
  enabled: false
