"""Lockstep simulation end to end: every bundled course is completed, and the report means what it says."""

import json
import math
import subprocess
import sys

import pytest

from companion.cli import bundled_course, bundled_courses, main
from companion.mission.plan_files import load_mission
from sitl.lockstep import run_sim

REPORT_KEYS = {
    "reached", "sim_time_s", "wall_time_s", "path_length_m", "final_stop_error_m", "control_stop_error_m",
    "waypoints", "xtrack_rms_m", "xtrack_max_m", "control_xtrack_rms_m", "estimate_rms_m", "gps_rms_m",
    "gps_cep_m", "end_reason", "mode_at_end", "params",
}
# Seeds 1, 3 and 5 have no NEO-6M dropout before these courses end: on seeds 0, 2 and 4 the rover's
# GPS-lost failsafe holds it (tests/test_sim_vehicle.py), which is not what these tests look at.


@pytest.mark.parametrize("plan", [p.name for p in bundled_courses()])
def test_companion_completes_every_bundled_course(plan: str) -> None:
    mission = load_mission(bundled_course(plan))
    report = run_sim(mission, seed=3, follower="companion", gps_model="neo6m", record_track=False).report
    assert report["reached"] and report["end_reason"] == "completed" and report["mode_at_end"] == "HOLD"
    # It stops where it believes the waypoint is...
    assert report["control_stop_error_m"] < 0.6
    # ...and where it truly is, the receiver's slowly drifting bias is the limit (a few metres).
    assert report["final_stop_error_m"] < 3.0 * max(report["gps_cep_m"], 1.0)
    assert all(w["arrival_error_m"] is not None for w in report["waypoints"])


@pytest.mark.parametrize("plan", ["mdrs_urc.plan", "mdrs_hairpins.plan", "taveuni_antimeridian.plan"])
def test_oracle_stops_on_the_marker(plan: str) -> None:
    report = run_sim(load_mission(bundled_course(plan)), seed=3, follower="oracle", record_track=False).report
    assert report["reached"]
    assert report["gps"] == "perfect" and report["gps_cep_m"] < 0.001
    assert report["final_stop_error_m"] < 0.15
    assert report["xtrack_rms_m"] < 0.15


def test_rtk_is_close_to_the_oracle() -> None:
    report = run_sim(load_mission(bundled_course("mdrs_urc.plan")), seed=5, gps_model="rtk",
                     record_track=False).report
    assert report["reached"] and report["final_stop_error_m"] < 0.2 and report["xtrack_rms_m"] < 0.15


def test_same_seed_same_run_and_scores_are_consistent() -> None:
    mission = load_mission(bundled_course("purbachal_square.plan"))
    a = run_sim(mission, seed=5, record_track=False).report
    b = run_sim(mission, seed=5, record_track=False).report
    for key in ("final_stop_error_m", "xtrack_rms_m", "gps_cep_m", "sim_time_s"):
        assert a[key] == b[key]
    assert a["xtrack_max_m"] >= a["xtrack_rms_m"]
    assert a["gps_rms_m"] >= a["gps_cep_m"] * 0.8
    assert a["waypoints"][-1]["arrival_error_m"] == a["final_stop_error_m"]
    assert a["path_length_m"] == pytest.approx(160.0, rel=0.01)
    # Simulated time is at least the driving time at top speed.
    assert a["sim_time_s"] > a["path_length_m"] / 0.94


def test_paper_misreads_hairpins_but_the_companion_pivots() -> None:
    mission = load_mission(bundled_course("mdrs_hairpins.plan"))
    companion = run_sim(mission, seed=3, follower="companion", record_track=False).report
    assert companion["reached"]
    paper = run_sim(mission, seed=3, follower="paper", record_track=False, max_time_s=900).report
    # Eq. 11 calls a 165-degree hairpin a 15-degree bend: no pivot. The paper's rover swings round
    # in a loop at each hairpin, drives further, and holds its own line far worse.
    assert paper["distance_driven_m"] > 1.1 * companion["distance_driven_m"]
    assert paper["control_xtrack_rms_m"] > 3 * companion["control_xtrack_rms_m"]


def test_sim_command_writes_report_and_plot(tmp_path) -> None:
    out = tmp_path / "r.json"
    png = tmp_path / "p.png"
    code = main(["sim", "--plan", str(bundled_course("purbachal_square.plan")), "--seed", "1",
                 "--follower", "paper", "--gps", "neo6m-sbas", "--report", str(out), "--plot", str(png)])
    assert code == 0
    report = json.loads(out.read_text())
    assert report.keys() >= REPORT_KEYS
    assert report["follower"] == "paper" and report["gps"] == "neo6m-sbas"
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and png.stat().st_size > 20_000


def test_sim_command_rejects_a_bad_plan_clearly(tmp_path, capsys) -> None:
    bad = tmp_path / "bad.plan"
    bad.write_text('{"fileType": "Plan", "version": 1, "mission": {"version": 2, "items": []')
    code = main(["sim", "--plan", str(bad), "--report", str(tmp_path / "r.json")])
    assert code == 2
    err = capsys.readouterr().err
    assert "bad.plan" in err and "Traceback" not in err
    assert not (tmp_path / "r.json").exists()


def test_bench_nav_pools_followers_side_by_side(tmp_path) -> None:
    out = tmp_path / "bench.json"
    proc = subprocess.run(
        [sys.executable, "-m", "companion.cli", "bench", "nav", "--plan", str(bundled_course("purbachal_square.plan")),
         "--seeds", "2", "--json", str(out), "--workers", "2"],
        capture_output=True, text=True, timeout=300, check=True,
    )
    result = json.loads(out.read_text())
    for follower in ("companion", "paper", "pure-pursuit", "l1", "oracle"):  # the same keys for each
        s = result[follower]
        assert s["runs"] == 2
        for key in ("final_stop_error_m", "control_stop_error_m", "xtrack_rms_m", "control_xtrack_rms_m",
                    "estimate_rms_m", "gps_cep_m"):
            assert set(s[key]) == {"median", "p95", "max"}
            assert s[key]["median"] <= s[key]["p95"] <= s[key]["max"] or math.isnan(s[key]["median"])
        assert s["sim_s_per_wall_s"] > 0
        assert "purbachal_square" in s["per_plan"]
    assert result["oracle"]["final_stop_error_m"]["max"] < result["companion"]["final_stop_error_m"]["max"]
    assert "companion" in proc.stdout and "[" in proc.stderr  # a table, and progress while it ran


@pytest.mark.slow
def test_demo_writes_report_and_plot(tmp_path) -> None:
    assert main(["demo", "--output", str(tmp_path / "demo")]) == 0
    report = json.loads((tmp_path / "demo" / "report.json").read_text())
    assert report["reached"] and (tmp_path / "demo" / "track.png").exists()
    oracle = json.loads((tmp_path / "demo" / "oracle-report.json").read_text())
    assert oracle["follower"] == "oracle" and oracle["final_stop_error_m"] < 0.2
