"""The simulator drives the rover's own program: parameters, fence, failsafes and ground-station start.

``rover-companion sim`` builds the runtime the rover runs (vehicle modes, arming, failsafes, fence,
mission protocol, base link) and starts the mission as a ground station does; these tests check
what a user sees of that: ``--param`` is a vehicle parameter, the plan's fence is uploaded and
enforced, a failsafe ends the run with its reason, and the paper's method is a follower the
vehicle selects by NAV_FOLLOWER.
"""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from companion.cli import bundled_course, main
from companion.mission.plan_files import load_mission
from companion.mission.plan_zones import load_plan_zones
from sitl.bench import run_bench
from sitl.lockstep import run_sim

SQUARE = "purbachal_square.plan"  # 40 m north, east, south, west from home at 23.84105, 90.5211
CLEAR_SEED = 3  # no NEO-6M dropout before the square is done
DROPOUT_SEED = 2  # the NEO-6M drops out at about 110 s


def _square_with_fence(tmp_path: Path) -> Path:
    """The square with an inclusion fence whose north edge (22 m north of home) cuts the first leg."""
    doc = json.loads(bundled_course(SQUARE).read_text())
    doc["geoFence"] = {"version": 2, "circles": [], "polygons": [{
        "inclusion": True, "version": 1,
        "polygon": [[23.84090, 90.52095], [23.84125, 90.52095], [23.84125, 90.52165], [23.84090, 90.52165]],
    }]}
    path = tmp_path / "fenced_square.plan"
    path.write_text(json.dumps(doc))
    return path


def _sim(tmp_path: Path, plan: Path, *args: str) -> dict:
    out = tmp_path / "report.json"
    assert main(["sim", "--plan", str(plan), "--report", str(out), *args]) == 0
    return json.loads(out.read_text())


def test_a_fence_that_cuts_the_course_is_refused_before_the_rover_moves(tmp_path: Path) -> None:
    """With FENCE_ENABLE the ground station's switch to AUTO is refused: the first leg (north 40 m) leaves
    the fence 22 m out, and the STATUSTEXT names the leg (the fence failsafe while driving is tested in
    tests/test_vehicle.py and tests/test_param_consumers.py)."""
    plan = _square_with_fence(tmp_path)
    assert len(load_plan_zones(plan).fence) == 4
    report = _sim(tmp_path, plan, "--seed", str(CLEAR_SEED), "--param", "FENCE_ENABLE=1", "--max-time", "30")
    assert report["reached"] is False and report["end_reason"] == "not_started"
    assert report["params"]["FENCE_ENABLE"] == 1.0
    assert "Leg rover->1 leaves inclusion polygon 1" in report["gcs_texts"]
    assert report["distance_driven_m"] < 0.5


def test_the_same_fence_not_enforced_is_only_uploaded(tmp_path: Path) -> None:
    report = _sim(tmp_path, _square_with_fence(tmp_path), "--seed", str(CLEAR_SEED))
    assert report["reached"] is True and report["end_reason"] == "completed"
    assert report["params"].get("FENCE_ENABLE", 0.0) == 0.0


def test_the_paper_follower_runs_through_the_same_vehicle(tmp_path: Path) -> None:
    """NAV_FOLLOWER=1 is the paper's method: the fence refuses its mission as it refuses ours."""
    report = _sim(tmp_path, _square_with_fence(tmp_path), "--seed", str(CLEAR_SEED), "--follower", "paper",
                  "--param", "FENCE_ENABLE=1", "--max-time", "30")
    assert report["params"]["NAV_FOLLOWER"] == 1.0
    assert report["end_reason"] == "not_started" and "Leg rover->1 leaves inclusion polygon 1" in report["gcs_texts"]


def test_param_reaches_the_vehicle(tmp_path: Path) -> None:
    plan = bundled_course(SQUARE)
    base = _sim(tmp_path, plan, "--seed", str(CLEAR_SEED))
    slow = _sim(tmp_path, plan, "--seed", str(CLEAR_SEED), "--param", "CRUISE_SPEED=0.4")
    assert slow["params"]["CRUISE_SPEED"] == 0.4 and base["reached"] and slow["reached"]
    # 160 m at 0.4 m/s instead of 0.75 m/s: far longer.
    assert slow["sim_time_s"] > base["sim_time_s"] + 120.0


@pytest.mark.parametrize(("arg", "words"), [("NO_SUCH_PARAM=1", "NO_SUCH_PARAM"), ("XTRK_P=99", "outside"),
                                            ("XTRK_P", "NAME=VALUE"), ("XTRK_P=fast", "not a number")])
def test_bad_param_is_refused_clearly(tmp_path: Path, capsys: pytest.CaptureFixture[str], arg: str,
                                      words: str) -> None:
    out = tmp_path / "r.json"
    try:
        code = main(["sim", "--plan", str(bundled_course(SQUARE)), "--report", str(out), "--param", arg])
    except SystemExit as exc:  # argparse's own refusal of a malformed NAME=VALUE
        code = exc.code
    assert code == 2
    err = capsys.readouterr().err
    assert words in err and "Traceback" not in err
    assert not out.exists()


def test_a_gps_dropout_is_ridden_through_or_ends_the_run_in_hold_by_parameter() -> None:
    """The simulated NEO-6M drops out for 2-10 s about every ten minutes: the vehicle rides it through on
    its estimate (FS_DR_TIMEOUT 12 s) and completes; with no dead reckoning allowed and no resume
    (FS_DR_TIMEOUT 0, FS_GPS_RESUME 0) it holds at the dropout and waits for the operator."""
    mission = load_mission(bundled_course(SQUARE))
    report = run_sim(mission, seed=DROPOUT_SEED, record_track=False).report
    assert report["end_reason"] == "completed" and report["gps_outages"] >= 1 and report["gps_holds"] == 0
    assert "GPS lost: driving on estimate up to 12 s" in report["gcs_texts"]
    report = run_sim(mission, seed=DROPOUT_SEED, record_track=False,
                     param_values={"FS_DR_TIMEOUT": 0.0, "FS_GPS_RESUME": 0}).report
    assert report["reached"] is False
    assert report["end_reason"] == "gps_lost" and report["mode_at_end"] == "HOLD"
    assert any(text.startswith("GPS lost") and text.endswith(": holding") for text in report["gcs_texts"])


def test_the_mission_is_started_as_a_ground_station_starts_it() -> None:
    report = run_sim(load_mission(bundled_course(SQUARE)), seed=CLEAR_SEED, record_track=False).report
    texts = report["gcs_texts"]
    assert "Armed" in texts and "Mission complete: stopped on the last waypoint" in texts
    assert texts.index("Armed") < texts.index("Mission complete: stopped on the last waypoint")
    assert report["mission_started_at_s"] is not None and report["mission_started_at_s"] < 5.0


@pytest.mark.slow
def test_bench_figures_do_not_depend_on_the_number_of_workers() -> None:
    plans = [bundled_course(SQUARE)]
    one = run_bench(plans, 2, workers=1)
    two = run_bench(plans, 2, workers=2)
    timing = {"sim_s_per_wall_s", "wall_s", "workers"}

    def figures(result: dict) -> dict:
        out = {}
        for key, value in result.items():
            if key in timing:
                continue
            if isinstance(value, dict):
                out[key] = figures(value)
            else:
                out[key] = value
        return out

    assert figures(one) == figures(two)
    assert one["workers"] == 1 and two["workers"] == 2 and one["wall_s"] > 0 and two["wall_s"] > 0


def test_the_status_light_follows_the_urc_rule() -> None:
    """Red while driving autonomously, flashing green once the mission is complete (what the base reports)."""
    from companion.mavlink.base import LedPattern

    result = run_sim(load_mission(bundled_course(SQUARE)), seed=CLEAR_SEED)
    report, track = result.report, result.track
    assert report["reached"]
    started = report["mission_started_at_s"]
    driving = [p for t, p, mode in zip(track.t_s, track.led_pattern, track.mode, strict=True)
               if t > started + 2.0 and mode == "drive"]
    assert driving and all(p == LedPattern.AUTONOMOUS for p in driving)
    assert report["base_stats"]["led_pattern"] == LedPattern.ARRIVED
