"""``bench loiter``: position keeping while the rover waits at a goal, against standing still, same seeds.

Each seed drives the rover's own program in lockstep (``sitl.lockstep.run_sim``) north 12 m to a
NAV_LOITER_TIME of ``wait_s`` and on to a last waypoint, under three settings side by side:

* ``keep``: LOIT_WAITS 1 with the defaults (LOIT_RADIUS 2, LOIT_DR_TAU 120 s: the rover's position carried on
  the receiver's Doppler velocity, pulled slowly towards the estimate);
* ``chase``: LOIT_WAITS 1, LOIT_DR_TAU 0 (the estimate itself, as ArduPilot's loiter);
* ``stand``: LOIT_WAITS 0 (the rover stands with the motors neutral: the code before position keeping).

Undisturbed, each wait is scored by the fraction of control samples (5 Hz) with the motors on, the corrections
the vehicle started (its "driving back" texts) and how far the true rover ended from where it stood when the wait
began. Pushed (``World.push``: ``push_m`` over 2 s, ``push_after_s`` into the wait, along the rover's heading
and across it), by where the true rover stands when the wait ends against where it stood before the push (the
return distance), the estimate's distance to the goal then, and the motor-on fraction.
"""

from __future__ import annotations

import math
import statistics
from collections.abc import Callable, Iterable

from companion.mission import items as mi
from companion.mission.items import Mission, MissionItem
from companion.nav.geo import LocalFrame
from sitl.lockstep import Push, SimResult, run_sim

HOME = (38.40645, -110.79192)  # the MDRS site of the bundled course
GOAL_EN = (0.0, 12.0)
SETTINGS: dict[str, dict[str, float]] = {
    "keep": {"LOIT_WAITS": 1.0},
    "chase": {"LOIT_WAITS": 1.0, "LOIT_DR_TAU": 0.0},
    "stand": {"LOIT_WAITS": 0.0},
}
PUSH_DIRECTIONS = ("along", "across")


def loiter_mission(wait_s: float, frame: LocalFrame) -> Mission:
    def at(seq: int, en: tuple[float, float], command: int, p1: float = 0.0) -> MissionItem:
        lat, lon = frame.to_ll(*en)
        return MissionItem(seq=seq, command=command, lat_deg=lat, lon_deg=lon, param1=p1)

    home = MissionItem(seq=0, command=mi.MAV_CMD_NAV_WAYPOINT, lat_deg=HOME[0], lon_deg=HOME[1])
    return Mission(home=home, items=(at(1, GOAL_EN, mi.MAV_CMD_NAV_LOITER_TIME, wait_s),
                                     at(2, (0.0, 20.0), mi.MAV_CMD_NAV_WAYPOINT)))


def _wait_window(result: SimResult, wait_s: float) -> tuple[float, float] | None:
    reached = dict((seq, t) for t, seq in result.report["gcs_items_reached"])
    return (reached[1] - wait_s, reached[1]) if 1 in reached else None


def score_wait(result: SimResult, wait_s: float, pushed_s: float | None = None) -> dict:
    """The wait's figures (None where the run did not wait at item 1)."""
    window = _wait_window(result, wait_s)
    if window is None:
        return {"waited": False}
    tr = result.track
    start_s, end_s = window
    samples = [(t, en, est, duty) for t, en, est, duty in zip(tr.t_s, tr.true_en, tr.est_en, tr.duty, strict=True)
               if start_s + 0.5 < t < end_s]
    if not samples:
        return {"waited": False}
    on = sum(duty != (0.0, 0.0) for *_, duty in samples)
    first, last = samples[0], samples[-1]
    out = {
        "waited": True,
        "motor_on_fraction": round(on / len(samples), 4),
        "corrections": sum("driving back" in text for text in result.report["gcs_texts"]),
        "true_moved_m": round(math.dist(first[1], last[1]), 3),
        "estimate_to_goal_end_m": round(math.dist(last[2], GOAL_EN), 3) if last[2] is not None else None,
    }
    if pushed_s is not None:
        before = next((s for s in reversed(samples) if s[0] < pushed_s), first)
        out["return_distance_m"] = round(math.dist(last[1], before[1]), 3)  # true: end of wait vs before the push
        moving = [s[0] for s in samples if s[0] > pushed_s and s[3] != (0.0, 0.0)]
        out["standing_again_after_s"] = round(moving[-1] - pushed_s, 2) if moving else None
    return out


def run_one(seed: int, setting: str, wait_s: float, push: str | None, push_m: float, push_after_s: float,
            gps_model: str) -> dict:
    pushes = ()
    if push is not None:  # the rover faces about north at the goal (the leg's bearing +- the start's 25 deg)
        east_m, north_m = (0.0, push_m) if push == "along" else (push_m, 0.0)
        pushes = (Push(1, push_after_s, east_m, north_m, 2.0),)
    result = run_sim(loiter_mission(wait_s, LocalFrame(*HOME)), seed=seed, gps_model=gps_model, pushes=pushes,
                     param_values=SETTINGS[setting], max_time_s=wait_s + 300.0)
    pushed_s = result.report["pushes"][0] if pushes else None
    return {"seed": seed, "setting": setting, "push": push, "end_reason": result.report["end_reason"],
            **score_wait(result, wait_s, pushed_s)}


def _median(values: Iterable[float | None]) -> float | None:
    kept = [v for v in values if v is not None]
    return round(statistics.median(kept), 3) if kept else None


def summarise(runs: list[dict]) -> dict:
    """Per (push, setting): medians and the spread over seeds."""
    summary: dict = {}
    for push in (None, *PUSH_DIRECTIONS):
        for setting in SETTINGS:
            rows = [r for r in runs if r["push"] == push and r["setting"] == setting and r.get("waited")]
            if not rows:
                continue
            on = [r["motor_on_fraction"] for r in rows]
            entry = {
                "runs": len(rows),
                "motor_on_fraction_mean": round(statistics.fmean(on), 4),
                "motor_on_fraction_max": max(on),
                "runs_with_a_correction": sum(r["corrections"] > 0 for r in rows),
                "true_moved_m_median": _median(r["true_moved_m"] for r in rows),
                "estimate_to_goal_end_m_median": _median(r["estimate_to_goal_end_m"] for r in rows),
            }
            if push is not None:
                back = [r["return_distance_m"] for r in rows]
                entry["return_distance_m_median"] = _median(back)
                entry["return_distance_m_max"] = max(back)
                entry["standing_again_after_s_median"] = _median(r["standing_again_after_s"] for r in rows)
            summary[f"{push or 'undisturbed'}/{setting}"] = entry
    return summary


def run_loiter_bench(seeds: int, *, wait_s: float = 60.0, push_m: float = 4.0, push_after_s: float = 10.0,
                     gps_model: str = "neo6m", first_seed: int = 0,
                     progress: Callable[[int, int], None] | None = None) -> dict:
    jobs = [(seed, setting, push) for seed in range(first_seed, first_seed + seeds) for push in (None, *PUSH_DIRECTIONS)
            for setting in SETTINGS]
    runs = []
    for i, (seed, setting, push) in enumerate(jobs, start=1):
        runs.append(run_one(seed, setting, wait_s, push, push_m, push_after_s, gps_model))
        if progress is not None:
            progress(i, len(jobs))
    return {"gps": gps_model, "wait_s": wait_s, "push_m": push_m, "push_after_s": push_after_s,
            "seeds": list(range(first_seed, first_seed + seeds)), "summary": summarise(runs), "runs": runs}


def format_loiter_table(result: dict) -> str:
    lines = [f"bench loiter, {result['gps']}, {len(result['seeds'])} seeds, a {result['wait_s']:.0f} s wait; "
             f"pushed {result['push_m']:.0f} m {result['push_after_s']:.0f} s into it",
             f"{'case':<22} {'motor on':>9} {'max':>7} {'corr.':>6} {'moved m':>8} {'est-goal m':>11} "
             f"{'return m':>9} {'max':>6}"]
    for key, e in result["summary"].items():
        back = e.get("return_distance_m_median")
        lines.append(f"{key:<22} {e['motor_on_fraction_mean']:>9.3f} {e['motor_on_fraction_max']:>7.3f} "
                     f"{e['runs_with_a_correction']:>3}/{e['runs']:<2} {e['true_moved_m_median']:>8.2f} "
                     f"{e['estimate_to_goal_end_m_median']:>11.2f} "
                     f"{'' if back is None else f'{back:.2f}':>9} "
                     f"{'' if back is None else format(e['return_distance_m_max'], '.2f'):>6}")
    return "\n".join(lines)
