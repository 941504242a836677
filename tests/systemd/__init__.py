"""Tests under a real systemd: systemd as PID 1 inside User-Mode-Linux."""
