"""Rover physics, calibrated to the paper's rover.

34 kg skid-steer rover, 0.30 m wheels on 60 RPM motors (top speed pi*0.30*60/60 = 0.94 m/s),
0.7 m track. Each side is a first-order motor with a 0.3 s lag; below 15 % duty the motors do
not overcome their starting torque and that side stands still; the right side is 4 % weaker.
Skid steering turns slower than the geometric track says: the wheels slip sideways, which widens
the effective track. ``skid_track_factor`` = 1.5 is the instantaneous-centre-of-rotation expansion
measured on small skid-steer rovers (Mandow et al., 2007, report 1.5-2 on a Pioneer 3-AT).
Rough ground adds a yaw-rate disturbance while the wheels turn: a first-order Gauss-Markov
process of 3 deg/s RMS with a 1 s time constant.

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

    @property
    def speed_mps(self) -> float:
        return 0.5 * (self.left_mps + self.right_mps)

    def velocity_en_mps(self) -> tuple[float, float]:
        h = math.radians(self.heading_deg)
        v = self.speed_mps
        return v * math.sin(h), v * math.cos(h)


class RoverPhysics:
    def __init__(self, params: RoverParams | None = None, seed: int = 0,
                 state: RoverState | None = None) -> None:
        self.params = params if params is not None else RoverParams()
        self.state = state if state is not None else RoverState()
        self._rng = random.Random(f"physics-{seed}")
        self._duty_left = 0.0
        self._duty_right = 0.0
        self.distance_m = 0.0
        self._dt_cached = -1.0
        self._lag = self._phi = self._kick_sigma = 0.0
        p = self.params
        # Start the disturbance from its stationary distribution.
        self.state.yaw_disturbance_dps = self._rng.gauss(0.0, p.yaw_disturbance_rms_dps)

    def set_duty(self, left: float, right: float) -> None:
        self._duty_left = max(-1.0, min(1.0, left))
        self._duty_right = max(-1.0, min(1.0, right))

    def _wheel_target_mps(self, duty: float, strength: float) -> float:
        if abs(duty) < self.params.deadband_duty:
            return 0.0
        return duty * self.params.top_speed_mps * strength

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
        # _wheel_target_mps inline (one step per 50 ms of every lockstep run); the same arithmetic
        deadband, top = p.deadband_duty, p.top_speed_mps
        duty = self._duty_left
        target = 0.0 if abs(duty) < deadband else duty * top * 1.0
        s.left_mps += (target - left0) * lag
        duty = self._duty_right
        target = 0.0 if abs(duty) < deadband else duty * top * p.right_side_strength
        s.right_mps += (target - right0) * lag
        left = 0.5 * (left0 + s.left_mps)
        right = 0.5 * (right0 + s.right_mps)
        s.yaw_disturbance_dps = s.yaw_disturbance_dps * self._phi + self._kick_sigma * self._rng.gauss(0.0, 1.0)
        ground = min(1.0, 0.5 * (abs(left) + abs(right)) / p.disturbance_full_at_mps)
        # Right faster than left turns left, i.e. the heading (clockwise from north) decreases.
        yaw_rate_dps = (-math.degrees((right - left) / (p.track_m * p.skid_track_factor))
                        + ground * s.yaw_disturbance_dps)
        h0 = s.heading_deg
        h_mid = math.radians(h0 + 0.5 * yaw_rate_dps * dt_s)
        v = 0.5 * (left + right)
        s.e_m += v * math.sin(h_mid) * dt_s
        s.n_m += v * math.cos(h_mid) * dt_s
        s.heading_deg = (h0 + yaw_rate_dps * dt_s) % 360.0
        self.distance_m += abs(v) * dt_s
        return s

    @property
    def at_rest(self) -> bool:
        return abs(self.state.left_mps) < 1e-3 and abs(self.state.right_mps) < 1e-3
