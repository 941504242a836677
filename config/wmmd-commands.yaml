# wmmd with telemetry and the command plane on loopback: the default configuration
# (`base: wmmd.yaml`) plus the `telemetry` section, autostart off. Keys, payloads and
# verbs: docs/telemetry.md. `wmmd check-config config/wmmd-commands.yaml` validates it.

base: wmmd.yaml

autostart: false         # wait for a `start` command

telemetry:
  enabled: true
  robot: rcamc1                      # every key under wmm/rcamc1/
  mode: peer                         # peer | client (join a router) | router
  listen: [tcp/127.0.0.1:7447]       # loopback only
  connect: []
  multicast_scouting: false
  queue_size: 256                    # state samples between the loop and the publisher
  stats_period_s: 1.0                # wmm/<robot>/loop and /fnn
  commands:
    enabled: true                    # queryable wmm/<robot>/cmd/*
    teleop_timeout_s: 0.5            # base_velocity dead-man time-out
