"""Hardware abstraction: the driver interface and its backends (know nothing of control)."""
