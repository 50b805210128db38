"""The auxiliary servo and relay outputs: what the base puts on its servo and relay pins, and the repeats.

Owns the state of the outputs a rover carries besides its motors (a URC beacon on a relay, a sample drill on
a servo or a relay), as ArduPilot's AP_ServoRelayEvents does: DO_SET_SERVO and DO_SET_RELAY set one output;
DO_REPEAT_SERVO and DO_REPEAT_RELAY cycle one, with ArduPilot's semantics:

* DO_REPEAT_SERVO (channel, pwm, count, cycle time): the servo goes to ``pwm`` at once, back to its trim
  (SERVOn_TRIM) half a cycle later, and so on for ``count`` whole cycles, ending on the trim;
* DO_REPEAT_RELAY (relay, count, cycle time): the relay toggles at once and every half cycle, ``count`` whole
  cycles (2 x count toggles), ending where it started;
* a count of -1 repeats until something else is set; one repeat runs at a time (a new one replaces it), and a
  DO_SET on the output being repeated cancels the repeat;
* DO_SET_RELAY's state: 0 off, 1 on, any other whole number toggles.

Servo channels are MAVLink's servo numbers 5-7 (SERVO_OUTPUT_RAW servo5..7; 1 and 3 are the motors, as
ArduPilot's skid steering), the base's servo pins 1-3; relays are instances 0-3, as ArduPilot numbers them in
DO_SET_RELAY. A pulse width must be within SERVOn_MIN..SERVOn_MAX. Every output starts off (no pulses, relay
open) and goes off again on a kill (:meth:`AuxOutputState.all_off`).

Sans-IO and clock-free: fed the time by the vehicle (``update(now_s)`` every control cycle, so a half cycle is
met within one cycle, 50 ms), and read as an :class:`AuxOutputs` value the runtime hands to the base link.
"""

from __future__ import annotations

import enum
import math
from collections.abc import Mapping
from dataclasses import dataclass

__all__ = ["RELAY_COUNT", "SERVO_CHANNELS", "AuxOutputState", "AuxOutputs", "OutputKind", "OutputProblem",
           "OutputRefusal", "servo_limits_us"]

SERVO_CHANNELS = (5, 6, 7)  # MAVLink servo numbers of the base's servo pins 1..3
RELAY_COUNT = 4  # relay instances 0..3
PWM_OFF = 0  # no pulses
SERVO_DEFAULT_MIN_US, SERVO_DEFAULT_MAX_US, SERVO_DEFAULT_TRIM_US = 1100, 1900, 1500  # ArduPilot's SERVOn_* defaults
REPEAT_FOREVER = -1
REPEAT_COUNT_MAX = 10000
REPEAT_PERIOD_MIN_S = 0.1  # two control cycles: each half cycle lasts at least one
REPEAT_PERIOD_MAX_S = 120.0  # ArduPilot keeps the half cycle in a uint16 of ms (at most 131 s)
_TIME_EPS_S = 1e-6  # a half cycle due at 0.6 s is due at 0.6000000000000001 s too (summed floats)


class OutputKind(enum.Enum):
    SERVO = "servo"
    RELAY = "relay"


class OutputProblem(enum.Enum):
    """Why an output request is refused (MAV_RESULT_DENIED)."""

    NO_SUCH_OUTPUT = "no_such_output"  # a servo channel other than 5-7, a relay other than 0-3
    PWM_OUT_OF_RANGE = "pwm_out_of_range"  # outside SERVOn_MIN..SERVOn_MAX
    BAD_COUNT = "bad_count"  # a repeat count other than -1 or 0..REPEAT_COUNT_MAX
    BAD_PERIOD = "bad_period"  # a cycle time outside REPEAT_PERIOD_MIN_S..REPEAT_PERIOD_MAX_S


@dataclass(frozen=True, slots=True)
class OutputRefusal:
    """An output request refused: which output (``number``: the servo channel or relay instance asked for),
    why, and the value and the allowed range where they matter."""

    kind: OutputKind
    number: int
    problem: OutputProblem
    value: float = math.nan
    low: float = math.nan
    high: float = math.nan


@dataclass(frozen=True, slots=True)
class AuxOutputs:
    """What the base is asked to show: a pulse width per servo pin (0: no pulses) and each relay."""

    servo_pwm_us: tuple[int, ...] = (PWM_OFF,) * len(SERVO_CHANNELS)
    relays: tuple[bool, ...] = (False,) * RELAY_COUNT

    @property
    def relay_mask(self) -> int:
        return sum(1 << i for i, on in enumerate(self.relays) if on)

    @property
    def all_off(self) -> bool:
        return not any(self.relays) and all(us == PWM_OFF for us in self.servo_pwm_us)

    @classmethod
    def from_mask(cls, servo_pwm_us: tuple[int, ...], relay_mask: int) -> AuxOutputs:
        """The outputs as the base link carries them: pulse widths and a relay bit mask (bit i: relay i)."""
        return cls(tuple(servo_pwm_us), tuple(bool(relay_mask >> i & 1) for i in range(RELAY_COUNT)))

    def servo_us(self, channel: int) -> int:
        """The pulse width of MAVLink servo ``channel`` (0 for a channel that is not an auxiliary output)."""
        return self.servo_pwm_us[SERVO_CHANNELS.index(channel)] if channel in SERVO_CHANNELS else PWM_OFF


ALL_OFF = AuxOutputs()


def servo_limits_us(params: Mapping[str, float], channel: int) -> tuple[int, int, int]:
    """(SERVOn_MIN, SERVOn_MAX, SERVOn_TRIM) of auxiliary servo ``channel`` (5-7), in us."""
    lo, hi, trim = SERVO_DEFAULT_MIN_US, SERVO_DEFAULT_MAX_US, SERVO_DEFAULT_TRIM_US
    if channel == 5:
        limits = (params.get("SERVO5_MIN", lo), params.get("SERVO5_MAX", hi), params.get("SERVO5_TRIM", trim))
    elif channel == 6:
        limits = (params.get("SERVO6_MIN", lo), params.get("SERVO6_MAX", hi), params.get("SERVO6_TRIM", trim))
    elif channel == 7:
        limits = (params.get("SERVO7_MIN", lo), params.get("SERVO7_MAX", hi), params.get("SERVO7_TRIM", trim))
    else:
        raise ValueError(f"servo {channel} is not an auxiliary output ({SERVO_CHANNELS})")
    return int(limits[0]), int(limits[1]), int(limits[2])


@dataclass(slots=True)
class _Repeat:
    kind: OutputKind
    index: int  # the servo pin (0..2) or the relay (0..3)
    pwm_us: int  # servo: the value cycled against the trim
    steps_left: int  # half cycles still to run (odd: the next one goes back); negative: forever
    half_period_s: float
    next_s: float


class AuxOutputState:
    """The auxiliary outputs now, and the one repeat in progress (see the module docstring)."""

    def __init__(self, params: Mapping[str, float]) -> None:
        self.params = params
        self._servo_us = [PWM_OFF] * len(SERVO_CHANNELS)
        self._relays = [False] * RELAY_COUNT
        self._repeat: _Repeat | None = None

    @property
    def outputs(self) -> AuxOutputs:
        return AuxOutputs(tuple(self._servo_us), tuple(self._relays))

    @property
    def repeating(self) -> bool:
        return self._repeat is not None

    # ----- requests --------------------------------------------------------------------------
    def set_servo(self, channel: int, pwm_us: int) -> OutputRefusal | None:
        index, refusal = self._servo(channel, pwm_us)
        if refusal is not None:
            return refusal
        self._cancel(OutputKind.SERVO, index)
        self._servo_us[index] = pwm_us
        return None

    def set_relay(self, instance: int, state: int) -> OutputRefusal | None:
        if not 0 <= instance < RELAY_COUNT:
            return OutputRefusal(OutputKind.RELAY, instance, OutputProblem.NO_SUCH_OUTPUT, instance, 0, RELAY_COUNT - 1)
        self._cancel(OutputKind.RELAY, instance)
        self._relays[instance] = (not self._relays[instance]) if state not in (0, 1) else state == 1
        return None

    def repeat_servo(self, channel: int, pwm_us: int, count: int, period_s: float,
                     now_s: float) -> OutputRefusal | None:
        index, refusal = self._servo(channel, pwm_us)
        refusal = refusal or self._repeat_args(OutputKind.SERVO, channel, count, period_s)
        if refusal is not None:
            return refusal
        self._start(_Repeat(OutputKind.SERVO, index, pwm_us, 0, period_s / 2.0, now_s), count, now_s)
        return None

    def repeat_relay(self, instance: int, count: int, period_s: float, now_s: float) -> OutputRefusal | None:
        if not 0 <= instance < RELAY_COUNT:
            return OutputRefusal(OutputKind.RELAY, instance, OutputProblem.NO_SUCH_OUTPUT, instance, 0, RELAY_COUNT - 1)
        refusal = self._repeat_args(OutputKind.RELAY, instance, count, period_s)
        if refusal is not None:
            return refusal
        self._start(_Repeat(OutputKind.RELAY, instance, PWM_OFF, 0, period_s / 2.0, now_s), count, now_s)
        return None

    def all_off(self) -> None:
        """Every output off and the repeat stopped (a kill; the base does the same by itself)."""
        self._repeat = None
        self._servo_us = [PWM_OFF] * len(SERVO_CHANNELS)
        self._relays = [False] * RELAY_COUNT

    # ----- time ------------------------------------------------------------------------------
    def update(self, now_s: float) -> None:
        """Run the repeat's half cycles that are due by ``now_s`` (at most one a call: no burst after a stall)."""
        rep = self._repeat
        if rep is None or now_s < rep.next_s - _TIME_EPS_S:
            return
        back = rep.steps_left % 2 == 1  # ArduPilot's: odd steps return the servo to its trim
        if rep.kind is OutputKind.SERVO:
            channel = SERVO_CHANNELS[rep.index]
            self._servo_us[rep.index] = servo_limits_us(self.params, channel)[2] if back else rep.pwm_us
        else:
            self._relays[rep.index] = not self._relays[rep.index]
        if rep.steps_left > 0:
            rep.steps_left -= 1
            if rep.steps_left == 0:
                self._repeat = None
                return
        else:
            rep.steps_left ^= 1  # forever: flip between the two halves
        rep.next_s = max(rep.next_s + rep.half_period_s, now_s)

    # ----- internals -------------------------------------------------------------------------
    def _servo(self, channel: int, pwm_us: int) -> tuple[int, OutputRefusal | None]:
        if channel not in SERVO_CHANNELS:
            return -1, OutputRefusal(OutputKind.SERVO, channel, OutputProblem.NO_SUCH_OUTPUT, channel,
                                     SERVO_CHANNELS[0], SERVO_CHANNELS[-1])
        low, high, _trim = servo_limits_us(self.params, channel)
        if not low <= pwm_us <= high:
            return -1, OutputRefusal(OutputKind.SERVO, channel, OutputProblem.PWM_OUT_OF_RANGE, pwm_us, low, high)
        return SERVO_CHANNELS.index(channel), None

    @staticmethod
    def _repeat_args(kind: OutputKind, number: int, count: int, period_s: float) -> OutputRefusal | None:
        if count != REPEAT_FOREVER and not 0 <= count <= REPEAT_COUNT_MAX:
            return OutputRefusal(kind, number, OutputProblem.BAD_COUNT, count, REPEAT_FOREVER, REPEAT_COUNT_MAX)
        if not REPEAT_PERIOD_MIN_S <= period_s <= REPEAT_PERIOD_MAX_S:  # False for NaN too
            return OutputRefusal(kind, number, OutputProblem.BAD_PERIOD, period_s, REPEAT_PERIOD_MIN_S,
                                 REPEAT_PERIOD_MAX_S)
        return None

    def _start(self, rep: _Repeat, count: int, now_s: float) -> None:
        """Replace the repeat in progress; its first half cycle runs now (count 0: nothing, as ArduPilot)."""
        self._repeat = None
        if count == 0:
            return
        rep.steps_left = 2 * count if count > 0 else -2  # even, negative: forever
        rep.next_s = now_s
        self._repeat = rep
        self.update(now_s)

    def _cancel(self, kind: OutputKind, index: int) -> None:
        if self._repeat is not None and self._repeat.kind is kind and self._repeat.index == index:
            self._repeat = None
