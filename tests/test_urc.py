"""The URC rules (issue 10, item 4) on the rover's own program in lockstep with the simulated world.

* the status light the base actually shows (the stand-in's state, or the firmware's pins under simavr): red
  while AUTO or RTL drives, blue in MANUAL, flashing green at the goal for as long as the rover waits there,
  with a STATUSTEXT on arrival;
* an abort (RTL with RTL_TARGET 3) drives back to the previous goal, the last waypoint reached.
"""

from __future__ import annotations

import math
from pathlib import Path

import pytest
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from companion.mavlink.base import LedPattern
from companion.mission.items import MAV_CMD_NAV_WAYPOINT, Mission, MissionItem
from companion.nav.geo import LocalFrame
from companion.status_light import GoalState, status_light
from companion.vehicle import FlightMode, RtlDestination
from sitl.truth import TruthWriter, read_truth
from tests.failsafe_rig import Rig

HOME = (38.40645, -110.79192)
FRAME = LocalFrame(*HOME)
RED, GREEN, BLUE, DARK = (True, False, False), (False, True, False), (False, False, True), (False, False, False)


def _mission(*points_en: tuple[float, float]) -> Mission:
    home = MissionItem(seq=0, command=MAV_CMD_NAV_WAYPOINT, lat_deg=HOME[0], lon_deg=HOME[1])
    items = []
    for seq, (e_m, n_m) in enumerate(points_en, start=1):
        lat, lon = FRAME.to_ll(e_m, n_m)
        items.append(MissionItem(seq=seq, command=MAV_CMD_NAV_WAYPOINT, lat_deg=lat, lon_deg=lon))
    return Mission(home=home, items=tuple(items))


def _lights(rig: Rig, seconds: float, truth: TruthWriter | None = None) -> list[tuple[bool, bool, bool]]:
    """What the base's light shows at every 50 ms step for ``seconds`` (and the truth file's rows)."""
    shown = []
    for _ in range(round(seconds / 0.05)):
        rig.step()
        shown.append(rig.world.led)
        if truth is not None:
            truth(rig.world)
    return shown


def _distance_m(rig: Rig, e_m: float, n_m: float) -> float:
    here_e, here_n = rig.world.position_en()
    return math.hypot(here_e - e_m, here_n - n_m)


@pytest.mark.parametrize(("mode", "armed", "goal", "pattern"), [
    (FlightMode.AUTO, True, GoalState.NONE, LedPattern.AUTONOMOUS),
    (FlightMode.RTL, True, GoalState.NONE, LedPattern.AUTONOMOUS),
    (FlightMode.GUIDED, True, GoalState.NONE, LedPattern.AUTONOMOUS),
    (FlightMode.MANUAL, True, GoalState.NONE, LedPattern.TELEOPERATED),
    (FlightMode.HOLD, True, GoalState.ARRIVED, LedPattern.ARRIVED),
    (FlightMode.HOLD, False, GoalState.ARRIVED, LedPattern.ARRIVED),
    (FlightMode.AUTO, True, GoalState.WAITING, LedPattern.ARRIVED),  # a waiting item: green, not red
    (FlightMode.GUIDED, True, GoalState.ARRIVED, LedPattern.ARRIVED),  # at the go-to point
    (FlightMode.HOLD, True, GoalState.NONE, LedPattern.OFF),
    (FlightMode.AUTO, False, GoalState.NONE, LedPattern.OFF),
    (FlightMode.MANUAL, False, GoalState.NONE, LedPattern.OFF),
])
def test_the_light_rule(mode: FlightMode, armed: bool, goal: GoalState, pattern: int) -> None:
    assert status_light(mode, armed, goal) == pattern


@pytest.mark.parametrize("base", ["sim", pytest.param("simavr", marks=pytest.mark.firmware)])
def test_the_base_shows_red_driving_green_flashing_at_the_goal_and_blue_in_manual(base: str, tmp_path: Path) -> None:
    truth = TruthWriter(tmp_path / "truth.csv")
    with Rig(_mission((0.0, 20.0)), {}, base=base) as rig:
        rig.run_until(rig.driving, 90.0, "driving the mission in AUTO")
        assert set(_lights(rig, 3.0)) == {RED}
        rig.run_until(lambda: rig.vehicle.mode == FlightMode.HOLD, 90.0, "the mission complete")
        (arrived_s,) = rig.said("Goal reached, waypoint 1: light flashing green")
        assert _distance_m(rig, 0.0, 20.0) < 1.5
        rig.run_for(0.5)  # the light follows within a cycle and a BASE_LED frame
        truth_from = rig.t_s
        shown = _lights(rig, 4.0, truth)
        assert set(shown) == {GREEN, DARK}
        # 1 Hz: on for half a second, off for half a second, as long as the rover waits there
        changes = sum(1 for a, b in zip(shown, shown[1:], strict=False) if a != b)
        assert 7 <= changes <= 9
        assert shown.count(GREEN) == pytest.approx(shown.count(DARK), abs=4)
        rig.set_mode(FlightMode.MANUAL)
        rig.run_for(0.5)
        assert set(_lights(rig, 1.0, truth)) == {BLUE}
        assert arrived_s > 0
    truth.close()
    rows = read_truth(tmp_path / "truth.csv")  # the truth file's led column: what the base showed, at 10 Hz
    at_goal = [r.led for r in rows if truth_from < r.t_s <= truth_from + 4.0]
    assert 39 <= len(at_goal) <= 41 and set(at_goal) == {"green", "off"} and 16 <= at_goal.count("green") <= 24
    assert rows[-1].led == "blue"


def test_rtl_with_rtl_target_3_returns_to_the_last_waypoint_reached() -> None:
    """The URC abort: RTL mid-mission goes back to the previous goal, not home."""
    mission = _mission((0.0, 25.0), (25.0, 25.0), (25.0, 70.0))
    with Rig(mission, {"RTL_TARGET": int(RtlDestination.PREVIOUS_GOAL)}) as rig:
        rig.run_until(lambda: rig.vehicle.previous_goal is not None and rig.vehicle.previous_goal.seq == 2, 150.0,
                      "waypoint 2 reached")
        rig.run_until(lambda: _distance_m(rig, 25.0, 25.0) > 10.0, 60.0, "on the way to waypoint 3")
        abort_s = rig.t_s
        rig.set_mode(FlightMode.RTL)
        rig.run_until(lambda: rig.vehicle.mode == FlightMode.RTL, 1.0, "RTL")
        assert rig.acks_of(mavlink.MAV_CMD_DO_SET_MODE, abort_s) == [mavlink.MAV_RESULT_ACCEPTED]
        assert rig.said("RTL back to the previous goal, waypoint 2", abort_s)
        assert set(_lights(rig, 2.0)) == {RED}  # RTL drives: autonomous
        rig.run_until(lambda: rig.vehicle.mode == FlightMode.HOLD, 60.0, "RTL arriving")
        assert rig.said("Back at the previous goal, waypoint 2", abort_s)
        rig.run_for(2.0)
        assert _distance_m(rig, 25.0, 25.0) < 1.5  # RTK: at the goal, 35 m from home
        assert rig.vehicle.current_seq == 3  # the mission stays where it was, for a resume


def test_rtl_target_0_still_returns_home() -> None:
    mission = _mission((0.0, 25.0), (25.0, 25.0), (25.0, 70.0))
    with Rig(mission, {}) as rig:
        rig.run_until(lambda: rig.vehicle.previous_goal is not None and rig.vehicle.previous_goal.seq == 2, 150.0,
                      "waypoint 2 reached")
        rig.run_for(5.0)
        rig.set_mode(FlightMode.RTL)
        rig.run_until(lambda: rig.vehicle.mode == FlightMode.HOLD and rig.said("Home reached"), 90.0, "home")
        rig.run_for(2.0)
        assert _distance_m(rig, 0.0, 0.0) < 1.5
