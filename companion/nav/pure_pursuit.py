"""PX4's pure pursuit for differential rovers (NAV_FOLLOWER 2), from its published equations.

Owns PX4's steering and arrival rules behind the vehicle's ``Follower`` interface (legs, start and
the stop/hold cycle come from ``companion.nav.peer_legs``):

* **Lookahead point** (PX4 src/lib/pure_pursuit): L = clamp(PP_LOOKAHD_GAIN x |speed setpoint|,
  PP_LOOKAHD_MIN, PP_LOOKAHD_MAX). With u the unit vector of the leg (prev -> wp), s = (pos - prev).u
  the distance along it, c = prev + s u the closest point and e = |c - pos|: aim at the waypoint if
  it is closer than L, the leg has no length, or s is past the leg's end; else, if e > L, aim at
  prev when c lies behind it, else at c; else at the intersection prev + (s + sqrt(L^2 - e^2)) u.
* **Yaw**: the yaw setpoint is the bearing to that point; the yaw rate a P on the heading error
  (RO_YAW_P, limited to RO_YAW_RATE_LIM); the wheels' speed difference is yaw rate x track / 2
  (RD_WHEEL_TRACK, through ``companion.nav.mixer.turn_rate_drive``).
* **Spot turns**: the rover drives while |heading error| <= RD_TRANS_DRV_TRN, turns on the spot
  (speed 0) above it, and drives again below RD_TRANS_TRN_DRV (PX4's DifferentialPosControl).
  PX4 also stops at every waypoint whose corner turns more than RD_TRANS_DRV_TRN (its parameter's
  documented second use) and drives through the gentler ones.
* **Speed**: cruise, limited by deceleration and jerk so the rover stops at the waypoint: PX4's
  ``computeMaxSpeedFromDistance`` (v = (-b + sqrt(b^2 + 8 a d + 4 v_end^2)) / 2 with b = 4 a^2 / j),
  to the waypoint for a stop, to the edge of NAV_ACC_RAD for a drive-through.
* **Arrival**: within NAV_ACC_RAD of the waypoint (an item's own acceptance radius, param2, when it
  has one). At a stop the motors go neutral there.

Not modelled: PX4's closed-loop yaw-rate controller on a gyro (this rover has a compass only: the
rate is fed forward through the wheel track), its speed controller (the duty is speed / full speed,
as ours), and its course-hold mode.
"""

from __future__ import annotations

import enum
import math
from collections.abc import Mapping
from dataclasses import dataclass, field, replace

from companion.mission.items import Mission
from companion.nav.estimator import Pose
from companion.nav.follower import FollowerConfig, FollowerOutput, Leg, Mode, build_legs
from companion.nav.geo import LocalFrame, wrap_180_deg
from companion.nav.mixer import STOP, Setpoint, turn_rate_drive, turn_rate_pivot
from companion.nav.peer_legs import PeerLegs
from companion.param_decl import REAL32, config_from_values, param


class AimRule(enum.Enum):
    """Which of PX4's cases chose the point pure pursuit steers at."""

    WAYPOINT = "waypoint"  # closer than the lookahead, a zero-length leg, or past the leg's end
    PREVIOUS = "previous"  # beyond the lookahead from the leg, behind its start
    CLOSEST = "closest"  # beyond the lookahead from the leg, beside it: the closest point on it
    INTERSECTION = "intersection"  # the lookahead circle's intersection with the leg


def lookahead_m(gain: float, speed_mps: float, min_m: float, max_m: float) -> float:
    """L = clamp(gain x |speed|, min, max)."""
    return min(max_m, max(min_m, gain * abs(speed_mps)))


def aim_point(prev_en: tuple[float, float], wp_en: tuple[float, float], pos_en: tuple[float, float],
              lookahead: float) -> tuple[AimRule, tuple[float, float]]:
    """The point PX4's pure pursuit steers at, and the rule that chose it (local east-north metres)."""
    de, dn = wp_en[0] - prev_en[0], wp_en[1] - prev_en[1]
    length = math.hypot(de, dn)
    pe, pn = pos_en[0] - prev_en[0], pos_en[1] - prev_en[1]
    if length < 1e-6:
        return AimRule.WAYPOINT, wp_en
    ue, un = de / length, dn / length
    s = pe * ue + pn * un
    if math.hypot(wp_en[0] - pos_en[0], wp_en[1] - pos_en[1]) < lookahead or s > length:
        return AimRule.WAYPOINT, wp_en
    closest = (prev_en[0] + s * ue, prev_en[1] + s * un)
    e = math.hypot(closest[0] - pos_en[0], closest[1] - pos_en[1])
    if e > lookahead:
        if s <= 0.0:
            return AimRule.PREVIOUS, prev_en
        return AimRule.CLOSEST, closest
    ahead = s + math.sqrt(lookahead * lookahead - e * e)
    return AimRule.INTERSECTION, (prev_en[0] + ahead * ue, prev_en[1] + ahead * un)


def max_speed_from_distance(jerk_mps3: float, decel_mps2: float, dist_m: float, final_speed_mps: float) -> float:
    """PX4's ``computeMaxSpeedFromDistance``: the speed from which the rover still reaches
    ``final_speed_mps`` within ``dist_m`` at ``decel_mps2``, after the 2 a / j it takes to reach that
    deceleration at ``jerk_mps3``; never below the final speed."""
    b = 4.0 * decel_mps2 * decel_mps2 / jerk_mps3
    c = -2.0 * decel_mps2 * max(0.0, dist_m) - final_speed_mps * final_speed_mps
    return max(0.5 * (-b + math.sqrt(b * b - 4.0 * c)), final_speed_mps)


class DriveState(enum.Enum):
    """PX4's DifferentialPosControl states."""

    DRIVING = "driving"
    SPOT_TURNING = "spot turning"


def next_drive_state(state: DriveState, heading_error_rad: float, drv_trn_rad: float, trn_drv_rad: float) -> DriveState:
    """PX4's hysteresis: spot-turn above RD_TRANS_DRV_TRN, drive again below RD_TRANS_TRN_DRV."""
    err = abs(heading_error_rad)
    if state is DriveState.DRIVING and err > drv_trn_rad:
        return DriveState.SPOT_TURNING
    if state is DriveState.SPOT_TURNING and err < trn_drv_rad:
        return DriveState.DRIVING
    return state


@dataclass(frozen=True, slots=True)
class PurePursuitConfig:
    """PX4's pure-pursuit tuning, under PX4's parameter names (values tuned for this rover:
    docs/benchmarks.md, Peer followers)."""

    lookahead_gain: float = field(default=1.0, metadata=param(
        "PP_LOOKAHD_GAIN", REAL32, 0.0, 100.0, "s", "pure pursuit",
        "PX4 pure pursuit (NAV_FOLLOWER 2): lookahead distance per m/s of speed setpoint."))
    lookahead_min_m: float = field(default=0.3, metadata=param(
        "PP_LOOKAHD_MIN", REAL32, 0.1, 100.0, "m", "pure pursuit",
        "PX4 pure pursuit: shortest lookahead distance (PX4's default 1 m; 0.3 m tuned for this rover)."))
    lookahead_max_m: float = field(default=10.0, metadata=param(
        "PP_LOOKAHD_MAX", REAL32, 0.1, 100.0, "m", "pure pursuit",
        "PX4 pure pursuit: longest lookahead distance."))
    acceptance_radius_m: float = field(default=0.5, metadata=param(
        "NAV_ACC_RAD", REAL32, 0.05, 200.0, "m", "pure pursuit",
        "PX4 pure pursuit: a waypoint is reached within this distance (a mission item's own acceptance "
        "radius, param2, takes precedence); a stop waypoint is stopped on here."))
    drive_to_turn_rad: float = field(default=0.174533, metadata=param(
        "RD_TRANS_DRV_TRN", REAL32, 0.001, math.pi, "rad", "pure pursuit",
        "PX4 pure pursuit: heading error above which the rover stops and turns on the spot; the rover also "
        "stops at every waypoint whose corner turns more than this."))
    turn_to_drive_rad: float = field(default=0.0872665, metadata=param(
        "RD_TRANS_TRN_DRV", REAL32, 0.001, math.pi, "rad", "pure pursuit",
        "PX4 pure pursuit: heading error below which a turn on the spot ends and the rover drives."))
    yaw_p: float = field(default=4.0, metadata=param(
        "RO_YAW_P", REAL32, 0.0, 100.0, "1/s", "pure pursuit",
        "PX4 pure pursuit: yaw rate setpoint per radian of heading error (4 tuned for this rover)."))
    yaw_rate_limit_dps: float = field(default=60.0, metadata=param(
        "RO_YAW_RATE_LIM", REAL32, 1.0, 1000.0, "deg/s", "pure pursuit",
        "PX4 pure pursuit: largest yaw rate setpoint."))
    decel_limit_mps2: float = field(default=0.25, metadata=param(
        "RO_DECEL_LIM", REAL32, 0.0, 100.0, "m/s/s", "pure pursuit",
        "PX4 pure pursuit: deceleration the approach to a stop is planned for (0 disables the slow-down)."))
    jerk_limit_mps3: float = field(default=0.5, metadata=param(
        "RO_JERK_LIM", REAL32, 0.0, 100.0, "m/s/s/s", "pure pursuit",
        "PX4 pure pursuit: jerk the approach to a stop is planned for (0 disables the slow-down)."))
    wheel_track_m: float = field(default=1.05, metadata=param(
        "RD_WHEEL_TRACK", REAL32, 0.001, 100.0, "m", "pure pursuit",
        "PX4 pure pursuit: wheel track that turns a yaw rate into a wheel speed difference (yaw rate x track / "
        "2). The effective track: a skid-steer rover turns as if its wheels were further apart (0.7 m x 1.5)."))


def pure_pursuit_config_from(params: Mapping[str, float]) -> PurePursuitConfig:
    """The tuning for these parameter values (missing names read as defaults)."""
    return config_from_values(PurePursuitConfig, params)


class PurePursuitFollower(PeerLegs):
    """PX4's pure pursuit and spot-turn state machine behind the vehicle's ``Follower`` interface."""

    def __init__(self, mission: Mission, frame: LocalFrame, config: FollowerConfig,
                 tuning: PurePursuitConfig | None = None) -> None:
        self.tuning = tuning if tuning is not None else PurePursuitConfig()
        # An item without its own acceptance radius gets NAV_ACC_RAD (PX4's), not WP_RADIUS.
        legs = build_legs(mission, frame, replace(config, wp_radius_m=self.tuning.acceptance_radius_m))
        super().__init__(legs, config)
        self.drive_state = DriveState.DRIVING
        self.aim_rule: AimRule | None = None

    def set_tuning(self, tuning: PurePursuitConfig) -> None:
        """New PX4 parameters: they act on the next cycle."""
        self.tuning = tuning

    def stops_at(self, leg: Leg) -> bool:
        """PX4 comes to a stop at the last waypoint, one with a hold time, and a corner sharper than
        RD_TRANS_DRV_TRN."""
        return leg.is_last or leg.hold_s > 0.0 or math.radians(leg.turn_after_deg) > self.tuning.drive_to_turn_rad

    def update(self, pose: Pose, now_s: float) -> FollowerOutput:
        self._begin_cycle(pose, now_s)
        self._try_start(pose, now_s)
        reached: int | None = None
        setpoint: Setpoint = STOP
        bearing_deg = self.leg.geometry.bearing_deg
        if self.mode in (Mode.DRIVE, Mode.PIVOT):
            leg = self.leg
            g = leg.geometry
            wp_dist = math.hypot(g.end_e_m - pose.e_m, g.end_n_m - pose.n_m)
            stop = self.stops_at(leg)
            if wp_dist <= leg.acceptance_radius_m:
                reached = leg.seq
                if stop:
                    self._enter(Mode.SETTLE, now_s)
                else:
                    self._next_leg(now_s)
        if self.mode in (Mode.DRIVE, Mode.PIVOT):
            setpoint, bearing_deg = self._steer(pose, now_s)
        elif self.mode in (Mode.SETTLE, Mode.HOLD):
            self._settle_or_hold(pose, now_s)
        return self._output(setpoint, pose, reached, bearing_deg)

    def _steer(self, pose: Pose, now_s: float) -> tuple[Setpoint, float]:
        t, c = self.tuning, self.config
        leg = self.leg
        g = leg.geometry
        wp_dist = math.hypot(g.end_e_m - pose.e_m, g.end_n_m - pose.n_m)
        cruise = self._cruise_mps(leg)
        speed = cruise
        if t.decel_limit_mps2 > 0.0 and t.jerk_limit_mps3 > 0.0:
            arrival = 0.0 if self.stops_at(leg) else cruise
            dist = wp_dist - leg.acceptance_radius_m if arrival > 0.0 else wp_dist
            speed = min(cruise, max_speed_from_distance(t.jerk_limit_mps3, t.decel_limit_mps2, dist, arrival))
        lookahead = lookahead_m(t.lookahead_gain, speed, t.lookahead_min_m, t.lookahead_max_m)
        self.aim_rule, aim = aim_point((g.start_e_m, g.start_n_m), (g.end_e_m, g.end_n_m), (pose.e_m, pose.n_m),
                                       lookahead)
        yaw_sp_deg = math.degrees(math.atan2(aim[0] - pose.e_m, aim[1] - pose.n_m))
        error_rad = math.radians(wrap_180_deg(yaw_sp_deg - pose.heading_deg))
        self.drive_state = next_drive_state(self.drive_state, error_rad, t.drive_to_turn_rad, t.turn_to_drive_rad)
        limit = math.radians(t.yaw_rate_limit_dps)
        rate = max(-limit, min(limit, t.yaw_p * error_rad))
        duty_per_rps = t.wheel_track_m / (2.0 * c.full_speed_mps)
        mode = Mode.PIVOT if self.drive_state is DriveState.SPOT_TURNING else Mode.DRIVE
        if self.mode != mode:
            self._enter(mode, now_s)
        if mode is Mode.PIVOT:
            return turn_rate_pivot(rate, duty_per_rps), yaw_sp_deg % 360.0
        return turn_rate_drive(speed, rate, c.full_speed_mps, duty_per_rps), yaw_sp_deg % 360.0
