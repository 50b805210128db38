"""Planning around zones (OA_TYPE 2): the shortest path around the fence's zones, inflated by OA_MARGIN_MAX.

Owns the detour a mission leg takes when its straight line would enter an exclusion polygon or
circle, or leave the inclusion fence, as ArduPilot's AP_OADijkstra does for Rover with OA_TYPE 2:
the zones are inflated by the margin (OA_MARGIN_MAX, 5 m), and the leg is replaced by the shortest
path through the free space that is left, found by A* (Dijkstra with the straight-line distance as
its heuristic) on the visibility graph of the inflated zones' corners. The uploaded mission is not
touched: ``plan_route`` returns the items to drive, in which each detour's corners are extra
NAV_WAYPOINT items (``CORNER_SEQ_BASE`` and up) placed before the item their leg ends on, and which
mission item each corner belongs to, so any follower drives them as legs and the vehicle reports
MISSION_CURRENT and MISSION_ITEM_REACHED for the mission's own items only.

Geometry (shapely) is made in one local east-north frame at the fence's first point (``LocalFrame``
wraps longitudes, so it holds across the antimeridian; a fence is a few kilometres across, where
the frame's scale error is below 0.1 % up to 70 degrees of latitude). Inflation is the Minkowski
sum with a disc (round corners), drawn as polygons that circumscribe the arcs, so every edge of
the path keeps at least the margin; a shrunk inclusion fence likewise. A shortest path bends only
at corners of the free space that point into it, so only those are graph nodes.

A leg that starts or ends inside the margin (but outside every zone) may leave or enter it: its
first or last edge is checked against the zones themselves. A leg with no path that crosses no
zone is driven straight (only the margin is in the way); one with no path that crosses a zone is
refused (``LegCrossing`` with ``no_path``). No IO, no clock.
"""

from __future__ import annotations

import heapq
import math
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field

import numpy as np
import shapely
import shapely.ops
from shapely.geometry import LineString, Point, Polygon
from shapely.geometry.base import BaseGeometry

from companion.mission.items import MAV_CMD_NAV_RETURN_TO_LAUNCH, MAV_CMD_NAV_WAYPOINT, MissionItem
from companion.nav.fence import Fence
from companion.nav.fence_legs import LegCrossing, leg_crossing
from companion.nav.geo import LocalFrame

__all__ = ["CORNER_SEQ_BASE", "OA_TYPE_DIJKSTRA", "LegPlan", "PlannedRoute", "ZoneMap", "plan_route"]

OA_TYPE_DIJKSTRA = 2  # ArduPilot's OA_TYPE value for the Dijkstra planner around fences
#: Detour corners are numbered from here: far above any mission seq (MAVLink's seq is 16 bits).
CORNER_SEQ_BASE = 1 << 20
# Segments per quarter circle: a 45-degree turn at each corner of an inflated arc. The corners of a
# circumscribing polygon lie outside the arc (8 % of the radius at 45 degrees), which leaves room for a
# follower that rounds them (CORNER_TYPE 1's arcs, a peer's lookahead); finer arcs lie closer to the
# circle and were cut into the margin (0.35 m of a 3 m margin at 11.25 degrees, in tests/test_zone_planning.py).
_QUAD_SEGS = 2
#: Acceptance radius (item param2) of a detour's corner: it bounds how far a follower rounds the corner
#: (ours passes within 0.8 of it on a planned arc), where a waypoint's 2 m would cut into the margin.
CORNER_RADIUS_M = 0.3
_ARC_SCALE = 1.0 / math.cos(math.pi / (4 * _QUAD_SEGS))  # a polygon circumscribing the arc, not inscribed
_CHECK_SLACK_M = 0.02  # edges are checked against zones inflated this much less, so edges along them pass
_FREE_PAD_M = 20_000.0  # with no inclusion zone, the free space is a square this far around the zones

EN = tuple[float, float]
LatLon = tuple[float, float]


def _circle(centre: EN, radius_m: float, circumscribe: bool) -> BaseGeometry:
    """A polygon for a circle: circumscribing it (every edge outside) or inscribed (every vertex on it)."""
    r = radius_m * _ARC_SCALE if circumscribe else radius_m
    if r <= 0.0:
        return Polygon()
    return Point(centre).buffer(r, quad_segs=_QUAD_SEGS if circumscribe else 8)


def _polygon(points: Sequence[EN]) -> BaseGeometry:
    poly = Polygon(points)
    return poly if poly.is_valid else shapely.make_valid(poly).buffer(0)


def _free_space(fence: Fence, frame: LocalFrame, margin_m: float) -> BaseGeometry:
    """Where the rover may be with ``margin_m`` to spare: inside every shrunk inclusion zone, outside every
    inflated exclusion zone (margin 0: the zones themselves)."""
    inflate = margin_m * _ARC_SCALE
    pieces: list[BaseGeometry] = []
    for zone in fence.inclusion_polygons:
        poly = _polygon([frame.to_en(*p) for p in zone])
        pieces.append(poly.buffer(-inflate, quad_segs=_QUAD_SEGS) if margin_m > 0.0 else poly)
    for centre, radius_m in fence.inclusion_circles:
        # Inscribed in the shrunk circle: every edge is at least the margin inside the zone's edge.
        pieces.append(_circle(frame.to_en(*centre), radius_m - margin_m, circumscribe=False))
    exclusions: list[BaseGeometry] = []
    for zone in fence.exclusion_polygons:
        poly = _polygon([frame.to_en(*p) for p in zone])
        exclusions.append(poly.buffer(inflate, quad_segs=_QUAD_SEGS) if margin_m > 0.0 else poly)
    for centre, radius_m in fence.exclusion_circles:
        exclusions.append(_circle(frame.to_en(*centre), radius_m + margin_m, circumscribe=True))
    blocked = Polygon()
    for zone in exclusions:
        blocked = blocked.union(zone)
    if pieces:
        free = pieces[0]
        for piece in pieces[1:]:
            free = free.intersection(piece)
    else:
        bounds = blocked.bounds if not blocked.is_empty else (0.0, 0.0, 0.0, 0.0)
        free = shapely.box(bounds[0] - _FREE_PAD_M, bounds[1] - _FREE_PAD_M,
                           bounds[2] + _FREE_PAD_M, bounds[3] + _FREE_PAD_M)
    free = free.difference(blocked)
    return free.buffer(0)  # polygons only (an intersection may leave lines or points)


def _reflex_corners(free: BaseGeometry) -> np.ndarray:
    """The free space's corners that point into it (where a shortest path can bend), as an (n, 2) array."""
    corners: list[EN] = []
    for poly in getattr(free, "geoms", [free]):
        if not isinstance(poly, Polygon) or poly.is_empty:
            continue
        poly = shapely.geometry.polygon.orient(poly, sign=1.0)  # free space on the left of every ring
        for ring in (poly.exterior, *poly.interiors):
            pts = list(ring.coords)[:-1]
            n = len(pts)
            for i in range(n):
                (ax, ay), (bx, by), (cx, cy) = pts[i - 1], pts[i], pts[(i + 1) % n]
                if (bx - ax) * (cy - by) - (by - ay) * (cx - bx) < -1e-9:  # a right turn: the free side > 180 deg
                    corners.append((bx, by))
    return np.array(corners, dtype=float).reshape(-1, 2)


@dataclass(slots=True, eq=False)
class ZoneMap:
    """The fence's free space with the margin, in a local frame, ready to find paths in."""

    fence: Fence
    margin_m: float
    frame: LocalFrame
    _plan: BaseGeometry = field(init=False, repr=False)
    _check: BaseGeometry = field(init=False, repr=False)
    _bare: BaseGeometry = field(init=False, repr=False)
    _nodes: np.ndarray = field(init=False, repr=False)
    _cache: dict = field(init=False, repr=False, default_factory=dict)
    _end_spaces: list = field(init=False, repr=False, default_factory=list)

    def __post_init__(self) -> None:
        self._plan = _free_space(self.fence, self.frame, self.margin_m)
        self._check = _free_space(self.fence, self.frame, max(0.0, self.margin_m - _CHECK_SLACK_M))
        self._bare = _free_space(self.fence, self.frame, 0.0)
        for geometry in (self._check, self._bare):
            shapely.prepare(geometry)
        self._nodes = _reflex_corners(self._plan) if self.margin_m > 0.0 else _reflex_corners(self._check)
        self._cache = {}

    @classmethod
    def build(cls, fence: Fence, margin_m: float) -> ZoneMap:
        """The map of ``fence`` (one with at least one zone) in a frame at its first point."""
        points = [*(p for z in fence.inclusion_polygons for p in z), *(c for c, _ in fence.inclusion_circles),
                  *(p for z in fence.exclusion_polygons for p in z), *(c for c, _ in fence.exclusion_circles)]
        first = points[0]
        return cls(fence, max(0.0, float(margin_m)), LocalFrame(*first))

    def clear(self, point_en: EN) -> bool:
        """Is the point at least the margin from every zone (less the check's slack)."""
        return bool(self._check.covers(Point(point_en)))

    def path_en(self, start_en: EN, goal_en: EN) -> list[EN] | None:
        """The shortest path from start to goal keeping the margin (start and goal included), or None.

        An end inside the margin but outside every zone is left (or reached) by edges that keep at
        least its own clearance, through the nearest point of the margin's edge among others; an end
        inside a zone has no path."""
        spaces: list[BaseGeometry | None] = []  # None: the end keeps the margin
        escapes: list[EN] = []
        for point in (start_en, goal_en):
            if self.clear(point):
                spaces.append(None)
                continue
            if not self._bare.covers(Point(point)):
                return None
            clearance_m = float(self._bare.boundary.distance(Point(point)))
            # (the inflation circumscribes its arcs, so it reaches up to _ARC_SCALE times the margin)
            space = _free_space(self.fence, self.frame, max(0.0, clearance_m / _ARC_SCALE - _CHECK_SLACK_M))
            shapely.prepare(space)
            spaces.append(space)
            if not self._plan.is_empty:
                near = shapely.ops.nearest_points(self._plan.boundary, Point(point))[0]
                escapes.append((near.x, near.y))
        self._end_spaces = spaces
        if self._covered(LineString([start_en, goal_en]), 0, 1):
            return [start_en, goal_en]
        points = np.vstack([np.array([start_en, goal_en], dtype=float), np.array(escapes).reshape(-1, 2),
                            self._nodes])
        return self._astar(points)

    def _covered(self, lines: BaseGeometry | np.ndarray, i: int, j: int | None) -> np.ndarray | bool:
        """Whether edges from point ``i`` (to point ``j``; None: to points that are not ends) are in the free
        space: the spaces of their ends that lie inside the margin, else the margin's."""
        ends = [k for k in (i, j) if k in (0, 1) and self._end_spaces[k] is not None]
        if not ends:
            return shapely.covers(self._check, lines)
        covered = shapely.covers(self._end_spaces[ends[0]], lines)
        for k in ends[1:]:
            covered = covered & shapely.covers(self._end_spaces[k], lines)
        return covered

    def _visible(self, points: np.ndarray, i: int) -> np.ndarray:
        """Which points the straight line from point ``i`` reaches within the free space (a bool array)."""
        n = len(points)
        coords = np.empty((n, 2, 2))
        coords[:, 0, :] = points[i]
        coords[:, 1, :] = points
        lines = shapely.linestrings(coords)
        seen = np.array(self._covered(lines, i, None), dtype=bool)
        seen[1] = bool(self._covered(lines[1], i, 1))
        seen[i] = False
        return seen

    def _astar(self, points: np.ndarray) -> list[EN] | None:
        goal = points[1]
        heuristic = np.hypot(points[:, 0] - goal[0], points[:, 1] - goal[1])
        best = np.full(len(points), math.inf)
        best[0] = 0.0
        came: dict[int, int] = {}
        done = np.zeros(len(points), dtype=bool)
        queue = [(heuristic[0], 0)]
        while queue:
            _, i = heapq.heappop(queue)
            if done[i]:
                continue
            if i == 1:
                path = [1]
                while path[-1] != 0:
                    path.append(came[path[-1]])
                return [(float(points[k][0]), float(points[k][1])) for k in reversed(path)]
            done[i] = True
            seen = self._visible(points, i) & ~done
            if i != 0:
                seen[0] = False
            dist = np.hypot(points[:, 0] - points[i][0], points[:, 1] - points[i][1])
            for j in np.flatnonzero(seen):
                cost = best[i] + dist[j]
                if cost < best[j] - 1e-9:
                    best[j] = cost
                    came[int(j)] = i
                    heapq.heappush(queue, (cost + heuristic[j], int(j)))
        return None

    def path_ll(self, start_ll: LatLon, goal_ll: LatLon) -> list[LatLon] | None:
        """``path_en`` between two positions, in degrees (cached: a mission's legs are planned again and again)."""
        key = (start_ll, goal_ll)
        if key not in self._cache:
            path = self.path_en(self.frame.to_en(*start_ll), self.frame.to_en(*goal_ll))
            if len(self._cache) > 256:
                self._cache.clear()
            self._cache[key] = None if path is None else [start_ll, *(self.frame.to_ll(*p) for p in path[1:-1]),
                                                          goal_ll]
        return self._cache[key]


@dataclass(frozen=True, slots=True)
class LegPlan:
    """One leg of the route: from mission item ``from_seq`` (None: where the rover is) to ``to_seq``."""

    from_seq: int | None
    to_seq: int
    path_ll: tuple[LatLon, ...]  # start, the detour's corners (none for a straight leg), end
    length_m: float  # along the path, in the planning frame

    @property
    def corners_ll(self) -> tuple[LatLon, ...]:
        return self.path_ll[1:-1]


@dataclass(frozen=True, slots=True)
class PlannedRoute:
    """The items to drive (the mission's, with each detour's corners before its leg's end) and the legs."""

    items: tuple[MissionItem, ...]
    corner_of: dict[int, int]  # a corner item's seq -> the seq of the mission item whose leg it is on
    legs: tuple[LegPlan, ...]

    @property
    def detoured(self) -> bool:
        return bool(self.corner_of)

    @property
    def length_m(self) -> float:
        return sum(leg.length_m for leg in self.legs)


def _length_m(zones: ZoneMap, path_ll: Sequence[LatLon]) -> float:
    pts = [zones.frame.to_en(*p) for p in path_ll]
    return sum(math.dist(a, b) for a, b in zip(pts, pts[1:], strict=False))


def plan_route(zones: ZoneMap, start_ll: LatLon, start_seq: int | None, items: Iterable[MissionItem],
               home_ll: LatLon) -> PlannedRoute | LegCrossing:
    """Plan the legs of ``items`` driven from ``start_ll`` (named ``start_seq``): the route, or the first
    leg that crosses a zone and has no path around it (``LegCrossing.no_path``)."""
    out: list[MissionItem] = []
    corner_of: dict[int, int] = {}
    legs: list[LegPlan] = []
    here, here_seq = start_ll, start_seq
    finished = False
    for item in items:
        if finished:
            out.append(item)
            continue
        if item.command == MAV_CMD_NAV_WAYPOINT:
            target = (item.lat_deg, item.lon_deg)
        elif item.command == MAV_CMD_NAV_RETURN_TO_LAUNCH:
            target = home_ll
        else:
            out.append(item)
            continue
        path = zones.path_ll(here, target)
        if path is None:
            breach = leg_crossing(zones.fence, here, target)
            if breach is not None:
                return LegCrossing(here_seq, item.seq, breach, no_path=True)
            path = [here, target]  # only the margin is in the way: the straight leg breaks no zone
        for lat, lon in path[1:-1]:
            seq = CORNER_SEQ_BASE + len(corner_of)
            corner_of[seq] = item.seq
            out.append(MissionItem(seq=seq, command=MAV_CMD_NAV_WAYPOINT, frame=item.frame, param2=CORNER_RADIUS_M,
                                   lat_deg=lat, lon_deg=lon, alt_m=item.alt_m))
        out.append(item)
        legs.append(LegPlan(here_seq, item.seq, tuple(path), _length_m(zones, path)))
        if item.command == MAV_CMD_NAV_RETURN_TO_LAUNCH:
            finished = True  # nothing after RTL is driven
        here, here_seq = target, item.seq
    return PlannedRoute(tuple(out), corner_of, tuple(legs))
