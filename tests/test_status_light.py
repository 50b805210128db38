"""The URC status light's rule: red autonomous, blue teleoperated, flashing green on arrival."""

import pytest

from companion.mavlink.base import LedPattern
from companion.status_light import status_light
from companion.vehicle import FlightMode


@pytest.mark.parametrize(("mode", "armed", "finished", "pattern"), [
    (FlightMode.AUTO, True, False, LedPattern.AUTONOMOUS),
    (FlightMode.RTL, True, False, LedPattern.AUTONOMOUS),
    (FlightMode.GUIDED, True, False, LedPattern.AUTONOMOUS),
    (FlightMode.MANUAL, True, False, LedPattern.TELEOPERATED),
    (FlightMode.HOLD, True, True, LedPattern.ARRIVED),
    (FlightMode.HOLD, False, True, LedPattern.ARRIVED),
    (FlightMode.HOLD, True, False, LedPattern.OFF),
    (FlightMode.AUTO, False, False, LedPattern.OFF),
    (FlightMode.MANUAL, False, False, LedPattern.OFF),
    (FlightMode.AUTO, True, True, LedPattern.AUTONOMOUS),  # a new start after arrival drives again
])
def test_status_light(mode: FlightMode, armed: bool, finished: bool, pattern: int) -> None:
    assert status_light(mode, armed, finished) == pattern
