"""A register-level simulated MPU-9255 (MPU-6500 + AK8963) behind the driver's I2C bus interface.

This module owns the simulated IMU: it answers ``read_byte_data`` / ``write_byte_data`` /
``read_i2c_block_data`` as the chip does (WHO_AM_I, reset, the configuration registers, the 512-byte FIFO
at 1 kHz / (1 + SMPLRT_DIV), INT_STATUS's FIFO overflow, the bypass that puts the AK8963 at 0x0C, its fuse
ROM, continuous modes 1 and 2, 14- and 16-bit output, DRDY / DOR / HOFL, the read that ends at ST2), so the
companion's own driver (``companion.io.mpu9255``) decodes every simulated sample. ``advance`` is called by
the world after each physics step with the truth (heading, speed, the motors' duty).

Errors (one ``random.Random`` per device, seeded):

* gyro: white noise of 0.01 deg/s/sqrt(Hz) (MPU-9250 datasheet, rate noise spectral density), an initial
  bias of 1-3 deg/s per axis (the datasheet's zero-rate tolerance is +-5 deg/s), a random walk of
  0.005 deg/s/sqrt(s) (ours: the datasheet gives none) and a sensitivity error of +-1 %;
* accelerometer: white noise of 300 ug/sqrt(Hz) (datasheet), a bias of up to +-30 mg per axis and a
  sensitivity error of +-3 % per axis (the datasheet's initial tolerance; drawn from a generator of its own,
  so the other errors of a seed are those they were before it existed);
* magnetometer: the earth's field at the site (``FieldModel``), a hard-iron offset of 5-30 uT per axis and a
  symmetric soft-iron matrix (diagonal 1 +- 0.08, off-diagonal +- 0.04) per seed, interference from each
  motor's current (2-6 uT at full duty per motor, a direction per seed, proportional to the duty), white
  noise of 0.3 uT (ours), the per-chip sensitivity (ASA 150-190 in the fuse ROM) and the output's
  quantisation: 0.15 uT/LSB in the 16-bit mode the driver uses, 0.6 uT/LSB in 14-bit mode.

``calibration_params()`` gives the COMPASS_OFS/DIA/ODI values that remove this device's hard and soft iron,
and ``accel_calibration_params()`` the INS_ACCOFFS/ACCSCAL values that remove its accelerometer's bias and
sensitivity error, and ``motor_compensation_params()`` the COMPASS_MOT / COMPASS_PMOT values that cancel its
motors' field: the truth the calibrations are tested against.

Mounting (``mount``, ``companion.nav.board_orientation.Rotation``, the simulators' ``--imu-mount``): the board
may be fitted turned on the rover (``vehicle = mount.matrix @ board``, ArduPilot's convention); the truth is turned
into the board's axes first, and every error above is the board's own, in its axes. The ``*_params`` methods take
the orientation the companion is told (AHRS_ORIENTATION), and give the values that undo the errors in the axes the
companion then works in (the rover's, when it is told the true mounting).

``held_attitude`` holds the chip in a body-to-NED rotation (a person holding the rover on its side for the
accelerometer calibration, or turning it for the compass's): the accelerometer feels gravity and the
magnetometer the field in it; the gyro sees no turn.

Faults for tests: ``present = False`` (nothing answers: every transfer raises OSError, as an unwired bus),
``silent = True`` (stops answering, as a loose connector), ``who_am_i`` (another part).
"""

from __future__ import annotations

import errno
import math
import random
import threading
from dataclasses import dataclass
from datetime import datetime
from functools import cache

from companion.nav.board_orientation import Rotation
from sitl.gps import DEFAULT_START_UTC

__all__ = ["FieldModel", "SimMpu9255"]

MPU_ADDRESS = 0x68
AK_ADDRESS = 0x0C
FIFO_BYTES = 512
G_MPS2 = 9.80665


@dataclass(frozen=True, slots=True)
class FieldModel:
    """The earth's field at the site. The default is about MDRS, Utah (WMM, rounded): 50 uT, dipping 64 degrees,
    10.6 E; ``at`` gives a course's own from IGRF-14 (``ppigrf``: another model, and another program, than the
    companion's WMM2025 by ``pygeomag``, so the companion's automatic declination is checked against an
    independent truth)."""

    total_ut: float = 50.0
    inclination_deg: float = 64.0
    declination_deg: float = 10.6

    @classmethod
    def at(cls, lat_deg: float, lon_deg: float, alt_m: float = 0.0, when: datetime | None = None) -> FieldModel:
        """IGRF-14's main field at a WGS84 place (geodetic) and time (default: the simulated GPS's start date)."""
        return _igrf_field(round(lat_deg, 4), round(lon_deg, 4), round(alt_m), when or DEFAULT_START_UTC)

    def ned_ut(self) -> tuple[float, float, float]:
        inc, dec = math.radians(self.inclination_deg), math.radians(self.declination_deg)
        h = self.total_ut * math.cos(inc)
        return h * math.cos(dec), h * math.sin(dec), self.total_ut * math.sin(inc)


@cache
def _igrf_field(lat_deg: float, lon_deg: float, alt_m: float, when: datetime) -> FieldModel:
    import ppigrf  # the simulator's truth only (the [sim] extra)

    east, north, up = (float(v.item()) for v in ppigrf.igrf(lon_deg, lat_deg, alt_m / 1000.0,
                                                            when.replace(tzinfo=None)))
    horizontal = math.hypot(north, east)
    return FieldModel(math.sqrt(horizontal ** 2 + up ** 2) / 1000.0, math.degrees(math.atan2(-up, horizontal)),
                      math.degrees(math.atan2(east, north)))


def _i16_bytes_be(v: float, limit: int = 32767) -> tuple[int, int]:
    n = max(-limit - 1, min(limit, int(round(v)))) & 0xFFFF
    return n >> 8, n & 0xFF


def _mat_vec(m: tuple[tuple[float, ...], ...], v: tuple[float, ...]) -> tuple[float, float, float]:
    return (m[0][0] * v[0] + m[0][1] * v[1] + m[0][2] * v[2],
            m[1][0] * v[0] + m[1][1] * v[1] + m[1][2] * v[2],
            m[2][0] * v[0] + m[2][1] * v[1] + m[2][2] * v[2])


def _transpose(m: tuple[tuple[float, ...], ...]) -> tuple[tuple[float, float, float], ...]:
    return tuple(tuple(m[j][i] for j in range(3)) for i in range(3))  # type: ignore[return-value]


def _mat_mul(a: tuple[tuple[float, ...], ...], b: tuple[tuple[float, ...], ...]) -> tuple[tuple[float, ...], ...]:
    return tuple(tuple(sum(a[i][k] * b[k][j] for k in range(3)) for j in range(3)) for i in range(3))


def _matrix(r: Rotation) -> tuple[tuple[float, ...], ...]:
    m = r.matrix
    return tuple(tuple(float(m[i][j]) for j in range(3)) for i in range(3))


def _inverse_3x3(m: tuple[tuple[float, ...], ...]) -> tuple[tuple[float, float, float], ...]:
    a, b, c = m[0]
    d, e, f = m[1]
    g, h, i = m[2]
    det = a * (e * i - f * h) - b * (d * i - f * g) + c * (d * h - e * g)
    return ((( e * i - f * h) / det, -(b * i - c * h) / det, ( b * f - c * e) / det),
            (-(d * i - f * g) / det, ( a * i - c * g) / det, -(a * f - c * d) / det),
            (( d * h - e * g) / det, -(a * h - b * g) / det, ( a * e - b * d) / det))


class SimMpu9255:
    """The simulated chip on its bus (answers at 0x68, and at 0x0C while the bypass is on).

    :param seed: seeds this device's errors.
    :param perfect: no errors at all (the oracle's IMU): no noise, bias, iron or interference.
    :param who_am_i: what WHO_AM_I answers (0x73 an MPU-9255; 0x71 an MPU-9250).
    :param start_heading_deg: the heading the truth starts from.
    :param mount: how the board is fitted on the rover (none: flat, arrow forward).
    """

    def __init__(self, seed: int = 0, *, perfect: bool = False, who_am_i: int = 0x73,
                 field: FieldModel | None = None, start_heading_deg: float = 0.0,
                 mount: Rotation = Rotation.NONE) -> None:
        rng = self._rng = random.Random(f"imu-{seed}")
        self.field = field if field is not None else FieldModel()
        self.mount = mount
        m = mount.matrix
        self._to_board = tuple(tuple(float(m[j][i]) for j in range(3)) for i in range(3))  # the transpose
        self.who_am_i = who_am_i
        self.present = True
        self.silent = False
        self.perfect = perfect

        def sign() -> float:
            return rng.choice((-1.0, 1.0))

        self.gyro_bias_dps = [0.0 if perfect else rng.uniform(1.0, 3.0) * sign() for _ in range(3)]
        self.gyro_scale = [1.0 if perfect else 1.0 + rng.uniform(-0.01, 0.01) for _ in range(3)]
        self.accel_bias_g = [0.0 if perfect else rng.uniform(-0.03, 0.03) for _ in range(3)]
        accel_rng = random.Random(f"imu-accel-{seed}")
        self.accel_scale = [1.0 if perfect else 1.0 + accel_rng.uniform(-0.03, 0.03) for _ in range(3)]
        self.hard_iron_ut = tuple(0.0 if perfect else rng.uniform(5.0, 30.0) * sign() for _ in range(3))
        if perfect:
            self.soft_iron = ((1.0, 0.0, 0.0), (0.0, 1.0, 0.0), (0.0, 0.0, 1.0))
        else:
            d = [1.0 + rng.uniform(-0.08, 0.08) for _ in range(3)]
            o = [rng.uniform(-0.04, 0.04) for _ in range(3)]
            self.soft_iron = ((d[0], o[0], o[1]), (o[0], d[1], o[2]), (o[1], o[2], d[2]))
        self.motor_field_ut: list[tuple[float, float, float]] = []
        for _ in range(2):
            mag = 0.0 if perfect else rng.uniform(2.0, 6.0)
            z = rng.uniform(-1.0, 1.0)
            phi = rng.uniform(0.0, 2.0 * math.pi)
            r = math.sqrt(1.0 - z * z)
            self.motor_field_ut.append((mag * r * math.cos(phi), mag * r * math.sin(phi), mag * z))
        self.asa_raw = tuple(rng.randint(150, 190) for _ in range(3))
        self.gyro_walk_dps_per_rt_s = 0.0 if perfect else 0.005
        self.gyro_noise_dps_per_rt_hz = 0.0 if perfect else 0.01
        self.accel_noise_g_per_rt_hz = 0.0 if perfect else 300e-6
        self.mag_noise_ut = 0.0 if perfect else 0.3
        self._noise = random.Random(f"imu-noise-{seed}")
        # truth
        self._t_s = 0.0
        self._heading_deg = start_heading_deg % 360.0
        self._speed_mps = 0.0
        self._next_sample_k: int | None = None  # the next sample's index at the current rate; None: off
        self._next_mag_k: int | None = None
        self.lock = threading.Lock()  # held by advance; a server of the bus on another thread holds it too
        self._sample_rate_hz = 0.0
        self._mag_rate_hz = 0.0
        self._reset_registers()
        self.samples_made = 0
        self.held_attitude: tuple[tuple[float, float, float], ...] | None = None
        """A body-to-NED rotation the chip is held in, for calibration tests (the rover held on its side, turned
        through every orientation): the accelerometer feels gravity and the magnetometer the field in it; the
        gyro sees no turn."""

    # ----- the calibration a user would have done -----------------------------------------------
    def calibration_params(self, told: Rotation = Rotation.NONE) -> dict[str, float]:
        """COMPASS_OFS (mGauss), COMPASS_DIA and COMPASS_ODI that undo this device's hard and soft iron in the axes
        of a companion told AHRS_ORIENTATION ``told``: field = M (raw + ofs) with M the inverse of the soft iron
        seen in those axes (R S R^T) and ofs the hard iron's negative (R h)."""
        r = _matrix(told)
        m = _inverse_3x3(_mat_mul(_mat_mul(r, self.soft_iron), _transpose(r)))
        hard = _mat_vec(r, self.hard_iron_ut)
        p = {f"COMPASS_OFS_{a}": -10.0 * h for a, h in zip("XYZ", hard, strict=True)}
        p.update({"COMPASS_DIA_X": m[0][0], "COMPASS_DIA_Y": m[1][1], "COMPASS_DIA_Z": m[2][2],
                  "COMPASS_ODI_X": m[0][1], "COMPASS_ODI_Y": m[0][2], "COMPASS_ODI_Z": m[1][2]})
        return p

    def motor_compensation_params(self, told: Rotation = Rotation.NONE) -> dict[str, float]:
        """COMPASS_MOT_TYPE 1, COMPASS_PMOT_EN 1 and the vectors (mGauss at full duty) that cancel this device's
        motor interference in the corrected field: the soft iron's inverse turns each motor's raw field, in the
        axes of a companion told ``told``."""
        r = _matrix(told)
        m = _inverse_3x3(self.soft_iron)
        left, right = (_mat_vec(r, _mat_vec(m, f)) for f in self.motor_field_ut)
        p = {"COMPASS_MOT_TYPE": 1.0, "COMPASS_PMOT_EN": 1.0}
        for a, lv, rv in zip("XYZ", left, right, strict=True):
            p[f"COMPASS_MOT_{a}"] = -10.0 * (lv + rv)
            p[f"COMPASS_PMOT1_{a}"] = -10.0 * lv
            p[f"COMPASS_PMOT2_{a}"] = -10.0 * rv
        return p

    def accel_calibration_params(self, told: Rotation = Rotation.NONE) -> dict[str, float]:
        """INS_ACCOFFS_X/Y/Z (m/s^2) and INS_ACCSCAL_X/Y/Z that undo this device's accelerometer errors in the
        axes of a companion told ``told``, as ArduPilot applies them: ``corrected = (raw - offset) * scale``.
        Exact for a board at right angles (its scales land on the rover's axes); at 45 degrees the per-axis
        scale is the diagonal of the turned scale matrix (the companion's model has no cross terms)."""
        r = _matrix(told)
        bias = _mat_vec(r, self.accel_bias_g)
        k = tuple(tuple(self.accel_scale[i] if i == j else 0.0 for j in range(3)) for i in range(3))
        scale = _mat_mul(_mat_mul(r, k), _transpose(r))
        p = {f"INS_ACCOFFS_{a}": b * G_MPS2 for a, b in zip("XYZ", bias, strict=True)}
        p.update({f"INS_ACCSCAL_{a}": 1.0 / scale[i][i] for i, a in enumerate("XYZ")})
        return p

    # ----- registers --------------------------------------------------------------------------------
    def _reset_registers(self) -> None:
        self.regs = bytearray(128)
        self.regs[0x6B] = 0x01  # PWR_MGMT_1's reset value on the MPU-9250
        self.regs[0x75] = self.who_am_i
        self.fifo = bytearray()
        self._fifo_oflow = False
        self.ak = bytearray(0x13)
        self.ak[0x00] = 0x48
        self.ak[0x01] = 0x9A
        self._ak_pending_read = False

    @property
    def rate_hz(self) -> float:
        dlpf = self.regs[0x1A] & 0x07
        fchoice_b = self.regs[0x1B] & 0x03
        base = 1000.0 if (1 <= dlpf <= 6 and fchoice_b == 0) else 8000.0
        return base / (1 + self.regs[0x19])

    @property
    def _fifo_on(self) -> bool:
        return bool(self.regs[0x6A] & 0x40) and bool(self.regs[0x23] & 0x78)

    @property
    def _bypass(self) -> bool:
        return bool(self.regs[0x37] & 0x02) and not self.regs[0x6A] & 0x20

    def _check(self, addr: int) -> None:
        if not self.present or self.silent or not (addr == MPU_ADDRESS or (addr == AK_ADDRESS and self._bypass)):
            raise OSError(errno.EREMOTEIO, "Remote I/O error")

    def read_byte_data(self, i2c_addr: int, register: int) -> int:
        return self.read_i2c_block_data(i2c_addr, register, 1)[0]

    def write_byte_data(self, i2c_addr: int, register: int, value: int) -> None:
        self._check(i2c_addr)
        value &= 0xFF
        if i2c_addr == AK_ADDRESS:
            if register == 0x0B and value & 0x01:  # CNTL2 SRST
                self.ak[0x0A] = 0
                self.ak[0x02] = 0
            elif register == 0x0A:
                self.ak[0x0A] = value
            return
        if not 0 <= register < 128:
            return
        if register == 0x6B and value & 0x80:  # H_RESET
            self._reset_registers()
            return
        if register == 0x6A and value & 0x04:  # FIFO_RST (self-clearing)
            self.fifo.clear()
            self._fifo_oflow = False
            value &= ~0x04
        if register in (0x75, 0x3A, 0x72, 0x73):  # read-only
            return
        self.regs[register] = value

    def read_i2c_block_data(self, i2c_addr: int, register: int, length: int) -> list[int]:
        self._check(i2c_addr)
        if i2c_addr == AK_ADDRESS:
            return [self._ak_read(register + i) for i in range(length)]
        if register == 0x74:  # FIFO_R_W: a burst reads on from the FIFO, without incrementing
            out = list(self.fifo[:length])
            del self.fifo[:length]
            return out + [0] * (length - len(out))
        return [self._mpu_read(register + i) for i in range(length)]

    def _mpu_read(self, register: int) -> int:
        if register == 0x3A:
            status = 0x10 if self._fifo_oflow else 0x00
            self._fifo_oflow = False
            return status | 0x01
        if register == 0x72:
            return (len(self.fifo) >> 8) & 0x1F
        if register == 0x73:
            return len(self.fifo) & 0xFF
        return self.regs[register] if register < 128 else 0

    def _ak_read(self, register: int) -> int:
        if 0x10 <= register <= 0x12:
            return self.asa_raw[register - 0x10] if (self.ak[0x0A] & 0x0F) == 0x0F else 0
        if register >= len(self.ak):
            return 0
        value = self.ak[register]
        if register == 0x09:  # reading ST2 ends the read: DRDY and DOR clear
            self.ak[0x02] = 0
        return value

    # ----- the truth ---------------------------------------------------------------------------------
    def advance(self, t_s: float, heading_deg: float, speed_mps: float, duty: tuple[float, float]) -> None:
        """The truth at ``t_s`` (the end of a physics step): samples fall due at the chip's rates in between,
        the heading moving at a constant rate over the step, level ground."""
        with self.lock:
            self._advance(t_s, heading_deg, speed_mps, duty)

    def _advance(self, t_s: float, heading_deg: float, speed_mps: float, duty: tuple[float, float]) -> None:
        dt = t_s - self._t_s
        if dt <= 0.0:
            return
        h0 = self._heading_deg
        rate_dps = (((heading_deg - h0) + 180.0) % 360.0 - 180.0) / dt
        accel_fwd_mps2 = (speed_mps - self._speed_mps) / dt
        rate = self.rate_hz
        if self._fifo_on and rate > 0.0:
            if self._next_sample_k is None or self._sample_rate_hz != rate:
                self._next_sample_k = math.floor(self._t_s * rate + 1e-9) + 1
                self._sample_rate_hz = rate
            while self._next_sample_k / rate <= t_s + 1e-9:
                ts = self._next_sample_k / rate
                self._next_sample_k += 1
                if ts <= self._t_s:
                    continue
                frac = (ts - self._t_s) / dt
                self._sample(rate, rate_dps, accel_fwd_mps2, self._speed_mps + frac * (speed_mps - self._speed_mps))
        else:
            self._next_sample_k = None
        mode = self.ak[0x0A] & 0x0F
        mag_rate = {0x02: 8.0, 0x06: 100.0}.get(mode)
        if mag_rate is not None:
            if self._next_mag_k is None or self._mag_rate_hz != mag_rate:
                self._next_mag_k = math.floor(self._t_s * mag_rate + 1e-9) + 1
                self._mag_rate_hz = mag_rate
            while self._next_mag_k / mag_rate <= t_s + 1e-9:
                tm = self._next_mag_k / mag_rate
                self._next_mag_k += 1
                if tm <= self._t_s:
                    continue
                frac = (tm - self._t_s) / dt
                self._measure_field(h0 + frac * rate_dps * dt, duty)
        else:
            self._next_mag_k = None
        self._t_s = t_s
        self._heading_deg = heading_deg % 360.0
        self._speed_mps = speed_mps

    def _sample(self, rate_hz: float, rate_dps: float, accel_fwd_mps2: float, speed_mps: float) -> None:
        n = self._noise
        for i in range(3):  # the bias walks
            self.gyro_bias_dps[i] += self.gyro_walk_dps_per_rt_s * math.sqrt(1.0 / rate_hz) * n.gauss(0.0, 1.0)
        gyro_sigma = self.gyro_noise_dps_per_rt_hz * math.sqrt(rate_hz / 2.0)
        accel_sigma = self.accel_noise_g_per_rt_hz * math.sqrt(rate_hz / 2.0)
        body_gyro = (0.0, 0.0, rate_dps)  # forward-right-down: a clockwise turn is +z
        centripetal_g = speed_mps * math.radians(rate_dps) / G_MPS2
        body_accel = (accel_fwd_mps2 / G_MPS2, centripetal_g, -1.0)  # specific force; level ground
        if self.held_attitude is not None:  # held still: gravity's reaction, up, in the body frame (R^T up)
            r = self.held_attitude
            body_accel = (-r[2][0], -r[2][1], -r[2][2])
        if self.mount is not Rotation.NONE:  # the rover's axes to the board's, which the errors belong to
            body_gyro = _mat_vec(self._to_board, body_gyro)
            body_accel = _mat_vec(self._to_board, body_accel)
        gyro = [body_gyro[i] * self.gyro_scale[i] + self.gyro_bias_dps[i] + gyro_sigma * n.gauss(0.0, 1.0)
                for i in range(3)]
        accel = [body_accel[i] * self.accel_scale[i] + self.accel_bias_g[i] + accel_sigma * n.gauss(0.0, 1.0)
                 for i in range(3)]
        # body (forward, right, down) -> the chip's axes (x, -y, -z)
        gyro_chip = (gyro[0], -gyro[1], -gyro[2])
        accel_chip = (accel[0], -accel[1], -accel[2])
        gyro_lsb = 32768.0 / (250 << ((self.regs[0x1B] >> 3) & 0x03))
        accel_lsb = 32768.0 / (2 << ((self.regs[0x1C] >> 3) & 0x03))
        raw = bytearray()
        for v in accel_chip:
            raw += bytes(_i16_bytes_be(v * accel_lsb))
        for v in gyro_chip:
            raw += bytes(_i16_bytes_be(v * gyro_lsb))
        self.regs[0x3B:0x41] = raw[:6]
        self.regs[0x43:0x49] = raw[6:]
        self.samples_made += 1
        if len(self.fifo) + 12 > FIFO_BYTES:
            self._fifo_oflow = True
            if self.regs[0x1A] & 0x40:  # FIFO_MODE 1: no more writes once full
                return
            del self.fifo[:12]
        self.fifo += raw

    def _measure_field(self, heading_deg: float, duty: tuple[float, float]) -> None:
        north, east, down = self.field.ned_ut()
        psi = math.radians(heading_deg)
        true_body = (north * math.cos(psi) + east * math.sin(psi), -north * math.sin(psi) + east * math.cos(psi),
                     down)
        if self.held_attitude is not None:
            r = self.held_attitude  # body = R^T ned
            true_body = tuple(r[0][i] * north + r[1][i] * east + r[2][i] * down for i in range(3))
        if self.mount is not Rotation.NONE:
            true_body = _mat_vec(self._to_board, true_body)
        measured = list(_mat_vec(self.soft_iron, true_body))
        for i in range(3):
            measured[i] += self.hard_iron_ut[i] + duty[0] * self.motor_field_ut[0][i] + \
                duty[1] * self.motor_field_ut[1][i] + self.mag_noise_ut * self._noise.gauss(0.0, 1.0)
        # body (forward, right, down) -> MPU axes (x, -y, -z) -> AK8963 axes (MPU y, MPU x, -MPU z)
        mpu = (measured[0], -measured[1], -measured[2])
        ak_axes = (mpu[1], mpu[0], -mpu[2])
        sixteen = bool(self.ak[0x0A] & 0x10)
        lsb_ut = 0.15 if sixteen else 0.6
        limit = 32760 if sixteen else 8190
        overflow = sum(abs(v) for v in ak_axes) >= 4912.0
        st2 = (0x10 if sixteen else 0x00) | (0x08 if overflow else 0x00)
        for i, v in enumerate(ak_axes):
            asa = (self.asa_raw[i] - 128) / 256.0 + 1.0
            n = max(-limit, min(limit, int(round(v / (lsb_ut * asa))))) & 0xFFFF
            self.ak[0x03 + 2 * i] = n & 0xFF
            self.ak[0x04 + 2 * i] = n >> 8
        self.ak[0x09] = st2
        self.ak[0x02] = 0x01 | (0x02 if self.ak[0x02] & 0x01 else 0x00)  # DRDY; DOR if the last was not read
