"""Smooth corners (CORNER_TYPE 1): the arc's geometry, the follower on it, and the rover's program on a course.

The geometry: the arc is tangent to both legs at its ends, its curvature is within what the rover can
turn at the speed it is driven, and it passes closest to the waypoint at its middle, within the
acceptance radius. The follower: the waypoint is reached once, at that closest approach, and the next
leg is current from there. The program (lockstep, RTK so the receiver's bias does not hide the
follower): on purbachal_square's 90-degree corners driven through (WP_PIVOT_ANGLE 0) the arc has less
cross-track error in the corner zones than the step, reaches every waypoint and completes as the step
does, and no later.
"""

from __future__ import annotations

import math
from dataclasses import replace
from pathlib import Path

import pytest

from companion.cli import bundled_course
from companion.mission.items import MAV_CMD_NAV_WAYPOINT, Mission, MissionItem
from companion.mission.plan_files import load_mission
from companion.mission.plan_zones import load_plan_zones
from companion.nav.corner import APEX_FRACTION, min_radius_m, path_offset_m, plan_arc
from companion.nav.estimator import Pose
from companion.nav.follower import ARC_MARGIN_DUTY, CornerShape, FollowerConfig, LegFollower, build_legs
from companion.nav.geo import LegGeometry, LocalFrame, wrap_180_deg
from companion.params import PARAM_DEFS, markdown_table
from sitl.lockstep import run_sim

HOME = (23.8223, 90.4254)
FRAME = LocalFrame(*HOME)
CFG = FollowerConfig()
NO_PIVOTS = FollowerConfig(pivot_angle_deg=180.0)  # WP_PIVOT_ANGLE 0: every corner is driven through
R_MIN = min_radius_m(CFG.full_speed_mps, CFG.limits.min_duty, CFG.corner_turn_rate_dps, CFG.corner_turn_ff,
                     ARC_MARGIN_DUTY)


def _legs_turning(turn_deg: float, length_m: float = 40.0) -> tuple[LegGeometry, LegGeometry]:
    """North for ``length_m``, then ``turn_deg`` (positive: right) for ``length_m``."""
    out = math.radians(turn_deg)
    return (LegGeometry(0.0, 0.0, 0.0, length_m),
            LegGeometry(0.0, length_m, length_m * math.sin(out), length_m + length_m * math.cos(out)))


@pytest.mark.parametrize("turn_deg", [-120.0, -90.0, -45.0, 10.0, 30.0, 60.0, 90.0, 129.0])
def test_the_arc_is_tangent_to_both_legs_and_passes_closest_at_its_middle(turn_deg: float) -> None:
    leg_in, leg_out = _legs_turning(turn_deg)
    arc = plan_arc(leg_in, leg_out, APEX_FRACTION * 2.0, R_MIN)
    assert arc is not None
    # Tangent continuity: each end lies on its leg, heading along it.
    entry, exit_ = arc.point_at(0.0), arc.point_at(arc.length_m)
    assert leg_in.project(*entry)[1] == pytest.approx(0.0, abs=1e-9)
    assert leg_out.project(*exit_)[1] == pytest.approx(0.0, abs=1e-9)
    assert wrap_180_deg(arc.tangent_bearing_at(0.0) - leg_in.bearing_deg) == pytest.approx(0.0, abs=1e-9)
    assert wrap_180_deg(arc.tangent_bearing_at(arc.length_m) - leg_out.bearing_deg) == pytest.approx(0.0, abs=1e-9)
    assert leg_in.project(*entry)[0] == pytest.approx(leg_in.length_m - arc.tangent_m)
    assert leg_out.project(*exit_)[0] == pytest.approx(arc.tangent_m)
    # Both tangent points within the nearer half of each leg, so a chain of corners never overlaps.
    assert arc.tangent_m <= 0.5 * min(leg_in.length_m, leg_out.length_m) + 1e-9
    # The closest approach to the waypoint: the arc's middle, within 0.8 x the acceptance radius.
    samples = [arc.point_at(arc.length_m * k / 400) for k in range(401)]
    dists = [math.hypot(e - 0.0, n - 40.0) for e, n in samples]
    closest = min(range(len(dists)), key=dists.__getitem__)
    assert closest == pytest.approx(200, abs=1)
    assert dists[closest] == pytest.approx(arc.apex_m, abs=1e-6)
    assert arc.apex_m <= APEX_FRACTION * 2.0 + 1e-9
    # A point beside the arc projects back to its place and offset (positive to the right of travel).
    s, d = 0.3 * arc.length_m, 0.25
    e, n = arc.point_at(s)
    h = math.radians(arc.tangent_bearing_at(s))
    p = arc.project(e + d * math.cos(h), n - d * math.sin(h))
    assert p.s_m == pytest.approx(s, abs=1e-9) and p.cross_m == pytest.approx(d, abs=1e-9)


@pytest.mark.parametrize("turn_deg", [20.0, 60.0, 90.0, 129.0])
def test_the_arc_is_driven_within_the_rovers_turn_and_wheel_limits(turn_deg: float) -> None:
    leg_in, leg_out = _legs_turning(turn_deg)
    arc = plan_arc(leg_in, leg_out, APEX_FRACTION * 2.0, R_MIN)
    assert arc is not None and arc.radius_m >= R_MIN
    f = LegFollower(build_legs(_mission([(0, 40), (40 * math.sin(math.radians(turn_deg)),
                                                  40 + 40 * math.cos(math.radians(turn_deg)))]), FRAME, CFG))
    v = f.arc_speed_mps(arc, CFG.cruise_speed_mps)
    turn_rate_dps = math.degrees(v * abs(arc.curvature_per_m))
    assert turn_rate_dps <= CFG.corner_turn_rate_dps + 1e-9
    assert v * v * abs(arc.curvature_per_m) <= 9.80665 * CFG.turn_max_g
    base = v / CFG.full_speed_mps
    turn = CFG.corner_turn_ff * v * abs(arc.curvature_per_m)
    assert base + turn <= CFG.limits.max_duty - ARC_MARGIN_DUTY + 1e-9  # the outer side, with the PID's margin
    assert base - turn >= CFG.limits.min_duty  # the inner side still drives forward


def test_a_corner_too_sharp_for_an_arc_within_the_radius_stays_a_step() -> None:
    leg_in, leg_out = _legs_turning(165.0)
    assert plan_arc(leg_in, leg_out, APEX_FRACTION * 2.0, R_MIN) is None
    # ... and with a larger acceptance radius it can be driven on an arc.
    assert plan_arc(leg_in, leg_out, APEX_FRACTION * 12.0, R_MIN) is not None
    assert plan_arc(*_legs_turning(1.0), APEX_FRACTION * 2.0, R_MIN) is None  # straight enough to be one line


@pytest.mark.parametrize("turn_deg", [30.0, 57.0, 90.0])
def test_corner_cut_bounds_the_closest_approach_and_the_rover_slows_for_it(turn_deg: float) -> None:
    """CORNER_CUT: the arc passes no farther inside the waypoint than asked, down to the rover's smallest
    arc, and is driven as slowly as that arc needs; 0 leaves the tightest arc at the leg's speed."""
    out = math.radians(turn_deg)
    mission = _mission([(0, 40), (40 * math.sin(out), 40 + 40 * math.cos(out))])
    free_cfg = replace(NO_PIVOTS, corner_cut_m=0.0)
    free_follower = LegFollower(build_legs(mission, FRAME, free_cfg), free_cfg)
    free = free_follower.arc_after(0)
    assert free is not None
    free_speed_mps = free_follower.arc_speed_mps(free, CFG.cruise_speed_mps)
    if turn_deg < 60.0:  # a sharper corner's arc is bounded by 0.8 x WP_RADIUS, and slower already
        assert free_speed_mps == pytest.approx(CFG.cruise_speed_mps)
    smallest_apex_m = R_MIN * (1.0 / math.cos(out / 2.0) - 1.0)
    for cut_m in (0.5 * free.apex_m, 0.05):
        cfg = replace(NO_PIVOTS, corner_cut_m=cut_m)
        f = LegFollower(build_legs(mission, FRAME, cfg), cfg)
        arc = f.arc_after(0)
        assert arc is not None and arc.radius_m >= R_MIN - 1e-9
        assert arc.apex_m <= max(cut_m, smallest_apex_m) + 1e-9
        assert arc.apex_m == pytest.approx(max(cut_m, smallest_apex_m))  # no tighter than it must be
        assert f.arc_speed_mps(arc, CFG.cruise_speed_mps) < 0.99 * free_speed_mps


def _mission(points_en: list[tuple[float, float]]) -> Mission:
    items = tuple(MissionItem(seq=i, command=MAV_CMD_NAV_WAYPOINT, lat_deg=FRAME.to_ll(e, n)[0],
                              lon_deg=FRAME.to_ll(e, n)[1]) for i, (e, n) in enumerate(points_en, start=1))
    return Mission(home=MissionItem(seq=0, command=16, lat_deg=HOME[0], lon_deg=HOME[1]), items=items)


def _pose(e: float, n: float, heading_deg: float, speed: float = 0.7) -> Pose:
    h = math.radians(heading_deg)
    return Pose(0.0, e, n, speed * math.sin(h), speed * math.cos(h), heading_deg, 0.05, True)


@pytest.mark.parametrize("cut_m", [0.0, 0.3])
def test_the_waypoint_is_reached_once_where_the_arc_passes_closest(cut_m: float) -> None:
    """Poses on the planned arc: the corner's waypoint is reached at the arc's middle (the next leg is
    current from there), the steering turns right all along the arc, and the cross-track is the arc's.
    Also for an arc that starts inside the acceptance radius (CORNER_CUT 0.3 m: radius 1.1 m)."""
    cfg = replace(NO_PIVOTS, corner_cut_m=cut_m)
    f = LegFollower(build_legs(_mission([(0, 40), (40, 40), (40, 0)]), FRAME, cfg), cfg)
    f.update(_pose(0.0, 0.0, 0.0), 0.0)
    arc = f.arc_after(0)
    assert arc is not None and arc.turn_deg == pytest.approx(90.0)
    assert (arc.tangent_m < cfg.wp_radius_m) == (cut_m > 0.0)
    reached, t = [], 0.0
    # The feed-forward looks the motor lag ahead: it ends that far before the arc's end.
    ff_ends_k = 100 * (1.0 - 0.7 * NO_PIVOTS.stop_lead_s / arc.length_m)
    for k in range(-20, 121):
        s = arc.length_m * k / 100
        if s < 0:
            e, n, hdg = 0.0, 40.0 - arc.tangent_m + s, 0.0
        else:
            (e, n), hdg = arc.point_at(s), arc.tangent_bearing_at(s)
        t += 0.05
        out = f.update(_pose(e, n, hdg), t)
        if out.reached_seq is not None:
            reached.append((k, out.reached_seq, f.leg_index))
        if 5 <= k < ff_ends_k - 1:  # on the arc, past the feed-forward's lead in
            assert out.xtrack_m == pytest.approx(0.0, abs=1e-6)
            assert out.setpoint.compensation < 0.0  # right side slower: turning right
    assert len(reached) == 1 and reached[0][1:] == (1, 1)  # seq 1 reached, leg 1 (seq 2) current
    assert 50 <= reached[0][0] <= 51  # at the arc's middle (within a sample): its closest approach


def test_the_arc_cross_track_drives_back_onto_the_arc() -> None:
    f = LegFollower(build_legs(_mission([(0, 40), (40, 40), (40, 0)]), FRAME, NO_PIVOTS), NO_PIVOTS)
    f.update(_pose(0.0, 0.0, 0.0), 0.0)
    arc = f.arc_after(0)
    f.update(_pose(0.0, 40.0 - arc.tangent_m - 0.01, 0.0), 0.05)
    e, n = arc.point_at(arc.length_m * 0.3)
    h = arc.tangent_bearing_at(arc.length_m * 0.3)
    inside = f.update(_pose(e + 0.3 * math.cos(math.radians(h)), n - 0.3 * math.sin(math.radians(h)), h), 0.1)
    f2 = LegFollower(build_legs(_mission([(0, 40), (40, 40), (40, 0)]), FRAME, NO_PIVOTS), NO_PIVOTS)
    f2.update(_pose(0.0, 0.0, 0.0), 0.0)
    f2.update(_pose(0.0, 40.0 - arc.tangent_m - 0.01, 0.0), 0.05)
    outside = f2.update(_pose(e - 0.3 * math.cos(math.radians(h)), n + 0.3 * math.sin(math.radians(h)), h), 0.1)
    assert inside.xtrack_m == pytest.approx(0.3, abs=1e-6) and outside.xtrack_m == pytest.approx(-0.3, abs=1e-6)
    # Right of the arc (inside the right turn) turns less right than on the arc, left of it more.
    assert inside.setpoint.compensation > outside.setpoint.compensation


def test_a_chain_of_short_legs_gets_arcs_that_do_not_overlap() -> None:
    """A detour replaces a leg by a chain of legs (companion.nav.planner): every corner of the chain
    gets its own arc, each within the nearer half of its legs, and the planned path is continuous."""
    points = [(0, 12), (6, 20), (14, 22), (22, 18), (26, 30)]
    f = LegFollower(build_legs(_mission(points), FRAME, NO_PIVOTS), NO_PIVOTS)
    f.update(_pose(0.0, 0.0, 0.0), 0.0)
    arcs = f.planned_arcs()
    assert all(a is not None for a in arcs[:-1]) and arcs[-1] is None  # the last waypoint is a stop
    geoms = [leg.geometry for leg in f.legs]
    for i in range(len(geoms) - 1):
        assert arcs[i - 1 if i else 0] is not None
        used = arcs[i].tangent_m + (arcs[i - 1].tangent_m if i > 0 else 0.0)
        assert used <= geoms[i].length_m + 1e-9
        # Where one piece ends the next begins: the arc's ends are on the path.
        for s in (0.0, arcs[i].length_m):
            assert abs(path_offset_m(geoms, arcs, i, *arcs[i].point_at(s))) < 1e-9


@pytest.mark.parametrize("param", ["CORNER_TYPE", "CORNER_FF", "ATC_TURN_MAX_G", "CORNER_CUT"])
def test_the_corner_parameters_are_documented(param: str) -> None:
    doc = (Path(__file__).resolve().parent.parent / "docs" / "parameters.md").read_text(encoding="utf-8")
    d = next(d for d in PARAM_DEFS if d.name == param)
    assert markdown_table([d]).splitlines()[2] in doc  # its row of the generated table, as it is now
    nav = (Path(__file__).resolve().parent.parent / "docs" / "navigation.md").read_text(encoding="utf-8")
    assert param in nav


def _run(corner_type: CornerShape, seed: int) -> dict:
    plan = bundled_course("purbachal_square.plan")
    return run_sim(load_mission(plan), zones=load_plan_zones(plan), seed=seed, gps_model="rtk", record_track=False,
                   param_values={"WP_PIVOT_ANGLE": 0.0, "CORNER_TYPE": float(corner_type), "CORNER_CUT": 0.0}).report


@pytest.mark.parametrize("seed", [3])
def test_on_the_rovers_program_the_arc_tracks_corners_better_than_the_step(seed: int) -> None:
    """The arc as large as 0.8 x WP_RADIUS allows (CORNER_CUT 0): a tighter one is slower than the step
    at these 90-degree corners (docs/benchmarks.md)."""
    step, arc = _run(CornerShape.STEP, seed), _run(CornerShape.ARC, seed)
    for r in (step, arc):
        assert r["end_reason"] == "completed" and r["corners"] == 3
        assert all(w["arrival_error_m"] is not None for w in r["waypoints"])  # every waypoint reached
    # The ground station sees the same mission progress: MISSION_ITEM_REACHED for every item, in order,
    # and the same MISSION_CURRENT changes.
    reached = [seq for _, seq in arc["gcs_items_reached"]]
    assert reached == [seq for _, seq in step["gcs_items_reached"]] and reached == sorted(set(reached))
    assert len(reached) == len(arc["waypoints"])
    assert [seq for _, seq in arc["gcs_mission_current"]] == [seq for _, seq in step["gcs_mission_current"]]
    # Against the path each planned, in the corner zones: the arc's error is well below the step's.
    assert arc["corner_control_xtrack_rms_m"] < 0.6 * step["corner_control_xtrack_rms_m"]
    assert arc["corner_xtrack_rms_m"] < 0.6 * step["corner_xtrack_rms_m"]
    assert arc["corner_overshoot_max_m"] < step["corner_overshoot_max_m"]
    # Each corner reached within the acceptance radius (2 m), at the arc's closest approach.
    assert all(w["arrival_error_m"] <= 2.0 for w in arc["waypoints"][:-1])
    assert arc["corner_control_min_dist_max_m"] <= 2.0
    assert arc["mission_time_s"] < step["mission_time_s"]
    assert arc["control_stop_error_m"] < 0.15


def test_a_detour_around_a_zone_gets_arcs_at_its_corners_that_keep_the_margin() -> None:
    """OA_TYPE 2 replaces a leg across an exclusion circle by a chain of legs around it (companion.nav.planner):
    every detour corner is driven on an arc, and the arcs keep the margin from the zone, less 0.2 m."""
    from companion.nav.fence import Fence
    from companion.nav.planner import CORNER_SEQ_BASE
    from companion.params import Params, estimator_config_from, follower_config_from
    from companion.vehicle import ACCEPTED, BaseState, FlightMode, Vehicle

    margin_m, centre_en, radius_m = 3.0, (0.5, 22.0), 5.0
    p = Params(values={"FENCE_ENABLE": 1, "OA_TYPE": 2, "OA_MARGIN_MAX": margin_m})
    v = Vehicle(p, follower_config_from(p), estimator_config_from(p), mission=_mission([(0.0, 44.0), (20.0, 44.0)]))
    v.set_fence(Fence(exclusion_circles=((FRAME.to_ll(*centre_en), radius_m),)))
    t = 0.0
    for k in range(60):  # 3 s of compass, fixes at home, base and ground station
        t = k * 0.05
        v.on_compass(0.0, t)
        if k % 4 == 0:
            v.on_gps(HOME[0], HOME[1], 0.0, 0.0, True, t)
        v.on_gcs_heartbeat(t)
        v.on_base(BaseState(connected=True), t)
        v.step(t)
    assert v.arm(t).code == ACCEPTED and v.set_mode(int(FlightMode.AUTO), t).code == ACCEPTED
    follower = v.follower
    assert isinstance(follower, LegFollower)
    corners = [i for i, leg in enumerate(follower.legs) if leg.seq >= CORNER_SEQ_BASE]
    assert corners  # the leg was replaced by a chain around the circle
    arcs = follower.planned_arcs()
    for i in corners:
        arc = arcs[i]
        assert arc is not None, f"detour corner {i} has no arc"
        clearance_m = min(math.hypot(e - centre_en[0], n - centre_en[1]) - radius_m
                          for e, n in (arc.point_at(arc.length_m * k / 50) for k in range(51)))
        assert clearance_m >= margin_m - 0.2


def test_the_legs_score_leaves_out_every_corner_zone_whatever_the_follower_does_there() -> None:
    """sitl.corner_score.outside_corner_zones: one rule for every follower, set by the mission alone."""
    from sitl.corner_score import CORNER_ZONE_M, outside_corner_zones

    sharp = build_legs(_mission([(0, 40), (40, 40), (40, 0)]), FRAME, CFG)  # 90-degree corners: pivots
    gentle = build_legs(_mission([(0, 40), (40, 40), (40, 0)]), FRAME, NO_PIVOTS)  # driven through
    for legs in (sharp, gentle):
        assert outside_corner_zones(legs, 0, (0.0, 20.0))  # mid-leg
        assert not outside_corner_zones(legs, 0, (0.0, 40.0 - CORNER_ZONE_M + 0.1))  # before the corner
        assert not outside_corner_zones(legs, 1, (CORNER_ZONE_M - 0.1, 40.0))  # after it, on the next leg
        assert outside_corner_zones(legs, 1, (CORNER_ZONE_M + 0.1, 40.0))
        assert outside_corner_zones(legs, 0, (0.0, 0.5))  # home is not a corner
        assert outside_corner_zones(legs, 2, (40.0, 0.5))  # nor the last waypoint: the approach to the stop counts


def test_an_arc_that_cuts_a_corner_by_design_is_not_scored_against_the_straight_legs() -> None:
    """Whole-run cross-track: tromso_high_lat with RTK, ours on its arcs, the largest it drives at the legs'
    speed (CORNER_CUT 0). Against the straight legs the arcs' cut of each gentle corner (0.55 m) shows in
    ``control_xtrack_rms_m``; the legs' score, out of the corner zones, is the line-holding alone, and no
    run of ours leaves it empty."""
    plan = bundled_course("tromso_high_lat.plan")
    r = run_sim(load_mission(plan), zones=load_plan_zones(plan), seed=5, gps_model="rtk", record_track=False,
                param_values={"CORNER_CUT": 0.0}).report
    assert r["end_reason"] == "completed" and r["corners"] >= 1
    assert 0.0 < r["control_legs_xtrack_rms_m"] < 0.75 * r["control_xtrack_rms_m"]
    assert 0.0 < r["legs_xtrack_rms_m"] < r["xtrack_rms_m"]


@pytest.mark.parametrize("turn_deg", [30.0, 57.0, -57.0])
def test_the_arc_is_the_tightest_the_rover_drives_at_the_legs_speed(turn_deg: float) -> None:
    """Without CORNER_CUT a gentle corner is cut no more than the rover's limits make it: its arc is
    driven at the leg's full speed, and any tighter arc would have to be driven slower."""
    cfg = replace(NO_PIVOTS, corner_cut_m=0.0)
    f = LegFollower(build_legs(_mission([(0, 40), (40 * math.sin(math.radians(turn_deg)),
                                                  40 + 40 * math.cos(math.radians(turn_deg)))]), FRAME, cfg), cfg)
    arc = f.arc_after(0)
    assert arc is not None
    cruise = f.legs[0].speed_mps
    assert f.arc_speed_mps(arc, cruise) == pytest.approx(cruise)
    tighter = plan_arc(f.legs[0].geometry, f.legs[1].geometry, APEX_FRACTION * 2.0, R_MIN, 0.95 * arc.radius_m)
    assert tighter is not None and f.arc_speed_mps(tighter, cruise) < cruise - 1e-3
    # The largest arc the acceptance radius allows would cut the corner much deeper, at the same speed.
    widest = plan_arc(f.legs[0].geometry, f.legs[1].geometry, APEX_FRACTION * 2.0, R_MIN)
    assert widest is not None and widest.apex_m >= 2.0 * arc.apex_m
    assert widest.apex_m == pytest.approx(APEX_FRACTION * 2.0)


def test_a_slower_leg_gets_a_tighter_arc() -> None:
    """The arc follows the speed it is driven at: a DO_CHANGE_SPEED sent as a command replans the corner."""
    f = LegFollower(build_legs(_mission([(0, 40), (40 * math.sin(1.0), 40 + 40 * math.cos(1.0))]), FRAME, NO_PIVOTS),
                    NO_PIVOTS)
    fast = f.arc_after(0)
    f.speed_override_mps = 0.4
    slow = f.arc_after(0)
    assert fast is not None and slow is not None and slow.radius_m < 0.7 * fast.radius_m
    assert f.arc_speed_mps(slow, 0.4) == pytest.approx(0.4)
