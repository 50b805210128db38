"""Rover physics, calibrated to the paper's rover.

The defaults (``RoverParams()``) are the nominal rover, the one the companion's defaults describe:
34 kg skid-steer rover, 0.30 m wheels on 60 RPM motors (top speed pi*0.30*60/60 = 0.94 m/s),
0.7 m track. Each side is a first-order motor with a 0.3 s lag; below 15 % duty the motors do
not overcome their starting torque and that side stands still; the right side is 4 % weaker.
Each seed's rover differs from it (``sitl.rover_draw``): its own top speed, lag, sides, deadband, a
rolling load (a DC motor's speed goes as duty minus load: ``rolling_load_duty``) and side slip.
Skid steering turns slower than the geometric track says: the wheels slip sideways, which widens
the effective track. ``skid_track_factor`` = 1.5 is the instantaneous-centre-of-rotation expansion
measured on small skid-steer rovers (Mandow et al., 2007, report 1.5-2 on a Pioneer 3-AT).
Rough ground adds a yaw-rate disturbance while the wheels turn: a first-order Gauss-Markov
process of 3 deg/s RMS with a 1 s time constant.

Side slip (off in the nominal rover): the wheels' instantaneous centre of rotation lies
``icr_offset_m + icr_per_speed_s * speed`` ahead of the centre, so the centre moves sideways at
minus that times the yaw rate, outwards in a turn (Kozlowski and Pazderski 2004: v_y = -x_ICR * w);
and a cross slope makes the rover crab downhill: a side-slip ratio (a Gauss-Markov process over the
distance the wheels roll, ``slope_drift_rms``, correlation ``slope_drift_length_m``) times the
wheels' speed. The side slip draws from its own random stream, so the yaw disturbance is the same
with it or without it.

The state is in the mission's local east-north frame. Integration is exact for the motor lag and
the Gauss-Markov process and midpoint for the kinematics, so the 20 Hz step of the lockstep
runner is not a source of error worth speaking of (tests compare it against a 1 kHz step).
"""

from __future__ import annotations

import math
import random
from dataclasses import dataclass


@dataclass(frozen=True, slots=True)
class RoverParams:
    mass_kg: float = 34.0  # documented for reference; the motor lag carries the rover's inertia
    wheel_diameter_m: float = 0.30
    motor_rpm: float = 60.0
    track_m: float = 0.7
    skid_track_factor: float = 1.5
    motor_lag_s: float = 0.3
    deadband_duty: float = 0.15
    right_side_strength: float = 0.96
    left_side_strength: float = 1.0
    rolling_load_duty: float = 0.0
    """The duty the rolling load takes: above the deadband a side's speed is top x (duty - this) / (1 - this)."""
    icr_offset_m: float = 0.0
    icr_per_speed_s: float = 0.0
    slope_drift_rms: float = 0.0
    slope_drift_length_m: float = 15.0
    yaw_disturbance_rms_dps: float = 3.0
    yaw_disturbance_tau_s: float = 1.0
    disturbance_full_at_mps: float = 0.2  # mean wheel speed at which rough ground acts fully

    @property
    def top_speed_mps(self) -> float:
        return math.pi * self.wheel_diameter_m * self.motor_rpm / 60.0


@dataclass(slots=True)
class RoverState:
    e_m: float = 0.0
    n_m: float = 0.0
    heading_deg: float = 0.0
    left_mps: float = 0.0
    right_mps: float = 0.0
    yaw_disturbance_dps: float = 0.0
    lateral_mps: float = 0.0
    """Side slip: the centre's velocity to the right of the heading."""
    slope_slip: float = 0.0
    """The cross slope's side-slip ratio now."""
    push_e_mps: float = 0.0
    """A push from outside (``RoverPhysics.push``): the whole rover moved east at this speed, wheels or not."""
    push_n_mps: float = 0.0

    @property
    def speed_mps(self) -> float:
        return 0.5 * (self.left_mps + self.right_mps)

    def velocity_en_mps(self) -> tuple[float, float]:
        h = math.radians(self.heading_deg)
        v = self.speed_mps
        lat = self.lateral_mps
        return (v * math.sin(h) + lat * math.cos(h) + self.push_e_mps,
                v * math.cos(h) - lat * math.sin(h) + self.push_n_mps)


class RoverPhysics:
    def __init__(self, params: RoverParams | None = None, seed: int = 0,
                 state: RoverState | None = None) -> None:
        self.params = params if params is not None else RoverParams()
        self.state = state if state is not None else RoverState()
        self._rng = random.Random(f"physics-{seed}")
        self._slip_rng = random.Random(f"physics-slip-{seed}")
        self.supply_scale = 1.0
        """The motors' supply voltage over the one their speeds were drawn at (the world's battery)."""
        self._duty_left = 0.0
        self._duty_right = 0.0
        self.distance_m = 0.0
        self._dt_cached = -1.0
        self._lag = self._phi = self._kick_sigma = 0.0
        p = self.params
        # Start the disturbance from its stationary distribution.
        self.state.yaw_disturbance_dps = self._rng.gauss(0.0, p.yaw_disturbance_rms_dps)
        if p.slope_drift_rms > 0.0:
            self.state.slope_slip = self._slip_rng.gauss(0.0, p.slope_drift_rms)

    def set_duty(self, left: float, right: float) -> None:
        self._duty_left = max(-1.0, min(1.0, left))
        self._duty_right = max(-1.0, min(1.0, right))

    def _wheel_target_mps(self, duty: float, strength: float) -> float:
        p = self.params
        if abs(duty) < p.deadband_duty:
            return 0.0
        load = p.rolling_load_duty
        return math.copysign(abs(duty) - load, duty) / (1.0 - load) * p.top_speed_mps * self.supply_scale * strength

    def step(self, dt_s: float) -> RoverState:
        p = self.params
        s = self.state
        if dt_s != self._dt_cached:
            self._dt_cached = dt_s
            self._lag = 1.0 - math.exp(-dt_s / p.motor_lag_s)
            self._phi = math.exp(-dt_s / p.yaw_disturbance_tau_s)
            self._kick_sigma = p.yaw_disturbance_rms_dps * math.sqrt(1.0 - self._phi * self._phi)
        lag = self._lag
        left0, right0 = s.left_mps, s.right_mps
        wheel = self._wheel_target_mps
        s.left_mps += (wheel(self._duty_left, p.left_side_strength) - left0) * lag
        s.right_mps += (wheel(self._duty_right, p.right_side_strength) - right0) * lag
        left = 0.5 * (left0 + s.left_mps)
        right = 0.5 * (right0 + s.right_mps)
        s.yaw_disturbance_dps = s.yaw_disturbance_dps * self._phi + self._kick_sigma * self._rng.gauss(0.0, 1.0)
        rolling_mps = 0.5 * (abs(left) + abs(right))
        ground = min(1.0, rolling_mps / p.disturbance_full_at_mps)
        # Right faster than left turns left, i.e. the heading (clockwise from north) decreases.
        yaw_rate_dps = (-math.degrees((right - left) / (p.track_m * p.skid_track_factor))
                        + ground * s.yaw_disturbance_dps)
        v = 0.5 * (left + right)
        if p.slope_drift_rms > 0.0 and rolling_mps > 0.0:
            # Gauss-Markov over the distance rolled: a cross slope changes along the track, not with time.
            phi = math.exp(-rolling_mps * dt_s / p.slope_drift_length_m)
            s.slope_slip = s.slope_slip * phi + p.slope_drift_rms * math.sqrt(1.0 - phi * phi) * self._slip_rng.gauss(
                0.0, 1.0)
        # Clockwise yaw (a right turn) with the ICR ahead slips the centre left, out of the turn.
        s.lateral_mps = (-(p.icr_offset_m + p.icr_per_speed_s * abs(v)) * math.radians(yaw_rate_dps)
                         + s.slope_slip * rolling_mps)
        lat = s.lateral_mps
        h0 = s.heading_deg
        h_mid = math.radians(h0 + 0.5 * yaw_rate_dps * dt_s)
        sin_h, cos_h = math.sin(h_mid), math.cos(h_mid)
        s.e_m += (v * sin_h + lat * cos_h + s.push_e_mps) * dt_s
        s.n_m += (v * cos_h - lat * sin_h + s.push_n_mps) * dt_s
        s.heading_deg = (h0 + yaw_rate_dps * dt_s) % 360.0
        self.distance_m += math.hypot(v, lat) * dt_s
        return s

    def push(self, ve_mps: float, vn_mps: float) -> None:
        """Someone moves the rover over the ground at (east, north) m/s from now on (0, 0: no longer), its wheels
        rolling or not: a shove, a slide. The velocity is the rover's, so the GPS's Doppler sees it."""
        self.state.push_e_mps, self.state.push_n_mps = ve_mps, vn_mps

    @property
    def at_rest(self) -> bool:
        return abs(self.state.left_mps) < 1e-3 and abs(self.state.right_mps) < 1e-3
