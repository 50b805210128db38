"""Planning around zones (companion.nav.planner, OA_TYPE 2): shortest paths around inflated zones.

The lengths are checked against closed forms (tangents and arcs around a disc, around a square's
rounded corners), the clearance against the zones themselves (great-circle distance to a circle's
centre, so the local frame is checked too), at MDRS, across the antimeridian and at 69.65 N.
"""

from __future__ import annotations

import math

import pytest
import shapely
from shapely.geometry import LineString, Polygon

from companion.mission.items import (
    MAV_CMD_DO_CHANGE_SPEED,
    MAV_CMD_NAV_RETURN_TO_LAUNCH,
    MAV_CMD_NAV_WAYPOINT,
    MissionItem,
)
from companion.nav.fence import BreachKind, Fence
from companion.nav.fence_legs import LegCrossing
from companion.nav.geo import LocalFrame, haversine_m
from companion.nav.planner import CORNER_SEQ_BASE, PlannedRoute, ZoneMap, plan_route

MDRS = (38.40645, -110.79192)
TAVEUNI = (-16.8, 179.9995)  # 53 m west of the antimeridian
TROMSO = (69.65, 18.95)
MARGIN_M = 5.0


def _path(zones: ZoneMap, frame: LocalFrame, start_en: tuple[float, float], goal_en: tuple[float, float]):
    path = zones.path_ll(frame.to_ll(*start_en), frame.to_ll(*goal_en))
    return path


def _length_m(path_ll: list[tuple[float, float]]) -> float:
    return sum(haversine_m(*a, *b) for a, b in zip(path_ll, path_ll[1:], strict=False))


def _disc_detour_m(dist_m: float, radius_m: float) -> float:
    """Shortest path between two points dist_m apart around a disc of radius_m centred between them."""
    half = dist_m / 2.0
    tangent = math.sqrt(half * half - radius_m * radius_m)
    arc = radius_m * (math.pi - 2.0 * math.acos(radius_m / half))
    return 2.0 * tangent + arc


def _least_clearance_to_circle_m(path_ll, centre_ll, radius_m: float) -> float:
    """Least great-circle distance of the path (sampled every 0.25 m) to the circle's edge."""
    frame = LocalFrame(*path_ll[0])
    least = math.inf
    for a, b in zip(path_ll, path_ll[1:], strict=False):
        ea, na = frame.to_en(*a)
        eb, nb = frame.to_en(*b)
        steps = max(1, int(math.dist((ea, na), (eb, nb)) / 0.25))
        for k in range(steps + 1):
            lat, lon = frame.to_ll(ea + (eb - ea) * k / steps, na + (nb - na) * k / steps)
            least = min(least, haversine_m(lat, lon, *centre_ll) - radius_m)
    return least


def test_the_shortest_path_around_a_square_is_its_tangents_and_rounded_corners() -> None:
    frame = LocalFrame(*MDRS)
    square_en = [(-10.0, 40.0), (10.0, 40.0), (10.0, 60.0), (-10.0, 60.0)]
    fence = Fence(exclusion_polygons=(tuple(frame.to_ll(*p) for p in square_en),))
    path = _path(ZoneMap.build(fence, MARGIN_M), frame, (0.0, 0.0), (0.0, 100.0))
    assert path is not None and len(path) > 2
    # Around one side: tangent from the start to the disc at a corner, the arc, the side, and back.
    corner_m = math.hypot(10.0, 40.0)
    turn_rad = math.atan2(10.0, 40.0) + math.asin(MARGIN_M / corner_m)
    exact_m = 2.0 * (math.sqrt(corner_m**2 - MARGIN_M**2) + MARGIN_M * turn_rad) + 20.0
    assert exact_m <= _length_m(path) <= exact_m * 1.012  # arcs drawn as circumscribing octagons
    track = LineString([frame.to_en(*p) for p in path])
    assert track.distance(Polygon(square_en)) >= MARGIN_M - 0.01


def test_the_shortest_path_around_a_circle_is_two_tangents_and_an_arc() -> None:
    frame = LocalFrame(*MDRS)
    centre = frame.to_ll(0.0, 50.0)
    fence = Fence(exclusion_circles=((centre, 10.0),))
    path = _path(ZoneMap.build(fence, MARGIN_M), frame, (0.0, 0.0), (0.0, 100.0))
    assert path is not None
    exact_m = _disc_detour_m(100.0, 10.0 + MARGIN_M)
    assert exact_m <= _length_m(path) <= exact_m * 1.012  # arcs drawn as circumscribing octagons
    assert _least_clearance_to_circle_m(path, centre, 10.0) >= MARGIN_M - 0.02


def test_a_clear_leg_is_left_straight() -> None:
    frame = LocalFrame(*MDRS)
    fence = Fence(exclusion_circles=((frame.to_ll(30.0, 50.0), 10.0),))
    path = _path(ZoneMap.build(fence, MARGIN_M), frame, (0.0, 0.0), (0.0, 100.0))
    assert path is not None and len(path) == 2


def test_a_wall_across_the_inclusion_fence_leaves_no_path_and_the_leg_is_named() -> None:
    frame = LocalFrame(*MDRS)
    inclusion = tuple(frame.to_ll(*p) for p in [(-30.0, -10.0), (30.0, -10.0), (30.0, 110.0), (-30.0, 110.0)])
    wall = tuple(frame.to_ll(*p) for p in [(-40.0, 45.0), (40.0, 45.0), (40.0, 55.0), (-40.0, 55.0)])
    fence = Fence(inclusion_polygons=(inclusion,), exclusion_polygons=(wall,))
    zones = ZoneMap.build(fence, MARGIN_M)
    assert _path(zones, frame, (0.0, 0.0), (0.0, 100.0)) is None
    items = [MissionItem(seq=1, command=MAV_CMD_NAV_WAYPOINT, lat_deg=frame.to_ll(0, 20)[0], lon_deg=MDRS[1]),
             MissionItem(seq=2, command=MAV_CMD_NAV_WAYPOINT, lat_deg=frame.to_ll(0, 100)[0], lon_deg=MDRS[1])]
    found = plan_route(zones, MDRS, None, items, MDRS)
    assert isinstance(found, LegCrossing) and found.no_path
    assert (found.from_seq, found.to_seq, found.breach.kind) == (1, 2, BreachKind.INSIDE_EXCLUSION_POLYGON)


def test_a_gap_narrower_than_two_margins_is_driven_straight_when_the_leg_crosses_no_zone() -> None:
    frame = LocalFrame(*MDRS)
    west = tuple(frame.to_ll(*p) for p in [(-60.0, 40.0), (-3.0, 40.0), (-3.0, 60.0), (-60.0, 60.0)])
    east = tuple(frame.to_ll(*p) for p in [(3.0, 40.0), (60.0, 40.0), (60.0, 60.0), (3.0, 60.0)])
    inclusion = tuple(frame.to_ll(*p) for p in [(-60.0, -10.0), (60.0, -10.0), (60.0, 110.0), (-60.0, 110.0)])
    zones = ZoneMap.build(Fence(inclusion_polygons=(inclusion,), exclusion_polygons=(west, east)), MARGIN_M)
    goal = frame.to_ll(0.0, 100.0)
    item = MissionItem(seq=1, command=MAV_CMD_NAV_WAYPOINT, lat_deg=goal[0], lon_deg=goal[1])
    route = plan_route(zones, MDRS, None, [item], MDRS)
    assert isinstance(route, PlannedRoute) and not route.detoured  # only the margin is in the way


def test_across_the_antimeridian() -> None:
    frame = LocalFrame(*TAVEUNI)
    centre = frame.to_ll(52.0, 0.0)  # on the 180th meridian
    assert abs(abs(centre[1]) - 180.0) < 1e-4
    zones = ZoneMap.build(Fence(exclusion_circles=((centre, 9.0),)), MARGIN_M)
    path = _path(zones, frame, (0.0, 0.0), (104.0, 0.0))
    assert path is not None and len(path) > 2
    assert all(abs(lon) > 179.99 for _, lon in path), "corners near the antimeridian, wrapped, not near 0"
    assert path[-1][1] < -179.99  # the goal lies east of 180: a negative longitude
    exact_m = _disc_detour_m(104.0, 9.0 + MARGIN_M)
    assert exact_m * 0.997 <= _length_m(path) <= exact_m * 1.012
    assert _least_clearance_to_circle_m(path, centre, 9.0) >= MARGIN_M - 0.05


def test_at_high_latitude() -> None:
    frame = LocalFrame(*TROMSO)
    centre = frame.to_ll(40.0, 30.0)
    zones = ZoneMap.build(Fence(exclusion_circles=((centre, 9.0),)), MARGIN_M)
    path = _path(zones, frame, (0.0, 0.0), (80.0, 60.0))  # 100 m north-east, the circle half-way
    assert path is not None and len(path) > 2
    exact_m = _disc_detour_m(100.0, 9.0 + MARGIN_M)
    assert exact_m * 0.997 <= _length_m(path) <= exact_m * 1.012
    assert _least_clearance_to_circle_m(path, centre, 9.0) >= MARGIN_M - 0.05


def test_a_start_or_goal_inside_the_margin_leaves_or_enters_it_and_one_inside_a_zone_has_no_path() -> None:
    frame = LocalFrame(*MDRS)
    square_en = [(-10.0, 40.0), (10.0, 40.0), (10.0, 60.0), (-10.0, 60.0)]
    zones = ZoneMap.build(Fence(exclusion_polygons=(tuple(frame.to_ll(*p) for p in square_en),)), MARGIN_M)
    square = Polygon(square_en)
    start_en, goal_en = (0.0, 38.0), (0.0, 62.0)  # 2 m from the square's south and north sides
    assert not zones.clear(zones.frame.to_en(*frame.to_ll(*start_en)))
    path = _path(zones, frame, start_en, goal_en)
    assert path is not None and len(path) > 2
    track = LineString([frame.to_en(*p) for p in path])
    assert not track.intersects(square) and track.distance(square) == pytest.approx(2.0, abs=0.02)
    assert _path(zones, frame, (0.0, 50.0), (0.0, 100.0)) is None  # starting inside the zone


def test_a_concave_inclusion_fence_is_followed_round_its_inner_corner() -> None:
    frame = LocalFrame(*MDRS)
    ell_en = [(0.0, 0.0), (100.0, 0.0), (100.0, 40.0), (40.0, 40.0), (40.0, 100.0), (0.0, 100.0)]
    zones = ZoneMap.build(Fence(inclusion_polygons=(tuple(frame.to_ll(*p) for p in ell_en),)), MARGIN_M)
    path = _path(zones, frame, (90.0, 20.0), (20.0, 90.0))
    assert path is not None and len(path) > 2
    track = LineString([frame.to_en(*p) for p in path])
    ell = Polygon(ell_en)
    assert ell.contains(track) and track.distance(ell.exterior) >= MARGIN_M - 0.02
    assert track.distance(shapely.Point(40.0, 40.0)) == pytest.approx(MARGIN_M, abs=0.15)  # hugs the corner


def test_the_route_keeps_the_mission_and_numbers_its_corners_apart() -> None:
    frame = LocalFrame(*MDRS)
    zones = ZoneMap.build(Fence(exclusion_circles=((frame.to_ll(0.0, 50.0), 10.0),)), MARGIN_M)
    north = frame.to_ll(0.0, 100.0)
    items = [MissionItem(seq=1, command=MAV_CMD_DO_CHANGE_SPEED, param2=0.5),
             MissionItem(seq=2, command=MAV_CMD_NAV_WAYPOINT, lat_deg=north[0], lon_deg=north[1]),
             MissionItem(seq=3, command=MAV_CMD_NAV_RETURN_TO_LAUNCH)]
    route = plan_route(zones, MDRS, None, items, MDRS)
    assert isinstance(route, PlannedRoute) and route.detoured
    seqs = [item.seq for item in route.items]
    assert seqs[0] == 1 and seqs[-1] == 3 and [s for s in seqs if s < CORNER_SEQ_BASE] == [1, 2, 3]
    assert set(route.corner_of.values()) == {2, 3}  # there and back, each leg round the circle
    before_2 = seqs[1:seqs.index(2)]
    assert before_2 and all(route.corner_of[s] == 2 for s in before_2)
    assert [(leg.from_seq, leg.to_seq) for leg in route.legs] == [(None, 2), (2, 3)]
    assert route.length_m == pytest.approx(2 * _disc_detour_m(100.0, 15.0), rel=0.012)


def test_odd_zones_never_stop_the_planner() -> None:
    """Self-intersecting, repeated-vertex and degenerate polygons, zero and huge circles: a path or None, no raise."""
    import random

    rng = random.Random(7)
    frame = LocalFrame(*MDRS)
    for _ in range(150):
        polys = tuple(tuple(frame.to_ll(rng.choice([0.0, rng.uniform(-80, 80)]), rng.uniform(-20, 120))
                            for _ in range(rng.randint(3, 7))) for _ in range(rng.randint(0, 3)))
        circles = tuple((frame.to_ll(rng.uniform(-50, 50), rng.uniform(0, 100)), rng.choice([0.0, 0.5, 12.0, 5e3]))
                        for _ in range(rng.randint(0, 2)))
        inclusion = polys[:1] if rng.random() < 0.3 else ()
        fence = Fence(inclusion_polygons=inclusion, exclusion_polygons=polys[len(inclusion):],
                      exclusion_circles=circles)
        if not fence.present:
            continue
        zones = ZoneMap.build(fence, rng.choice([0.0, 2.0, 5.0]))
        path = zones.path_ll(MDRS, frame.to_ll(rng.uniform(-50, 50), rng.uniform(50, 150)))
        assert path is None or (path[0] == MDRS and len(path) >= 2)
