"""The mission commands a rover runs besides waypoints (ArduPilot Rover's set): what an upload or a file may
hold, each refusal naming the item and its MAV_MISSION_RESULT, the .plan and WPL files that carry them, and
the vehicle's waits (the rover held on the spot, motors neutral, the light flashing green) on its own clock."""

from __future__ import annotations

import dataclasses
import math

import pytest

from companion.clock import ManualClock
from companion.mission import items as mi
from companion.mission.items import Mission, MissionItem
from companion.mission.plan_files import format_plan, format_wpl, parse_plan, parse_wpl
from companion.mission.runner import CurrentChanged, ItemReached
from companion.mission.validate import (
    MAV_MISSION_INVALID_PARAM1,
    MAV_MISSION_INVALID_PARAM2,
    MAV_MISSION_INVALID_PARAM3,
    MAV_MISSION_INVALID_PARAM4,
    MAV_MISSION_INVALID_PARAM5_X,
    MAV_MISSION_UNSUPPORTED,
    MAV_MISSION_UNSUPPORTED_FRAME,
    MissionError,
    validate_mission,
)
from companion.nav.mixer import MotorCommand
from companion.status_light import GoalState
from companion.vehicle import FlightMode, GoalArrived, HomeChanged, MissionItemFailed, Vehicle
from tests.vehicle_helpers import FRAME, HOME, feed_sensors, make_vehicle

HOME_ITEM = MissionItem(seq=0, command=mi.MAV_CMD_NAV_WAYPOINT, lat_deg=HOME[0], lon_deg=HOME[1])
A = FRAME.to_ll(0.0, 20.0)
B = FRAME.to_ll(20.0, 20.0)


def _at(seq: int, command: int, where: tuple[float, float] = A, **params: float) -> MissionItem:
    return MissionItem(seq=seq, command=command, lat_deg=where[0], lon_deg=where[1], **params)


def _do(seq: int, command: int, *p: float, frame: int = mi.MAV_FRAME_MISSION, **more: float) -> MissionItem:
    values = [*p, 0.0, 0.0, 0.0, 0.0][:4]
    return MissionItem(seq=seq, command=command, frame=frame, param1=values[0], param2=values[1],
                       param3=values[2], param4=values[3], **more)


def _mission(*items: MissionItem) -> Mission:
    return Mission(home=HOME_ITEM, items=items)


WP1 = _at(1, mi.MAV_CMD_NAV_WAYPOINT)

GOOD = [
    pytest.param(_at(2, mi.MAV_CMD_NAV_LOITER_TIME, B, param1=30.0, param2=math.nan), id="loiter-time"),
    pytest.param(_at(2, mi.MAV_CMD_NAV_LOITER_UNLIM, B, param3=5.0, param4=math.nan), id="loiter-unlim"),
    pytest.param(_do(2, mi.MAV_CMD_NAV_DELAY, 10.0), id="nav-delay"),
    pytest.param(_do(2, mi.MAV_CMD_NAV_DELAY, -1.0, 14, 30, -1), id="nav-delay-until-utc"),
    pytest.param(_do(2, mi.MAV_CMD_CONDITION_DELAY, 4.0), id="condition-delay"),
    pytest.param(_do(2, mi.MAV_CMD_CONDITION_DISTANCE, 5.0), id="condition-distance"),
    pytest.param(_do(2, mi.MAV_CMD_DO_JUMP, 1, 3), id="jump"),
    pytest.param(_do(2, mi.MAV_CMD_DO_JUMP, 1, -1), id="jump-forever"),
    pytest.param(_do(2, mi.MAV_CMD_DO_SET_HOME, 1), id="set-home-here"),
    pytest.param(_do(2, mi.MAV_CMD_DO_SET_HOME, 0, frame=mi.MAV_FRAME_GLOBAL_RELATIVE_ALT, lat_deg=B[0],
                     lon_deg=B[1]), id="set-home-there"),
    pytest.param(_do(2, mi.MAV_CMD_DO_SET_SERVO, 5, 1900), id="servo"),
    pytest.param(_do(2, mi.MAV_CMD_DO_REPEAT_SERVO, 6, 1200, 3, 2.0), id="repeat-servo"),
    pytest.param(_do(2, mi.MAV_CMD_DO_SET_RELAY, 0, 1), id="relay"),
    pytest.param(_do(2, mi.MAV_CMD_DO_REPEAT_RELAY, 3, -1, 1.0), id="repeat-relay"),
    pytest.param(_do(2, mi.MAV_CMD_DO_SET_REVERSE, 1), id="reverse"),
]


@pytest.mark.parametrize("item", GOOD)
def test_each_rover_command_is_accepted_and_survives_a_plan_and_a_wpl_file(item: MissionItem) -> None:
    mission = _mission(WP1, item, _at(3, mi.MAV_CMD_NAV_WAYPOINT, B))
    validate_mission(mission, "upload")
    via_plan = parse_plan(format_plan(mission), "x.plan")
    via_wpl = parse_wpl(format_wpl(mission), "x.waypoints")
    nan_is_zero = {f.name: (0.0 if isinstance(v, float) and math.isnan(v) else v)  # .plan writes NaN as null
                   for f in dataclasses.fields(item) for v in [getattr(item, f.name)]}
    assert via_plan.items[1] == MissionItem(**nan_is_zero)
    assert via_wpl.items[1].command == item.command and via_wpl.items[1].param1 == item.param1


BAD = [
    pytest.param(_at(2, mi.MAV_CMD_NAV_LOITER_TIME, param1=-1.0), MAV_MISSION_INVALID_PARAM1,
                 "loiter time (param1) -1 s is outside 0..65535 s", id="loiter-negative"),
    pytest.param(_at(2, mi.MAV_CMD_NAV_LOITER_TIME, param1=math.inf), MAV_MISSION_INVALID_PARAM1,
                 "loiter time (param1) inf is not a finite number", id="loiter-inf"),
    pytest.param(_at(2, mi.MAV_CMD_NAV_LOITER_TIME, (91.0, 0.0), param1=3.0), MAV_MISSION_INVALID_PARAM5_X,
                 "latitude 91.0 is outside -90..90", id="loiter-latitude"),
    pytest.param(dataclasses.replace(_at(2, mi.MAV_CMD_NAV_LOITER_UNLIM), frame=mi.MAV_FRAME_MISSION),
                 MAV_MISSION_UNSUPPORTED_FRAME, "frame 2 is not supported for NAV_LOITER_UNLIM (17)", id="unlim-frame"),
    pytest.param(_do(2, mi.MAV_CMD_NAV_DELAY, -1.0, 24, 0, 0), MAV_MISSION_INVALID_PARAM2,
                 "hour (UTC) (param2) 24 is outside -1..23", id="delay-hour-24"),
    pytest.param(_do(2, mi.MAV_CMD_NAV_DELAY, -1.0, -1, 60, 0), MAV_MISSION_INVALID_PARAM3,
                 "minute (UTC) (param3) 60 is outside -1..59", id="delay-minute-60"),
    pytest.param(_do(2, mi.MAV_CMD_NAV_DELAY, -1.0, -1, -1, 1.5), MAV_MISSION_INVALID_PARAM4,
                 "second (UTC) (param4) 1.5 is not a whole number (-1 leaves it out)", id="delay-second-half"),
    pytest.param(_do(2, mi.MAV_CMD_NAV_DELAY, -1.0, -1, -1, -1), MAV_MISSION_INVALID_PARAM2,
                 "needs an hour, a minute or a second in param2-4; all three are -1", id="delay-no-time"),
    pytest.param(_do(2, mi.MAV_CMD_NAV_DELAY, -2.0), MAV_MISSION_INVALID_PARAM1,
                 "delay (param1) -2 s is outside 0..65535 s", id="delay-negative"),
    pytest.param(_do(2, mi.MAV_CMD_NAV_DELAY, math.nan), MAV_MISSION_INVALID_PARAM1,
                 "delay (param1) nan is not a finite number", id="delay-nan"),
    pytest.param(_do(2, mi.MAV_CMD_CONDITION_DELAY, 1e9), MAV_MISSION_INVALID_PARAM1,
                 "delay (param1) 1e+09 s is outside 0..65535 s", id="condition-delay-huge"),
    pytest.param(_do(2, mi.MAV_CMD_CONDITION_DISTANCE, -5.0), MAV_MISSION_INVALID_PARAM1,
                 "distance (param1) -5 m is outside 0..100000 m", id="condition-distance-negative"),
    pytest.param(_do(2, mi.MAV_CMD_DO_JUMP, 9, 1), MAV_MISSION_INVALID_PARAM1,
                 "DO_JUMP target seq 9 is not an item of this mission (1..3)", id="jump-target-missing"),
    pytest.param(_do(2, mi.MAV_CMD_DO_JUMP, 2, 1), MAV_MISSION_INVALID_PARAM1,
                 "DO_JUMP to itself (target seq 2)", id="jump-to-itself"),
    pytest.param(_do(2, mi.MAV_CMD_DO_JUMP, 1.5, 1), MAV_MISSION_INVALID_PARAM1,
                 "jump target seq (param1) 1.5 is not a whole number", id="jump-target-fraction"),
    pytest.param(_do(2, mi.MAV_CMD_DO_JUMP, 1, -2), MAV_MISSION_INVALID_PARAM2,
                 "repeat count (param2) -2 is outside -1..32767", id="jump-repeat-negative"),
    pytest.param(_do(2, mi.MAV_CMD_DO_JUMP, 1, math.nan), MAV_MISSION_INVALID_PARAM2,
                 "repeat count (param2) nan is not a finite number", id="jump-repeat-nan"),
    pytest.param(_do(2, mi.MAV_CMD_DO_SET_HOME, 0), MAV_MISSION_INVALID_PARAM5_X,
                 "home at latitude 0, longitude 0", id="set-home-nowhere"),
    pytest.param(_do(2, mi.MAV_CMD_DO_SET_HOME, 2), MAV_MISSION_INVALID_PARAM1,
                 "use current position (param1) 2 is outside 0..1", id="set-home-p1"),
    pytest.param(_do(2, mi.MAV_CMD_DO_SET_SERVO, 1, 1500), MAV_MISSION_INVALID_PARAM1,
                 "servo channel 1 drives the left motor", id="servo-motor"),
    pytest.param(_do(2, mi.MAV_CMD_DO_SET_SERVO, 9, 1500), MAV_MISSION_INVALID_PARAM1,
                 "servo channel (param1) 9 is not one of the base's servos (5, 6, 7)", id="servo-missing"),
    pytest.param(_do(2, mi.MAV_CMD_DO_SET_SERVO, 5, 3000), MAV_MISSION_INVALID_PARAM2,
                 "PWM (param2) 3000 is outside 500..2500", id="servo-pwm"),
    pytest.param(_do(2, mi.MAV_CMD_DO_REPEAT_SERVO, 5, 1500, 3, 0.01), MAV_MISSION_INVALID_PARAM4,
                 "cycle time (param4) 0.01 s is outside 0.1..120 s", id="repeat-servo-cycle"),
    pytest.param(_do(2, mi.MAV_CMD_DO_REPEAT_SERVO, 5, 1500, 2.5, 1.0), MAV_MISSION_INVALID_PARAM3,
                 "repeat count (param3) 2.5 is not a whole number", id="repeat-servo-count"),
    pytest.param(_do(2, mi.MAV_CMD_DO_SET_RELAY, 4, 1), MAV_MISSION_INVALID_PARAM1,
                 "relay number (param1) 4 is outside 0..3", id="relay-missing"),
    pytest.param(_do(2, mi.MAV_CMD_DO_SET_RELAY, 0, -1), MAV_MISSION_INVALID_PARAM2,
                 "relay setting (param2) -1 is outside 0..255", id="relay-setting"),
    pytest.param(_do(2, mi.MAV_CMD_DO_REPEAT_RELAY, 0, 3, math.inf), MAV_MISSION_INVALID_PARAM3,
                 "cycle time (param3) inf is not a finite number", id="repeat-relay-cycle"),
    pytest.param(_do(2, mi.MAV_CMD_DO_SET_REVERSE, 2), MAV_MISSION_INVALID_PARAM1,
                 "direction (param1) 2 is outside 0..1", id="reverse"),
    pytest.param(_do(2, 21), MAV_MISSION_UNSUPPORTED, "command 21 is not supported (supported: NAV_WAYPOINT (16), "
                 "NAV_LOITER_UNLIM (17)", id="land"),
    pytest.param(_do(2, mi.MAV_CMD_DO_SET_RELAY, 0, 1, frame=1), MAV_MISSION_UNSUPPORTED_FRAME,
                 "frame 1 is not supported for DO_SET_RELAY (181)", id="relay-local-frame"),
]


@pytest.mark.parametrize(("item", "code", "words"), BAD)
def test_each_bad_parameter_is_refused_naming_the_item_with_its_result_code(item: MissionItem, code: int,
                                                                            words: str) -> None:
    with pytest.raises(MissionError) as info:
        validate_mission(_mission(WP1, item, _at(3, mi.MAV_CMD_NAV_WAYPOINT, B)), "upload")
    assert info.value.result_code == code and info.value.seq == 2
    assert str(info.value).startswith("upload: seq 2: ") and words in str(info.value), str(info.value)


def test_a_lap_repeated_forever_must_hold_something_to_drive() -> None:
    looping = _mission(WP1, _do(2, mi.MAV_CMD_DO_SET_RELAY, 0, 1), _do(3, mi.MAV_CMD_DO_JUMP, 2, -1))
    with pytest.raises(MissionError, match="seq 3: DO_JUMP to seq 2 repeats forever a lap with no navigation item"):
        validate_mission(looping, "upload")
    validate_mission(_mission(WP1, _do(2, mi.MAV_CMD_DO_JUMP, 1, -1)), "upload")  # a lap of WP1 forever


def test_a_plan_file_with_a_null_location_on_a_loiter_is_refused() -> None:
    text = format_plan(_mission(_at(1, mi.MAV_CMD_NAV_LOITER_TIME, param1=5.0))).replace(
        f"{A[0]}", "null", 1)
    with pytest.raises(MissionError, match="latitude"):
        parse_plan(text, "x.plan")


# ----- the vehicle's waits, on a manual clock ---------------------------------------------------------
def _armed_in_auto(mission: Mission, clock: ManualClock) -> Vehicle:
    v = make_vehicle(mission=mission)
    clock.set(feed_sensors(v, 0.0, 3.0))
    assert v.set_mode(int(FlightMode.AUTO), clock.now_s()).ok and v.arm(clock.now_s()).ok
    return v


def _run(v: Vehicle, clock: ManualClock, seconds: float, dt_s: float = 0.05) -> list:
    """Step the vehicle (base and compass fed, the rover standing at home) for ``seconds``; every step's output."""
    outputs = []
    for _ in range(round(seconds / dt_s)):
        clock.set(clock.now_s() + dt_s)
        feed_sensors(v, clock.now_s(), 0.05)
        outputs.append((clock.now_s(), v.step(clock.now_s())))
    return outputs


def test_nav_delay_holds_the_rover_neutral_for_its_time_flashing_green_then_drives_on() -> None:
    clock = ManualClock()
    v = _armed_in_auto(_mission(_do(1, mi.MAV_CMD_NAV_DELAY, 4.0), _at(2, mi.MAV_CMD_NAV_WAYPOINT)), clock)
    started_s = clock.now_s()
    events = v.take_events()
    assert CurrentChanged(1) in events and GoalArrived(GoalState.WAITING, 1) in events
    held = _run(v, clock, 3.9)
    assert all(out.command == MotorCommand(0.0, 0.0) for _, out in held)
    assert v.goal_state is GoalState.WAITING and v.follower is None and v.current_seq == 1
    assert not any(isinstance(e, ItemReached) for _, out in held for e in out.events)
    after = _run(v, clock, 0.2)
    reached = [(t, e) for t, out in after for e in out.events if isinstance(e, ItemReached)]
    assert [e.seq for _, e in reached] == [1] and reached[0][0] - started_s >= 4.0
    assert v.current_seq == 2 and v.follower is not None and v.goal_state is GoalState.NONE
    assert v.mode == FlightMode.AUTO


def test_loiter_unlimited_holds_until_the_operator_changes_mode() -> None:
    clock = ManualClock()
    here = FRAME.to_ll(0.0, 0.0)  # at the rover: arrives at once
    v = _armed_in_auto(_mission(_at(1, mi.MAV_CMD_NAV_LOITER_UNLIM, here), _at(2, mi.MAV_CMD_NAV_WAYPOINT)), clock)
    _run(v, clock, 60.0, dt_s=0.5)
    assert v.goal_state is GoalState.WAITING and v.current_seq == 1 and v.mode == FlightMode.AUTO
    assert v.set_mode(int(FlightMode.HOLD), clock.now_s()).ok and v.goal_state is GoalState.NONE


def test_do_items_act_as_the_leg_they_precede_starts() -> None:
    """DO_SET_HOME moves home; a servo within SERVO5_MIN..MAX is set; one outside them (parameters, checked
    when the item runs) is said and skipped, the mission goes on."""
    clock = ManualClock()
    mission = _mission(_do(1, mi.MAV_CMD_DO_SET_HOME, 0, frame=3, lat_deg=B[0], lon_deg=B[1]),
                       _do(2, mi.MAV_CMD_DO_SET_SERVO, 5, 1800), _do(3, mi.MAV_CMD_DO_SET_SERVO, 6, 2400),
                       _at(4, mi.MAV_CMD_NAV_WAYPOINT))
    v = _armed_in_auto(mission, clock)
    events = v.take_events()
    assert HomeChanged(B[0], B[1], 0.0) in events and v.home == (B[0], B[1], 0.0)
    assert v.outputs.outputs.servo_pwm_us[0] == 1800
    failed = [e for e in events if isinstance(e, MissionItemFailed)]
    assert [e.seq for e in failed] == [3] and v.current_seq == 4
    assert [e.seq for e in events if isinstance(e, ItemReached)] == [1, 2, 3]


# ----- in lockstep: the rover's program, a simulated rover and a scripted ground station --------------------
def test_a_lap_driven_twice_by_do_jump_then_a_timed_loiter_then_the_end_in_lockstep() -> None:
    """Home -> 1 -> 2, DO_JUMP back to 1 once (the lap twice), NAV_LOITER_TIME 5 s at 4, then 5: the ground
    station hears MISSION_ITEM_REACHED 1, 2, 1, 2, 4, 5 and MISSION_CURRENT follow the jump; at 4 the rover
    stands still with the motors neutral for the 5 s, the light flashing green, and then drives on."""
    from companion.mavlink.base import LedPattern
    from sitl.lockstep import run_sim

    def at(seq: int, e_m: float, n_m: float, command: int = mi.MAV_CMD_NAV_WAYPOINT, p1: float = 0.0) -> MissionItem:
        lat, lon = FRAME.to_ll(e_m, n_m)
        return MissionItem(seq=seq, command=command, lat_deg=lat, lon_deg=lon, param1=p1)

    loiter_s = 5.0
    mission = _mission(at(1, 0.0, 15.0), at(2, 15.0, 15.0), _do(3, mi.MAV_CMD_DO_JUMP, 1, 1),
                       at(4, 15.0, 0.0, mi.MAV_CMD_NAV_LOITER_TIME, loiter_s), at(5, 0.0, 0.0))
    result = run_sim(mission, seed=3)
    report, track = result.report, result.track
    assert report["end_reason"] == "completed" and report["reached"]
    reached = report["gcs_items_reached"]
    assert [seq for _, seq in reached] == [1, 2, 1, 2, 4, 5]
    assert [seq for _, seq in report["gcs_mission_current"]] == [1, 2, 1, 2, 4, 5]
    assert "Waiting at goal, waypoint 4: flashing green" in report["gcs_texts"]
    # The hold: from the stop at 4 until MISSION_ITEM_REACHED 4, motors neutral and the rover still.
    reached_4_s = next(t for t, seq in reached if seq == 4)
    samples = list(zip(track.t_s, track.true_en, track.duty, track.led_pattern, strict=True))
    held = [s for s in samples if reached_4_s - loiter_s + 0.2 <= s[0] <= reached_4_s - 0.2]
    assert held and all(duty == (0.0, 0.0) for _, _, duty, _ in held)
    assert all(led == LedPattern.ARRIVED for _, _, _, led in held)
    moved_m = math.dist(held[0][1], held[-1][1])
    assert moved_m < 0.05
    first_stop = next(t for t, _, duty, _ in reversed([s for s in samples if s[0] < reached_4_s])
                      if duty != (0.0, 0.0))
    # held for the time once the rover stands still (the follower's settle, at most SETTLE_TIMEOUT 2 s, first)
    assert loiter_s <= reached_4_s - first_stop <= loiter_s + 2.0 + 0.1
    later = [s for s in samples if reached_4_s + 3.0 <= s[0] <= reached_4_s + 4.0]
    assert later and math.dist(later[-1][1], held[-1][1]) > 0.5  # and then it drove on


def test_the_fence_check_follows_the_jump_back_and_checks_a_loiters_leg() -> None:
    """With FENCE_ENABLE, AUTO refuses a mission whose legs, driven as the jumps drive them, cross the fence: here
    only the leg back from 3 to 1 that the DO_JUMP adds goes through the exclusion circle (and a loiter item's
    leg is a leg like a waypoint's)."""
    from companion.nav.fence import Fence
    from companion.params import Params
    from companion.refusals import MissionCrossesFence

    def at(seq: int, e_m: float, n_m: float, command: int = mi.MAV_CMD_NAV_WAYPOINT) -> MissionItem:
        lat, lon = FRAME.to_ll(e_m, n_m)
        return MissionItem(seq=seq, command=command, lat_deg=lat, lon_deg=lon, param1=1.0)

    centre = FRAME.to_ll(8.0, 32.0)  # 2.8 m from the line 3 -> 1, 12 m from the others
    fence = Fence.from_items([MissionItem(seq=0, command=5004, frame=0, param1=3.0, lat_deg=centre[0],
                                          lon_deg=centre[1])])
    lap = _mission(at(1, 0.0, 20.0), at(2, 20.0, 20.0), at(3, 20.0, 40.0, mi.MAV_CMD_NAV_LOITER_TIME),
                   _do(4, mi.MAV_CMD_DO_JUMP, 1, 1), at(5, 20.0, 50.0))
    for mission, refused in ((lap, True), (dataclasses.replace(lap, items=lap.items[:3] + lap.items[4:]), False)):
        v = make_vehicle(Params(values={"FENCE_ENABLE": 1.0}), mission=mission)
        v.set_fence(fence)
        t = feed_sensors(v, 0.0, 3.0)
        result = v.set_mode(int(FlightMode.AUTO), t)
        assert result.ok and not v.armed
        armed = v.arm(t)
        assert armed.ok is not refused
        if refused:
            assert isinstance(armed.refusal, MissionCrossesFence)
            assert (armed.refusal.leg.from_seq, armed.refusal.leg.to_seq) == (3, 1)


def test_random_items_are_refused_or_accepted_and_then_walked_without_an_error() -> None:
    """A fuzz of the validator and the runner's walk: 10,000 missions of random supported commands with params
    drawn from the awkward values (NaN, infinities, huge, negative, fractions, seqs out of range). Each is
    refused with a MissionError or accepted; an accepted one is planned and driven to its end without raising."""
    import random

    from companion.mission.runner import MemoryCursor, MissionRunner

    rng = random.Random(10)
    awkward = [math.nan, math.inf, -math.inf, 3.4e38, -1.0, -2.0, 0.0, 0.5, 1.0, 2.0, 3.0, 5.0, 6.0, 1500.0,
               65536.0, -32768.0]
    commands = sorted(mi.SUPPORTED_COMMANDS)
    accepted = 0
    for _ in range(10_000):
        n = rng.randint(1, 6)
        items = []
        for seq in range(1, n + 1):
            lat, lon = (rng.choice([A[0], 91.0, math.nan]), rng.choice([A[1], 200.0, -math.inf])) \
                if rng.random() < 0.2 else A
            params = [rng.choice(awkward) if rng.random() < 0.5 else float(rng.randint(-1, n + 1)) for _ in range(4)]
            items.append(MissionItem(seq=seq, command=rng.choice(commands), frame=rng.choice([0, 2, 3, 1]),
                                     param1=params[0], param2=params[1], param3=params[2], param4=params[3],
                                     lat_deg=lat, lon_deg=lon))
        mission = _mission(*items)
        try:
            validate_mission(mission, "upload")
        except MissionError:
            continue
        accepted += 1
        runner = MissionRunner(mission, MemoryCursor(1), lambda event: None)
        seq = None
        for _ in range(50):  # a lap repeated forever never ends: 50 visits are enough
            plan = runner.plan(seq, max_visits=1)
            if not plan.visits:
                runner.complete(plan.trailing)
                break
            runner.visit_started(plan.visits[0], 0.0)
            runner.tick(1e9, 0.0)
            seq = plan.visits[0].next_seq
    assert accepted > 250  # the fuzz reaches the runner, not only the validator


def test_a_plan_files_do_jump_names_its_target_by_do_jump_id() -> None:
    """QGroundControl's DO_JUMP param1 is the target's doJumpId: equal to the seq in a file QGC wrote (our own
    files too), mapped to the seq when a file numbers its items otherwise."""
    import json

    mission = _mission(WP1, _at(2, mi.MAV_CMD_NAV_WAYPOINT, B), _do(3, mi.MAV_CMD_DO_JUMP, 1, 2))
    doc = json.loads(format_plan(mission))
    assert [item["doJumpId"] for item in doc["mission"]["items"]] == [1, 2, 3]
    assert parse_plan(json.dumps(doc), "x.plan").items == mission.items
    for item, jump_id in zip(doc["mission"]["items"], (10, 20, 30), strict=True):
        item["doJumpId"] = jump_id
    doc["mission"]["items"][2]["params"][0] = 20
    assert parse_plan(json.dumps(doc), "x.plan").items[2].param1 == 2.0


def test_do_set_reverse_drives_the_rover_backwards_along_the_leg_in_lockstep() -> None:
    """North 20 m, DO_SET_REVERSE 1, back south to 5 m, DO_SET_REVERSE 0, east 10 m: the rover stops on 1 and
    backs down the leg to 3 (both wheels turning backwards, along the line), then drives forwards to 5."""
    from sitl.lockstep import run_sim

    def at(seq: int, e_m: float, n_m: float) -> MissionItem:
        lat, lon = FRAME.to_ll(e_m, n_m)
        return MissionItem(seq=seq, command=mi.MAV_CMD_NAV_WAYPOINT, lat_deg=lat, lon_deg=lon)

    mission = _mission(at(1, 0.0, 20.0), _do(2, mi.MAV_CMD_DO_SET_REVERSE, 1), at(3, 0.0, 5.0),
                       _do(4, mi.MAV_CMD_DO_SET_REVERSE, 0), at(5, 10.0, 5.0))
    result = run_sim(mission, seed=3)
    report, track = result.report, result.track
    assert report["end_reason"] == "completed" and report["control_stop_error_m"] < 0.5
    reached = dict((seq, t) for t, seq in report["gcs_items_reached"])
    assert sorted(reached) == [1, 2, 3, 4, 5] and reached[1] < reached[2] < reached[3] < reached[4] < reached[5]
    samples = list(zip(track.t_s, track.true_en, track.duty, strict=True))
    backing = [(en, duty) for t, en, duty in samples if reached[2] + 3.0 < t < reached[3]]
    assert backing and sum(duty[0] < 0.0 and duty[1] < 0.0 for _, duty in backing) >= 0.9 * len(backing)
    assert backing[0][0][1] - backing[-1][0][1] > 10.0  # and it moved south, rear first
    # along the leg (the NEO-6M's metres of error included, and the drawn rover's side slip: 2.86 m with the
    # nominal rover, 3.08 m with seed 3's)
    assert max(abs(en[0]) for en, _ in backing) < 3.5
    forwards = [duty for t, _, duty in samples if reached[4] + 4.0 < t < reached[5] - 2.0]
    assert forwards and all(duty[0] > 0.0 and duty[1] > 0.0 for duty in forwards)


def test_do_change_speed_minus_2_goes_back_to_the_default_speed_for_the_legs_after_it() -> None:
    clock = ManualClock()
    north = [FRAME.to_ll(0.0, n_m) for n_m in (10.0, 20.0, 30.0)]
    mission = _mission(_at(1, mi.MAV_CMD_NAV_WAYPOINT, north[0]), _do(2, mi.MAV_CMD_DO_CHANGE_SPEED, 1, 0.5),
                       _at(3, mi.MAV_CMD_NAV_WAYPOINT, north[1]), _do(4, mi.MAV_CMD_DO_CHANGE_SPEED, 1, -2),
                       _at(5, mi.MAV_CMD_NAV_WAYPOINT, north[2]))
    v = _armed_in_auto(mission, clock)
    assert v.follower is not None
    default_mps = v.follower_config.cruise_speed_mps
    assert [leg.speed_mps for leg in v.follower.legs] == [default_mps, 0.5, default_mps]


@pytest.mark.parametrize(("hms", "now", "expected_s"), [
    ((12, 0, 0), (11, 0, 0), 3600.0),               # later today
    ((12, 0, 0), (13, 0, 0), 23 * 3600.0),          # passed: tomorrow
    ((12, 0, 0), (12, 0, 0), 0.0),                  # now
    ((-1, 10, -1), (11, 5, 30), 270.0),             # 10 past the hour, second left out: 10:00
    ((-1, 10, -1), (11, 15, 0), 55 * 60.0),         # 10 past the next hour
    ((-1, -1, 0), (11, 5, 30), 30.0),               # the next whole minute
    ((0, 0, 0), (23, 59, 59.5), 0.5),               # midnight across the day's end
])
def test_seconds_until_a_utc_time_of_day_as_ardupilots_rtc(hms: tuple[int, int, int], now: tuple[float, ...],
                                                           expected_s: float) -> None:
    from companion.mission.runner import seconds_until_utc
    now_s = now[0] * 3600.0 + now[1] * 60.0 + now[2]
    assert seconds_until_utc(*hms, now_s) == pytest.approx(expected_s)


def test_nav_delay_until_a_utc_time_holds_the_rover_until_then_by_the_gps_clock() -> None:
    """The fixes say 11:59:50 UTC at t=0: a delay until 12:00:00 holds about 10 s less the time armed."""
    from companion.vehicle import DelayUntilUtc
    clock = ManualClock()
    v = make_vehicle(mission=_mission(_do(1, mi.MAV_CMD_NAV_DELAY, -1.0, 12, 0, 0), _at(2, mi.MAV_CMD_NAV_WAYPOINT)))
    utc0_s = 11 * 3600.0 + 59 * 60.0 + 50.0
    v.on_gps(HOME[0], HOME[1], 0.0, 0.0, True, 0.0, utc_s_of_day=utc0_s)
    clock.set(feed_sensors(v, 0.0, 3.0))
    assert v.set_mode(int(FlightMode.AUTO), clock.now_s()).ok and v.arm(clock.now_s()).ok
    held = _run(v, clock, 10.0 - clock.now_s() - 0.1)
    first_s, first = held[0]
    delays = [e for e in first.events if isinstance(e, DelayUntilUtc)]
    assert len(delays) == 1 and delays[0].seq == 1 and delays[0].delay_s == pytest.approx(10.0 - first_s)
    assert all(out.command == MotorCommand(0.0, 0.0) for _, out in held) and v.current_seq == 1
    after = _run(v, clock, 0.3)
    reached = [t for t, out in after for e in out.events if isinstance(e, ItemReached) and e.seq == 1]
    assert reached and 10.0 - 0.06 <= reached[0] <= 10.0 + 0.1  # 12:00:00 by the fixes' clock
    assert v.current_seq == 2 and v.follower is not None


def test_nav_delay_until_a_utc_time_without_a_gps_time_does_not_wait_and_says_so() -> None:
    from companion.mavlink.texts import event_text
    from companion.vehicle import DelayUntilUtc
    clock = ManualClock()
    v = _armed_in_auto(_mission(_do(1, mi.MAV_CMD_NAV_DELAY, -1.0, 12, 0, 0), _at(2, mi.MAV_CMD_NAV_WAYPOINT)), clock)
    outputs = _run(v, clock, 0.2)
    delays = [e for _, out in outputs for e in out.events if isinstance(e, DelayUntilUtc)]
    assert delays == [DelayUntilUtc(1, None)]
    assert "no UTC time from the GPS yet" in event_text(delays[0])[1]
    assert v.current_seq == 2 and v.follower is not None


def test_nav_delay_until_a_utc_time_in_lockstep_waits_for_the_receivers_clock() -> None:
    """The simulated receiver's clock starts at 12:00:00 UTC at sim time 0: a NAV_DELAY until minute 1 (hour
    and second left out) after waypoint 1 holds the rover there until 12:01:00, sim time 60 s, then goes on;
    the ground station hears ArduPilot's "Delaying N sec"."""
    from sitl.lockstep import run_sim

    lat, lon = FRAME.to_ll(0.0, 10.0)
    wp1 = MissionItem(seq=1, command=mi.MAV_CMD_NAV_WAYPOINT, lat_deg=lat, lon_deg=lon)
    lat, lon = FRAME.to_ll(0.0, 16.0)
    wp3 = MissionItem(seq=3, command=mi.MAV_CMD_NAV_WAYPOINT, lat_deg=lat, lon_deg=lon)
    result = run_sim(_mission(wp1, _do(2, mi.MAV_CMD_NAV_DELAY, -1.0, -1, 1, -1), wp3), seed=2, gps_model="rtk",
                     record_track=False)
    report = result.report
    assert report["end_reason"] == "completed" and report["reached"]
    reached = dict((seq, t) for t, seq in report["gcs_items_reached"])
    assert reached[1] < 50.0  # at waypoint 1 well before 12:01
    assert 60.0 <= reached[2] <= 60.5
    assert reached[3] > reached[2] + 5.0
    delaying = [t for t in report["gcs_texts"] if t.startswith("Delaying ")]
    assert len(delaying) == 1 and 10 <= int(delaying[0].split()[1]) <= 60 - reached[1] + 1
