"""How far the estimate drifts while the GPS is out: the figures behind FS_DR_TIMEOUT's default (docs/safety.md).

Drives bundled courses on the rover's own program in the lockstep simulator (sitl.lockstep.run_sim) with
the simulated NEO-6M losing its fix for D seconds at fixed times (``gps_dropouts_s``), dead reckoning allowed
for longer than that (FS_DR_TIMEOUT 120), and measures, for each dropout, how far the estimate's displacement
over it is from the true one (the receiver's bias cancels out: this is the dead reckoning's own error).
Dropouts during which the rover stopped or pivoted at a waypoint are counted apart (the estimator predicts
at constant velocity, so a turn it does not see is where it drifts most).
Also prints the estimator's own position sigma after D s without a fix (the NEO-6M preset), which
FS_EST_SIGMA is compared with.

    .venv/bin/python tools/gps_dead_reckoning.py --durations 2,5,10,12,15,20 [--no-dr]
"""

from __future__ import annotations

import argparse
import math

from companion.cli import bundled_course
from companion.mission.plan_files import load_mission
from companion.nav.estimator import PoseEstimator
from companion.nav.geo import LocalFrame
from companion.params import RECEIVER_PRESETS, Params, estimator_config_from
from sitl.lockstep import run_sim

PLANS = ("mdrs_urc", "purbachal_square", "mdrs_hairpins")
SEEDS = (1, 3, 5)
FIRST_S = 35.0  # the first dropout, once the rover drives
GAP_S = 25.0  # good fixes between two dropouts


def drifts_m(duration_s: float, dr_speed_sigma_mps: float) -> tuple[list[float], list[float]]:
    """Dead-reckoning errors over dropouts of this length: (driving on, with a stop or pivot at a waypoint)."""
    straight: list[float] = []
    pivot: list[float] = []
    for plan in PLANS:
        mission = load_mission(bundled_course(plan + ".plan"))
        for seed in SEEDS:
            starts = [FIRST_S + k * (duration_s + GAP_S) for k in range(int(200 // (duration_s + GAP_S)))]
            drops = tuple((s, s + duration_s) for s in starts)
            track = run_sim(mission, seed=seed, gps_model="neo6m", plan_name=plan, gps_dropouts_s=drops,
                            param_values={"FS_DR_TIMEOUT": 120.0, "EST_DR_SPD_SIG": dr_speed_sigma_mps},
                            max_time_s=240.0).track
            index = {round(t, 2): i for i, t in enumerate(track.t_s)}
            for s0, s1 in drops:
                i0, i1 = index.get(round(s0, 2)), index.get(round(s1, 2))
                if i0 is None or i1 is None or track.est_en[i0] is None or track.est_en[i1] is None:
                    continue
                modes = set(track.mode[i0:i1 + 1])
                if "drive" not in modes or not modes <= {"drive", "pivot", "settle", "hold"}:
                    continue  # not on the course all along (before the start, after the end)
                (e0, n0), (e1, n1) = track.est_en[i0], track.est_en[i1]
                (te0, tn0), (te1, tn1) = track.true_en[i0], track.true_en[i1]
                error_m = math.hypot((e1 - e0) - (te1 - te0), (n1 - n0) - (tn1 - tn0))
                (straight if modes == {"drive"} else pivot).append(error_m)
    return straight, pivot


def own_sigma_m(duration_s: float, dr_speed_sigma_mps: float) -> float:
    """The NEO-6M preset estimator's position sigma after ``duration_s`` without a fix (dead reckoning at 20 Hz
    as the vehicle feeds it), settled at 1 m/s first."""
    frame = LocalFrame(40.0, -110.0)
    values = {**RECEIVER_PRESETS["neo6m"], "EST_DR_SPD_SIG": dr_speed_sigma_mps}
    est = PoseEstimator(frame, estimator_config_from(Params(defaults=values)))
    t = 0.0
    for k in range(600):
        t = k * 0.2
        est.on_compass(90.0, t)
        est.on_gps(*frame.to_ll(t, 0.0), 1.0, 90.0, True, t)
    for k in range(1, round(duration_s * 20) + 1):
        est.on_compass(90.0, t + k * 0.05)
        est.on_dead_reckoning(1.0, t + k * 0.05)
    return est.pose(t + duration_s).pos_sigma_m


def _q(xs: list[float], p: float) -> float:
    xs = sorted(xs)
    return xs[min(len(xs) - 1, int(p * len(xs)))] if xs else math.nan


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--durations", default="2,5,10,12,15,20", help="dropout lengths in s, comma-separated")
    parser.add_argument("--no-dr", action="store_true",
                        help="EST_DR_SPD_SIG 0: no commanded-speed dead reckoning, the last fix's velocity held")
    args = parser.parse_args()
    dr_sigma = 0.0 if args.no_dr else 0.15
    print("| dropout | driving on: n, median / p90 / max | with a stop or pivot: n, median / max | estimator's sigma |")
    print("|---|---|---|---|")
    for d in (float(x) for x in args.durations.split(",")):
        straight, pivot = drifts_m(d, dr_sigma)
        print(f"| {d:g} s | {len(straight)}, {_q(straight, 0.5):.2f} / {_q(straight, 0.9):.2f} / "
              f"{max(straight, default=math.nan):.2f} m | {len(pivot)}, {_q(pivot, 0.5):.2f} / "
              f"{max(pivot, default=math.nan):.2f} m | {own_sigma_m(d, dr_sigma):.2f} m |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
