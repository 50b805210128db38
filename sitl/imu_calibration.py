"""The IMU calibration a user does before a mission, on the simulated MPU-9255, by the product's own code.

Owns the simulations' calibration step (``--imu-cal``): which parameters a run's companion starts with for its
MPU-9255, chosen by ``ImuCal``:

* ``fit`` (the default): the calibrations run as a user runs them from QGroundControl, on the chip's own
  samples read by the companion's driver (``companion.io.mpu9255``), through the companion's calibration
  services, sans-IO (``companion.mavlink.accel_cal.AccelCalService``, ``companion.mavlink.mag_cal
  .MagCalService``): first the six-position accelerometer calibration (the rover held still for a second
  in each of QGC's positions, level, left, right, nose down, nose up, back), then the onboard compass
  calibration (the rover turned once about the vertical with each side down in turn, tumbled from one to
  the next; then with each corner and each edge down, and on through seeded random orientations, as a
  user who watches the progress bar does, until the service reports success), then the compass/motor
  calibration (``companion.mavlink.compass_mot.CompassMotService``: the rover level with its wheels off the
  ground while the service runs each motor through its profile, the chip's motor field following the duty
  as the world's does); and their results (INS_ACCOFFS/ACCSCAL, AHRS_TRIM, COMPASS_OFS/DIA/ODI, COMPASS_MOT*,
  COMPASS_PMOT*) are the parameters.
* ``known``: the values that undo this seed's errors exactly (``SimMpu9255.calibration_params``,
  ``accel_calibration_params`` and ``motor_compensation_params``): the comparison, what a perfect
  calibration would give.
* ``none``: no IMU calibration at all (the parameters' defaults).

COMPASS_DEC is not an IMU calibration: with COMPASS_AUTODEC 1 (the default) the companion finds it from its first
fix (``companion.nav.declination``) and nothing is set here; with 0 the site's declination is given, as a user types
it in.

The board may be mounted turned (``SimMpu9255.mount``): the user has set AHRS_ORIENTATION first (``told``, QGC's
"Autopilot Orientation"), and the driver's samples are turned by it as the companion turns them
(``companion.nav.board_orientation``), so the calibrations run in the axes the companion will use.

The calibration runs on a chip of the same seed as the mission's, built for it: the same part (its errors
are the seed's; ``SimMpu9255``'s errors are drawn from the seed alone), so the mission's chip keeps its own
time and noise, and the three choices differ in the parameters only. The chip is held in each attitude
(``SimMpu9255.held_attitude``) with the motors off.
"""

from __future__ import annotations

import enum
import math
import random
from collections.abc import Iterator
from dataclasses import dataclass

import numpy as np
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from companion.io.mpu9255 import AccelCalibration, ImuSample, MagCalibration, MagSample, Mpu9255
from companion.mavlink.accel_cal import AccelCalKind, AccelCalService
from companion.mavlink.compass_mot import CompassMotService, CompassMotStop
from companion.mavlink.mag_cal import MagCalService, MagCalState
from companion.nav.accel_cal import Position
from companion.nav.board_orientation import Rotation, rotate
from sitl.mpu9255_sim import FieldModel, SimMpu9255

__all__ = ["IMU_CAL_CHOICES", "ImuCal", "ImuCalibrationFailed", "ImuCalResult", "calibrate_imu",
           "imu_cal_params"]

STEP_S = 0.01  # the held attitude changes at 100 Hz, the chip's sample rate
POLL_EVERY = 5  # the driver's FIFO and compass read every 50 ms, as the runtime reads them
PLACE_S = 1.0  # an accelerometer position: placed, then the service's one second of still samples
SPIN_S = 6.0  # one turn about the vertical with a side (corner, edge) down
TUMBLE_S = 2.0  # from one of those to the next
COMPASS_LIMIT_S = 280.0  # under the service's own 300 s timeout


class ImuCal(enum.Enum):
    FIT = "fit"
    KNOWN = "known"
    NONE = "none"


IMU_CAL_CHOICES = tuple(c.value for c in ImuCal)


class ImuCalibrationFailed(RuntimeError):
    """The product's calibration refused the simulated user's samples (a bug to look at, not a run to score)."""


@dataclass(frozen=True, slots=True)
class ImuCalResult:
    params: dict[str, float]
    mag_fitness_mgauss: float | None = None
    mag_completion: float | None = None
    compass_s: float | None = None  # how long the user turned the rover
    motor_interference_pct: float | None = None  # COMPASSMOT_STATUS's last figure


Matrix = np.ndarray


def _axis_angle(axis: np.ndarray, angle_rad: float) -> Matrix:
    x, y, z = axis / np.linalg.norm(axis)
    c, s = math.cos(angle_rad), math.sin(angle_rad)
    k = 1.0 - c
    return np.array([[c + x * x * k, x * y * k - z * s, x * z * k + y * s],
                     [y * x * k + z * s, c + y * y * k, y * z * k - x * s],
                     [z * x * k - y * s, z * y * k + x * s, c + z * z * k]])


def _log(r: Matrix) -> tuple[np.ndarray, float]:
    """Axis and angle of a rotation."""
    angle = math.acos(max(-1.0, min(1.0, (float(np.trace(r)) - 1.0) / 2.0)))
    if angle < 1e-9:
        return np.array([1.0, 0.0, 0.0]), 0.0
    if abs(angle - math.pi) < 1e-6:
        w, v = np.linalg.eigh((r + np.eye(3)) / 2.0)
        return v[:, int(np.argmax(w))], angle
    axis = np.array([r[2, 1] - r[1, 2], r[0, 2] - r[2, 0], r[1, 0] - r[0, 1]]) / (2.0 * math.sin(angle))
    return axis, angle


def _down(body_vec: tuple[float, float, float]) -> Matrix:
    """A body-to-NED rotation that puts the body vector pointing down."""
    v = np.array(body_vec, dtype=float)
    v /= np.linalg.norm(v)
    down = np.array([0.0, 0.0, 1.0])
    axis = np.cross(v, down)
    s, c = float(np.linalg.norm(axis)), float(v @ down)
    if s < 1e-9:
        return np.eye(3) if c > 0.0 else _axis_angle(np.array([1.0, 0.0, 0.0]), math.pi)
    return _axis_angle(axis, math.atan2(s, c))


def _held(position: Position) -> Matrix:
    """The attitude of the rover held in an accelerometer position: its ``up_body`` points up."""
    up = position.up_body
    return _down((-up[0], -up[1], -up[2]))


def _compass_path(seed: int) -> Iterator[Matrix]:
    """Attitudes at STEP_S: each side down and turned about the vertical, then each corner and edge, then on
    through random orientations (a user still turning while the progress bar is not full)."""
    sides = [(0, 0, 1), (1, 0, 0), (0, 1, 0), (-1, 0, 0), (0, -1, 0), (0, 0, -1)]
    corners = [(x, y, z) for x in (1, -1) for y in (1, -1) for z in (1, -1)]
    edges = [v for v in ((1, 1, 0), (1, -1, 0), (-1, 1, 0), (-1, -1, 0), (1, 0, 1), (1, 0, -1), (-1, 0, 1),
                         (-1, 0, -1), (0, 1, 1), (0, 1, -1), (0, -1, 1), (0, -1, -1))]
    rng = random.Random(f"imu-cal-{seed}")
    targets: Iterator[Matrix] = iter([_down(v) for v in sides + corners + edges])
    current: Matrix | None = None
    while True:
        target = next(targets, None)
        if target is None:
            target = _down((rng.gauss(0, 1), rng.gauss(0, 1), rng.gauss(0, 1)))
        if current is not None:
            axis, angle = _log(target @ current.T)
            n = int(TUMBLE_S / STEP_S)
            for i in range(n):
                yield _axis_angle(axis, angle * i / n) @ current
        n = int(SPIN_S / STEP_S)
        for i in range(n):
            yield _axis_angle(np.array([0.0, 0.0, 1.0]), 2.0 * math.pi * i / n) @ target
        current = target


class _Bench:
    """The chip held by the simulated user and read by the companion's driver, on a clock of its own."""

    def __init__(self, seed: int, perfect: bool, field: FieldModel, mount: Rotation = Rotation.NONE,
                 told: Rotation = Rotation.NONE) -> None:
        self.chip = SimMpu9255(seed, perfect=perfect, field=field, mount=mount)
        self.told = told
        self.driver = Mpu9255(self.chip, sleep=lambda _s: None)
        self.driver.start()
        self.t_s = 0.0
        self._steps = 0

    def hold(self, attitude: Matrix):  # noqa: ANN201 - (samples, mag) when the driver reads, else None
        self.chip.held_attitude = tuple(tuple(float(v) for v in row) for row in attitude)
        self._steps += 1
        self.t_s = self._steps * STEP_S
        self.chip.advance(self.t_s, 0.0, 0.0, (0.0, 0.0))
        return self._read()

    def stand(self, duty: tuple[float, float]):  # noqa: ANN201 - as ``hold``
        """Level and still (wheels off the ground), the motors at ``duty``."""
        self.chip.held_attitude = None
        self._steps += 1
        self.t_s = self._steps * STEP_S
        self.chip.advance(self.t_s, 0.0, 0.0, duty)
        return self._read()

    def _read(self):  # noqa: ANN202
        if self._steps % POLL_EVERY:
            return None
        samples, mag = self.driver.read_fifo(), self.driver.read_mag()
        o = self.told
        if o is not Rotation.NONE:  # as companion.io.imu.ImuPort turns them
            samples = [ImuSample(rotate(o, s.gyro_dps), rotate(o, s.accel_g)) for s in samples]
            mag = MagSample(rotate(o, mag.field_ut), mag.overrun) if mag is not None else None
        return samples, mag


def _accel_calibration(bench: _Bench) -> dict[str, float]:
    service = AccelCalService()
    result, out = service.command(AccelCalKind.SIX_POSITION, 0, bench.t_s, armed=False, imu_running=True,
                                  rate_hz=bench.driver.rate_hz, gyro_offset_dps=None,
                                  calibration=AccelCalibration())
    if result != mavlink.MAV_RESULT_ACCEPTED:
        raise ImuCalibrationFailed(f"accelerometer calibration refused: {out.texts}")
    params: dict[str, float] = {}
    for position in Position:
        attitude = _held(position)
        for _ in range(int(PLACE_S / STEP_S)):  # placed, settling
            bench.hold(attitude)
        service.tick(bench.t_s)
        if not service.on_ack():  # the user presses Next
            raise ImuCalibrationFailed(f"accelerometer calibration did not ask for {position.name}")
        for _ in range(int(3 * PLACE_S / STEP_S)):
            got = bench.hold(attitude)
            if got is None:
                continue
            _, out = service.on_samples(got[0], bench.t_s)
            params.update(out.params)
            if service.waiting_for_position or not service.running:
                break
        if any("FAILED" in text or "Accel cal:" in text for _sev, text in out.texts):
            raise ImuCalibrationFailed(f"accelerometer calibration at {position.name}: {out.texts}")
    if not params:
        raise ImuCalibrationFailed("accelerometer calibration gave no parameters")
    return params


def _compass_calibration(bench: _Bench, seed: int) -> tuple[dict[str, float], MagCalService, float]:
    service = MagCalService(imu_configured=True)
    start_s = bench.t_s
    result, texts = service.command(mavlink.MAV_CMD_DO_START_MAG_CAL, (0.0, 0.0, 1.0), start_s)  # autosave
    if result != mavlink.MAV_RESULT_ACCEPTED:
        raise ImuCalibrationFailed(f"compass calibration refused: {texts}")
    for attitude in _compass_path(seed):
        got = bench.hold(attitude)
        if got is not None and got[1] is not None:
            service.on_mag(got[1].field_ut, bench.t_s)
        if service.state is not MagCalState.RUNNING or bench.t_s - start_s > COMPASS_LIMIT_S:
            break
    params = service.take_params()
    if params is None:
        cal = service.calibrator
        raise ImuCalibrationFailed(f"compass calibration {service.state.value}: completion "
                                   f"{cal.completion if cal else 0.0:.2f}, fit {service.fit}")
    return params, service, bench.t_s - start_s


def _motor_calibration(bench: _Bench, compass_params: dict[str, float]) -> tuple[dict[str, float], float]:
    service = CompassMotService()
    result, refusal, out = service.command(0, bench.t_s, armed=False, imu_running=True, moving=False,
                                           other_calibration=False, base_ready=True,
                                           calibration=MagCalibration.from_params(compass_params))
    if result != mavlink.MAV_RESULT_ACCEPTED:
        raise ImuCalibrationFailed(f"compass/motor calibration refused: {refusal}")
    params: dict[str, float] = {}
    interference = math.nan
    while service.running:
        got = bench.stand(service.duty(bench.t_s) or (0.0, 0.0))
        if got is not None and got[1] is not None:
            service.on_mag(got[1].field_ut, bench.t_s)
        out = service.tick(bench.t_s)
        params.update(out.params)
        for _link, msg in out.messages:
            if msg.get_type() == "COMPASSMOT_STATUS":
                interference = float(msg.interference)
    if out.stopped is not CompassMotStop.DONE or not params:
        raise ImuCalibrationFailed(f"compass/motor calibration: {out.stopped}, {out.texts}")
    return params, interference


def calibrate_imu(seed: int, *, perfect: bool = False, field: FieldModel | None = None,
                  mount: Rotation = Rotation.NONE, told: Rotation = Rotation.NONE) -> ImuCalResult:
    """The fit: the accelerometer's six positions, then the compass's turns, on this seed's chip, mounted as
    ``mount`` with the companion told AHRS_ORIENTATION ``told``."""
    bench = _Bench(seed, perfect, field if field is not None else FieldModel(), mount, told)
    accel = _accel_calibration(bench)
    mag, service, compass_s = _compass_calibration(bench, seed)
    motors, interference = _motor_calibration(bench, mag)
    fit = service.fit
    return ImuCalResult({**accel, **mag, **motors}, fit.fitness_mgauss if fit is not None else None,
                        service.calibrator.completion if service.calibrator is not None else None,
                        round(compass_s, 2), interference)


def imu_cal_params(imu: SimMpu9255, seed: int, how: ImuCal | str, *, told: Rotation = Rotation.NONE,
                   autodec: bool = False) -> tuple[dict[str, float], ImuCalResult | None]:
    """The parameters a run's companion starts with for this chip: its calibration (as ``how`` says, in the axes
    of a companion told AHRS_ORIENTATION ``told``), and COMPASS_DEC when ``autodec`` is off (COMPASS_AUTODEC 0:
    the user types the site's declination in; with 1 the companion finds it); and the fit's result (None unless
    ``fit``)."""
    how = ImuCal(how)
    declination = {} if autodec else {"COMPASS_DEC": math.radians(imu.field.declination_deg)}
    if how is ImuCal.NONE:
        return declination, None
    if how is ImuCal.KNOWN:
        return {**imu.calibration_params(told), **imu.accel_calibration_params(told),
                **imu.motor_compensation_params(told), **declination}, None
    result = calibrate_imu(seed, perfect=imu.perfect, field=imu.field, mount=imu.mount, told=told)
    return {**result.params, **declination}, result
