"""Mission validation: what a mission item may contain, and the error that says what is wrong.

This module owns the rules every mission must pass before the companion stores or flies it, and
``MissionError``, the one exception for a rejected mission. The same error serves files (its
``source`` is the path) and the MAVLink upload (``source`` is "upload"): its message is for a
person, its ``result_code`` is the MAV_MISSION_RESULT a mission-protocol endpoint replies with.

Rules (MAVLink common.xml semantics; ArduPilot Rover behaviour where MAVLink leaves room):

* Commands: only ``items.SUPPORTED_COMMANDS`` (NAV_WAYPOINT 16, NAV_RETURN_TO_LAUNCH 20,
  DO_CHANGE_SPEED 178); anything else is MAV_MISSION_UNSUPPORTED.
* NAV_WAYPOINT: a global frame (0, 3, 5, 6, 10, 11); finite latitude within -90..90, longitude
  within -180..180 and a finite altitude within +/-``MAX_ALTITUDE_M``; hold time (param1) and
  acceptance radius (param2) finite and not negative; pass radius (param3) finite; yaw (param4)
  finite or NaN (MAVLink: NaN keeps the current yaw mode; a rover ignores it). Upper bounds from
  what ArduPilot can store: a hold time of at most ``MAX_HOLD_S`` (AP_Mission keeps it in 16 bits
  of seconds), an acceptance and a pass radius of at most ``MAX_RADIUS_M`` (8 bits of metres): a
  3.4e38 m radius (a float's largest) would "reach" every waypoint at once.
* NAV_RETURN_TO_LAUNCH and DO_CHANGE_SPEED carry no location: frame MISSION (2), or any of the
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
    mi.MAV_CMD_NAV_RETURN_TO_LAUNCH: "NAV_RETURN_TO_LAUNCH",
    mi.MAV_CMD_DO_CHANGE_SPEED: "DO_CHANGE_SPEED",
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
    if item.command == mi.MAV_CMD_NAV_WAYPOINT:
        _validate_waypoint(item, source, where)
        return
    if item.frame not in NON_LOCATION_FRAMES:
        raise _bad(
            item,
            source,
            where,
            f"frame {item.frame} is not supported for {command_label(item.command)} "
            f"(use {mi.MAV_FRAME_MISSION} MISSION, or a global frame {_fmt_frames(GLOBAL_FRAMES)})",
            MAV_MISSION_UNSUPPORTED_FRAME,
        )
    if item.command == mi.MAV_CMD_DO_CHANGE_SPEED:
        _validate_change_speed(item, source, where)


def _validate_waypoint(item: mi.MissionItem, source: str, where: str | None) -> None:
    if item.frame not in GLOBAL_FRAMES:
        raise _bad(
            item,
            source,
            where,
            f"frame {item.frame} is not supported for a waypoint (use a global frame: {_fmt_frames(GLOBAL_FRAMES)})",
            MAV_MISSION_UNSUPPORTED_FRAME,
        )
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
    if not math.isfinite(item.alt_m):
        raise _bad(item, source, where, f"altitude {item.alt_m} is not a finite number", MAV_MISSION_INVALID_PARAM7)
    if abs(item.alt_m) > MAX_ALTITUDE_M:
        raise _bad(item, source, where, f"altitude {item.alt_m:g} m is outside +/-{MAX_ALTITUDE_M:g} m",
                   MAV_MISSION_INVALID_PARAM7)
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
    speed = mission.cruise_speed_mps
    if speed is not None and not (math.isfinite(speed) and 0.0 < speed <= MAX_SPEED_MPS):
        raise MissionError(source, f"cruise speed {speed} m/s must be above 0 and at most {MAX_SPEED_MPS:g} m/s")
