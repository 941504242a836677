# config/wmmd.yaml (`base:`) with telemetry, commands and Zenoh access control: sessions
# without credentials read telemetry (tcp/127.0.0.1:7447); commands need mutual TLS
# (tls/127.0.0.1:7448) with a certificate whose common name is listed below. Needs WMMD_TLS_DIR set (see
# docs/telemetry.md, "Access control").

base: wmmd.yaml

autostart: false         # wait for a `start` command

telemetry:
  enabled: true
  robot: rcamc1
  mode: peer
  # A plain listener for telemetry and status, and a mutual-TLS one for commands.
  listen: [tcp/127.0.0.1:7447, tls/127.0.0.1:7448]
  connect: []
  multicast_scouting: false
  queue_size: 256
  stats_period_s: 1.0
  tls:
    # PEM files; $WMMD_TLS_DIR is expanded when the session opens (docs/telemetry.md
    # shows how to make a test CA and certificates with openssl).
    root_ca_certificate: $WMMD_TLS_DIR/ca.pem        # verifies client certificates
    listen_certificate: $WMMD_TLS_DIR/daemon.pem     # SAN must name 127.0.0.1 / the host
    listen_private_key: $WMMD_TLS_DIR/daemon.key
    enable_mtls: true
  access_control:
    # Deny by default: every tcp/tls session may subscribe to wmm/rcamc1/**, read the
    # liveliness token and query wmm/rcamc1/status; only a TLS session whose client
    # certificate has one of these common names sees and may query wmm/rcamc1/cmd/*.
    enabled: true
    command_common_names: [operator]
  commands:
    enabled: true
    teleop_timeout_s: 0.5
