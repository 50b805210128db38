"""The navigation benchmark: the same seeds on every plan through several followers, side by side.

``rover-companion bench nav`` runs ``companion``, ``paper``, the peers ``pure-pursuit`` (PX4) and
``l1`` (ArduPilot), and ``oracle`` (the companion fed a perfect GPS and compass) on identical seeds,
each run the rover's own program in the lockstep simulator (``sitl.lockstep``), pools the runs per
follower and per plan, and writes medians, 95th percentiles and maxima, and how each run ended.
Runs go to a process pool (one worker per core); the figures do not depend on the number of
workers (every run is seeded on its own); each run's own simulated-seconds-per-wall-second is
measured inside its worker, and ``wall_s`` is the whole bench's. ``rows`` keeps every run's figures
(plan, seed, follower), for paired comparisons (``tools/paired_runs.py``).
"""

from __future__ import annotations

import math
import os
import sys
import time
from collections import Counter
from collections.abc import Callable, Iterable
from concurrent.futures import ProcessPoolExecutor, as_completed
from pathlib import Path

from companion.mission.plan_files import load_mission
from companion.mission.plan_zones import load_plan_zones
from sitl.lockstep import FOLLOWERS, run_sim
from sitl.rtk_bench import rtk_summary
from sitl.stats import percentile

POOLED_KEYS = (
    "final_stop_error_m",
    "control_stop_error_m",
    "xtrack_rms_m",
    "control_xtrack_rms_m",
    "control_xtrack_with_turns_rms_m",
    "spot_turns",
    "spot_turn_s",
    "mission_time_s",
    "legs_xtrack_rms_m",
    "control_legs_xtrack_rms_m",
    "estimate_rms_m",
    "gps_cep_m",
)


def _count(values: Iterable[str]) -> dict[str, int]:
    return dict(sorted(Counter(values).items()))


#: Pooled over the runs that completed only: a run a failsafe stopped mid-course is counted in
#: ``reached`` and ``end_reasons``, not scored as a stop metres short of the last waypoint (nor has a mission time).
STOP_KEYS = frozenset({"final_stop_error_m", "control_stop_error_m", "mission_time_s"})


def summarize(reports: list[dict]) -> dict:
    out: dict = {"runs": len(reports), "reached": sum(1 for r in reports if r["reached"])}
    for key in POOLED_KEYS:
        runs = [r for r in reports if r["reached"]] if key in STOP_KEYS else reports
        vals = [r[key] for r in runs if r[key] is not None and not math.isnan(r[key])]
        out[key] = {
            "median": round(percentile(vals, 50), 4),
            "p95": round(percentile(vals, 95), 4),
            "max": round(max(vals), 4) if vals else math.nan,
        }
    sim_s = sum(r["sim_time_s"] for r in reports)
    wall_s = sum(r["wall_time_s"] for r in reports)
    out["sim_s_per_wall_s"] = round(sim_s / wall_s, 1) if wall_s > 0 else None
    return out


def _one_run(plan_path: str, seed: int, follower: str, gps_model: str,
             param_values: dict[str, float] | None = None, sim_kwargs: dict | None = None) -> dict:
    mission = load_mission(plan_path)
    return run_sim(mission, zones=load_plan_zones(plan_path), seed=seed, follower=follower, gps_model=gps_model,
                   plan_name=Path(plan_path).stem, record_track=False, param_values=param_values,
                   **(sim_kwargs or {})).report


def run_bench(
    plans: Iterable[str | Path],
    seeds: int,
    gps_model: str = "neo6m",
    followers: Iterable[str] = FOLLOWERS,
    workers: int | None = None,
    progress: Callable[[int, int, dict], None] | None = None,
    param_values: dict[str, float] | None = None,
    first_seed: int = 0,
    sim_kwargs: dict | None = None,
) -> dict:
    """Every follower on every plan with seeds ``first_seed`` .. ``first_seed + seeds - 1`` (the benchmark's
    figures use 0..; a tuning sweep takes others). ``sim_kwargs``: more arguments of every run
    (``sitl.lockstep.run_sim``: rtcm, radio, qgc_streams)."""
    plan_paths = [str(p) for p in plans]
    followers = list(followers)
    for p in plan_paths:
        load_mission(p)  # fail early, with the file's own error, before any worker starts
    tasks = [(p, s, f) for p in plan_paths for s in range(first_seed, first_seed + seeds) for f in followers]
    reports: list[dict] = []
    workers = workers or os.cpu_count() or 1
    t0 = time.perf_counter()
    with ProcessPoolExecutor(max_workers=workers) as pool:
        futures = [pool.submit(_one_run, p, s, f, gps_model, param_values, sim_kwargs) for p, s, f in tasks]
        for done, fut in enumerate(as_completed(futures), start=1):
            report = fut.result()
            reports.append(report)
            if progress:
                progress(done, len(tasks), report)
    result: dict = {
        "gps": gps_model,
        "physics": (sim_kwargs or {}).get("physics", "drawn"),
        "seeds": seeds,
        "first_seed": first_seed,
        "plans": [Path(p).stem for p in plan_paths],
        "workers": workers,
        "wall_s": round(time.perf_counter() - t0, 2),
        "end_reasons": {f: _count(r["end_reason"] for r in reports if r["follower"] == f) for f in followers},
        "rows": [_row(r) for r in sorted(reports, key=lambda r: (r["plan"], r["seed"], r["follower"]))],
    }
    for f in followers:
        mine = [r for r in reports if r["follower"] == f]
        summary = summarize(mine)
        rtk = rtk_summary(mine)  # the corrections' path, with --gps rtk
        if rtk is not None:
            summary["rtk"] = rtk
        summary["per_plan"] = {Path(p).stem: summarize([r for r in mine if r["plan"] == Path(p).stem])
                               for p in plan_paths}
        result[f] = summary
    return result


def _row(report: dict) -> dict:
    """One run's line of the JSON's ``rows``: which run it was and its pooled figures, so that runs can be
    compared in pairs (the same plan and seed through two followers: ``tools/paired_runs.py``)."""
    return {"plan": report["plan"], "seed": report["seed"], "follower": report["follower"],
            "reached": report["reached"], **{key: report[key] for key in POOLED_KEYS}}


def format_table(result: dict, followers: Iterable[str] = FOLLOWERS) -> str:
    cols = ("reached", *POOLED_KEYS, "sim_s_per_wall_s")
    header = f"{'follower':<10}" + "".join(f"{c.replace('_m', ''):>22}" for c in cols)
    lines = [f"GPS model {result['gps']}, {result['seeds']} seeds x {len(result['plans'])} plans "
             f"(median / p95)", header]
    for f in followers:
        if f not in result:
            continue
        s = result[f]
        cells = [f"{s['reached']}/{s['runs']}"]
        for key in POOLED_KEYS:
            cells.append(f"{s[key]['median']:.3f} / {s[key]['p95']:.3f}")
        cells.append(f"{s['sim_s_per_wall_s']}")
        lines.append(f"{f:<10}" + "".join(f"{c:>22}" for c in cells))
    return "\n".join(lines)


def print_progress(done: int, total: int, report: dict) -> None:
    status = "ok " if report["reached"] else "MISS"
    sys.stderr.write(
        f"\r[{done:>4}/{total}] {status} {report['plan']:<24} {report['follower']:<9} seed {report['seed']:<3} "
        f"stop {report['final_stop_error_m']:7.2f} m"
    )
    if done == total:
        sys.stderr.write("\n")
    sys.stderr.flush()
