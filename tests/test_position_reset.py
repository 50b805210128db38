"""Position resets: the estimate moved without the rover moving (a better receiver solution, a re-acquisition),
and the first leg, begun where the rover believed it was, moving with it, for ours and the peers."""

from __future__ import annotations

import math

import pytest

from companion.mission.items import MAV_CMD_NAV_WAYPOINT, Mission, MissionItem
from companion.nav.estimator import Pose, PoseEstimator
from companion.nav.follower import FollowerConfig, LegFollower, Mode, build_legs
from companion.nav.geo import LocalFrame
from companion.nav.pure_pursuit import PurePursuitFollower
from companion.params import RECEIVER_PRESETS, estimator_config_from

HOME = (38.40645, -110.79192)
FRAME = LocalFrame(*HOME)


def _still(est: PoseEstimator, e_m: float, n_m: float, quality: int, t0_s: float, seconds: float) -> float:
    """5 Hz fixes of a rover standing at (e, n) with this solution; the last time fed."""
    t = t0_s
    for k in range(round(seconds * 5)):
        t = t0_s + k * 0.2
        est.on_gps(*FRAME.to_ll(e_m, n_m), 0.0, 0.0, True, t, quality)
    return t


def test_the_first_rtk_fix_after_a_standalone_start_resets_the_position_once() -> None:
    """A ZED-F9P starts standalone 3 m east of the truth; the corrections come and the first RTK float fix
    is at the truth: the estimate is there at once, the move reported once, and fixes of the same or a worse
    solution after it move nothing by reset."""
    est = PoseEstimator(FRAME, estimator_config_from(RECEIVER_PRESETS["rtk"]))
    t = _still(est, 3.0, 0.0, 1, 0.0, 5.0)
    assert est.take_position_reset() is None
    t = _still(est, 0.0, 0.0, 5, t + 0.2, 0.2)  # one float fix
    pose = est.pose(t)
    assert math.hypot(pose.e_m, pose.n_m) < 0.01
    de, dn = est.take_position_reset()
    assert de == pytest.approx(-3.0, abs=0.05) and dn == pytest.approx(0.0, abs=0.05)
    assert est.take_position_reset() is None  # told once
    t = _still(est, 0.05, 0.0, 4, t + 0.2, 0.2)  # float -> fixed: a small move, reset too
    de, _ = est.take_position_reset()
    assert de == pytest.approx(0.05, abs=0.01)
    t = _still(est, 0.05, 0.0, 5, t + 0.2, 2.0)  # fixed -> float: filtered, no reset
    t = _still(est, 0.3, 0.0, 1, t + 0.2, 2.0)  # -> standalone: filtered, no reset
    assert est.take_position_reset() is None
    assert est.position_resets == 2


def test_a_neo6m_moving_between_standalone_and_sbas_never_resets() -> None:
    est = PoseEstimator(FRAME)
    t = 0.0
    for k in range(20):
        t = _still(est, 0.5 * (k % 2), 0.0, 2 if k % 2 else 1, t + 0.2, 1.0)
    assert est.position_resets == 0 and est.take_position_reset() is None


def _one_leg() -> Mission:
    lat, lon = FRAME.to_ll(0.0, 30.0)
    return Mission(home=MissionItem(seq=0, command=MAV_CMD_NAV_WAYPOINT, lat_deg=HOME[0], lon_deg=HOME[1]),
                   items=(MissionItem(seq=1, command=MAV_CMD_NAV_WAYPOINT, lat_deg=lat, lon_deg=lon),))


def _pose(e: float, n: float) -> Pose:
    return Pose(0.0, e, n, 0.0, 0.0, 0.0, 0.1, True)


@pytest.mark.parametrize("kind", ["companion", "pure-pursuit"])
def test_a_first_leg_begun_at_the_believed_position_moves_with_a_reset(kind: str) -> None:
    config = FollowerConfig()
    follower = (LegFollower(build_legs(_one_leg(), FRAME, config), config) if kind == "companion"
                else PurePursuitFollower(_one_leg(), FRAME, config))
    follower.update(_pose(3.0, 0.0), 1.0)  # starts where it believes it is: 3 m east of home
    assert follower.mode != Mode.WAIT_FOR_POSE
    assert (follower.legs[0].geometry.start_e_m, follower.legs[0].geometry.start_n_m) == (3.0, 0.0)
    follower.on_position_reset(-3.0, 0.0)  # it was at home all along
    g = follower.legs[0].geometry
    assert (g.start_e_m, g.start_n_m) == pytest.approx((0.0, 0.0))
    assert g.project(0.0, 0.0)[1] == pytest.approx(0.0)  # no cross-track where the rover really stands
    assert (g.end_e_m, g.end_n_m) == pytest.approx((0.0, 30.0))  # the waypoint stays where it is


def test_a_reset_before_the_start_or_on_a_later_leg_moves_no_leg() -> None:
    config = FollowerConfig()
    mission = _one_leg()
    lat, lon = FRAME.to_ll(20.0, 30.0)
    mission = Mission(home=mission.home, items=(*mission.items, MissionItem(
        seq=2, command=MAV_CMD_NAV_WAYPOINT, lat_deg=lat, lon_deg=lon)))
    follower = LegFollower(build_legs(mission, FRAME, config), config)
    before = [leg.geometry for leg in follower.legs]
    follower.on_position_reset(1.0, 1.0)  # still waiting for a settled pose
    assert [leg.geometry for leg in follower.legs] == before
    follower.update(_pose(0.0, 0.0), 1.0)
    follower.leg_index = 1
    started = [leg.geometry for leg in follower.legs]
    follower.on_position_reset(1.0, 1.0)
    assert [leg.geometry for leg in follower.legs] == started


def test_an_rtk_start_before_the_corrections_drives_the_first_leg_on_the_line_in_lockstep() -> None:
    """The corrections come over the 57600 radio beside QGC's telemetry; the mission starts while the ZED-F9P is
    still standalone (seed 1: about 4 m off), and the first RTK fix comes a few seconds into the first leg. Before
    the reset the leg's start stayed where the standalone fix had put the rover: the rover drove a line up to
    3.3 m beside the planned one for most of the leg (4 m on its own estimate at the fix)."""
    from pathlib import Path

    import companion.data
    from companion.mission.plan_files import parse_plan
    from sitl.lockstep import run_sim
    from sitl.radio import RadioConfig

    plan = Path(companion.data.__file__).parent / "courses" / "purbachal_square.plan"
    mission = parse_plan(plan.read_text(), plan.name)
    result = run_sim(mission, seed=1, gps_model="rtk", radio=RadioConfig(baud=57600, latency_s=0.04),
                     qgc_streams=True, max_time_s=60.0)
    track = result.track
    first_leg = [(t, xc, xt) for t, leg, xc, xt in zip(track.t_s, track.leg_index, track.xtrack_control_m,
                                                       track.xtrack_true_m, strict=True)
                 if leg == 0 and xc is not None and t >= 8.0]
    assert len(first_leg) > 200  # 8-60 s of the first leg, 5 Hz
    assert max(abs(xc) for _, xc, _ in first_leg) < 0.3
    assert max(abs(xt) for _, _, xt in first_leg) < 0.3
