"""The simulations' IMU calibration step (sitl.imu_calibration): the companion's own six-position accelerometer
and onboard compass calibrations, run on the simulated MPU-9255's samples as a user runs them, find each seed's
errors, and the heading of a level rover at rest is within a fraction of a degree with that calibration, and
degrees off without the accelerometer's part of it (or without any)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from companion.io.mpu9255 import AccelCalibration, MagCalibration, Mpu9255
from companion.nav.ahrs import Ahrs, AhrsConfig
from sitl.imu_calibration import ImuCal, calibrate_imu, imu_cal_params
from sitl.mpu9255_sim import SimMpu9255

SEEDS = (0, 3, 4)


def _soft_iron(params: dict[str, float]) -> np.ndarray:
    m = MagCalibration.from_params(params).matrix
    return np.array(m)


@pytest.mark.parametrize("seed", SEEDS)
def test_the_fitted_parameters_are_the_seeds_errors(seed: int) -> None:
    chip = SimMpu9255(seed)
    known = {**chip.calibration_params(), **chip.accel_calibration_params()}
    result = calibrate_imu(seed)
    fit = result.params
    assert result.mag_fitness_mgauss is not None and result.mag_fitness_mgauss < 16.0  # ArduPilot's limit
    for axis in "XYZ":
        assert fit[f"COMPASS_OFS_{axis}"] == pytest.approx(known[f"COMPASS_OFS_{axis}"], abs=15.0)  # 1.5 uT
        assert fit[f"INS_ACCOFFS_{axis}"] == pytest.approx(known[f"INS_ACCOFFS_{axis}"], abs=0.02)  # 2 mg
        assert fit[f"INS_ACCSCAL_{axis}"] == pytest.approx(known[f"INS_ACCSCAL_{axis}"], abs=0.002)
    # The soft iron up to a scale: the service fits the field's strength from the readings, not the site's.
    m_fit, m_known = _soft_iron(fit), _soft_iron(known)
    scale = (np.linalg.det(m_fit) / np.linalg.det(m_known)) ** (1.0 / 3.0)
    assert np.abs(m_fit / scale - m_known).max() < 0.01
    assert abs(fit["AHRS_TRIM_X"]) < 0.005 and abs(fit["AHRS_TRIM_Y"]) < 0.005  # the chip is mounted flat


def _heading_errors_at_rest(seed: int, params: dict[str, float]) -> list[float]:
    """The AHRS's true heading against the truth, a level rover standing still on 8 headings (the last 2 s of
    10 s each, after the gyro's start-up calibration and Fusion's start)."""
    errors = []
    for heading in range(0, 360, 45):
        chip = SimMpu9255(seed, start_heading_deg=heading)
        driver = Mpu9255(chip, sleep=lambda _s: None)
        driver.start()
        ahrs = Ahrs(AhrsConfig(rate_hz=driver.rate_hz), math.degrees(params["COMPASS_DEC"]),
                    MagCalibration.from_params(params), AccelCalibration.from_params(params))
        seen = []
        for k in range(1, 201):
            t = k * 0.05
            chip.advance(t, heading, 0.0, (0.0, 0.0))
            out = ahrs.update(driver.read_fifo(), driver.read_mag())
            if out is not None and t > 8.0:
                seen.append((out.heading_deg - heading + 180.0) % 360.0 - 180.0)
        assert seen, "no heading"
        errors.append(sum(seen) / len(seen))
    return errors


@pytest.mark.parametrize("seed", SEEDS)
def test_the_heading_at_rest_with_the_fit_and_without(seed: int) -> None:
    chip = SimMpu9255(seed)
    fit, _ = imu_cal_params(chip, seed, ImuCal.FIT)
    compass_only = {k: v for k, v in fit.items() if not k.startswith(("INS_", "AHRS_"))}
    none, _ = imu_cal_params(chip, seed, ImuCal.NONE)
    assert set(none) == {"COMPASS_DEC"}
    worst_fit = max(abs(e) for e in _heading_errors_at_rest(seed, fit))
    worst_compass_only = max(abs(e) for e in _heading_errors_at_rest(seed, compass_only))
    worst_none = max(abs(e) for e in _heading_errors_at_rest(seed, none))
    assert worst_fit < 1.0
    # These seeds' accelerometer biases are 17-30 mg: a tilt the 64-degree dip turns into degrees of heading.
    assert worst_compass_only > 2.0 * worst_fit and worst_compass_only > 1.5
    assert worst_none > 10.0  # the hard iron (5-30 uT against a 22 uT horizontal field)


def test_known_is_the_truth_and_a_perfect_chip_fits_to_nothing() -> None:
    chip = SimMpu9255(2)
    known, result = imu_cal_params(chip, 2, "known")
    assert result is None and known["COMPASS_OFS_X"] == chip.calibration_params()["COMPASS_OFS_X"]
    assert known["INS_ACCOFFS_Y"] == chip.accel_calibration_params()["INS_ACCOFFS_Y"]
    perfect = calibrate_imu(2, perfect=True).params
    assert all(abs(perfect[f"COMPASS_OFS_{a}"]) < 2.0 and abs(perfect[f"INS_ACCOFFS_{a}"]) < 1e-3 for a in "XYZ")
    with pytest.raises(ValueError):
        imu_cal_params(chip, 2, "guess")
