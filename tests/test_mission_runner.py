"""The mission runner: one cursor (the store's), items started, verified and completed as AP_Mission does."""

from __future__ import annotations

from companion.mission.items import MAV_CMD_DO_CHANGE_SPEED, MAV_CMD_NAV_WAYPOINT, Mission, MissionItem
from companion.mission.runner import CurrentChanged, ItemReached, MemoryCursor, MissionRunner, RunnerEvent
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
    assert events == [CurrentChanged(1), ItemReached(1), ItemReached(2), CurrentChanged(3)]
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
