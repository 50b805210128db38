"""Leg follower: legs from a mission, arrival rules, pivots, braking stop, DO_CHANGE_SPEED, RTL."""

import math

import pytest

from companion.mission.items import (
    MAV_CMD_DO_CHANGE_SPEED,
    MAV_CMD_NAV_RETURN_TO_LAUNCH,
    MAV_CMD_NAV_WAYPOINT,
    Mission,
    MissionItem,
)
from companion.nav.estimator import Pose
from companion.nav.follower import CornerShape, FollowerConfig, LegFollower, Mode, build_legs
from companion.nav.geo import LocalFrame
from companion.nav.mixer import STOP, Drive, MotorCommand, Pivot, to_duty

HOME = (38.40645, -110.79192)
FRAME = LocalFrame(*HOME)


def mission_from_en(points, extra=None, **wp_params) -> Mission:
    items = []
    for seq, (e, n) in enumerate(points, start=1):
        lat, lon = FRAME.to_ll(e, n)
        items.append(MissionItem(seq=seq, command=MAV_CMD_NAV_WAYPOINT, lat_deg=lat, lon_deg=lon, **wp_params))
    return Mission(home=MissionItem(seq=0, command=16, lat_deg=HOME[0], lon_deg=HOME[1]), items=tuple(items))


def pose(e: float, n: float, heading: float, speed: float = 0.7) -> Pose:
    h = math.radians(heading)
    return Pose(0.0, e, n, speed * math.sin(h), speed * math.cos(h), heading, 0.2, True)


def duty(out) -> MotorCommand:  # noqa: ANN001 - a FollowerOutput
    """What the vehicle's mixer makes of the follower's setpoint, with the default motor limits."""
    return to_duty(out.setpoint, FollowerConfig().limits)


def test_legs_pivot_flags_and_turn_angles() -> None:
    legs = build_legs(mission_from_en([(0, 50), (30, 90), (30, 0)]), FRAME, FollowerConfig())
    assert [round(leg.geometry.length_m) for leg in legs] == [50, 50, 90]
    assert legs[0].turn_after_deg == pytest.approx(36.87, abs=0.01) and not legs[0].pivot_after
    assert legs[1].turn_after_deg == pytest.approx(143.13, abs=0.01) and legs[1].pivot_after
    assert legs[2].is_last and legs[2].must_stop


def test_change_speed_and_rtl() -> None:
    lat, lon = FRAME.to_ll(0, 40)
    mission = Mission(
        home=MissionItem(seq=0, command=16, lat_deg=HOME[0], lon_deg=HOME[1]),
        items=(
            MissionItem(seq=1, command=MAV_CMD_DO_CHANGE_SPEED, frame=2, param2=0.4),
            MissionItem(seq=2, command=MAV_CMD_NAV_WAYPOINT, lat_deg=lat, lon_deg=lon, param2=3.5, param1=2.0),
            MissionItem(seq=3, command=MAV_CMD_NAV_RETURN_TO_LAUNCH, frame=2),
            MissionItem(seq=4, command=MAV_CMD_NAV_WAYPOINT, lat_deg=lat, lon_deg=lon),
        ),
    )
    legs = build_legs(mission, FRAME, FollowerConfig())
    assert [leg.seq for leg in legs] == [2, 3]  # nothing after RTL is flown
    assert legs[0].speed_mps == 0.4 and legs[0].acceptance_radius_m == 3.5 and legs[0].hold_s == 2.0
    assert legs[1].geometry.end_e_m == pytest.approx(0.0, abs=1e-6)
    assert legs[1].geometry.end_n_m == pytest.approx(0.0, abs=1e-6)


def test_cross_track_sign_drives_back_to_the_line() -> None:
    f = LegFollower(build_legs(mission_from_en([(0, 100)]), FRAME, FollowerConfig()))
    f.update(pose(0.0, 0.0, 0.0), 0.0)  # the first leg starts where the rover is
    right_of_line = f.update(pose(1.0, 20.0, 0.0), 0.05)
    assert right_of_line.xtrack_m == pytest.approx(1.0)
    assert duty(right_of_line).right > duty(right_of_line).left  # turn left, toward the line
    f2 = LegFollower(build_legs(mission_from_en([(0, 100)]), FRAME, FollowerConfig()))
    f2.update(pose(0.0, 0.0, 0.0), 0.0)
    left_of_line = f2.update(pose(-1.0, 20.0, 0.0), 0.05)
    assert duty(left_of_line).left > duty(left_of_line).right


def test_drive_through_corner_uses_acceptance_radius_or_the_perpendicular() -> None:
    step = FollowerConfig(corner_shape=CornerShape.STEP)  # CORNER_TYPE 0: the arc's rules are test_corner.py's
    legs = build_legs(mission_from_en([(0, 50), (20, 90)]), FRAME, step)
    f = LegFollower(legs, step)
    f.update(pose(0, 10, 0), 0.0)
    assert f.leg_index == 0
    out = f.update(pose(0.0, 49.2, 0.0), 0.05)  # inside the 2 m radius, not yet at the turn point
    assert out.reached_seq is None
    out = f.update(pose(0.0, 49.5, 0.0), 0.1)  # 0.5 m left: within the turn anticipation (0.59 m)
    assert out.reached_seq == 1 and f.leg_index == 1
    # Off to the side by more than the radius, but past the perpendicular: also arrived.
    f = LegFollower(legs, step)
    f.update(pose(0, 10, 0), 0.0)
    out = f.update(pose(3.0, 50.1, 0.0), 0.05)
    assert out.reached_seq == 1


def test_slows_down_before_the_last_waypoint_and_stops_on_it() -> None:
    cfg = FollowerConfig()
    f = LegFollower(build_legs(mission_from_en([(0, 100)]), FRAME, cfg))
    far = duty(f.update(pose(0, 20, 0, 0.75), 0.0))
    near = duty(f.update(pose(0, 99.0, 0, 0.3), 0.05))
    assert (near.left + near.right) < (far.left + far.right)
    out = f.update(pose(0, 99.95, 0, 0.17), 0.1)
    assert out.reached_seq == 1 and duty(out).left == 0.0 and duty(out).right == 0.0
    out = f.update(pose(0, 100.0, 0, 0.0), 0.15)
    assert out.finished and f.mode == Mode.DONE


def test_sharp_corner_stops_then_pivots_to_the_next_leg() -> None:
    f = LegFollower(build_legs(mission_from_en([(0, 50), (0, 0)]), FRAME, FollowerConfig()))
    f.update(pose(0, 10, 0), 0.0)
    out = f.update(pose(0, 49.95, 0, 0.2), 0.05)
    assert out.reached_seq == 1 and f.mode == Mode.SETTLE
    f.update(pose(0, 50, 0, 0.0), 0.1)
    assert f.mode == Mode.PIVOT
    out = f.update(pose(0, 50, 10.0, 0.0), 0.15)
    assert duty(out).left == -duty(out).right  # in place
    assert duty(out).left > 0  # target 180 from heading 10: turn clockwise
    out = f.update(pose(0, 50, 178.5, 0.0), 0.2)
    assert f.mode == Mode.DRIVE and f.leg_index == 1


def test_waits_for_a_settled_estimate_then_starts_where_it_is() -> None:
    f = LegFollower(build_legs(mission_from_en([(0, 100)]), FRAME, FollowerConfig()))
    unsettled = Pose(0.0, 2.0, -1.0, 0.0, 0.0, 0.0, 0.8, True)
    out = f.update(unsettled, 0.0)
    assert f.mode == Mode.WAIT_FOR_POSE and duty(out).left == 0.0 and duty(out).right == 0.0
    f.update(pose(2.0, -1.0, 0.0), 0.2)
    assert f.mode == Mode.DRIVE
    g = f.legs[0].geometry
    assert (g.start_e_m, g.start_n_m) == (2.0, -1.0)


def test_an_estimate_that_settles_above_the_start_bound_still_drives_off() -> None:
    """With a large EST_DRIFT_PSD the filter settles at about 0.8 m: the rover stood armed in AUTO for ever."""
    f = LegFollower(build_legs(mission_from_en([(0, 100)]), FRAME, FollowerConfig(start_wait_max_s=5.0)))
    unsettled = Pose(0.0, 2.0, -1.0, 0.0, 0.0, 0.0, 0.8, True)
    for k in range(25):  # 4.8 s
        f.update(unsettled, 1.0 + 0.2 * k)
        assert f.mode == Mode.WAIT_FOR_POSE
    f.update(unsettled, 6.0)
    assert f.mode == Mode.DRIVE


def test_empty_mission_is_refused() -> None:
    with pytest.raises(ValueError, match="at least one waypoint"):
        LegFollower([])


def test_the_follower_emits_setpoints_the_vehicle_mixes() -> None:
    f = LegFollower(build_legs(mission_from_en([(0, 50), (0, 0)]), FRAME, FollowerConfig()))
    assert f.update(Pose(0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.8, True), 0.0).setpoint == STOP  # waiting for a pose
    f = LegFollower(build_legs(mission_from_en([(0, 50), (0, 0)]), FRAME, FollowerConfig()))
    f.update(pose(0, 10, 0), 0.0)
    assert isinstance(f.update(pose(0, 20, 0), 0.05).setpoint, Drive)
    f.update(pose(0, 49.95, 0, 0.2), 0.1)
    f.update(pose(0, 50, 0, 0.0), 0.15)
    assert isinstance(f.update(pose(0, 50, 10.0, 0.0), 0.2).setpoint, Pivot)
