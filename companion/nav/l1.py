"""ArduPilot's L1 controller with Rover's pivot rule (NAV_FOLLOWER 3), from its published equations.

Owns AP_L1_Control's steering and Rover's arrival and pivot rules behind the vehicle's ``Follower``
interface (legs, start and the stop/hold cycle come from ``companion.nav.peer_legs``):

* **L1** (libraries/AP_L1_Control, ``update_waypoint``): K = 4 zeta^2, L1 = zeta T V / pi with
  zeta = NAVL1_DAMPING, T = NAVL1_PERIOD and V the ground speed (floored at 0.1 m/s, the compass
  heading giving its direction). On the leg, Nu1 = asin(clamp(xtrack / L1, +-0.7071)) plus an
  integrator (NAVL1_XTRACK_I x Nu1 x dt, accumulated while |Nu1| < 5 degrees, bounded to +-0.1 rad),
  Nu2 = the angle between the velocity and the leg, Nu = clamp(Nu1 + Nu2, +-pi/2); more than L1
  behind the leg's start (and more than 45 degrees off its line) Nu is the angle to the start,
  more than 3 s of travel past its end the angle to the end. The lateral acceleration is
  K V^2 / L1 sin(Nu), the turn rate a / V.
* **Steering**: the turn rate becomes a wheel-duty difference through ATC_STR_RAT_FF (Rover's
  turn-rate feed-forward, ``companion.nav.mixer.turn_rate_drive``).
* **Pivots** (Rover's AR_WPNav): when the heading is more than WP_PIVOT_ANGLE off the bearing to
  the waypoint the rover stops and turns on the spot at up to WP_PIVOT_RATE (ATC_STR_ANG_P x the
  heading error), until within 5 degrees. A waypoint whose corner is sharper than WP_PIVOT_ANGLE,
  the last one and one with a hold time are stopped on.
* **Speed**: cruise, limited to sqrt(v_end^2 + 2 ATC_DECEL_MAX d) so the rover slows toward a stop
  (v_end 0) at distance d from the waypoint. Rover also caps the speed at a drive-through corner
  at sqrt(ATC_TURN_MAX_G g WP_OVERSHOOT / (1 - cos(turn))): below WP_PIVOT_ANGLE that is above 4 m/s
  at every corner, so at this rover's speeds it never acts and is left out.
* **Arrival**: within WP_RADIUS (an item's param2 when it has one) or past the line through the
  waypoint perpendicular to the leg; at a stop the motors go neutral there. With WP_RADIUS 2 m the
  rover therefore stops up to about 2 m short of a stop waypoint: ArduPilot's rule, kept.

Not modelled: Rover's closed-loop turn-rate controller on a gyro (this rover has a compass only:
the rate is fed forward), its speed controller (the duty is speed / full speed, as ours), and
L1's "indecision" guard for a target straight behind the rover.
"""

from __future__ import annotations

import enum
import math
from collections.abc import Mapping
from dataclasses import dataclass, field

from companion.mission.items import Mission
from companion.nav.estimator import Pose
from companion.nav.follower import FollowerConfig, FollowerOutput, Mode, build_legs
from companion.nav.geo import LocalFrame, wrap_180_deg
from companion.nav.mixer import STOP, Setpoint, turn_rate_drive, turn_rate_pivot
from companion.nav.peer_legs import PeerLegs
from companion.param_decl import REAL32, config_from_values, param

SPEED_FLOOR_MPS = 0.1  # AP_L1_Control's floor on the ground speed
SINE_NU1_MAX = 0.7071  # |xtrack / L1| is clamped here: Nu1 within 45 degrees
XTRACK_I_BAND_RAD = math.radians(5.0)  # the integrator accumulates only while |Nu1| is below this
XTRACK_I_MAX_RAD = 0.1
PIVOT_DONE_DEG = 5.0  # a pivot ends within this of the target heading


class L1Rule(enum.Enum):
    """Which of AP_L1_Control's cases set Nu."""

    TO_START = "to start"  # more than L1 behind the leg's start
    PAST_END = "past end"  # more than 3 s of travel past the leg's end
    ON_LEG = "on leg"


@dataclass(frozen=True, slots=True)
class L1Result:
    """One evaluation of the L1 law. Angles are positive clockwise (a turn to the right)."""

    lat_accel_mps2: float
    nu_rad: float
    nu1_rad: float  # the clamped cross-track angle before the integrator (0 off the leg)
    xtrack_i_rad: float  # the integrator after this step (unchanged off the leg)
    l1_dist_m: float
    xtrack_m: float  # positive right of the leg
    speed_mps: float  # the (floored) ground speed the law used
    rule: L1Rule


def _bearing_rad(de: float, dn: float) -> float:
    return math.atan2(de, dn)


def _wrap_pi(angle_rad: float) -> float:
    return math.radians(wrap_180_deg(math.degrees(angle_rad)))


def l1_lateral_accel(prev_en: tuple[float, float], wp_en: tuple[float, float], pos_en: tuple[float, float],
                     vel_en: tuple[float, float], heading_deg: float, period_s: float, damping: float,
                     xtrack_i_rad: float = 0.0, xtrack_i_gain: float = 0.0, dt_s: float = 0.0) -> L1Result:
    """AP_L1_Control's lateral acceleration toward the leg prev -> wp (local east-north metres); on the
    leg the cross-track integrator ``xtrack_i_rad`` is stepped first (``integrate_xtrack``), as there."""
    ve, vn = vel_en
    speed = math.hypot(ve, vn)
    if speed < SPEED_FLOOR_MPS:
        h = math.radians(heading_deg)
        speed, ve, vn = SPEED_FLOOR_MPS, SPEED_FLOOR_MPS * math.sin(h), SPEED_FLOOR_MPS * math.cos(h)
    k = 4.0 * damping * damping
    l1 = damping * period_s * speed / math.pi
    de, dn = wp_en[0] - prev_en[0], wp_en[1] - prev_en[1]
    length = math.hypot(de, dn)
    if length < 1e-6:  # no leg: steer at the waypoint from here (ArduPilot's fallback)
        de, dn = wp_en[0] - pos_en[0], wp_en[1] - pos_en[1]
        length = max(math.hypot(de, dn), 1e-6)
    ue, un = de / length, dn / length
    ae, an = pos_en[0] - prev_en[0], pos_en[1] - prev_en[1]
    a_dist = math.hypot(ae, an)
    along = ae * ue + an * un
    xtrack = ae * un - an * ue  # right of the course positive
    course_v = _bearing_rad(ve, vn)
    nu1 = 0.0
    if a_dist > l1 and along / max(a_dist, 1.0) < -SINE_NU1_MAX:
        rule = L1Rule.TO_START
        nu = _wrap_pi(_bearing_rad(-ae, -an) - course_v)
    elif along > length + speed * 3.0:
        rule = L1Rule.PAST_END
        nu = _wrap_pi(_bearing_rad(wp_en[0] - pos_en[0], wp_en[1] - pos_en[1]) - course_v)
    else:
        rule = L1Rule.ON_LEG
        nu2 = -_wrap_pi(course_v - _bearing_rad(ue, un))  # turn back onto the leg's direction
        sine_nu1 = max(-SINE_NU1_MAX, min(SINE_NU1_MAX, xtrack / max(l1, 0.1)))
        nu1 = -math.asin(sine_nu1)  # turn toward the line
        xtrack_i_rad = integrate_xtrack(xtrack_i_rad, nu1, xtrack_i_gain, dt_s)
        nu = nu1 + xtrack_i_rad + nu2
    nu = max(-math.pi / 2.0, min(math.pi / 2.0, nu))
    lat = k * speed * speed / max(l1, 1e-6) * math.sin(nu)
    return L1Result(lat, nu, nu1, xtrack_i_rad, l1, xtrack, speed, rule)


def integrate_xtrack(xtrack_i_rad: float, nu1_rad: float, gain: float, dt_s: float) -> float:
    """AP_L1_Control's cross-track integrator: accumulates gain x Nu1 x dt while |Nu1| < 5 degrees,
    bounded to +-0.1 rad; a gain of 0 empties it."""
    if gain <= 0.0:
        return 0.0
    if abs(nu1_rad) < XTRACK_I_BAND_RAD:
        xtrack_i_rad += nu1_rad * gain * dt_s
    return max(-XTRACK_I_MAX_RAD, min(XTRACK_I_MAX_RAD, xtrack_i_rad))


def pivot_active(active: bool, heading_error_deg: float, pivot_angle_deg: float) -> bool:
    """Rover's pivot hysteresis: start above WP_PIVOT_ANGLE, end within 5 degrees."""
    err = abs(heading_error_deg)
    if err > pivot_angle_deg:
        return True
    if err < PIVOT_DONE_DEG:
        return False
    return active


@dataclass(frozen=True, slots=True)
class L1Config:
    """ArduPilot's L1 and Rover tuning, under ArduPilot's parameter names (values tuned for this rover:
    docs/benchmarks.md, Peer followers). WP_RADIUS and WP_PIVOT_ANGLE are shared with ours."""

    period_s: float = field(default=6.0, metadata=param(
        "NAVL1_PERIOD", REAL32, 1.0, 60.0, "s", "l1",
        "ArduPilot L1 (NAV_FOLLOWER 3): period of the L1 tracking loop; shorter turns harder onto the line "
        "(6 s, Rover's starting point, was also the best tuned for this rover)."))
    damping: float = field(default=0.75, metadata=param(
        "NAVL1_DAMPING", REAL32, 0.6, 1.0, "", "l1", "ArduPilot L1: damping ratio of the L1 tracking loop."))
    xtrack_i_gain: float = field(default=0.02, metadata=param(
        "NAVL1_XTRACK_I", REAL32, 0.0, 0.1, "", "l1",
        "ArduPilot L1: cross-track integrator gain (trims out a steady pull); 0 disables it."))
    pivot_rate_dps: float = field(default=60.0, metadata=param(
        "WP_PIVOT_RATE", REAL32, 1.0, 360.0, "deg/s", "l1",
        "ArduPilot L1: largest turn rate of a pivot (a turn on the spot when the heading is more than "
        "WP_PIVOT_ANGLE off the waypoint's bearing)."))
    heading_p: float = field(default=2.0, metadata=param(
        "ATC_STR_ANG_P", REAL32, 0.0, 10.0, "1/s", "l1",
        "ArduPilot L1: pivot turn rate per radian of heading error (up to WP_PIVOT_RATE)."))
    rate_ff: float = field(default=0.56, metadata=param(
        "ATC_STR_RAT_FF", REAL32, 0.0, 3.0, "duty.s/rad", "l1",
        "ArduPilot L1: left/right duty difference per rad/s of turn rate (the rover's calibration: effective "
        "track / (2 x MOT_FULL_SPEED))."))
    decel_max_mps2: float = field(default=0.25, metadata=param(
        "ATC_DECEL_MAX", REAL32, 0.01, 10.0, "m/s/s", "l1",
        "ArduPilot L1: deceleration the approach to a stop waypoint is planned for."))


def l1_config_from(params: Mapping[str, float]) -> L1Config:
    """The tuning for these parameter values (missing names read as defaults)."""
    return config_from_values(L1Config, params)


class L1Follower(PeerLegs):
    """ArduPilot's L1 with Rover's arrival and pivot rules behind the vehicle's ``Follower`` interface."""

    def __init__(self, mission: Mission, frame: LocalFrame, config: FollowerConfig,
                 tuning: L1Config | None = None) -> None:
        super().__init__(build_legs(mission, frame, config), config)
        self.tuning = tuning if tuning is not None else L1Config()
        self.xtrack_i_rad = 0.0
        self.pivoting = False
        self.last_l1: L1Result | None = None

    def set_tuning(self, tuning: L1Config) -> None:
        """New ArduPilot parameters: they act on the next cycle."""
        self.tuning = tuning

    def update(self, pose: Pose, now_s: float) -> FollowerOutput:
        dt = self._begin_cycle(pose, now_s)
        self._try_start(pose, now_s)
        reached: int | None = None
        setpoint: Setpoint = STOP
        bearing_deg = self.leg.geometry.bearing_deg
        if self.mode in (Mode.DRIVE, Mode.PIVOT):
            leg = self.leg
            g = leg.geometry
            along, _ = g.project(pose.e_m, pose.n_m)
            wp_dist = math.hypot(g.end_e_m - pose.e_m, g.end_n_m - pose.n_m)
            if wp_dist <= leg.acceptance_radius_m or along >= g.length_m:
                reached = leg.seq
                if leg.must_stop:
                    self._enter(Mode.SETTLE, now_s)
                else:
                    self._next_leg(now_s)
        if self.mode in (Mode.DRIVE, Mode.PIVOT):
            setpoint, bearing_deg = self._steer(pose, now_s, dt)
        elif self.mode in (Mode.SETTLE, Mode.HOLD):
            self.pivoting = False
            self._settle_or_hold(pose, now_s)
        return self._output(setpoint, pose, reached, bearing_deg)

    def _steer(self, pose: Pose, now_s: float, dt: float) -> tuple[Setpoint, float]:
        t, c = self.tuning, self.config
        leg = self.leg
        g = leg.geometry
        to_wp_e, to_wp_n = g.end_e_m - pose.e_m, g.end_n_m - pose.n_m
        wp_bearing_deg = math.degrees(math.atan2(to_wp_e, to_wp_n)) % 360.0
        error_deg = wrap_180_deg(wp_bearing_deg - pose.heading_deg)
        self.pivoting = pivot_active(self.pivoting, error_deg, c.pivot_angle_deg)
        if self.pivoting:
            if self.mode != Mode.PIVOT:
                self._enter(Mode.PIVOT, now_s)
            limit = math.radians(t.pivot_rate_dps)
            rate = max(-limit, min(limit, t.heading_p * math.radians(error_deg)))
            return turn_rate_pivot(rate, t.rate_ff), wp_bearing_deg
        if self.mode != Mode.DRIVE:
            self._enter(Mode.DRIVE, now_s)
        result = l1_lateral_accel((g.start_e_m, g.start_n_m), (g.end_e_m, g.end_n_m), (pose.e_m, pose.n_m),
                                  (pose.ve_mps, pose.vn_mps), pose.heading_deg, t.period_s, t.damping,
                                  self.xtrack_i_rad, t.xtrack_i_gain, dt)
        self.last_l1 = result
        self.xtrack_i_rad = result.xtrack_i_rad
        cruise = self._cruise_mps(leg)
        v_end = 0.0 if leg.must_stop else cruise
        speed = min(cruise, math.sqrt(v_end * v_end + 2.0 * t.decel_max_mps2 * math.hypot(to_wp_e, to_wp_n)))
        rate = result.lat_accel_mps2 / result.speed_mps
        return turn_rate_drive(speed, rate, c.full_speed_mps, t.rate_ff), wp_bearing_deg

    def _next_leg(self, now_s: float) -> None:
        super()._next_leg(now_s)
        self.pivoting = False
