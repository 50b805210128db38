"""What the peer followers (PX4's pure pursuit, ArduPilot's L1) share: legs, start, stop and hold.

The peers differ from ours in how they steer and when they arrive, not in how a mission becomes
legs or in how the vehicle drives them: both take the legs ``companion.nav.follower.build_legs``
makes, start the first leg where the rover believes it is (as PX4 and ArduPilot start a mission
from the current position), wait for the estimate to settle before driving off (the same rule as
ours, so every follower starts from the same estimate), and at a waypoint they stop on wait for the
rover to stand still, hold for the item's hold time, then go on. The steering and the arrival
rule are each peer's own (``companion.nav.pure_pursuit``, ``companion.nav.l1``).
"""

from __future__ import annotations

import math
from dataclasses import replace

from companion.nav.estimator import Pose
from companion.nav.follower import FollowerConfig, FollowerOutput, Leg, Mode, TurnRate, moved_start
from companion.nav.geo import LegGeometry
from companion.nav.mixer import Setpoint

#: Turning slower than this (and slower than SETTLE_SPEED) a stopped rover counts as standing still.
STILL_TURN_RATE_DPS = 5.0


class PeerLegs:
    """The legs and the stop/hold cycle of a peer follower; subclasses steer (``update``)."""

    def __init__(self, legs: list[Leg], config: FollowerConfig) -> None:
        if not legs:
            raise ValueError("a mission needs at least one waypoint to follow")
        self.legs = legs
        self.config = config
        self.leg_index = 0
        self.mode = Mode.WAIT_FOR_POSE
        self.speed_override_mps: float | None = None  # DO_CHANGE_SPEED sent as a command
        self._mode_since_s = 0.0
        self._wait_since_s: float | None = None
        self._last_t_s: float | None = None
        self._turn_rate = TurnRate()  # the heading differenced (the peers do not take the gyro's)
        self._last_pose_en: tuple[float, float] | None = None

    @property
    def leg(self) -> Leg:
        return self.legs[self.leg_index]

    def on_fix(self, lat_deg: float | None, lon_deg: float | None, valid: bool, now_s: float) -> None:
        """The peers steer on the estimator's pose, which has already taken this fix."""

    def on_heading(self, heading_deg: float, now_s: float) -> None:
        """The peers steer on the estimator's heading."""

    def on_position_reset(self, de_m: float, dn_m: float) -> None:
        """The first leg began at the believed position: it moves with the estimate (as ours)."""
        if self.mode != Mode.WAIT_FOR_POSE and self.leg_index == 0:
            self.legs[0] = moved_start(self.legs[0], de_m, dn_m)

    def set_config(self, config: FollowerConfig) -> None:
        self.config = config

    def control_position_en(self) -> tuple[float, float] | None:
        return self._last_pose_en

    # ----- for the subclasses -------------------------------------------------------------
    def _begin_cycle(self, pose: Pose, now_s: float) -> float:
        """Book-keeping at the top of ``update``; returns the time since the last cycle."""
        if pose.valid:
            self._last_pose_en = (pose.e_m, pose.n_m)
        dt = 0.0 if self._last_t_s is None else max(0.0, now_s - self._last_t_s)
        self._last_t_s = now_s
        self._turn_rate.update(pose.heading_deg, dt)
        return dt

    def _try_start(self, pose: Pose, now_s: float) -> bool:
        """Leave WAIT_FOR_POSE (the first leg from the believed position) once the estimate has settled."""
        c = self.config
        if self.mode != Mode.WAIT_FOR_POSE or not pose.valid:
            return False
        if self._wait_since_s is None:
            self._wait_since_s = now_s
        if pose.pos_sigma_m <= c.start_pos_sigma_m or now_s - self._wait_since_s >= c.start_wait_max_s:
            first = self.legs[0]
            g = first.geometry
            self.legs[0] = replace(first, geometry=LegGeometry(pose.e_m, pose.n_m, g.end_e_m, g.end_n_m))
            self._enter(Mode.DRIVE, now_s)
            return True
        return False

    def _settle_or_hold(self, pose: Pose, now_s: float) -> None:
        """SETTLE: wait to stand still on the waypoint, then DONE, HOLD or the next leg; HOLD: wait."""
        c = self.config
        leg = self.leg
        if self.mode == Mode.SETTLE:
            still = pose.speed_mps < c.settle_speed_mps and abs(self._turn_rate.dps) < STILL_TURN_RATE_DPS
            if still or now_s - self._mode_since_s > c.settle_timeout_s:
                if leg.is_last:
                    self._enter(Mode.DONE, now_s)
                elif leg.hold_s > 0.0:
                    self._enter(Mode.HOLD, now_s)
                else:
                    self._next_leg(now_s)
        elif self.mode == Mode.HOLD and now_s - self._mode_since_s >= leg.hold_s:
            self._next_leg(now_s)

    def _next_leg(self, now_s: float) -> None:
        if self.leg_index + 1 < len(self.legs):
            self.leg_index += 1
        self._enter(Mode.DRIVE, now_s)

    def _enter(self, mode: Mode, now_s: float) -> None:
        self.mode = mode
        self._mode_since_s = now_s

    def _cruise_mps(self, leg: Leg) -> float:
        return self.speed_override_mps or leg.speed_mps

    def _output(self, setpoint: Setpoint, pose: Pose, reached: int | None, target_bearing_deg: float) -> FollowerOutput:
        leg = self.leg
        along, cross = leg.geometry.project(pose.e_m, pose.n_m)
        wp_dist = math.hypot(leg.geometry.end_e_m - pose.e_m, leg.geometry.end_n_m - pose.n_m)
        return FollowerOutput(setpoint, self.mode, self.leg_index, cross, along, wp_dist, target_bearing_deg,
                              reached, self.mode == Mode.DONE)
