"""The estimate stops when the rover does: the velocity while the motors are commanded still.

A constant-velocity filter that only hears the receiver goes on at the velocity it had when the motors
stopped (the fixes' Doppler and latency make it lag the stop): on a NEO-6M it ran 0.1-0.2 m past where the
rover stood, and drifted on while the rover pivoted, so the rover drove off beside the next line. While
the motors are commanded still the vehicle measures the velocity as what the rover still coasts at
(``PoseEstimator.on_motors_stopped``); a receiver saying the rover moves faster than that (a push) wins.
"""

from __future__ import annotations

import math
import statistics

from companion.cli import bundled_course
from companion.mission.plan_files import load_mission
from companion.mission.plan_zones import load_plan_zones
from companion.nav.estimator import EstimatorConfig, PoseEstimator
from companion.nav.geo import LocalFrame
from sitl.lockstep import run_sim

FRAME = LocalFrame(23.8223, 90.4254)


def _driven_then_stopped(stopped_updates: bool, fix_speed_after_mps: float = 0.0) -> PoseEstimator:
    """North at 0.6 m/s for 10 s (fixes at 5 Hz, heading 0), then the motors stop at t = 10 s: the truth
    coasts 0.6 x exp(-t/0.3) and stands. Fixes go on giving the true position and ``fix_speed_after_mps``."""
    est = PoseEstimator(FRAME, EstimatorConfig(latency_s=0.0))
    t = 0.0
    for k in range(0, 400):
        t = k * 0.05
        before = t < 10.0
        n_true = 0.6 * t if before else 6.0 + 0.18 * (1.0 - math.exp(-(t - 10.0) / 0.3))
        est.on_compass(0.0, t)
        if k % 4 == 0:
            speed = 0.6 if before else fix_speed_after_mps
            est.on_gps(*FRAME.to_ll(0.0, n_true), speed, 0.0, True, t)
        if not before and stopped_updates:
            est.on_motors_stopped(0.6 * math.exp(-(t - 10.0) / 0.3), t)
    return est


def test_the_estimate_stops_with_the_rover_when_the_motors_stop() -> None:
    with_stop = _driven_then_stopped(True).pose(20.0)
    without = _driven_then_stopped(False).pose(20.0)
    assert with_stop.speed_mps < 0.01
    assert abs(with_stop.n_m - 6.18) < 0.03  # where the rover stands
    assert abs(without.n_m - 6.18) > abs(with_stop.n_m - 6.18)


def test_a_rover_pushed_while_its_motors_are_still_is_followed_by_the_receiver() -> None:
    est = _driven_then_stopped(False)
    t = 20.0
    est.on_gps(*FRAME.to_ll(0.0, 6.18), 0.8, 0.0, True, t)  # the receiver: moving at 0.8 m/s
    assert not est.on_motors_stopped(0.0, t + 0.05)  # a push: the zero is not measured
    assert est.on_gps(*FRAME.to_ll(0.0, 6.34), 0.1, 0.0, True, t + 0.2)
    assert est.on_motors_stopped(0.0, t + 0.25)  # still again: measured


def test_it_can_be_turned_off() -> None:
    from dataclasses import replace

    est = _driven_then_stopped(False)
    est.config = replace(est.config, rest_speed_sigma_mps=0.0)
    assert not est.on_motors_stopped(0.0, 20.05)


def test_on_the_rovers_program_the_estimate_moves_with_the_rover_while_it_stops_and_pivots() -> None:
    """Lockstep, NEO-6M, purbachal_square's three pivots: from the last driving sample before each stop to
    the first after the pivot, the estimate moves about as far as the rover does (the old code: 0.2-0.3 m
    further, the NEO-6M's wander and the coasting velocity)."""
    plan = bundled_course("purbachal_square.plan")
    track = run_sim(load_mission(plan), zones=load_plan_zones(plan), seed=301, gps_model="neo6m").track
    excess = []
    for i in range(1, len(track.mode)):
        if track.mode[i] == "drive" or track.mode[i - 1] != "drive":
            continue
        j = next((j for j in range(i, len(track.mode)) if track.mode[j] == "drive"), None)
        if j is None or "pivot" not in track.mode[i:j]:
            continue
        (e0, n0), (e1, n1) = track.est_en[i - 1], track.est_en[j]
        (te0, tn0), (te1, tn1) = track.true_en[i - 1], track.true_en[j]
        excess.append(math.hypot(e1 - e0, n1 - n0) - math.hypot(te1 - te0, tn1 - tn0))
    assert len(excess) == 3
    assert statistics.median(excess) < 0.1
