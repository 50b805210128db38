"""The ground-station side of the vehicle: identity, commands, telemetry, and routing to services.

Owns what ground stations see of the rover. Sans-IO: ``receive(msg, link, now_s)`` takes one
decoded pymavlink message (ardupilotmega dialect) from a ground-station link and ``tick(now_s)``
runs the schedules; both return ``Outbound`` entries (a message, and the link to send it on, or
None for every link). The runtime encodes them with its MAVLink object (our system id,
component 1) and writes them.

The rover speaks ArduPilot Rover's dialect of MAVLink: HEARTBEAT with MAV_TYPE_GROUND_ROVER and
MAV_AUTOPILOT_ARDUPILOTMEGA and its custom modes, so QGroundControl loads its ArduRover support
and MAVSDK and MAVProxy agree on modes and parameter encoding. Messages addressed to system 0 or
to us, and component 0 or 1, are ours.
"""

from __future__ import annotations

import math
from collections.abc import Hashable
from dataclasses import dataclass
from typing import Any

from pymavlink.dialects.v20 import ardupilotmega as mavlink

from companion.mavlink.texts import event_text
from companion.mission.protocol import (
    CurrentChanged as MissionCurrentChanged,
)
from companion.mission.protocol import (
    GuidedItemReceived,
    MissionChanged,
    MissionEvent,
    MissionProtocol,
    RequestRefused,
    TransferFailed,
)
from companion.mission.store import MissionStore
from companion.nav.fence import Fence
from companion.nav.geo import haversine_m
from companion.params import ParamService, estimator_config_from, follower_config_from
from companion.params import StatusText as ParamText
from companion.safety import KillRequest
from companion.vehicle import (
    ACCEPTED,
    DENIED,
    DRIVING_MODES,
    UNSUPPORTED,
    BaseState,
    CurrentChanged,
    FlightMode,
    HomeChanged,
    ItemReached,
    ModeChanged,
    Result,
    Vehicle,
    VehicleEvent,
)

COMPONENT_ID = 1
FIRMWARE_VERSION = (0, 1, 0)
EMERGENCY_DISARM_MAGIC = 21196
FORCE_ARM_MAGIC = 2989
STATUSTEXT_LEN = 50
# Mission seq 0 is home and is never driven (ArduPilot's convention). An upload whose seq 0 lies
# farther than this from home (or from the rover, before home is set) numbered a waypoint 0, as
# MAVSDK's Mission plugin does: the vehicle warns that it will not be driven. Above GPS error.
HOME_ITEM_TOLERANCE_M = 10.0

# MAV_SYS_STATUS_SENSOR bits
SENSOR_3D_MAG = 4
SENSOR_GPS = 32
SENSOR_MOTOR_OUTPUTS = 32768
SENSOR_BATTERY = 33554432
SENSOR_PREARM_CHECK = 268435456
# Present with a stored fence, enabled with FENCE_ENABLE, healthy unless breached (as ArduPilot:
# MAVProxy's fence module says "fence breach" whenever this health bit is clear).
SENSOR_GEOFENCE = 1048576

CAPABILITIES = (
    mavlink.MAV_PROTOCOL_CAPABILITY_MISSION_FLOAT
    | mavlink.MAV_PROTOCOL_CAPABILITY_PARAM_FLOAT
    | mavlink.MAV_PROTOCOL_CAPABILITY_MISSION_INT
    | mavlink.MAV_PROTOCOL_CAPABILITY_COMMAND_INT
    | mavlink.MAV_PROTOCOL_CAPABILITY_MAVLINK2
    | mavlink.MAV_PROTOCOL_CAPABILITY_MISSION_FENCE
    | mavlink.MAV_PROTOCOL_CAPABILITY_MISSION_RALLY
)

# Default telemetry rates (Hz) and the REQUEST_DATA_STREAM groups they belong to (ArduPilot's).
DEFAULT_RATES_HZ = {
    "SYS_STATUS": 1.0,
    "GPS_RAW_INT": 2.0,
    "GLOBAL_POSITION_INT": 4.0,
    "ATTITUDE": 4.0,
    "VFR_HUD": 2.0,
    "NAV_CONTROLLER_OUTPUT": 2.0,
    "MISSION_CURRENT": 1.0,
    "SERVO_OUTPUT_RAW": 2.0,
    "BATTERY_STATUS": 0.5,
    "HOME_POSITION": 0.2,
    "EXTENDED_SYS_STATE": 0.5,
}
STREAM_GROUPS = {
    mavlink.MAV_DATA_STREAM_EXTENDED_STATUS: ("SYS_STATUS", "GPS_RAW_INT", "MISSION_CURRENT",
                                              "NAV_CONTROLLER_OUTPUT", "BATTERY_STATUS", "EXTENDED_SYS_STATE"),
    mavlink.MAV_DATA_STREAM_RC_CHANNELS: ("SERVO_OUTPUT_RAW",),
    mavlink.MAV_DATA_STREAM_POSITION: ("GLOBAL_POSITION_INT",),
    mavlink.MAV_DATA_STREAM_EXTRA1: ("ATTITUDE",),
    mavlink.MAV_DATA_STREAM_EXTRA2: ("VFR_HUD",),
    mavlink.MAV_DATA_STREAM_EXTRA3: ("HOME_POSITION",),
}
MESSAGE_IDS = {name: getattr(mavlink, f"MAVLINK_MSG_ID_{name}") for name in DEFAULT_RATES_HZ}
MESSAGE_NAMES = {v: k for k, v in MESSAGE_IDS.items()}
# Approximate MAVLink 2 frame sizes, for the bandwidth budget.
FRAME_BYTES = {"SYS_STATUS": 43, "GPS_RAW_INT": 42, "GLOBAL_POSITION_INT": 40, "ATTITUDE": 40, "VFR_HUD": 32,
               "NAV_CONTROLLER_OUTPUT": 38, "MISSION_CURRENT": 14, "SERVO_OUTPUT_RAW": 33, "BATTERY_STATUS": 48,
               "HOME_POSITION": 64, "EXTENDED_SYS_STATE": 14}
# While a mission transfer runs on a link, bulk telemetry is held back on that link so the
# stop-and-wait exchange has the radio to itself; HEARTBEAT goes on, and these at most this often.
TRANSFER_TELEMETRY_HZ = {"GLOBAL_POSITION_INT": 1.0}
TRANSFER_MESSAGES = frozenset({"MISSION_COUNT", "MISSION_ITEM_INT", "MISSION_ITEM", "MISSION_REQUEST_LIST",
                               "MISSION_REQUEST_INT", "MISSION_REQUEST"})
TRANSFER_HOLD_S = 2.0  # a link counts as transferring this long after its last transfer message


@dataclass(frozen=True, slots=True)
class Outbound:
    message: Any
    link: Hashable | None = None  # None: every ground-station link
    skip_links: frozenset[Hashable] = frozenset()  # with link None: every link but these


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


def _fix_type(fix: RawFix | None) -> int:
    if fix is None:
        return mavlink.GPS_FIX_TYPE_NO_GPS
    if not fix.valid:
        return mavlink.GPS_FIX_TYPE_NO_FIX
    return {2: mavlink.GPS_FIX_TYPE_DGPS, 4: mavlink.GPS_FIX_TYPE_RTK_FIXED,
            5: mavlink.GPS_FIX_TYPE_RTK_FLOAT}.get(fix.fix_quality or 1, mavlink.GPS_FIX_TYPE_3D_FIX)


def statustext_chunks(severity: int, text: str, chunk_id: int) -> list[Any]:
    """STATUSTEXT carries 50 characters; longer texts go in numbered chunks (MAVLink 2 id/chunk_seq)."""
    raw = text.encode("utf-8", "replace")
    if len(raw) <= STATUSTEXT_LEN:
        return [mavlink.MAVLink_statustext_message(severity, raw, 0, 0)]
    pieces = [raw[i:i + STATUSTEXT_LEN] for i in range(0, len(raw), STATUSTEXT_LEN)]
    return [mavlink.MAVLink_statustext_message(severity, p, chunk_id, n) for n, p in enumerate(pieces)]


class GcsEndpoint:
    def __init__(self, vehicle: Vehicle, store: MissionStore, mission: MissionProtocol, params: ParamService,
                 system_id: int = 1, boot_s: float = 0.0, link_bytes_per_s: float = 5760.0) -> None:
        self.vehicle = vehicle
        self.store = store
        self.mission = mission
        self.params = params
        self.system_id = system_id
        self.boot_s = boot_s
        self.link_bytes_per_s = link_bytes_per_s
        self.rates_hz = dict(DEFAULT_RATES_HZ)
        self._next_due: dict[str, float] = {}
        self._next_heartbeat_s = 0.0
        self._backoff = 1.0
        self._chunk_id = 0
        self._transfer_links: dict[Hashable, float] = {}  # link -> its last mission transfer message
        self._transfer_sent_s: dict[str, float] = {}
        self.last_fix: RawFix | None = None
        self.motor_duty: tuple[float, float] = (0.0, 0.0)
        self.base_voltage_v = math.nan
        self.base_currents_a: tuple[float, float] = (math.nan, math.nan)
        self.commands_unsupported = 0
        for mission_type in (mavlink.MAV_MISSION_TYPE_FENCE, mavlink.MAV_MISSION_TYPE_RALLY):
            self._apply_stored(mission_type)  # what the store loaded at start
        vehicle.use_cursor(store)  # the store's cursor is the only one: the vehicle's runner drives by it

    def _apply_stored(self, mission_type: int) -> None:
        """Hand the vehicle the stored fence or rally points (at start, and after each upload)."""
        items = self.store.items(mission_type)
        if mission_type == mavlink.MAV_MISSION_TYPE_FENCE:
            self.vehicle.set_fence(Fence.from_items(items))
        elif mission_type == mavlink.MAV_MISSION_TYPE_RALLY:
            self.vehicle.set_rally(tuple((item.lat_deg, item.lon_deg) for item in items))

    # ----- inputs from the runtime ----------------------------------------------------------
    def receive(self, msg: Any, link: Hashable, now_s: float) -> list[Outbound]:
        mtype = msg.get_type()
        if mtype == "BAD_DATA":
            return []
        if getattr(msg, "get_srcSystem", lambda: 0)() == self.system_id and \
                msg.get_srcComponent() == COMPONENT_ID:
            return []  # our own echo
        if mtype == "HEARTBEAT":
            if msg.type == mavlink.MAV_TYPE_GCS:
                self.vehicle.on_gcs_heartbeat(now_s)
            return []
        if mtype == "RADIO_STATUS":
            self._on_radio_status(msg)
            return []
        if not self._for_us(msg):
            return []
        if mtype in ("COMMAND_LONG", "COMMAND_INT"):
            return self._on_command(msg, link, now_s)
        if mtype == "SET_MODE":
            result = self.vehicle.set_mode(msg.custom_mode, now_s)
            ack = mavlink.MAVLink_command_ack_message(mavlink.MAVLINK_MSG_ID_SET_MODE, result.code, 0, 0,
                                                      msg.get_srcSystem(), msg.get_srcComponent())
            out = [Outbound(ack, link)]
            if not result.ok:
                out += self._statustext(mavlink.MAV_SEVERITY_WARNING, result.text)
            return out
        if mtype == "REQUEST_DATA_STREAM":
            self.request_data_stream(msg.req_stream_id, msg.req_message_rate, bool(msg.start_stop))
            return []
        if mtype == "MANUAL_CONTROL":
            steering = msg.y if msg.y != 0 else msg.r
            self.vehicle.on_manual_control(msg.z / 1000.0, steering / 1000.0, now_s)
            return []
        if mtype == "FILE_TRANSFER_PROTOCOL":
            return [Outbound(self._ftp_nak(msg), link)]
        if mtype.startswith("PARAM_"):
            out = self.params.handle(msg, now_s, link)
            result = [Outbound(o.message, o.link) for o in out.messages]
            if out.changes:
                values = self.params.params
                self.vehicle.set_params(values, follower_config_from(values), estimator_config_from(values))
            for text in out.texts:
                result += self._statustext(text.severity, text.text)
            return result
        if mtype.startswith("MISSION_"):
            if mtype in TRANSFER_MESSAGES:
                self._transfer_links[link] = now_s
            return self._mission_outputs(self.mission.receive(msg, now_s), link, now_s)
        return []

    def on_gps_fix(self, fix: RawFix) -> None:
        self.last_fix = fix

    def on_motor_outputs(self, left: float, right: float) -> None:
        self.motor_duty = (left, right)

    def on_base_status(self, state: BaseState, voltage_v: float, currents_a: tuple[float, float]) -> None:
        self.base_voltage_v = voltage_v
        self.base_currents_a = currents_a

    def on_vehicle_events(self, events: tuple[VehicleEvent, ...], now_s: float) -> list[Outbound]:
        return self._events(events, now_s)

    def on_param_texts(self, texts: list[ParamText]) -> list[Outbound]:
        out: list[Outbound] = []
        for text in texts:
            out += self._statustext(text.severity, text.text)
        return out

    # ----- schedules ------------------------------------------------------------------------
    def tick(self, now_s: float) -> list[Outbound]:
        out: list[Outbound] = []
        if now_s >= self._next_heartbeat_s:
            out.append(Outbound(self.heartbeat()))
            self._next_heartbeat_s = now_s + 1.0
        scale = self._budget_scale()
        held = self.transfer_links(now_s)
        for name, rate in self.rates_hz.items():
            if rate <= 0.0:
                continue
            due = self._next_due.get(name, now_s)
            if now_s >= due:
                msg = self.build(name, now_s)
                if msg is not None:
                    out.append(Outbound(msg, skip_links=self._held_from(name, held, now_s)))
                self._next_due[name] = max(due + scale / rate, now_s)
        out += self._mission_outputs(self.mission.tick(now_s), None, now_s)
        out += [Outbound(o.message, o.link) for o in self.params.tick(now_s)]
        return out

    def transfer_links(self, now_s: float) -> frozenset[Hashable]:
        """Links with a mission transfer in progress: bulk telemetry is held back on them."""
        if not self.mission.busy:
            self._transfer_links.clear()
            return frozenset()
        return frozenset(k for k, t in self._transfer_links.items() if now_s - t <= TRANSFER_HOLD_S)

    def _held_from(self, name: str, held: frozenset[Hashable], now_s: float) -> frozenset[Hashable]:
        """The links a due telemetry message skips: the transferring ones, unless it is one of the
        few kept at a low rate and that rate allows it now."""
        if not held:
            return held
        rate = TRANSFER_TELEMETRY_HZ.get(name)
        if rate is not None and now_s - self._transfer_sent_s.get(name, -math.inf) >= 1.0 / rate:
            self._transfer_sent_s[name] = now_s
            return frozenset()
        return held

    # ----- message builders -----------------------------------------------------------------
    def heartbeat(self) -> Any:
        v = self.vehicle
        base_mode = mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
        if v.armed:
            base_mode |= mavlink.MAV_MODE_FLAG_SAFETY_ARMED
        if v.mode in DRIVING_MODES:
            base_mode |= mavlink.MAV_MODE_FLAG_GUIDED_ENABLED | mavlink.MAV_MODE_FLAG_AUTO_ENABLED
        if v.mode == FlightMode.MANUAL:
            base_mode |= mavlink.MAV_MODE_FLAG_MANUAL_INPUT_ENABLED
        status = mavlink.MAV_STATE_ACTIVE if v.active else mavlink.MAV_STATE_STANDBY
        return mavlink.MAVLink_heartbeat_message(mavlink.MAV_TYPE_GROUND_ROVER, mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA,
                                                 base_mode, int(v.mode), status, 3)

    def build(self, name: str, now_s: float) -> Any:
        return getattr(self, f"_msg_{name.lower()}")(now_s)

    def _boot_ms(self, now_s: float) -> int:
        return int((now_s - self.boot_s) * 1000) & 0xFFFFFFFF

    def _msg_sys_status(self, now_s: float) -> Any:
        v = self.vehicle
        present = SENSOR_3D_MAG | SENSOR_GPS | SENSOR_MOTOR_OUTPUTS | SENSOR_BATTERY | SENSOR_PREARM_CHECK
        enabled = present
        if v.fence.present:
            present |= SENSOR_GEOFENCE
            if v.fence_enabled:
                enabled |= SENSOR_GEOFENCE
        # As ArduPilot: the fence bit is healthy unless the rover is outside an enforced fence (a
        # clear bit makes MAVProxy announce "fence breach" at connect).
        health = SENSOR_GEOFENCE if v.fence_breach is None else 0
        if v.heading_deg is not None:
            health |= SENSOR_3D_MAG
        if v.gps_ok(now_s):
            health |= SENSOR_GPS
        if v.base.connected and not v.base.killed:
            health |= SENSOR_MOTOR_OUTPUTS
        if math.isfinite(self.base_voltage_v):
            health |= SENSOR_BATTERY
        if not v.prearm_failures(now_s):
            health |= SENSOR_PREARM_CHECK
        mv = int(self.base_voltage_v * 1000) if math.isfinite(self.base_voltage_v) else 65535
        return mavlink.MAVLink_sys_status_message(present, enabled, health, 0, mv, -1, -1, 0, 0, 0, 0, 0, 0)

    def _msg_gps_raw_int(self, now_s: float) -> Any:
        f = self.last_fix
        fix_type = _fix_type(f)
        if f is None or not f.valid or f.lat_deg is None or f.lon_deg is None:
            return mavlink.MAVLink_gps_raw_int_message(int(now_s * 1e6), fix_type, 0, 0, 0, 65535, 65535, 65535,
                                                       65535, 0 if f is None else (f.num_sats or 0))
        eph = int(min(65534, (f.hdop or 99.99) * 100))
        vel = int(min(65534, (f.speed_mps or 0.0) * 100))
        cog = int((f.course_deg or 0.0) * 100) % 36000
        return mavlink.MAVLink_gps_raw_int_message(
            int(f.t_s * 1e6), fix_type, int(round(f.lat_deg * 1e7)), int(round(f.lon_deg * 1e7)),
            int((f.alt_m or 0.0) * 1000), eph, 65535, vel, cog, f.num_sats or 255)

    def _msg_global_position_int(self, now_s: float) -> Any:
        v = self.vehicle
        ll = v.position_ll(now_s)
        pose = v.pose(now_s)
        heading = v.heading_deg
        hdg = int(heading * 100) % 36000 if heading is not None else 65535
        if ll is None or pose is None:
            return mavlink.MAVLink_global_position_int_message(self._boot_ms(now_s), 0, 0, 0, 0, 0, 0, 0, hdg)
        return mavlink.MAVLink_global_position_int_message(
            self._boot_ms(now_s), int(round(ll[0] * 1e7)), int(round(ll[1] * 1e7)), 0, 0,
            int(pose.vn_mps * 100), int(pose.ve_mps * 100), 0, hdg)

    def _msg_attitude(self, now_s: float) -> Any:
        heading = self.vehicle.heading_deg or 0.0
        yaw = math.radians((heading + 180.0) % 360.0 - 180.0)
        return mavlink.MAVLink_attitude_message(self._boot_ms(now_s), 0.0, 0.0, yaw, 0.0, 0.0, 0.0)

    def _msg_vfr_hud(self, now_s: float) -> Any:
        pose = self.vehicle.pose(now_s)
        speed = pose.speed_mps if pose is not None else 0.0
        heading = int(self.vehicle.heading_deg or 0.0) % 360
        throttle = int(round(50.0 * (abs(self.motor_duty[0]) + abs(self.motor_duty[1]))))
        return mavlink.MAVLink_vfr_hud_message(speed, speed, heading, throttle, 0.0, 0.0)

    def _msg_nav_controller_output(self, now_s: float) -> Any:
        nav = self.vehicle.last_nav
        if nav is None:
            return mavlink.MAVLink_nav_controller_output_message(0.0, 0.0, 0, 0, 0, 0.0, 0.0, 0.0)
        bearing = int(round(nav.target_bearing_deg)) % 360
        if bearing > 180:
            bearing -= 360
        return mavlink.MAVLink_nav_controller_output_message(
            0.0, 0.0, bearing, bearing, int(min(65535, nav.wp_dist_m)), 0.0, 0.0, float(nav.xtrack_m))

    def _msg_mission_current(self, now_s: float) -> Any:
        v = self.vehicle
        if v.mission_finished:
            state = mavlink.MISSION_STATE_COMPLETE
        elif v.mode == FlightMode.AUTO and v.armed:
            state = mavlink.MISSION_STATE_ACTIVE
        elif v.mission is not None and v.mission.items:
            state = mavlink.MISSION_STATE_NOT_STARTED
        else:
            state = mavlink.MISSION_STATE_NO_MISSION
        return self.mission.mission_current_msg(mission_state=state,
                                                mission_mode=1 if v.mode == FlightMode.AUTO else 0)

    def _msg_servo_output_raw(self, now_s: float) -> Any:
        left, right = self.motor_duty
        # ArduPilot skid steering: SERVO1 = throttle left, SERVO3 = throttle right, 1500 us neutral.
        pwm = [1500, 0, 1500, 0, 0, 0, 0, 0]
        pwm[0] = int(round(1500 + 500 * left))
        pwm[2] = int(round(1500 + 500 * right))
        return mavlink.MAVLink_servo_output_raw_message(int(now_s * 1e6) & 0xFFFFFFFF, 0, *pwm)

    def _msg_battery_status(self, now_s: float) -> Any:
        volts = [65535] * 10
        if math.isfinite(self.base_voltage_v):
            volts[0] = int(self.base_voltage_v * 1000)
        currents = [c for c in self.base_currents_a if math.isfinite(c)]
        current_ca = int(sum(currents) * 100) if currents else -1
        return mavlink.MAVLink_battery_status_message(0, mavlink.MAV_BATTERY_FUNCTION_ALL,
                                                      mavlink.MAV_BATTERY_TYPE_LIPO, 32767, volts, current_ca,
                                                      -1, -1, -1)

    def _msg_home_position(self, now_s: float) -> Any:
        home = self.vehicle.home
        if home is None:
            return None
        lat, lon, alt = home
        return mavlink.MAVLink_home_position_message(int(round(lat * 1e7)), int(round(lon * 1e7)), int(alt * 1000),
                                                     0.0, 0.0, 0.0, [1.0, 0.0, 0.0, 0.0], 0.0, 0.0, 0.0)

    def _msg_extended_sys_state(self, now_s: float) -> Any:
        return mavlink.MAVLink_extended_sys_state_message(mavlink.MAV_VTOL_STATE_UNDEFINED,
                                                          mavlink.MAV_LANDED_STATE_UNDEFINED)

    def autopilot_version(self) -> Any:
        major, minor, patch = FIRMWARE_VERSION
        sw = (major << 24) | (minor << 16) | (patch << 8) | 255  # FIRMWARE_VERSION_TYPE_OFFICIAL
        uid = 0x524F564552000000 | self.system_id  # "ROVER" + sysid
        return mavlink.MAVLink_autopilot_version_message(CAPABILITIES, sw, 0, 0, 0, [0] * 8, [0] * 8, [0] * 8,
                                                         0, 0, uid)

    # ----- commands -------------------------------------------------------------------------
    def _on_command(self, msg: Any, link: Hashable, now_s: float) -> list[Outbound]:
        cmd = msg.command
        is_int = msg.get_type() == "COMMAND_INT"
        p = [msg.param1, msg.param2, msg.param3, msg.param4]
        if is_int:
            x_deg, y_deg = msg.x / 1e7, msg.y / 1e7
        else:
            x_deg, y_deg = msg.param5, msg.param6
        extra: list[Outbound] = []
        v = self.vehicle
        result: Result
        if cmd == mavlink.MAV_CMD_COMPONENT_ARM_DISARM:
            if p[0] >= 0.5:
                result = v.arm(now_s, force=int(p[1]) == FORCE_ARM_MAGIC)
            else:
                result = v.disarm(now_s, force=True, emergency=int(p[1]) == EMERGENCY_DISARM_MAGIC)
        elif cmd == mavlink.MAV_CMD_DO_FLIGHTTERMINATION:
            if p[0] >= 0.5:
                result = v.kill(KillRequest.FLIGHT_TERMINATION)
            else:
                result = Result(DENIED, "Flight termination is cleared by arming, not by param1=0")
        elif cmd == mavlink.MAV_CMD_DO_SET_MODE:
            result = v.set_mode(int(p[1]), now_s)
        elif cmd == mavlink.MAV_CMD_MISSION_START:
            result = v.mission_start(now_s, int(p[0]))
        elif cmd in (mavlink.MAV_CMD_REQUEST_MESSAGE, mavlink.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES,
                     mavlink.MAV_CMD_GET_HOME_POSITION):
            wanted = {mavlink.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES: mavlink.MAVLINK_MSG_ID_AUTOPILOT_VERSION,
                      mavlink.MAV_CMD_GET_HOME_POSITION: mavlink.MAVLINK_MSG_ID_HOME_POSITION}.get(cmd, int(p[0]))
            reply = self._requested_message(wanted, now_s)
            if reply is None:
                # No text: HOME_POSITION is polled (MAVSDK asks three times a second until home is
                # set), and a STATUSTEXT for every refused poll would flood the ground station.
                result = Result(DENIED if wanted == mavlink.MAVLINK_MSG_ID_HOME_POSITION else UNSUPPORTED)
            else:
                result = Result(ACCEPTED)
                extra.append(Outbound(reply, link))
        elif cmd == mavlink.MAV_CMD_SET_MESSAGE_INTERVAL:
            result = self._set_interval(int(p[0]), p[1])
        elif cmd == mavlink.MAV_CMD_DO_SET_HOME:
            result = v.set_home(x_deg, y_deg, msg.param7 if not is_int else msg.z, now_s, use_current=p[0] >= 0.5)
        elif cmd == mavlink.MAV_CMD_DO_CHANGE_SPEED:
            result = v.change_speed(p[1])
        elif cmd == mavlink.MAV_CMD_DO_SET_MISSION_CURRENT:
            result = self._set_current(int(p[0]), now_s, extra)
        elif cmd == mavlink.MAV_CMD_DO_REPOSITION:
            result = v.goto(x_deg, y_deg, now_s)
        else:
            self.commands_unsupported += 1
            result = Result(UNSUPPORTED)
        out = [Outbound(self._ack(msg, result), link)] + extra
        if result.text and not result.ok and not result.announced:  # PreArm is said once, as its CRITICAL event
            out += self._statustext(mavlink.MAV_SEVERITY_WARNING, result.text)
        out += self._events(v.take_events(), now_s)
        return out

    def _set_current(self, seq: int, now_s: float, extra: list[Outbound]) -> Result:
        if seq == -1:
            return Result(ACCEPTED)
        result = self.vehicle.set_current(seq)
        if result.ok:
            sc = self.mission.set_current(seq)
            extra += self._mission_outputs(sc.outputs, None, now_s, apply_current=False)
        return result

    def _requested_message(self, msg_id: int, now_s: float) -> Any:
        if msg_id == mavlink.MAVLINK_MSG_ID_AUTOPILOT_VERSION:
            return self.autopilot_version()
        if msg_id == mavlink.MAVLINK_MSG_ID_HEARTBEAT:
            return self.heartbeat()
        name = MESSAGE_NAMES.get(msg_id)
        if name is None:
            return None
        return self.build(name, now_s)

    def _set_interval(self, msg_id: int, interval_us: float) -> Result:
        name = MESSAGE_NAMES.get(msg_id)
        if name is None:
            return Result(UNSUPPORTED, f"Message {msg_id} is not streamed by this vehicle")
        if interval_us < 0:
            self.rates_hz[name] = 0.0
        elif interval_us == 0:
            self.rates_hz[name] = DEFAULT_RATES_HZ[name]
        else:
            self.rates_hz[name] = min(50.0, 1e6 / interval_us)
        self._next_due.pop(name, None)
        return Result(ACCEPTED)

    def request_data_stream(self, stream_id: int, rate_hz: float, start: bool) -> None:
        names = [n for group in STREAM_GROUPS.values() for n in group] if stream_id == mavlink.MAV_DATA_STREAM_ALL \
            else list(STREAM_GROUPS.get(stream_id, ()))
        for name in names:
            self.rates_hz[name] = min(50.0, float(rate_hz)) if start and rate_hz > 0 else 0.0
            self._next_due.pop(name, None)

    def _ack(self, msg: Any, result: Result) -> Any:
        return mavlink.MAVLink_command_ack_message(msg.command, result.code, 0, 0, msg.get_srcSystem(),
                                                  msg.get_srcComponent())

    @staticmethod
    def _ftp_nak(msg: Any) -> Any:
        """MAVLink FTP is not offered: NAK every request at once, so MAVProxy and QGC fall back to
        PARAM_REQUEST_LIST instead of waiting for a timeout."""
        req = bytes(msg.payload)
        seq = int.from_bytes(req[0:2], "little")
        session = req[2] if len(req) > 2 else 0
        opcode = req[3] if len(req) > 3 else 0
        payload = bytearray(251)
        payload[0:2] = ((seq + 1) & 0xFFFF).to_bytes(2, "little")
        payload[2] = session
        payload[3] = 129  # NAK
        payload[4] = 1  # size
        payload[5] = opcode  # req_opcode
        payload[12] = 1  # kErrFail
        return mavlink.MAVLink_file_transfer_protocol_message(0, msg.get_srcSystem(), msg.get_srcComponent(),
                                                              list(payload))

    # ----- events ---------------------------------------------------------------------------
    def _statustext(self, severity: int, text: str, link: Hashable | None = None) -> list[Outbound]:
        self._chunk_id = (self._chunk_id % 65535) + 1
        return [Outbound(m, link) for m in statustext_chunks(severity, text, self._chunk_id)]

    def _events(self, events: tuple[VehicleEvent, ...], now_s: float) -> list[Outbound]:
        out: list[Outbound] = []
        for ev in events:
            said = event_text(ev)  # the sentence, if the event is said (companion.mavlink.texts)
            if said is not None:
                out += self._statustext(*said)
            if isinstance(ev, ItemReached):
                out.append(Outbound(self.mission.item_reached_msg(ev.seq)))
            elif isinstance(ev, CurrentChanged):  # the runner moved the store's cursor: say so
                out.append(Outbound(self._msg_mission_current(now_s)))
            elif isinstance(ev, ModeChanged):
                out.append(Outbound(self.heartbeat()))
            elif isinstance(ev, HomeChanged):
                # Home is in force whether or not the disk takes it (a full SD card never stops
                # the loop): a refused write is a value, said once per change.
                failed = self.store.set_home(ev.lat_deg, ev.lon_deg, ev.alt_m)
                if failed is not None:
                    out += self._statustext(mavlink.MAV_SEVERITY_ERROR,
                                            f"Home set but not saved: {failed.reason.value}")
                msg = self._msg_home_position(now_s)
                if msg is not None:
                    out.append(Outbound(msg))
        return out

    def _mission_outputs(self, outputs: list[Any], link: Hashable | None, now_s: float,
                         apply_current: bool = True) -> list[Outbound]:
        out: list[Outbound] = []
        for item in outputs:
            if not isinstance(item, MissionEvent):
                out.append(Outbound(item, link))
                continue
            if isinstance(item, MissionChanged) and item.mission_type == mavlink.MAV_MISSION_TYPE_MISSION:
                self.vehicle.set_mission(self.store.mission())
                out += self._events(self.vehicle.take_events(), now_s)
                out += self._home_item_warning(link, now_s)
            elif isinstance(item, MissionChanged):
                self._apply_stored(item.mission_type)
            elif isinstance(item, MissionCurrentChanged) and apply_current:
                self.vehicle.set_current(item.seq)
                out += self._events(self.vehicle.take_events(), now_s)
            elif isinstance(item, TransferFailed | RequestRefused):
                out += self._statustext(item.severity if hasattr(item, "severity") else 4, item.text, link)
            elif isinstance(item, GuidedItemReceived):
                result = self.vehicle.goto(item.item.lat_deg, item.item.lon_deg, now_s)
                code = mavlink.MAV_MISSION_ACCEPTED if result.ok else mavlink.MAV_MISSION_DENIED
                out.append(Outbound(self.mission.guided_ack_msg(item, code), link))
                if not result.ok:
                    out += self._statustext(mavlink.MAV_SEVERITY_WARNING, result.text, link)
        return out

    def _home_item_warning(self, link: Hashable | None, now_s: float) -> list[Outbound]:
        """A WARNING when the uploaded seq 0 (home, not driven) is far from home or the rover."""
        home = self.store.home
        where = self.vehicle.home[:2] if self.vehicle.home is not None else self.vehicle.position_ll(now_s)
        if home is None or self.store.item_count == 0 or where is None:
            return []
        off_m = haversine_m(home.lat_deg, home.lon_deg, *where)
        if off_m <= HOME_ITEM_TOLERANCE_M:
            return []
        return self._statustext(mavlink.MAV_SEVERITY_WARNING, f"Mission seq 0 is home, {off_m:.0f} m away: not driven",
                                link)

    def _on_radio_status(self, msg: Any) -> None:
        # SiK radios report their transmit buffer's free space in percent: back off while it fills.
        if msg.txbuf < 30:
            self._backoff = min(8.0, self._backoff * 2.0)
        elif msg.txbuf > 70:
            self._backoff = max(1.0, self._backoff / 1.5)

    def _budget_scale(self) -> float:
        """Stretch every interval so telemetry stays within 40 % of the link (room for missions)."""
        bytes_per_s = sum(FRAME_BYTES[n] * r for n, r in self.rates_hz.items() if r > 0)
        budget = 0.4 * self.link_bytes_per_s
        return max(1.0, bytes_per_s / budget) * self._backoff

    def _for_us(self, msg: Any) -> bool:
        ts = getattr(msg, "target_system", 0)
        tc = getattr(msg, "target_component", 0)
        return ts in (0, self.system_id) and tc in (0, COMPONENT_ID)
