"""Motor interference on the IMU's compass (companion.nav.compass_mot, companion.mavlink.compass_mot): the
compass/motor calibration measures each motor's field on the simulated MPU-9255 (whose motor field follows
the duty, as the world's motors drive it), and with its compensation the heading of a rover standing with its
motors running is within a fraction of a degree; without it, degrees off, and with ArduPilot's throttle type
alone a pivot's duties (one motor forward, one back) are not compensated."""

from __future__ import annotations

import math

import pytest

from companion.io.mpu9255 import AccelCalibration, MagCalibration, Mpu9255
from companion.mavlink.compass_mot import PROFILE, CompassMotRefusal, CompassMotService, is_compassmot
from companion.nav.ahrs import Ahrs, AhrsConfig
from companion.nav.compass_mot import CompassMotFit, MotCompType, MotorCompensation
from sitl.imu_calibration import ImuCal, imu_cal_params
from sitl.mpu9255_sim import SimMpu9255


@pytest.mark.parametrize("seed", [0, 3])
def test_the_fit_finds_each_motors_field(seed: int) -> None:
    chip = SimMpu9255(seed)
    fit, result = imu_cal_params(chip, seed, ImuCal.FIT)
    known = chip.motor_compensation_params()
    assert result is not None and 0.0 < result.motor_interference_pct < 30.0  # ArduPilot's "acceptable"
    assert fit["COMPASS_MOT_TYPE"] == 1.0 and fit["COMPASS_PMOT_EN"] == 1.0
    # The compass fit's soft iron has a scale of its own (the field's strength from the readings): the motor
    # vectors, measured in that corrected field, share it; within 8 % of the truth's size.
    for prefix in ("COMPASS_MOT", "COMPASS_PMOT1", "COMPASS_PMOT2"):
        f = [fit[f"{prefix}_{a}"] for a in "XYZ"]
        k = [known[f"{prefix}_{a}"] for a in "XYZ"]
        err = math.dist(f, k)
        assert err < 0.08 * math.hypot(*k) + 2.0, (prefix, f, k)


def _heading_errors(seed: int, params: dict[str, float], duty: tuple[float, float]) -> list[float]:
    """The AHRS's heading against the truth, the rover standing on 8 headings with its motors at ``duty``
    (wheels off the ground), the last 2 s of 10."""
    errors = []
    for heading in range(0, 360, 45):
        chip = SimMpu9255(seed, start_heading_deg=heading)
        driver = Mpu9255(chip, sleep=lambda _s: None)
        driver.start()
        ahrs = Ahrs(AhrsConfig(rate_hz=driver.rate_hz), math.degrees(params["COMPASS_DEC"]),
                    MagCalibration.from_params(params), AccelCalibration.from_params(params),
                    MotorCompensation.from_params(params))
        seen = []
        for k in range(1, 201):
            t = k * 0.05
            chip.advance(t, heading, 0.0, duty)
            out = ahrs.update(driver.read_fifo(), driver.read_mag(), duty)
            if out is not None and t > 8.0:
                seen.append((out.heading_deg - heading + 180.0) % 360.0 - 180.0)
        errors.append(sum(seen) / len(seen))
    return errors


@pytest.mark.parametrize("seed", [0, 3])
def test_the_heading_with_the_motors_running_needs_the_compensation(seed: int) -> None:
    fit, _ = imu_cal_params(SimMpu9255(seed), seed, ImuCal.FIT)
    off = {**fit, "COMPASS_MOT_TYPE": 0.0, "COMPASS_PMOT_EN": 0.0}
    throttle_only = {**fit, "COMPASS_PMOT_EN": 0.0}
    for duty in ((0.7, 0.7), (0.7, -0.7)):  # driving straight; a pivot
        worst_fit = max(abs(e) for e in _heading_errors(seed, fit, duty))
        worst_off = max(abs(e) for e in _heading_errors(seed, off, duty))
        assert worst_fit < 1.0, duty
        assert worst_off > 2.0 and worst_off > 4.0 * worst_fit, duty
    worst_throttle_pivot = max(abs(e) for e in _heading_errors(seed, throttle_only, (0.7, -0.7)))
    assert worst_throttle_pivot > 2.0  # the throttle (mean duty) of a pivot is 0


def test_compensation_from_parameters() -> None:
    assert not MotorCompensation.from_params({}).active
    assert MotorCompensation.from_params({"COMPASS_MOT_TYPE": 7}).kind is MotCompType.DISABLED  # unknown: off
    thr = MotorCompensation.from_params({"COMPASS_MOT_TYPE": 1, "COMPASS_MOT_X": 100.0, "COMPASS_MOT_Z": -20.0})
    assert thr.offset_ut(0.5, 0.5) == pytest.approx((5.0, 0.0, -1.0))
    assert thr.offset_ut(0.5, -0.5) == pytest.approx((0.0, 0.0, 0.0))
    per = MotorCompensation.from_params({"COMPASS_MOT_TYPE": 1, "COMPASS_MOT_X": 100.0, "COMPASS_PMOT_EN": 1,
                                         "COMPASS_PMOT1_X": 40.0, "COMPASS_PMOT2_Y": -30.0})
    assert per.offset_ut(0.5, -0.5) == pytest.approx((2.0, 1.5, 0.0))  # per motor wins, as ArduPilot's


def test_the_fit_refuses_what_cannot_be_told_apart() -> None:
    field = [(20.0, 5.0, 40.0)] * 40
    assert CompassMotFit.from_samples([(0.5, 0.5)] * 20 + [(0.0, 0.0)] * 20, field) is None  # always together
    assert CompassMotFit.from_samples([(d / 40, 0.0) for d in range(40)], field) is None  # the right never ran
    assert CompassMotFit.from_samples([(0.5, 0.0)] * 5, field[:5]) is None
    nan = [(math.nan, 0.0, 0.0)] * 40
    assert CompassMotFit.from_samples([(d / 40, -d / 80 + (d % 2) * 0.5) for d in range(40)], nan) is None


def test_the_command_is_refused_typed() -> None:
    assert is_compassmot((0, 0, 0, 0, 0, 1, 0)) and not is_compassmot((0, 0, 0, 0, 1, 0, 0))
    assert not is_compassmot((1, 0, 0, 0, 0, 1, 0))
    ok = {"armed": False, "imu_running": True, "moving": False, "other_calibration": False, "base_ready": True,
          "calibration": MagCalibration()}
    for change, refusal in (({"armed": True}, CompassMotRefusal.ARMED),
                            ({"imu_running": False}, CompassMotRefusal.NO_IMU),
                            ({"moving": True}, CompassMotRefusal.MOVING),
                            ({"other_calibration": True}, CompassMotRefusal.CALIBRATING),
                            ({"base_ready": False}, CompassMotRefusal.NO_BASE)):
        service = CompassMotService()
        _result, got, out = service.command(0, 0.0, **{**ok, **change})
        assert got is refusal and not service.running and service.duty(0.1) is None and out.texts
    service = CompassMotService()
    assert service.command(0, 0.0, **ok)[1] is None and service.duty(0.1) == PROFILE[0]
    assert service.command(0, 0.2, **ok)[1] is CompassMotRefusal.CALIBRATING  # twice
