"""A simulated battery pack: what the base's ADC reads as the motors draw charge.

Owns the pack's voltage in the simulated world. A 3S LiPo is modelled simply, which is enough to
exercise the battery failsafes (BATT_LOW_VOLT, BATT_CRT_VOLT): the open-circuit voltage falls
linearly from ``full_v`` to ``empty_v`` as the charge drawn reaches ``capacity_ah`` (then on, slower,
to ``floor_v``), and the terminal voltage sags by ``internal_ohm`` x the current drawn, so a motor
start dips it and a stop lets it recover. Real LiPo curves are flatter in the middle and steeper
at the end; the thresholds are crossed all the same. No IO, no clock: the world calls ``step``.
"""

from __future__ import annotations

from dataclasses import dataclass

__all__ = ["PackModel"]

ELECTRONICS_A = 0.3  # the Pi, the Arduino and the receivers, drawn whatever the motors do


@dataclass(slots=True)
class PackModel:
    capacity_ah: float
    full_v: float = 12.6  # 4.2 V a cell
    empty_v: float = 10.5  # 3.5 V a cell: the usable charge is drawn
    floor_v: float = 9.0  # where a drawn-out pack ends up
    internal_ohm: float = 0.05
    drawn_as: float = 0.0  # ampere-seconds drawn so far

    def __post_init__(self) -> None:
        if not self.capacity_ah > 0.0:
            raise ValueError(f"capacity_ah must be positive: {self.capacity_ah}")

    @property
    def open_circuit_v(self) -> float:
        used = self.drawn_as / (self.capacity_ah * 3600.0)
        if used <= 1.0:
            return self.full_v - (self.full_v - self.empty_v) * used
        return max(self.floor_v, self.empty_v - (self.empty_v - self.floor_v) * (used - 1.0) * 4.0)

    def step(self, motor_current_a: float, dt_s: float) -> int:
        """Draw ``motor_current_a`` (plus the electronics) for ``dt_s``; the terminal voltage in mV."""
        current_a = abs(motor_current_a) + ELECTRONICS_A
        self.drawn_as += current_a * dt_s
        return max(0, round((self.open_circuit_v - self.internal_ohm * current_a) * 1000.0))
