"""The paper's navigation method, exactly as published: the baseline we measure against.

Do not fix this module. Its flaws are the point (docs/paper-baseline.md measures them):

* Position is a moving average of the last ``window`` raw fixes, averaged in degrees. It lags
  the rover by (window-1)/2 fix periods and averages longitudes naively (wrong across the
  antimeridian).
* Eq. 6-7: the signed deviation from the leg is computed on raw degree differences, as the
  distance of a point from a line in the (longitude, latitude) plane, converted to metres with a
  constant 111,320 m per degree. Longitude degrees are not scaled by cos(latitude), so the
  deviation is over-stated on legs that run north-south (by 1/cos(latitude): x1.27 at MDRS,
  x2.9 at 70 degrees) and the line breaks entirely across the antimeridian, where raw longitude
  differences jump by 360 degrees.
* Eq. 11: the corner angle between two legs is the angle between two lines from their slopes,
  theta = atan(|(m2 - m1) / (1 + m1*m2)|), again in raw degrees. It can only give 0-90 degrees, so
  a 150-degree hairpin looks like a gentle 30-degree bend and is not taken as a pivot.
* Eq. 8: PID on the deviation with the derivative taken on the error (kicks at a new leg), run at
  the GPS rate; eq. 9: left/right = base -/+ compensation, each side clamped on its own.
* Distance to the waypoint by haversine (eq. 1-5). The paper's printed eq. 3 drops the square on
  sin(dLong/2); with that typo no waypoint is ever reached (the distance is kilometres off), so
  the published results cannot have come from it: the baseline uses the squared form.
* Arrival: distance below ``arrive_radius_m``; the rover stops (last waypoint) or, at a corner
  eq. 11 calls sharp, stops and pivots on the compass (its raw reading, calibration bias and all)
  toward the next waypoint. No slow-down on approach.

Parameters the paper leaves open are chosen as a careful team would (docs/paper-baseline.md says
how): a window of 10 fixes at 5 Hz (2 s), a 2.0 m arrival radius (with 1.0 m the rover misses the
circle and drives on in 1 run in 12), and PID gains from a grid search for this method's best
cross-track error, all on seeds the benchmark does not use.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass

from companion.mission.items import Mission
from companion.nav.estimator import Pose
from companion.nav.follower import FollowerConfig, FollowerOutput, Mode, build_legs
from companion.nav.geo import LocalFrame, haversine_m, initial_bearing_deg, wrap_180_deg
from companion.nav.mixer import STOP, Drive, MixRule, Pivot, Setpoint

METRES_PER_DEGREE = 111_320.0


def paper_deviation_m(lat1: float, lon1: float, lat2: float, lon2: float, lat: float, lon: float) -> float:
    """Eq. 6-7: signed distance of (lat, lon) from the line through the leg, in raw degrees times a constant.

    Positive to the right of the course, as in the paper.
    """
    dx = lon2 - lon1
    dy = lat2 - lat1
    norm = math.hypot(dx, dy)
    if norm == 0.0:
        return 0.0
    return (dy * (lon - lon1) - dx * (lat - lat1)) / norm * METRES_PER_DEGREE


def paper_corner_angle_deg(lat0: float, lon0: float, lat1: float, lon1: float, lat2: float, lon2: float) -> float:
    """Eq. 11: angle between the lines (p0, p1) and (p1, p2) from their slopes in raw degrees.

    tan(theta) = |(m2 - m1) / (1 + m1*m2)| with m = dlat/dlon; written with the direction
    vectors (cross over dot) so vertical legs (infinite slope) need no special case. The result
    is the acute angle between the lines: never above 90 degrees.
    """
    ax, ay = lon1 - lon0, lat1 - lat0
    bx, by = lon2 - lon1, lat2 - lat1
    cross = ax * by - ay * bx
    dot = ax * bx + ay * by
    return math.degrees(math.atan2(abs(cross), abs(dot)))


@dataclass(frozen=True, slots=True)
class PaperConfig:
    window: int = 10
    arrive_radius_m: float = 2.0
    pivot_angle_deg: float = 60.0
    cruise_speed_mps: float = 0.75
    full_speed_mps: float = 0.94
    kp: float = 0.1
    ki: float = 0.0
    kd: float = 1.0
    output_limit: float = 0.6
    pivot_duty: float = 0.3  # the motors' limits (MOT_THR_MIN/MAX) are the vehicle's mixer's
    pivot_tolerance_deg: float = 5.0
    stop_before_pivot_s: float = 1.0


@dataclass(frozen=True, slots=True)
class _Waypoint:
    seq: int
    lat_deg: float
    lon_deg: float


class PaperFollower:
    """The paper's method behind the vehicle's ``Follower`` interface (NAV_FOLLOWER = 1).

    It steers on its own moving average of the raw fixes and on the raw compass, never on the
    estimator's pose; its tuning is its own (``PaperConfig``) and the vehicle's parameters do not
    change it, nor does DO_CHANGE_SPEED (the paper drove at one duty). Only the motors' limits
    (MOT_THR_MIN/MAX) are the vehicle's: its setpoints go through the vehicle's one mixer.
    """

    def __init__(self, mission: Mission, frame: LocalFrame, config: PaperConfig | None = None) -> None:
        self.config = config if config is not None else PaperConfig()
        self.frame = frame
        c = self.config
        # Mission parsing is shared with the companion (the paper flew plain waypoint lists).
        legs = build_legs(mission, frame, FollowerConfig(pivot_angle_deg=c.pivot_angle_deg))
        self.legs = legs
        self.points = [_Waypoint(0, mission.home.lat_deg, mission.home.lon_deg)] + [
            _Waypoint(leg.seq, leg.lat_deg, leg.lon_deg) for leg in legs
        ]
        self.base_duty = min(1.0, (mission.cruise_speed_mps or c.cruise_speed_mps) / c.full_speed_mps)
        self.leg_index = 0
        self.mode = Mode.WAIT_FOR_POSE
        self._fixes: deque[tuple[float, float]] = deque(maxlen=c.window)
        self._avg: tuple[float, float] | None = None
        self._heading_deg: float | None = None
        self._integral = 0.0
        self._last_error: float | None = None
        self._last_pid_t: float | None = None
        self._comp = 0.0
        self._deviation_m = 0.0
        self._new_fix = False
        self._mode_since_s = 0.0
        self.speed_override_mps: float | None = None  # part of the interface; the paper ignores it

    # ----- inputs -------------------------------------------------------------------------
    def on_fix(self, lat_deg: float | None, lon_deg: float | None, valid: bool, now_s: float) -> None:
        if not valid or lat_deg is None or lon_deg is None:
            return
        self._fixes.append((lat_deg, lon_deg))
        n = len(self._fixes)
        self._avg = (sum(p[0] for p in self._fixes) / n, sum(p[1] for p in self._fixes) / n)
        self._new_fix = True

    def on_heading(self, heading_deg: float, now_s: float) -> None:
        self._heading_deg = heading_deg

    def on_position_reset(self, de_m: float, dn_m: float) -> None:
        """The paper steers on its own average of raw fixes, not the estimator's: nothing to move."""

    def set_config(self, config: FollowerConfig) -> None:
        """The paper's tuning is fixed (``PaperConfig``): the vehicle's parameters do not reach it (the
        motor limits apply in the vehicle's mixer)."""

    # ----- control ------------------------------------------------------------------------
    def update(self, pose: Pose, now_s: float) -> FollowerOutput:
        """``pose`` (the estimator's) is not used: the paper steers on its own average of raw fixes."""
        c = self.config
        reached = None
        setpoint: Setpoint = STOP
        if self.mode == Mode.WAIT_FOR_POSE and self._avg is not None and self._heading_deg is not None:
            self.mode = Mode.DRIVE
        start = self.points[self.leg_index]
        target = self.points[self.leg_index + 1]
        dist = math.inf
        if self._avg is not None:
            lat, lon = self._avg
            dist = haversine_m(lat, lon, target.lat_deg, target.lon_deg)
        if self.mode == Mode.DRIVE:
            lat, lon = self._avg  # type: ignore[misc]
            if dist < c.arrive_radius_m:
                reached = target.seq
                if self.leg_index + 2 >= len(self.points):
                    self.mode = Mode.DONE
                elif self._is_sharp_corner(self.leg_index):
                    self.mode = Mode.SETTLE
                    self._mode_since_s = now_s
                else:
                    self.leg_index += 1
                start, target = self.points[self.leg_index], self.points[self.leg_index + 1]
            if self.mode == Mode.DRIVE:
                if self._new_fix:
                    self._new_fix = False
                    self._deviation_m = paper_deviation_m(start.lat_deg, start.lon_deg, target.lat_deg,
                                                          target.lon_deg, lat, lon)
                    self._comp = self._pid(self._deviation_m, now_s)
                setpoint = Drive(self.base_duty, self._comp, MixRule.CLAMP_EACH)  # eq. 9: each side clamped
        elif self.mode == Mode.SETTLE:
            if now_s - self._mode_since_s >= c.stop_before_pivot_s:
                self.mode = Mode.PIVOT
        elif self.mode == Mode.PIVOT:
            nxt = self.points[self.leg_index + 2]
            lat, lon = self._avg  # type: ignore[misc]
            bearing = initial_bearing_deg(lat, lon, nxt.lat_deg, nxt.lon_deg)
            error = wrap_180_deg(bearing - (self._heading_deg or 0.0))
            if abs(error) <= c.pivot_tolerance_deg:
                self.leg_index += 1
                self.mode = Mode.DRIVE
            else:
                setpoint = Pivot(math.copysign(c.pivot_duty, error))
        bearing_leg = self.legs[self.leg_index].geometry.bearing_deg
        return FollowerOutput(setpoint, self.mode, self.leg_index, self._deviation_m, 0.0, dist, bearing_leg,
                              reached, self.mode == Mode.DONE)

    def control_position_en(self) -> tuple[float, float] | None:
        if self._avg is None:
            return None
        return self.frame.to_en(*self._avg)

    # ----- internals ----------------------------------------------------------------------
    def _is_sharp_corner(self, leg_index: int) -> bool:
        p0, p1, p2 = self.points[leg_index], self.points[leg_index + 1], self.points[leg_index + 2]
        angle = paper_corner_angle_deg(p0.lat_deg, p0.lon_deg, p1.lat_deg, p1.lon_deg, p2.lat_deg, p2.lon_deg)
        return angle > self.config.pivot_angle_deg

    def _pid(self, error: float, now_s: float) -> float:
        c = self.config
        dt = 0.0 if self._last_pid_t is None else now_s - self._last_pid_t
        self._last_pid_t = now_s
        self._integral += error * dt
        derivative = 0.0 if self._last_error is None or dt <= 0.0 else (error - self._last_error) / dt
        self._last_error = error
        u = c.kp * error + c.ki * self._integral + c.kd * derivative
        return max(-c.output_limit, min(c.output_limit, u))
