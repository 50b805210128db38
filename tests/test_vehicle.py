"""The vehicle state machine (sans-IO) and the GCS endpoint's telemetry budget, without processes."""

from __future__ import annotations

import math

import pytest
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from companion.commander import FailsafeKind, ModeReason
from companion.mavlink.gcs import GcsEndpoint
from companion.params import Params
from companion.refusals import EstopEngaged
from companion.safety import BaseAction, BaseKillSource, KillRequest
from companion.vehicle import (
    ACCEPTED,
    DENIED,
    UNSUPPORTED,
    BaseKillCleared,
    BaseKillLatched,
    BaseState,
    FailsafeTriggered,
    FlightMode,
    ItemReached,
    KillRequested,
    ModeChanged,
    PrearmFailed,
    PrearmProblem,
    Vehicle,
)
from tests.vehicle_helpers import HOME, build_endpoint, feed_sensors, make_vehicle, mission_with_speed_change


def test_arming_is_refused_with_the_reasons_until_ready() -> None:
    v = make_vehicle()
    result = v.arm(0.0)
    assert result.code == DENIED
    refused = [e for e in v.take_events() if isinstance(e, PrearmFailed)]
    assert refused == [PrearmFailed((PrearmProblem.NO_GPS_FIX, PrearmProblem.NO_COMPASS,
                                     PrearmProblem.BASE_LINK_DOWN))]
    t = feed_sensors(v, 0.0, 3.0)
    assert v.prearm_failures(t) == []
    assert v.arm(t).code == ACCEPTED and v.armed
    assert v.home is not None and math.isclose(v.home[0], HOME[0], abs_tol=1e-6)


def test_force_arm_skips_checks_but_never_the_hardware_estop() -> None:
    v = make_vehicle()
    assert v.arm(0.0, force=True).code == ACCEPTED
    v.disarm(0.1)
    v.on_base(BaseState(connected=True, estop_input=True), 0.2)
    assert v.arm(0.3, force=True).code == DENIED


def test_modes_refused_with_result_codes() -> None:
    v = make_vehicle()
    assert v.set_mode(6, 0.0).code == UNSUPPORTED  # FOLLOW is ArduRover's, not ours
    assert v.set_mode(int(FlightMode.AUTO), 0.0).code != ACCEPTED  # no position, no mission
    feed_sensors(v, 0.0, 2.0)
    assert v.set_mode(int(FlightMode.AUTO), 2.0).code == DENIED  # still no mission
    assert v.set_mode(int(FlightMode.MANUAL), 2.0).code == ACCEPTED


def test_manual_control_goes_neutral_when_it_stops_arriving() -> None:
    v = make_vehicle()
    t = feed_sensors(v, 0.0, 3.0)
    v.set_mode(int(FlightMode.MANUAL), t)
    v.arm(t)
    v.on_manual_control(0.6, 0.2, t)
    out = v.step(t + 0.1)
    assert out.command.left == pytest.approx(0.8) and out.command.right == pytest.approx(0.4)
    out = v.step(t + 0.7)
    assert out.command.left == 0.0 and out.command.right == 0.0


def test_base_kill_disarms_and_lost_base_holds() -> None:
    v = make_vehicle(mission=mission_with_speed_change())
    t = feed_sensors(v, 0.0, 3.0)
    v.arm(t)
    assert v.set_mode(int(FlightMode.AUTO), t).code == ACCEPTED and v.mode_reason is ModeReason.REQUESTED
    v.on_base(BaseState(connected=False), t + 0.1)
    assert v.mode == FlightMode.HOLD and v.mode_reason is ModeReason.BASE_LINK_LOST
    assert FailsafeTriggered(FailsafeKind.BASE_LINK_LOST, FlightMode.HOLD) in v.take_events()
    v.on_base(BaseState(connected=True, killed=True), t + 0.2)
    assert not v.armed


def test_gcs_failsafe_holds_when_enabled() -> None:
    params = Params(values={"FS_GCS_ENABLE": 1})
    v = make_vehicle(params, mission=mission_with_speed_change())
    t = feed_sensors(v, 0.0, 3.0)
    v.on_gcs_heartbeat(t)
    v.arm(t)
    v.set_mode(int(FlightMode.AUTO), t)
    t2 = feed_sensors(v, t, 6.0)
    out = v.step(t2)
    assert v.mode == FlightMode.HOLD and v.mode_reason is ModeReason.GCS_LOST
    assert FailsafeTriggered(FailsafeKind.GCS_LOST, FlightMode.HOLD) in out.events
    assert ModeChanged(FlightMode.HOLD, ModeReason.GCS_LOST) in out.events


def test_do_items_are_reported_reached_when_passed() -> None:
    v = make_vehicle(mission=mission_with_speed_change())
    t = feed_sensors(v, 0.0, 3.0)
    v.arm(t)
    v.mission_start(t)
    reached = []
    # Teleport the believed position along the line: the follower only sees the estimate.
    for n in [x * 0.5 for x in range(1, 60)]:
        t = feed_sensors(v, t, 0.6, 0.0, n)
        out = v.step(t)
        reached += [e.seq for e in out.events if isinstance(e, ItemReached)]
    assert reached[:2] == [1, 2]  # the DO_CHANGE_SPEED is reached as the leg after it starts


def telemetry_bytes(ep: GcsEndpoint, seconds: float, t0: float = 0.0) -> int:
    mav = mavlink.MAVLink(None, 1, 1)
    total = 0
    t = t0
    while t < t0 + seconds:
        for out in ep.tick(t):
            if out.message is not None:
                total += len(out.message.pack(mav))
        t += 0.01
    return total


def test_telemetry_fits_the_radio_budget_even_when_asked_for_more() -> None:
    ep = build_endpoint()
    default_bps = telemetry_bytes(ep, 20.0) / 20.0
    assert default_bps < 0.4 * 5760
    ep.request_data_stream(mavlink.MAV_DATA_STREAM_ALL, 50, True)  # a GCS asking for 50 Hz of everything
    greedy_bps = telemetry_bytes(ep, 20.0, 20.0) / 20.0
    assert greedy_bps < 0.45 * 5760


def test_telemetry_backs_off_when_the_radio_buffer_fills() -> None:
    ep = build_endpoint()
    before = telemetry_bytes(ep, 10.0)
    full = mavlink.MAVLink_radio_status_message(100, 90, 10, 40, 30, 0, 0)
    full._header = mavlink.MAVLink_header(full.id, srcSystem=51, srcComponent=68)  # noqa: SLF001 - as a SiK radio sends it
    ep.receive(full, "radio", 10.0)
    after = telemetry_bytes(ep, 10.0, 10.0)
    assert after < 0.6 * before


def test_sys_status_reports_the_unenforced_fence_as_not_breached() -> None:
    """ArduPilot sets the geofence health bit unless a fence is breached; MAVProxy warns otherwise."""
    status = build_endpoint().build("SYS_STATUS", 0.0)
    assert not status.onboard_control_sensors_present & mavlink.MAV_SYS_STATUS_GEOFENCE
    assert not status.onboard_control_sensors_enabled & mavlink.MAV_SYS_STATUS_GEOFENCE
    assert status.onboard_control_sensors_health & mavlink.MAV_SYS_STATUS_GEOFENCE


def _driving_auto(params: Params) -> tuple[Vehicle, float]:
    v = make_vehicle(params, mission=mission_with_speed_change())
    t = feed_sensors(v, 0.0, 3.0)
    assert v.arm(t).code == ACCEPTED and v.set_mode(int(FlightMode.AUTO), t).code == ACCEPTED
    return v, t


def _mode_after_gps_silence(v: Vehicle, last_fix_s: float, silence_s: float) -> FlightMode:
    t = last_fix_s
    while t < last_fix_s + silence_s:  # compass and base go on, no fix
        t += 0.05
        v.on_compass(0.0, t)
        v.on_base(BaseState(connected=True), t)
        v.step(t)
    return v.mode


@pytest.mark.parametrize("fs_timeout_s", [1.5, 5.0])
def test_gps_lost_failsafe_waits_fs_timeout(fs_timeout_s: float) -> None:
    """FS_TIMEOUT is how long the GPS must be gone before it counts as lost (it was a fixed 2 s); with no
    dead reckoning allowed (FS_DR_TIMEOUT 0) the rover holds then (tests/test_gps_failsafe.py: the ride-through)."""
    v, t = _driving_auto(Params(values={"FS_TIMEOUT": fs_timeout_s, "FS_DR_TIMEOUT": 0.0}))
    last_fix_s = t - t % 0.2  # feed_sensors gives a fix every 0.2 s
    assert _mode_after_gps_silence(v, last_fix_s, fs_timeout_s - 0.2) == FlightMode.AUTO
    assert _mode_after_gps_silence(v, last_fix_s + fs_timeout_s - 0.2, 0.3) == FlightMode.HOLD


def test_emergency_stop_decides_a_base_kill_and_only_an_accepted_arm_clears_it() -> None:
    v = make_vehicle()
    t = feed_sensors(v, 0.0, 3.0)
    assert v.arm(t).code == ACCEPTED and v.take_base_action() is BaseAction.NONE
    assert v.disarm(t, force=True, emergency=True).code == ACCEPTED
    assert not v.armed and v.take_base_action() is BaseAction.KILL
    assert [e for e in v.take_events() if isinstance(e, KillRequested)] == [KillRequested(KillRequest.EMERGENCY_STOP)]
    assert v.take_base_action() is BaseAction.NONE  # taken once
    v.on_base(BaseState(connected=True, killed=True, kill_source=BaseKillSource.COMMAND), t + 0.1)
    assert BaseKillLatched(BaseKillSource.COMMAND, KillRequest.EMERGENCY_STOP) in v.take_events()
    v.disarm(t + 0.2)  # a plain disarm clears nothing
    assert v.step(t + 0.3).base_action is BaseAction.NONE
    assert v.arm(t + 0.4).code == ACCEPTED
    assert v.take_base_action() is BaseAction.CLEAR_KILL and v.kill_request is None
    v.on_base(BaseState(connected=True), t + 0.5)
    assert BaseKillCleared() in v.take_events()


def test_emergency_stop_latches_the_base_even_when_disarmed() -> None:
    v = make_vehicle()
    assert v.disarm(0.0, emergency=True).code == ACCEPTED
    assert v.take_base_action() is BaseAction.KILL


def test_hardware_estop_refuses_arming_even_without_checks() -> None:
    v = make_vehicle(Params(values={"ARMING_CHECK": 0}))
    feed_sensors(v, 0.0, 3.0)
    v.on_base(BaseState(connected=True, killed=True, estop_input=True, kill_source=BaseKillSource.ESTOP_INPUT), 3.1)
    result = v.arm(3.2, force=True)
    assert result.code == DENIED and result.refusal == EstopEngaged()
    assert not v.armed and v.take_base_action() is BaseAction.NONE


def test_manual_mixing_is_the_one_mixers_drive() -> None:
    """MANUAL has no mixer of its own: the vehicle's command is companion.nav.mixer.drive's."""
    from companion.nav.mixer import MotorCommand, drive

    left, right = drive(0.6, 0.2).left, drive(0.6, 0.2).right
    assert left == pytest.approx(0.8) and right == pytest.approx(0.4)
    assert drive(1.0, 0.5) == MotorCommand(1.0, 0.5) and drive(-2.0, 0.0) == MotorCommand(-1.0, -1.0)
    v = make_vehicle()
    t = feed_sensors(v, 0.0, 3.0)
    assert v.set_mode(int(FlightMode.MANUAL), t).ok and v.arm(t).ok
    v.on_manual_control(0.9, -0.4, t)
    assert v.step(t + 0.05).command == drive(0.9, -0.4)


def test_the_vehicle_says_no_sentences_its_events_are_typed() -> None:
    """Words are made at the ground-station edge (companion.mavlink.texts), never by the vehicle."""
    import typing

    import companion.refusals as refusals
    import companion.vehicle as vehicle_module

    assert not hasattr(vehicle_module, "StatusText") and not hasattr(Vehicle, "_say")
    for value_type in (*typing.get_args(vehicle_module.VehicleEvent), *typing.get_args(refusals.Refusal),
                       refusals.Result):
        fields = typing.get_type_hints(value_type)
        assert str not in fields.values(), f"{value_type.__name__} carries text"
