"""Ground-station commands: COMMAND_LONG, COMMAND_INT and SET_MODE, dispatched by a table.

Owns what each MAV_CMD does to the vehicle and which result it is acked with. ``COMMAND_HANDLERS``
maps a command id to its handler; a handler takes the ``CommandHost`` (the vehicle, and the few
endpoint services a command reaches: requested messages, stream intervals, the mission cursor),
the decoded ``Command`` and the time, and returns a ``CommandReply``: the result to ack with and
what to send after the ack. Acks, STATUSTEXT for refusals and the vehicle's events stay with the
endpoint (companion.mavlink.gcs), which routes them.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, Protocol

from pymavlink.dialects.v20 import ardupilotmega as mavlink

from companion.refusals import TerminationNotCleared
from companion.safety import KillRequest
from companion.vehicle import ACCEPTED, DENIED, UNSUPPORTED, Result, Vehicle

if TYPE_CHECKING:
    from companion.mavlink.gcs import Outbound

EMERGENCY_DISARM_MAGIC = 21196  # ARM_DISARM param2: QGC's Emergency Stop
FORCE_ARM_MAGIC = 2989  # ARM_DISARM param2: arm without the pre-arm checks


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


def _arm_disarm(host: CommandHost, cmd: Command, now_s: float) -> CommandReply:
    p = cmd.params
    if p[0] >= 0.5:
        return CommandReply(host.vehicle.arm(now_s, force=int(p[1]) == FORCE_ARM_MAGIC))
    return CommandReply(host.vehicle.disarm(now_s, force=True, emergency=int(p[1]) == EMERGENCY_DISARM_MAGIC))


def _flight_termination(host: CommandHost, cmd: Command, now_s: float) -> CommandReply:
    if cmd.params[0] >= 0.5:
        return CommandReply(host.vehicle.kill(KillRequest.FLIGHT_TERMINATION))
    return CommandReply(Result(DENIED, TerminationNotCleared()))


def _set_mode(host: CommandHost, cmd: Command, now_s: float) -> CommandReply:
    return CommandReply(host.vehicle.set_mode(int(cmd.params[1]), now_s))


def _mission_start(host: CommandHost, cmd: Command, now_s: float) -> CommandReply:
    return CommandReply(host.vehicle.mission_start(now_s, int(cmd.params[0])))


# The message each request command asks for; REQUEST_MESSAGE names it in param1.
_REQUESTED_IDS = {mavlink.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES: mavlink.MAVLINK_MSG_ID_AUTOPILOT_VERSION,
                  mavlink.MAV_CMD_GET_HOME_POSITION: mavlink.MAVLINK_MSG_ID_HOME_POSITION}


def _request_message(host: CommandHost, cmd: Command, now_s: float) -> CommandReply:
    wanted = _REQUESTED_IDS.get(cmd.command, int(cmd.params[0]))
    reply = host.requested_message(wanted, now_s)
    if reply is None:
        # No text: HOME_POSITION is polled (MAVSDK asks three times a second until home is
        # set), and a STATUSTEXT for every refused poll would flood the ground station.
        return CommandReply(Result(DENIED if wanted == mavlink.MAVLINK_MSG_ID_HOME_POSITION else UNSUPPORTED))
    return CommandReply(Result(ACCEPTED), replies=(reply,))


def _set_message_interval(host: CommandHost, cmd: Command, now_s: float) -> CommandReply:
    return CommandReply(host.set_message_interval(int(cmd.params[0]), cmd.params[1]))


def _set_home(host: CommandHost, cmd: Command, now_s: float) -> CommandReply:
    return CommandReply(host.vehicle.set_home(cmd.x_deg, cmd.y_deg, cmd.z_m, now_s, use_current=cmd.params[0] >= 0.5))


def _change_speed(host: CommandHost, cmd: Command, now_s: float) -> CommandReply:
    return CommandReply(host.vehicle.change_speed(cmd.params[1]))


def _set_mission_current(host: CommandHost, cmd: Command, now_s: float) -> CommandReply:
    result, outputs = host.set_mission_current(int(cmd.params[0]), now_s)
    return CommandReply(result, outputs=tuple(outputs))


def _reposition(host: CommandHost, cmd: Command, now_s: float) -> CommandReply:
    return CommandReply(host.vehicle.goto(cmd.x_deg, cmd.y_deg, now_s))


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
}


def handle_command(host: CommandHost, cmd: Command, now_s: float) -> CommandReply:
    """Run ``cmd``'s handler; a command not in the table is UNSUPPORTED and changes nothing."""
    handler = COMMAND_HANDLERS.get(cmd.command)
    if handler is None:
        return CommandReply(Result(UNSUPPORTED))
    return handler(host, cmd, now_s)


def handle_set_mode(host: CommandHost, custom_mode: int, now_s: float) -> CommandReply:
    """SET_MODE (the message, not the command): the ArduPilot custom mode."""
    return CommandReply(host.vehicle.set_mode(custom_mode, now_s))
