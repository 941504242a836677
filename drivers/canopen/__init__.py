"""CANopen CiA 402 over SocketCAN: the hardware backend of the driver interface.

Modules, one per protocol concept: ``options`` (configuration), ``od`` (object
dictionaries), ``profiles`` (drive profiles), ``cia402`` (drive state machine), ``pdo``
(cyclic exchange), ``emcy`` (EMCY decoding), ``heartbeat`` (consumer), ``network`` (the bus),
``node`` (one drive as the master sees it), ``backend`` (``SocketCanDriver``).
"""

from drivers.canopen.backend import SocketCanDriver, make_driver
from drivers.canopen.options import JointBusOptions, SocketCanOptions

__all__ = ["JointBusOptions", "SocketCanDriver", "SocketCanOptions", "make_driver"]
