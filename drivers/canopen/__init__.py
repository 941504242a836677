"""CANopen CiA 402 over SocketCAN: the hardware backend of the driver interface.

Modules, one per protocol concept: ``options`` (configuration), ``od`` (object
dictionaries), ``profiles`` (drive profiles), ``cia402`` (drive state machine), ``pdo``
(cyclic exchange), ``emcy`` (EMCY decoding), ``heartbeat`` (consumer), ``stamps``
(monotonic receive times), ``network`` (the bus), ``node`` (one drive as the master sees
it); the driver: ``startup`` (start-up steps), ``cycle`` (the bus cycle and its clock),
``supervision`` (frames to faults, pure), ``backend`` (``SocketCanDriver``). The backend
(and python-can) is imported on first use, so that a configuration loading ``options``
does not load it.
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING, Any

from drivers.canopen.options import JointBusOptions, SocketCanOptions

if TYPE_CHECKING:
    from drivers.canopen.backend import SocketCanDriver, make_driver

_LAZY = {"SocketCanDriver": "drivers.canopen.backend", "make_driver": "drivers.canopen.backend"}
"""Names imported on first use, by the module defining them."""

__all__ = ["JointBusOptions", "SocketCanDriver", "SocketCanOptions", "make_driver"]


def __getattr__(name: str) -> Any:
    """The lazily imported names of ``_LAZY`` (PEP 562)."""
    if name in _LAZY:
        return getattr(importlib.import_module(_LAZY[name]), name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
