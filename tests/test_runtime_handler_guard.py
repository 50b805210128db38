"""A ground-station packet whose handler raises is dropped, said and counted; the loop goes on.

No packet from a radio may stop the rover's program (issue 8). The fuzz tests keep the count at
zero; here a handler is made to fail on purpose (fault injection on the real Runtime of
``sitl.fuzz_run.MemoryRig``), and the program must go on serving: heartbeats, the next packets, and
an Emergency Stop that reaches the base on the same pass.
"""

from __future__ import annotations

import logging
from typing import Any

import pytest
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from sitl.fuzz_run import MemoryRig

GCS = mavlink.MAVLink(None, srcSystem=255, srcComponent=190)


def _param_request_list() -> bytes:
    return mavlink.MAVLink_param_request_list_message(1, 1).pack(GCS)


def _estop() -> bytes:
    return mavlink.MAVLink_command_long_message(1, 1, mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 0,
                                                0, 21196, 0, 0, 0, 0, 0).pack(GCS)


@pytest.fixture
def rig(caplog: pytest.LogCaptureFixture) -> Any:
    rig = MemoryRig(keep_messages=True)
    real_receive = rig.runtime.gcs.receive

    def failing_receive(msg: Any, link_id: int, now: float) -> Any:
        if msg.get_type() == "PARAM_REQUEST_LIST":
            raise ZeroDivisionError("injected")
        return real_receive(msg, link_id, now)

    rig.runtime.gcs.receive = failing_receive  # type: ignore[method-assign]
    caplog.set_level(logging.ERROR, logger="companion.runtime")
    yield rig
    rig.close()


def test_a_raising_handler_is_dropped_said_counted_and_the_loop_goes_on(
        rig: MemoryRig, caplog: pytest.LogCaptureFixture) -> None:
    for _ in range(60):
        rig.step()
    rig.received.clear()
    for _ in range(3):
        rig.step(_param_request_list())
    assert rig.runtime.handler_failures == {"PARAM_REQUEST_LIST": 3}
    texts = [m.text for m in rig.received if m.get_type() == "STATUSTEXT"]
    assert texts.count("Bug: PARAM_REQUEST_LIST dropped (1x), see log") == 1  # said once, not per packet
    assert not any("dropped (2x)" in t for t in texts)  # within 10 s: not repeated
    assert "handling PARAM_REQUEST_LIST failed" in caplog.text and "ZeroDivisionError" in caplog.text

    rig.received.clear()
    rig.step(_estop())
    acks = [m for m in rig.received if m.get_type() == "COMMAND_ACK"]
    assert [(a.command, a.result) for a in acks] == [(mavlink.MAV_CMD_COMPONENT_ARM_DISARM,
                                                      mavlink.MAV_RESULT_ACCEPTED)]
    assert rig.runtime.vehicle.kill_request is not None
    for _ in range(60):  # 1.2 s: the base's latch, and at least one 1 Hz HEARTBEAT
        rig.step()
    assert rig.standin.logic.killed, "the base latched its kill"
    heartbeats = [m for m in rig.received if m.get_type() == "HEARTBEAT"]
    assert heartbeats, "heartbeats keep flowing after the failures"


def test_the_text_is_said_again_after_ten_seconds(rig: MemoryRig) -> None:
    rig.step(_param_request_list())
    for _ in range(int(10.5 / 0.02)):
        rig.step()
    rig.received.clear()
    rig.step(_param_request_list())
    texts = [m.text for m in rig.received if m.get_type() == "STATUSTEXT"]
    assert "Bug: PARAM_REQUEST_LIST dropped (2x), see log" in texts
