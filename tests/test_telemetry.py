"""The telemetry builders, fed only hand-made snapshots: what each message says of a vehicle state."""

from __future__ import annotations

import dataclasses
import math

import pytest
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from companion.battery import BatteryLevel
from companion.mavlink import telemetry
from companion.mavlink.telemetry import NavTelemetry, RawFix, VehicleSnapshot
from companion.nav.estimator import Pose
from companion.vehicle import FlightMode

# A rover ready to drive: healthy compass, GPS, base and battery, pre-arm checks pass, no fence.
READY = VehicleSnapshot(now_s=12.5, boot_s=2.5, heading_deg=90.0, gps_ok=True, prearm_ok=True, base_connected=True,
                        base_voltage_v=12.3, battery_healthy=True)
S = mavlink  # short for the sensor bits below
FIX = RawFix(lat_deg=52.1, lon_deg=4.3, alt_m=1.5, fix_quality=1, num_sats=9, hdop=0.9, speed_mps=1.25,
             course_deg=359.99, valid=True, t_s=12.0)
ALWAYS = (S.MAV_SYS_STATUS_SENSOR_3D_MAG | S.MAV_SYS_STATUS_SENSOR_GPS | S.MAV_SYS_STATUS_SENSOR_MOTOR_OUTPUTS
          | S.MAV_SYS_STATUS_SENSOR_BATTERY | S.MAV_SYS_STATUS_PREARM_CHECK)


def test_our_sensor_bits_are_mavlinks() -> None:
    assert telemetry.SENSORS_ALWAYS_PRESENT == ALWAYS
    assert telemetry.SENSOR_GEOFENCE == S.MAV_SYS_STATUS_GEOFENCE


@pytest.mark.parametrize(("case", "changes", "present", "enabled", "health"), [
    ("ready", {}, ALWAYS, ALWAYS, ALWAYS | S.MAV_SYS_STATUS_GEOFENCE),
    ("no GPS", {"gps_ok": False, "prearm_ok": False}, ALWAYS, ALWAYS,
     S.MAV_SYS_STATUS_SENSOR_3D_MAG | S.MAV_SYS_STATUS_SENSOR_MOTOR_OUTPUTS | S.MAV_SYS_STATUS_SENSOR_BATTERY
     | S.MAV_SYS_STATUS_GEOFENCE),
    ("no compass", {"heading_deg": None}, ALWAYS, ALWAYS,
     (ALWAYS & ~S.MAV_SYS_STATUS_SENSOR_3D_MAG) | S.MAV_SYS_STATUS_GEOFENCE),
    ("base killed", {"base_killed": True}, ALWAYS, ALWAYS,
     (ALWAYS & ~S.MAV_SYS_STATUS_SENSOR_MOTOR_OUTPUTS) | S.MAV_SYS_STATUS_GEOFENCE),
    ("base link down", {"base_connected": False, "prearm_ok": False, "base_voltage_v": math.nan,
                        "battery_healthy": False}, ALWAYS, ALWAYS,
     S.MAV_SYS_STATUS_SENSOR_3D_MAG | S.MAV_SYS_STATUS_SENSOR_GPS | S.MAV_SYS_STATUS_GEOFENCE),
    ("fence stored, off", {"fence_present": True}, ALWAYS | S.MAV_SYS_STATUS_GEOFENCE, ALWAYS,
     ALWAYS | S.MAV_SYS_STATUS_GEOFENCE),
    ("fence enforced", {"fence_present": True, "fence_enabled": True}, ALWAYS | S.MAV_SYS_STATUS_GEOFENCE,
     ALWAYS | S.MAV_SYS_STATUS_GEOFENCE, ALWAYS | S.MAV_SYS_STATUS_GEOFENCE),
    ("fence breached", {"fence_present": True, "fence_enabled": True, "fence_breached": True, "prearm_ok": False},
     ALWAYS | S.MAV_SYS_STATUS_GEOFENCE, ALWAYS | S.MAV_SYS_STATUS_GEOFENCE, ALWAYS & ~S.MAV_SYS_STATUS_PREARM_CHECK),
    ("prearm failing", {"prearm_ok": False}, ALWAYS, ALWAYS,
     (ALWAYS & ~S.MAV_SYS_STATUS_PREARM_CHECK) | S.MAV_SYS_STATUS_GEOFENCE),
    ("battery low", {"battery_healthy": False, "base_voltage_v": 10.1, "prearm_ok": False}, ALWAYS, ALWAYS,
     (ALWAYS & ~S.MAV_SYS_STATUS_SENSOR_BATTERY & ~S.MAV_SYS_STATUS_PREARM_CHECK) | S.MAV_SYS_STATUS_GEOFENCE),
])
def test_sys_status_sensor_bits(case: str, changes: dict, present: int, enabled: int, health: int) -> None:
    msg = telemetry.sys_status(dataclasses.replace(READY, **changes))
    assert (msg.onboard_control_sensors_present, msg.onboard_control_sensors_enabled,
            msg.onboard_control_sensors_health) == (present, enabled, health), case


def test_sys_status_battery_voltage_is_millivolts_or_unknown() -> None:
    assert telemetry.sys_status(READY).voltage_battery == 12300
    assert telemetry.sys_status(dataclasses.replace(READY, base_voltage_v=math.nan)).voltage_battery == 65535


def test_sys_status_battery_current_is_both_motors_and_remaining_unknown() -> None:
    unknown = telemetry.sys_status(READY)
    assert (unknown.current_battery, unknown.battery_remaining) == (-1, -1)
    msg = telemetry.sys_status(dataclasses.replace(READY, base_currents_a=(2.5, -1.25)))  # one motor reversing
    assert (msg.current_battery, msg.battery_remaining) == (375, -1)


def test_heartbeat_is_critical_while_a_failsafe_is_in_effect() -> None:
    armed = dataclasses.replace(READY, armed=True, active=True)
    assert telemetry.heartbeat(armed).system_status == mavlink.MAV_STATE_ACTIVE
    assert telemetry.heartbeat(dataclasses.replace(armed, failsafe_active=True)).system_status == \
        mavlink.MAV_STATE_CRITICAL
    assert telemetry.heartbeat(READY).system_status == mavlink.MAV_STATE_STANDBY


GUIDED_AUTO = mavlink.MAV_MODE_FLAG_GUIDED_ENABLED | mavlink.MAV_MODE_FLAG_AUTO_ENABLED


@pytest.mark.parametrize(("mode", "flags"), [
    (FlightMode.MANUAL, mavlink.MAV_MODE_FLAG_MANUAL_INPUT_ENABLED),
    (FlightMode.HOLD, 0),
    (FlightMode.AUTO, GUIDED_AUTO),
    (FlightMode.RTL, GUIDED_AUTO),
    (FlightMode.GUIDED, GUIDED_AUTO),
])
@pytest.mark.parametrize("armed", [False, True])
def test_heartbeat_mode_flags_per_mode(mode: FlightMode, flags: int, armed: bool) -> None:
    msg = telemetry.heartbeat(VehicleSnapshot(mode=mode, armed=armed, active=armed))
    armed_flag = mavlink.MAV_MODE_FLAG_SAFETY_ARMED if armed else 0
    assert msg.base_mode == mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | flags | armed_flag
    assert msg.custom_mode == int(mode)
    assert msg.system_status == (mavlink.MAV_STATE_ACTIVE if armed else mavlink.MAV_STATE_STANDBY)
    assert (msg.type, msg.autopilot) == (mavlink.MAV_TYPE_GROUND_ROVER, mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA)


@pytest.mark.parametrize(("fix", "fix_type"), [
    (None, mavlink.GPS_FIX_TYPE_NO_GPS),
    (dataclasses.replace(FIX, valid=False, lat_deg=None, lon_deg=None, fix_quality=0), mavlink.GPS_FIX_TYPE_NO_FIX),
    (FIX, mavlink.GPS_FIX_TYPE_3D_FIX),
    (dataclasses.replace(FIX, fix_quality=None), mavlink.GPS_FIX_TYPE_3D_FIX),
    (dataclasses.replace(FIX, fix_quality=2), mavlink.GPS_FIX_TYPE_DGPS),
    (dataclasses.replace(FIX, fix_quality=4), mavlink.GPS_FIX_TYPE_RTK_FIXED),
    (dataclasses.replace(FIX, fix_quality=5), mavlink.GPS_FIX_TYPE_RTK_FLOAT),
])
def test_gps_raw_int_fix_types(fix: RawFix | None, fix_type: int) -> None:
    assert telemetry.gps_raw_int(dataclasses.replace(READY, last_fix=fix)).fix_type == fix_type


def test_gps_raw_int_carries_the_fix_in_mavlink_units() -> None:
    msg = telemetry.gps_raw_int(dataclasses.replace(READY, last_fix=FIX))
    assert (msg.time_usec, msg.lat, msg.lon, msg.alt) == (12_000_000, 521_000_000, 43_000_000, 1500)
    assert (msg.eph, msg.epv, msg.vel, msg.cog, msg.satellites_visible) == (90, 65535, 125, 35999, 9)


def test_gps_raw_int_without_a_position_says_unknown_at_the_snapshot_time() -> None:
    msg = telemetry.gps_raw_int(dataclasses.replace(READY, last_fix=dataclasses.replace(FIX, valid=False)))
    assert (msg.time_usec, msg.lat, msg.lon, msg.eph, msg.vel, msg.satellites_visible) == (12_500_000, 0, 0, 65535,
                                                                                           65535, 9)


def test_global_position_int_before_and_with_a_position() -> None:
    before = telemetry.global_position_int(READY)
    assert (before.time_boot_ms, before.lat, before.lon, before.hdg) == (10_000, 0, 0, 9000)
    assert telemetry.global_position_int(dataclasses.replace(READY, heading_deg=None)).hdg == 65535
    pose = Pose(12.5, 3.0, 4.0, ve_mps=0.5, vn_mps=-1.25, heading_deg=90.0, pos_sigma_m=0.5, valid=True)
    msg = telemetry.global_position_int(dataclasses.replace(READY, pose=pose, position_ll=(52.1, 4.3)))
    assert (msg.lat, msg.lon, msg.vx, msg.vy) == (521_000_000, 43_000_000, -125, 50)


@pytest.mark.parametrize(("heading_deg", "yaw_rad"), [(None, 0.0), (90.0, math.pi / 2), (270.0, -math.pi / 2)])
def test_attitude_yaw_is_the_heading_within_plus_minus_pi(heading_deg: float | None, yaw_rad: float) -> None:
    assert telemetry.attitude(dataclasses.replace(READY, heading_deg=heading_deg)).yaw == pytest.approx(yaw_rad)


def test_vfr_hud_speed_heading_and_throttle() -> None:
    pose = Pose(12.5, 0.0, 0.0, ve_mps=0.6, vn_mps=0.8, heading_deg=90.0, pos_sigma_m=0.5, valid=True)
    msg = telemetry.vfr_hud(dataclasses.replace(READY, pose=pose, heading_deg=359.7, motor_duty=(0.5, -0.3)))
    assert (msg.groundspeed, msg.heading, msg.throttle) == (pytest.approx(1.0), 359, 40)


def test_nav_controller_output_bearing_is_signed_and_distance_capped() -> None:
    assert telemetry.nav_controller_output(READY).wp_dist == 0
    msg = telemetry.nav_controller_output(dataclasses.replace(
        READY, nav=NavTelemetry(target_bearing_deg=270.4, wp_dist_m=1e6, xtrack_m=-1.5)))
    assert (msg.nav_bearing, msg.target_bearing, msg.wp_dist, msg.xtrack_error) == (-90, -90, 65535, -1.5)


@pytest.mark.parametrize(("changes", "state", "mode"), [
    ({}, mavlink.MISSION_STATE_NO_MISSION, 0),
    ({"mission_has_items": True}, mavlink.MISSION_STATE_NOT_STARTED, 0),
    ({"mission_has_items": True, "mode": FlightMode.AUTO}, mavlink.MISSION_STATE_NOT_STARTED, 1),
    ({"mission_has_items": True, "mode": FlightMode.AUTO, "armed": True}, mavlink.MISSION_STATE_ACTIVE, 1),
    ({"mission_has_items": True, "mission_finished": True}, mavlink.MISSION_STATE_COMPLETE, 0),
])
def test_mission_current_state(changes: dict, state: int, mode: int) -> None:
    msg = telemetry.mission_current(dataclasses.replace(READY, **changes))
    assert (msg.mission_state, msg.mission_mode) == (state, mode)


def test_mission_current_counts_items_without_home() -> None:
    assert telemetry.mission_current(READY).total == 65535
    msg = telemetry.mission_current(dataclasses.replace(READY, mission_current_seq=2, mission_item_count=3))
    assert (msg.seq, msg.total) == (2, 3)


def test_servo_output_raw_is_skid_steering_pwm() -> None:
    msg = telemetry.servo_output_raw(dataclasses.replace(READY, motor_duty=(1.0, -0.5)))
    assert (msg.servo1_raw, msg.servo2_raw, msg.servo3_raw, msg.time_usec) == (2000, 0, 1250, 12_500_000)


def test_battery_status_from_the_base() -> None:
    unknown = telemetry.battery_status(VehicleSnapshot())
    assert (unknown.voltages[0], unknown.current_battery) == (65535, -1)
    msg = telemetry.battery_status(dataclasses.replace(READY, base_currents_a=(1.5, math.nan)))
    assert (msg.voltages[0], msg.current_battery) == (12300, 150)
    reversing = telemetry.battery_status(dataclasses.replace(READY, base_currents_a=(1.5, -1.0)))
    assert reversing.current_battery == 250  # a motor driven backwards draws from the battery too


@pytest.mark.parametrize(("level", "voltage_v", "state"), [
    (BatteryLevel.OK, 12.3, mavlink.MAV_BATTERY_CHARGE_STATE_OK),
    (BatteryLevel.LOW, 10.3, mavlink.MAV_BATTERY_CHARGE_STATE_LOW),
    (BatteryLevel.CRITICAL, 9.8, mavlink.MAV_BATTERY_CHARGE_STATE_CRITICAL),
    (BatteryLevel.OK, math.nan, mavlink.MAV_BATTERY_CHARGE_STATE_UNDEFINED),
])
def test_battery_status_charge_state_is_the_battery_failsafe_reached(level: BatteryLevel, voltage_v: float,
                                                                     state: int) -> None:
    snap = dataclasses.replace(READY, battery_level=level, base_voltage_v=voltage_v)
    assert telemetry.battery_status(snap).charge_state == state


def test_home_position_only_once_home_is_set() -> None:
    assert telemetry.home_position(READY) is None
    msg = telemetry.home_position(dataclasses.replace(READY, home=(52.1, 4.3, 2.0)))
    assert (msg.latitude, msg.longitude, msg.altitude) == (521_000_000, 43_000_000, 2000)


def test_autopilot_version_names_our_system_and_capabilities() -> None:
    msg = telemetry.autopilot_version(7)
    assert msg.uid & 0xFF == 7 and msg.capabilities & mavlink.MAV_PROTOCOL_CAPABILITY_MISSION_FENCE


def test_every_streamed_message_has_a_builder_of_that_type() -> None:
    snap = dataclasses.replace(READY, home=(52.1, 4.3, 2.0), last_fix=FIX,
                               nav=telemetry.NavTelemetry(10.0, 5.0, 0.5, target_ll=(52.1001, 4.3)))
    for name, build in telemetry.BUILDERS.items():
        assert build(snap).get_type() == name


def test_position_target_is_the_leg_being_driven_and_absent_while_nothing_is() -> None:
    """POSITION_TARGET_GLOBAL_INT points where the follower drives (a waypoint or a detour's corner)."""
    assert telemetry.position_target_global_int(READY) is None
    msg = telemetry.position_target_global_int(
        dataclasses.replace(READY, nav=telemetry.NavTelemetry(10.0, 5.0, 0.5, target_ll=(-16.79, -179.9999))))
    assert (msg.lat_int, msg.lon_int) == (-167_900_000, -1_799_999_000)
    assert msg.coordinate_frame == mavlink.MAV_FRAME_GLOBAL_INT
    assert msg.type_mask & mavlink.POSITION_TARGET_TYPEMASK_X_IGNORE == 0
    assert msg.type_mask & mavlink.POSITION_TARGET_TYPEMASK_VX_IGNORE


def test_the_battery_bit_agrees_with_the_voltage_beside_it() -> None:
    """A BASE_STATUS newer than the monitor's last reading (it arrived between two control cycles): SYS_STATUS
    shows its voltage, so its battery bit is judged on that voltage too. Before, a 10.49 V SYS_STATUS could
    say the battery was healthy under BATT_LOW_VOLT 10.5 (the realtime battery test caught one)."""
    from companion.mavlink.gcs import GcsEndpoint
    from companion.mission.protocol import MissionProtocol
    from companion.mission.store import MissionStore
    from companion.params import Params, ParamService
    from companion.vehicle import BaseState
    from tests.vehicle_helpers import make_vehicle

    params = Params(values={"BATT_LOW_VOLT": 10.5})
    store = MissionStore(None)
    store.load()
    vehicle = make_vehicle(params)
    gcs = GcsEndpoint(vehicle, store, MissionProtocol(store), ParamService(params))
    vehicle.battery.update(10.6, 1.0, armed=True)  # the monitor's last reading: above the threshold
    gcs.on_base_status(BaseState(True), 10.49, (1.0, 1.0))  # a newer status, below it
    msg = telemetry.sys_status(gcs.snapshot(1.05))
    assert msg.voltage_battery == 10490
    assert not msg.onboard_control_sensors_health & S.MAV_SYS_STATUS_SENSOR_BATTERY
    gcs.on_base_status(BaseState(True), 10.6, (1.0, 1.0))
    assert telemetry.sys_status(gcs.snapshot(1.1)).onboard_control_sensors_health & S.MAV_SYS_STATUS_SENSOR_BATTERY
