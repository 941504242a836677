# wmmd.service on the emulator's bench in the same User-Mode-Linux guest (tests/systemd):
# the bus of tests/vcan/wmmd-vcan-uml.yaml with the service's settings of
# config/wmmd-service.yaml (real time, learned state; autostart off already).

base: ../vcan/wmmd-vcan-uml.yaml

realtime:
  sched_fifo: true
  priority: 50
  mlockall: true

state:
  enabled: true
  directory: /var/lib/wmmd
  period_s: 300.0
