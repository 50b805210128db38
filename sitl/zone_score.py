"""Scores of a simulated run against the plan's zones: breaches, clearance, and the shortest feasible path.

Owns the three zone figures of ``rover-companion sim``'s report (``sitl.lockstep``):

* ``fence_breaches``: control cycles whose estimate (what the rover steers on) is inside an
  exclusion zone or outside an inclusion zone, by the fence's own rules (``companion.nav.fence``);
* ``fence_min_clearance_m``: the true track's least distance to any zone's edge, negative inside an
  exclusion zone or outside an inclusion zone; circles exactly (great-circle distance to the
  centre), polygons in a local frame at home;
* ``planned_path_ratio``'s denominator: the shortest feasible path, home through every waypoint,
  around the zones inflated by the margin (the planner's, ``companion.nav.planner``).

The zones are the plan's, whatever FENCE_ENABLE or OA_TYPE the run had, so a run that drives straight
through a zone is scored against it too.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Sequence

import numpy as np
import shapely
from shapely.geometry import LinearRing

from companion.mission.items import Mission, MissionItem
from companion.nav.fence import Fence
from companion.nav.geo import LocalFrame, haversine_m
from companion.nav.planner import PlannedRoute, ZoneMap, plan_route

LatLon = tuple[float, float]


class ZoneScore:
    def __init__(self, fence_items: Iterable[MissionItem], home_ll: LatLon) -> None:
        self.fence = Fence.from_items(fence_items)
        self.frame = LocalFrame(*home_ll)

    @property
    def present(self) -> bool:
        return self.fence.present

    def breached(self, lat_deg: float, lon_deg: float) -> bool:
        return self.fence.present and self.fence.breach_of(lat_deg, lon_deg) is not None

    def min_clearance_m(self, points_ll: Sequence[LatLon]) -> float | None:
        """The least signed distance of the points to any zone's edge (None: no zone or no point)."""
        if not self.fence.present or not points_ll:
            return None
        lat = np.array([p[0] for p in points_ll])
        lon = np.array([p[1] for p in points_ll])
        en = np.array([self.frame.to_en(a, b) for a, b in points_ll])
        best = math.inf
        for inclusion, zones in ((True, self.fence.inclusion_polygons), (False, self.fence.exclusion_polygons)):
            for zone in zones:
                ring = LinearRing([self.frame.to_en(*p) for p in zone])
                dist = shapely.distance(ring, shapely.points(en))
                inside = shapely.contains_xy(shapely.Polygon(ring), en[:, 0], en[:, 1])
                signed = np.where(inside == inclusion, dist, -dist)
                best = min(best, float(signed.min()))
        for inclusion, circles in ((True, self.fence.inclusion_circles), (False, self.fence.exclusion_circles)):
            for (c_lat, c_lon), radius_m in circles:
                dist = np.array([haversine_m(a, b, c_lat, c_lon) for a, b in zip(lat, lon, strict=True)])
                signed = radius_m - dist if inclusion else dist - radius_m
                best = min(best, float(signed.min()))
        return best

    def shortest_route(self, mission: Mission, margin_m: float) -> PlannedRoute | None:
        """The shortest feasible route of the mission from home around the zones inflated by ``margin_m``."""
        home = (mission.home.lat_deg, mission.home.lon_deg)
        zones = ZoneMap.build(self.fence, margin_m) if self.fence.present else None
        if zones is None:
            return None
        route = plan_route(zones, home, 0, mission.items, home)
        return route if isinstance(route, PlannedRoute) else None
