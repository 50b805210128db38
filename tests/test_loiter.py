"""Position keeping while the rover waits at a goal (companion.nav.loiter: LOIT_WAITS, LOIT_TYPE, LOIT_RADIUS).

The rover's own program in lockstep with the simulated rover, pushed as a person would push it (``World.push``:
the receiver sees the motion); and the keeper and the vehicle alone, on a manual clock.
"""

from __future__ import annotations

import math

import pytest

from companion.clock import ManualClock
from companion.mavlink.base import LedPattern
from companion.mission import items as mi
from companion.mission.items import Mission, MissionItem
from companion.nav.estimator import Pose
from companion.nav.follower import FollowerConfig
from companion.nav.loiter import KeeperState, LoiterConfig, LoiterType, PositionKeeper
from companion.nav.mixer import Drive, MotorCommand, Pivot
from companion.params import Params
from companion.vehicle import BaseState, DrivingBack, FlightMode
from sitl.lockstep import Push, SimResult, run_sim
from tests.vehicle_helpers import FRAME, HOME, feed_sensors, make_vehicle

GOAL_EN = (0.0, 12.0)
HOME_ITEM = MissionItem(seq=0, command=mi.MAV_CMD_NAV_WAYPOINT, lat_deg=HOME[0], lon_deg=HOME[1])


def _at(seq: int, en: tuple[float, float], command: int = mi.MAV_CMD_NAV_WAYPOINT, p1: float = 0.0) -> MissionItem:
    lat, lon = FRAME.to_ll(*en)
    return MissionItem(seq=seq, command=command, lat_deg=lat, lon_deg=lon, param1=p1)


def _loiter_mission(wait_s: float) -> Mission:
    """North 12 m to a NAV_LOITER_TIME, then on north to 20 m."""
    return Mission(home=HOME_ITEM, items=(_at(1, GOAL_EN, mi.MAV_CMD_NAV_LOITER_TIME, wait_s), _at(2, (0.0, 20.0))))


def _bearing_deg(a: tuple[float, float], b: tuple[float, float]) -> float:
    return math.degrees(math.atan2(b[0] - a[0], b[1] - a[1])) % 360.0


def _angle_deg(a: float, b: float) -> float:
    return abs((a - b + 180.0) % 360.0 - 180.0)


def _run_pushed(wait_s: float, push: tuple[float, float] | None, seed: int = 3, **params: float) -> SimResult:
    pushes = (Push(1, 5.0, *push, duration_s=2.0),) if push is not None else ()
    return run_sim(_loiter_mission(wait_s), seed=seed, pushes=pushes, param_values=params)


def _samples(result: SimResult) -> list[tuple]:
    tr = result.track
    return list(zip(tr.t_s, tr.true_en, tr.est_en, tr.duty, tr.true_heading_deg, tr.led_pattern, strict=True))


# ----- in lockstep -------------------------------------------------------------------------------------------
def test_a_rover_pushed_4_m_while_it_waits_drives_back_stops_and_then_goes_on_with_the_mission() -> None:
    """NEO-6M, a 40 s NAV_LOITER_TIME, the rover pushed 4 m forward 5 s into it: it drives back (one correction,
    said to the ground station), stops there well before the time is up, and goes on when the time is up.
    MISSION_CURRENT stays on the waiting item, MISSION_ITEM_REACHED comes once the wait is over, the light flashes
    green all along (the correction included). The old code stood where it was pushed, 4 m off."""
    result = _run_pushed(40.0, (0.0, 4.0))
    report = result.report
    assert report["end_reason"] == "completed"
    pushed_s = report["pushes"][0]
    assert pushed_s is not None
    reached = dict((seq, t) for t, seq in report["gcs_items_reached"])
    assert sorted(reached) == [1, 2] and reached[1] - pushed_s >= 40.0 - 5.0 - 0.1
    assert [seq for _, seq in report["gcs_mission_current"]] == [1, 2]
    assert sum("Waypoint 1:" in text and "driving back" in text for text in report["gcs_texts"]) == 1
    samples = _samples(result)
    before = next(s for s in reversed(samples) if s[0] < pushed_s)
    waited = [s for s in samples if pushed_s < s[0] < reached[1]]
    assert all(s[5] == LedPattern.ARRIVED for s in waited)
    moving = [s for s in waited if s[3] != (0.0, 0.0)]
    assert moving, "it never drove back"
    stopped_s = moving[-1][0]
    assert stopped_s < reached[1] - 5.0  # back, and standing, well before the wait ends
    # In truth: back within 1 m of where it stood before the push, from 4 m (the position carried on the Doppler
    # velocity: `bench loiter`'s 20 pushed runs ended 0.06-0.90 m from it), whatever the estimate's bias did.
    end = [s for s in waited if s[0] > reached[1] - 3.0]
    assert end and all(s[3] == (0.0, 0.0) for s in end)
    assert math.dist(end[-1][1], before[1]) < 1.0
    after = [s for s in samples if reached[1] + 3.0 < s[0] < reached[2]]
    assert after and any(s[3] != (0.0, 0.0) for s in after)  # and then on to item 2


@pytest.mark.parametrize("follower", ["paper", "pure-pursuit", "l1"])
def test_the_wait_is_kept_whatever_follower_drove_there(follower: str) -> None:
    """The waits and their position keeping are the vehicle's, not the follower's: with the paper's method, PX4's
    pure pursuit and ArduPilot's L1 (NAV_FOLLOWER 1-3) the pushed rover drives back too. Each goes back to the
    goal, not to where its follower stopped (L1 stops furthest from it), so the bound is on the way back."""
    result = run_sim(_loiter_mission(40.0), seed=3, follower=follower, pushes=(Push(1, 5.0, 0.0, 4.0, 2.0),))
    report = result.report
    assert report["end_reason"] == "completed"
    pushed_s = report["pushes"][0]
    reached = dict((seq, t) for t, seq in report["gcs_items_reached"])
    assert sum("driving back" in text for text in report["gcs_texts"]) == 1
    samples = _samples(result)
    pushed_to = next(s for s in samples if s[0] > pushed_s + 2.0)[1]
    end = next(s for s in reversed(samples) if s[0] < reached[1])
    # Back toward the goal by more than 1.5 m of the 4 m (L1 from its stop 2.4 m off the goal: 1.67 m, 2.13 m before
    # the estimator measured the velocity while the motors stand still, which changed the estimate it stopped with).
    assert end[3] == (0.0, 0.0) and math.dist(end[1], pushed_to) > 1.5
    assert math.dist(end[1], GOAL_EN) < math.dist(pushed_to, GOAL_EN) - 0.5


def test_with_loit_waits_0_the_pushed_rover_stands_where_it_was_pushed() -> None:
    """LOIT_WAITS 0 is the old behaviour (ArduPilot's ground rovers): the motors stay neutral the whole wait."""
    result = _run_pushed(20.0, (0.0, 4.0), LOIT_WAITS=0.0)
    report = result.report
    pushed_s = report["pushes"][0]
    reached = dict((seq, t) for t, seq in report["gcs_items_reached"])
    samples = _samples(result)
    before = next(s for s in reversed(samples) if s[0] < pushed_s)
    waited = [s for s in samples if pushed_s < s[0] < reached[1]]
    assert waited and all(s[3] == (0.0, 0.0) for s in waited)
    assert math.dist(waited[-1][1], before[1]) > 3.8
    assert not any("driving back" in text for text in report["gcs_texts"])


@pytest.mark.parametrize("loiter_type", [LoiterType.BOW, LoiterType.STERN])
def test_loit_type_1_drives_back_bow_first_and_2_stern_first(loiter_type: LoiterType) -> None:
    """Pushed 4 m forward (the goal is then behind the rover): LOIT_TYPE 1 turns round on the spot and drives back
    with both wheels forward, its bow at the goal; LOIT_TYPE 2 backs straight to it, its stern at the goal. The
    old code did neither (it stood)."""
    result = _run_pushed(40.0, (0.0, 4.0), LOIT_TYPE=float(loiter_type))
    report = result.report
    pushed_s = report["pushes"][0]
    reached = dict((seq, t) for t, seq in report["gcs_items_reached"])
    end = "bow first" if loiter_type is LoiterType.BOW else "stern first"
    assert any(f"driving back {end}" in text for text in report["gcs_texts"])
    samples = _samples(result)
    before = next(s for s in reversed(samples) if s[0] < pushed_s)[1]
    # driving (both sides the same way, not turning on the spot), more than 1 m from where it stood
    driving = [s for s in samples if pushed_s + 2.0 < s[0] < reached[1] and s[3][0] * s[3][1] > 0.0
               and math.dist(s[1], before) > 1.0]
    assert len(driving) >= 10
    forwards = sum(s[3][0] > 0.0 for s in driving)
    # the end that leads: the true heading (the bow) against the true bearing back to where it stood
    facing = [_angle_deg(s[4] if loiter_type is LoiterType.BOW else s[4] + 180.0, _bearing_deg(s[1], before))
              for s in driving]
    if loiter_type is LoiterType.BOW:
        assert forwards == len(driving)
    else:
        assert forwards == 0
    assert sum(f < 30.0 for f in facing) >= 0.9 * len(facing)


@pytest.mark.parametrize("seed", [0, 4, 5])
def test_a_neo6m_rover_waiting_60_s_undisturbed_does_not_move(seed: int) -> None:
    """No hunting on the NEO-6M's wander: the estimate of a standing rover wanders metres a minute (its bias), and
    keeping to the estimate itself (LOIT_DR_TAU 0, as ArduPilot) the rover drives after it in these seeds
    (checked below). The old code passes the first part (it never moves): it guards the feature's main risk."""
    result = _run_pushed(60.0, None, seed=seed)
    reached = dict((seq, t) for t, seq in result.report["gcs_items_reached"])
    waited = [s for s in _samples(result) if reached[1] - 60.0 + 0.5 < s[0] < reached[1]]
    assert len(waited) > 290
    assert sum(s[3] != (0.0, 0.0) for s in waited) == 0
    assert not any("driving back" in text for text in result.report["gcs_texts"])
    chasing = _run_pushed(60.0, None, seed=seed, LOIT_DR_TAU=0.0)
    assert any("driving back" in text for text in chasing.report["gcs_texts"])


# ----- the keeper alone --------------------------------------------------------------------------------------
def _pose(e_m: float, n_m: float, heading_deg: float) -> Pose:
    return Pose(0.0, e_m, n_m, 0.0, 0.0, heading_deg, 0.5, True)


def _pushed_keeper(moved_en: tuple[float, float], heading_deg: float, loiter: LoiterConfig) -> PositionKeeper:
    """A keeper whose wait began on the goal, then the receiver's velocity moved it by ``moved_en`` over 1 s."""
    keeper = PositionKeeper((0.0, 0.0))
    assert keeper.update(_pose(0.0, 0.0, heading_deg), 0.0, loiter, FollowerConfig()).state is KeeperState.STANDING
    speed, course = math.hypot(*moved_en), math.degrees(math.atan2(*moved_en))
    keeper.on_ground_velocity(speed, course, 0.0)
    keeper.on_ground_velocity(speed, course, 1.0)
    return keeper


def test_the_keeper_stands_inside_the_radius_and_on_the_estimates_wander_and_turns_first_towards_the_goal() -> None:
    follower = FollowerConfig()
    loiter = LoiterConfig()
    # moved 1.5 m: inside LOIT_RADIUS 2
    out = _pushed_keeper((0.0, 1.5), 0.0, loiter).update(_pose(0.0, 1.5, 0.0), 1.0, loiter, follower)
    assert out.state is KeeperState.STANDING and not out.started
    # the estimate 3 m off, the receiver's velocity saying nothing (its bias wandered): stands...
    keeper = PositionKeeper((0.0, 0.0))
    keeper.update(_pose(0.0, 0.0, 0.0), 0.0, loiter, follower)
    out = keeper.update(_pose(0.0, 3.0, 0.0), 1.0, loiter, follower)
    assert out.state is KeeperState.STANDING and out.dist_m < 0.1
    # ...unless the position is the estimate's (LOIT_DR_TAU 0, ArduPilot's)
    chase = LoiterConfig(dr_tau_s=0.0)
    keeper = PositionKeeper((0.0, 0.0))
    keeper.update(_pose(0.0, 0.0, 0.0), 0.0, chase, follower)
    assert keeper.update(_pose(0.0, 3.0, 0.0), 1.0, chase, follower).started
    # pushed 3 m north, facing east: the goal is 90 degrees off either end, LOIT_TYPE 0 turns on the spot first
    out = _pushed_keeper((0.0, 3.0), 90.0, loiter).update(_pose(0.0, 3.0, 90.0), 1.0, loiter, follower)
    assert out.started and out.state is KeeperState.TURNING and isinstance(out.setpoint, Pivot)
    assert out.dist_m == pytest.approx(3.0, abs=0.05)
    # facing north, pushed 3 m north: LOIT_TYPE 0 backs (the stern is nearer), 1 turns round
    out = _pushed_keeper((0.0, 3.0), 0.0, loiter).update(_pose(0.0, 3.0, 0.0), 1.0, loiter, follower)
    assert out.reverse and isinstance(out.setpoint, Drive) and out.setpoint.base_duty > 0.0
    bow = LoiterConfig(loiter_type=LoiterType.BOW)
    out = _pushed_keeper((0.0, 3.0), 0.0, bow).update(_pose(0.0, 3.0, 0.0), 1.0, bow, follower)
    assert not out.reverse and isinstance(out.setpoint, Pivot)


def test_the_vehicle_keeps_a_guided_go_to_point_and_turns_the_wheel_command_round_backing() -> None:
    """GUIDED at its go-to point, pushed 4 m north (fixes that move, with the receiver's velocity): the vehicle
    says DrivingBack and backs towards the point (both wheels backwards: the mixer's command turned round, as for
    DO_SET_REVERSE), NAV_CONTROLLER_OUTPUT and POSITION_TARGET_GLOBAL_INT pointing at it; with LOIT_WAITS 0 the
    motors stay neutral and nothing is targeted."""
    from companion.mavlink.telemetry import VehicleSnapshot, nav_controller_output, position_target_global_int
    from companion.mission.store import MissionStore

    store = MissionStore(None)
    store.load()
    for waits in (1.0, 0.0):
        clock = ManualClock()
        v = make_vehicle(Params(values={"LOIT_WAITS": waits}))
        clock.set(feed_sensors(v, 0.0, 3.0))
        assert v.arm(clock.now_s()).ok
        assert v.goto(*FRAME.to_ll(0.0, 0.3), clock.now_s()).ok
        t = clock.now_s()
        for _ in range(200):  # fixes 0.7 m past the point: the follower stops, GUIDED arrives
            t += 0.05
            feed_sensors(v, t, 0.05, 0.0, 1.0)
            v.step(t)
        assert v.mode == FlightMode.GUIDED and v.follower is None
        events, commands, targets = [], [], []
        for k in range(60):  # pushed north at 2 m/s for 2 s (fixes every 0.2 s), then standing 4 m off
            t += 0.05
            n = 1.0 + min(4.0, 2.0 * 0.05 * (k + 1))
            v.on_compass(0.0, t)
            v.on_base(BaseState(connected=True), t)
            if k % 4 == 0:
                moving = k < 40
                v.on_gps(*FRAME.to_ll(0.0, n), 2.0 if moving else 0.0, 0.0, True, t)
            out = v.step(t)
            events.extend(out.events)
            commands.append(out.command)
            snap = VehicleSnapshot.take(v, store, t, boot_s=0.0, last_fix=None, motor_duty=(0.0, 0.0),
                                        base_voltage_v=math.nan, base_currents_a=(math.nan, math.nan))
            targets.append((nav_controller_output(snap), position_target_global_int(snap)))
        backing = [c for c in commands if c.left < 0.0 and c.right < 0.0]
        goal = FRAME.to_ll(0.0, 0.3)
        shown = [(nco, pt) for (nco, pt), c in zip(targets, commands, strict=True) if c in backing]
        if waits:
            assert any(isinstance(e, DrivingBack) and e.seq is None and e.reverse for e in events)
            assert backing
            # the goal is south of the rover, 2-5 m away
            assert all(abs(abs(nco.target_bearing) - 180) <= 20 and 1 <= nco.wp_dist <= 5 for nco, _ in shown)
            assert all(pt is not None and (pt.lat_int, pt.lon_int) == (round(goal[0] * 1e7), round(goal[1] * 1e7))
                       for _, pt in shown)
        else:
            assert not any(isinstance(e, DrivingBack) for e in events)
            assert all(c == MotorCommand(0.0, 0.0) for c in commands)
            assert all(pt is None and nco.wp_dist == 0 for nco, pt in targets)


def test_a_push_moves_the_simulated_rover_and_its_velocity_then_ends() -> None:
    """World.push: the rover moves (east, north) over the duration, at a velocity the receiver would measure, and
    stands again after it (its motors neutral throughout)."""
    from sitl.world import World

    world = World(*HOME, seed=1, physics="nominal", start_heading_deg=0.0)
    world.step(0.05)
    start = world.position_en()
    world.push(3.0, -4.0, 2.0)
    world.step(0.05)
    assert world.state.velocity_en_mps() == pytest.approx((1.5, -2.0))
    for _ in range(59):
        world.step(0.05)
    moved = (world.position_en()[0] - start[0], world.position_en()[1] - start[1])
    assert moved == pytest.approx((3.0, -4.0), abs=1e-6)
    assert world.state.velocity_en_mps() == pytest.approx((0.0, 0.0))
    with pytest.raises(ValueError):
        world.push(1.0, 0.0, 0.0)
