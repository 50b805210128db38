"""Motor interference on the IMU's compass: ArduPilot's COMPASS_MOT and per-motor COMPASS_PMOT, and their fit.

Owns the compensation of the field the motors' currents add to the compass reading, and the maths of the
calibration that measures it ("compassmot"). A DC motor's current, and so its wires' field at the compass,
goes with its duty and reverses with it; the compensation is added to the compass field after the hard and
soft iron correction, as ArduPilot adds it (AP_Compass_Backend::correct_field: the compensation is measured
on the corrected field), in the body frame (forward, right, down), in milligauss at full duty:

* ``COMPASS_MOT_TYPE`` 1 (throttle, ArduPilot's type 1): ``offset = COMPASS_MOT_X/Y/Z * throttle``, the
  throttle being the mean of the two motors' duties (-1..1). Right for straight driving (both motors alike);
  blind to a pivot (one forward, one back: a throttle of 0 while both currents flow).
* ``COMPASS_PMOT_EN`` 1 (per motor, ArduPilot's Compass_PerMotor): ``offset = COMPASS_PMOT1 * left +
  COMPASS_PMOT2 * right``, used instead of the throttle type when enabled, as ArduPilot does. Unlike
  ArduPilot's (an output of 0-1 raised to COMPASS_PMOT_EXP and scaled by the battery's voltage, for propellers
  that never reverse), the duty here is signed and linear: a skid-steer rover's motors reverse in every pivot.

The fit (``CompassMotFit.from_samples``): corrected field readings taken while the motors run through known
duties with the rover standing still (wheels off the ground), least squares of ``field = base + left * a +
right * b``; the compensation is ``-a`` and ``-b`` per motor and ``-(a + b)`` for the throttle type. The
interference, as ArduPilot's COMPASSMOT_STATUS reports it, is the field both motors add at full duty as a
share of the earth's field there (ArduPilot: under 30 % acceptable, under 10 % good).
"""

from __future__ import annotations

import enum
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np

__all__ = ["CompassMotFit", "MotCompType", "MotorCompensation"]

Vector = tuple[float, float, float]
ZERO: Vector = (0.0, 0.0, 0.0)
MIN_SAMPLES = 20
MIN_DUTY_SPAN = 0.3  # each motor's duties must spread this much for its vector to be measured


class MotCompType(enum.IntEnum):
    """COMPASS_MOT_TYPE, ArduPilot's values (2, current, is not offered: the base's currents are not a motor's
    signed current)."""

    DISABLED = 0
    THROTTLE = 1


@dataclass(frozen=True, slots=True)
class MotorCompensation:
    """The compensation in effect (uT at full duty; the parameters are milligauss)."""

    kind: MotCompType = MotCompType.DISABLED
    throttle_ut: Vector = ZERO
    per_motor: bool = False
    left_ut: Vector = ZERO
    right_ut: Vector = ZERO

    @classmethod
    def from_params(cls, params: Mapping[str, float]) -> MotorCompensation:
        kind_value = int(params.get("COMPASS_MOT_TYPE", 0.0))
        kind = MotCompType(kind_value) if kind_value in MotCompType._value2member_map_ else MotCompType.DISABLED

        def vec(x: float, y: float, z: float) -> Vector:
            return (x / 10.0, y / 10.0, z / 10.0)

        p = params
        return cls(kind,
                   vec(p.get("COMPASS_MOT_X", 0.0), p.get("COMPASS_MOT_Y", 0.0), p.get("COMPASS_MOT_Z", 0.0)),
                   p.get("COMPASS_PMOT_EN", 0.0) >= 0.5,
                   vec(p.get("COMPASS_PMOT1_X", 0.0), p.get("COMPASS_PMOT1_Y", 0.0), p.get("COMPASS_PMOT1_Z", 0.0)),
                   vec(p.get("COMPASS_PMOT2_X", 0.0), p.get("COMPASS_PMOT2_Y", 0.0), p.get("COMPASS_PMOT2_Z", 0.0)))

    @property
    def active(self) -> bool:
        return self.per_motor or self.kind is MotCompType.THROTTLE

    def offset_ut(self, left: float, right: float) -> Vector:
        """What to add to the corrected field with the motors at these duties (-1..1)."""
        if self.per_motor:
            a, b = self.left_ut, self.right_ut
            return (a[0] * left + b[0] * right, a[1] * left + b[1] * right, a[2] * left + b[2] * right)
        if self.kind is MotCompType.THROTTLE:
            thr = 0.5 * (left + right)
            t = self.throttle_ut
            return (t[0] * thr, t[1] * thr, t[2] * thr)
        return ZERO


@dataclass(frozen=True, slots=True)
class CompassMotFit:
    left_ut: Vector
    right_ut: Vector
    base_ut: Vector
    residual_rms_ut: float
    samples: int

    @classmethod
    def from_samples(cls, duties: Sequence[tuple[float, float]],
                     fields_ut: Sequence[Sequence[float]]) -> CompassMotFit | None:
        """The per-motor compensation from (left, right) duties and the corrected field at each; None when too
        few samples, or a motor's duties do not spread (it was not run), or the numbers are not finite."""
        if len(duties) != len(fields_ut) or len(duties) < MIN_SAMPLES:
            return None
        d = np.array(duties, dtype=float)
        f = np.array(fields_ut, dtype=float)
        if d.shape[1] != 2 or f.shape[1] != 3 or not (np.all(np.isfinite(d)) and np.all(np.isfinite(f))):
            return None
        if float(np.ptp(d[:, 0])) < MIN_DUTY_SPAN or float(np.ptp(d[:, 1])) < MIN_DUTY_SPAN:
            return None
        design = np.column_stack([np.ones(len(d)), d[:, 0], d[:, 1]])
        if np.linalg.matrix_rank(design) < 3:
            return None  # the two motors always together: their fields cannot be told apart
        sol, *_ = np.linalg.lstsq(design, f, rcond=None)
        residual = f - design @ sol
        rms = float(np.sqrt(np.mean(np.sum(residual * residual, axis=1))))
        base, a, b = sol[0], sol[1], sol[2]
        as_vec = lambda v: (float(v[0]), float(v[1]), float(v[2]))  # noqa: E731
        return cls(as_vec(-a), as_vec(-b), as_vec(base), rms, len(d))

    @property
    def throttle_ut(self) -> Vector:
        """COMPASS_MOT's vector: both motors at the same duty."""
        return tuple(self.left_ut[i] + self.right_ut[i] for i in range(3))  # type: ignore[return-value]

    def interference_pct(self) -> float:
        """Both motors' field at full duty as a share of the field measured with them off (ArduPilot's figure)."""
        base = math.sqrt(sum(v * v for v in self.base_ut))
        thr = math.sqrt(sum(v * v for v in self.throttle_ut))
        return 100.0 * thr / base if base > 0.0 else math.inf

    def params(self) -> dict[str, float]:
        """COMPASS_MOT_TYPE 1 and COMPASS_MOT (the throttle type, for ArduPilot's tools), and the per-motor
        vectors, enabled (milligauss at full duty)."""
        out: dict[str, float] = {"COMPASS_MOT_TYPE": float(MotCompType.THROTTLE), "COMPASS_PMOT_EN": 1.0}
        for prefix, v in (("COMPASS_MOT", self.throttle_ut), ("COMPASS_PMOT1", self.left_ut),
                          ("COMPASS_PMOT2", self.right_ut)):
            for axis, value in zip("XYZ", v, strict=True):
                out[f"{prefix}_{axis}"] = round(10.0 * value, 3)
        return out
