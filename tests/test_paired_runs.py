"""The paired comparison of bench nav runs (tools/paired_runs.py) and the per-run rows it reads."""

from __future__ import annotations

import math
import sys
from pathlib import Path

from companion.cli import bundled_course
from sitl.bench import run_bench

sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "tools"))
import paired_runs  # noqa: E402


def _row(plan: str, seed: int, follower: str, stop_m: float, reached: bool = True) -> dict:
    return {"plan": plan, "seed": seed, "follower": follower, "reached": reached, "final_stop_error_m": stop_m,
            "control_stop_error_m": stop_m / 10.0, "control_xtrack_rms_m": 0.1, "control_legs_xtrack_rms_m": 0.1}


def test_runs_are_paired_by_plan_and_seed_and_stops_only_when_both_completed() -> None:
    rows = [_row("a", 0, "companion", 1.0), _row("a", 0, "pure-pursuit", 1.5),
            _row("a", 1, "companion", 2.0), _row("a", 1, "pure-pursuit", 1.0),
            _row("b", 0, "companion", 3.0), _row("b", 0, "pure-pursuit", 0.5, reached=False),
            _row("b", 1, "companion", 0.2)]  # no twin
    stops = paired_runs.paired_differences(rows, "companion", "pure-pursuit", "final_stop_error_m")
    assert sorted(stops) == [-0.5, 1.0]
    assert len(paired_runs.paired_differences(rows, "companion", "pure-pursuit", "control_xtrack_rms_m")) == 3


def test_the_bootstrap_interval_holds_the_median_and_narrows_with_more_pairs() -> None:
    few = [0.3, -0.2, 0.1, 0.5, -0.4, 0.2, 0.0, 0.1]
    lo, hi = paired_runs.bootstrap_median_ci(few)
    assert lo <= 0.1 <= hi and lo < hi
    assert paired_runs.bootstrap_median_ci(few) == (lo, hi)  # seeded
    lo8, hi8 = paired_runs.bootstrap_median_ci(few * 8)
    assert hi8 - lo8 < hi - lo


def test_bench_nav_keeps_every_runs_figures_for_the_pairing() -> None:
    result = run_bench([bundled_course("purbachal_square.plan")], 1, followers=["companion", "pure-pursuit"],
                       workers=1)
    rows = result["rows"]
    assert [(r["plan"], r["seed"], r["follower"]) for r in rows] == [
        ("purbachal_square", 0, "companion"), ("purbachal_square", 0, "pure-pursuit")]
    assert rows[0]["final_stop_error_m"] == result["companion"]["final_stop_error_m"]["median"]
    report = paired_runs.compare(result, "companion", "pure-pursuit")
    diff = report["keys"]["final_stop_error_m"]
    assert diff["pairs"] == 1
    assert math.isclose(diff["median_diff"], round(rows[0]["final_stop_error_m"] - rows[1]["final_stop_error_m"], 4))
