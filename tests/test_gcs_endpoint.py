"""Vehicle and GcsEndpoint behaviour found with MAVSDK as the client: a home before arming, home
polls, refusal texts, seq 0 of an upload."""

from __future__ import annotations

from typing import Any

import pytest
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from companion.commander import ArmTrigger, FailsafeKind, Guard
from companion.mavlink.gcs import GcsEndpoint
from companion.mavlink.texts import event_text, refusal_text
from companion.mission.items import MAV_CMD_NAV_WAYPOINT, Mission, MissionItem
from companion.nav.fence import BreachKind, FenceBreach
from companion.refusals import (
    BadPosition,
    EstopEngaged,
    GuardFailed,
    MessageNotStreamed,
    MissionStartRefused,
    NoPosition,
    NoSuchItem,
    PrearmRefused,
    Refusal,
    Request,
    SpeedImpossible,
    TerminationNotCleared,
    UnsupportedMode,
)
from companion.safety import BaseAction, BaseKillSource
from companion.vehicle import (
    Armed,
    BaseLinkUp,
    BaseState,
    CurrentChanged,
    Disarmed,
    EstopPressed,
    FailsafeCleared,
    FlightMode,
    GotoReached,
    HomeChanged,
    ItemReached,
    MissionComplete,
    PrearmFailed,
    PrearmProblem,
    RtlArrived,
    RtlTarget,
    VehicleEvent,
)
from tests.vehicle_helpers import FRAME, HOME, build_endpoint, feed_sensors, make_vehicle


def from_gcs(msg: Any) -> Any:
    msg._header = mavlink.MAVLink_header(msg.id, srcSystem=245, srcComponent=190)  # noqa: SLF001 - as MAVSDK sends it
    return msg


def command(ep: GcsEndpoint, cmd: int, *params: float, now_s: float = 0.0) -> list[Any]:
    p = list(params) + [0.0] * (7 - len(params))
    return [o.message for o in ep.receive(from_gcs(mavlink.MAVLink_command_long_message(1, 1, cmd, 0, *p)), "udp",
                                          now_s)]


def texts(messages: list[Any]) -> list[str]:
    return [m.text for m in messages if m.get_type() == "STATUSTEXT"]


def upload(ep: GcsEndpoint, points: list[tuple[float, float]], now_s: float) -> list[Any]:
    """A whole MISSION_COUNT / MISSION_ITEM_INT upload; every message the endpoint answers with."""
    sent: list[Any] = []
    out = ep.receive(from_gcs(mavlink.MAVLink_mission_count_message(1, 1, len(points), 0)), "udp", now_s)
    for seq, (lat, lon) in enumerate(points):
        sent += [o.message for o in out]
        item = mavlink.MAVLink_mission_item_int_message(1, 1, seq, 6, 16, int(seq == 0), 1, 0.5, 1.0, 0.0,
                                                        float("nan"), int(round(lat * 1e7)), int(round(lon * 1e7)),
                                                        0.0, 0)
        out = ep.receive(from_gcs(item), "udp", now_s)
    sent += [o.message for o in out]
    acks = [m for m in sent if m.get_type() == "MISSION_ACK"]
    assert [a.type for a in acks] == [mavlink.MAV_MISSION_ACCEPTED]
    return sent


def test_home_position_polls_before_home_is_set_are_denied_without_a_statustext() -> None:
    ep = build_endpoint()
    for cmd, params in ((mavlink.MAV_CMD_REQUEST_MESSAGE, (mavlink.MAVLINK_MSG_ID_HOME_POSITION,)),
                        (mavlink.MAV_CMD_GET_HOME_POSITION, ())):
        out = command(ep, cmd, *params)
        assert [m.result for m in out if m.get_type() == "COMMAND_ACK"] == [mavlink.MAV_RESULT_DENIED]
        assert texts(out) == []


def test_a_refused_arm_says_its_prearm_reasons_once() -> None:
    ep = build_endpoint()
    out = command(ep, mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1)
    assert [m.result for m in out if m.get_type() == "COMMAND_ACK"] == [mavlink.MAV_RESULT_DENIED]
    prearm = [m for m in out if m.get_type() == "STATUSTEXT" and m.text.startswith("PreArm")]
    assert len(prearm) == 1 and prearm[0].severity == mavlink.MAV_SEVERITY_CRITICAL


def test_an_upload_whose_seq_0_is_far_from_the_rover_warns_it_is_home_and_not_driven() -> None:
    """MAVSDK's Mission plugin numbers its first waypoint 0: it becomes home, as on ArduPilot."""
    ep = build_endpoint()
    t = feed_sensors(ep.vehicle, 0.0, 3.0)  # the rover sits at HOME, no home set yet
    ep.vehicle.take_events()
    first, second = FRAME.to_ll(0.0, 30.0), FRAME.to_ll(0.0, 40.0)
    out = upload(ep, [first, second], t)
    assert texts(out) == ["Mission seq 0 is home, 30 m away: not driven"]
    assert abs(ep.store.home.lat_deg - first[0]) < 1e-7 and ep.store.item_count == 1


def test_an_upload_with_home_at_seq_0_has_no_warning() -> None:
    ep = build_endpoint()
    t = feed_sensors(ep.vehicle, 0.0, 3.0)
    ep.vehicle.take_events()
    out = upload(ep, [HOME, FRAME.to_ll(0.0, 30.0)], t)
    assert texts(out) == []
    assert ep.store.item_count == 1


def step_sensors(ep: GcsEndpoint, t0: float, seconds: float, e: float = 0.0, n: float = 0.0) -> tuple[float, list]:
    """Sensors and control cycles at 20 Hz, as the runtime runs them; the vehicle's events."""
    events = []
    t = t0
    for k in range(int(seconds * 20)):
        t = feed_sensors(ep.vehicle, t0 + k * 0.05, 0.05, e, n)
        events += ep.vehicle.step(t).events
    return t, events


def test_home_is_set_once_the_position_settles_before_arming() -> None:
    """MAVSDK's examples wait for health.is_home_position_ok (a HOME_POSITION) before they arm."""
    ep = build_endpoint()
    t, events = step_sensors(ep, 0.0, 3.0)
    homes = [e for e in events if isinstance(e, HomeChanged)]
    assert len(homes) == 1 and not ep.vehicle.armed
    assert abs(homes[0].lat_deg - HOME[0]) < 1e-5 and abs(homes[0].lon_deg - HOME[1]) < 1e-5
    ep.on_vehicle_events(tuple(events), t)  # the runtime's hand-over: seq 0 of the store is home
    assert abs(ep.store.home.lat_deg - HOME[0]) < 1e-5
    out = command(ep, mavlink.MAV_CMD_REQUEST_MESSAGE, mavlink.MAVLINK_MSG_ID_HOME_POSITION, now_s=t)
    assert [m.result for m in out if m.get_type() == "COMMAND_ACK"] == [mavlink.MAV_RESULT_ACCEPTED]
    assert [m.get_type() for m in out if m.get_type() == "HOME_POSITION"] == ["HOME_POSITION"]


def test_arming_moves_home_to_the_rover_unless_a_ground_station_set_it() -> None:
    v = make_vehicle()
    t = feed_sensors(v, 0.0, 3.0)
    v.step(t)
    assert v.home is not None and abs(v.home[0] - HOME[0]) < 1e-5
    t = feed_sensors(v, t, 6.0, n=20.0)  # carried 20 m north while disarmed
    assert v.arm(t).ok
    assert abs(v.home[0] - FRAME.to_ll(0.0, 20.0)[0]) < 2e-5
    assert v.disarm(t).ok
    there = FRAME.to_ll(5.0, 5.0)
    assert v.set_home(there[0], there[1], 0.0, t).ok
    assert v.arm(t).ok and v.home == (there[0], there[1], 0.0)


def two_waypoints(first: tuple[float, float], second: tuple[float, float]) -> Mission:
    return Mission(home=MissionItem(seq=0, command=MAV_CMD_NAV_WAYPOINT, lat_deg=HOME[0], lon_deg=HOME[1]),
                   items=(MissionItem(seq=1, command=MAV_CMD_NAV_WAYPOINT, lat_deg=first[0], lon_deg=first[1]),
                          MissionItem(seq=2, command=MAV_CMD_NAV_WAYPOINT, lat_deg=second[0], lon_deg=second[1])))


def test_a_new_mission_starts_at_its_first_item_unless_it_replaces_the_one_being_driven() -> None:
    """MAVSDK's start_mission is DO_SET_MODE AUTO, then MISSION_START: AUTO must not resume at the
    old mission's seq."""
    v = make_vehicle(mission=two_waypoints(FRAME.to_ll(0.0, 10.0), FRAME.to_ll(0.0, 20.0)))
    assert v.set_current(2).ok
    v.take_events()
    v.set_mission(two_waypoints(FRAME.to_ll(10.0, 0.0), FRAME.to_ll(20.0, 0.0)))
    assert v.current_seq == 1 and CurrentChanged(1) in v.take_events()
    t = feed_sensors(v, 0.0, 3.0)
    assert v.arm(t).ok and v.set_mode(int(FlightMode.AUTO), t).ok and v.set_current(2).ok
    v.take_events()
    v.set_mission(two_waypoints(FRAME.to_ll(10.0, 0.0), FRAME.to_ll(30.0, 0.0)))  # edited while driving
    assert v.current_seq == 2


def test_current_moves_on_after_the_pivot_at_a_sharp_corner() -> None:
    """A stop waypoint (here a 180 degree corner) is reached, the rover pivots, then the next one is current."""
    v = make_vehicle(mission=two_waypoints(FRAME.to_ll(0.0, 10.0), FRAME.to_ll(0.0, 0.0)))
    t = feed_sensors(v, 0.0, 3.0)
    assert v.arm(t).ok and v.mission_start(t).ok
    events: list = []
    # Teleport the believed position along the first leg, then turn on the spot.
    for n in [x * 0.5 for x in range(1, 21)] + [10.0] * 10:
        t = feed_sensors(v, t, 0.3, 0.0, n)
        events += v.step(t).events
    assert ItemReached(1) in events and v.current_seq == 1  # still at waypoint 1: stopping, then pivoting
    lat, lon = FRAME.to_ll(0.0, 10.0)
    for k in range(200):
        t += 0.05
        v.on_compass(min(180.0, k * 3.0), t)
        if k % 4 == 0:
            v.on_gps(lat, lon, 0.0, 0.0, True, t)
        v.on_base(BaseState(connected=True), t)
        events += v.step(t).events
        if v.current_seq == 2:
            break
    assert v.current_seq == 2 and CurrentChanged(2) in events


def _ack(out: list[Any]) -> list[int]:
    return [m.result for m in out if m.get_type() == "COMMAND_ACK"]


def test_emergency_stop_is_accepted_and_leaves_the_kill_to_the_runtime() -> None:
    """Defect: the endpoint drained the vehicle's events and the runtime waited for a sentence; the
    decision is now a value the endpoint leaves for the runtime (exactly one consumer)."""
    ep = build_endpoint()
    out = command(ep, mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 0, 21196)
    assert _ack(out) == [mavlink.MAV_RESULT_ACCEPTED]
    assert texts(out) == ["Emergency stop: disarmed, killing the base"]
    assert ep.vehicle.take_base_action() is BaseAction.KILL


def test_flight_termination_kills_and_param1_0_is_refused_with_a_reason() -> None:
    ep = build_endpoint()
    out = command(ep, mavlink.MAV_CMD_DO_FLIGHTTERMINATION, 0)
    assert _ack(out) == [mavlink.MAV_RESULT_DENIED] and "arming" in texts(out)[0]
    assert ep.vehicle.take_base_action() is BaseAction.NONE
    out = command(ep, mavlink.MAV_CMD_DO_FLIGHTTERMINATION, 1)
    assert _ack(out) == [mavlink.MAV_RESULT_ACCEPTED]
    assert ep.vehicle.take_base_action() is BaseAction.KILL


def test_the_latch_is_said_with_its_source_and_shown_in_sys_status() -> None:
    ep = build_endpoint()
    v = ep.vehicle
    t = feed_sensors(v, 0.0, 3.0)
    assert ep.build("SYS_STATUS", t).onboard_control_sensors_health & mavlink.MAV_SYS_STATUS_SENSOR_MOTOR_OUTPUTS
    v.on_base(BaseState(connected=True, killed=True, estop_input=True, kill_source=BaseKillSource.ESTOP_INPUT), t)
    said = texts([o.message for o in ep.on_vehicle_events(v.take_events(), t)])
    assert "Base kill latched: hardware e-stop input" in said
    sys_status = ep.build("SYS_STATUS", t)
    for mask in (sys_status.onboard_control_sensors_present, sys_status.onboard_control_sensors_enabled):
        assert mask & mavlink.MAV_SYS_STATUS_SENSOR_MOTOR_OUTPUTS
    assert not sys_status.onboard_control_sensors_health & mavlink.MAV_SYS_STATUS_SENSOR_MOTOR_OUTPUTS


def _ticks(ep: GcsEndpoint, t0_s: float, t1_s: float, dt_s: float = 0.05) -> list[Any]:
    """Every message ``tick`` sends from t0_s to t1_s, called every dt_s as the lockstep simulator does."""
    sent: list[Any] = []
    for k in range(int(round((t1_s - t0_s) / dt_s))):
        sent += [o.message for o in ep.tick(t0_s + k * dt_s)]
    return sent


def _stop_every_stream(ep: GcsEndpoint, now_s: float) -> None:
    ep.receive(from_gcs(mavlink.MAVLink_request_data_stream_message(1, 1, mavlink.MAV_DATA_STREAM_ALL, 0, 0)), "udp",
               now_s)


def test_with_every_stream_stopped_tick_sends_heartbeats_until_a_stream_is_asked_for() -> None:
    ep = build_endpoint()
    _stop_every_stream(ep, 0.0)
    assert [m.get_type() for m in _ticks(ep, 0.0, 5.0)] == ["HEARTBEAT"] * 5
    gpi = mavlink.MAVLINK_MSG_ID_GLOBAL_POSITION_INT
    assert _ack(command(ep, mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, gpi, 500_000, now_s=5.0)) == [
        mavlink.MAV_RESULT_ACCEPTED]
    first = [o.message.get_type() for o in ep.tick(5.0)]
    assert first == ["HEARTBEAT", "GLOBAL_POSITION_INT"]  # due at once, as a new stream always was
    assert [m.get_type() for m in _ticks(ep, 5.05, 7.0)].count("GLOBAL_POSITION_INT") == 3  # 5.5, 6, 6.5
    assert _ack(command(ep, mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, gpi, -1, now_s=7.0)) == [mavlink.MAV_RESULT_ACCEPTED]
    assert {m.get_type() for m in _ticks(ep, 7.0, 9.0)} == {"HEARTBEAT"}


def test_with_every_stream_stopped_a_download_still_retries_its_count() -> None:
    """The mission service's timers run even when no telemetry is due."""
    ep = build_endpoint()
    upload(ep, [HOME, FRAME.to_ll(0.0, 30.0)], 0.0)
    _stop_every_stream(ep, 0.0)
    out = ep.receive(from_gcs(mavlink.MAVLink_mission_request_list_message(1, 1, 0)), "udp", 0.0)
    assert [o.message.get_type() for o in out] == ["MISSION_COUNT"]
    later = [m.get_type() for m in _ticks(ep, 0.0, 10.0)]
    assert later.count("MISSION_COUNT") >= 2 and set(later) == {"HEARTBEAT", "MISSION_COUNT"}


def test_a_command_not_in_the_table_is_unsupported_counted_and_not_said() -> None:
    ep = build_endpoint()
    out = command(ep, mavlink.MAV_CMD_DO_DIGICAM_CONTROL, 1, 0)
    assert _ack(out) == [mavlink.MAV_RESULT_UNSUPPORTED] and texts(out) == []
    assert ep.commands_unsupported == 1


def test_a_requested_message_follows_its_ack_on_the_asking_link() -> None:
    ep = build_endpoint()
    out = ep.receive(from_gcs(mavlink.MAVLink_command_long_message(
        1, 1, mavlink.MAV_CMD_REQUEST_MESSAGE, 0, mavlink.MAVLINK_MSG_ID_AUTOPILOT_VERSION, 0, 0, 0, 0, 0, 0)),
        "tcp", 0.0)
    assert [(o.message.get_type(), o.link) for o in out] == [("COMMAND_ACK", "tcp"), ("AUTOPILOT_VERSION", "tcp")]


def test_command_int_reposition_reads_degrees_from_x_and_y() -> None:
    ep = build_endpoint()
    t = feed_sensors(ep.vehicle, 0.0, 3.0)
    ep.vehicle.take_events()
    lat, lon = FRAME.to_ll(10.0, 10.0)
    msg = mavlink.MAVLink_command_int_message(1, 1, 0, mavlink.MAV_CMD_DO_REPOSITION, 0, 0, -1, 0, 0, 0,
                                              int(round(lat * 1e7)), int(round(lon * 1e7)), 0.0)
    acks = [o.message for o in ep.receive(from_gcs(msg), "udp", t) if o.message.get_type() == "COMMAND_ACK"]
    assert [(a.command, a.result) for a in acks] == [(mavlink.MAV_CMD_DO_REPOSITION, mavlink.MAV_RESULT_ACCEPTED)]
    target = ep.vehicle.guided_target
    assert target is not None and abs(target[0] - lat) < 1e-6 and abs(target[1] - lon) < 1e-6
    assert ep.vehicle.mode == FlightMode.GUIDED


@pytest.mark.parametrize(("event", "said"), [
    (Armed(forced=False), (mavlink.MAV_SEVERITY_INFO, "Armed")),
    (Armed(forced=True), (mavlink.MAV_SEVERITY_INFO, "Armed (forced)")),
    (Disarmed(ArmTrigger.DISARM), (mavlink.MAV_SEVERITY_INFO, "Disarmed")),
    (Disarmed(ArmTrigger.BASE_KILLED), (mavlink.MAV_SEVERITY_CRITICAL, "Base killed: disarmed")),
    (PrearmFailed((PrearmProblem.NO_GPS_FIX, PrearmProblem.BASE_LINK_DOWN)),
     (mavlink.MAV_SEVERITY_CRITICAL, "PreArm: no GPS fix, base link down")),
    (PrearmFailed(tuple(PrearmProblem), FenceBreach(BreachKind.INSIDE_EXCLUSION_CIRCLE, 2)),
     (mavlink.MAV_SEVERITY_CRITICAL, "PreArm: no GPS fix, GPS not found at any baud, GPS degraded, GPS HDOP over "
      "GPS_HDOP_GOOD, position "
      "estimate not settled, no compass, IMU not found on I2C, IMU starting, keep still, compass calibration "
      "running, accel calibration running, GPS not RTK (ARMING_RTK 1), GPS not RTK fixed (ARMING_RTK 2), "
      "base link down, "
      "hardware e-stop engaged, no mission with a waypoint, "
      "fence: inside exclusion circle 2, battery below BATT_LOW_VOLT, battery below BATT_CRT_VOLT")),
    (BaseLinkUp(), (mavlink.MAV_SEVERITY_INFO, "Base link up")),
    (EstopPressed(), (mavlink.MAV_SEVERITY_EMERGENCY, "Hardware e-stop pressed: motors killed")),
    (MissionComplete(), (mavlink.MAV_SEVERITY_INFO, "Mission complete: stopped on the last waypoint")),
    (RtlTarget(3), (mavlink.MAV_SEVERITY_INFO, "RTL to rally point 3, nearer than home")),
    (RtlArrived(None), (mavlink.MAV_SEVERITY_INFO, "Home reached")),
    (RtlArrived(2), (mavlink.MAV_SEVERITY_INFO, "Reached rally point 2")),
    (GotoReached(), (mavlink.MAV_SEVERITY_INFO, "Reached the go-to point")),
    (FailsafeCleared(FailsafeKind.GCS_LOST), (mavlink.MAV_SEVERITY_INFO, "Ground station link regained")),
])
def test_typed_events_are_said_in_the_sentences_ground_stations_know(event: VehicleEvent,
                                                                       said: tuple[int, str]) -> None:
    assert event_text(event) == said


@pytest.mark.parametrize(("refusal", "said"), [
    (EstopEngaged(), "Arm: hardware e-stop engaged"),
    (PrearmRefused(), None),  # said once, by the PrearmFailed event
    (UnsupportedMode(6), "Mode 6 is not supported: use MANUAL, HOLD, AUTO, RTL or GUIDED"),
    (GuardFailed(FlightMode.AUTO, Guard.MISSION), "AUTO needs a mission with at least one waypoint"),
    (GuardFailed(FlightMode.RTL, Guard.POSITION), "RTL needs a GPS position"),
    (GuardFailed(FlightMode.RTL, Guard.HOME), "RTL needs a home position"),
    (GuardFailed(FlightMode.GUIDED, None), "GUIDED cannot be entered"),
    (MissionStartRefused(Guard.ARMED), "Mission start: arm first"),
    (MissionStartRefused(Guard.MISSION), "Mission start: no mission with a waypoint"),
    (MissionStartRefused(None), "Mission start: refused"),
    (NoSuchItem(9, 3), "Mission item 9 does not exist (mission has 3 items)"),
    (BadPosition(Request.GO_TO, 91.0, 0.5), "Go to: bad position 91.0, 0.5"),
    (BadPosition(Request.SET_HOME, 0.0, 181.0), "Set home: bad position 0.0, 181.0"),
    (NoPosition(Request.GO_TO), "Go to: no GPS position yet"),
    (NoPosition(Request.SET_HOME), "Set home: no position yet"),
    (SpeedImpossible(12.0), "Change speed: 12.0 m/s is not possible"),
    (MessageNotStreamed(77), "Message 77 is not streamed by this vehicle"),
    (TerminationNotCleared(), "Flight termination is cleared by arming, not by param1=0"),
])
def test_refusals_are_said_in_the_sentences_ground_stations_know(refusal: Refusal, said: str | None) -> None:
    assert refusal_text(refusal) == said
