"""Differential-drive mixing (paper eq. 9): left/right = base -/+ compensation, clamped.

Outputs are signed duty fractions in [-1, 1] (1 = full forward PWM). ``min_duty`` is the smallest
duty that overcomes the motors' starting torque; outputs are kept at or above it while driving.
Unlike a per-side clamp (what the paper does), ``mix`` keeps the difference between the sides, and
so the turn, when one side saturates: the surplus is taken off both sides.

This is the one mixer. Modes emit setpoints (``Setpoint``): a follower in AUTO, RTL or GUIDED a
``Drive`` (base duty and compensation, with the mixing rule its method publishes) or a ``Pivot``,
MANUAL a ``Teleop`` (throttle and steering), anything else ``STOP``; the vehicle turns the one it
has into left/right duty with ``to_duty`` and the motor limits from the parameters. Followers whose
method outputs a yaw rate (PX4's pure pursuit, ArduPilot's L1: a lateral acceleration over the speed)
turn it into a setpoint with ``turn_rate_drive`` / ``turn_rate_pivot`` (differential-drive kinematics).
"""

from __future__ import annotations

import enum
from dataclasses import dataclass


@dataclass(frozen=True, slots=True)
class MotorCommand:
    left: float
    right: float

    @staticmethod
    def neutral() -> MotorCommand:
        return MotorCommand(0.0, 0.0)


@dataclass(frozen=True, slots=True)
class MixerLimits:
    min_duty: float = 0.18
    max_duty: float = 1.0


def mix(base_duty: float, compensation: float, limits: MixerLimits) -> MotorCommand:
    """Forward driving: left = base - comp, right = base + comp, both in [min_duty, max_duty]."""
    lo, hi = limits.min_duty, limits.max_duty
    span = hi - lo
    diff = 2.0 * compensation
    if diff > span:
        diff = span
    elif diff < -span:
        diff = -span
    left = base_duty - diff / 2.0
    right = base_duty + diff / 2.0
    # Shift both sides together so the one that saturates comes back inside the band.
    high_side = max(left, right)
    if high_side > hi:
        left -= high_side - hi
        right -= high_side - hi
    low_side = min(left, right)
    if low_side < lo:
        left += lo - low_side
        right += lo - low_side
    return MotorCommand(left, right)


def clamp_each(base_duty: float, compensation: float, limits: MixerLimits) -> MotorCommand:
    """The paper's eq. 9 as published: each side clamped on its own (the turn is lost on saturation)."""
    lo, hi = limits.min_duty, limits.max_duty
    left = min(hi, max(lo, base_duty - compensation))
    right = min(hi, max(lo, base_duty + compensation))
    return MotorCommand(left, right)


def pivot(turn_duty: float, limits: MixerLimits) -> MotorCommand:
    """Turn in place: positive ``turn_duty`` turns clockwise (heading increases: left forward)."""
    magnitude = min(limits.max_duty, max(limits.min_duty, abs(turn_duty)))
    if turn_duty >= 0.0:
        return MotorCommand(magnitude, -magnitude)
    return MotorCommand(-magnitude, magnitude)


def drive(throttle: float, steering: float) -> MotorCommand:
    """Teleoperation (MANUAL): throttle forward and steering to the right, each in [-1, 1].

    left = throttle + steering, right = throttle - steering, each clamped to [-1, 1]; no minimum
    duty (the driver starts and stops the rover), and reverse is allowed.
    """
    throttle = max(-1.0, min(1.0, throttle))
    steering = max(-1.0, min(1.0, steering))
    return MotorCommand(max(-1.0, min(1.0, throttle + steering)), max(-1.0, min(1.0, throttle - steering)))


class MixRule(enum.Enum):
    """How a ``Drive`` setpoint becomes two duties."""

    KEEP_TURN = "keep turn"  # ``mix``: ours, the turn survives saturation
    CLAMP_EACH = "clamp each"  # ``clamp_each``: the paper's eq. 9 as published


@dataclass(frozen=True, slots=True)
class Stop:
    """Both sides neutral."""


@dataclass(frozen=True, slots=True)
class Drive:
    """Forward driving: left = base - compensation, right = base + compensation (then ``rule``)."""

    base_duty: float
    compensation: float
    rule: MixRule = MixRule.KEEP_TURN


@dataclass(frozen=True, slots=True)
class Pivot:
    """Turn in place; positive ``turn_duty`` turns clockwise."""

    turn_duty: float


@dataclass(frozen=True, slots=True)
class Teleop:
    """MANUAL: the driver's throttle and steering, each in [-1, 1]."""

    throttle: float
    steering: float


Setpoint = Stop | Drive | Pivot | Teleop
STOP = Stop()


def turn_rate_drive(speed_mps: float, turn_rate_rps: float, full_speed_mps: float,
                    duty_per_rps: float) -> Drive:
    """A speed and a yaw rate (clockwise positive, rad/s) as a ``Drive``: the wheels go at
    v +/- r x track / 2, so each side's duty moves by ``duty_per_rps`` x r (track / (2 x full speed),
    the rover's calibration); a clockwise turn speeds the left side up."""
    return Drive(speed_mps / full_speed_mps, -duty_per_rps * turn_rate_rps)


def turn_rate_pivot(turn_rate_rps: float, duty_per_rps: float) -> Pivot:
    """A yaw rate on the spot (clockwise positive, rad/s) as a ``Pivot`` (the mixer applies the motors'
    minimum duty)."""
    return Pivot(duty_per_rps * turn_rate_rps)


def to_duty(setpoint: Setpoint, limits: MixerLimits) -> MotorCommand:
    """The left/right duty for ``setpoint`` within the motors' ``limits`` (Teleop has no minimum)."""
    if isinstance(setpoint, Drive):
        if setpoint.rule is MixRule.CLAMP_EACH:
            return clamp_each(setpoint.base_duty, setpoint.compensation, limits)
        return mix(setpoint.base_duty, setpoint.compensation, limits)
    if isinstance(setpoint, Pivot):
        return pivot(setpoint.turn_duty, limits)
    if isinstance(setpoint, Teleop):
        return drive(setpoint.throttle, setpoint.steering)
    return MotorCommand.neutral()
