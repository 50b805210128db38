"""The IMU board's mounting on the rover: ArduPilot's AHRS_ORIENTATION (AP_Math/rotations.h's ``enum Rotation``).

Owns the rotations and their numbers. A breakout is often fitted turned (its X arrow to the right: ``YAW_90``)
or upside down (``ROLL_180``); AHRS_ORIENTATION says how, and every sample of the board (gyro, accelerometer and
the AK8963 on the same board) is turned into the rover's axes (forward, right, down) by ``Rotation.matrix``
before anything else uses it: the calibrations, the AHRS.

Convention, as ArduPilot's (``Vector3::rotate``, checked by AP_Math/tests/test_rotations.cpp against
``Matrix3::from_euler``): a rotation named ROLL_r_PITCH_p_YAW_y is the matrix ``Rz(y) Ry(p) Rx(r)`` of those
Euler angles, and ``vehicle = R board``. ``YAW_90`` therefore maps the board's X axis onto the rover's Y
(right): the board's arrow points to the rover's right. The numbers are ArduPilot's (and MAVLink's
MAV_SENSOR_ORIENTATION up to 37), so QGroundControl's "Autopilot Orientation" list sets them. ArduPilot's custom
rotations (100-102, CUST_ROT_*) are not offered.
"""

from __future__ import annotations

import enum
import math

import numpy as np

__all__ = ["ORIENTATION_VALUES", "Rotation", "rotate"]


class Rotation(enum.IntEnum):
    """ArduPilot's ``enum Rotation`` (AP_Math/rotations.h), 0-43; the value is AHRS_ORIENTATION's."""

    NONE = 0
    YAW_45 = 1
    YAW_90 = 2
    YAW_135 = 3
    YAW_180 = 4
    YAW_225 = 5
    YAW_270 = 6
    YAW_315 = 7
    ROLL_180 = 8
    ROLL_180_YAW_45 = 9
    ROLL_180_YAW_90 = 10
    ROLL_180_YAW_135 = 11
    PITCH_180 = 12
    ROLL_180_YAW_225 = 13
    ROLL_180_YAW_270 = 14
    ROLL_180_YAW_315 = 15
    ROLL_90 = 16
    ROLL_90_YAW_45 = 17
    ROLL_90_YAW_90 = 18
    ROLL_90_YAW_135 = 19
    ROLL_270 = 20
    ROLL_270_YAW_45 = 21
    ROLL_270_YAW_90 = 22
    ROLL_270_YAW_135 = 23
    PITCH_90 = 24
    PITCH_270 = 25
    PITCH_180_YAW_90 = 26
    PITCH_180_YAW_270 = 27
    ROLL_90_PITCH_90 = 28
    ROLL_180_PITCH_90 = 29
    ROLL_270_PITCH_90 = 30
    ROLL_90_PITCH_180 = 31
    ROLL_270_PITCH_180 = 32
    ROLL_90_PITCH_270 = 33
    ROLL_180_PITCH_270 = 34
    ROLL_270_PITCH_270 = 35
    ROLL_90_PITCH_180_YAW_90 = 36
    ROLL_90_YAW_270 = 37
    ROLL_90_PITCH_68_YAW_293 = 38
    PITCH_315 = 39
    ROLL_90_PITCH_315 = 40
    PITCH_7 = 41
    ROLL_45 = 42
    ROLL_315 = 43

    @property
    def euler_deg(self) -> tuple[float, float, float]:
        """(roll, pitch, yaw) in degrees, as test_rotations.cpp pairs them (38 is 90, 68.8, 293.3)."""
        return _EULER_DEG[self]

    @property
    def label(self) -> str:
        """ArduPilot's parameter label (``Roll180Yaw90``), also the simulators' ``--imu-mount`` name lowercased."""
        if self is Rotation.ROLL_90_PITCH_68_YAW_293:
            return "Yaw293Pitch68Roll180"  # ArduPilot's label for 38, odd as it is
        return "".join(part.capitalize() if not part.isdigit() else part for part in self.name.split("_"))

    @property
    def matrix(self) -> np.ndarray:
        """Board axes to the rover's: ``vehicle = matrix @ board`` (3 x 3, exact zeros and ones at right angles)."""
        return _MATRICES[self]

    @classmethod
    def from_label(cls, text: str) -> Rotation:
        """``yaw90``, ``Roll180Yaw90``, ``ROLL_180``, ``none`` or the number; ValueError naming the choices."""
        key = text.strip().replace("_", "").lower()
        for r in cls:
            if key in (r.label.lower(), r.name.replace("_", "").lower(), str(int(r))):
                return r
        raise ValueError(f"unknown board orientation {text!r}: one of "
                         f"{', '.join(r.label.lower() for r in cls)} (ArduPilot's AHRS_ORIENTATION 0-43)")


def _euler_of(r: Rotation) -> tuple[float, float, float]:
    if r is Rotation.ROLL_90_PITCH_68_YAW_293:
        return 90.0, 68.8, 293.3
    roll = pitch = yaw = 0.0
    parts = r.name.split("_")
    for axis, value in zip(parts[0::2], parts[1::2], strict=False):
        if axis == "ROLL":
            roll = float(value)
        elif axis == "PITCH":
            pitch = float(value)
        elif axis == "YAW":
            yaw = float(value)
    return roll, pitch, yaw


def _from_euler(roll_deg: float, pitch_deg: float, yaw_deg: float) -> np.ndarray:
    """ArduPilot's ``Matrix3::from_euler``: Rz(yaw) Ry(pitch) Rx(roll)."""
    cr, sr = math.cos(math.radians(roll_deg)), math.sin(math.radians(roll_deg))
    cp, sp = math.cos(math.radians(pitch_deg)), math.sin(math.radians(pitch_deg))
    cy, sy = math.cos(math.radians(yaw_deg)), math.sin(math.radians(yaw_deg))
    m = np.array([[cp * cy, sr * sp * cy - cr * sy, cr * sp * cy + sr * sy],
                  [cp * sy, sr * sp * sy + cr * cy, cr * sp * sy - sr * cy],
                  [-sp, sr * cp, cr * cp]])
    m[np.abs(m) < 1e-12] = 0.0  # cos(90 deg) is 6e-17: exact zeros keep a turned board's axes exact
    m[np.abs(np.abs(m) - 1.0) < 1e-12] = np.sign(m[np.abs(np.abs(m) - 1.0) < 1e-12])
    m.setflags(write=False)
    return m


_EULER_DEG = {r: _euler_of(r) for r in Rotation}
_MATRICES = {r: _from_euler(*_EULER_DEG[r]) for r in Rotation}

#: AHRS_ORIENTATION's values for the parameter table (ArduPilot's @Values, 0-43).
ORIENTATION_VALUES = ",".join(f"{int(r)}:{r.label}" for r in Rotation)


def rotate(r: Rotation, v: tuple[float, float, float]) -> tuple[float, float, float]:
    """One board vector in the rover's axes (plain floats: the driver's samples are tuples)."""
    if r is Rotation.NONE:
        return v
    m = _MATRICES[r]
    return (float(m[0, 0] * v[0] + m[0, 1] * v[1] + m[0, 2] * v[2]),
            float(m[1, 0] * v[0] + m[1, 1] * v[1] + m[1, 2] * v[2]),
            float(m[2, 0] * v[0] + m[2, 1] * v[1] + m[2, 2] * v[2]))
