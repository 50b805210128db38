"""Sweep CORNER_CUT (how far a planned arc may pass inside a corner's waypoint) on tuning seeds.

The procedure (docs/benchmarks.md, "CORNER_CUT"): the bundled courses whose corners are driven on arcs
with the default WP_PIVOT_ANGLE (mdrs_urc, tromso_high_lat), seeds 300-305 with the NEO-6M and 300-302
with RTK (the benchmark uses 0..24), through the rover's own program in the lockstep simulator, as
``bench nav`` runs it. Beside the cuts, the same runs with step corners (CORNER_TYPE 0, the corner
handling before the arcs) and pure pursuit's, for reference. Each line: the medians of the whole-run
own cross-track, the legs' own cross-track, the own stop, and the mean mission time.

    .venv/bin/python tools/corner_cut_sweep.py --json docs/bench/corner-cut-sweep.json
"""

from __future__ import annotations

import argparse
import json
import statistics
from pathlib import Path

from companion.cli import bundled_courses
from sitl.bench import run_bench

COURSES = ("mdrs_urc", "tromso_high_lat")
RUNS = (("neo6m", 6), ("rtk", 3))  # (receiver, seeds from FIRST_SEED)
FIRST_SEED = 300
KEYS = ("control_xtrack_rms_m", "control_legs_xtrack_rms_m", "mission_time_s", "control_stop_error_m",
        "final_stop_error_m")


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--json", required=True, help="where to write every setting's figures")
    parser.add_argument("--cuts", default="0,0.4,0.3,0.2,0.12", help="CORNER_CUT values (m), comma-separated")
    parser.add_argument("--workers", type=int, default=2)
    args = parser.parse_args()
    plans = [str(p) for p in bundled_courses() if any(c in p.name for c in COURSES)]
    settings: list[tuple[str, str, dict[str, float]]] = [
        (f"CORNER_CUT {cut}", "companion", {"CORNER_CUT": float(cut)}) for cut in args.cuts.split(",")]
    settings += [("step corners (CORNER_TYPE 0)", "companion", {"CORNER_TYPE": 0.0}),
                 ("pure pursuit", "pure-pursuit", {})]
    out: list[dict] = []
    for label, follower, values in settings:
        for gps, seeds in RUNS:
            result = run_bench(plans, seeds, gps_model=gps, followers=[follower], workers=args.workers,
                               param_values=values, first_seed=FIRST_SEED)
            s = result[follower]
            runs = [r for r in result["rows"] if r["follower"] == follower]
            row = {"setting": label, "follower": follower, "params": values, "gps": gps, "runs": s["runs"],
                   "reached": s["reached"], **{k: s[k]["median"] for k in KEYS},
                   "mean_mission_time_s": round(statistics.mean(r["mission_time_s"] for r in runs), 2),
                   "rows": [{k: r[k] for k in ("plan", "seed", "control_xtrack_rms_m", "mission_time_s")}
                            for r in runs]}
            out.append(row)
            print(f"{label:30s} {gps:6s} {row['reached']}/{row['runs']}  xt {row['control_xtrack_rms_m']:.4f}  "
                  f"legs {row['control_legs_xtrack_rms_m']:.4f}  stop {row['control_stop_error_m']:.3f}  "
                  f"time {row['mean_mission_time_s']:.2f} s", flush=True)
            Path(args.json).write_text(json.dumps(out, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
