"""Position keeping while the rover waits at a goal: ArduPilot Rover's loiter (LOIT_TYPE, LOIT_RADIUS).

Owns what the motors do while a mission item holds the rover at its goal (a waypoint's hold time,
NAV_LOITER_TIME, NAV_LOITER_UNLIM, NAV_DELAY) and while GUIDED stands at its go-to point, when
LOIT_WAITS is 1. Sans-IO: ``PositionKeeper.update(pose, now_s, config)`` returns a ``KeeperOutput``
(a setpoint for the vehicle's one mixer, and whether the rear drives, which the vehicle carries out as
it does DO_SET_REVERSE: the wheel command turned round).

ArduPilot's mode_loiter.cpp, read in its source: within LOIT_RADIUS of the target the rover drifts
(speed to 0); beyond it the speed is min((distance - LOIT_RADIUS) x LOIT_SPEED_GAIN, WP_SPEED), reduced
by the heading error (to 75 % at 45 degrees, 50 % at 90 and beyond), towards the bearing to the target,
bow first (LOIT_TYPE 1), stern first (2), or whichever needs less turning (0). ArduPilot has no hysteresis,
and its ground rovers do not loiter at waits at all (only boats: mode_auto.cpp's ``start_loiter`` for
``is_boat()``; cars stop). What differs here, and why:

* **Hysteresis.** Once beyond LOIT_RADIUS the rover drives back to the target itself (speed
  min(distance x LOIT_SPEED_GAIN, WP_SPEED), at least the motors' MOT_THR_MIN) and stops when the target
  is abeam or behind (less than the coast, STOP_LEAD x speed, ahead), not on the radius: ArduPilot's law
  parks it on the radius, where the NEO-6M's wander takes it out again.
* **Turning.** A heading error beyond WP_PIVOT_ANGLE is first turned out on the spot with the follower's
  pivot (PIVOT_P, PIVOT_DUTY_MIN/MAX, PIVOT_DONE_ANG, PIVOT_LEAD); while driving, steering is PIVOT_P
  duty per degree of heading error. ArduPilot steers its attitude controller to the bearing.
* **Direction.** LOIT_TYPE 0 chooses bow or stern when a correction starts and keeps it to its end
  (ArduPilot chooses every cycle, which flips at 90 degrees).
* **Target.** The goal itself (the item's location, the go-to point; for NAV_DELAY where the rover stood
  when the delay began), not ArduPilot's projected stopping point.
* **Where the rover is.** ArduPilot uses its EKF's position. Here the position the keeper works with (``kept_en``)
  starts at the estimate's when the wait begins and is carried on the receiver's Doppler velocity
  (``on_ground_velocity``), pulled towards the estimate with the time constant LOIT_DR_TAU (120 s). A standing
  NEO-6M's position wanders metres a minute (its bias) while its Doppler velocity has no bias: the estimate of a
  standing rover wandered 3 m in a minute (median), and keeping to it (LOIT_DR_TAU 0, ArduPilot's) drove the
  standing rover after the wander in 8 of 10 seeds, away from where it truly stood. A push, a slide is motion:
  the Doppler velocity sees it at once, across the rover too (the estimator, whose no-sideways-motion constraint
  says that cannot happen, takes 10-15 s); the drive back is carried the same way, so it returns to where the
  rover truly stood, not to where the wandering estimate says the goal is (docs/benchmarks.md, Position keeping).
"""

from __future__ import annotations

import enum
import math
from collections.abc import Mapping
from dataclasses import dataclass, field

from companion.nav.estimator import Pose
from companion.nav.follower import FollowerConfig, TurnRate, pivot_turn
from companion.nav.geo import opposite_deg, wrap_180_deg
from companion.nav.mixer import STOP, Drive, Setpoint
from companion.nav.pid import clamp
from companion.param_decl import FLAG, INT8, REAL32, Conversion, config_from_values, param

#: ArduPilot's speed reduction for heading error: 1 - min(|error| / 90 deg, 1) x this.
YAW_SPEED_CUT = 0.5
#: Longest gap between two fixes' velocities that is integrated (a dropout is not a push).
VELOCITY_GAP_MAX_S = 1.0


class LoiterType(enum.IntEnum):
    """LOIT_TYPE: which end of the rover faces the target as it drives back."""

    NEAREST = 0  # forward or reverse, whichever needs less turning
    BOW = 1  # always the bow
    STERN = 2  # always the stern


_LOITER_TYPE = Conversion(lambda value: LoiterType(int(value)), float)


@dataclass(frozen=True, slots=True)
class LoiterConfig:
    """The loiter parameters (ArduPilot Rover's names, its defaults), and ours that switches it on at waits."""

    at_waits: bool = field(default=True, metadata=param(
        "LOIT_WAITS", INT8, 0, 1, "", "mission",
        "1: while a mission item waits at its goal (a waypoint's hold time, NAV_LOITER_TIME, NAV_LOITER_UNLIM, "
        "NAV_DELAY) and while GUIDED stands at its go-to point, the rover drives back to the goal when its "
        "position is more than LOIT_RADIUS from it (ArduPilot's loiter, which ArduPilot does there for boats "
        "only). 0: it stands with the motors neutral, as ArduPilot's ground rovers do. HOLD always stands.",
        values="0:Stand still,1:Keep position", convert=FLAG))
    loiter_type: LoiterType = field(default=LoiterType.NEAREST, metadata=param(
        "LOIT_TYPE", INT8, 0, 2, "", "mission",
        "Which end faces the goal while driving back to it (LOIT_WAITS 1): 0 forward or reverse, whichever "
        "needs less turning (chosen as the correction starts), 1 always the bow, 2 always the stern.",
        values="0:Forward or reverse,1:Bow,2:Stern", convert=_LOITER_TYPE))
    radius_m: float = field(default=2.0, metadata=param(
        "LOIT_RADIUS", REAL32, 0.0, 20.0, "m", "mission",
        "Waiting at a goal (LOIT_WAITS 1), the rover stands while it believes it is within this distance of "
        "the goal; further, it drives back to the goal itself and stops there. 0 corrects any distance, as "
        "ArduPilot's 0 (with a NEO-6M it will drive about all the time)."))
    speed_gain: float = field(default=0.5, metadata=param(
        "LOIT_SPEED_GAIN", REAL32, 0.0, 5.0, "1/s", "mission",
        "Driving back to the goal: speed per metre of distance to it (m/s per m), up to WP_SPEED/CRUISE_SPEED "
        "and at least what MOT_THR_MIN gives; reduced by the heading error as ArduPilot's (half at 90 degrees)."))
    dr_tau_s: float = field(default=120.0, metadata=param(
        "LOIT_DR_TAU", REAL32, 0.0, 3600.0, "s", "mission",
        "Waiting at a goal (LOIT_WAITS 1), the rover's position is carried on the receiver's Doppler velocity from "
        "where the estimate was when the wait began, and pulled towards the estimate with this time constant: a "
        "NEO-6M's position wanders metres a minute with the rover standing (its bias), its velocity does not, "
        "while a push or a slide shows in both. 0: the estimate itself, as ArduPilot (the standing rover then "
        "drives after the wander)."))


def loiter_config_from(params: Mapping[str, float]) -> LoiterConfig:
    """The loiter settings for these parameter values (missing names read as defaults)."""
    return config_from_values(LoiterConfig, params)


class KeeperState(enum.Enum):
    STANDING = "standing"  # within LOIT_RADIUS (or back from a correction): motors neutral
    TURNING = "turning"  # a correction's turn on the spot towards (or away from) the target
    DRIVING = "driving"  # a correction's drive back to the target


@dataclass(frozen=True, slots=True)
class KeeperOutput:
    setpoint: Setpoint  # in the driven end's frame: with ``reverse`` the vehicle turns the wheel command round
    reverse: bool  # the stern leads (the vehicle mirrors the command, as for DO_SET_REVERSE)
    state: KeeperState
    dist_m: float  # from the kept position to the target (nan before there is one)
    started: bool = False  # a correction started on this cycle


class PositionKeeper:
    """One wait's position keeping about ``target_en`` (local east-north m; None: where the rover stands at the
    first valid pose)."""

    def __init__(self, target_en: tuple[float, float] | None) -> None:
        self.target_en = target_en
        self.state = KeeperState.STANDING
        self.reverse = False
        self.corrections = 0  # corrections started in this wait
        self.bearing_deg = math.nan  # from the kept position to the target, on the last update
        self.dist_m = math.nan
        self.kept_en: tuple[float, float] | None = None  # where the keeper believes the rover is (LOIT_DR_TAU)
        self._kept_t_s: float | None = None  # when kept_en was last pulled towards the estimate
        self._velocity_at: tuple[float, float, float] | None = None  # (t_s, ve, vn) of the last fix's velocity
        self._turn_rate = TurnRate()
        self._last_t_s: float | None = None  # of the last update

    def on_ground_velocity(self, speed_mps: float, course_deg: float, now_s: float) -> None:
        """A fix's Doppler speed and course over ground, as it arrived: carries ``kept_en`` since the last one."""
        ve = speed_mps * math.sin(math.radians(course_deg))
        vn = speed_mps * math.cos(math.radians(course_deg))
        last = self._velocity_at
        if self.kept_en is not None and last is not None and 0.0 < now_s - last[0] <= VELOCITY_GAP_MAX_S:
            dt_s = now_s - last[0]
            self.kept_en = (self.kept_en[0] + 0.5 * (ve + last[1]) * dt_s,
                            self.kept_en[1] + 0.5 * (vn + last[2]) * dt_s)
        self._velocity_at = (now_s, ve, vn)

    def _kept(self, pose: Pose, now_s: float, tau_s: float) -> tuple[float, float]:
        """``kept_en`` pulled towards the estimate by this cycle's share of LOIT_DR_TAU (0: the estimate)."""
        here = (pose.e_m, pose.n_m)
        if self.kept_en is None or tau_s <= 0.0:
            self.kept_en = here
        elif self._kept_t_s is not None and now_s > self._kept_t_s:
            k = 1.0 - math.exp(-(now_s - self._kept_t_s) / tau_s)
            self.kept_en = (self.kept_en[0] + k * (here[0] - self.kept_en[0]),
                            self.kept_en[1] + k * (here[1] - self.kept_en[1]))
        self._kept_t_s = now_s
        return self.kept_en

    def update(self, pose: Pose, now_s: float, loiter: LoiterConfig, follower: FollowerConfig) -> KeeperOutput:
        """The setpoint for this control cycle. A pose that is not valid stands the rover."""
        dt = now_s - self._last_t_s if self._last_t_s is not None else 0.0
        self._last_t_s = now_s
        turn_rate_dps = self._turn_rate.update(pose.heading_deg, dt, pose.yaw_rate_dps)
        if not pose.valid:
            self.state = KeeperState.STANDING
            return KeeperOutput(STOP, False, self.state, math.nan)
        if self.target_en is None:
            self.target_en = (pose.e_m, pose.n_m)
        kept_e, kept_n = self._kept(pose, now_s, loiter.dr_tau_s)
        de, dn = self.target_en[0] - kept_e, self.target_en[1] - kept_n
        dist_m = math.hypot(de, dn)
        bearing_deg = math.degrees(math.atan2(de, dn)) % 360.0
        self.dist_m, self.bearing_deg = dist_m, bearing_deg
        started = False
        if self.state is KeeperState.STANDING:
            if dist_m <= loiter.radius_m:
                return KeeperOutput(STOP, False, self.state, dist_m)
            self.reverse = self._choose_reverse(loiter.loiter_type, wrap_180_deg(bearing_deg - pose.heading_deg))
            self.corrections += 1
            started = True
        heading_deg = opposite_deg(pose.heading_deg) if self.reverse else pose.heading_deg
        error_deg = wrap_180_deg(bearing_deg - heading_deg)
        c = follower
        if started:
            # Only a correction's start turns on the spot: close to the target the bearing swings as the rover
            # passes it, and turning after it there circled the rover for half a minute.
            self.state = KeeperState.TURNING if abs(error_deg) > c.pivot_angle_deg else KeeperState.DRIVING
        if self.state is KeeperState.TURNING:
            turn = pivot_turn(error_deg, turn_rate_dps, c)
            if turn is None:
                self.state = KeeperState.DRIVING
            else:
                return KeeperOutput(turn, self.reverse, self.state, dist_m, started)
        ahead_m = dist_m * math.cos(math.radians(error_deg))
        v_min_mps = c.limits.min_duty * c.full_speed_mps
        if ahead_m <= max(pose.speed_mps, v_min_mps) * c.stop_lead_s:
            self.state = KeeperState.STANDING  # abeam or behind, or within the coast: stop here
            return KeeperOutput(STOP, False, self.state, dist_m, started)
        speed_mps = min(loiter.speed_gain * dist_m, c.cruise_speed_mps)
        speed_mps *= 1.0 - min(abs(error_deg) / 90.0, 1.0) * YAW_SPEED_CUT
        base_duty = clamp(speed_mps / c.full_speed_mps, c.limits.min_duty, c.limits.max_duty)
        # A positive compensation turns left (the right side faster): steer against the error.
        steer = clamp(-c.pivot_gain_per_deg * error_deg, -c.xtrack_gains.output_limit, c.xtrack_gains.output_limit)
        return KeeperOutput(Drive(base_duty, steer), self.reverse, self.state, dist_m, started)

    @staticmethod
    def _choose_reverse(loiter_type: LoiterType, bow_error_deg: float) -> bool:
        if loiter_type is LoiterType.STERN:
            return True
        if loiter_type is LoiterType.BOW:
            return False
        return abs(bow_error_deg) > 90.0
