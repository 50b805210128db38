"""Telemetry for ground stations: pure functions of a vehicle snapshot.

Owns what each streamed message says. ``VehicleSnapshot.take`` is the one place that reads the
vehicle (and the endpoint's own sensor state: the last raw fix, motor duty, base voltage and
currents), once per tick; every builder (``heartbeat(snap)``, ``sys_status(snap)``, ...) is a
function of that frozen snapshot alone, returning the pymavlink message (or None when there is
nothing to say, e.g. HOME_POSITION before home is set). No builder reads the vehicle or a clock:
times come from ``snap.now_s`` and ``snap.boot_s``.

The messages follow ArduPilot Rover: HEARTBEAT with MAV_TYPE_GROUND_ROVER, ArduPilot custom
modes, skid-steering SERVO_OUTPUT_RAW, SYS_STATUS sensor bits as MAVProxy and QGC read them.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

from pymavlink.dialects.v20 import ardupilotmega as mavlink

from companion.battery import BatteryLevel
from companion.mission.protocol import UINT16_MAX
from companion.nav.estimator import Pose
from companion.outputs import RELAY_COUNT
from companion.vehicle import DRIVING_MODES, FlightMode

if TYPE_CHECKING:
    from companion.mission.store import MissionStore
    from companion.vehicle import Vehicle

FIRMWARE_VERSION = (0, 1, 0)

# MAV_SYS_STATUS_SENSOR bits
SENSOR_3D_GYRO = 1
SENSOR_3D_ACCEL = 2
SENSOR_3D_MAG = 4
SENSOR_GPS = 32
SENSOR_MOTOR_OUTPUTS = 32768
SENSOR_BATTERY = 33554432
SENSOR_PREARM_CHECK = 268435456
# Present with a stored fence, enabled with FENCE_ENABLE, healthy unless breached (as ArduPilot:
# MAVProxy's fence module says "fence breach" whenever this health bit is clear).
SENSOR_GEOFENCE = 1048576
SENSORS_ALWAYS_PRESENT = SENSOR_3D_MAG | SENSOR_GPS | SENSOR_MOTOR_OUTPUTS | SENSOR_BATTERY | SENSOR_PREARM_CHECK

CAPABILITIES = (
    mavlink.MAV_PROTOCOL_CAPABILITY_MISSION_FLOAT
    | mavlink.MAV_PROTOCOL_CAPABILITY_PARAM_FLOAT
    | mavlink.MAV_PROTOCOL_CAPABILITY_MISSION_INT
    | mavlink.MAV_PROTOCOL_CAPABILITY_COMMAND_INT
    | mavlink.MAV_PROTOCOL_CAPABILITY_MAVLINK2
    | mavlink.MAV_PROTOCOL_CAPABILITY_MISSION_FENCE
    | mavlink.MAV_PROTOCOL_CAPABILITY_MISSION_RALLY
)


@dataclass(frozen=True, slots=True)
class RawFix:
    """The last receiver fix, for GPS_RAW_INT."""

    lat_deg: float | None
    lon_deg: float | None
    alt_m: float | None
    fix_quality: int | None
    num_sats: int | None
    hdop: float | None
    speed_mps: float | None
    course_deg: float | None
    valid: bool
    t_s: float


@dataclass(frozen=True, slots=True)
class NavTelemetry:
    """What NAV_CONTROLLER_OUTPUT and POSITION_TARGET_GLOBAL_INT show of the follower's last output."""

    target_bearing_deg: float
    wp_dist_m: float
    xtrack_m: float
    # The end of the leg being driven: a waypoint, or a detour's corner (planning around zones).
    target_ll: tuple[float, float] | None = None


@dataclass(frozen=True, slots=True, kw_only=True)
class VehicleSnapshot:
    """Everything telemetry shows, taken at ``now_s``; the defaults are a rover just powered on."""

    now_s: float = 0.0
    boot_s: float = 0.0  # when the companion started (time_boot_ms is 0 there)
    armed: bool = False
    active: bool = False  # MAV_STATE_ACTIVE (QGC shows its emergency stop only then)
    mode: FlightMode = FlightMode.HOLD
    heading_deg: float | None = None
    imu: bool = False  # an IMU is configured: SYS_STATUS has a gyro and an accelerometer
    imu_healthy: bool = False  # ... and it runs, its gyro offset measured (companion.io.imu)
    pose: Pose | None = None
    position_ll: tuple[float, float] | None = None  # (lat_deg, lon_deg) of the estimate
    home: tuple[float, float, float] | None = None  # (lat_deg, lon_deg, alt_m)
    gps_ok: bool = False
    prearm_ok: bool = False
    fence_present: bool = False
    fence_enabled: bool = False
    fence_breached: bool = False
    base_connected: bool = False
    base_killed: bool = False
    nav: NavTelemetry | None = None
    mission_finished: bool = False
    mission_has_items: bool = False  # the vehicle's mission has items (home not counted)
    mission_current_seq: int = 0  # the store's current item
    mission_item_count: int = 0  # the store's items, home not counted
    last_fix: RawFix | None = None
    motor_duty: tuple[float, float] = (0.0, 0.0)  # (left, right), -1..1
    base_voltage_v: float = math.nan
    base_currents_a: tuple[float, float] = (math.nan, math.nan)
    battery_healthy: bool = False  # a voltage known, above BATT_LOW_VOLT, no battery failsafe (companion.battery)
    failsafe_active: bool = False  # a failsafe in effect (GCS lost, battery low or critical): MAV_STATE_CRITICAL
    battery_level: BatteryLevel = BatteryLevel.OK  # the battery failsafe reached (BATTERY_STATUS charge_state)
    aux_servo_pwm_us: tuple[int, ...] = (0, 0, 0)  # SERVO5..SERVO7 as the base applied them, 0: no pulses
    relay_mask: int = 0  # relays 0..3 on, as the base applied them (bit i: relay i)

    @classmethod
    def take(cls, vehicle: Vehicle, store: MissionStore, now_s: float, *, boot_s: float, last_fix: RawFix | None,
             motor_duty: tuple[float, float], base_voltage_v: float,
             base_currents_a: tuple[float, float]) -> VehicleSnapshot:
        """Read the vehicle and the mission store once, at ``now_s``."""
        nav = vehicle.last_nav
        keeping = vehicle.keeping_nav  # driving back to a goal while waiting (companion.nav.loiter)
        shown = vehicle.shown_outputs  # the base's echo of the auxiliary outputs (what is asked, from an old base)
        return cls(
            now_s=now_s, boot_s=boot_s, armed=vehicle.armed, active=vehicle.active, mode=vehicle.mode,
            heading_deg=vehicle.heading_deg, pose=vehicle.pose(now_s), position_ll=vehicle.position_ll(now_s),
            home=vehicle.home, gps_ok=vehicle.gps_ok(now_s), imu=vehicle.imu_configured, imu_healthy=vehicle.imu_ready,
            prearm_ok=not vehicle.prearm_failures(now_s) and vehicle.arming_crossing(now_s) is None,
            fence_present=vehicle.fence.present, fence_enabled=vehicle.fence_enabled,
            fence_breached=vehicle.fence_breach is not None, base_connected=vehicle.base.connected,
            base_killed=vehicle.base.killed,
            nav=(NavTelemetry(nav.target_bearing_deg, nav.wp_dist_m, nav.xtrack_m, vehicle.nav_target_ll)
                 if nav is not None else NavTelemetry(keeping[0], keeping[1], 0.0, keeping[2])
                 if keeping is not None else None),
            mission_finished=vehicle.mission_finished,
            mission_has_items=vehicle.mission is not None and bool(vehicle.mission.items),
            mission_current_seq=store.current_seq, mission_item_count=store.item_count, last_fix=last_fix,
            motor_duty=motor_duty, base_voltage_v=base_voltage_v, base_currents_a=base_currents_a,
            battery_healthy=vehicle.battery.healthy_at(base_voltage_v), failsafe_active=bool(vehicle.active_failsafes),
            battery_level=vehicle.battery.level, aux_servo_pwm_us=shown.servo_pwm_us, relay_mask=shown.relay_mask)


def boot_ms(snap: VehicleSnapshot) -> int:
    """time_boot_ms: milliseconds since the companion started, wrapped to 32 bits."""
    return int((snap.now_s - snap.boot_s) * 1000) & 0xFFFFFFFF


def fix_type(fix: RawFix | None) -> int:
    """GPS_FIX_TYPE of a receiver fix: NO_GPS before any, NO_FIX when invalid, else by NMEA quality."""
    if fix is None:
        return mavlink.GPS_FIX_TYPE_NO_GPS
    if not fix.valid:
        return mavlink.GPS_FIX_TYPE_NO_FIX
    return {2: mavlink.GPS_FIX_TYPE_DGPS, 4: mavlink.GPS_FIX_TYPE_RTK_FIXED,
            5: mavlink.GPS_FIX_TYPE_RTK_FLOAT}.get(fix.fix_quality or 1, mavlink.GPS_FIX_TYPE_3D_FIX)


def heartbeat(snap: VehicleSnapshot) -> Any:
    base_mode = mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
    if snap.armed:
        base_mode |= mavlink.MAV_MODE_FLAG_SAFETY_ARMED
    if snap.mode in DRIVING_MODES:
        base_mode |= mavlink.MAV_MODE_FLAG_GUIDED_ENABLED | mavlink.MAV_MODE_FLAG_AUTO_ENABLED
    if snap.mode == FlightMode.MANUAL:
        base_mode |= mavlink.MAV_MODE_FLAG_MANUAL_INPUT_ENABLED
    status = mavlink.MAV_STATE_ACTIVE if snap.active else mavlink.MAV_STATE_STANDBY
    if snap.failsafe_active:  # as ArduPilot Rover; QGC still shows its emergency stop (it was ACTIVE)
        status = mavlink.MAV_STATE_CRITICAL
    return mavlink.MAVLink_heartbeat_message(mavlink.MAV_TYPE_GROUND_ROVER, mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA,
                                             base_mode, int(snap.mode), status, 3)


def sys_status(snap: VehicleSnapshot) -> Any:
    present = SENSORS_ALWAYS_PRESENT
    enabled = present
    if snap.fence_present:
        present |= SENSOR_GEOFENCE
        if snap.fence_enabled:
            enabled |= SENSOR_GEOFENCE
    # As ArduPilot: the fence bit is healthy unless the rover is outside an enforced fence (a
    # clear bit makes MAVProxy announce "fence breach" at connect).
    health = 0 if snap.fence_breached else SENSOR_GEOFENCE
    if snap.heading_deg is not None:
        health |= SENSOR_3D_MAG
    if snap.imu:  # the MPU-9255 (QGC's sensor health shows the gyro and accelerometer)
        present |= SENSOR_3D_GYRO | SENSOR_3D_ACCEL
        enabled |= SENSOR_3D_GYRO | SENSOR_3D_ACCEL
        if snap.imu_healthy:
            health |= SENSOR_3D_GYRO | SENSOR_3D_ACCEL
    if snap.gps_ok:
        health |= SENSOR_GPS
    if snap.base_connected and not snap.base_killed:
        health |= SENSOR_MOTOR_OUTPUTS
    if snap.battery_healthy:
        health |= SENSOR_BATTERY
    if snap.prearm_ok:
        health |= SENSOR_PREARM_CHECK
    mv = int(snap.base_voltage_v * 1000) if math.isfinite(snap.base_voltage_v) else 65535
    # The base measures each motor's current, not the pack's: their sum is the battery current less the
    # electronics'. battery_remaining is -1: the base counts no charge and a voltage is no fuel gauge.
    currents = [c for c in snap.base_currents_a if math.isfinite(c)]
    current_ca = int(round(sum(abs(c) for c in currents) * 100)) if currents else -1
    return mavlink.MAVLink_sys_status_message(present, enabled, health, 0, mv, current_ca, -1, 0, 0, 0, 0, 0, 0)


def gps_raw_int(snap: VehicleSnapshot) -> Any:
    f = snap.last_fix
    kind = fix_type(f)
    if f is None or not f.valid or f.lat_deg is None or f.lon_deg is None:
        return mavlink.MAVLink_gps_raw_int_message(int(snap.now_s * 1e6), kind, 0, 0, 0, 65535, 65535, 65535,
                                                   65535, 0 if f is None else (f.num_sats or 0))
    eph = int(min(65534, (f.hdop or 99.99) * 100))
    vel = int(min(65534, (f.speed_mps or 0.0) * 100))
    cog = int((f.course_deg or 0.0) * 100) % 36000
    return mavlink.MAVLink_gps_raw_int_message(
        int(f.t_s * 1e6), kind, int(round(f.lat_deg * 1e7)), int(round(f.lon_deg * 1e7)),
        int((f.alt_m or 0.0) * 1000), eph, 65535, vel, cog, f.num_sats or 255)


def global_position_int(snap: VehicleSnapshot) -> Any:
    hdg = int(snap.heading_deg * 100) % 36000 if snap.heading_deg is not None else 65535
    ll, pose = snap.position_ll, snap.pose
    if ll is None or pose is None:
        return mavlink.MAVLink_global_position_int_message(boot_ms(snap), 0, 0, 0, 0, 0, 0, 0, hdg)
    return mavlink.MAVLink_global_position_int_message(
        boot_ms(snap), int(round(ll[0] * 1e7)), int(round(ll[1] * 1e7)), 0, 0,
        int(pose.vn_mps * 100), int(pose.ve_mps * 100), 0, hdg)


def attitude(snap: VehicleSnapshot) -> Any:
    heading = snap.heading_deg or 0.0
    yaw = math.radians((heading + 180.0) % 360.0 - 180.0)
    return mavlink.MAVLink_attitude_message(boot_ms(snap), 0.0, 0.0, yaw, 0.0, 0.0, 0.0)


def vfr_hud(snap: VehicleSnapshot) -> Any:
    speed = snap.pose.speed_mps if snap.pose is not None else 0.0
    heading = int(snap.heading_deg or 0.0) % 360
    throttle = int(round(50.0 * (abs(snap.motor_duty[0]) + abs(snap.motor_duty[1]))))
    return mavlink.MAVLink_vfr_hud_message(speed, speed, heading, throttle, 0.0, 0.0)


def nav_controller_output(snap: VehicleSnapshot) -> Any:
    nav = snap.nav
    if nav is None:
        return mavlink.MAVLink_nav_controller_output_message(0.0, 0.0, 0, 0, 0, 0.0, 0.0, 0.0)
    bearing = int(round(nav.target_bearing_deg)) % 360
    if bearing > 180:
        bearing -= 360
    return mavlink.MAVLink_nav_controller_output_message(
        0.0, 0.0, bearing, bearing, int(min(65535, nav.wp_dist_m)), 0.0, 0.0, float(nav.xtrack_m))


#: POSITION_TARGET_GLOBAL_INT's type_mask: only the position is given (velocity, acceleration, yaw ignored).
POSITION_ONLY_TYPE_MASK = 0x0DF8


def position_target_global_int(snap: VehicleSnapshot) -> Any:
    """POSITION_TARGET_GLOBAL_INT: where the follower drives now (the leg's end: a waypoint, or the current
    corner of a detour around zones), or None while nothing is driven."""
    if snap.nav is None or snap.nav.target_ll is None:
        return None
    lat, lon = snap.nav.target_ll
    return mavlink.MAVLink_position_target_global_int_message(
        boot_ms(snap), mavlink.MAV_FRAME_GLOBAL_INT, POSITION_ONLY_TYPE_MASK, int(round(lat * 1e7)),
        int(round(lon * 1e7)), 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0)


def mission_current(snap: VehicleSnapshot) -> Any:
    """MISSION_CURRENT: the store's current seq and item total (65535: none), and whether it runs."""
    if snap.mission_finished:
        state = mavlink.MISSION_STATE_COMPLETE
    elif snap.mode == FlightMode.AUTO and snap.armed:
        state = mavlink.MISSION_STATE_ACTIVE
    elif snap.mission_has_items:
        state = mavlink.MISSION_STATE_NOT_STARTED
    else:
        state = mavlink.MISSION_STATE_NO_MISSION
    total = snap.mission_item_count
    return mavlink.MAVLink_mission_current_message(snap.mission_current_seq, total if total else UINT16_MAX, state,
                                                   1 if snap.mode == FlightMode.AUTO else 0)


def servo_output_raw(snap: VehicleSnapshot) -> Any:
    left, right = snap.motor_duty
    # ArduPilot skid steering: SERVO1 = throttle left, SERVO3 = throttle right, 1500 us neutral; SERVO5..7 the
    # base's auxiliary servos as the base applied them (DO_SET_SERVO, DO_REPEAT_SERVO; 0 while they have no pulses).
    pwm = [1500, 0, 1500, 0, *snap.aux_servo_pwm_us, 0]
    pwm[0] = int(round(1500 + 500 * left))
    pwm[2] = int(round(1500 + 500 * right))
    return mavlink.MAVLink_servo_output_raw_message(int(snap.now_s * 1e6) & 0xFFFFFFFF, 0, *pwm)


#: RELAY_STATUS's present mask: the base's relays 0..3.
RELAYS_PRESENT = (1 << RELAY_COUNT) - 1


def relay_status(snap: VehicleSnapshot) -> Any:
    """RELAY_STATUS (as ArduPilot's AP_Relay sends it): the relays on, as the base applied them, and present."""
    return mavlink.MAVLink_relay_status_message(boot_ms(snap), snap.relay_mask, RELAYS_PRESENT)


def battery_status(snap: VehicleSnapshot) -> Any:
    volts = [65535] * 10
    if math.isfinite(snap.base_voltage_v):
        volts[0] = int(snap.base_voltage_v * 1000)
    currents = [c for c in snap.base_currents_a if math.isfinite(c)]
    current_ca = int(round(sum(abs(c) for c in currents) * 100)) if currents else -1  # as SYS_STATUS's
    # charge_state as ArduPilot's: the battery failsafe reached (QGC colours its battery indicator by it).
    charge_state = _CHARGE_STATES[snap.battery_level] if math.isfinite(snap.base_voltage_v) \
        else mavlink.MAV_BATTERY_CHARGE_STATE_UNDEFINED
    return mavlink.MAVLink_battery_status_message(0, mavlink.MAV_BATTERY_FUNCTION_ALL, mavlink.MAV_BATTERY_TYPE_LIPO,
                                                  32767, volts, current_ca, -1, -1, -1, 0, charge_state)


_CHARGE_STATES = {BatteryLevel.OK: mavlink.MAV_BATTERY_CHARGE_STATE_OK,
                  BatteryLevel.LOW: mavlink.MAV_BATTERY_CHARGE_STATE_LOW,
                  BatteryLevel.CRITICAL: mavlink.MAV_BATTERY_CHARGE_STATE_CRITICAL}


def home_position(snap: VehicleSnapshot) -> Any:
    """HOME_POSITION, or None before home is set."""
    if snap.home is None:
        return None
    lat, lon, alt = snap.home
    return mavlink.MAVLink_home_position_message(int(round(lat * 1e7)), int(round(lon * 1e7)), int(alt * 1000),
                                                 0.0, 0.0, 0.0, [1.0, 0.0, 0.0, 0.0], 0.0, 0.0, 0.0)


def extended_sys_state(snap: VehicleSnapshot) -> Any:
    return mavlink.MAVLink_extended_sys_state_message(mavlink.MAV_VTOL_STATE_UNDEFINED,
                                                      mavlink.MAV_LANDED_STATE_UNDEFINED)


def autopilot_version(system_id: int) -> Any:
    """AUTOPILOT_VERSION: our capabilities, firmware version and a uid made from the system id."""
    major, minor, patch = FIRMWARE_VERSION
    sw = (major << 24) | (minor << 16) | (patch << 8) | 255  # FIRMWARE_VERSION_TYPE_OFFICIAL
    uid = 0x524F564552000000 | system_id  # "ROVER" + sysid
    return mavlink.MAVLink_autopilot_version_message(CAPABILITIES, sw, 0, 0, 0, [0] * 8, [0] * 8, [0] * 8, 0, 0, uid)


# The streamed messages, by name: each a function of the snapshot.
BUILDERS: dict[str, Callable[[VehicleSnapshot], Any]] = {
    "SYS_STATUS": sys_status,
    "GPS_RAW_INT": gps_raw_int,
    "GLOBAL_POSITION_INT": global_position_int,
    "ATTITUDE": attitude,
    "VFR_HUD": vfr_hud,
    "NAV_CONTROLLER_OUTPUT": nav_controller_output,
    "POSITION_TARGET_GLOBAL_INT": position_target_global_int,
    "MISSION_CURRENT": mission_current,
    "SERVO_OUTPUT_RAW": servo_output_raw,
    "RELAY_STATUS": relay_status,
    "BATTERY_STATUS": battery_status,
    "HOME_POSITION": home_position,
    "EXTENDED_SYS_STATE": extended_sys_state,
}
