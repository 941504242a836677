# wmmd on the SocketCAN backend on vcan0, matching the emulator's defaults: the bench is
#   wmmd emulate --channel vcan0 --config config/wmmd-vcan.yaml &
#   wmmd run --config config/wmmd-vcan.yaml
# The default configuration (`base: wmmd.yaml`) with the backend switched; the drives'
# nodes, profiles and units are the socketcan section's defaults (docs/can.md): wheels on
# nodes 1 and 2 (CiA 402 cyclic synchronous velocity), the LWA4P modules on 3…8
# (interpolated position + torque offset).

base: wmmd.yaml

backend: socketcan
autostart: false         # on the bus, move only when told to

socketcan:
  channel: vcan0         # the SYNC period is loop.period_s (20 ms)
