"""Telemetry and commands over Eclipse Zenoh, off the control thread."""
