"""The mission runner: one cursor (the store's), items started, verified and completed as AP_Mission does."""

from __future__ import annotations

import math

from companion.clock import ManualClock
from companion.mission.items import (
    MAV_CMD_CONDITION_DELAY,
    MAV_CMD_CONDITION_DISTANCE,
    MAV_CMD_DO_CHANGE_SPEED,
    MAV_CMD_DO_JUMP,
    MAV_CMD_DO_SET_HOME,
    MAV_CMD_DO_SET_RELAY,
    MAV_CMD_DO_SET_REVERSE,
    MAV_CMD_DO_SET_SERVO,
    MAV_CMD_NAV_DELAY,
    MAV_CMD_NAV_LOITER_UNLIM,
    MAV_CMD_NAV_RETURN_TO_LAUNCH,
    MAV_CMD_NAV_WAYPOINT,
    MAV_FRAME_MISSION,
    Mission,
    MissionItem,
)
from companion.mission.runner import (
    CurrentChanged,
    HomeRequest,
    ItemReached,
    MemoryCursor,
    MissionRunner,
    RelayOutput,
    RunnerEvent,
    ServoOutput,
    wait_s,
)
from companion.mission.store import MissionStore
from tests.vehicle_helpers import FRAME, build_endpoint, feed_sensors, mission_with_speed_change


def three_items() -> Mission:
    return mission_with_speed_change()  # 1 waypoint, 2 DO_CHANGE_SPEED, 3 waypoint


def test_do_items_complete_as_the_next_leg_starts_and_at_the_end() -> None:
    events: list[RunnerEvent] = []
    runner = MissionRunner(three_items(), MemoryCursor(1), events.append)
    runner.leg_started(1, first=True)
    runner.reached(1)
    runner.leg_started(3)
    # The DO_ item between two waypoints runs while the rover drives to the second (AP_Mission)
    assert events == [CurrentChanged(1), ItemReached(1), CurrentChanged(3), ItemReached(2)]
    runner.reached(3)
    runner.complete()
    assert runner.finished and runner.current_seq == 3


def test_the_runner_drives_by_the_stores_cursor_and_keeps_no_copy() -> None:
    store = MissionStore()
    mission = three_items()
    store.replace(0, (mission.home, *mission.items))
    runner = MissionRunner(store.mission(), store, lambda event: None)
    runner.set_current(3)
    assert store.current_seq == 3 == runner.current_seq
    store.set_current(2)  # a ground station's MISSION_SET_CURRENT, straight to the store
    assert runner.current_seq == 2
    assert not runner.set_current(9) and store.current_seq == 2


def test_a_new_mission_starts_at_item_1_unless_it_replaces_the_one_driven() -> None:
    events: list[RunnerEvent] = []
    runner = MissionRunner(three_items(), MemoryCursor(3), events.append)
    runner.replace(three_items(), driving=True)
    assert runner.current_seq == 3 and events == []
    runner.replace(three_items(), driving=False)
    assert runner.current_seq == 1 and events == [CurrentChanged(1)]


def test_the_endpoint_binds_the_vehicle_to_the_stores_cursor() -> None:
    ep = build_endpoint()
    wp = MissionItem(seq=1, command=MAV_CMD_NAV_WAYPOINT, lat_deg=FRAME.to_ll(0, 10)[0], lon_deg=FRAME.to_ll(0, 10)[1])
    do = MissionItem(seq=2, command=MAV_CMD_DO_CHANGE_SPEED, frame=2, param2=0.5)
    ep.store.replace(0, (three_items().home, wp, do))
    ep.vehicle.set_mission(ep.store.mission())
    t = feed_sensors(ep.vehicle, 0.0, 3.0)
    assert ep.vehicle.set_current(2).ok
    assert ep.store.current_seq == 2 == ep.vehicle.current_seq
    assert t > 0


# ----- DO_JUMP, CONDITION_ items and the DO_ items' effects (AP_Mission's walk) ---------------------------
def _wp(seq: int, n_m: float = 0.0, e_m: float = 0.0, hold_s: float = 0.0) -> MissionItem:
    lat, lon = FRAME.to_ll(e_m, n_m)
    return MissionItem(seq=seq, command=MAV_CMD_NAV_WAYPOINT, lat_deg=lat, lon_deg=lon, param1=hold_s)


def _do(seq: int, command: int, *params: float) -> MissionItem:
    p = [*params, 0.0, 0.0, 0.0, 0.0][:4]
    return MissionItem(seq=seq, command=command, frame=MAV_FRAME_MISSION, param1=p[0], param2=p[1], param3=p[2],
                       param4=p[3])


def _jump(seq: int, target: int, repeat: int) -> MissionItem:
    return _do(seq, MAV_CMD_DO_JUMP, target, repeat)


def _mission(*items: MissionItem) -> Mission:
    return Mission(home=MissionItem(seq=0, command=MAV_CMD_NAV_WAYPOINT, lat_deg=FRAME.origin_lat_deg,
                                    lon_deg=FRAME.origin_lon_deg), items=items)


def _drive(runner: MissionRunner, now_s: float = 0.0) -> list[int]:
    """Start every visit in turn, as the vehicle does, until the mission ends; the nav seqs driven."""
    driven = []
    seq: int | None = None
    for _ in range(100):
        plan = runner.plan(seq, max_visits=1)
        if not plan.visits:
            runner.complete(plan.trailing)
            return driven
        visit = plan.visits[0]
        runner.visit_started(visit, now_s)
        runner.reached(visit.nav.seq)
        driven.append(visit.nav.seq)
        seq = visit.next_seq
    return driven


def test_do_jump_repeats_its_lap_the_repeat_count_more_times_then_goes_on() -> None:
    """ArduPilot's DO_JUMP: taken while it has run fewer times than param2, so a lap with repeat 2 is driven 3
    times; the jump itself is never current and never reported reached until the mission ends."""
    events: list[RunnerEvent] = []
    runner = MissionRunner(_mission(_wp(1, 10), _wp(2, 10, 10), _jump(3, 1, 2), _wp(4)), MemoryCursor(1),
                           events.append)
    assert [v.nav.seq for v in runner.plan(max_visits=100).visits] == [1, 2, 1, 2, 1, 2, 4]
    assert runner.jump_counts == {}  # planning ahead changes no counter
    assert _drive(runner) == [1, 2, 1, 2, 1, 2, 4]
    assert runner.jump_counts == {3: 2} and runner.finished
    assert [e.seq for e in events if isinstance(e, CurrentChanged)] == [1, 2, 1, 2, 1, 2, 4]
    assert [e.seq for e in events if isinstance(e, ItemReached)] == [1, 2, 1, 2, 1, 2, 4]


def test_do_jump_forever_never_ends_and_a_plan_stops_at_its_length() -> None:
    runner = MissionRunner(_mission(_wp(1, 10), _wp(2, 10, 10), _jump(3, 1, -1), _wp(4)), MemoryCursor(1),
                           lambda event: None)
    plan = runner.plan(max_visits=9)
    assert [v.nav.seq for v in plan.visits] == [1, 2, 1, 2, 1, 2, 1, 2, 1] and not plan.ends


def test_a_jump_to_a_do_item_runs_that_item_again_with_the_leg_it_precedes() -> None:
    events: list[RunnerEvent] = []
    mission = _mission(_wp(1, 10), _do(2, MAV_CMD_DO_SET_RELAY, 0, 1), _wp(3, 20), _jump(4, 2, 1), _wp(5))
    runner = MissionRunner(mission, MemoryCursor(1), events.append)
    assert _drive(runner) == [1, 3, 3, 5]
    assert [e for e in events if isinstance(e, RelayOutput)] == [RelayOutput(2, 0, 1), RelayOutput(2, 0, 1)]
    # each run of the relay item is reported, after the leg it belongs to became current
    assert [(type(e).__name__, e.seq) for e in events][:5] == [
        ("CurrentChanged", 1), ("ItemReached", 1), ("CurrentChanged", 3), ("RelayOutput", 2), ("ItemReached", 2)]


def test_nested_jumps_keep_their_counters_as_ardupilot_does() -> None:
    """The inner jump's counter is not reset when the outer jump comes round again (AP_Mission keeps one count
    per DO_JUMP for the whole run), so the inner lap repeats on the first outer pass only."""
    mission = _mission(_wp(1, 10), _wp(2, 20), _jump(3, 2, 1), _wp(4, 30), _jump(5, 1, 1), _wp(6))
    runner = MissionRunner(mission, MemoryCursor(1), lambda event: None)
    assert _drive(runner) == [1, 2, 2, 4, 1, 2, 4, 6]
    assert runner.jump_counts == {3: 1, 5: 1}


def test_a_restart_begins_a_new_run_with_fresh_jump_counters_and_a_replaced_mission_keeps_them() -> None:
    mission = _mission(_wp(1, 10), _jump(2, 1, 1), _wp(3))
    runner = MissionRunner(mission, MemoryCursor(1), lambda event: None)
    assert _drive(runner) == [1, 1, 3]
    runner.start(0, restart=True)
    assert runner.jump_counts == {} and runner.current_seq == 1
    assert _drive(runner) == [1, 1, 3]
    runner.start(0, restart=True)
    runner.visit_started(runner.plan(max_visits=2).visits[1], 0.0)  # the lap's second pass: the jump was taken
    runner.replace(mission, driving=True)  # the same mission uploaded again while driving
    assert runner.jump_counts == {2: 1}


def test_condition_delay_holds_back_the_do_items_after_it_for_its_time() -> None:
    clock = ManualClock(10.0)
    events: list[RunnerEvent] = []
    mission = _mission(_wp(1, 10), _do(2, MAV_CMD_CONDITION_DELAY, 3.0), _do(3, MAV_CMD_DO_SET_SERVO, 5, 1900),
                       _wp(4, 40))
    runner = MissionRunner(mission, MemoryCursor(1), events.append)
    runner.visit_started(runner.plan(2).visits[0], clock.now_s())
    assert events == [CurrentChanged(4)]
    clock.set(12.9)
    runner.tick(clock.now_s(), 25.0)
    assert events == [CurrentChanged(4)]
    clock.set(13.0)
    runner.tick(clock.now_s(), 25.0)
    assert events[1:] == [ItemReached(2), ServoOutput(3, 5, 1900), ItemReached(3)]


def test_condition_distance_waits_until_the_rover_is_that_close_to_the_waypoint() -> None:
    events: list[RunnerEvent] = []
    mission = _mission(_wp(1, 10), _do(2, MAV_CMD_CONDITION_DISTANCE, 5.0), _do(3, MAV_CMD_DO_SET_RELAY, 1, 1),
                       _wp(4, 40))
    runner = MissionRunner(mission, MemoryCursor(1), events.append)
    runner.visit_started(runner.plan(2).visits[0], 0.0)
    runner.tick(1.0, 5.1)
    runner.tick(1.1, None)  # no distance known: still waiting
    assert events == [CurrentChanged(4)]
    runner.tick(1.2, 4.9)
    assert events[1:] == [ItemReached(2), RelayOutput(3, 1, 1), ItemReached(3)]


def test_items_still_held_back_when_the_next_leg_starts_are_dropped() -> None:
    events: list[RunnerEvent] = []
    mission = _mission(_do(1, MAV_CMD_CONDITION_DELAY, 60.0), _do(2, MAV_CMD_DO_SET_RELAY, 1, 1), _wp(3, 10),
                       _wp(4, 40))
    runner = MissionRunner(mission, MemoryCursor(1), events.append)
    first, second = runner.plan(max_visits=2).visits
    runner.visit_started(first, 0.0)
    runner.visit_started(second, 20.0)
    runner.tick(100.0, 0.0)
    assert not any(isinstance(e, RelayOutput) for e in events)
    assert ItemReached(1) not in events and ItemReached(2) not in events


def test_the_end_runs_the_trailing_do_items_and_reports_the_last_seq_reached_last() -> None:
    """MAVSDK's MissionRaw counts a mission finished when the last MISSION_ITEM_REACHED is the last seq: a mission
    ending in a DO_JUMP (or a DO_ item) reports it when the mission ends."""
    events: list[RunnerEvent] = []
    mission = _mission(_wp(1, 10), _wp(2, 20), _do(3, MAV_CMD_DO_SET_HOME, 1), _jump(4, 1, 1))
    runner = MissionRunner(mission, MemoryCursor(1), events.append)
    assert _drive(runner) == [1, 2, 1, 2]
    assert events[-3:] == [HomeRequest(3, True, 0.0, 0.0, 0.0), ItemReached(3), ItemReached(4)]
    assert [e for e in events if isinstance(e, HomeRequest)] == [HomeRequest(3, True, 0.0, 0.0, 0.0)] * 2


def test_a_plan_stops_at_the_first_item_that_waits_and_at_the_end_of_the_mission() -> None:
    mission = _mission(_wp(1, 10), _wp(2, 20, hold_s=3.0), _wp(3, 30),
                       MissionItem(seq=4, command=MAV_CMD_NAV_DELAY, frame=MAV_FRAME_MISSION, param1=2.0),
                       _wp(5, 40), MissionItem(seq=6, command=MAV_CMD_NAV_RETURN_TO_LAUNCH, frame=MAV_FRAME_MISSION),
                       _wp(7, 50))
    runner = MissionRunner(mission, MemoryCursor(1), lambda event: None)
    assert [v.nav.seq for v in runner.plan().visits] == [1, 2]
    assert [v.nav.seq for v in runner.plan(3).visits] == [3, 4]
    plan = runner.plan(5)
    assert [v.nav.seq for v in plan.visits] == [5, 6] and plan.ends  # nothing after RTL is driven
    assert wait_s(mission.items[1]) == 3.0 and wait_s(mission.items[3]) == 2.0 and wait_s(mission.items[0]) == 0.0
    assert wait_s(MissionItem(seq=1, command=MAV_CMD_NAV_LOITER_UNLIM)) == math.inf


def test_a_plan_stops_before_a_leg_driven_the_other_way_and_says_which_way_it_drives() -> None:
    """DO_SET_REVERSE: the rover stops on the waypoint before it (the follower's last leg) and the legs after it
    are planned, and driven, backwards until another one sets forward again."""
    mission = _mission(_wp(1, 20), _do(2, MAV_CMD_DO_SET_REVERSE, 1), _wp(3, 5), _wp(4, 0),
                       _do(5, MAV_CMD_DO_SET_REVERSE, 0), _wp(6, 0, 10))
    runner = MissionRunner(mission, MemoryCursor(1), lambda event: None)
    first = runner.plan()
    assert [v.nav.seq for v in first.visits] == [1] and not first.reverse and not first.ends
    runner.visit_started(first.visits[0], 0.0)
    second = runner.plan(first.visits[0].next_seq)
    assert [v.nav.seq for v in second.visits] == [3, 4] and second.reverse
    runner.visit_started(second.visits[0], 1.0)
    assert runner.reverse
    third = runner.plan(second.visits[1].next_seq)
    assert [v.nav.seq for v in third.visits] == [6] and not third.reverse and third.ends
    runner.start(0, restart=True)
    assert not runner.reverse  # a new run starts forwards
