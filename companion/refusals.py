"""Answers to operator requests: a MAV_RESULT and, when refused, why, as a typed value.

Owns ``Result`` and the refusal reasons. The words are made at the ground-station edge
(companion.mavlink.texts, ``refusal_text``); nothing here, or in the vehicle, makes a sentence.
"""

from __future__ import annotations

import enum
from dataclasses import dataclass

from companion.commander import ACCEPTED, FlightMode, Guard
from companion.nav.fence_legs import LegCrossing

__all__ = ["BadPosition", "EstopEngaged", "GuardFailed", "MessageNotStreamed", "MissionCrossesFence",
           "MissionStartRefused", "NoPosition",
           "NoSuchItem", "PrearmRefused", "Refusal", "Request", "Result", "SpeedImpossible", "TerminationNotCleared",
           "UnsupportedMode"]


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


Refusal = (EstopEngaged | PrearmRefused | UnsupportedMode | GuardFailed | MissionStartRefused | NoSuchItem
           | BadPosition | NoPosition | SpeedImpossible | MessageNotStreamed | TerminationNotCleared
           | MissionCrossesFence)


@dataclass(frozen=True, slots=True)
class Result:
    """The answer to an operator request: a MAV_RESULT and, when refused, why (None: no reason told)."""

    code: int
    refusal: Refusal | None = None

    @property
    def ok(self) -> bool:
        return self.code == ACCEPTED
