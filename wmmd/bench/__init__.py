"""Micro-benchmarks of the daemon's hot paths (``wmmd bench ...``)."""
