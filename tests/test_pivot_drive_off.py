"""After a pivot: the rover ends the turn facing onto the next leg's line and drives off onto it.

With the NEO-6M the rover stands beside the next leg's line when a pivot ends: its estimate stops
0.1-0.2 m short of the corner and wanders 0.3 m while the rover settles and turns (docs/benchmarks.md,
Peer followers). Three levels, each with the product's own objects: the pivot's end rule alone; the
follower, the vehicle's mixer and the simulator's rover physics in lockstep at 20 Hz with a perfect pose
(as ``test_follower_loop``); and the whole program in the lockstep simulator with the NEO-6M, its
estimator and a drawn rover (``sitl.lockstep.run_sim``), where the estimate's speed lags the rover's as
it pulls away.
"""

from __future__ import annotations

import math
import sys
from pathlib import Path

from companion.cli import bundled_course
from companion.mission.items import MAV_CMD_NAV_WAYPOINT, Mission, MissionItem
from companion.mission.plan_files import load_mission
from companion.nav.estimator import Pose
from companion.nav.follower import FollowerConfig, LegFollower, Mode, build_legs
from companion.nav.geo import LocalFrame, wrap_180_deg
from companion.nav.mixer import to_duty
from sitl.lockstep import run_sim
from sitl.physics import RoverParams, RoverPhysics, RoverState

sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "tools"))
import pivot_zones  # noqa: E402

HOME = (38.40645, -110.79192)
FRAME = LocalFrame(*HOME)
DT_S = 0.05  # the runtime's CONTROL_HZ
CORNER_N_M = 20.0  # north to the corner, then east


def _corner_follower() -> LegFollower:
    items = []
    for seq, (e, n) in enumerate(((0.0, CORNER_N_M), (30.0, CORNER_N_M)), start=1):
        lat, lon = FRAME.to_ll(e, n)
        items.append(MissionItem(seq=seq, command=MAV_CMD_NAV_WAYPOINT, lat_deg=lat, lon_deg=lon))
    mission = Mission(home=MissionItem(seq=0, command=16, lat_deg=HOME[0], lon_deg=HOME[1]), items=tuple(items))
    config = FollowerConfig()
    return LegFollower(build_legs(mission, FRAME, config), config)


def _pose(t_s: float, e_m: float, n_m: float, heading_deg: float, ve: float = 0.0, vn: float = 0.0) -> Pose:
    return Pose(t_s, e_m, n_m, ve, vn, heading_deg, 0.01, True)


def _stopped_on_the_corner() -> LegFollower:
    """A follower that has just stopped on the corner (its estimate says so) and waits to stand still."""
    follower = _corner_follower()
    follower.update(_pose(0.0, 0.0, 0.0, 0.0), 0.0)
    follower.update(_pose(0.05, 0.0, CORNER_N_M + 0.01, 0.0), 0.05)
    assert follower.mode is Mode.SETTLE
    return follower


def test_a_pivot_beside_the_next_line_ends_facing_onto_it() -> None:
    """0.25 m right of the eastward leg (south of it), the pivot ends turned toward the line, by the
    approach the cross-track loop settles to at cruise (lookahead XTRK_D x CRUISE_SPEED / XTRK_P = 0.9 m:
    atan(0.25 / 0.9) = 15.5 degrees), not along the line beside it."""
    follower = _stopped_on_the_corner()
    n_m = CORNER_N_M - 0.25
    follower.update(_pose(0.1, 0.0, n_m, 0.0), 0.1)
    assert follower.mode is Mode.PIVOT
    t = 0.15
    heading_deg = 0.0
    while heading_deg <= 90.0 and follower.mode is Mode.PIVOT:  # turning clockwise at 10 deg/s
        follower.update(_pose(t, 0.0, n_m, heading_deg), t)
        t += 0.05
        heading_deg += 0.5
    assert follower.mode is Mode.DRIVE, "still pivoting with the heading along the new leg"
    ended_deg = wrap_180_deg(heading_deg - 0.5 - 90.0)
    # The target is 90 - 15.5 = 74.5 degrees; the pivot ends within PIVOT_DONE_ANG (3) of it, or earlier by what
    # the rover still turns in PIVOT_LEAD (0.3 s at 10 deg/s).
    intercept_deg = math.degrees(math.atan2(0.25, 3.0 * 0.75 / 2.5))
    assert -intercept_deg - 3.5 <= ended_deg <= -intercept_deg + 3.0, \
        f"the pivot ended {ended_deg:+.1f} deg off the new bearing"


def _pivot_and_drive_off(short_m: float) -> list[tuple[float, float]]:
    """The rover stands ``short_m`` south of the corner, heading north, its follower stopped on the corner;
    (seconds since the pivot ended, true cross-track from the new leg, > 0 right of it) while it drives."""
    follower = _stopped_on_the_corner()
    physics = RoverPhysics(RoverParams(yaw_disturbance_rms_dps=0.0), seed=0,
                           state=RoverState(e_m=0.0, n_m=CORNER_N_M - short_m, heading_deg=0.0))
    t, ended_at = 0.1, None
    samples: list[tuple[float, float]] = []
    while t < 25.0:
        s = physics.state
        nav = follower.update(_pose(t, s.e_m, s.n_m, s.heading_deg, *s.velocity_en_mps()), t)
        if nav.mode is Mode.DRIVE and ended_at is None:
            ended_at = t
        cmd = to_duty(nav.setpoint, follower.config.limits)
        physics.set_duty(cmd.left, cmd.right)
        for _ in range(5):
            physics.step(DT_S / 5)
        t += DT_S
        if ended_at is not None:
            samples.append((t - ended_at, CORNER_N_M - physics.state.n_m))
    assert ended_at is not None, "the pivot never ended"
    return samples


def test_after_a_pivot_beside_the_line_the_rover_is_on_it_within_4_s_without_crossing_it() -> None:
    for short_m in (0.15, 0.25, 0.4):
        samples = _pivot_and_drive_off(short_m)
        after_4_s = max(abs(x) for dt, x in samples if dt >= 4.0)
        crossed_m = max(0.0, -min(x for _, x in samples))
        assert after_4_s < 0.03, f"{short_m} m beside it: still {after_4_s:.3f} m off the new line 4 s on"
        assert crossed_m < 0.03, f"{short_m} m beside it: crossed the new line by {crossed_m:.3f} m"


def _course_swings_after_pivots(seed: int) -> list[float]:
    """Per pivot of purbachal_square's three 90-degree corners (NEO-6M, drawn rover ``seed``): the largest
    deviation of the true course over ground from the new leg's bearing 1-6 s after the pivot ended
    (``tools/pivot_zones.py``, which the benchmarks' analysis uses)."""
    result = run_sim(load_mission(bundled_course("purbachal_square.plan")), seed=seed, follower="companion",
                     gps_model="neo6m", plan_name="purbachal_square")
    assert result.report["reached"]
    return pivot_zones.zones_of(result.track)["pivot_swings_deg"]


def test_with_the_neo6m_the_rover_pulls_away_from_a_pivot_without_swinging_about_the_line() -> None:
    """Pulling away, the estimate's speed lags the rover's by a few tenths of a second: a loop scheduled on
    it (gains x CRUISE_SPEED / speed, the approach bound) asked for three times the turn the rover could
    make and swung 30-50 degrees about the new line for seconds. Seeds 900-902 are no bench's."""
    swings = sorted(s for seed in (900, 901, 902) for s in _course_swings_after_pivots(seed))
    assert len(swings) == 9
    median = swings[len(swings) // 2]
    assert median < 25.0, f"the course swung {median:.0f} deg (median of 9 pivots) from the new leg's bearing"
