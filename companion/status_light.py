"""The URC status light: which pattern the base shows for what the rover is doing.

The University Rover Challenge asks (as teams quote the rules) for a light that is red in
autonomous operation, blue in teleoperation and flashing green on arrival at a goal. The base
drives the light (``BASE_LED``, docs/hardware.md); this module owns the choice, a pure function
of the vehicle's mode, arming and :class:`GoalState`, which the runtime hands to the base link
every control cycle (the link sends it on change and once a second).

:class:`GoalState` is the typed "at a goal" input. The vehicle derives it (``Vehicle.goal_state``):
ARRIVED at the end of a completed mission (until the next mode change) and at a reached go-to point
(until the next one or a mode change); WAITING while a mission item holds the rover at its goal
(NAV_LOITER_TIME, NAV_DELAY: whoever runs those items calls ``Vehicle.set_waiting_at_goal``).
"""

from __future__ import annotations

import enum

from companion.commander import DRIVING_MODES, FlightMode
from companion.mavlink.base import LedPattern

__all__ = ["GoalState", "status_light"]


class GoalState(enum.Enum):
    """Whether the rover is at a goal, for the light (and the arrival STATUSTEXT)."""

    NONE = "none"  # driving, or not at a goal
    ARRIVED = "arrived"  # stopped at the goal it was sent to (mission complete, go-to point reached)
    WAITING = "waiting"  # held at a goal by a mission item that waits there, then goes on


def status_light(mode: FlightMode, armed: bool, goal: GoalState) -> int:
    """The LedPattern for this state: flashing green at a goal (arrived or waiting there), else red
    while armed in AUTO, RTL or GUIDED, blue while armed in MANUAL, off otherwise."""
    if goal is not GoalState.NONE:
        return LedPattern.ARRIVED
    if armed and mode in DRIVING_MODES:
        return LedPattern.AUTONOMOUS
    if armed and mode == FlightMode.MANUAL:
        return LedPattern.TELEOPERATED
    return LedPattern.OFF
