"""Attitude and heading from the IMU: x-io's Fusion AHRS (``imufusion``) on the gyro, accelerometer and compass.

Owns the turn from body-frame samples (``companion.io.mpu9255``: forward-right-down, deg/s, g, uT) to a true
heading and a yaw rate. Fusion runs in its default NWU convention (the body axes forward-left-up, into which
the samples are turned) at the IMU's sample rate, with its gyro bias
tracking (``imufusion.Bias``: the offset is learnt whenever the rover stands still) and its magnetic
rejection (a field whose direction disagrees with the gyro's attitude by more than ``magnetic_rejection_deg``
is ignored for up to ``rejection_timeout_s``, as motor currents and steel nearby cause). The heading is
tilt-compensated (Fusion's attitude knows which way is down), magnetic, then made true with COMPASS_DEC.

Every sample is corrected before Fusion sees it: the accelerometer by INS_ACCOFFS/ACCSCAL, the compass by
COMPASS_OFS/DIA/ODI and then the motors' interference at the duty they ran at (COMPASS_MOT / COMPASS_PMOT,
``companion.nav.compass_mot``), and all three (gyro, accelerometer, compass) turned from the board's axes into the
vehicle's by the mounting trim AHRS_TRIM_X/Y (``companion.io.mpu9255.AccelCalibration``), so the tilt
compensation works with the calibrated accelerometer and a board mounted off level reads the vehicle level.
A new calibration applies from the next sample.

Start-up: the MPU's zero-rate offset (a few deg/s, more than Fusion's stationary threshold) is measured first
over ``gyro_cal_s`` of samples while the rover stands still, as ArduPilot's start-up gyro calibration does
(INS_GYR_CAL); motion during it starts it again. Until then and through Fusion's own start-up (its
initialising flag), ``ready`` is False and no heading is given.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import imufusion
import numpy as np

from companion.io.mpu9255 import AccelCalibration, ImuSample, MagCalibration, MagSample
from companion.nav.compass_mot import MotorCompensation

__all__ = ["Ahrs", "AhrsConfig", "AhrsOutput"]


@dataclass(frozen=True, slots=True)
class AhrsConfig:
    rate_hz: float = 100.0
    gain: float = 0.5  # Fusion's default
    magnetic_rejection_deg: float = 10.0
    acceleration_rejection_deg: float = 10.0
    rejection_timeout_s: float = 5.0
    gyro_cal_s: float = 2.0
    gyro_cal_still_dps: float = 1.0  # a sample further than this from the first one: the rover moved
    gyro_range_dps: float = 500.0


@dataclass(frozen=True, slots=True)
class AhrsOutput:
    heading_deg: float
    """True heading, degrees clockwise from true north, [0, 360)."""
    yaw_rate_dps: float
    """Turn rate about the vertical, clockwise positive (the heading's rate), from the gyro."""
    magnetometer_ignored: bool
    """Fusion's magnetic rejection is ignoring the compass (a disturbance)."""
    roll_deg: float = 0.0
    """The vehicle's roll (right side down positive), after the mounting trim."""
    pitch_deg: float = 0.0
    """The vehicle's pitch (nose up positive), after the mounting trim."""


class Ahrs:
    """Feed ``update(samples, mag)`` with each FIFO batch and the latest compass reading (or None).

    :param declination_deg: COMPASS_DEC in degrees (east positive), added to the magnetic heading.
    :param calibration: hard and soft iron (COMPASS_OFS/DIA/ODI), applied to every compass reading.
    :param accel_calibration: accelerometer offsets and scales and the mounting trim (INS_ACC*, AHRS_TRIM_*).
    :param motor_compensation: the motors' interference on the compass (COMPASS_MOT*, COMPASS_PMOT*).
    """

    def __init__(self, config: AhrsConfig | None = None, declination_deg: float = 0.0,
                 calibration: MagCalibration | None = None,
                 accel_calibration: AccelCalibration | None = None,
                 motor_compensation: MotorCompensation | None = None) -> None:
        self.config = c = config if config is not None else AhrsConfig()
        self.declination_deg = declination_deg
        self.calibration = calibration if calibration is not None else MagCalibration()
        self.accel_calibration = accel_calibration if accel_calibration is not None else AccelCalibration()
        self.motor_compensation = motor_compensation if motor_compensation is not None else MotorCompensation()
        self._ahrs = imufusion.Ahrs()
        self._ahrs.set_settings(imufusion.AhrsSettings(
            sample_rate=c.rate_hz, convention=imufusion.CONVENTION_NWU, gain=c.gain,
            gyroscope_range=c.gyro_range_dps, acceleration_rejection=c.acceleration_rejection_deg,
            magnetic_rejection=c.magnetic_rejection_deg, rejection_timeout=round(c.rejection_timeout_s * c.rate_hz)))
        self._ahrs.set_sample_period(1.0 / c.rate_hz)
        self._bias = imufusion.Bias()
        self._bias.set_settings(imufusion.BiasSettings(sample_rate=c.rate_hz))
        self._cal_sum = [0.0, 0.0, 0.0]
        self._cal_first: tuple[float, float, float] | None = None
        self._cal_n = 0
        self.gyro_offset_dps: tuple[float, float, float] | None = None
        self._mag: np.ndarray | None = None
        self._last: AhrsOutput | None = None
        self.samples = 0

    def restart_gyro_calibration(self) -> None:
        """Measure the gyro's offset again (MAV_CMD_PREFLIGHT_CALIBRATION's gyro): not ready until it is done."""
        self.gyro_offset_dps = None
        self._cal_sum, self._cal_n, self._cal_first = [0.0, 0.0, 0.0], 0, None
        self._bias.set_offset(np.zeros(3))
        self._last = None

    @property
    def accel_calibration(self) -> AccelCalibration:
        return self._accel_cal

    @accel_calibration.setter
    def accel_calibration(self, value: AccelCalibration) -> None:
        self._accel_cal = value
        self._trim = np.array(value.trim_matrix())
        self._identity = value == AccelCalibration()  # the uncalibrated default: nothing to apply

    @property
    def ready(self) -> bool:
        """The gyro offset is measured and Fusion's start-up is over: the heading can be used."""
        return self._last is not None

    @property
    def output(self) -> AhrsOutput | None:
        return self._last

    def update(self, samples: Sequence[ImuSample], mag: MagSample | None,
               duty: tuple[float, float] = (0.0, 0.0)) -> AhrsOutput | None:
        """Run the filter over a batch (oldest first), ``duty`` the motors' (left, right) while the compass
        reading was taken. Returns the output after it, or None while starting."""
        if mag is not None:
            field = np.array(self.calibration.apply(mag.field_ut))
            if self.motor_compensation.active:
                field = field + np.array(self.motor_compensation.offset_ut(*duty))
            mx, my, mz = self._trim @ field
            self._mag = np.array([mx, -my, -mz])
        for s in samples:
            self._one(s)
        return self._last

    def _one(self, s: ImuSample) -> None:
        self.samples += 1
        if self.gyro_offset_dps is None:
            self._calibrate_gyro(s.gyro_dps)
            return
        off = self.gyro_offset_dps
        g = np.array([s.gyro_dps[0] - off[0], s.gyro_dps[1] - off[1], s.gyro_dps[2] - off[2]])
        if self._identity:
            a = s.accel_g
        else:
            g = self._trim @ g
            a = self._trim @ np.array(self._accel_cal.apply(s.accel_g))
        # forward-right-down -> forward-left-up
        gyro = self._bias.update(np.array([g[0], -g[1], -g[2]]))
        accel = np.array([a[0], -a[1], -a[2]])
        if self._mag is not None:
            self._ahrs.update(gyro, accel, self._mag)
        else:
            self._ahrs.update_no_magnetometer(gyro, accel)
        if self._ahrs.get_flags().startup or self._mag is None:
            return
        w, x, y, z = self._ahrs.get_quaternion().tolist()
        yaw_deg = math.degrees(math.atan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z)))
        # The body rate's vertical component in the earth frame: the third row of the attitude matrix.
        r20, r21, r22 = 2.0 * (x * z - w * y), 2.0 * (y * z + w * x), 1.0 - 2.0 * (x * x + y * y)
        yaw_rate = -float(r20 * gyro[0] + r21 * gyro[1] + r22 * gyro[2])  # NWU's yaw is counter-clockwise
        heading = (self.declination_deg - yaw_deg) % 360.0
        ignored = bool(self._ahrs.get_internal_states().magnetometer_ignored)
        roll_deg = math.degrees(math.atan2(2.0 * (w * x + y * z), 1.0 - 2.0 * (x * x + y * y)))
        pitch_deg = -math.degrees(math.asin(max(-1.0, min(1.0, 2.0 * (w * y - z * x)))))  # NWU's y points left
        self._last = AhrsOutput(0.0 if heading >= 360.0 else heading, yaw_rate, ignored, roll_deg, pitch_deg)

    def _calibrate_gyro(self, gyro_dps: tuple[float, float, float]) -> None:
        c = self.config
        if self._cal_first is None:
            self._cal_first = gyro_dps
        if any(abs(gyro_dps[i] - self._cal_first[i]) > c.gyro_cal_still_dps for i in range(3)):
            self._cal_sum, self._cal_n, self._cal_first = [0.0, 0.0, 0.0], 0, gyro_dps  # moved: again
        for i in range(3):
            self._cal_sum[i] += gyro_dps[i]
        self._cal_n += 1
        if self._cal_n >= c.gyro_cal_s * c.rate_hz:
            mean = tuple(v / self._cal_n for v in self._cal_sum)
            self.gyro_offset_dps = mean  # type: ignore[assignment]
