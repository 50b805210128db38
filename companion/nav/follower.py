"""The follower interface, and ours: which leg is active, cross-track PID, arrival, pivots, slow-down, stop.

Owns the decision of what the motors should do given a pose. ``Follower`` is the one interface the
vehicle drives every follower through (ours here, the paper's in ``companion.nav.paper``; the
vehicle picks one by the NAV_FOLLOWER parameter, see ``companion.nav.followers``). It is sans-IO:
``update(pose, now_s)`` returns a ``FollowerOutput`` with a setpoint (``companion.nav.mixer``:
drive, pivot or stop; the vehicle's one mixer turns it into duty) and what the follower believes
(cross-track and along-track distance, distance to the waypoint, mode), and never touches a clock or
a port. Raw receiver fixes and compass readings also reach the follower (``on_fix``/``on_heading``):
ours steers on the estimator's pose and ignores them, the paper's method averages the raw fixes
itself.

Arrival at a waypoint one drives through: inside its acceptance radius (mission item param2, else
``wp_radius_m``) or past the line through the waypoint perpendicular to the leg. A waypoint the
rover must stop on (the last one, a corner sharper than ``pivot_angle_deg``, or one with a hold
time) is approached on a braking profile and arrived at when the along-track distance left is
what the rover coasts after the motors go neutral (``stop_lead_s`` times the speed).
"""

from __future__ import annotations

import enum
import math
from dataclasses import dataclass, field, replace
from typing import Protocol

from companion.mission.items import (
    MAV_CMD_DO_CHANGE_SPEED,
    MAV_CMD_NAV_RETURN_TO_LAUNCH,
    MAV_CMD_NAV_WAYPOINT,
    Mission,
)
from companion.nav.corner import APEX_FRACTION, ArcPoint, CornerArc, min_radius_m, plan_arc
from companion.nav.estimator import Pose
from companion.nav.geo import LegGeometry, LocalFrame, wrap_180_deg
from companion.nav.mixer import STOP, Drive, MixerLimits, Pivot, Setpoint
from companion.nav.pid import Pid, PidGains, clamp
from companion.param_decl import INT8, INT16, PERCENT, REAL32, Conversion, Param, nested, param, params


@dataclass(frozen=True, slots=True)
class Leg:
    seq: int  # mission seq of the waypoint this leg ends on
    geometry: LegGeometry
    lat_deg: float
    lon_deg: float
    acceptance_radius_m: float
    hold_s: float
    speed_mps: float
    turn_after_deg: float  # heading change onto the next leg (0 for the last)
    pivot_after: bool
    is_last: bool

    @property
    def must_stop(self) -> bool:
        return self.is_last or self.pivot_after or self.hold_s > 0.0


def _pivot_angle_deg(angle_deg: float) -> float:
    """WP_PIVOT_ANGLE 0 turns pivots off, as in ArduPilot: a turn is never sharper than 180 degrees."""
    return angle_deg if angle_deg > 0.0 else 180.0


def _pivot_angle_param(angle_deg: float) -> float:
    return float(round(angle_deg)) if angle_deg < 180.0 else 0.0


_PIVOT_ANGLE = Conversion(_pivot_angle_deg, _pivot_angle_param)


class CornerShape(enum.IntEnum):
    """CORNER_TYPE values: how a corner gentler than WP_PIVOT_ANGLE is driven."""

    STEP = 0  # turn onto the next line at the tangent point of an arc flown at CORNER_RATE (the line steps)
    ARC = 1  # follow a planned arc tangent to both legs (companion.nav.corner)


_CORNER_SHAPE = Conversion(lambda value: CornerShape(int(value)), float)
#: Duty kept free on each side of an arc's planned wheel duties for the cross-track PID's corrections.
ARC_MARGIN_DUTY = 0.1
GRAVITY_MPS2 = 9.80665
#: Pulling away from a standstill, the estimate's speed has caught up with the rover's once it reaches this
#: fraction of the speed the duty brings the rover to, or at the latest after DRIVE_OFF_MAX_S.
DRIVE_OFF_CAUGHT_UP = 0.8
DRIVE_OFF_MAX_S = 3.0


def _cruise_speed_mps(cruise_speed_mps: float, wp_speed_mps: float) -> float:
    """WP_SPEED, when not 0, replaces CRUISE_SPEED (ArduPilot's WP_SPEED)."""
    return wp_speed_mps if wp_speed_mps > 0.0 else cruise_speed_mps


_XTRK_GAINS = nested(
    kp=param("XTRK_P", REAL32, 0.0, 5.0, "duty/m", "xtrack",
             "Cross-track PID proportional gain: left/right duty difference per metre off the line."),
    ki=param("XTRK_I", REAL32, 0.0, 2.0, "duty/(m.s)", "xtrack",
             "Cross-track PID integral gain (trims out a steady pull, e.g. one weaker side)."),
    kd=param("XTRK_D", REAL32, 0.0, 10.0, "duty.s/m", "xtrack",
             "Cross-track PID derivative gain, on the cross-track rate from speed and heading (its slow part "
             "from the estimate's velocity: XTRK_RATE_TAU)."),
    integral_limit=param("XTRK_IMAX", REAL32, 0.0, 1.0, "duty", "xtrack",
                         "Bound on the integral term (anti-windup)."),
    integral_band=param("XTRK_I_BAND", REAL32, 0.0, 100.0, "m", "xtrack",
                        "The integral only accumulates while the rover is closer to the line than this."),
    output_limit=param("XTRK_OUT_MAX", REAL32, 0.0, 1.0, "duty", "xtrack",
                       "Bound on the PID output (the steering compensation)."),
)
_MOTOR_LIMITS = nested(
    min_duty=param("MOT_THR_MIN", INT8, 0, 20, "%", "motor",
                   "Smallest duty the autopilot applies while driving: what overcomes the motors' starting torque.",
                   convert=PERCENT),
    max_duty=param("MOT_THR_MAX", INT8, 30, 100, "%", "motor", "Largest duty the autopilot applies.",
                   convert=PERCENT),
)


@dataclass(frozen=True, slots=True)
class FollowerConfig:
    """Our follower's tuning. Each field a parameter feeds declares it here (``companion.param_decl``):
    ``companion.params`` builds the table, the docs and the mapping from these declarations."""

    cruise_speed_mps: float = field(default=0.75, metadata=params(
        Param("CRUISE_SPEED", REAL32, 0.1, 10.0, "m/s", "mission",
              "Target speed in AUTO, RTL and GUIDED when WP_SPEED is 0 and the mission sets none "
              "(a mission's cruise speed or DO_CHANGE_SPEED takes precedence)."),
        Param("WP_SPEED", REAL32, 0.0, 10.0, "m/s", "mission", "Waypoint speed default; 0 means use CRUISE_SPEED."),
        to_field=_cruise_speed_mps, to_params=lambda speed_mps: (float(speed_mps), 0.0)))
    # speed at 100 % duty on flat ground (the rover's calibration)
    full_speed_mps: float = field(default=0.94, metadata=param(
        "MOT_FULL_SPEED", REAL32, 0.1, 20.0, "m/s", "motor",
        "Speed at 100 % duty on flat ground (the rover's calibration): converts target speeds to duty."))
    wp_radius_m: float = field(default=2.0, metadata=param(
        "WP_RADIUS", REAL32, 0.0, 100.0, "m", "mission",
        "Acceptance radius of a waypoint a mission item gives none for (item param2 = 0). Passing the "
        "line through the waypoint perpendicular to the leg also counts as arriving."))
    start_pos_sigma_m: float = 0.35  # wait for the estimate to settle this far before driving off...
    # ...but no longer than this with a valid pose: with a large EST_DRIFT_PSD the estimate settles
    # above start_pos_sigma_m, and the rover stood armed in AUTO for ever, saying nothing.
    start_wait_max_s: float = 5.0
    pivot_angle_deg: float = field(default=60.0, metadata=param(
        "WP_PIVOT_ANGLE", INT16, 0, 360, "deg", "mission",
        "At a corner sharper than this the rover stops on the waypoint and turns on the spot; "
        "0 disables pivot turns (every corner is driven through).", convert=_PIVOT_ANGLE))
    xtrack_gains: PidGains = field(
        default_factory=lambda: PidGains(kp=2.5, ki=0.03, kd=3.0, integral_limit=0.1, output_limit=0.6,
                                         integral_band=1.0),
        metadata=_XTRK_GAINS,
    )
    # turn rate a drive-through corner is planned for
    corner_turn_rate_dps: float = field(default=25.0, metadata=param(
        "CORNER_RATE", REAL32, 1.0, 180.0, "deg/s", "mission",
        "Turn rate a drive-through corner is planned for: sets how early the turn onto the next leg "
        "starts (the tangent length of that arc)."))
    corner_shape: CornerShape = field(default=CornerShape.ARC, metadata=param(
        "CORNER_TYPE", INT8, 0, 1, "", "mission",
        "How a corner gentler than WP_PIVOT_ANGLE is driven: 0 a step from one line to the next (the turn "
        "starts at the tangent point of an arc flown at CORNER_RATE); 1 a planned arc tangent to both legs, "
        "the tightest the rover drives at the leg's speed and passing within 0.8 x the acceptance radius of the "
        "waypoint, followed by the cross-track PID (a corner too sharp for such an arc is driven as a step).",
        values="0:Step,1:Arc", convert=_CORNER_SHAPE))
    corner_turn_ff: float = field(default=0.56, metadata=param(
        "CORNER_FF", REAL32, 0.0, 5.0, "duty.s/rad", "mission",
        "Steering fed forward on a planned arc: left/right duty difference per rad/s of planned turn rate "
        "(the rover's calibration: effective track / (2 x MOT_FULL_SPEED); 0.56 for 0.7 m wheels apart "
        "skidding as if 1.05 m)."))
    corner_cut_m: float = field(default=0.3, metadata=param(
        "CORNER_CUT", REAL32, 0.0, 100.0, "m", "mission",
        "Most a planned arc may pass inside a corner's waypoint (its middle's closest approach): where the "
        "tightest arc at the leg's speed would cut more, the arc is this tight and driven as slowly as it "
        "needs (never tighter than the rover's smallest arc). 0: only the rover's limits and 0.8 x the "
        "acceptance radius bound it. The default is the tightest tried whose missions take as long as with "
        "step corners, within 0.2 s (docs/benchmarks.md)."))
    turn_max_g: float = field(default=0.6, metadata=param(
        "ATC_TURN_MAX_G", REAL32, 0.1, 10.0, "gravities", "mission",
        "Largest sideways acceleration a planned arc is driven at (ArduPilot's name and default): caps the "
        "speed on the arc at sqrt(g x this x radius)."))
    max_approach_angle_deg: float = field(default=40.0, metadata=param(
        "XTRK_APPR_ANG", REAL32, 1.0, 90.0, "deg", "xtrack",
        "Far from the line, the rover approaches it at no more than this angle."))
    # the cross-track term never asks for a steeper approach to the line
    max_gain_schedule: float = field(default=3.0, metadata=param(
        "XTRK_SCHED_MAX", REAL32, 1.0, 10.0, "", "xtrack",
        "Largest factor the cross-track gains are scaled up by when the rover is slower than "
        "CRUISE_SPEED (for example braking for a stop)."))
    xtrack_rate_tau_s: float = field(default=3.0, metadata=param(
        "XTRK_RATE_TAU", REAL32, 0.0, 60.0, "s", "xtrack",
        "Time constant over which the cross-track rate (the PID's derivative) follows the estimate's velocity "
        "rather than speed x sin(heading error): faster changes come from the heading, slower ones (a compass "
        "bias, side slip) from the velocity. 0: the heading alone."))
    limits: MixerLimits = field(default_factory=MixerLimits, metadata=_MOTOR_LIMITS)
    brake_decel_mps2: float = field(default=0.25, metadata=param(
        "BRAKE_DECEL", REAL32, 0.01, 5.0, "m/s/s", "motor",
        "Deceleration the speed profile plans for when slowing for a stop or a corner."))
    # how long the rover keeps rolling after neutral (motor lag)
    stop_lead_s: float = field(default=0.3, metadata=param(
        "STOP_LEAD", REAL32, 0.0, 5.0, "s", "motor",
        "How long the rover keeps rolling after the motors go neutral; a stop waypoint is declared "
        "reached this long before the rover gets there."))
    settle_speed_mps: float = field(default=0.05, metadata=param(
        "SETTLE_SPEED", REAL32, 0.0, 1.0, "m/s", "motor",
        "Below this speed (and turning slower than 5 deg/s) a stopped rover counts as standing still."))
    settle_timeout_s: float = field(default=2.0, metadata=param(
        "SETTLE_TIMEOUT", REAL32, 0.0, 30.0, "s", "motor",
        "Longest wait for the rover to stand still on a stop waypoint before it carries on."))
    pivot_gain_per_deg: float = field(default=0.012, metadata=param(
        "PIVOT_P", REAL32, 0.0, 0.2, "duty/deg", "pivot", "Pivot turn duty per degree of heading error."))
    pivot_max_duty: float = field(default=0.5, metadata=param(
        "PIVOT_DUTY_MAX", REAL32, 0.0, 1.0, "duty", "pivot", "Largest duty of a pivot turn."))
    pivot_min_duty: float = field(default=0.22, metadata=param(
        "PIVOT_DUTY_MIN", REAL32, 0.0, 1.0, "duty", "pivot",
        "Smallest duty of a pivot turn (turning on the spot needs more than driving)."))
    pivot_done_deg: float = field(default=3.0, metadata=param(
        "PIVOT_DONE_ANG", REAL32, 0.1, 45.0, "deg", "pivot",
        "A pivot turn ends when the heading is this close to the next leg's bearing."))
    pivot_lead_s: float = field(default=0.3, metadata=param(
        "PIVOT_LEAD", REAL32, 0.0, 5.0, "s", "pivot",
        "A pivot turn ends early by what the rover still turns in this time (its turn-rate lag)."))


#: The config fields ``build_legs`` bakes into the legs: a change to one rebuilds the legs.
LEG_CONFIG_FIELDS = ("cruise_speed_mps", "wp_radius_m", "pivot_angle_deg")


class Mode(enum.Enum):
    WAIT_FOR_POSE = "wait"
    DRIVE = "drive"
    SETTLE = "settle"  # stopped on a waypoint, waiting for the rover to stand still
    HOLD = "hold"
    PIVOT = "pivot"
    DONE = "done"


@dataclass(frozen=True, slots=True)
class FollowerOutput:
    setpoint: Setpoint  # what the motors should do; the vehicle's mixer makes the duty (companion.nav.mixer)
    mode: Mode
    leg_index: int
    xtrack_m: float
    along_m: float
    wp_dist_m: float
    target_bearing_deg: float
    reached_seq: int | None  # set on the cycle a waypoint is reached
    finished: bool


class Follower(Protocol):
    """What the vehicle asks of a follower (ours, the paper's, and any peer's)."""

    legs: list[Leg]
    speed_override_mps: float | None

    def on_fix(self, lat_deg: float | None, lon_deg: float | None, valid: bool, now_s: float) -> None:
        """A raw receiver fix, as it arrived."""

    def on_heading(self, heading_deg: float, now_s: float) -> None:
        """A raw compass reading (true heading), as it arrived."""

    def on_position_reset(self, de_m: float, dn_m: float) -> None:
        """The estimate moved by (de, dn) m without the rover moving (``PoseEstimator.take_position_reset``):
        a leg that starts where the rover believed it was moves with it."""

    def update(self, pose: Pose, now_s: float) -> FollowerOutput:
        """The setpoint for this control cycle, from the estimator's pose."""

    def set_config(self, config: FollowerConfig) -> None:
        """New tuning (parameters changed): gains act on the next cycle, legs are not rebuilt."""

    def control_position_en(self) -> tuple[float, float] | None:
        """Where the follower believed the rover was on its last update (local frame), if anywhere."""


def moved_start(leg: Leg, de_m: float, dn_m: float) -> Leg:
    """``leg`` with its start moved by (de, dn) m (a first leg begun at the believed position)."""
    g = leg.geometry
    return replace(leg, geometry=LegGeometry(g.start_e_m + de_m, g.start_n_m + dn_m, g.end_e_m, g.end_n_m))


def build_legs(mission: Mission, frame: LocalFrame, config: FollowerConfig) -> list[Leg]:
    """Turn a mission into straight legs in ``frame``, starting from home."""
    points: list[tuple[int, float, float, float, float, float]] = []  # seq, lat, lon, radius, hold, speed
    speed = mission.cruise_speed_mps if mission.cruise_speed_mps else config.cruise_speed_mps
    home = mission.home
    for item in mission.items:
        if item.command == MAV_CMD_DO_CHANGE_SPEED:
            if item.param2 > 0.0:
                speed = item.param2
        elif item.command == MAV_CMD_NAV_WAYPOINT:
            radius = item.param2 if item.param2 > 0.0 else config.wp_radius_m
            points.append((item.seq, item.lat_deg, item.lon_deg, radius, max(0.0, item.param1), speed))
        elif item.command == MAV_CMD_NAV_RETURN_TO_LAUNCH:
            points.append((item.seq, home.lat_deg, home.lon_deg, config.wp_radius_m, 0.0, speed))
            break  # nothing after RTL is flown
    legs: list[Leg] = []
    prev_e, prev_n = frame.to_en(home.lat_deg, home.lon_deg)
    geoms: list[LegGeometry] = []
    for _seq, lat, lon, *_ in points:
        e, n = frame.to_en(lat, lon)
        geoms.append(LegGeometry(prev_e, prev_n, e, n))
        prev_e, prev_n = e, n
    for i, (seq, lat, lon, radius, hold, spd) in enumerate(points):
        is_last = i == len(points) - 1
        turn = 0.0 if is_last else abs(wrap_180_deg(geoms[i + 1].bearing_deg - geoms[i].bearing_deg))
        legs.append(Leg(seq, geoms[i], lat, lon, radius, hold, spd, turn,
                        (not is_last) and turn > config.pivot_angle_deg, is_last))
    return legs


class TurnRate:
    """The rover's turn rate (deg/s, clockwise positive): the heading differenced and low-passed over 0.25 s, or
    the gyro's when the pose has one (``Pose.yaw_rate_dps``)."""

    def __init__(self) -> None:
        self.dps = 0.0
        self._last_heading_deg: float | None = None

    def update(self, heading_deg: float, dt: float, gyro_dps: float | None = None) -> float:
        if self._last_heading_deg is not None and dt > 0.0:
            rate = wrap_180_deg(heading_deg - self._last_heading_deg) / dt
            self.dps += min(1.0, dt / 0.25) * (rate - self.dps)
        self._last_heading_deg = heading_deg
        if gyro_dps is not None:
            self.dps = gyro_dps
        return self.dps


def pivot_turn(error_deg: float, turn_rate_dps: float, config: FollowerConfig) -> Pivot | None:
    """A turn on the spot toward a heading ``error_deg`` away (positive: to the right), or None when it is done:
    within PIVOT_DONE_ANG, or turning toward the target by less than the rover still coasts in PIVOT_LEAD."""
    c = config
    coast_deg = turn_rate_dps * c.pivot_lead_s
    if abs(error_deg) <= c.pivot_done_deg or (error_deg * turn_rate_dps > 0 and abs(error_deg) <= abs(coast_deg)):
        return None
    duty = clamp(c.pivot_gain_per_deg * abs(error_deg), c.pivot_min_duty, c.pivot_max_duty)
    return Pivot(math.copysign(duty, error_deg))


class LegFollower:
    def __init__(self, legs: list[Leg], config: FollowerConfig | None = None) -> None:
        if not legs:
            raise ValueError("a mission needs at least one waypoint to follow")
        self.legs = legs
        self.config = config if config is not None else FollowerConfig()
        self.pid = Pid(self.config.xtrack_gains)
        self.leg_index = 0
        self.mode = Mode.WAIT_FOR_POSE
        self.speed_override_mps: float | None = None  # DO_CHANGE_SPEED sent as a command
        self._last_t_s: float | None = None
        self._mode_since_s = 0.0
        self._turn_rate = TurnRate()
        self._last_pose_en: tuple[float, float] | None = None
        self._wait_since_s: float | None = None  # first valid pose while waiting to start
        self._arc: CornerArc | None = None  # the corner arc being driven (CORNER_TYPE 1)
        self._arc_passed_apex = False
        self._arc_cache: dict[tuple[LegGeometry, LegGeometry, float], CornerArc | None] = {}
        self._rate_correction_mps = 0.0  # low-passed (velocity's cross-track rate - heading's)
        self._drive_off_left_s = 0.0  # pulling away from a standstill this long more at most (its speed estimate lags)
        self._speed_model_mps = 0.0  # the speed the duty is bringing the rover to, while driving off

    @property
    def leg(self) -> Leg:
        return self.legs[self.leg_index]

    def on_fix(self, lat_deg: float | None, lon_deg: float | None, valid: bool, now_s: float) -> None:
        """Ours steers on the estimator's pose, which has already taken this fix."""

    def on_heading(self, heading_deg: float, now_s: float) -> None:
        """Ours steers on the estimator's heading."""

    def set_config(self, config: FollowerConfig) -> None:
        self.config = config
        self.pid.gains = config.xtrack_gains
        self._arc_cache.clear()

    def arc_after(self, index: int) -> CornerArc | None:
        """The arc planned at the corner leg ``index`` ends on (None: a stop, a step or the last leg)."""
        c = self.config
        if c.corner_shape != CornerShape.ARC or not 0 <= index < len(self.legs) - 1 or self.legs[index].must_stop:
            return None
        leg, nxt = self.legs[index], self.legs[index + 1]
        speed_mps = self.speed_override_mps or leg.speed_mps
        key = (leg.geometry, nxt.geometry, speed_mps)
        if key not in self._arc_cache:
            r_min = min_radius_m(c.full_speed_mps, c.limits.min_duty, c.corner_turn_rate_dps, c.corner_turn_ff,
                                 ARC_MARGIN_DUTY)
            self._arc_cache[key] = plan_arc(leg.geometry, nxt.geometry, APEX_FRACTION * leg.acceptance_radius_m,
                                            r_min, self.radius_at_speed_m(speed_mps), c.corner_cut_m)
        return self._arc_cache[key]

    def planned_arcs(self) -> list[CornerArc | None]:
        """The arc after each leg (None where the corner is not an arc), for plots and scoring."""
        return [self.arc_after(i) for i in range(len(self.legs))]

    def arc_speed_mps(self, arc: CornerArc, speed_mps: float) -> float:
        """The speed an arc is driven at: the leg's, or less where the turn rate (CORNER_RATE), the
        sideways acceleration (ATC_TURN_MAX_G) or the outer side's duty (MOT_THR_MAX, less the PID's
        margin) bounds it."""
        c = self.config
        r = arc.radius_m
        outer = (c.limits.max_duty - ARC_MARGIN_DUTY) / (1.0 / c.full_speed_mps + c.corner_turn_ff / r)
        return min(speed_mps, math.radians(c.corner_turn_rate_dps) * r,
                   math.sqrt(GRAVITY_MPS2 * c.turn_max_g * r), outer)

    def radius_at_speed_m(self, speed_mps: float) -> float:
        """The smallest arc radius ``arc_speed_mps`` allows ``speed_mps`` on (each of its bounds grows with
        the radius); infinite when the outer side's duty cannot reach that speed on any arc."""
        c = self.config
        if speed_mps <= 0.0:
            return 0.0  # standing, any arc will do: the rover's smallest
        outer_slack = (c.limits.max_duty - ARC_MARGIN_DUTY) / speed_mps - 1.0 / c.full_speed_mps
        if outer_slack <= 0.0:
            return math.inf
        return max(speed_mps / math.radians(c.corner_turn_rate_dps),
                   speed_mps * speed_mps / (GRAVITY_MPS2 * c.turn_max_g), c.corner_turn_ff / outer_slack)

    def control_position_en(self) -> tuple[float, float] | None:
        return self._last_pose_en

    def update(self, pose: Pose, now_s: float) -> FollowerOutput:
        c = self.config
        if pose.valid:
            self._last_pose_en = (pose.e_m, pose.n_m)
        dt = 0.0 if self._last_t_s is None else max(0.0, now_s - self._last_t_s)
        self._last_t_s = now_s
        turn_rate_dps = self._turn_rate.update(pose.heading_deg, dt, pose.yaw_rate_dps)
        leg = self.leg
        along, cross = leg.geometry.project(pose.e_m, pose.n_m)
        remaining = leg.geometry.length_m - along
        wp_dist = math.hypot(leg.geometry.end_e_m - pose.e_m, leg.geometry.end_n_m - pose.n_m)
        reached: int | None = None
        setpoint: Setpoint = STOP

        if self.mode == Mode.WAIT_FOR_POSE and pose.valid and self._wait_since_s is None:
            self._wait_since_s = now_s
        if self.mode == Mode.WAIT_FOR_POSE and pose.valid and (
                pose.pos_sigma_m <= c.start_pos_sigma_m or now_s - self._wait_since_s >= c.start_wait_max_s):
            self._start_from(pose)
            self._enter(Mode.DRIVE, now_s)
            self._drive_off(pose)
            leg = self.leg
            along, cross = leg.geometry.project(pose.e_m, pose.n_m)
            remaining = leg.geometry.length_m - along
        if self.mode == Mode.DRIVE:
            if self._arc is None:
                speed = pose.speed_mps
                arc = self.arc_after(self.leg_index)
                if arc is not None and remaining <= arc.tangent_m:
                    self._arc, self._arc_passed_apex = arc, False  # on the corner's arc from here
                else:
                    if arc is not None:
                        # The arc takes the corner: its middle is the arrival, never the acceptance radius
                        # (an arc tighter than the radius starts inside it).
                        arrived = False
                    elif leg.must_stop:
                        arrived = remaining <= speed * c.stop_lead_s
                    else:
                        arrived = (wp_dist <= leg.acceptance_radius_m
                                   and remaining <= self._turn_anticipation_m(leg, speed)) or remaining <= 0.0
                    if arrived:
                        reached = leg.seq
                        if leg.must_stop:
                            self._enter(Mode.SETTLE, now_s)
                        else:
                            self._next_leg()
                            leg = self.leg
                            along, cross = leg.geometry.project(pose.e_m, pose.n_m)
                            remaining = leg.geometry.length_m - along
                    if self.mode == Mode.DRIVE:
                        setpoint = self._drive(leg, cross, remaining, pose, dt)
            if self._arc is not None:
                arc = self._arc
                on_arc = arc.project(pose.e_m, pose.n_m)
                if not self._arc_passed_apex and on_arc.s_m >= arc.length_m / 2.0:
                    # The waypoint is reached where the arc passes closest to it, its middle.
                    self._arc_passed_apex = True
                    reached = leg.seq
                    self._next_leg()
                    leg = self.leg
                along, cross = leg.geometry.project(pose.e_m, pose.n_m)
                remaining = leg.geometry.length_m - along
                if self._arc_passed_apex and (on_arc.s_m >= arc.length_m or along >= arc.tangent_m):
                    self._arc = None  # off the arc: the next leg's line from here
                    setpoint = self._drive(leg, cross, remaining, pose, dt)
                else:
                    cross = on_arc.cross_m
                    setpoint = self._drive(leg, cross, remaining, pose, dt, on_arc)
        elif self.mode == Mode.SETTLE:
            still = pose.speed_mps < c.settle_speed_mps and abs(turn_rate_dps) < 5.0
            if still or now_s - self._mode_since_s > c.settle_timeout_s:
                if leg.is_last:
                    self._enter(Mode.DONE, now_s)
                elif leg.hold_s > 0.0:
                    self._enter(Mode.HOLD, now_s)
                else:
                    self._enter(Mode.PIVOT, now_s)
        elif self.mode == Mode.HOLD:
            if now_s - self._mode_since_s >= leg.hold_s:
                self._enter(Mode.PIVOT if leg.pivot_after else Mode.DRIVE, now_s)
                if not leg.pivot_after:
                    self._next_leg()
                    self._drive_off(pose)
        elif self.mode == Mode.PIVOT:
            nxt = self.legs[self.leg_index + 1]
            target = nxt.geometry.bearing_deg - self._intercept_deg(nxt, pose)
            error = wrap_180_deg(target - pose.heading_deg)
            turn = pivot_turn(error, turn_rate_dps, c)
            if turn is None:
                self._next_leg()
                self._enter(Mode.DRIVE, now_s)
                self._drive_off(pose)
            else:
                setpoint = turn

        leg = self.leg
        return FollowerOutput(setpoint, self.mode, self.leg_index, cross, along, wp_dist,
                              leg.geometry.bearing_deg, reached, self.mode == Mode.DONE)

    # ----- internals ----------------------------------------------------------------------
    def _drive(self, leg: Leg, cross_m: float, remaining_m: float, pose: Pose, dt: float,
               on_arc: ArcPoint | None = None) -> Drive:
        """Speed and steering on ``leg``'s line, or on the corner arc being driven (``on_arc``: the
        rover's position against it; ``cross_m`` is then the arc's cross-track)."""
        c = self.config
        cruise = self.speed_override_mps or leg.speed_mps
        v_min = c.limits.min_duty * c.full_speed_mps
        arc_ahead = self.arc_after(self.leg_index)
        if on_arc is not None and not self._arc_passed_apex:
            braking = math.inf  # the first half of the arc into leg's waypoint: the arc's own speed
        else:
            if arc_ahead is not None:  # brake to the next arc's speed at its entry
                v_end, to_end_m = self.arc_speed_mps(arc_ahead, cruise), remaining_m - arc_ahead.tangent_m
            else:
                # Brake to a stop on stop waypoints, and to a corner speed before a drive-through corner.
                v_end = v_min if leg.must_stop else max(v_min, cruise * math.cos(math.radians(leg.turn_after_deg)))
                to_end_m = remaining_m
            braking = math.sqrt(v_end * v_end + 2.0 * c.brake_decel_mps2 * max(0.0, to_end_m))
        speed_target = min(cruise, braking)
        if on_arc is not None and self._arc is not None:
            speed_target = min(speed_target, self.arc_speed_mps(self._arc, cruise))
        base_duty = clamp(speed_target / c.full_speed_mps, c.limits.min_duty, c.limits.max_duty)
        speed = max(pose.speed_mps, 0.2)
        if self._drive_off_left_s > 0.0:
            # Pulling away from a standstill the estimate's speed lags the rover's (the receiver's latency, the
            # filter): until it has caught up, the loop takes the speed the duty is bringing the rover to (the
            # motors' lag, STOP_LEAD), or it schedules its gains for a rover slower than it is and swings about
            # the line.
            self._speed_model_mps += min(1.0, dt / max(c.stop_lead_s, 1e-3)) * (
                base_duty * c.full_speed_mps - self._speed_model_mps)
            self._drive_off_left_s -= dt
            if pose.speed_mps >= DRIVE_OFF_CAUGHT_UP * self._speed_model_mps:
                self._drive_off_left_s = 0.0
            else:
                speed = max(speed, self._speed_model_mps)
        reference_deg = on_arc.tangent_bearing_deg if on_arc is not None else leg.geometry.bearing_deg
        heading_error = math.radians(wrap_180_deg(pose.heading_deg - reference_deg))
        xtrack_rate = speed * math.sin(heading_error)
        if c.xtrack_rate_tau_s > 0.0:
            ref = math.radians(reference_deg)
            velocity_rate = pose.ve_mps * math.cos(ref) - pose.vn_mps * math.sin(ref)
            error = velocity_rate - pose.speed_mps * math.sin(heading_error)
            self._rate_correction_mps += min(1.0, dt / c.xtrack_rate_tau_s) * (error - self._rate_correction_mps)
            xtrack_rate += self._rate_correction_mps
        # Bound the cross-track term so that far from the line the rover approaches it at
        # no more than max_approach_angle_deg instead of turning square to it.
        g = self.pid.gains
        cross_limit = g.kd * speed * math.sin(math.radians(c.max_approach_angle_deg)) / max(g.kp, 1e-9)
        cross_for_p = clamp(cross_m, -cross_limit, cross_limit)
        comp = self.pid.update(cross_for_p, dt, error_rate=xtrack_rate)
        # The cross-track loop gain falls with speed (the line is approached at v*sin(heading error)):
        # schedule the gains so the loop behaves the same when the rover slows for a stop.
        comp *= clamp(c.cruise_speed_mps / speed, 1.0, c.max_gain_schedule)
        # On an arc, feed the planned turn forward (positive compensation turns left), looking ahead
        # by the motor lag so the turn has built up at the arc's ends.
        curvature = self._curvature_ahead(on_arc, remaining_m, pose.speed_mps * c.stop_lead_s)
        comp -= c.corner_turn_ff * pose.speed_mps * curvature
        return Drive(base_duty, comp)

    def _curvature_ahead(self, on_arc: ArcPoint | None, remaining_m: float, lead_m: float) -> float:
        """The planned path's curvature ``lead_m`` ahead: the arc's while on it or about to enter it."""
        if on_arc is not None and self._arc is not None:
            return self._arc.curvature_per_m if on_arc.s_m + lead_m < self._arc.length_m else 0.0
        arc = self.arc_after(self.leg_index)
        if arc is not None and remaining_m - arc.tangent_m <= lead_m:
            return arc.curvature_per_m
        return 0.0

    def on_position_reset(self, de_m: float, dn_m: float) -> None:
        if self.mode != Mode.WAIT_FOR_POSE and self.leg_index == 0:
            self.legs[0] = moved_start(self.legs[0], de_m, dn_m)

    def _intercept_deg(self, leg: Leg, pose: Pose) -> float:
        """The angle toward ``leg``'s line a pivot ends at, from where the rover stands beside it: the
        approach the cross-track loop settles to at cruise (its lookahead XTRK_D x CRUISE_SPEED / XTRK_P), so
        the rover drives off onto the line instead of along it, beside it (positive: turned left)."""
        g = self.pid.gains
        _, cross_m = leg.geometry.project(pose.e_m, pose.n_m)
        lookahead_m = g.kd * self.config.cruise_speed_mps / max(g.kp, 1e-9)
        return clamp(math.degrees(math.atan2(cross_m, lookahead_m)), -self.config.max_approach_angle_deg,
                     self.config.max_approach_angle_deg)

    def _drive_off(self, pose: Pose) -> None:
        """Driving again from a standstill (the start, a pivot's end, a hold's): the speed the loop assumes
        while the estimate's catches up starts from the estimate's."""
        self._drive_off_left_s = DRIVE_OFF_MAX_S
        self._speed_model_mps = pose.speed_mps

    def _start_from(self, pose: Pose) -> None:
        """The first leg starts where the rover believes it is (as ArduPilot starts a mission from the
        current location), not at the planned home: they differ by the GPS bias, and driving from
        one to the other would be a sideways dash of a few metres toward a line only the GPS sees."""
        first = self.legs[0]
        g = first.geometry
        self.legs[0] = replace(first, geometry=LegGeometry(pose.e_m, pose.n_m, g.end_e_m, g.end_n_m))

    def _turn_anticipation_m(self, leg: Leg, speed_mps: float) -> float:
        """How far before a drive-through corner to start the turn: the tangent length of an arc
        flown at ``corner_turn_rate_dps``, plus the distance covered during the motor lag."""
        c = self.config
        radius_m = speed_mps / math.radians(c.corner_turn_rate_dps)
        return radius_m * math.tan(math.radians(leg.turn_after_deg) / 2.0) + speed_mps * c.stop_lead_s

    def _next_leg(self) -> None:
        if self.leg_index + 1 < len(self.legs):
            self.leg_index += 1
        # A new leg steps the cross-track error: forget the derivative memory, keep the integral
        # (it carries the rover's own asymmetry, e.g. one weaker side).
        self.pid.reset_derivative()

    def _enter(self, mode: Mode, now_s: float) -> None:
        self.mode = mode
        self._mode_since_s = now_s
