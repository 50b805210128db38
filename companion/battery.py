"""The battery monitor: low and critical voltage from the base's BASE_STATUS, as ArduPilot's AP_BattMonitor.

Owns when the battery counts as low or critical. The rules are ArduPilot's (raw voltage, no sag
compensation, no capacity: the base measures no consumed charge):

* a level is *reached* once the voltage has stayed below its threshold (BATT_LOW_VOLT, BATT_CRT_VOLT;
  0 disables it) for more than BATT_LOW_TIMER seconds (0 disables the voltage failsafe);
* reached levels only rise (a sagging battery that recovers under a lighter load is still low, as
  AP_BattMonitor keeps its failsafe until reboot); the timers run only while armed, as ArduPilot
  checks battery failsafes only then;
* the pre-arm check looks at the voltage now, with no timer (ArduPilot's "low voltage failsafe").

Sans-IO: fed (voltage, time, armed), returns the level newly reached, or None. The vehicle decides
what a level does (BATT_FS_LOW_ACT, BATT_FS_CRT_ACT).
"""

from __future__ import annotations

import enum
import math
from collections.abc import Mapping

__all__ = ["BatteryLevel", "BatteryMonitor"]

DEFAULT_LOW_TIMER_S = 10.0  # BATT_LOW_TIMER


class BatteryLevel(enum.IntEnum):
    """How bad the battery is; the order matters (levels only rise)."""

    OK = 0
    LOW = 1
    CRITICAL = 2


class BatteryMonitor:
    """See the module docstring; ``params`` is the vehicle's live parameter mapping."""

    def __init__(self, params: Mapping[str, float]) -> None:
        self.params = params
        self.level = BatteryLevel.OK  # the highest level reached (the failsafe in effect)
        self.voltage_v = math.nan
        self._below_since_s: dict[BatteryLevel, float] = {}

    @property
    def low_v(self) -> float:
        return self.params.get("BATT_LOW_VOLT", 0.0)

    @property
    def critical_v(self) -> float:
        return self.params.get("BATT_CRT_VOLT", 0.0)

    def below(self, voltage_v: float) -> BatteryLevel:
        """The level the voltage is at now, with no timer (OK when unknown or thresholds are 0)."""
        if not math.isfinite(voltage_v) or voltage_v <= 0.0:
            return BatteryLevel.OK
        if self.critical_v > 0.0 and voltage_v < self.critical_v:
            return BatteryLevel.CRITICAL
        if self.low_v > 0.0 and voltage_v < self.low_v:
            return BatteryLevel.LOW
        return BatteryLevel.OK

    @property
    def healthy(self) -> bool:
        """SYS_STATUS's battery bit: a voltage is known, above the low threshold, and no failsafe reached."""
        return self.healthy_at(self.voltage_v)

    def healthy_at(self, voltage_v: float) -> bool:
        """The battery bit for a message that shows ``voltage_v`` (a newer reading than the monitor's last:
        the bit and the voltage beside it must agree), with the failsafe levels reached so far."""
        return math.isfinite(voltage_v) and self.level is BatteryLevel.OK and self.below(voltage_v) is BatteryLevel.OK

    def update(self, voltage_v: float, now_s: float, armed: bool) -> BatteryLevel | None:
        """A new reading (NaN: none): the level newly reached, or None."""
        self.voltage_v = voltage_v
        timer_s = self.params.get("BATT_LOW_TIMER", DEFAULT_LOW_TIMER_S)
        now_at = self.below(voltage_v) if armed else BatteryLevel.OK
        for level in (BatteryLevel.LOW, BatteryLevel.CRITICAL):
            if now_at >= level:
                self._below_since_s.setdefault(level, now_s)
            else:
                self._below_since_s.pop(level, None)
        if timer_s <= 0.0:
            return None
        reached = BatteryLevel.OK
        for level, since_s in self._below_since_s.items():
            if now_s - since_s > timer_s:
                reached = max(reached, level)
        if reached > self.level:
            self.level = reached
            return reached
        return None
