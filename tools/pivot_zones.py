"""Where a follower's own-estimate cross-track goes around pivot corners: approach, departure, legs.

For each run (``sitl.lockstep.run_sim`` with its recorded 5 Hz track, the rover's own program) every
scored sample (DRIVE, as ``control_xtrack_rms_m`` counts them) is put in one of three places, by the
true position: the **approach** (within ``CORNER_ZONE_M`` of the waypoint the active leg ends on, a
corner), the **departure** (within it of the corner the active leg starts from; split by the time since
the follower last began driving: 0-3 s, 3-8 s, later) or the **legs** (elsewhere). Per run it gives the
RMS of each, and per pivot (a PIVOT followed by DRIVE) the largest deviation of the true course over
ground from the new leg's bearing 1-6 s after driving began (a swing about the new line). It prints,
per follower, the medians over the runs and pivots. Use seeds no bench uses (the benches use 0 and up).

    .venv/bin/python tools/pivot_zones.py --plan purbachal_square --plan mdrs_hairpins \\
        --plan taveuni_antimeridian --seeds 300:308 --follower companion --follower pure-pursuit
"""

from __future__ import annotations

import argparse
import json
import math
import statistics
import sys
from concurrent.futures import ProcessPoolExecutor

from companion.cli import bundled_course
from companion.mission.plan_files import load_mission
from companion.mission.plan_zones import load_plan_zones
from companion.nav.geo import wrap_180_deg
from sitl.corner_score import CORNER_ZONE_M
from sitl.lockstep import Track, run_sim

DEPARTURE_BINS_S = ((0.0, 3.0), (3.0, 8.0), (8.0, math.inf))


def _rms(values: list[float]) -> float:
    return math.sqrt(sum(v * v for v in values) / len(values)) if values else math.nan


def _bearing_deg(leg: tuple[float, float, float, float]) -> float:
    return math.degrees(math.atan2(leg[2] - leg[0], leg[3] - leg[1]))


def zones_of(track: Track) -> dict:
    """The run's own-estimate cross-track RMS per place, and its pivots' course swings."""
    legs = track.legs_en
    approach: list[float] = []
    departure: dict[tuple[float, float], list[float]] = {b: [] for b in DEPARTURE_BINS_S}
    on_legs: list[float] = []
    swings: list[float] = []
    drive_since = None
    for i, (t, mode, k, xc) in enumerate(zip(track.t_s, track.mode, track.leg_index, track.xtrack_control_m,
                                            strict=True)):
        if mode == "drive" and (i == 0 or track.mode[i - 1] != "drive"):
            drive_since = t
            if i > 0 and track.mode[i - 1] == "pivot":
                swings.append(_swing_deg(track, i, _bearing_deg(legs[k])))
        if xc is None or k < 0 or drive_since is None:
            continue
        e, n = track.true_en[i]
        ends_at_corner = k < len(legs) - 1
        if ends_at_corner and math.hypot(e - legs[k][2], n - legs[k][3]) <= CORNER_ZONE_M:
            approach.append(xc)
        elif k > 0 and math.hypot(e - legs[k][0], n - legs[k][1]) <= CORNER_ZONE_M:
            since = t - drive_since
            next(v for (lo, hi), v in departure.items() if lo <= since < hi).append(xc)
        else:
            on_legs.append(xc)
    every_departure = [x for v in departure.values() for x in v]
    return {"approach_rms_m": _rms(approach), "departure_rms_m": _rms(every_departure),
            **{f"departure_{lo:g}_{hi:g}s_rms_m": _rms(v) for (lo, hi), v in departure.items()},
            "legs_rms_m": _rms(on_legs), "pivot_swings_deg": swings}


def _swing_deg(track: Track, i: int, bearing_deg: float) -> float:
    worst = 0.0
    for j in range(i + 1, len(track.t_s)):
        dt = track.t_s[j] - track.t_s[i]
        if dt > 6.0:
            break
        (e0, n0), (e1, n1) = track.true_en[j - 1], track.true_en[j]
        if dt >= 1.0 and (e1, n1) != (e0, n0):
            worst = max(worst, abs(wrap_180_deg(math.degrees(math.atan2(e1 - e0, n1 - n0)) - bearing_deg)))
    return worst


def _one(plan: str, seed: int, follower: str, gps: str) -> dict:
    path = bundled_course(f"{plan}.plan")
    result = run_sim(load_mission(path), zones=load_plan_zones(path), seed=seed, follower=follower, gps_model=gps,
                     plan_name=plan)
    return {"plan": plan, "seed": seed, "follower": follower,
            "control_xtrack_rms_m": result.report["control_xtrack_rms_m"], **zones_of(result.track)}


def _median(values: list[float]) -> float | None:
    vals = [v for v in values if not math.isnan(v)]
    return round(statistics.median(vals), 4) if vals else None


def summarize(rows: list[dict], follower: str) -> dict:
    mine = [r for r in rows if r["follower"] == follower]
    keys = [k for k in mine[0] if k.endswith("_rms_m")] if mine else []
    out = {"runs": len(mine), **{k: _median([r[k] for r in mine]) for k in keys}}
    swings = [s for r in mine for s in r["pivot_swings_deg"]]
    out["pivots"] = len(swings)
    out["pivot_swing_median_deg"] = _median(swings)
    return out


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--plan", action="append", required=True, help="a bundled course's name (repeatable)")
    parser.add_argument("--seeds", default="300:308", help="first:end (end excluded), default 300:308")
    parser.add_argument("--follower", action="append", help="repeatable (default companion and pure-pursuit)")
    parser.add_argument("--gps", default="neo6m")
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--json", help="also write every run's figures here")
    args = parser.parse_args(argv)
    try:
        first, end = (int(x) for x in args.seeds.split(":"))
    except ValueError:
        sys.stderr.write(f"pivot_zones: --seeds wants first:end, not {args.seeds!r}\n")
        return 2
    followers = args.follower or ["companion", "pure-pursuit"]
    tasks = [(p, s, f, args.gps) for p in args.plan for s in range(first, end) for f in followers]
    with ProcessPoolExecutor(max_workers=args.workers) as pool:
        rows = list(pool.map(_one, *zip(*tasks, strict=True)))
    summary = {f: summarize(rows, f) for f in followers}
    if args.json:
        with open(args.json, "w") as fh:
            json.dump({"rows": rows, "summary": summary}, fh, indent=1)
    print(json.dumps(summary, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
