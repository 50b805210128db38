"""Geofence: whether a position is inside the fence a ground station uploaded.

This module owns the fence's geometry and its rules, which are ArduPilot's (AC_PolyFence) and
QGroundControl's: the fence is any number of inclusion and exclusion polygons and circles; the
rover must be inside every inclusion area and outside every exclusion area. Polygons are the
consecutive FENCE_POLYGON_VERTEX_* items whose param1 gives their vertex count (the mission store
has already checked that); circles are FENCE_CIRCLE_* with param1 = radius in metres. A return
point (FENCE_RETURN_POINT) is kept by the store but not used here. Altitude is not used.

Each test is made in a local east-north frame centred on the position tested, so it holds at any
latitude and across the antimeridian; a fence is at most a few kilometres across, where that
frame's error is far below GPS error. No IO and no clock: the vehicle calls ``breach``.
"""

from __future__ import annotations

import enum
from collections.abc import Iterable
from dataclasses import dataclass

from companion.mission.items import MissionItem
from companion.nav.geo import LocalFrame, haversine_m


class BreachKind(enum.Enum):
    """Which kind of zone a position breaks (the words are for people, made by ``FenceBreach``)."""

    OUTSIDE_INCLUSION_POLYGON = "outside inclusion polygon"
    OUTSIDE_INCLUSION_CIRCLE = "outside inclusion circle"
    INSIDE_EXCLUSION_POLYGON = "inside exclusion polygon"
    INSIDE_EXCLUSION_CIRCLE = "inside exclusion circle"


@dataclass(frozen=True, slots=True)
class FenceBreach:
    """A breach: the kind of zone and its number (from 1, per kind, in upload order)."""

    kind: BreachKind
    zone: int

    def __str__(self) -> str:
        return f"{self.kind.value} {self.zone}"

__all__ = ["Fence", "point_in_polygon_en"]

_INCLUSION_POLYGON = 5001
_EXCLUSION_POLYGON = 5002
_INCLUSION_CIRCLE = 5003
_EXCLUSION_CIRCLE = 5004

LatLon = tuple[float, float]


def point_in_polygon_en(vertices_en: list[tuple[float, float]]) -> bool:
    """Is the origin (0, 0) inside the polygon (even-odd rule, vertices in order, not closed)."""
    inside = False
    n = len(vertices_en)
    for i in range(n):
        e1, n1 = vertices_en[i]
        e2, n2 = vertices_en[(i + 1) % n]
        if (n1 > 0.0) != (n2 > 0.0):
            # Where this edge crosses the east axis (north = 0); count crossings east of the origin.
            e_cross = e1 + (0.0 - n1) * (e2 - e1) / (n2 - n1)
            if e_cross > 0.0:
                inside = not inside
    return inside


@dataclass(frozen=True, slots=True)
class Fence:
    inclusion_polygons: tuple[tuple[LatLon, ...], ...] = ()
    exclusion_polygons: tuple[tuple[LatLon, ...], ...] = ()
    inclusion_circles: tuple[tuple[LatLon, float], ...] = ()
    """Centre and radius in metres."""
    exclusion_circles: tuple[tuple[LatLon, float], ...] = ()

    @classmethod
    def from_items(cls, items: Iterable[MissionItem]) -> Fence:
        """The fence described by stored fence items (already validated by the mission store)."""
        inc_poly: list[tuple[LatLon, ...]] = []
        exc_poly: list[tuple[LatLon, ...]] = []
        inc_circ: list[tuple[LatLon, float]] = []
        exc_circ: list[tuple[LatLon, float]] = []
        polygon: list[LatLon] = []
        for item in items:
            point = (item.lat_deg, item.lon_deg)
            if item.command in (_INCLUSION_POLYGON, _EXCLUSION_POLYGON):
                polygon.append(point)
                if len(polygon) == int(item.param1):
                    (inc_poly if item.command == _INCLUSION_POLYGON else exc_poly).append(tuple(polygon))
                    polygon = []
            elif item.command == _INCLUSION_CIRCLE:
                inc_circ.append((point, float(item.param1)))
            elif item.command == _EXCLUSION_CIRCLE:
                exc_circ.append((point, float(item.param1)))
        return cls(tuple(inc_poly), tuple(exc_poly), tuple(inc_circ), tuple(exc_circ))

    @property
    def present(self) -> bool:
        """Has at least one area (a return point alone is no fence)."""
        return bool(self.inclusion_polygons or self.exclusion_polygons or self.inclusion_circles
                    or self.exclusion_circles)

    def breach_of(self, lat_deg: float, lon_deg: float) -> FenceBreach | None:
        """None inside the fence; else which zone is broken, typed."""
        frame = LocalFrame(lat_deg, lon_deg)
        for i, poly in enumerate(self.inclusion_polygons, start=1):
            if not point_in_polygon_en([frame.to_en(*p) for p in poly]):
                return FenceBreach(BreachKind.OUTSIDE_INCLUSION_POLYGON, i)
        for i, (centre, radius_m) in enumerate(self.inclusion_circles, start=1):
            if haversine_m(lat_deg, lon_deg, *centre) > radius_m:
                return FenceBreach(BreachKind.OUTSIDE_INCLUSION_CIRCLE, i)
        for i, poly in enumerate(self.exclusion_polygons, start=1):
            if point_in_polygon_en([frame.to_en(*p) for p in poly]):
                return FenceBreach(BreachKind.INSIDE_EXCLUSION_POLYGON, i)
        for i, (centre, radius_m) in enumerate(self.exclusion_circles, start=1):
            if haversine_m(lat_deg, lon_deg, *centre) < radius_m:
                return FenceBreach(BreachKind.INSIDE_EXCLUSION_CIRCLE, i)
        return None

    def breach(self, lat_deg: float, lon_deg: float) -> str | None:
        """None inside the fence; else what is wrong, for a person ("outside inclusion polygon 1")."""
        found = self.breach_of(lat_deg, lon_deg)
        return None if found is None else str(found)
