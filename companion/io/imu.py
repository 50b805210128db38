"""The IMU as the runtime sees it: opening the I2C bus, starting the driver, retrying, and the AHRS behind it.

Owns the IMU's life in the running companion: the bus (``smbus2.SMBus`` on the config's device, or a bus
the simulator gives), ``companion.io.mpu9255.Mpu9255`` started and restarted, health (a fault typed as
``ImuFault``), and ``companion.nav.ahrs.Ahrs`` fed with every FIFO batch. ``poll(now_s)`` is called on every
pass of the loop and never raises: it returns the AHRS's output when there is a new one, and the state for
the vehicle's pre-arm checks and heading failsafe in ``ready`` / ``fault``.

Every sample is turned from the board's axes into the rover's by the board orientation (AHRS_ORIENTATION,
``companion.nav.board_orientation``) as it is read: ``last_samples`` and ``last_mag``, which the calibrations
take, and the AHRS's input are all in the rover's axes.

A device that is missing at start, or fails later, is tried again every ``RETRY_S``; one that answers but
gives no sample for ``SILENT_AFTER_S`` counts as silent (a FIFO that stopped, a reset chip).
"""

from __future__ import annotations

import logging
import os
import stat
from collections.abc import Callable

from companion.io.i2c_socket import SocketI2CBus
from companion.io.mpu9255 import (
    AccelCalibration,
    I2CBus,
    ImuError,
    ImuFault,
    ImuSample,
    MagCalibration,
    MagSample,
    Mpu9255,
    parse_imu_url,
)
from companion.nav.ahrs import Ahrs, AhrsConfig, AhrsOutput
from companion.nav.board_orientation import Rotation, rotate
from companion.nav.compass_mot import MotorCompensation

__all__ = ["ImuPort", "open_smbus"]

log = logging.getLogger(__name__)

RETRY_S = 2.0
SILENT_AFTER_S = 0.5


def open_smbus(device: str) -> I2CBus:
    """smbus2's SMBus on a device path (/dev/i2c-1). OSError when it is not there (I2C not enabled). A Unix
    socket at that path is the SITL's simulated chip (``companion.io.i2c_socket``: the same calls over it)."""
    if stat.S_ISSOCK(os.stat(device).st_mode):
        return SocketI2CBus(device)
    from smbus2 import SMBus  # on the rover only; the simulator brings its own bus

    return SMBus(device)


class ImuPort:
    """:param url: the config's ``imu`` (``i2c:/dev/i2c-1:0x68``).
    :param bus: a bus to use instead of opening the device (the simulated chip).
    :param sleep: the driver's start-up waits (a no-op under a simulated clock).
    :param orientation: how the board is mounted (AHRS_ORIENTATION).
    """

    def __init__(self, url: str, declination_deg: float, calibration: MagCalibration, *,
                 bus: I2CBus | None = None, sleep: Callable[[float], None] | None = None,
                 opener: Callable[[str], I2CBus] = open_smbus,
                 accel_calibration: AccelCalibration | None = None,
                 motor_compensation: MotorCompensation | None = None,
                 orientation: Rotation = Rotation.NONE) -> None:
        self.url = url
        self.orientation = orientation
        self.device, self.address = parse_imu_url(url)
        self._bus = bus
        self._opener = opener
        self._sleep = sleep
        self._declination_deg = declination_deg
        self._calibration = calibration
        self._accel_calibration = accel_calibration if accel_calibration is not None else AccelCalibration()
        self._motor_compensation = motor_compensation if motor_compensation is not None else MotorCompensation()
        self.motor_duty: tuple[float, float] = (0.0, 0.0)
        """The (left, right) duty the motors are commanded: the compass's motor compensation follows it."""
        self.driver: Mpu9255 | None = None
        self.ahrs: Ahrs | None = None
        self.fault: ImuFault | None = ImuFault.NO_DEVICE
        self.detail = "not started"
        self._retry_at_s = -1.0
        self._last_sample_s: float | None = None
        self.starts = 0
        self.failures = 0
        self.last_mag: MagSample | None = None  # the last poll's raw reading (for the compass calibration)
        self.last_samples: list[ImuSample] = []  # the last poll's raw samples (for the accelerometer's)

    @property
    def ready(self) -> bool:
        return self.fault is None and self.ahrs is not None and self.ahrs.ready

    def calibrate_gyro(self) -> bool:
        """Measure the gyro's offset again (the rover must stand still); False when no AHRS runs."""
        if self.ahrs is None:
            return False
        self.ahrs.restart_gyro_calibration()
        return True

    def set_calibration(self, declination_deg: float, calibration: MagCalibration,
                        accel_calibration: AccelCalibration | None = None,
                        motor_compensation: MotorCompensation | None = None) -> None:
        """COMPASS_DEC, COMPASS_OFS/DIA/ODI, INS_ACC* / AHRS_TRIM_* and COMPASS_MOT* / COMPASS_PMOT* changed: they
        apply from the next sample."""
        self._declination_deg = declination_deg
        self._calibration = calibration
        if accel_calibration is not None:
            self._accel_calibration = accel_calibration
        if motor_compensation is not None:
            self._motor_compensation = motor_compensation
        if self.ahrs is not None:
            self.ahrs.declination_deg = declination_deg
            self.ahrs.calibration = calibration
            self.ahrs.accel_calibration = self._accel_calibration
            self.ahrs.motor_compensation = self._motor_compensation

    def set_orientation(self, orientation: Rotation) -> None:
        """AHRS_ORIENTATION changed: samples turn by it from the next poll, and the AHRS starts again (its gyro
        offset and attitude were in the old axes)."""
        if orientation is self.orientation:
            return
        self.orientation = orientation
        if self.driver is not None:
            self.ahrs = self._new_ahrs(self.driver)

    def poll(self, now_s: float) -> AhrsOutput | None:
        if self.driver is None:
            if now_s < self._retry_at_s:
                return None
            self._start(now_s)
            return None
        assert self.ahrs is not None
        self.last_mag = None
        self.last_samples = []
        try:
            samples = self.driver.read_fifo()
            mag = self.driver.read_mag()
        except ImuError as exc:
            self._fail(exc.fault, exc.detail, now_s)
            return None
        o = self.orientation
        if o is not Rotation.NONE:  # the board's axes to the rover's, before anything uses them
            samples = [ImuSample(rotate(o, s.gyro_dps), rotate(o, s.accel_g)) for s in samples]
            if mag is not None:
                mag = MagSample(rotate(o, mag.field_ut), mag.overrun)
        self.last_samples, self.last_mag = samples, mag
        if samples:
            self._last_sample_s = now_s
        elif self._last_sample_s is not None and now_s - self._last_sample_s > SILENT_AFTER_S:
            self._fail(ImuFault.SILENT, f"no sample for {now_s - self._last_sample_s:.1f} s", now_s)
            return None
        if not samples:
            return None
        return self.ahrs.update(samples, mag, self.motor_duty)

    def _start(self, now_s: float) -> None:
        self._retry_at_s = now_s + RETRY_S
        try:
            if self._bus is None:
                self._bus = self._opener(self.device)
        except OSError as exc:
            self._note(ImuFault.NO_DEVICE, f"{self.device}: {exc.strerror or exc}")
            return
        driver = Mpu9255(self._bus, self.address, **({"sleep": self._sleep} if self._sleep is not None else {}))
        try:
            model = driver.start()
        except ImuError as exc:
            self._note(exc.fault, exc.detail)
            return
        self.driver = driver
        self.ahrs = self._new_ahrs(driver)
        self.fault = None
        self.detail = model
        self._last_sample_s = now_s
        self.starts += 1
        log.info("IMU %s at %s: started (ASA %s)", model, self.url, driver.asa)

    def _new_ahrs(self, driver: Mpu9255) -> Ahrs:
        return Ahrs(AhrsConfig(rate_hz=driver.rate_hz), self._declination_deg, self._calibration,
                    self._accel_calibration, self._motor_compensation)

    def _fail(self, fault: ImuFault, detail: str, now_s: float) -> None:
        self.failures += 1
        self.driver = None
        self.ahrs = None
        self._retry_at_s = now_s + RETRY_S
        self._note(fault, detail)

    def _note(self, fault: ImuFault, detail: str) -> None:
        if (fault, detail) != (self.fault, self.detail):
            log.error("IMU at %s: %s (%s); retrying every %.0f s", self.url, fault.value, detail, RETRY_S)
        self.fault = fault
        self.detail = detail
