"""The heading benchmark: the same seeds on every plan with each heading source, side by side.

``rover-companion bench nav --heading nmea-compass --heading mpu9255`` runs our follower on identical
seeds with the NMEA compass (``sitl.compass``: 2 degrees of noise, a 3-5 degree residual bias) and with
the MPU-9255 (``sitl.mpu9255_sim`` read by the companion's driver and AHRS, calibrated before each run as
``--imu-cal`` says: ``sitl.imu_calibration``), and pools per heading source:
the heading's error against the truth during pivots and while driving (each run's RMS), how long pivots
take (every pivot of every run), and the stop errors of the runs that completed. Runs go to a process pool;
each is seeded on its own, so the figures do not depend on the number of workers.
"""

from __future__ import annotations

import math
import os
import time
from collections.abc import Callable, Iterable
from concurrent.futures import ProcessPoolExecutor, as_completed
from pathlib import Path

from companion.mission.plan_files import load_mission
from companion.mission.plan_zones import load_plan_zones
from sitl.bench import percentile
from sitl.lockstep import HEADINGS, run_sim

__all__ = ["format_heading_table", "run_heading_bench"]

PER_RUN_KEYS = ("pivot_heading_rms_deg", "drive_heading_rms_deg", "xtrack_rms_m")
STOP_KEYS = ("control_stop_error_m", "final_stop_error_m")


def _one_run(plan_path: str, seed: int, heading: str, gps_model: str, param_values: dict[str, float] | None,
             physics: str = "drawn", imu_cal: str = "fit") -> dict:
    return run_sim(load_mission(plan_path), zones=load_plan_zones(plan_path), seed=seed, gps_model=gps_model,
                   plan_name=Path(plan_path).stem, record_track=False, param_values=param_values,
                   heading=heading, physics=physics, imu_cal=imu_cal).report


def _stats(values: list[float]) -> dict:
    vals = [v for v in values if v is not None and not math.isnan(v)]
    return {"median": round(percentile(vals, 50), 3), "p95": round(percentile(vals, 95), 3),
            "max": round(max(vals), 3) if vals else math.nan, "n": len(vals)}


def summarize_heading(reports: list[dict]) -> dict:
    done = [r for r in reports if r["reached"]]
    out: dict = {"runs": len(reports), "reached": len(done)}
    for key in PER_RUN_KEYS:
        out[key] = _stats([r[key] for r in reports])
    out["pivot_time_s"] = _stats([t for r in reports for t in r["pivot_times_s"]])
    for key in STOP_KEYS:
        out[key] = _stats([r[key] for r in done])
    return out


def run_heading_bench(plans: Iterable[str | Path], seeds: int, headings: Iterable[str] = HEADINGS,
                      gps_model: str = "neo6m", workers: int | None = None,
                      progress: Callable[[int, int, dict], None] | None = None,
                      param_values: dict[str, float] | None = None, physics: str = "drawn",
                      imu_cal: str = "fit") -> dict:
    plan_paths = [str(p) for p in plans]
    headings = list(dict.fromkeys(headings))
    tasks = [(p, s, h) for p in plan_paths for s in range(seeds) for h in headings]
    workers = workers or os.cpu_count() or 1
    reports: list[dict] = []
    t0 = time.perf_counter()
    with ProcessPoolExecutor(max_workers=workers) as pool:
        futures = [pool.submit(_one_run, p, s, h, gps_model, param_values, physics, imu_cal) for p, s, h in tasks]
        for done, fut in enumerate(as_completed(futures), start=1):
            reports.append(fut.result())
            if progress:
                progress(done, len(tasks), reports[-1])
    result: dict = {"gps": gps_model, "seeds": seeds, "plans": [Path(p).stem for p in plan_paths],
                    "follower": "companion", "physics": physics, "imu_cal": imu_cal, "workers": workers,
                    "wall_s": round(time.perf_counter() - t0, 2)}
    for h in headings:
        result[h] = summarize_heading([r for r in reports if r["heading"] == h])
    return result


def format_heading_table(result: dict) -> str:
    cols = ("reached", *PER_RUN_KEYS, "pivot_time_s", *STOP_KEYS)
    lines = [f"Heading sources, our follower, GPS {result['gps']}, {result['seeds']} seeds x "
             f"{len(result['plans'])} plans (median / p95)",
             f"{'heading':<14}" + "".join(f"{c:>24}" for c in cols)]
    for h in HEADINGS:
        if h not in result:
            continue
        s = result[h]
        cells = [f"{s['reached']}/{s['runs']}"] + [f"{s[k]['median']:.3f} / {s[k]['p95']:.3f}" for k in cols[1:]]
        lines.append(f"{h:<14}" + "".join(f"{c:>24}" for c in cells))
    return "\n".join(lines)
