"""Mission validation: what a mission item may contain, and the error that says what is wrong.

This module owns the rules every mission must pass before the companion stores or flies it, and
``MissionError``, the one exception for a rejected mission. The same error serves files (its
``source`` is the path) and the MAVLink upload (``source`` is "upload"): its message is for a
person, its ``result_code`` is the MAV_MISSION_RESULT a mission-protocol endpoint replies with.

Rules (MAVLink common.xml semantics; ArduPilot Rover behaviour where MAVLink leaves room):

* Commands: only ``items.SUPPORTED_COMMANDS`` (the table in docs/navigation.md); anything else is
  MAV_MISSION_UNSUPPORTED.
* NAV_WAYPOINT, NAV_LOITER_TIME and NAV_LOITER_UNLIM: a global frame (0, 3, 5, 6, 10, 11); finite
  latitude within -90..90, longitude within -180..180 and a finite altitude within
  +/-``MAX_ALTITUDE_M``. A waypoint's hold time (param1) and acceptance radius (param2) finite and not
  negative; pass radius (param3) finite; yaw (param4) finite or NaN (MAVLink: NaN keeps the current yaw
  mode; a rover ignores it). Upper bounds from what ArduPilot can store: a hold time of at most
  ``MAX_HOLD_S`` (AP_Mission keeps it in 16 bits of seconds), an acceptance and a pass radius of at
  most ``MAX_RADIUS_M`` (8 bits of metres): a 3.4e38 m radius (a float's largest) would "reach" every
  waypoint at once. NAV_LOITER_TIME: the time (param1) 0..``MAX_HOLD_S`` s; the rest is ignored, as
  ArduPilot Rover does.
* NAV_DELAY and CONDITION_DELAY: a delay (param1) of 0..``MAX_HOLD_S`` s; NAV_DELAY's time of day,
  param1 -1, with a UTC hour 0..23, minute and second 0..59 in param2-4, each -1 to leave it out (not all
  three); CONDITION_DISTANCE: 0..``MAX_CONDITION_DISTANCE_M`` m (param1).
* DO_JUMP: the target (param1) a whole seq of this mission other than its own; the repeat count
  (param2) -1 (forever) or 0..``MAX_JUMP_REPEAT``; a lap repeated forever must hold a navigation item.
* DO_SET_HOME: param1 1 (the rover's position) or 0 with a valid latitude and longitude (not 0, 0).
* DO_SET_SERVO / DO_REPEAT_SERVO: one of the base's servo channels (``outputs.SERVO_CHANNELS``; the
  motors' 1 and 3 named as such), PWM ``MIN_PWM_US``..``MAX_PWM_US`` us (SERVOn_MIN..MAX is checked
  when the item runs: parameters change), a repeat count -1 or 0..``outputs.REPEAT_COUNT_MAX`` and a
  cycle time within the outputs' limits; DO_SET_RELAY / DO_REPEAT_RELAY: a relay 0..RELAY_COUNT-1, a
  whole setting (0 off, 1 on, another toggles), or a repeat count and cycle as for a servo.
* DO_SET_REVERSE: param1 0 (forward) or 1 (backward).
* Items without a location (RTL, NAV_DELAY, DO_ and CONDITION_ items): frame MISSION (2), or any of the
  global frames, because Mission Planner writes every row of a .waypoints file with frame 3 and
  ArduPilot ignores the frame of a command without a location. Their x/y/z are not checked.
* DO_CHANGE_SPEED: speed type (param1) finite. Speed (param2) is -1 (no change), -2 (back to
  the default speed; both per common.xml, whose minValue is -2) or 0..``MAX_SPEED_MPS`` m/s.
  Speeds below 0.05 m/s, 0 included, change nothing on ArduPilot Rover (AR_WPNav's
  set_speed_max refuses them) and must change nothing here either; that is the follower's job,
  the validator accepts them. Throttle (param3) is -1, -2 or 0..100 %.
* A mission: home has seq 0 and is a NAV_WAYPOINT; the items are numbered 1..N in order;
  ``cruise_speed_mps`` is None or within 0 < v <= ``MAX_SPEED_MPS``.
"""

from __future__ import annotations

import math

from companion.mission import items as mi
from companion.outputs import (
    RELAY_COUNT,
    REPEAT_COUNT_MAX,
    REPEAT_FOREVER,
    REPEAT_PERIOD_MAX_S,
    REPEAT_PERIOD_MIN_S,
    SERVO_CHANNELS,
)

MAV_MISSION_ACCEPTED = 0
MAV_MISSION_ERROR = 1
MAV_MISSION_UNSUPPORTED_FRAME = 2
MAV_MISSION_UNSUPPORTED = 3
MAV_MISSION_INVALID_PARAM1 = 6
MAV_MISSION_INVALID_PARAM2 = 7
MAV_MISSION_INVALID_PARAM3 = 8
MAV_MISSION_INVALID_PARAM4 = 9
MAV_MISSION_INVALID_PARAM5_X = 10
MAV_MISSION_INVALID_PARAM6_Y = 11
MAV_MISSION_INVALID_PARAM7 = 12
MAV_MISSION_INVALID_SEQUENCE = 13

# A speed above this is almost surely a unit mistake (km/h typed as m/s): the paper's rover
# drives below 1 m/s, and a 10 m/s ground rover is already fast.
MAX_SPEED_MPS = 10.0
MAX_HOLD_S = 65535.0
MAX_RADIUS_M = 255.0
MAX_ALTITUDE_M = 21_474_836.47  # ArduPilot's Location: int32 centimetres
SPEED_NO_CHANGE = -1.0
SPEED_DEFAULT = -2.0
MAX_CONDITION_DISTANCE_M = 100_000.0
JUMP_FOREVER = -1
MAX_JUMP_SEQ = 65535  # MISSION_ITEM seq is 16 bits
MAX_JUMP_REPEAT = 32767  # AP_Mission keeps the repeat count in an int16
# The base's outputs (companion.outputs): servo channels 5-7 (1 and 3 are the motors), relays 0-3. A pulse
# width beyond SERVOn_MIN..MAX (parameters, which can change after an upload) is refused when the item runs.
MOTOR_CHANNELS = {1: "left", 3: "right"}  # ArduPilot Rover skid steering (SERVO_OUTPUT_RAW's servo1 and servo3)
MIN_PWM_US = 500
MAX_PWM_US = 2500

GLOBAL_FRAMES = frozenset(
    {
        mi.MAV_FRAME_GLOBAL,
        mi.MAV_FRAME_GLOBAL_RELATIVE_ALT,
        mi.MAV_FRAME_GLOBAL_INT,
        mi.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT,
        mi.MAV_FRAME_GLOBAL_TERRAIN_ALT,
        mi.MAV_FRAME_GLOBAL_TERRAIN_ALT_INT,
    }
)
NON_LOCATION_FRAMES = GLOBAL_FRAMES | {mi.MAV_FRAME_MISSION}

COMMAND_NAMES = {
    mi.MAV_CMD_NAV_WAYPOINT: "NAV_WAYPOINT",
    mi.MAV_CMD_NAV_LOITER_UNLIM: "NAV_LOITER_UNLIM",
    mi.MAV_CMD_NAV_LOITER_TIME: "NAV_LOITER_TIME",
    mi.MAV_CMD_NAV_RETURN_TO_LAUNCH: "NAV_RETURN_TO_LAUNCH",
    mi.MAV_CMD_NAV_DELAY: "NAV_DELAY",
    mi.MAV_CMD_CONDITION_DELAY: "CONDITION_DELAY",
    mi.MAV_CMD_CONDITION_DISTANCE: "CONDITION_DISTANCE",
    mi.MAV_CMD_DO_JUMP: "DO_JUMP",
    mi.MAV_CMD_DO_CHANGE_SPEED: "DO_CHANGE_SPEED",
    mi.MAV_CMD_DO_SET_HOME: "DO_SET_HOME",
    mi.MAV_CMD_DO_SET_RELAY: "DO_SET_RELAY",
    mi.MAV_CMD_DO_REPEAT_RELAY: "DO_REPEAT_RELAY",
    mi.MAV_CMD_DO_SET_SERVO: "DO_SET_SERVO",
    mi.MAV_CMD_DO_REPEAT_SERVO: "DO_REPEAT_SERVO",
    mi.MAV_CMD_DO_SET_REVERSE: "DO_SET_REVERSE",
}


class MissionError(ValueError):
    """A mission (or one item of it) that cannot be accepted.

    :param source: where the mission came from: a file path, or "upload".
    :param problem: what is wrong, in words a person understands.
    :param seq: the item's sequence number (0 = home), when one item is at fault.
    :param where: position in the source, e.g. "line 4" (WPL) or "item 3" (.plan).
    :param result_code: the MAV_MISSION_RESULT to answer a mission upload with.
    """

    def __init__(
        self,
        source: str,
        problem: str,
        *,
        seq: int | None = None,
        where: str | None = None,
        result_code: int = MAV_MISSION_ERROR,
    ) -> None:
        self.source = source
        self.problem = problem
        self.seq = seq
        self.where = where
        self.result_code = result_code
        super().__init__(self._message())

    def _message(self) -> str:
        if self.where is not None and self.seq is not None:
            return f"{self.source}: {self.where} (seq {self.seq}): {self.problem}"
        if self.seq is not None:
            return f"{self.source}: seq {self.seq}: {self.problem}"
        if self.where is not None:
            return f"{self.source}: {self.where}: {self.problem}"
        return f"{self.source}: {self.problem}"

    def located(self, source: str, where: str | None) -> MissionError:
        """The same problem, reported at another place (e.g. a file line instead of a bare seq)."""
        return MissionError(source, self.problem, seq=self.seq, where=where, result_code=self.result_code)


def invalid_param_result(param_index: int) -> int:
    """MAV_MISSION_INVALID_PARAMn for param n = 1..7 (5 = x/latitude, 6 = y/longitude, 7 = z)."""
    if not 1 <= param_index <= 7:
        raise ValueError(f"mission items have params 1..7, not {param_index}")
    return MAV_MISSION_INVALID_PARAM1 + param_index - 1


def mission_result(error: BaseException | None) -> int:
    """The MAV_MISSION_RESULT for an outcome: ACCEPTED for None, the error's code, or ERROR."""
    if error is None:
        return MAV_MISSION_ACCEPTED
    if isinstance(error, MissionError):
        return error.result_code
    return MAV_MISSION_ERROR


def command_label(command: int) -> str:
    """'NAV_WAYPOINT (16)' for a known command, 'command 22' otherwise."""
    name = COMMAND_NAMES.get(command)
    return f"{name} ({command})" if name else f"command {command}"


def _fmt_frames(frames: frozenset[int]) -> str:
    return ", ".join(str(f) for f in sorted(frames))


def _bad(item: mi.MissionItem, source: str, where: str | None, problem: str, code: int) -> MissionError:
    return MissionError(source, problem, seq=item.seq, where=where, result_code=code)


def validate_item(item: mi.MissionItem, source: str, *, where: str | None = None) -> None:
    """Raise MissionError if ``item`` is not something this rover can fly; return None if it is.

    :param source: file path or "upload", for the message.
    :param where: optional position in the source ("line 4", "item 3"), for the message.
    """
    if item.command not in mi.SUPPORTED_COMMANDS:
        supported = ", ".join(command_label(c) for c in sorted(mi.SUPPORTED_COMMANDS))
        raise _bad(
            item,
            source,
            where,
            f"{command_label(item.command)} is not supported (supported: {supported})",
            MAV_MISSION_UNSUPPORTED,
        )
    if item.has_location:
        _validate_position(item, source, where)
    elif item.frame not in NON_LOCATION_FRAMES:
        raise _bad(
            item,
            source,
            where,
            f"frame {item.frame} is not supported for {command_label(item.command)} "
            f"(use {mi.MAV_FRAME_MISSION} MISSION, or a global frame {_fmt_frames(GLOBAL_FRAMES)})",
            MAV_MISSION_UNSUPPORTED_FRAME,
        )
    check = _PARAM_CHECKS.get(item.command)
    if check is not None:
        check(item, source, where)


def _validate_position(item: mi.MissionItem, source: str, where: str | None) -> None:
    """A global frame and a latitude, longitude and altitude ArduPilot's Location can hold."""
    if item.frame not in GLOBAL_FRAMES:
        what = "a waypoint" if item.command == mi.MAV_CMD_NAV_WAYPOINT else command_label(item.command)
        raise _bad(
            item,
            source,
            where,
            f"frame {item.frame} is not supported for {what} (use a global frame: {_fmt_frames(GLOBAL_FRAMES)})",
            MAV_MISSION_UNSUPPORTED_FRAME,
        )
    _validate_lat_lon(item, source, where)
    if not math.isfinite(item.alt_m):
        raise _bad(item, source, where, f"altitude {item.alt_m} is not a finite number", MAV_MISSION_INVALID_PARAM7)
    if abs(item.alt_m) > MAX_ALTITUDE_M:
        raise _bad(item, source, where, f"altitude {item.alt_m:g} m is outside +/-{MAX_ALTITUDE_M:g} m",
                   MAV_MISSION_INVALID_PARAM7)


def _validate_lat_lon(item: mi.MissionItem, source: str, where: str | None) -> None:
    if not math.isfinite(item.lat_deg):
        raise _bad(
            item,
            source,
            where,
            f"latitude {item.lat_deg} is not a finite number",
            MAV_MISSION_INVALID_PARAM5_X,
        )
    if abs(item.lat_deg) > 90.0:
        raise _bad(item, source, where, f"latitude {item.lat_deg} is outside -90..90", MAV_MISSION_INVALID_PARAM5_X)
    if not math.isfinite(item.lon_deg):
        raise _bad(
            item,
            source,
            where,
            f"longitude {item.lon_deg} is not a finite number",
            MAV_MISSION_INVALID_PARAM6_Y,
        )
    if abs(item.lon_deg) > 180.0:
        raise _bad(
            item,
            source,
            where,
            f"longitude {item.lon_deg} is outside -180..180",
            MAV_MISSION_INVALID_PARAM6_Y,
        )


def _validate_waypoint(item: mi.MissionItem, source: str, where: str | None) -> None:
    if not math.isfinite(item.param1):
        raise _bad(
            item,
            source,
            where,
            f"hold time (param1) {item.param1} is not a finite number",
            MAV_MISSION_INVALID_PARAM1,
        )
    if item.param1 < 0.0:
        raise _bad(item, source, where, f"hold time (param1) {item.param1} s is negative", MAV_MISSION_INVALID_PARAM1)
    if item.param1 > MAX_HOLD_S:
        raise _bad(item, source, where, f"hold time (param1) {item.param1:g} s is above {MAX_HOLD_S:g} s",
                   MAV_MISSION_INVALID_PARAM1)
    if not math.isfinite(item.param2):
        raise _bad(
            item,
            source,
            where,
            f"acceptance radius (param2) {item.param2} is not a finite number",
            MAV_MISSION_INVALID_PARAM2,
        )
    if item.param2 < 0.0:
        raise _bad(
            item,
            source,
            where,
            f"acceptance radius (param2) {item.param2} m is negative",
            MAV_MISSION_INVALID_PARAM2,
        )
    if item.param2 > MAX_RADIUS_M:
        raise _bad(item, source, where, f"acceptance radius (param2) {item.param2:g} m is above {MAX_RADIUS_M:g} m",
                   MAV_MISSION_INVALID_PARAM2)
    if not math.isfinite(item.param3):
        raise _bad(
            item,
            source,
            where,
            f"pass radius (param3) {item.param3} is not a finite number",
            MAV_MISSION_INVALID_PARAM3,
        )
    if abs(item.param3) > MAX_RADIUS_M:
        raise _bad(item, source, where, f"pass radius (param3) {item.param3:g} m is beyond +/-{MAX_RADIUS_M:g} m",
                   MAV_MISSION_INVALID_PARAM3)
    if math.isinf(item.param4):
        raise _bad(
            item,
            source,
            where,
            f"yaw (param4) {item.param4} is infinite (use NaN for 'no yaw')",
            MAV_MISSION_INVALID_PARAM4,
        )


def _is_sentinel_or_within(value: float, high: float) -> bool:
    return value in (SPEED_NO_CHANGE, SPEED_DEFAULT) or 0.0 <= value <= high


def _validate_change_speed(item: mi.MissionItem, source: str, where: str | None) -> None:
    if not math.isfinite(item.param1):
        raise _bad(
            item,
            source,
            where,
            f"speed type (param1) {item.param1} is not a finite number",
            MAV_MISSION_INVALID_PARAM1,
        )
    if not math.isfinite(item.param2):
        raise _bad(
            item,
            source,
            where,
            f"speed (param2) {item.param2} is not a finite number",
            MAV_MISSION_INVALID_PARAM2,
        )
    if item.param2 > MAX_SPEED_MPS:
        raise _bad(
            item,
            source,
            where,
            f"speed (param2) {item.param2} m/s is above the {MAX_SPEED_MPS:g} m/s limit",
            MAV_MISSION_INVALID_PARAM2,
        )
    if not _is_sentinel_or_within(item.param2, MAX_SPEED_MPS):
        raise _bad(
            item,
            source,
            where,
            f"speed (param2) {item.param2} m/s is invalid: use -1 (no change), "
            f"-2 (default speed) or 0..{MAX_SPEED_MPS:g} m/s",
            MAV_MISSION_INVALID_PARAM2,
        )
    if not math.isfinite(item.param3) or not _is_sentinel_or_within(item.param3, 100.0):
        raise _bad(
            item,
            source,
            where,
            f"throttle (param3) {item.param3} is invalid: use -1 (no change), -2 (default throttle) or 0..100 %",
            MAV_MISSION_INVALID_PARAM3,
        )


def _finite_within(item: mi.MissionItem, source: str, where: str | None, index: int, name: str, unit: str,
                   low: float, high: float) -> float:
    """param ``index`` (1..4) is a finite number within low..high, else a refusal naming it."""
    value = (item.param1, item.param2, item.param3, item.param4)[index - 1]
    label = f"{name} (param{index})"
    if not math.isfinite(value):
        raise _bad(item, source, where, f"{label} {value} is not a finite number", invalid_param_result(index))
    if not low <= value <= high:
        raise _bad(item, source, where, f"{label} {value:g}{unit} is outside {low:g}..{high:g}{unit}",
                   invalid_param_result(index))
    return value


def _whole_within(item: mi.MissionItem, source: str, where: str | None, index: int, name: str,
                  low: int, high: int, extra: str = "") -> int:
    """param ``index`` is a whole number within low..high (``extra`` names the special values)."""
    value = _finite_within(item, source, where, index, name, "", low, high)
    if value != int(value):
        raise _bad(item, source, where, f"{name} (param{index}) {value:g} is not a whole number{extra}",
                   invalid_param_result(index))
    return int(value)


def _validate_loiter_time(item: mi.MissionItem, source: str, where: str | None) -> None:
    # param2 (heading required), param3 (radius) and param4 (exit location) are ignored, as ArduPilot Rover does.
    _finite_within(item, source, where, 1, "loiter time", " s", 0.0, MAX_HOLD_S)


def _validate_nav_delay(item: mi.MissionItem, source: str, where: str | None) -> None:
    if item.param1 != -1.0:
        _finite_within(item, source, where, 1, "delay", " s", 0.0, MAX_HOLD_S)
        return
    # param1 -1: until a UTC time of day (MAVLink common.xml), each field -1 to leave it out.
    for index, name, high in ((2, "hour", 23), (3, "minute", 59), (4, "second", 59)):
        _whole_within(item, source, where, index, f"{name} (UTC)", -1, high, " (-1 leaves it out)")
    if (item.param2, item.param3, item.param4) == (-1.0, -1.0, -1.0):
        raise _bad(item, source, where, "a delay until a time of day (param1 -1) needs an hour, a minute or a "
                   "second in param2-4; all three are -1", MAV_MISSION_INVALID_PARAM2)


def _validate_condition_delay(item: mi.MissionItem, source: str, where: str | None) -> None:
    _finite_within(item, source, where, 1, "delay", " s", 0.0, MAX_HOLD_S)


def _validate_condition_distance(item: mi.MissionItem, source: str, where: str | None) -> None:
    _finite_within(item, source, where, 1, "distance", " m", 0.0, MAX_CONDITION_DISTANCE_M)


def _validate_jump(item: mi.MissionItem, source: str, where: str | None) -> None:
    """The target's range is the mission's (validate_mission); here only what one item shows."""
    _whole_within(item, source, where, 1, "jump target seq", 1, MAX_JUMP_SEQ)
    if item.param1 == item.seq:
        raise _bad(item, source, where, f"DO_JUMP to itself (target seq {item.seq}) would never drive anywhere",
                   MAV_MISSION_INVALID_PARAM1)
    _whole_within(item, source, where, 2, "repeat count", JUMP_FOREVER, MAX_JUMP_REPEAT, " (-1 repeats forever)")


def _validate_set_home(item: mi.MissionItem, source: str, where: str | None) -> None:
    use_current = _whole_within(item, source, where, 1, "use current position", 0, 1,
                                " (1: where the rover is, 0: the item's location)")
    if not use_current:
        if (item.lat_deg, item.lon_deg) == (0.0, 0.0):
            raise _bad(item, source, where, "home at latitude 0, longitude 0: give a location, or set param1 1 "
                       "for the rover's position", MAV_MISSION_INVALID_PARAM5_X)
        _validate_lat_lon(item, source, where)


def _validate_servo(item: mi.MissionItem, source: str, where: str | None) -> None:
    channels = ", ".join(str(c) for c in SERVO_CHANNELS)
    channel = _whole_within(item, source, where, 1, "servo channel", 1, 255)
    if channel in MOTOR_CHANNELS:
        raise _bad(item, source, where, f"servo channel {channel} drives the {MOTOR_CHANNELS[channel]} motor "
                   f"(skid steering: SERVO1 left, SERVO3 right); the base's servos are {channels}",
                   MAV_MISSION_INVALID_PARAM1)
    if channel not in SERVO_CHANNELS:
        raise _bad(item, source, where, f"servo channel (param1) {channel} is not one of the base's servos "
                   f"({channels})", MAV_MISSION_INVALID_PARAM1)
    _whole_within(item, source, where, 2, "PWM", MIN_PWM_US, MAX_PWM_US)


def _validate_repeat_servo(item: mi.MissionItem, source: str, where: str | None) -> None:
    _validate_servo(item, source, where)
    _validate_repeat(item, source, where, 3)


def _validate_repeat(item: mi.MissionItem, source: str, where: str | None, index: int) -> None:
    """A repeat count (param ``index``) and the cycle time after it, as the base's outputs take them."""
    _whole_within(item, source, where, index, "repeat count", REPEAT_FOREVER, REPEAT_COUNT_MAX,
                  " (-1 repeats until the output is set again)")
    _finite_within(item, source, where, index + 1, "cycle time", " s", REPEAT_PERIOD_MIN_S, REPEAT_PERIOD_MAX_S)


def _validate_relay_number(item: mi.MissionItem, source: str, where: str | None) -> None:
    _whole_within(item, source, where, 1, "relay number", 0, RELAY_COUNT - 1)


def _validate_set_relay(item: mi.MissionItem, source: str, where: str | None) -> None:
    _validate_relay_number(item, source, where)
    _whole_within(item, source, where, 2, "relay setting", 0, 255, " (0 off, 1 on, another number toggles)")


def _validate_repeat_relay(item: mi.MissionItem, source: str, where: str | None) -> None:
    _validate_relay_number(item, source, where)
    _validate_repeat(item, source, where, 2)


def _validate_set_reverse(item: mi.MissionItem, source: str, where: str | None) -> None:
    _whole_within(item, source, where, 1, "direction", 0, 1, " (0 forward, 1 backward)")


_PARAM_CHECKS = {
    mi.MAV_CMD_NAV_WAYPOINT: _validate_waypoint,
    mi.MAV_CMD_NAV_LOITER_TIME: _validate_loiter_time,
    mi.MAV_CMD_NAV_DELAY: _validate_nav_delay,
    mi.MAV_CMD_CONDITION_DELAY: _validate_condition_delay,
    mi.MAV_CMD_CONDITION_DISTANCE: _validate_condition_distance,
    mi.MAV_CMD_DO_JUMP: _validate_jump,
    mi.MAV_CMD_DO_CHANGE_SPEED: _validate_change_speed,
    mi.MAV_CMD_DO_SET_HOME: _validate_set_home,
    mi.MAV_CMD_DO_SET_SERVO: _validate_servo,
    mi.MAV_CMD_DO_REPEAT_SERVO: _validate_repeat_servo,
    mi.MAV_CMD_DO_SET_RELAY: _validate_set_relay,
    mi.MAV_CMD_DO_REPEAT_RELAY: _validate_repeat_relay,
    mi.MAV_CMD_DO_SET_REVERSE: _validate_set_reverse,
}


def _validate_jumps(mission: mi.Mission, source: str) -> None:
    """Every DO_JUMP's target is an item of this mission, and a jump that repeats forever has a navigation
    item in its lap (AP_Mission gives up on a lap of DO_ items only; here it is refused at upload)."""
    count = len(mission.items)
    for item in mission.items:
        if item.command != mi.MAV_CMD_DO_JUMP:
            continue
        target = int(item.param1)
        if target > count:
            raise MissionError(source, f"DO_JUMP target seq {target} is not an item of this mission (1..{count})",
                               seq=item.seq, result_code=MAV_MISSION_INVALID_PARAM1)
        lap = mission.items[target - 1:item.seq - 1] if target < item.seq else ()
        if int(item.param2) == JUMP_FOREVER and target < item.seq and not any(i.is_nav for i in lap):
            raise MissionError(source, f"DO_JUMP to seq {target} repeats forever a lap with no navigation item "
                               "(nothing to drive)", seq=item.seq, result_code=MAV_MISSION_INVALID_PARAM1)


def validate_mission(mission: mi.Mission, source: str) -> None:
    """Raise MissionError unless home is seq 0, the items are seq 1..N in order and all are valid."""
    home = mission.home
    if home.seq != 0:
        raise MissionError(
            source,
            f"home must have seq 0, not {home.seq}",
            seq=home.seq,
            where="home",
            result_code=MAV_MISSION_INVALID_SEQUENCE,
        )
    if home.command != mi.MAV_CMD_NAV_WAYPOINT:
        raise MissionError(
            source,
            f"home must be a NAV_WAYPOINT (16), not {command_label(home.command)}",
            seq=0,
            where="home",
            result_code=MAV_MISSION_UNSUPPORTED,
        )
    validate_item(home, source, where="home")
    for index, item in enumerate(mission.items, start=1):
        if item.seq != index:
            raise MissionError(
                source,
                f"seq {item.seq} found where seq {index} was expected (items must be numbered 1..N in order)",
                seq=item.seq,
                where=f"item {index}",
                result_code=MAV_MISSION_INVALID_SEQUENCE,
            )
        validate_item(item, source)
    _validate_jumps(mission, source)
    speed = mission.cruise_speed_mps
    if speed is not None and not (math.isfinite(speed) and 0.0 < speed <= MAX_SPEED_MPS):
        raise MissionError(source, f"cruise speed {speed} m/s must be above 0 and at most {MAX_SPEED_MPS:g} m/s")
