# wmmd service configuration: what systemd/wmmd.service runs (installed as
# /etc/wmmd/wmmd-service.yaml beside the robot's /etc/wmmd/wmmd.yaml). It takes the robot's
# configuration (`base:`, relative to this file) and overrides only what the service needs:
# the service never moves by itself: after a start or a watchdog restart it comes up in
# HOLD and waits for a command. Keys: docs/configuration.md, docs/service.md.

base: wmmd.yaml

autostart: false         # never resume a task by itself after a (re)start

realtime:                # the control thread only; each reported applied/refused at start-up
  sched_fifo: true       # needs LimitRTPRIO= (the unit sets it) or CAP_SYS_NICE
  priority: 50           # 1..99, under the unit's LimitRTPRIO=60
  mlockall: true         # needs LimitMEMLOCK=infinity (the unit sets it)
  cpu_affinity: [1]      # the control thread on CPU 1 (CPU 0 keeps interrupts and helpers)

state:                   # the learned FNN-EKF state (saved by a helper thread, never the loop)
  enabled: true
  directory: /var/lib/wmmd   # used when $STATE_DIRECTORY (StateDirectory=) is unset
  period_s: 300.0        # checkpoint every 5 min, and at every stop

telemetry:
  enabled: true          # loopback only (docs/telemetry.md)
  listen: ["tcp/127.0.0.1:7447"]
  multicast_scouting: false
  commands:
    enabled: true        # the service moves only on a command (wmmd cmd start open_door);
                         # off the robot PC, add access control (config/wmmd-acl.yaml)
