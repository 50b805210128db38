"""The peer followers: PX4's pure pursuit and ArduPilot's L1, against their published equations.

Geometry cases are worked by hand (the numbers in the comments), so a change to the lookahead
selection, L1's clamps or the pivot hysteresis fails here. The end-to-end test drives a bundled
course in the lockstep simulator with the follower chosen as a user chooses it: a PARAM_SET of
NAV_FOLLOWER from the ground station before the upload.
"""

from __future__ import annotations

import math

import pytest

from companion.cli import bundled_course
from companion.mission.items import MAV_CMD_NAV_WAYPOINT, Mission, MissionItem
from companion.mission.plan_files import load_mission
from companion.nav.estimator import Pose
from companion.nav.follower import FollowerConfig, Mode
from companion.nav.followers import FollowerKind, make_follower, retune
from companion.nav.geo import LocalFrame
from companion.nav.l1 import (
    L1Follower,
    L1Rule,
    integrate_xtrack,
    l1_config_from,
    l1_lateral_accel,
    pivot_active,
)
from companion.nav.mixer import Drive, MixerLimits, Pivot, to_duty, turn_rate_drive, turn_rate_pivot
from companion.nav.pure_pursuit import (
    AimRule,
    DriveState,
    PurePursuitFollower,
    aim_point,
    lookahead_m,
    max_speed_from_distance,
    next_drive_state,
    pure_pursuit_config_from,
)
from companion.params import Params
from sitl.lockstep import run_sim

PREV, WP = (0.0, 0.0), (0.0, 10.0)  # a 10 m leg due north


# ----- PX4 pure pursuit ---------------------------------------------------------------------------
def test_lookahead_is_the_gain_times_the_speed_within_its_bounds() -> None:
    assert lookahead_m(1.0, 0.75, 1.0, 10.0) == 1.0  # 0.75 m below the minimum
    assert lookahead_m(1.0, 5.0, 1.0, 10.0) == 5.0
    assert lookahead_m(2.0, -8.0, 1.0, 10.0) == 10.0  # |speed|, capped


def test_the_lookahead_circle_meets_the_leg_ahead_of_the_closest_point() -> None:
    # 1 m right of the leg, 2 m along: e = 1, L = 1.5, so the point is sqrt(1.5^2 - 1^2) = 1.1180 m further on.
    rule, point = aim_point(PREV, WP, (1.0, 2.0), 1.5)
    assert rule is AimRule.INTERSECTION
    assert point == pytest.approx((0.0, 2.0 + math.sqrt(1.25)))


def test_beyond_the_lookahead_it_aims_at_the_closest_point_or_the_previous_waypoint() -> None:
    rule, point = aim_point(PREV, WP, (3.0, 2.0), 1.5)  # e = 3 > L beside the leg
    assert rule is AimRule.CLOSEST and point == pytest.approx((0.0, 2.0))
    rule, point = aim_point(PREV, WP, (3.0, -2.0), 1.5)  # e = 3 > L, behind the leg's start
    assert rule is AimRule.PREVIOUS and point == PREV


def test_near_or_past_the_waypoint_it_aims_at_the_waypoint() -> None:
    assert aim_point(PREV, WP, (0.5, 9.5), 1.5) == (AimRule.WAYPOINT, WP)  # 0.71 m away, L 1.5
    assert aim_point(PREV, WP, (0.2, 12.0), 1.5) == (AimRule.WAYPOINT, WP)  # s = 12 > 10: past the end
    assert aim_point(WP, WP, (3.0, 3.0), 1.5) == (AimRule.WAYPOINT, WP)  # a leg of no length


def test_the_approach_speed_lets_the_rover_stop_at_the_waypoint() -> None:
    # j 0.5, a 0.25: b = 4 a^2 / j = 0.5; at 2 m, v = (-0.5 + sqrt(0.25 + 8 x 0.25 x 2)) / 2 = 0.7808 m/s.
    assert max_speed_from_distance(0.5, 0.25, 2.0, 0.0) == pytest.approx(0.5 * (-0.5 + math.sqrt(4.25)))
    assert max_speed_from_distance(0.5, 0.25, 0.0, 0.0) == 0.0
    assert max_speed_from_distance(0.5, 0.25, 0.0, 0.6) == pytest.approx(0.6)  # never below the end speed


def test_spot_turns_start_above_drv_trn_and_end_below_trn_drv() -> None:
    drv_trn, trn_drv = math.radians(10.0), math.radians(5.0)
    assert next_drive_state(DriveState.DRIVING, math.radians(9.0), drv_trn, trn_drv) is DriveState.DRIVING
    assert next_drive_state(DriveState.DRIVING, math.radians(-11.0), drv_trn, trn_drv) is DriveState.SPOT_TURNING
    # between the two thresholds each state stays as it is (the hysteresis)
    assert next_drive_state(DriveState.SPOT_TURNING, math.radians(7.0), drv_trn, trn_drv) is DriveState.SPOT_TURNING
    assert next_drive_state(DriveState.SPOT_TURNING, math.radians(4.0), drv_trn, trn_drv) is DriveState.DRIVING


# ----- ArduPilot L1 -------------------------------------------------------------------------------
# With zeta 0.75 and T 6 s at 1 m/s: L1 = zeta T V / pi = 1.4324 m, K V^2 / L1 = 4 zeta pi V / T = pi / 2.
L1_ARGS = dict(period_s=6.0, damping=0.75)


def test_on_the_line_heading_along_it_l1_asks_for_no_turn() -> None:
    r = l1_lateral_accel(PREV, WP, (0.0, 3.0), (0.0, 1.0), 0.0, **L1_ARGS)
    assert r.rule is L1Rule.ON_LEG and r.l1_dist_m == pytest.approx(4.5 / math.pi)
    assert r.lat_accel_mps2 == pytest.approx(0.0)


def test_half_a_metre_right_of_the_line_l1_turns_left_by_the_published_law() -> None:
    r = l1_lateral_accel(PREV, WP, (0.5, 3.0), (0.0, 1.0), 0.0, **L1_ARGS)
    sine_nu1 = 0.5 / (4.5 / math.pi)  # 0.34907
    assert r.nu1_rad == pytest.approx(-math.asin(sine_nu1))
    assert r.lat_accel_mps2 == pytest.approx(-math.pi / 2 * sine_nu1)  # -0.5483 m/s^2: to the left


def test_nu1_is_clamped_at_45_degrees_and_nu_at_90() -> None:
    far = l1_lateral_accel(PREV, WP, (5.0, 3.0), (0.0, 1.0), 0.0, **L1_ARGS)  # xtrack / L1 = 3.5 -> 0.7071
    assert far.nu1_rad == pytest.approx(-math.asin(0.7071))
    assert far.lat_accel_mps2 == pytest.approx(-math.pi / 2 * 0.7071, rel=1e-4)
    # heading 80 degrees right of the leg as well: Nu = -45 - 80 degrees, clamped to -90
    v = (math.sin(math.radians(80.0)), math.cos(math.radians(80.0)))
    both = l1_lateral_accel(PREV, WP, (5.0, 3.0), v, 80.0, **L1_ARGS)
    assert both.nu_rad == pytest.approx(-math.pi / 2)
    assert both.lat_accel_mps2 == pytest.approx(-math.pi / 2)


def test_standing_still_l1_uses_the_floor_speed_along_the_compass_heading() -> None:
    r = l1_lateral_accel(PREV, WP, (0.5, 3.0), (0.0, 0.0), 0.0, **L1_ARGS)
    assert r.speed_mps == 0.1 and r.l1_dist_m == pytest.approx(0.45 / math.pi)


def test_behind_the_start_or_past_the_end_l1_steers_at_that_end() -> None:
    behind = l1_lateral_accel(PREV, WP, (0.0, -5.0), (1.0, 0.0), 90.0, **L1_ARGS)  # heading east, start north
    assert behind.rule is L1Rule.TO_START and behind.nu_rad == pytest.approx(-math.pi / 2)  # turn left to it
    # 14 > 10 + 3 s x 1 m/s past the end, a little left of the line: the waypoint is 172.9 degrees to the right
    past = l1_lateral_accel(PREV, WP, (-0.5, 14.0), (0.0, 1.0), 0.0, **L1_ARGS)
    assert past.rule is L1Rule.PAST_END and past.nu_rad == pytest.approx(math.pi / 2)  # clamped: turn back


def test_the_cross_track_integrator_works_only_near_the_line_and_is_bounded() -> None:
    assert integrate_xtrack(0.0, 0.05, 0.02, 0.1) == pytest.approx(1e-4)
    assert integrate_xtrack(0.01, math.radians(6.0), 0.02, 0.1) == 0.01  # |Nu1| above 5 degrees: frozen
    assert integrate_xtrack(0.0999, 0.08, 0.02, 100.0) == 0.1
    assert integrate_xtrack(0.05, 0.01, 0.0, 0.1) == 0.0  # NAVL1_XTRACK_I 0 empties it
    # stepped before it is added, as AP_L1_Control does
    r = l1_lateral_accel(PREV, WP, (0.01, 3.0), (0.0, 1.0), 0.0, **L1_ARGS, xtrack_i_rad=0.0,
                         xtrack_i_gain=0.02, dt_s=1.0)
    assert r.xtrack_i_rad == pytest.approx(0.02 * r.nu1_rad)
    assert r.nu_rad == pytest.approx(r.nu1_rad + r.xtrack_i_rad)


def test_rover_pivots_above_wp_pivot_angle_until_within_5_degrees() -> None:
    assert not pivot_active(False, 59.0, 60.0)
    assert pivot_active(False, -61.0, 60.0)
    assert pivot_active(True, 30.0, 60.0)  # between: stays pivoting
    assert not pivot_active(True, 4.0, 60.0)
    assert not pivot_active(False, 179.0, 180.0)  # WP_PIVOT_ANGLE 0 (180 inside): never


# ----- the mixer's yaw-rate setpoints -------------------------------------------------------------
def test_a_clockwise_turn_rate_speeds_the_left_side_up() -> None:
    drive = turn_rate_drive(0.47, 0.5, 0.94, 0.5)  # half duty, 0.25 duty each side for 0.5 rad/s
    assert drive == Drive(0.5, -0.25)
    cmd = to_duty(drive, MixerLimits())
    assert (cmd.left, cmd.right) == pytest.approx((0.75, 0.25))
    assert turn_rate_pivot(-1.0, 0.3) == Pivot(-0.3)  # anticlockwise on the spot


# ----- behind the vehicle's interface -------------------------------------------------------------
FRAME = LocalFrame(38.4, -110.8)


def _mission(*points_en: tuple[float, float]) -> Mission:
    home = MissionItem(seq=0, command=MAV_CMD_NAV_WAYPOINT, lat_deg=38.4, lon_deg=-110.8)
    items = tuple(MissionItem(seq=i, command=MAV_CMD_NAV_WAYPOINT, lat_deg=ll[0], lon_deg=ll[1])
                  for i, ll in enumerate((FRAME.to_ll(*p) for p in points_en), start=1))
    return Mission(home=home, items=items)


def _pose(e: float, n: float, heading_deg: float, speed: float = 0.0) -> Pose:
    h = math.radians(heading_deg)
    return Pose(0.0, e, n, speed * math.sin(h), speed * math.cos(h), heading_deg, 0.1, True)


def test_nav_follower_builds_each_peer_with_its_parameters_and_retunes_it() -> None:
    mission = _mission((0.0, 10.0), (10.0, 10.0))
    params = Params(values={"PP_LOOKAHD_MIN": 2.5, "NAVL1_PERIOD": 9.0})
    pp = make_follower(FollowerKind.PURE_PURSUIT, mission, FRAME, FollowerConfig(), params)
    l1 = make_follower(FollowerKind.L1, mission, FRAME, FollowerConfig(), params)
    assert isinstance(pp, PurePursuitFollower) and pp.tuning.lookahead_min_m == 2.5
    assert isinstance(l1, L1Follower) and l1.tuning.period_s == 9.0
    assert [leg.acceptance_radius_m for leg in pp.legs] == [0.5, 0.5]  # NAV_ACC_RAD, not WP_RADIUS
    assert [leg.acceptance_radius_m for leg in l1.legs] == [2.0, 2.0]  # WP_RADIUS
    retune(pp, {"PP_LOOKAHD_MIN": 1.5})
    retune(l1, {"NAVL1_DAMPING": 0.9})
    assert pp.tuning == pure_pursuit_config_from({"PP_LOOKAHD_MIN": 1.5})
    assert l1.tuning == l1_config_from({"NAVL1_DAMPING": 0.9})


def test_pure_pursuit_stops_at_a_sharp_corner_then_turns_on_the_spot() -> None:
    pp = make_follower(FollowerKind.PURE_PURSUIT, _mission((0.0, 10.0), (10.0, 10.0)), FRAME, FollowerConfig())
    assert isinstance(pp, PurePursuitFollower)
    out = pp.update(_pose(0.0, 0.0, 0.0), 0.0)
    assert out.mode is Mode.DRIVE and isinstance(out.setpoint, Drive)
    out = pp.update(_pose(0.0, 9.6, 0.0, 0.3), 0.05)  # inside NAV_ACC_RAD of a 90-degree corner
    assert out.reached_seq == 1 and out.mode is Mode.SETTLE
    out = pp.update(_pose(0.0, 9.6, 0.0, 0.0), 0.10)  # standing still: on to the next leg
    out = pp.update(_pose(0.0, 9.6, 0.0, 0.0), 0.15)
    assert out.mode is Mode.PIVOT and isinstance(out.setpoint, Pivot) and out.setpoint.turn_duty > 0.0  # east


def test_l1_pivots_toward_a_waypoint_behind_it() -> None:
    l1 = make_follower(FollowerKind.L1, _mission((0.0, -20.0)), FRAME, FollowerConfig())
    assert isinstance(l1, L1Follower)
    out = l1.update(_pose(0.0, 0.0, 0.0), 0.0)  # heading north, the waypoint due south
    assert out.mode is Mode.PIVOT and isinstance(out.setpoint, Pivot)
    out = l1.update(_pose(0.0, 0.0, 177.0), 0.05)  # within 5 degrees: drive
    assert out.mode is Mode.DRIVE and isinstance(out.setpoint, Drive)


# ----- end to end ---------------------------------------------------------------------------------
@pytest.mark.parametrize(("kind", "cls"), [(FollowerKind.PURE_PURSUIT, "PurePursuitFollower"),
                                           (FollowerKind.L1, "L1Follower")])
def test_a_peer_chosen_by_param_set_completes_a_mission_through_the_vehicle(kind: FollowerKind, cls: str) -> None:
    """The ground station sets NAV_FOLLOWER by PARAM_SET before the upload; the vehicle's AUTO drives the
    square (four 90-degree pivots) with that follower to the end, through arming and the failsafes."""
    mission = load_mission(bundled_course("purbachal_square.plan"))
    report = run_sim(mission, seed=3, param_sets={"NAV_FOLLOWER": float(kind)}, record_track=False).report
    assert report["gcs_param_values"]["NAV_FOLLOWER"] == float(kind)  # the vehicle's echo
    assert report["follower_class"] == cls
    assert report["reached"] and report["end_reason"] == "completed"
    assert all(wp["arrival_error_m"] is not None for wp in report["waypoints"])  # every corner reached
    assert report["control_xtrack_rms_m"] < 0.5
    assert report["control_stop_error_m"] < 2.5  # L1 stops inside WP_RADIUS (2 m), PX4 inside NAV_ACC_RAD
