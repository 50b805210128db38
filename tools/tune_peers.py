"""Tune the followers for this rover (the peers and ours): a small grid of two parameters each, on tuning seeds.

The procedure (docs/benchmarks.md, Peer followers): every bundled course, seed 200 with the
NEO-6M and with RTK (the benchmark uses seeds 0..24: none is shared), one run per
course, seed and setting, through the rover's own program in the lockstep simulator, exactly as
``bench nav`` runs it. A setting qualifies when every run completes; among those the one with the
lowest score wins, the score being the mean over the two receivers of the median own-estimate
cross-track RMS (``control_xtrack_rms_m``, what a follower controls), plus the same of the
own-estimate stop error (``control_stop_error_m``) divided by 10 (a tie-break: a follower's stop
is set mostly by its arrival rule, NAV_ACC_RAD or WP_RADIUS, which the grid does not vary).

    .venv/bin/python tools/tune_peers.py --json docs/bench/peer-sweep.json

Ours (``companion``: the cross-track PID's XTRK_P and XTRK_D) is tuned by the same procedure and score
(``--follower companion``), so the comparison stays fair.

Keep it small: 4 settings x 10 runs per follower, 120 runs for the three, about 10 CPU minutes (on two
cores shared with seven other jobs, the peers' 80 took an hour).
"""

from __future__ import annotations

import argparse
import itertools
import json
import sys
from collections.abc import Callable
from pathlib import Path

from companion.cli import bundled_courses
from sitl.bench import run_bench

GRIDS: dict[str, dict[str, tuple[float, ...]]] = {
    "companion": {"XTRK_P": (2.0, 3.0), "XTRK_D": (3.0, 4.0)},
    "pure-pursuit": {"PP_LOOKAHD_MIN": (0.5, 1.0), "RO_YAW_P": (1.0, 3.0)},
    "l1": {"NAVL1_PERIOD": (6.0, 9.0), "NAVL1_DAMPING": (0.75, 0.85)},
}
RUNS = (("neo6m", 1), ("rtk", 1))  # (receiver, seeds from FIRST_SEED)
FIRST_SEED = 200
STOP_WEIGHT = 0.1


def sweep(follower: str, workers: int, done: Callable[[list[dict]], None],
          grid: dict[str, tuple[float, ...]] | None = None, seeds: int = 1) -> list[dict]:
    grid = grid or GRIDS[follower]
    names = list(grid)
    rows = []
    plans = [str(p) for p in bundled_courses()]
    for values in itertools.product(*(grid[n] for n in names)):
        setting = dict(zip(names, values, strict=True))
        row: dict = {"follower": follower, "setting": setting, "runs": 0, "reached": 0}
        score = 0.0
        for gps, _ in RUNS:
            result = run_bench(plans, seeds, gps_model=gps, followers=[follower], workers=workers,
                               param_values=setting, first_seed=FIRST_SEED)
            s = result[follower]
            row["runs"] += s["runs"]
            row["reached"] += s["reached"]
            xt = s["control_xtrack_rms_m"]["median"]
            stop = s["control_stop_error_m"]["median"]
            row[gps] = {"control_xtrack_rms_m": xt, "control_stop_error_m": stop,
                        "control_legs_xtrack_rms_m": s["control_legs_xtrack_rms_m"]["median"],
                        "xtrack_rms_m": s["xtrack_rms_m"]["median"],
                        "final_stop_error_m": s["final_stop_error_m"]["median"],
                        "end_reasons": result["end_reasons"][follower]}
            score += (xt + STOP_WEIGHT * stop) / len(RUNS)
        row["score"] = round(score, 4)
        rows.append(row)
        sys.stderr.write(f"{follower} {setting}: {row['reached']}/{row['runs']} reached, score {row['score']}\n")
        done(rows)  # written after every setting: a long sweep can be read while it runs
    return rows


def best(rows: list[dict]) -> dict | None:
    complete = [r for r in rows if r["reached"] == r["runs"]]
    return min(complete, key=lambda r: r["score"]) if complete else None


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--json", required=True, help="where to write every setting's figures")
    parser.add_argument("--follower", action="append", choices=sorted(GRIDS), help="default: all three")
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--seeds", type=int, default=1, help="tuning seeds per receiver from 200 (default 1)")
    parser.add_argument("--grid", action="append", metavar="NAME=V1,V2,...",
                        help="a parameter's values, replacing the follower's grid (repeatable; one --follower)")
    args = parser.parse_args()
    grids = dict(GRIDS)
    if args.grid:
        if not args.follower or len(args.follower) != 1:
            parser.error("--grid needs exactly one --follower")
        try:
            grids[args.follower[0]] = {name: tuple(float(v) for v in values.split(","))
                                       for name, values in (g.split("=", 1) for g in args.grid)}
        except ValueError:
            parser.error("--grid takes NAME=V1,V2,...")
    out: dict = {"first_seed": FIRST_SEED, "seeds": args.seeds,
                 "runs": [[gps, args.seeds] for gps, _ in RUNS], "grids": grids}

    def write(follower: str, rows: list[dict]) -> None:
        out[follower] = {"settings": rows, "best": best(rows)}
        Path(args.json).write_text(json.dumps(out, indent=1) + "\n")

    for follower in args.follower or sorted(GRIDS):
        rows = sweep(follower, args.workers, lambda rows, f=follower: write(f, rows), grids[follower], args.seeds)
        print(f"{follower}: best {out[follower]['best']['setting'] if out[follower]['best'] else None}")
        for r in rows:
            print(f"  {r['setting']}  {r['reached']}/{r['runs']}  score {r['score']:.4f}  "
                  f"neo6m xt {r['neo6m']['control_xtrack_rms_m']:.3f} stop {r['neo6m']['control_stop_error_m']:.3f}  "
                  f"rtk xt {r['rtk']['control_xtrack_rms_m']:.3f} stop {r['rtk']['control_stop_error_m']:.3f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
