"""Answers to operator requests: a MAV_RESULT and, when refused, why, as a typed value.

Owns ``Result`` and the refusal reasons. The words are made at the ground-station edge
(companion.mavlink.texts, ``refusal_text``); nothing here, or in the vehicle, makes a sentence.
"""

from __future__ import annotations

import enum
from dataclasses import dataclass

from companion.commander import ACCEPTED, FlightMode, Guard
from companion.nav.fence_legs import LegCrossing
from companion.outputs import OutputRefusal

__all__ = ["BadPosition", "EstopEngaged", "GuardFailed", "InvalidParam", "MessageNotStreamed", "MissionCrossesFence",
           "MissionStartRefused", "NoPosition",
           "NoSuchItem", "ParamExpected", "PrearmRefused", "Refusal", "Request", "Result", "SpeedImpossible",
           "TerminationNotCleared", "UnsupportedMode"]


class Request(enum.Enum):
    """The request a position refusal is about."""

    GO_TO = "go_to"
    SET_HOME = "set_home"


@dataclass(frozen=True, slots=True)
class EstopEngaged:
    """Arm refused, forced or not: the base's hardware e-stop input is active."""


@dataclass(frozen=True, slots=True)
class PrearmRefused:
    """Arm refused by the pre-arm checks: the vehicle's PrearmFailed event says why, once."""


@dataclass(frozen=True, slots=True)
class UnsupportedMode:
    custom_mode: int


@dataclass(frozen=True, slots=True)
class GuardFailed:
    """A mode refused by the commander's guard (None: no guard named)."""

    mode: FlightMode
    guard: Guard | None


@dataclass(frozen=True, slots=True)
class MissionStartRefused:
    guard: Guard | None


@dataclass(frozen=True, slots=True)
class MissionCrossesFence:
    """Arming in AUTO, MISSION_START or AUTO while armed refused (FENCE_ENABLE): a leg breaks the fence."""

    leg: LegCrossing


@dataclass(frozen=True, slots=True)
class NoSuchItem:
    seq: int
    count: int  # the mission's items


@dataclass(frozen=True, slots=True)
class BadPosition:
    request: Request
    lat_deg: float
    lon_deg: float


@dataclass(frozen=True, slots=True)
class NoPosition:
    request: Request


@dataclass(frozen=True, slots=True)
class SpeedImpossible:
    speed_mps: float


@dataclass(frozen=True, slots=True)
class MessageNotStreamed:
    """SET_MESSAGE_INTERVAL for a message this vehicle does not stream."""

    msg_id: int


@dataclass(frozen=True, slots=True)
class TerminationNotCleared:
    """DO_FLIGHTTERMINATION with param1=0: the kill is cleared by arming."""


class ParamExpected(enum.Enum):
    """What a command parameter must be (the rule an InvalidParam broke)."""

    ZERO_OR_ONE = "zero_or_one"  # a flag: 0 or 1
    WHOLE_NUMBER = "whole_number"  # an id, a mode number, an item: a finite whole number in range
    FINITE = "finite"  # a finite number
    CUSTOM_MODE_FLAG = "custom_mode_flag"  # a base mode with MAV_MODE_FLAG_CUSTOM_MODE_ENABLED (1) set


@dataclass(frozen=True, slots=True)
class InvalidParam:
    """A command refused before it acts: parameter ``index`` (1-7; for the SET_MODE message, 1 is
    base_mode and 2 custom_mode) holds ``value``, which is not ``expected`` (MAV_RESULT_DENIED)."""

    command: int  # MAV_CMD, or MAVLINK_MSG_ID_SET_MODE for the SET_MODE message
    index: int
    value: float
    expected: ParamExpected


Refusal = (EstopEngaged | PrearmRefused | UnsupportedMode | GuardFailed | MissionStartRefused | NoSuchItem
           | BadPosition | NoPosition | SpeedImpossible | MessageNotStreamed | TerminationNotCleared
           | MissionCrossesFence | InvalidParam | OutputRefusal)


@dataclass(frozen=True, slots=True)
class Result:
    """The answer to an operator request: a MAV_RESULT and, when refused, why (None: no reason told)."""

    code: int
    refusal: Refusal | None = None

    @property
    def ok(self) -> bool:
        return self.code == ACCEPTED
