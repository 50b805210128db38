"""The kill switch on the rover's own program in every state, checked at the base.

Each test runs the real ``Runtime`` in lockstep (``sitl.kill_rig``: in-memory lines, the simulated
world, the base stand-in) and a scripted ground station. What is asserted is what the base did:
its applied duty (every millisecond tick), the latch it reports in BASE_STATUS, and the BASE_KILL
the companion wrote to its line, beside the COMMAND_ACK and STATUSTEXT the ground station got.
QGC's Emergency Stop (ARM_DISARM p1=0 p2=21196) and DO_FLIGHTTERMINATION p1=1 stop the motors in
AUTO mid-mission, during a mission upload, in HOLD after a GPS loss, in MANUAL with MANUAL_CONTROL
still arriving, and disarmed; every copy is acked; a repeat says nothing more and clears nothing.
"""

from __future__ import annotations

from collections.abc import Iterator

import pytest
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from companion.cli import bundled_course
from companion.commander import ModeReason
from companion.mission.plan_files import load_mission
from companion.safety import KillRequest
from companion.vehicle import FlightMode
from sitl.kill_rig import KillRig, kill_message

REQUESTS = (KillRequest.EMERGENCY_STOP, KillRequest.FLIGHT_TERMINATION)
ACCEPTED = mavlink.MAV_RESULT_ACCEPTED
STANDIN_TICK_MS = 1.0  # the stand-in applies what it received at its next millisecond tick


@pytest.fixture
def rig() -> Iterator[KillRig]:
    with KillRig(load_mission(bundled_course("purbachal_square.plan")), base="sim", seed=3) as r:
        assert r.wait_started(), r.setup.failure
        yield r


def _drive(rig: KillRig, s: float = 1.0) -> None:
    assert rig.wait_driving(10.0), "the rover never drove"
    rig.advance_to(rig.t_s + s)
    assert not rig.motors_off


def _kill(rig: KillRig, request: KillRequest) -> float:
    """Send the kill (handled at once, as the runtime's select wakes on it); its time."""
    t_k = rig.t_s
    rig.send(kill_message(request), now=True)
    return t_k


def _assert_killed(rig: KillRig, request: KillRequest, t_k: float, copies: int = 1) -> None:
    """Stopped at the base within a tick, BASE_KILL in the same pass as the command, latched, acked."""
    off_us = rig.probe.first_neutral_from(round(t_k * 1e6))
    assert off_us is not None and off_us - t_k * 1e6 <= STANDIN_TICK_MS * 1000
    assert (t_k, "BASE_KILL") in rig.to_base, "BASE_KILL did not go out in the pass that handled the command"
    assert rig.base_latched, "the base does not report its latch"
    command = kill_message(request).command
    acks = rig.sent.acks_for(command, t_k)
    assert [a[2] for a in acks] == [ACCEPTED] * copies
    assert acks[0][0] == t_k, "the ack waited for something"
    assert len(rig.sent.texts_since(t_k, "killing the base")) == 1
    assert len(rig.sent.texts_since(t_k, "Base kill latched")) == 1
    assert not rig.probe.drove_between(off_us, rig.t_us)


@pytest.mark.parametrize("request_", REQUESTS, ids=lambda r: r.value)
def test_a_kill_mid_mission_stops_the_base_at_once(rig: KillRig, request_: KillRequest) -> None:
    _drive(rig)
    assert rig.runtime.vehicle.mode is FlightMode.AUTO
    t_k = _kill(rig, request_)
    rig.advance_to(t_k + 0.5)
    _assert_killed(rig, request_, t_k)
    assert not rig.runtime.vehicle.armed


def test_a_kill_during_a_mission_upload_acts_at_once_and_the_upload_completes(rig: KillRig) -> None:
    _drive(rig)
    rig.start_upload()
    rig.advance_to(rig.t_s + 0.02)
    assert rig.upload is not None and rig.upload.result is None and rig.runtime.protocol.busy
    t_k = _kill(rig, KillRequest.EMERGENCY_STOP)
    rig.advance_until(lambda: rig.upload is not None and rig.upload.result is not None, t_k + 5.0)
    rig.advance_to(max(rig.t_s, t_k + 0.5))
    _assert_killed(rig, KillRequest.EMERGENCY_STOP, t_k)
    assert rig.upload.result == mavlink.MAV_MISSION_ACCEPTED
    stored = rig.runtime.store.mission()
    assert stored is not None
    assert [(i.command, round(i.lat_deg, 6), round(i.lon_deg, 6)) for i in stored.items] == \
        [(i.command, round(i.lat_deg, 6), round(i.lon_deg, 6)) for i in rig.mission.items]


def test_a_kill_in_a_gps_failsafe_holds_after_the_gps_returns(rig: KillRig) -> None:
    _drive(rig)
    rig.gps_cut = True
    vehicle = rig.runtime.vehicle
    assert rig.advance_until(lambda: vehicle.mode is FlightMode.HOLD, rig.t_s + 20.0)  # after any ride-through
    assert vehicle.mode_reason is ModeReason.GPS_LOST and vehicle.armed
    t_k = _kill(rig, KillRequest.FLIGHT_TERMINATION)
    rig.advance_to(t_k + 0.5)
    _assert_killed(rig, KillRequest.FLIGHT_TERMINATION, t_k)
    rig.gps_cut = False  # whatever the vehicle does when the fix returns, the base stays killed
    rig.advance_to(t_k + 8.0)
    assert rig.base_latched and rig.motors_off
    assert not rig.probe.drove_between(round(t_k * 1e6), rig.t_us)


@pytest.mark.parametrize("request_", REQUESTS, ids=lambda r: r.value)
def test_manual_control_after_a_kill_cannot_drive_the_motors(rig: KillRig, request_: KillRequest) -> None:
    assert rig.set_mode(0) == ACCEPTED  # MANUAL
    rig.manual = (0.7, 0.2)  # the sticks held, MANUAL_CONTROL at 20 Hz from now on
    _drive(rig)
    t_k = _kill(rig, request_)
    rig.advance_to(t_k + 3.0)  # the sticks are still held
    _assert_killed(rig, request_, t_k)
    assert rig.runtime.vehicle.mode is FlightMode.MANUAL
    assert not [t for t, kind in rig.to_base if kind == "BASE_CLEAR_KILL" and t >= t_k]
    # Only an accepted arm clears it: then the same sticks drive again.
    t_arm = rig.t_s
    assert rig.arm()
    assert rig.wait_driving(2.0)
    assert not rig.base_latched
    assert any(t >= t_arm and kind == "BASE_CLEAR_KILL" for t, kind in rig.to_base)


def test_a_kill_while_disarmed_latches_the_base(rig: KillRig) -> None:
    _drive(rig)
    rig.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 0)  # a plain disarm: neutral, no latch
    rig.advance_to(rig.t_s + 0.5)
    assert rig.motors_off and not rig.base_latched and not rig.runtime.vehicle.armed
    t_k = _kill(rig, KillRequest.EMERGENCY_STOP)
    rig.advance_to(t_k + 0.5)
    assert (t_k, "BASE_KILL") in rig.to_base
    assert rig.base_latched
    assert [a[2] for a in rig.sent.acks_for(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, t_k)] == [ACCEPTED]
    assert len(rig.sent.texts_since(t_k, "Base kill latched")) == 1


def test_every_copy_of_a_repeated_kill_is_acked_and_only_the_first_speaks(rig: KillRig) -> None:
    _drive(rig)
    t_k = _kill(rig, KillRequest.EMERGENCY_STOP)
    for i in range(1, 5):  # a client repeating until it hears the ack, then both kinds mixed
        rig.advance_to(t_k + 0.1 * i)
        rig.send(kill_message(KillRequest.EMERGENCY_STOP if i % 2 else KillRequest.FLIGHT_TERMINATION), now=True)
    rig.advance_to(t_k + 1.0)
    assert rig.runtime.vehicle.kill_request is KillRequest.EMERGENCY_STOP  # the first one's
    acks = rig.sent.acks_for(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, t_k)
    assert [a[2] for a in acks] == [ACCEPTED] * 3
    assert [a[2] for a in rig.sent.acks_for(mavlink.MAV_CMD_DO_FLIGHTTERMINATION, t_k)] == [ACCEPTED] * 2
    assert len(rig.sent.texts_since(t_k, "killing the base")) == 1
    assert len(rig.sent.texts_since(t_k, "Base kill latched")) == 1
    assert rig.base_latched and rig.motors_off
    assert not rig.probe.drove_between(round(t_k * 1e6), rig.t_us)
    assert not [t for t, kind in rig.to_base if kind == "BASE_CLEAR_KILL" and t >= t_k]
