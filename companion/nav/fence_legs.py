"""Mission legs against the geofence: the first leg that enters an exclusion zone or leaves an inclusion zone.

Owns the straight-leg test the vehicle makes before it drives a mission with FENCE_ENABLE on (at
arming in AUTO, MISSION_START, and a switch to AUTO while armed): until the planner drives around
zones, a mission whose straight legs cross the fence is refused rather than driven into a breach.
The zones are ``companion.nav.fence.Fence``'s (AC_PolyFence's rules: inside every inclusion area,
outside every exclusion area). A leg is the straight line between consecutive navigation points:
the rover's position (or home) to the first waypoint, then waypoint to waypoint; a
NAV_RETURN_TO_LAUNCH item is a leg to home and ends the mission, as the followers drive it.

A leg breaks a zone when:

* exclusion polygon: an end is inside it or the leg meets one of its edges;
* exclusion circle: the leg passes nearer the centre than the radius;
* inclusion polygon: an end is outside it or the leg meets one of its edges (it is not convex);
* inclusion circle: an end is outside it (a circle is convex).

Each test is made in a local east-north frame at the leg's start (legs and zones are at most a few
kilometres long). No IO, no clock.
"""

from __future__ import annotations

import math
from collections.abc import Iterable
from dataclasses import dataclass

from companion.mission.items import MAV_CMD_NAV_RETURN_TO_LAUNCH, MAV_CMD_NAV_WAYPOINT, MissionItem
from companion.nav.fence import BreachKind, Fence, FenceBreach, point_in_polygon_en
from companion.nav.geo import LocalFrame

__all__ = ["LegCrossing", "first_leg_crossing", "leg_crossing"]

EN = tuple[float, float]


@dataclass(frozen=True, slots=True)
class LegCrossing:
    """A mission leg that breaks the fence: from ``from_seq`` (None: the rover's position) to ``to_seq``."""

    from_seq: int | None
    to_seq: int
    breach: FenceBreach  # the zone (INSIDE_EXCLUSION_*: the leg enters it; OUTSIDE_INCLUSION_*: it leaves it)
    no_path: bool = False  # planning around zones (OA_TYPE 2) found no path around the zones for this leg


def _inside(point: EN, polygon: list[EN]) -> bool:
    return point_in_polygon_en([(e - point[0], n - point[1]) for e, n in polygon])


def _cross(o: EN, a: EN, b: EN) -> float:
    return (a[0] - o[0]) * (b[1] - o[1]) - (a[1] - o[1]) * (b[0] - o[0])


def _on_segment(p: EN, a: EN, b: EN) -> bool:
    return min(a[0], b[0]) <= p[0] <= max(a[0], b[0]) and min(a[1], b[1]) <= p[1] <= max(a[1], b[1])


def segments_meet(a: EN, b: EN, c: EN, d: EN) -> bool:
    """Do segments ab and cd share a point (touching counts)."""
    d1, d2, d3, d4 = _cross(c, d, a), _cross(c, d, b), _cross(a, b, c), _cross(a, b, d)
    if ((d1 > 0) != (d2 > 0)) and ((d3 > 0) != (d4 > 0)) and d1 != 0 and d2 != 0 and d3 != 0 and d4 != 0:
        return True
    return ((d1 == 0 and _on_segment(a, c, d)) or (d2 == 0 and _on_segment(b, c, d))
            or (d3 == 0 and _on_segment(c, a, b)) or (d4 == 0 and _on_segment(d, a, b)))


def _meets_edges(a: EN, b: EN, polygon: list[EN]) -> bool:
    n = len(polygon)
    return any(segments_meet(a, b, polygon[i], polygon[(i + 1) % n]) for i in range(n))


def _distance_to_segment_m(p: EN, a: EN, b: EN) -> float:
    de, dn = b[0] - a[0], b[1] - a[1]
    length2 = de * de + dn * dn
    t = 0.0 if length2 == 0.0 else max(0.0, min(1.0, ((p[0] - a[0]) * de + (p[1] - a[1]) * dn) / length2))
    return math.hypot(p[0] - (a[0] + t * de), p[1] - (a[1] + t * dn))


def leg_crossing(fence: Fence, start: tuple[float, float], end: tuple[float, float]) -> FenceBreach | None:
    """The first zone the straight leg from ``start`` to ``end`` (lat, lon) breaks, or None."""
    frame = LocalFrame(*start)
    a, b = (0.0, 0.0), frame.to_en(*end)
    for i, zone in enumerate(fence.inclusion_polygons, start=1):
        poly = [frame.to_en(*p) for p in zone]
        if not _inside(a, poly) or not _inside(b, poly) or _meets_edges(a, b, poly):
            return FenceBreach(BreachKind.OUTSIDE_INCLUSION_POLYGON, i)
    for i, (centre, radius_m) in enumerate(fence.inclusion_circles, start=1):
        c = frame.to_en(*centre)
        if math.dist(a, c) > radius_m or math.dist(b, c) > radius_m:
            return FenceBreach(BreachKind.OUTSIDE_INCLUSION_CIRCLE, i)
    for i, zone in enumerate(fence.exclusion_polygons, start=1):
        poly = [frame.to_en(*p) for p in zone]
        if _inside(a, poly) or _inside(b, poly) or _meets_edges(a, b, poly):
            return FenceBreach(BreachKind.INSIDE_EXCLUSION_POLYGON, i)
    for i, (centre, radius_m) in enumerate(fence.exclusion_circles, start=1):
        if _distance_to_segment_m(frame.to_en(*centre), a, b) < radius_m:
            return FenceBreach(BreachKind.INSIDE_EXCLUSION_CIRCLE, i)
    return None


def first_leg_crossing(fence: Fence, start: tuple[float, float], start_seq: int | None,
                       items: Iterable[MissionItem], home: tuple[float, float]) -> LegCrossing | None:
    """The first leg of ``items`` (driven from ``start``, named ``start_seq``) that breaks the fence, or None."""
    if not fence.present:
        return None
    here, here_seq = start, start_seq
    for item in items:
        if item.command == MAV_CMD_NAV_WAYPOINT:
            target = (item.lat_deg, item.lon_deg)
        elif item.command == MAV_CMD_NAV_RETURN_TO_LAUNCH:
            target = home
        else:
            continue
        breach = leg_crossing(fence, here, target)
        if breach is not None:
            return LegCrossing(here_seq, item.seq, breach)
        if item.command == MAV_CMD_NAV_RETURN_TO_LAUNCH:
            break
        here, here_seq = target, item.seq
    return None
