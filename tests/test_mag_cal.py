"""The compass calibration's ellipsoid fit (companion.nav.mag_cal) on the simulated MPU-9255's readings through
the driver, the chip held in orientations all round the sphere: it finds the seed's hard and soft iron (the
parameters that undo them), with a fitness ArduPilot would accept, and refuses readings from one plane."""

from __future__ import annotations

import math
import random

import pytest

from companion.io.mpu9255 import MagCalibration, Mpu9255, heading_of_field_deg
from companion.nav.mag_cal import MagCalibrator
from sitl.mpu9255_sim import FieldModel, SimMpu9255


def _rotation(rng: random.Random) -> tuple[tuple[float, float, float], ...]:
    """A uniformly random rotation (from a random unit quaternion)."""
    w, x, y, z = (rng.gauss(0.0, 1.0) for _ in range(4))
    n = math.sqrt(w * w + x * x + y * y + z * z)
    w, x, y, z = w / n, x / n, y / n, z / n
    return ((1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)),
            (2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)),
            (2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)))


def _readings(sim: SimMpu9255, attitudes) -> list[tuple[float, float, float]]:  # noqa: ANN001
    imu = Mpu9255(sim, sleep=lambda _s: None)
    imu.start()
    out, t = [], 0.0
    for r in attitudes:
        sim.held_attitude = r
        t += 0.02
        sim.advance(t, 0.0, 0.0, (0.0, 0.0))
        imu.read_fifo()
        m = imu.read_mag()
        if m is not None:
            out.append(m.field_ut)
    return out


@pytest.mark.parametrize("seed", [1, 6])
def test_the_fit_finds_the_seeds_hard_and_soft_iron(seed: int) -> None:
    sim = SimMpu9255(seed)
    rng = random.Random(seed)
    cal = MagCalibrator(expected_field_ut=FieldModel().total_ut)
    for field in _readings(sim, [_rotation(rng) for _ in range(600)]):
        cal.add(field)
    assert cal.completion > 0.9
    fit = cal.fit()
    assert fit is not None and fit.ok, fit
    truth = sim.calibration_params()
    for name, value in fit.params().items():
        tol = 15.0 if name.startswith("COMPASS_OFS") else 0.02  # mGauss (1.5 uT) / matrix entries
        assert value == pytest.approx(truth[name], abs=tol), name
    # the fitted calibration levels the heading as the known one does
    sim.held_attitude = None
    imu = Mpu9255(sim, sleep=lambda _s: None)
    imu.start()
    for k, heading in enumerate((0.0, 90.0, 200.0)):
        sim.advance(20.0 + k, heading, 0.0, (0.0, 0.0))
        m = imu.read_mag()
        assert m is not None
        fitted = heading_of_field_deg(MagCalibration.from_params(fit.params()).apply(m.field_ut))
        error = (fitted - (heading - FieldModel().declination_deg) + 180.0) % 360.0 - 180.0
        assert abs(error) < 2.0


def test_readings_from_turning_flat_only_are_not_enough() -> None:
    """Turning on flat ground covers one plane: the sphere is not covered and the fit is refused or poor."""
    sim = SimMpu9255(3)
    cal = MagCalibrator(expected_field_ut=FieldModel().total_ut)
    flat = []
    for k in range(360):
        c, s = math.cos(math.radians(k)), math.sin(math.radians(k))
        flat.append(((c, -s, 0.0), (s, c, 0.0), (0.0, 0.0, 1.0)))
    for field in _readings(sim, flat):
        cal.add(field)
    assert cal.completion < 0.5
    fit = cal.fit()
    assert fit is None or not fit.ok or any(
        abs(v - sim.calibration_params()[k]) > 0.05 for k, v in fit.params().items() if not k.startswith("COMPASS_OFS"))


def test_garbage_readings_are_not_kept() -> None:
    cal = MagCalibrator()
    assert not cal.add((math.nan, 0.0, 0.0)) and not cal.add((math.inf, 1.0, 1.0)) and not cal.add((1e9, 0.0, 0.0))
    assert cal.fit() is None
