"""Ground-station commands: COMMAND_LONG, COMMAND_INT and SET_MODE, dispatched by a table.

Owns what each MAV_CMD does to the vehicle and which result it is acked with. ``COMMAND_HANDLERS``
maps a command id to its handler; a handler takes the ``CommandHost`` (the vehicle, and the few
endpoint services a command reaches: requested messages, stream intervals, the mission cursor),
the decoded ``Command`` and the time, and returns a ``CommandReply``: the result to ack with and
what to send after the ack. Acks, STATUSTEXT for refusals and the vehicle's events stay with the
endpoint (companion.mavlink.gcs), which routes them.

Arguments are checked before a handler acts: a parameter that carries a flag, an id, a mode or an
item number must be a finite whole number in range (a float of a COMMAND_LONG can be NaN, inf or
3.4e38, which Python's ``int`` refuses with an exception or turns into nonsense), and a position or
a rate must be finite. A bad one is answered MAV_RESULT_DENIED ("supported but has invalid
parameters", MAVLink's MAV_RESULT) with an ``InvalidParam`` refusal naming it, and changes
nothing. ARM_DISARM's param1 must be 0 or 1, as ArduPilot's (which answers UNSUPPORTED
otherwise; MAVLink's DENIED says more precisely what is wrong); its emergency-stop magic in
param2 (21196) kills whatever param1 says, since a kill is never refused. DO_SET_MODE and
SET_MODE need the custom-mode flag in the base mode, as ArduPilot's ``_set_mode_common``.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, Protocol

from pymavlink.dialects.v20 import ardupilotmega as mavlink

from companion.refusals import InvalidParam, NoSuchItem, ParamExpected, TerminationNotCleared
from companion.safety import KillRequest
from companion.vehicle import ACCEPTED, DENIED, FAILED, UNSUPPORTED, Result, Vehicle

if TYPE_CHECKING:
    from companion.mavlink.gcs import Outbound

EMERGENCY_DISARM_MAGIC = 21196  # ARM_DISARM param2: QGC's Emergency Stop
FORCE_ARM_MAGIC = 2989  # ARM_DISARM param2: arm without the pre-arm checks
MSG_ID_MAX = (1 << 24) - 1  # MAVLink 2 message ids are 24 bits
UINT32_MAX = (1 << 32) - 1


@dataclass(frozen=True, slots=True)
class Command:
    """One COMMAND_LONG or COMMAND_INT, decoded: params 1-4, and the position as degrees and metres."""

    command: int
    params: tuple[float, float, float, float]
    x_deg: float  # latitude (param5, or x / 1e7)
    y_deg: float  # longitude (param6, or y / 1e7)
    z_m: float  # altitude (param7, or z)

    @classmethod
    def from_message(cls, msg: Any) -> Command:
        p = (msg.param1, msg.param2, msg.param3, msg.param4)
        if msg.get_type() == "COMMAND_INT":
            return cls(msg.command, p, msg.x / 1e7, msg.y / 1e7, msg.z)
        return cls(msg.command, p, msg.param5, msg.param6, msg.param7)


@dataclass(frozen=True, slots=True)
class CommandReply:
    """A command's result, the messages for its sender (after the ack) and outputs routed elsewhere."""

    result: Result
    replies: tuple[Any, ...] = ()  # sent on the command's link
    outputs: tuple[Outbound, ...] = ()  # already routed (e.g. MISSION_CURRENT to every link)


class CommandHost(Protocol):
    """What handlers reach besides the vehicle: the endpoint's message, stream and mission services."""

    @property
    def vehicle(self) -> Vehicle: ...

    def requested_message(self, msg_id: int, now_s: float) -> Any: ...

    def set_message_interval(self, msg_id: int, interval_us: float) -> Result: ...

    def set_mission_current(self, seq: int, now_s: float) -> tuple[Result, list[Outbound]]: ...


Handler = Callable[[CommandHost, Command, float], CommandReply]


def whole_number(value: float, low: int, high: int) -> int | None:
    """``value`` as an int when it is a finite whole number within ``low..high``, else None."""
    if not math.isfinite(value) or value != math.floor(value) or not low <= value <= high:
        return None
    return int(value)


def kill_request(command: int, param1: float, param2: float) -> KillRequest | None:
    """The kill a command asks for, or None: the one rule for the handlers and for signing's exemption
    (a kill passes unsigned). QGC's Emergency Stop (ARM_DISARM, param2 21196) kills unless param1
    arms (1); DO_FLIGHTTERMINATION kills at param1 0.5 or more. Comparisons only: NaN or infinite
    arguments from a hostile radio raise nothing."""
    if command == mavlink.MAV_CMD_COMPONENT_ARM_DISARM and param2 == EMERGENCY_DISARM_MAGIC and param1 != 1.0:
        return KillRequest.EMERGENCY_STOP
    if command == mavlink.MAV_CMD_DO_FLIGHTTERMINATION and param1 >= 0.5:
        return KillRequest.FLIGHT_TERMINATION
    return None


def _denied(command: int, index: int, value: float, expected: ParamExpected) -> CommandReply:
    return CommandReply(Result(DENIED, InvalidParam(command, index, value, expected)))


def _arm_disarm(host: CommandHost, cmd: Command, now_s: float) -> CommandReply:
    p = cmd.params
    if kill_request(cmd.command, p[0], p[1]) is KillRequest.EMERGENCY_STOP:
        return CommandReply(host.vehicle.disarm(now_s, force=True, emergency=True))
    if p[0] == 1.0:
        return CommandReply(host.vehicle.arm(now_s, force=p[1] == FORCE_ARM_MAGIC))
    if p[0] == 0.0:
        return CommandReply(host.vehicle.disarm(now_s, force=True))
    return _denied(cmd.command, 1, p[0], ParamExpected.ZERO_OR_ONE)


def _flight_termination(host: CommandHost, cmd: Command, now_s: float) -> CommandReply:
    if kill_request(cmd.command, cmd.params[0], cmd.params[1]) is KillRequest.FLIGHT_TERMINATION:
        return CommandReply(host.vehicle.kill(KillRequest.FLIGHT_TERMINATION))
    return CommandReply(Result(DENIED, TerminationNotCleared()))


def _set_mode(host: CommandHost, cmd: Command, now_s: float) -> CommandReply:
    return _mode_request(host, cmd.command, cmd.params[0], cmd.params[1], now_s)


def _mode_request(host: CommandHost, command: int, base_mode: float, custom_mode: float, now_s: float) -> CommandReply:
    """DO_SET_MODE's param1/param2 or SET_MODE's base_mode/custom_mode: ArduPilot's custom modes only."""
    base = whole_number(base_mode, 0, 255)
    if base is None:
        return _denied(command, 1, base_mode, ParamExpected.WHOLE_NUMBER)
    if not base & mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
        return _denied(command, 1, base_mode, ParamExpected.CUSTOM_MODE_FLAG)
    mode = whole_number(custom_mode, 0, UINT32_MAX)
    if mode is None:
        return _denied(command, 2, custom_mode, ParamExpected.WHOLE_NUMBER)
    return CommandReply(host.vehicle.set_mode(mode, now_s))


def _mission_start(host: CommandHost, cmd: Command, now_s: float) -> CommandReply:
    first = whole_number(cmd.params[0], 0, 0xFFFF)
    if first is None:
        return _denied(cmd.command, 1, cmd.params[0], ParamExpected.WHOLE_NUMBER)
    return CommandReply(host.vehicle.mission_start(now_s, first))


# The message each request command asks for; REQUEST_MESSAGE names it in param1.
_REQUESTED_IDS = {mavlink.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES: mavlink.MAVLINK_MSG_ID_AUTOPILOT_VERSION,
                  mavlink.MAV_CMD_GET_HOME_POSITION: mavlink.MAVLINK_MSG_ID_HOME_POSITION}


def _request_message(host: CommandHost, cmd: Command, now_s: float) -> CommandReply:
    wanted = _REQUESTED_IDS.get(cmd.command)
    if wanted is None:
        wanted = whole_number(cmd.params[0], 0, MSG_ID_MAX)
        if wanted is None:
            return _denied(cmd.command, 1, cmd.params[0], ParamExpected.WHOLE_NUMBER)
    reply = host.requested_message(wanted, now_s)
    if reply is None:
        # No text: HOME_POSITION is polled (MAVSDK asks three times a second until home is
        # set), and a STATUSTEXT for every refused poll would flood the ground station.
        return CommandReply(Result(DENIED if wanted == mavlink.MAVLINK_MSG_ID_HOME_POSITION else UNSUPPORTED))
    return CommandReply(Result(ACCEPTED), replies=(reply,))


def _set_message_interval(host: CommandHost, cmd: Command, now_s: float) -> CommandReply:
    msg_id = whole_number(cmd.params[0], 0, MSG_ID_MAX)
    if msg_id is None:
        return _denied(cmd.command, 1, cmd.params[0], ParamExpected.WHOLE_NUMBER)
    if not math.isfinite(cmd.params[1]):
        return _denied(cmd.command, 2, cmd.params[1], ParamExpected.FINITE)
    return CommandReply(host.set_message_interval(msg_id, cmd.params[1]))


def _set_home(host: CommandHost, cmd: Command, now_s: float) -> CommandReply:
    use_current = cmd.params[0]
    if use_current not in (0.0, 1.0):
        return _denied(cmd.command, 1, use_current, ParamExpected.ZERO_OR_ONE)
    if use_current == 0.0 and not math.isfinite(cmd.z_m):
        return _denied(cmd.command, 7, cmd.z_m, ParamExpected.FINITE)
    return CommandReply(host.vehicle.set_home(cmd.x_deg, cmd.y_deg, cmd.z_m, now_s, use_current=use_current == 1.0))


def _change_speed(host: CommandHost, cmd: Command, now_s: float) -> CommandReply:
    return CommandReply(host.vehicle.change_speed(cmd.params[1]))


def _set_mission_current(host: CommandHost, cmd: Command, now_s: float) -> CommandReply:
    seq = whole_number(cmd.params[0], -1, 0xFFFF)
    if seq is None:
        return _denied(cmd.command, 1, cmd.params[0], ParamExpected.WHOLE_NUMBER)
    result, outputs = host.set_mission_current(seq, now_s)
    if isinstance(result.refusal, NoSuchItem):  # common.xml: "ACK with MAV_RESULT_FAILED if ... out of range"
        result = Result(FAILED, result.refusal)
    return CommandReply(result, outputs=tuple(outputs))


def _reposition(host: CommandHost, cmd: Command, now_s: float) -> CommandReply:
    return CommandReply(host.vehicle.goto(cmd.x_deg, cmd.y_deg, now_s))


def _whole_params(cmd: Command, *ranges: tuple[int, int]) -> tuple[list[int], CommandReply | None]:
    """Params 1.. as whole numbers within their ranges, or the refusal of the first that is not."""
    values = []
    for index, (low, high) in enumerate(ranges, start=1):
        value = whole_number(cmd.params[index - 1], low, high)
        if value is None:
            return [0] * len(ranges), _denied(cmd.command, index, cmd.params[index - 1], ParamExpected.WHOLE_NUMBER)
        values.append(value)
    return values, None


def _set_servo(host: CommandHost, cmd: Command, now_s: float) -> CommandReply:
    (channel, pwm_us), refused = _whole_params(cmd, (0, 255), (0, 0xFFFF))
    return refused or CommandReply(host.vehicle.set_servo(channel, pwm_us, now_s))


def _repeat_servo(host: CommandHost, cmd: Command, now_s: float) -> CommandReply:
    (channel, pwm_us, count), refused = _whole_params(cmd, (0, 255), (0, 0xFFFF), (-1, 0xFFFF))
    if refused is not None:
        return refused
    if not math.isfinite(cmd.params[3]):
        return _denied(cmd.command, 4, cmd.params[3], ParamExpected.FINITE)
    return CommandReply(host.vehicle.repeat_servo(channel, pwm_us, count, cmd.params[3], now_s))


def _set_relay(host: CommandHost, cmd: Command, now_s: float) -> CommandReply:
    (instance, state), refused = _whole_params(cmd, (0, 255), (0, 255))
    return refused or CommandReply(host.vehicle.set_relay(instance, state, now_s))


def _repeat_relay(host: CommandHost, cmd: Command, now_s: float) -> CommandReply:
    (instance, count), refused = _whole_params(cmd, (0, 255), (-1, 0xFFFF))
    if refused is not None:
        return refused
    if not math.isfinite(cmd.params[2]):
        return _denied(cmd.command, 3, cmd.params[2], ParamExpected.FINITE)
    return CommandReply(host.vehicle.repeat_relay(instance, count, cmd.params[2], now_s))


COMMAND_HANDLERS: dict[int, Handler] = {
    mavlink.MAV_CMD_COMPONENT_ARM_DISARM: _arm_disarm,
    mavlink.MAV_CMD_DO_FLIGHTTERMINATION: _flight_termination,
    mavlink.MAV_CMD_DO_SET_MODE: _set_mode,
    mavlink.MAV_CMD_MISSION_START: _mission_start,
    mavlink.MAV_CMD_REQUEST_MESSAGE: _request_message,
    mavlink.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES: _request_message,
    mavlink.MAV_CMD_GET_HOME_POSITION: _request_message,
    mavlink.MAV_CMD_SET_MESSAGE_INTERVAL: _set_message_interval,
    mavlink.MAV_CMD_DO_SET_HOME: _set_home,
    mavlink.MAV_CMD_DO_CHANGE_SPEED: _change_speed,
    mavlink.MAV_CMD_DO_SET_MISSION_CURRENT: _set_mission_current,
    mavlink.MAV_CMD_DO_REPOSITION: _reposition,
    mavlink.MAV_CMD_DO_SET_SERVO: _set_servo,
    mavlink.MAV_CMD_DO_REPEAT_SERVO: _repeat_servo,
    mavlink.MAV_CMD_DO_SET_RELAY: _set_relay,
    mavlink.MAV_CMD_DO_REPEAT_RELAY: _repeat_relay,
}


def handle_command(host: CommandHost, cmd: Command, now_s: float) -> CommandReply:
    """Run ``cmd``'s handler; a command not in the table is UNSUPPORTED and changes nothing."""
    handler = COMMAND_HANDLERS.get(cmd.command)
    if handler is None:
        return CommandReply(Result(UNSUPPORTED))
    return handler(host, cmd, now_s)


def handle_set_mode(host: CommandHost, base_mode: int, custom_mode: int, now_s: float) -> CommandReply:
    """SET_MODE (the message, not the command): the ArduPilot custom mode, with the custom-mode flag."""
    return _mode_request(host, mavlink.MAVLINK_MSG_ID_SET_MODE, base_mode, custom_mode, now_s)
