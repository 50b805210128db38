"""Planning around zones (OA_TYPE 2) on the rover's own program, in lockstep with the simulated world.

The real runtime (vehicle, mission store, ground-station endpoint, base link) drives the SITL world
(physics, the RTK receiver's NMEA, the base stand-in); a pymavlink ground station uploads the fence
and the mission and hears what the vehicle says (tests/failsafe_rig.py). Checked as a person sees
it: the true track keeps the margin from the zone, MISSION_ITEM_REACHED and MISSION_CURRENT name only
the mission's items, POSITION_TARGET_GLOBAL_INT and NAV_CONTROLLER_OUTPUT point at the detour's
corner, and a mission with no path around its zones is refused at arming, with the leg named.
"""

from __future__ import annotations

import math

from pymavlink.dialects.v20 import ardupilotmega as mavlink

from companion.commander import ModeReason
from companion.mission.items import MAV_CMD_NAV_WAYPOINT, Mission, MissionItem
from companion.nav.geo import LocalFrame, haversine_m
from companion.nav.planner import CORNER_SEQ_BASE
from companion.params import RECEIVER_PRESETS
from companion.vehicle import FlightMode
from tests.failsafe_rig import Rig

HOME = (38.40645, -110.79192)
FRAME = LocalFrame(*HOME)
ARM = mavlink.MAV_CMD_COMPONENT_ARM_DISARM
PREARM_BIT = mavlink.MAV_SYS_STATUS_PREARM_CHECK
MARGIN_M = 3.0
# The RTK receiver's estimator settings, as a user sets them for it (sitl.lockstep does the same).
PLANNING = {**RECEIVER_PRESETS["rtk"], "FENCE_ENABLE": 1, "OA_TYPE": 2, "OA_MARGIN_MAX": MARGIN_M}


def _mission(*points_en: tuple[float, float]) -> Mission:
    home = MissionItem(seq=0, command=MAV_CMD_NAV_WAYPOINT, lat_deg=HOME[0], lon_deg=HOME[1])
    items = []
    for seq, (e, n) in enumerate(points_en, start=1):
        lat, lon = FRAME.to_ll(e, n)
        items.append(MissionItem(seq=seq, command=MAV_CMD_NAV_WAYPOINT, lat_deg=lat, lon_deg=lon))
    return Mission(home=home, items=tuple(items))


def _circle(command: int, e_m: float, n_m: float, radius_m: float) -> MissionItem:
    lat, lon = FRAME.to_ll(e_m, n_m)
    return MissionItem(seq=0, command=command, frame=0, param1=radius_m, lat_deg=lat, lon_deg=lon)


def _polygon(command: int, corners_en: list[tuple[float, float]]) -> tuple[MissionItem, ...]:
    return tuple(MissionItem(seq=i, command=command, frame=0, param1=len(corners_en), lat_deg=lat, lon_deg=lon)
                 for i, (lat, lon) in enumerate(FRAME.to_ll(e, n) for e, n in corners_en))


def _of(rig: Rig, kind: str, since_s: float = 0.0) -> list[tuple[float, object]]:
    return [(t, m) for t, m in rig.other if m.get_type() == kind and t >= since_s]


CIRCLE_E, CIRCLE_N, RADIUS_M = 0.5, 22.0, 5.0
# Leg 1 (home to 44 m north) runs through the circle; leg 2 goes 20 m east, clear of it.
MISSION = _mission((0.0, 44.0), (20.0, 44.0))


def test_a_leg_across_an_exclusion_circle_is_driven_around_it_and_the_mission_is_reported_as_uploaded() -> None:
    fence = (_circle(5004, CIRCLE_E, CIRCLE_N, RADIUS_M),)
    centre = FRAME.to_ll(CIRCLE_E, CIRCLE_N)
    with Rig(MISSION, PLANNING, fence=fence, gps_model="rtk") as rig:
        rig.run_until(rig.driving, 90.0, "driving the mission in AUTO")
        route = rig.vehicle.route
        assert route is not None and route.detoured
        assert [i.seq for i in rig.vehicle.mission.items] == [1, 2]  # the stored mission is as uploaded
        corners = route.legs[0].corners_ll
        assert corners and all(route.corner_of[seq] == 1 for seq in route.corner_of)
        least_m = math.inf
        breaches = 0
        targets: set[tuple[int, int]] = set()
        while not rig.vehicle.mission_finished:
            rig.run_for(0.5)
            assert rig.t_s < 200.0, "the mission did not finish"
            least_m = min(least_m, haversine_m(*rig.world.position_ll(), *centre) - RADIUS_M)
            breaches += rig.vehicle.fence_breach is not None
            if rig.vehicle.nav_target_ll is not None and rig.vehicle.current_seq == 1:
                targets.add(tuple(round(v * 1e7) for v in rig.vehicle.nav_target_ll))
        assert breaches == 0
        assert least_m >= MARGIN_M - 0.2, f"the true track came {least_m:.2f} m from the circle"
        assert rig.vehicle.mode == FlightMode.HOLD and rig.vehicle.mode_reason is ModeReason.MISSION_COMPLETE
        reached = [m.seq for _, m in _of(rig, "MISSION_ITEM_REACHED")]
        assert reached == [1, 2], "only the mission's own items are reported, each once"
        assert {m.seq for _, m in _of(rig, "MISSION_CURRENT")} <= {1, 2}
        # The ground station saw the detour: POSITION_TARGET_GLOBAL_INT at each corner, then at waypoint 1.
        corner_ints = {(round(lat * 1e7), round(lon * 1e7)) for lat, lon in corners}
        seen = {(m.lat_int, m.lon_int) for _, m in _of(rig, "POSITION_TARGET_GLOBAL_INT")}
        assert corner_ints <= seen and corner_ints <= targets
        wp1 = MISSION.items[0]
        assert (round(wp1.lat_deg * 1e7), round(wp1.lon_deg * 1e7)) in seen


def test_nav_controller_output_points_at_the_detours_current_corner() -> None:
    fence = (_circle(5004, CIRCLE_E, CIRCLE_N, RADIUS_M),)
    with Rig(MISSION, PLANNING, fence=fence, gps_model="rtk") as rig:
        rig.run_until(rig.driving, 90.0, "driving the mission in AUTO")
        first_corner = rig.vehicle.route.legs[0].corners_ll[0]
        rig.run_for(3.0)
        since = rig.t_s - 1.0
        (t_nav, nav), *_ = _of(rig, "NAV_CONTROLLER_OUTPUT", since)
        (_, target), *_ = _of(rig, "POSITION_TARGET_GLOBAL_INT", since)
        assert (target.lat_int, target.lon_int) == (round(first_corner[0] * 1e7), round(first_corner[1] * 1e7))
        here = rig.world.position_ll()
        assert abs(nav.wp_dist - haversine_m(*here, *first_corner)) < 2.0  # metres to the corner, not to wp 1
        assert haversine_m(*here, *FRAME.to_ll(0.0, 44.0)) - nav.wp_dist > 10.0


def test_no_path_around_the_zones_is_refused_at_arming_with_the_leg_named() -> None:
    inclusion = _polygon(5001, [(-30.0, -10.0), (30.0, -10.0), (30.0, 60.0), (-30.0, 60.0)])
    wall = _polygon(5002, [(-40.0, 20.0), (40.0, 20.0), (40.0, 26.0), (-40.0, 26.0)])
    with Rig(MISSION, PLANNING, fence=inclusion + wall, start=False) as rig:
        rig.run_until(lambda: bool(rig.sys_status) and rig.last_sys_status().onboard_control_sensors_health
                      & PREARM_BIT, 60.0, "pre-arm checks passing")
        rig.set_mode(FlightMode.AUTO)
        rig.run_for(0.5)
        since = rig.t_s
        rig.arm()
        rig.run_for(0.5)
        assert rig.acks_of(ARM, since) == [mavlink.MAV_RESULT_DENIED]
        assert rig.said("Leg rover->1: no path round exclusion polygon 1", since)
        assert not rig.vehicle.armed


def test_a_new_fence_with_no_path_while_driving_holds_the_rover_and_names_the_leg() -> None:
    from sitl.lockstep_gcs import Phase, _Upload

    with Rig(MISSION, PLANNING, fence=(_circle(5004, 30.0, 60.0, 4.0),), gps_model="rtk") as rig:
        rig.run_until(rig.driving, 90.0, "driving the mission in AUTO")
        rig.run_for(2.0)
        assert rig.vehicle.route is not None and not rig.vehicle.route.detoured
        wall = _polygon(5002, [(-40.0, 30.0), (40.0, 30.0), (40.0, 36.0), (-40.0, 36.0)])
        inclusion = _polygon(5001, [(-30.0, -10.0), (30.0, -10.0), (30.0, 60.0), (-30.0, 60.0)])
        items = [MissionItem(seq=i, command=m.command, frame=m.frame, param1=m.param1, lat_deg=m.lat_deg,
                             lon_deg=m.lon_deg) for i, m in enumerate(inclusion + wall)]
        rig.gcs._uploads.append(_Upload(mavlink.MAV_MISSION_TYPE_FENCE, items))
        rig.gcs.phase = Phase.UPLOAD
        since = rig.t_s
        rig.run_until(lambda: rig.vehicle.mode == FlightMode.HOLD, 15.0, "HOLD after the new fence")
        assert rig.vehicle.mode_reason is ModeReason.LEGS_CROSS_FENCE and rig.vehicle.armed
        assert rig.said("Leg rover->1: no path round exclusion polygon 1", since)
        rig.run_for(3.0)
        assert rig.world.speed_mps < 0.05


def test_a_corner_seq_is_never_a_mission_seq() -> None:
    assert CORNER_SEQ_BASE > 0xFFFF  # MAVLink's mission seq is 16 bits


def test_the_sim_report_scores_the_zones_and_the_straight_legs_break_them() -> None:
    """sim's fence_breaches, fence_min_clearance_m and planned_path_ratio, planned and straight (the baseline)."""
    from companion.mission.plan_zones import PlanZones
    from sitl.lockstep import run_sim

    zones = PlanZones(fence=(_circle(5004, CIRCLE_E, CIRCLE_N, RADIUS_M),))
    planned = run_sim(MISSION, zones=zones, seed=1, gps_model="rtk",
                      param_values={"FENCE_ENABLE": 1, "OA_TYPE": 2, "OA_MARGIN_MAX": MARGIN_M})
    report = planned.report
    assert report["reached"] and report["fence_breaches"] == 0
    assert report["fence_min_clearance_m"] >= MARGIN_M - 0.2
    assert 1.0 <= report["shortest_path_m"] / (44.0 + 20.0) <= 1.1  # a detour: longer than the straight legs
    assert 0.95 <= report["planned_path_ratio"] <= 1.10
    assert planned.track.route_en and planned.track.zones_en
    straight = run_sim(MISSION, zones=zones, seed=1, gps_model="rtk", record_track=False,
                       param_values={"FENCE_ENABLE": 0, "OA_TYPE": 0}).report
    assert straight["reached"] and straight["fence_breaches"] > 50
    assert straight["fence_min_clearance_m"] < -RADIUS_M + 1.0  # through the middle of the circle
    assert straight["planned_path_ratio"] < 1.0
