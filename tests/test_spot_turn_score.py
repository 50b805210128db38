"""The whole-run cross-track with the samples turning on the spot: one rule for every follower.

``control_xtrack_rms_m`` scores the samples a follower drives (DRIVE); a follower that stops and turns
on the spot whenever its heading error grows (PX4's pure pursuit above RD_TRANS_DRV_TRN) is not scored
while it stands off the line turning. ``control_xtrack_with_turns_rms_m`` adds those samples, for ours'
pivots at corners alike, and ``spot_turns`` / ``spot_turn_s`` say how often and how long each turned.
"""

from __future__ import annotations

from companion.cli import bundled_course
from companion.mission.plan_files import load_mission
from companion.mission.plan_zones import load_plan_zones
from sitl.lockstep import run_sim


def _report(follower: str) -> dict:
    plan = bundled_course("purbachal_square.plan")
    return run_sim(load_mission(plan), zones=load_plan_zones(plan), seed=1, follower=follower, gps_model="rtk",
                   record_track=False).report


def test_ours_turns_on_the_spot_once_at_each_pivot_corner_and_pure_pursuit_at_least_as_often() -> None:
    ours, pp = _report("companion"), _report("pure-pursuit")
    for r in (ours, pp):
        assert r["end_reason"] == "completed"
        assert r["spot_turn_s"] > 0.0
        assert r["control_xtrack_with_turns_rms_m"] > 0.0
    assert ours["spot_turns"] == 3  # purbachal_square's three 90-degree corners, one pivot each
    assert pp["spot_turns"] >= 3
    # A 90-degree pivot at this rover's pivot rates takes more than a second.
    assert ours["spot_turn_s"] >= 3 * 1.0
