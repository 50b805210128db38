"""The MPU-9255 driver against the register-level simulated chip (sitl.mpu9255_sim), and the AHRS on it:
WHO_AM_I (accepted and refused), scaling, the AK8963's fuse-ROM adjustment and axis alignment, a silent or
missing device, the FIFO's overflow, a heading that converges, and the driver fed garbage by a broken bus."""

from __future__ import annotations

import errno
import math
import random

import pytest

from companion.io.mpu9255 import (
    ImuError,
    ImuFault,
    MagCalibration,
    Mpu9255,
    heading_of_field_deg,
    parse_imu_url,
)
from companion.nav.ahrs import Ahrs
from sitl.mpu9255_sim import FieldModel, SimMpu9255


def started(sim: SimMpu9255) -> Mpu9255:
    imu = Mpu9255(sim, sleep=lambda _s: None)
    imu.start()
    return imu


def wrap(angle_deg: float) -> float:
    return (angle_deg + 180.0) % 360.0 - 180.0


@pytest.mark.parametrize(("who", "model"), [(0x71, "MPU-9250"), (0x73, "MPU-9255")])
def test_who_am_i_accepted(who: int, model: str) -> None:
    imu = Mpu9255(SimMpu9255(0, who_am_i=who), sleep=lambda _s: None)
    assert imu.start() == model


@pytest.mark.parametrize("who", [0x70, 0x68, 0x00, 0xFF])
def test_a_bad_who_am_i_is_refused_with_the_value(who: int) -> None:
    with pytest.raises(ImuError) as err:
        Mpu9255(SimMpu9255(0, who_am_i=who), sleep=lambda _s: None).start()
    assert err.value.fault is ImuFault.WRONG_DEVICE
    assert f"0x{who:02X}" in err.value.detail and "0x73 MPU-9255" in err.value.detail
    if who == 0x70:
        assert "MPU-6500" in err.value.detail


def test_a_missing_device_and_a_silent_one() -> None:
    sim = SimMpu9255(0)
    sim.present = False
    with pytest.raises(ImuError) as err:
        Mpu9255(sim, sleep=lambda _s: None).start()
    assert err.value.fault is ImuFault.NO_DEVICE
    sim = SimMpu9255(0)
    imu = started(sim)
    sim.advance(0.05, 0.0, 0.0, (0.0, 0.0))
    assert len(imu.read_fifo()) == 5
    sim.silent = True
    for read in (imu.read_fifo, imu.read_mag):
        with pytest.raises(ImuError) as err:
            read()
        assert err.value.fault is ImuFault.SILENT


def test_the_magnetometer_needs_the_bypass() -> None:
    """Without BYPASS_EN the AK8963 is not on the Pi's bus: the driver's sequence sets it (this checks the
    simulated chip enforces it, so the driver's order is tested)."""
    sim = SimMpu9255(0)
    with pytest.raises(OSError):
        sim.read_byte_data(0x0C, 0x00)
    started(sim)
    assert sim.read_byte_data(0x0C, 0x00) == 0x48


def test_gyro_and_accel_scaling_and_the_100_hz_fifo() -> None:
    sim = SimMpu9255(0, perfect=True, start_heading_deg=10.0)
    imu = started(sim)
    assert imu.rate_hz == 100.0 and sim.rate_hz == 100.0
    sim.advance(0.05, 10.0 + 0.05 * 37.5, 0.0, (0.0, 0.0))  # turning clockwise at 37.5 deg/s
    samples = imu.read_fifo()
    assert len(samples) == 5
    lsb_dps = 500.0 / 32768.0
    for s in samples:
        assert s.gyro_dps[2] == pytest.approx(37.5, abs=lsb_dps)  # +z down: clockwise positive
        assert s.gyro_dps[:2] == (0.0, 0.0)
        assert s.accel_g == pytest.approx((0.0, 0.0, -1.0), abs=4.0 / 32768.0)  # the specific force is up
    assert imu.read_fifo() == []  # drained


def test_the_fifo_overflow_is_counted_and_reset() -> None:
    sim = SimMpu9255(0)
    imu = started(sim)
    for k in range(1, 11):  # 0.5 s unread: 50 samples, the FIFO holds 42
        sim.advance(k * 0.05, 0.0, 0.0, (0.0, 0.0))
    assert imu.read_fifo() == []
    assert imu.fifo_overflows == 1
    sim.advance(0.55, 0.0, 0.0, (0.0, 0.0))
    assert len(imu.read_fifo()) == 5


def test_asa_adjustment_from_the_fuse_rom() -> None:
    sim = SimMpu9255(3, perfect=True)
    imu = started(sim)
    assert imu.asa == tuple((a - 128) / 256.0 + 1.0 for a in sim.asa_raw)
    assert min(imu.asa) > 1.08  # the seed's chip reads 8-24 % low before the adjustment
    sim.advance(0.05, 0.0, 0.0, (0.0, 0.0))
    m = imu.read_mag()
    assert m is not None
    assert math.hypot(*m.field_ut) == pytest.approx(FieldModel().total_ut, abs=0.3)
    assert sim.ak[0x09] & 0x10  # 16-bit output selected


@pytest.mark.parametrize("heading_deg", [0.0, 45.0, 90.0, 200.0, 300.0])
def test_axis_alignment_of_the_ak8963(heading_deg: float) -> None:
    """The AK8963's X is the MPU's Y and its Z the MPU's -Z: a driver that took its axes as the MPU's would
    read the heading mirrored about 45 degrees and the field's vertical upside down."""
    sim = SimMpu9255(1, perfect=True, start_heading_deg=heading_deg)
    imu = started(sim)
    sim.advance(0.05, heading_deg, 0.0, (0.0, 0.0))
    m = imu.read_mag()
    assert m is not None
    assert wrap(heading_of_field_deg(m.field_ut) - (heading_deg - FieldModel().declination_deg)) == \
        pytest.approx(0.0, abs=0.5)
    assert m.field_ut[2] > 40.0  # the field dips down (northern hemisphere), +z is down


def test_the_calibration_parameters_remove_the_iron() -> None:
    sim = SimMpu9255(5, start_heading_deg=120.0)
    imu = started(sim)
    sim.advance(0.05, 120.0, 0.0, (0.0, 0.0))
    m = imu.read_mag()
    assert m is not None
    magnetic = 120.0 - FieldModel().declination_deg
    raw_error = abs(wrap(heading_of_field_deg(m.field_ut) - magnetic))
    cal = MagCalibration.from_params(sim.calibration_params())
    assert abs(wrap(heading_of_field_deg(cal.apply(m.field_ut)) - magnetic)) < 2.0 < raw_error


def test_the_ahrs_heading_converges_and_follows_a_turn() -> None:
    sim = SimMpu9255(2, start_heading_deg=30.0)
    imu = started(sim)
    ahrs = Ahrs(declination_deg=FieldModel().declination_deg,
                calibration=MagCalibration.from_params(sim.calibration_params()))
    heading, errors, rates = 30.0, [], []
    for k in range(1, 601):
        t = k * 0.05
        rate = 25.0 if 10.0 <= t < 20.0 else 0.0
        heading = (heading + rate * 0.05) % 360.0
        sim.advance(t, heading, 0.0, (0.0, 0.0))
        out = ahrs.update(imu.read_fifo(), imu.read_mag())
        if t < 1.9:
            assert out is None and not ahrs.ready  # measuring the gyro's offset at rest
        if out is not None and t > 8.0:
            errors.append(abs(wrap(out.heading_deg - heading)))
            if 11.0 < t < 19.0:
                rates.append(out.yaw_rate_dps)
    assert ahrs.gyro_offset_dps == pytest.approx(sim.gyro_bias_dps, abs=0.1)
    assert max(errors) < 5.0  # the gyro's 1 % scale error lags the compass in the turn
    assert math.sqrt(sum(e * e for e in errors) / len(errors)) < 3.0
    assert sum(rates) / len(rates) == pytest.approx(25.0, abs=0.5)


def test_parse_imu_url() -> None:
    assert parse_imu_url("i2c:/dev/i2c-1:0x68") == ("/dev/i2c-1", 0x68)
    assert parse_imu_url("i2c:/dev/i2c-1:0x69") == ("/dev/i2c-1", 0x69)
    assert parse_imu_url("i2c:/dev/i2c-1") == ("/dev/i2c-1", 0x68)
    for bad in ("/dev/i2c-1", "i2c:", "i2c:/dev/i2c-1:0xZZ", "i2c:/dev/i2c-1:0x99"):
        with pytest.raises(ValueError):
            parse_imu_url(bad)


class GarbageBus:
    """A bus that answers random bytes, short blocks and I/O errors."""

    def __init__(self, seed: int) -> None:
        self.rng = random.Random(seed)

    def _maybe_fail(self) -> None:
        if self.rng.random() < 0.05:
            raise OSError(errno.EIO, "I/O error")

    def read_byte_data(self, i2c_addr: int, register: int) -> int:
        self._maybe_fail()
        return self.rng.choice((0x71, 0x73, 0x48, self.rng.randrange(256)))

    def write_byte_data(self, i2c_addr: int, register: int, value: int) -> None:
        self._maybe_fail()

    def read_i2c_block_data(self, i2c_addr: int, register: int, length: int) -> list[int]:
        self._maybe_fail()
        n = length if self.rng.random() < 0.9 else self.rng.randrange(length + 1)
        return [self.rng.randrange(256) for _ in range(n)]


def test_garbage_from_the_bus_gives_imu_errors_only() -> None:
    ahrs = Ahrs()
    outcomes = {"ok": 0, "error": 0}
    for seed in range(300):
        imu = Mpu9255(GarbageBus(seed), sleep=lambda _s: None)
        try:
            imu.start()
            for _ in range(5):
                out = ahrs.update(imu.read_fifo(), imu.read_mag())
                assert out is None or 0.0 <= out.heading_deg < 360.0
            outcomes["ok"] += 1
        except ImuError as exc:
            assert isinstance(exc.fault, ImuFault)
            outcomes["error"] += 1
    assert outcomes["ok"] > 0 and outcomes["error"] > 0
