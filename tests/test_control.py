"""PID (paper eq. 8 plus anti-windup, derivative on measurement) and the mixer (eq. 9)."""

import math

import pytest

from companion.nav.mixer import (
    STOP,
    Drive,
    MixerLimits,
    MixRule,
    MotorCommand,
    Pivot,
    Teleop,
    clamp_each,
    drive,
    mix,
    pivot,
    to_duty,
)
from companion.nav.pid import Pid, PidGains


def test_pid_terms_follow_eq8_with_real_dt() -> None:
    pid = Pid(PidGains(kp=2.0, ki=0.5, kd=0.0))
    assert pid.update(1.0, 0.1) == pytest.approx(2.0 + 0.5 * 0.1)
    # Same error, a longer dt integrates more: dt comes from the clock, not an assumed loop rate.
    assert pid.update(1.0, 0.4) == pytest.approx(2.0 + 0.5 * 0.5)


def test_integral_is_clamped_and_frozen_outside_band() -> None:
    pid = Pid(PidGains(kp=0.0, ki=1.0, integral_limit=0.3, integral_band=2.0))
    for _ in range(100):
        out = pid.update(1.0, 0.1)
    assert out == pytest.approx(0.3)
    pid.reset()
    pid.update(5.0, 1.0)  # outside the band: nothing integrates
    assert pid.integral_term == 0.0


def test_output_limit() -> None:
    pid = Pid(PidGains(kp=10.0, output_limit=0.6))
    assert pid.update(1.0, 0.05) == pytest.approx(0.6)
    assert pid.update(-1.0, 0.05) == pytest.approx(-0.6)


def test_derivative_uses_supplied_measured_rate() -> None:
    pid = Pid(PidGains(kp=0.0, kd=2.0))
    assert pid.update(3.0, 0.05, error_rate=0.25) == pytest.approx(0.5)


def test_no_derivative_kick_when_the_leg_changes() -> None:
    pid = Pid(PidGains(kp=0.0, kd=1.0))
    pid.update(0.0, 0.05)
    pid.update(0.01, 0.05)
    pid.reset_derivative()  # new leg: the error steps from 0.01 m to 20 m
    assert pid.update(20.0, 0.05) == 0.0
    assert pid.update(20.05, 0.05) == pytest.approx(1.0)


def test_negative_dt_is_refused() -> None:
    with pytest.raises(ValueError):
        Pid().update(1.0, -0.01)


LIM = MixerLimits(min_duty=0.18, max_duty=1.0)


def test_mix_is_base_minus_plus_compensation() -> None:
    cmd = mix(0.6, 0.1, LIM)
    assert (cmd.left, cmd.right) == (pytest.approx(0.5), pytest.approx(0.7))


@pytest.mark.parametrize("base,comp", [(0.9, 0.3), (0.25, -0.2), (0.95, -0.5), (0.2, 0.6)])
def test_mix_keeps_the_turn_when_a_side_saturates(base: float, comp: float) -> None:
    cmd = mix(base, comp, LIM)
    assert LIM.min_duty - 1e-12 <= cmd.left <= LIM.max_duty + 1e-12
    assert LIM.min_duty - 1e-12 <= cmd.right <= LIM.max_duty + 1e-12
    wanted = min(2 * abs(comp), LIM.max_duty - LIM.min_duty)
    assert cmd.right - cmd.left == pytest.approx(math.copysign(wanted, comp))
    # The paper's per-side clamp loses part of that difference.
    paper = clamp_each(base, comp, LIM)
    assert abs(paper.right - paper.left) < abs(cmd.right - cmd.left)


def test_pivot_turns_in_place_with_at_least_starting_torque() -> None:
    cw = pivot(0.05, LIM)
    assert cw.left == pytest.approx(0.18) and cw.right == pytest.approx(-0.18)
    ccw = pivot(-0.4, LIM)
    assert ccw.left == pytest.approx(-0.4) and ccw.right == pytest.approx(0.4)


def test_to_duty_is_the_one_mixer_for_every_setpoint() -> None:
    lim = MixerLimits(min_duty=0.2, max_duty=0.9)
    assert to_duty(STOP, lim) == MotorCommand.neutral()
    assert to_duty(Drive(0.85, 0.2), lim) == mix(0.85, 0.2, lim)  # ours keeps the turn: (0.5, 0.9)
    assert to_duty(Drive(0.85, 0.2, MixRule.CLAMP_EACH), lim) == clamp_each(0.85, 0.2, lim)  # the paper's: (0.65, 0.9)
    assert to_duty(Drive(0.85, 0.2), lim) != to_duty(Drive(0.85, 0.2, MixRule.CLAMP_EACH), lim)
    assert to_duty(Pivot(-0.05), lim) == pivot(-0.05, lim) == MotorCommand(-0.2, 0.2)
    assert to_duty(Teleop(-0.5, 0.8), lim) == drive(-0.5, 0.8)  # no minimum duty, reverse allowed
