"""Automatic declination: COMPASS_DEC from the rover's position by the World Magnetic Model, as ArduPilot's
COMPASS_AUTODEC.

Owns the model and the decision, sans-IO. The model is NOAA/BGS's WMM2025 (valid 2025.0-2030.0), evaluated by
``pygeomag`` (a pure-Python port of NOAA's WMM code, its WMM_2025.COF), cached once loaded. ``AutoDeclination``
is fed every good fix and says when COMPASS_DEC is to be set, and why (``DeclinationReason``): at the first good
fix (ArduPilot's ``Compass::try_set_initial_location``: once per boot, by ``set``, not saved), and again when the
rover is more than ``RECOMPUTE_KM`` from where it was last set. ArduPilot's COMPASS_DEC itself stays as first set
until a reboot; its EKF3 follows the position with its own table declination at 1 Hz
(``NavEKF3_core::checkUpdateEarthField``): the distance rule here is ours, in between.

The date is the companion's calendar clock as a decimal year, held inside the model's validity (a Pi without
network or RTC may start in the past): the field moves about 0.1 degree a year, so a clock a year out costs that
much, and is said in ``DeclinationSet.date_clamped``.
"""

from __future__ import annotations

import enum
import math
from dataclasses import dataclass
from datetime import UTC, datetime
from functools import cache

__all__ = ["MODEL_NAME", "RECOMPUTE_KM", "AutoDeclination", "DeclinationReason", "DeclinationSet", "FieldAt",
           "decimal_year", "field_at"]

MODEL_NAME = "WMM2025"
MODEL_FIRST_YEAR = 2025.0
MODEL_LAST_YEAR = 2030.0 - 1e-6  # the model's life span ends at 2030.0
RECOMPUTE_KM = 10.0  # declination changes by well under 0.5 degree over 10 km outside the polar regions
EARTH_RADIUS_KM = 6371.0


class DeclinationReason(enum.Enum):
    FIRST_FIX = "first_fix"  # the first good fix since start (or since COMPASS_AUTODEC was turned on)
    MOVED = "moved"  # more than RECOMPUTE_KM from where it was last set


@dataclass(frozen=True, slots=True)
class FieldAt:
    """The model's field at a place and date: declination and inclination in degrees, strength in uT."""

    declination_deg: float
    inclination_deg: float
    total_ut: float
    year: float


@dataclass(frozen=True, slots=True)
class DeclinationSet:
    """COMPASS_DEC is to become ``declination_deg`` (east positive) for ``reason``."""

    declination_deg: float
    reason: DeclinationReason
    lat_deg: float
    lon_deg: float
    moved_km: float | None
    date_clamped: bool

    def text(self) -> str:
        """A STATUSTEXT within 50 characters: 'Declination 10.2E from GPS (WMM2025)'."""
        side = "E" if self.declination_deg >= 0.0 else "W"
        where = "from GPS" if self.reason is DeclinationReason.FIRST_FIX else f"moved {self.moved_km:.0f} km"
        return f"Declination {abs(self.declination_deg):.1f}{side} {where} ({MODEL_NAME})"


def decimal_year(epoch_s: float) -> float:
    """Seconds since 1970 (UTC) as a decimal year (2026.5 is about 2 July 2026)."""
    t = datetime.fromtimestamp(epoch_s, UTC)
    start = datetime(t.year, 1, 1, tzinfo=UTC)
    end = datetime(t.year + 1, 1, 1, tzinfo=UTC)
    return t.year + (t - start).total_seconds() / (end - start).total_seconds()


@cache
def _model():  # noqa: ANN202 - pygeomag.GeoMag, imported on first use
    from pygeomag import GeoMag

    return GeoMag(coefficients_file="wmm/WMM_2025.COF")


def field_at(lat_deg: float, lon_deg: float, alt_m: float, year: float) -> FieldAt:
    """WMM2025 at a WGS84 place (height above the ellipsoid, metres) and a decimal year inside 2025.0-2030.0.
    ValueError outside the model's years."""
    if not MODEL_FIRST_YEAR <= year <= MODEL_LAST_YEAR:
        raise ValueError(f"{MODEL_NAME} covers {MODEL_FIRST_YEAR:.1f}-2030.0, not {year:.2f}")
    r = _model().calculate(lat_deg, lon_deg, alt_m / 1000.0, year)
    return FieldAt(float(r.d), float(r.i), float(r.f) / 1000.0, year)


def _distance_km(a: tuple[float, float], b: tuple[float, float]) -> float:
    la1, lo1, la2, lo2 = map(math.radians, (*a, *b))
    h = math.sin((la2 - la1) / 2.0) ** 2 + math.cos(la1) * math.cos(la2) * math.sin((lo2 - lo1) / 2.0) ** 2
    return 2.0 * EARTH_RADIUS_KM * math.asin(min(1.0, math.sqrt(h)))


class AutoDeclination:
    """Feed ``on_fix`` with every good fix while COMPASS_AUTODEC is 1 (and ``disable`` when it is 0)."""

    def __init__(self, recompute_km: float = RECOMPUTE_KM) -> None:
        self.recompute_km = recompute_km
        self.set_at: tuple[float, float] | None = None  # where COMPASS_DEC was last set from
        self.failures = 0

    def disable(self) -> None:
        """COMPASS_AUTODEC 0: the user's COMPASS_DEC stands; turned on again, the next fix sets it."""
        self.set_at = None

    def on_fix(self, lat_deg: float, lon_deg: float, alt_m: float, epoch_s: float) -> DeclinationSet | None:
        if not (math.isfinite(lat_deg) and math.isfinite(lon_deg) and abs(lat_deg) <= 90.0):
            return None
        moved_km = None
        if self.set_at is not None:
            moved_km = _distance_km(self.set_at, (lat_deg, lon_deg))
            if moved_km <= self.recompute_km:
                return None
        year = decimal_year(epoch_s)
        clamped = min(MODEL_LAST_YEAR, max(MODEL_FIRST_YEAR, year))
        try:
            dec = field_at(lat_deg, lon_deg, alt_m if math.isfinite(alt_m) else 0.0, clamped).declination_deg
        except (ValueError, ArithmeticError):
            self.failures += 1
            return None
        self.set_at = (lat_deg, lon_deg)
        reason = DeclinationReason.FIRST_FIX if moved_km is None else DeclinationReason.MOVED
        return DeclinationSet(dec, reason, lat_deg, lon_deg, moved_km, clamped != year)
