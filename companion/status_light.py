"""The URC status light: which pattern the base shows for what the rover is doing.

The University Rover Challenge asks (as teams quote the rules) for a light that is red in
autonomous operation, blue in teleoperation and flashing green on arrival at a goal. The base
drives the light (``BASE_LED``, docs/hardware.md); this module owns the choice, a pure function
of the vehicle's state, which the runtime hands to the base link every control cycle (the link
sends it on change and once a second).
"""

from __future__ import annotations

from companion.mavlink.base import LedPattern
from companion.vehicle import DRIVING_MODES, FlightMode


def status_light(mode: FlightMode, armed: bool, mission_finished: bool) -> int:
    """The LedPattern for this state: red while armed in AUTO, RTL or GUIDED; blue while armed in
    MANUAL; flashing green from the end of a completed mission until the next mode change; else off."""
    if armed and mode in DRIVING_MODES:
        return LedPattern.AUTONOMOUS
    if armed and mode == FlightMode.MANUAL:
        return LedPattern.TELEOPERATED
    if mission_finished and mode == FlightMode.HOLD:
        return LedPattern.ARRIVED
    return LedPattern.OFF
