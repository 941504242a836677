"""SDO exchanges of the master: a late answer to an earlier request is not taken for this
one's (on a loaded machine the client's retry gets the first answer and the second arrives
after the next request went out: "Node returned a value for 0x1000:00 instead", seen in
User-Mode-Linux at start-up)."""

from __future__ import annotations

from collections.abc import Iterator
from typing import Any

import pytest
from canopen.sdo.exceptions import SdoCommunicationError

from drivers.base import DriverError
from drivers.canopen import od
from tests.unit.test_canopen_backend import Bench

LATE = SdoCommunicationError("Node returned a value for 0x1000:00 instead, maybe there is "
                             "another SDO client communicating on the same SDO channel?")


@pytest.fixture
def bench() -> Iterator[Bench]:
    b = Bench(commutated=True)
    b.driver.configure()
    yield b
    b.close()


def late_first(real: Any, errors: list[Exception]) -> Any:
    """``real``, raising each of ``errors`` first (the client's error for a late answer)."""
    def exchange(*args: Any) -> Any:
        if errors:
            raise errors.pop(0)
        return real(*args)
    return exchange


@pytest.mark.parametrize("method", ["upload", "download"])
def test_a_late_answer_is_asked_again_and_the_real_one_taken(
        bench: Bench, method: str, monkeypatch: pytest.MonkeyPatch) -> None:
    node = bench.driver.nodes[0]
    sdo = node.remote.sdo  # type: ignore[union-attr]
    errors: list[Exception] = [LATE]
    monkeypatch.setattr(sdo, method, late_first(getattr(sdo, method), errors))
    if method == "upload":
        assert node.read(od.DEVICE_TYPE) & 0xFFFF == 402
    else:
        node.write(od.PRODUCER_HEARTBEAT, 0, 100)
        assert bench.emulator.drive(node.id).value(od.PRODUCER_HEARTBEAT) == 100
    assert not errors


def test_a_second_late_answer_or_another_error_is_not_retried(
        bench: Bench, monkeypatch: pytest.MonkeyPatch) -> None:
    node = bench.driver.nodes[0]
    sdo = node.remote.sdo  # type: ignore[union-attr]
    monkeypatch.setattr(sdo, "upload", late_first(sdo.upload, [LATE, LATE]))
    with pytest.raises(DriverError, match=r"node 1 \(wheel_l\): reading 0x1000 .*instead"):
        node.read(od.DEVICE_TYPE)
    timeout = SdoCommunicationError("No SDO response received")
    monkeypatch.setattr(sdo, "upload", late_first(sdo.upload, [timeout]))
    with pytest.raises(DriverError, match="No SDO response received"):
        node.read(od.DEVICE_TYPE)
