"""The contract suite's SocketCAN cases share the vcan tests' guest settings."""

from tests.vcan.conftest import receive_buffers

__all__ = ["receive_buffers"]
