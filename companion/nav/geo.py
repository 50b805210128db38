"""Geodesy for waypoint navigation: distances, bearings, a local east-north frame, leg geometry.

Two families of functions live here:

* Great-circle helpers on a sphere of the IUGG mean radius (haversine distance, initial bearing,
  signed cross-track and along-track distance of a point from a leg). The paper's eq. 1-5 are the
  haversine distance; its eq. 3 drops the square on sin(dLong/2), which is fixed here.
  On the sphere these are exact; against the WGS84 ellipsoid they are within 0.5 % of the
  geodesic value (the flattening), which tests check against geographiclib.
* ``LocalFrame``: a tangent-plane east-north frame about an origin with the WGS84 meridional and
  prime-vertical radii of curvature at the origin's latitude. The estimator and the follower work
  in it because it is fast (a few multiplications) and flat. Longitude differences are wrapped,
  so a frame works across the antimeridian.

Angles are degrees at every interface; radians only inside the math.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

EARTH_MEAN_RADIUS_M = 6_371_008.8  # IUGG mean radius R1
WGS84_A_M = 6_378_137.0
WGS84_F = 1.0 / 298.257223563
WGS84_E2 = WGS84_F * (2.0 - WGS84_F)


def wrap_180_deg(angle_deg: float) -> float:
    """Wrap an angle to [-180, 180)."""
    shifted = (angle_deg + 180.0) % 360.0
    # The modulo of a tiny negative number rounds up to 360.0, outside the promised range.
    return (0.0 if shifted == 360.0 else shifted) - 180.0


def wrap_360_deg(angle_deg: float) -> float:
    """Wrap an angle to [0, 360)."""
    wrapped = angle_deg % 360.0
    return 0.0 if wrapped == 360.0 else wrapped


def opposite_deg(heading_deg: float) -> float:
    """The heading turned round (the stern's, when the rover drives backwards), in [0, 360)."""
    return (heading_deg + 180.0) % 360.0


def haversine_m(lat1_deg: float, lon1_deg: float, lat2_deg: float, lon2_deg: float) -> float:
    """Great-circle distance by the haversine formula (paper eq. 1-5, with eq. 3 squared as it must be)."""
    phi1 = math.radians(lat1_deg)
    phi2 = math.radians(lat2_deg)
    dphi = phi2 - phi1
    dlam = math.radians(wrap_180_deg(lon2_deg - lon1_deg))
    a = math.sin(dphi / 2.0) ** 2 + math.cos(phi1) * math.cos(phi2) * math.sin(dlam / 2.0) ** 2
    a = min(1.0, max(0.0, a))
    c = 2.0 * math.atan2(math.sqrt(a), math.sqrt(1.0 - a))
    return EARTH_MEAN_RADIUS_M * c


def initial_bearing_deg(lat1_deg: float, lon1_deg: float, lat2_deg: float, lon2_deg: float) -> float:
    """Initial great-circle bearing from point 1 to point 2, degrees clockwise from true north in [0, 360)."""
    phi1 = math.radians(lat1_deg)
    phi2 = math.radians(lat2_deg)
    dlam = math.radians(wrap_180_deg(lon2_deg - lon1_deg))
    y = math.sin(dlam) * math.cos(phi2)
    x = math.cos(phi1) * math.sin(phi2) - math.sin(phi1) * math.cos(phi2) * math.cos(dlam)
    return wrap_360_deg(math.degrees(math.atan2(y, x)))


def leg_offsets_m(
    start_lat_deg: float,
    start_lon_deg: float,
    end_lat_deg: float,
    end_lon_deg: float,
    lat_deg: float,
    lon_deg: float,
) -> tuple[float, float]:
    """(along_m, cross_m) of a point relative to the great circle through a leg.

    ``cross_m`` is signed, positive to the right of the course; ``along_m`` is the distance from the
    leg start to the foot of the perpendicular, negative behind the start.
    """
    d13 = haversine_m(start_lat_deg, start_lon_deg, lat_deg, lon_deg) / EARTH_MEAN_RADIUS_M
    if d13 == 0.0:
        return 0.0, 0.0
    theta13 = math.radians(initial_bearing_deg(start_lat_deg, start_lon_deg, lat_deg, lon_deg))
    theta12 = math.radians(initial_bearing_deg(start_lat_deg, start_lon_deg, end_lat_deg, end_lon_deg))
    dtheta = theta13 - theta12
    dxt = math.asin(max(-1.0, min(1.0, math.sin(d13) * math.sin(dtheta))))
    cos_dxt = math.cos(dxt)
    # atan2 form keeps the sign (behind the start) and stays accurate for long legs.
    along = math.atan2(math.sin(d13) * math.cos(dtheta) / cos_dxt, math.cos(d13) / cos_dxt) if cos_dxt else 0.0
    return along * EARTH_MEAN_RADIUS_M, dxt * EARTH_MEAN_RADIUS_M


def cross_track_m(
    start_lat_deg: float,
    start_lon_deg: float,
    end_lat_deg: float,
    end_lon_deg: float,
    lat_deg: float,
    lon_deg: float,
) -> float:
    """Signed distance of a point from the great circle through a leg: positive to the right of the course."""
    return leg_offsets_m(start_lat_deg, start_lon_deg, end_lat_deg, end_lon_deg, lat_deg, lon_deg)[1]


def along_track_m(
    start_lat_deg: float,
    start_lon_deg: float,
    end_lat_deg: float,
    end_lon_deg: float,
    lat_deg: float,
    lon_deg: float,
) -> float:
    """Signed distance from the leg start, along the leg, to the foot of the point's perpendicular.

    Negative when the point lies behind the start; larger than the leg length past its end.
    """
    return leg_offsets_m(start_lat_deg, start_lon_deg, end_lat_deg, end_lon_deg, lat_deg, lon_deg)[0]


@dataclass(frozen=True, slots=True)
class LocalFrame:
    """Tangent-plane east-north frame (metres) about an origin, with WGS84 radii at the origin latitude.

    Within 2.5 km of the origin the frame's scale error is below 0.1 % up to 70 degrees of latitude
    (measured against geographiclib in tests/test_geo.py: 0.08 % at 2 km, 0.2 % at 5 km); it grows
    with tan(latitude) and the extent: 0.15 % within 1 km at 85 degrees.
    """

    origin_lat_deg: float
    origin_lon_deg: float
    _north_m_per_deg: float = field(init=False, repr=False, compare=False)
    _east_m_per_deg: float = field(init=False, repr=False, compare=False)

    @property
    def _radii_m(self) -> tuple[float, float]:
        phi = math.radians(self.origin_lat_deg)
        w = 1.0 - WGS84_E2 * math.sin(phi) ** 2
        meridional_m = WGS84_A_M * (1.0 - WGS84_E2) / w**1.5
        prime_vertical_m = WGS84_A_M / math.sqrt(w)
        return meridional_m, prime_vertical_m * math.cos(phi)

    def __post_init__(self) -> None:
        if not (-89.0 <= self.origin_lat_deg <= 89.0) or not math.isfinite(self.origin_lon_deg):
            raise ValueError(f"local frame origin must be within 89 degrees of the equator: {self.origin_lat_deg}")
        north_m_per_rad, east_m_per_rad = self._radii_m
        object.__setattr__(self, "_north_m_per_deg", math.radians(north_m_per_rad))
        object.__setattr__(self, "_east_m_per_deg", math.radians(east_m_per_rad))

    def to_en(self, lat_deg: float, lon_deg: float) -> tuple[float, float]:
        """Geodetic degrees -> (east_m, north_m)."""
        dlon = (lon_deg - self.origin_lon_deg + 180.0) % 360.0 - 180.0
        return dlon * self._east_m_per_deg, (lat_deg - self.origin_lat_deg) * self._north_m_per_deg

    def to_ll(self, east_m: float, north_m: float) -> tuple[float, float]:
        """(east_m, north_m) -> geodetic degrees, longitude wrapped to [-180, 180)."""
        lat = self.origin_lat_deg + north_m / self._north_m_per_deg
        lon = self.origin_lon_deg + east_m / self._east_m_per_deg
        if not -180.0 <= lon < 180.0:
            lon = wrap_180_deg(lon)
        return lat, lon


@dataclass(frozen=True, slots=True)
class LegGeometry:
    """A straight leg in a local frame, with its direction cached for fast per-cycle evaluation."""

    start_e_m: float
    start_n_m: float
    end_e_m: float
    end_n_m: float
    length_m: float = field(init=False)
    bearing_deg: float = field(init=False)  # course, clockwise from the frame's north
    _unit_e: float = field(init=False, repr=False, compare=False)
    _unit_n: float = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        de = self.end_e_m - self.start_e_m
        dn = self.end_n_m - self.start_n_m
        length = math.hypot(de, dn)
        object.__setattr__(self, "length_m", length)
        object.__setattr__(self, "bearing_deg", wrap_360_deg(math.degrees(math.atan2(de, dn))))
        object.__setattr__(self, "_unit_e", de / length if length > 1e-9 else 0.0)
        object.__setattr__(self, "_unit_n", dn / length if length > 1e-9 else 0.0)

    def project(self, e_m: float, n_m: float) -> tuple[float, float]:
        """(along_m, cross_m) of a point: along from the start, cross positive to the right of the course."""
        pe = e_m - self.start_e_m
        pn = n_m - self.start_n_m
        ue, un = self._unit_e, self._unit_n
        # Right of the course: the course direction rotated 90 degrees clockwise is (un, -ue).
        return pe * ue + pn * un, pe * un - pn * ue
