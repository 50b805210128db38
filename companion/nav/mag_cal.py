"""Compass calibration: hard and soft iron from readings taken while the rover is turned through all orientations.

Owns the fit that ArduPilot's onboard calibration (QGroundControl's "Compass" calibration:
MAV_CMD_DO_START_MAG_CAL, MAG_CAL_PROGRESS, MAG_CAL_REPORT) does, in numpy: the raw readings of a compass with
hard iron (an offset) and soft iron (a symmetric distortion) lie on an ellipsoid; a least-squares fit of the
general quadric ``x^T A x + 2 b^T x = 1`` gives its centre and shape, and from them the ArduPilot parameters
COMPASS_OFS_X/Y/Z (the centre's negative, milligauss) and the soft-iron matrix COMPASS_DIA/ODI (the symmetric
square root of the shape, scaled so the corrected field has the expected strength), applied as
``M (raw + ofs)`` (``companion.io.mpu9255.MagCalibration``). The fitness is the RMS of the corrected field's
strength about the expected one, in milligauss, as MAG_CAL_REPORT's ``fitness`` (ArduPilot accepts up to
16 by default).

Sans-IO: ``add(field_ut)`` takes readings (the driver's, ASA-adjusted, body frame, before any calibration),
keeping those whose direction from the current centre is new (``sections``, the share of 42 directions
covered, is the progress); ``fit()`` returns a ``MagFit`` or None when there are too few or they do not span
an ellipsoid. Not built yet: the MAVLink side (the commands, MAG_CAL_PROGRESS / MAG_CAL_REPORT, accept and
cancel) that would run this from QGroundControl.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

__all__ = ["MagCalibrator", "MagFit"]

MIN_SAMPLES = 50
FITNESS_LIMIT_MGAUSS = 16.0  # ArduPilot's COMPASS_CAL_FIT default


def _directions(n: int = 42) -> np.ndarray:
    """``n`` directions spread evenly over the sphere (a Fibonacci lattice)."""
    k = np.arange(n) + 0.5
    z = 1.0 - 2.0 * k / n
    r = np.sqrt(1.0 - z * z)
    phi = math.pi * (3.0 - math.sqrt(5.0)) * k
    return np.stack([r * np.cos(phi), r * np.sin(phi), z], axis=1)


_SECTIONS = _directions()


@dataclass(frozen=True, slots=True)
class MagFit:
    offsets_ut: tuple[float, float, float]
    matrix: tuple[tuple[float, float, float], ...]
    fitness_mgauss: float
    samples: int

    @property
    def ok(self) -> bool:
        return self.fitness_mgauss <= FITNESS_LIMIT_MGAUSS

    def params(self) -> dict[str, float]:
        """The ArduPilot parameters (COMPASS_OFS in milligauss), as MAG_CAL_REPORT carries them."""
        m = self.matrix
        return {"COMPASS_OFS_X": 10.0 * self.offsets_ut[0], "COMPASS_OFS_Y": 10.0 * self.offsets_ut[1],
                "COMPASS_OFS_Z": 10.0 * self.offsets_ut[2], "COMPASS_DIA_X": m[0][0], "COMPASS_DIA_Y": m[1][1],
                "COMPASS_DIA_Z": m[2][2], "COMPASS_ODI_X": m[0][1], "COMPASS_ODI_Y": m[0][2],
                "COMPASS_ODI_Z": m[1][2]}


class MagCalibrator:
    """:param expected_field_ut: the earth's field strength at the site (the corrected radius); None: the fit's
        own mean radius.
    :param min_spacing_deg: a reading closer than this in direction to a kept one is not kept."""

    def __init__(self, expected_field_ut: float | None = None, min_spacing_deg: float = 6.0) -> None:
        self.expected_field_ut = expected_field_ut
        self._cos_spacing = math.cos(math.radians(min_spacing_deg))
        self.samples: list[tuple[float, float, float]] = []
        self._covered = np.zeros(len(_SECTIONS), dtype=bool)

    @property
    def completion(self) -> float:
        """The share of the 42 directions (from the mean of the readings) that have a reading, 0-1."""
        return float(self._covered.mean())

    def add(self, field_ut: tuple[float, float, float]) -> bool:
        """Offer a reading; returns whether it was kept."""
        v = np.array(field_ut, dtype=float)
        if not np.all(np.isfinite(v)) or float(np.linalg.norm(v)) > 5000.0:
            return False
        if self.samples:
            kept = np.array(self.samples)
            centre = kept.mean(axis=0) if len(kept) >= 10 else np.zeros(3)
            d = kept - centre
            u = v - centre
            nu = float(np.linalg.norm(u))
            if nu == 0.0:
                return False
            cos = (d @ u) / (np.linalg.norm(d, axis=1) * nu + 1e-12)
            if float(cos.max()) > self._cos_spacing:
                return False
            self._covered[int(np.argmax(_SECTIONS @ (u / nu)))] = True
        self.samples.append((float(v[0]), float(v[1]), float(v[2])))
        return True

    def fit(self) -> MagFit | None:
        if len(self.samples) < MIN_SAMPLES:
            return None
        p = np.array(self.samples)
        x, y, z = p[:, 0], p[:, 1], p[:, 2]
        # x^T A x + 2 b^T x = 1, A symmetric: 9 unknowns (a b c d e f g h i)
        design = np.stack([x * x, y * y, z * z, 2 * x * y, 2 * x * z, 2 * y * z, 2 * x, 2 * y, 2 * z], axis=1)
        sol, *_ = np.linalg.lstsq(design, np.ones(len(p)), rcond=None)
        a = np.array([[sol[0], sol[3], sol[4]], [sol[3], sol[1], sol[5]], [sol[4], sol[5], sol[2]]])
        b = sol[6:9]
        try:
            centre = -np.linalg.solve(a, b)
        except np.linalg.LinAlgError:
            return None
        k = 1.0 + float(centre @ a @ centre)  # (x - c)^T A (x - c) = k
        shape = a / k
        w, vecs = np.linalg.eigh(shape)
        if not np.all(w > 0.0) or not math.isfinite(k):
            return None  # not an ellipsoid: the readings do not span the orientations
        root = vecs @ np.diag(np.sqrt(w)) @ vecs.T  # |root (x - c)| = 1 on the ellipsoid
        corrected_unit = (p - centre) @ root.T
        radius = self.expected_field_ut
        if radius is None:
            radius = float(np.mean(np.linalg.norm((p - centre), axis=1)))
        m = radius * root
        strength = np.linalg.norm(corrected_unit, axis=1) * radius
        fitness = 10.0 * float(np.sqrt(np.mean((strength - radius) ** 2)))
        offsets = -centre
        return MagFit((float(offsets[0]), float(offsets[1]), float(offsets[2])),
                      tuple(tuple(float(v) for v in row) for row in m), round(fitness, 3), len(p))
