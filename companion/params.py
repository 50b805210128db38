"""Vehicle parameters: the table, the current values, their file, and the MAVLink parameter protocol.

This module owns everything a ground station can tune:

* ``PARAM_DEFS``, the table of definitions (name of at most 16 characters, MAV_PARAM_TYPE, default,
  range, units, description). Names are ArduPilot Rover's where the meaning (and unit) is the same,
  so QGroundControl, MAVProxy and Mission Planner show them with their own ArduRover metadata:
  SYSID_THISMAV, WP_RADIUS, WP_SPEED, CRUISE_SPEED, WP_PIVOT_ANGLE, MOT_THR_MIN/MAX (percent),
  FS_ACTION, FS_TIMEOUT, FS_GCS_ENABLE, FS_GCS_TIMEOUT, ARMING_CHECK, COMPASS_DEC (radians). Our own
  names cover the rest: XTRK_* (cross-track PID), PIVOT_*, MOT_FULL_SPEED, BRAKE_DECEL, STOP_LEAD,
  SETTLE_*, CORNER_RATE, GPS_* and EST_* (the pose estimator).
* ``Params``, the current values (a read-only ``Mapping[str, float]``) with validation and a
  ``version`` counter that goes up on every change.
* ``follower_config_from`` / ``estimator_config_from``, which turn values into the navigation
  core's ``FollowerConfig`` / ``EstimatorConfig``: the vehicle rebuilds them when a change event
  arrives (or ``Params.version`` moves), so a new gain takes effect on the next control cycle.
* ``ParamFile``, the JSON file in the state directory, written atomically; loading it never fails
  (unknown names, bad values and a corrupt file give warnings and defaults).
* ``ParamService``, the sans-IO MAVLink parameter protocol: pymavlink messages in, ``ParamOutput``
  (messages to send, change events, status texts) out; ``tick(now_s)`` paces the stream of a
  PARAM_REQUEST_LIST so a 57600-baud radio is not flooded.

Protocol behaviour follows ArduPilot's GCS_Param: PARAM_REQUEST_LIST restarts the stream of every
index on that link, paced to a share of the link's bandwidth and at most a few messages per tick;
PARAM_REQUEST_READ by index (or by name when the index is -1) is answered on the asking link;
PARAM_SET is answered with PARAM_VALUE to every link (so every ground station stays in step).
Values travel C-cast, as ArduPilot sends them: ``param_value`` holds the number itself as a float,
``param_type`` says what it really is (an INT8 of 2 is 2.0), never the integer's bytes.

Where we differ from ArduPilot, on purpose: ArduPilot stores any value it is sent; we refuse values
outside the table's range, non-whole values for integer parameters, NaN and infinity. A refused
PARAM_SET changes nothing, is answered with PARAM_VALUE holding the value kept (the ground station
sees its edit did not take) plus PARAM_ERROR (MAVLink 2 only, id 345; ArduPilot 4.6 sends it for
unknown names and NaN), and yields a status text a person can read. Unknown names get PARAM_ERROR
DOES_NOT_EXIST, as in ArduPilot 4.6.
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import logging
import math
import os
from collections.abc import Callable, Hashable, Iterable, Iterator, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from companion.io.storage import StateDir, StateWriter, WriteFailed
from companion.nav.estimator import EstimatorConfig
from companion.nav.follower import FollowerConfig
from companion.nav.mixer import MixerLimits
from companion.nav.pid import PidGains

__all__ = [
    "ESTIMATOR_PARAMS",
    "FOLLOWER_PARAMS",
    "LEG_PARAMS",
    "PARAM_DEFS",
    "PARAM_FILE_FORMAT",
    "RECEIVER_PRESETS",
    "LoadResult",
    "Outgoing",
    "ParamChanged",
    "ParamDef",
    "ParamError",
    "ParamFile",
    "ParamOutput",
    "ParamService",
    "Params",
    "StatusText",
    "check_value",
    "compass_declination_deg",
    "decode_param_value",
    "encode_param_value",
    "estimator_config_from",
    "find_def",
    "follower_config_from",
    "markdown_table",
    "param_values_from_configs",
]

log = logging.getLogger(__name__)

INT8 = mavlink.MAV_PARAM_TYPE_INT8
INT16 = mavlink.MAV_PARAM_TYPE_INT16
INT32 = mavlink.MAV_PARAM_TYPE_INT32
REAL32 = mavlink.MAV_PARAM_TYPE_REAL32
_INT_LIMITS = {INT8: (-(2**7), 2**7 - 1), INT16: (-(2**15), 2**15 - 1), INT32: (-(2**31), 2**31 - 1)}
_TYPE_NAMES = {INT8: "INT8", INT16: "INT16", INT32: "INT32", REAL32: "REAL32"}
PARAM_ID_MAX_CHARS = 16
_NAME_CHARS = frozenset("ABCDEFGHIJKLMNOPQRSTUVWXYZ0123456789_")

PARAM_FILE_FORMAT = "rover-companion-params"
PARAM_FILE_VERSION = 1

# Bytes of one PARAM_VALUE on the wire: MAVLink 2 header 10 + payload 25 + CRC 2 (unsigned).
PARAM_VALUE_WIRE_BYTES = 37
# ArduPilot spends at most 30 % of a link's bandwidth on a parameter download; 57600 baud is
# 5760 bytes/s (10 bits a byte), so 1728 bytes/s, about 46 PARAM_VALUE a second.
DEFAULT_STREAM_BYTES_PER_S = 0.3 * 57600 / 10
# ...and at most 5 per update on a link without flow control (a radio).
DEFAULT_MAX_PER_TICK = 5


# ---------------------------------------------------------------------------------------------
# Definitions


@dataclass(frozen=True, slots=True)
class ParamDef:
    """One parameter. ``min_value``/``max_value`` bound what PARAM_SET and the file may set;
    ``values`` lists the meaning of enumerated values (docs and status texts only)."""

    name: str
    param_type: int
    default: float
    min_value: float
    max_value: float
    units: str
    description: str
    group: str
    values: str = ""
    reboot_required: bool = False

    def __post_init__(self) -> None:
        if not 0 < len(self.name) <= PARAM_ID_MAX_CHARS or not set(self.name) <= _NAME_CHARS:
            raise ValueError(f"parameter name {self.name!r}: 1..16 characters of A-Z, 0-9, _")
        if self.param_type not in _TYPE_NAMES:
            raise ValueError(f"{self.name}: unsupported MAV_PARAM_TYPE {self.param_type}")
        if not self.min_value <= self.default <= self.max_value:
            raise ValueError(f"{self.name}: default {self.default} outside [{self.min_value}, {self.max_value}]")
        if self.is_integer:
            lo, hi = _INT_LIMITS[self.param_type]
            if not lo <= self.min_value <= self.max_value <= hi:
                raise ValueError(f"{self.name}: range does not fit {_TYPE_NAMES[self.param_type]}")
            if any(v != math.floor(v) for v in (self.default, self.min_value, self.max_value)):
                raise ValueError(f"{self.name}: an integer parameter needs whole default and range")

    @property
    def is_integer(self) -> bool:
        return self.param_type != REAL32

    @property
    def type_name(self) -> str:
        return _TYPE_NAMES[self.param_type]

    def range_text(self) -> str:
        return f"{_fmt(self.min_value)}..{_fmt(self.max_value)}"


def _p(name: str, param_type: int, default: float, lo: float, hi: float, units: str, group: str,
       description: str, values: str = "", reboot: bool = False) -> ParamDef:
    return ParamDef(name, param_type, default, lo, hi, units, description, group, values, reboot)


_F = FollowerConfig()
_G = _F.xtrack_gains
_E = EstimatorConfig()

# The order is the protocol's index order: append new parameters at the end of their group only
# when no ground station caches by index across versions (QGC and MAVProxy do not).
PARAM_DEFS: tuple[ParamDef, ...] = (
    # --- system ---------------------------------------------------------------------------
    _p("SYSID_THISMAV", INT16, 1, 1, 255, "", "system",
       "MAVLink system id of this vehicle. Takes effect when the companion restarts.", reboot=True),
    # --- mission speed and waypoints (ArduPilot names) -------------------------------------
    _p("CRUISE_SPEED", REAL32, _F.cruise_speed_mps, 0.1, 10.0, "m/s", "mission",
       "Target speed in AUTO, RTL and GUIDED when WP_SPEED is 0 and the mission sets none "
       "(a mission's cruise speed or DO_CHANGE_SPEED takes precedence)."),
    _p("WP_SPEED", REAL32, 0.0, 0.0, 10.0, "m/s", "mission",
       "Waypoint speed default; 0 means use CRUISE_SPEED."),
    _p("WP_RADIUS", REAL32, _F.wp_radius_m, 0.0, 100.0, "m", "mission",
       "Acceptance radius of a waypoint a mission item gives none for (item param2 = 0). Passing the "
       "line through the waypoint perpendicular to the leg also counts as arriving."),
    _p("WP_PIVOT_ANGLE", INT16, _F.pivot_angle_deg, 0, 360, "deg", "mission",
       "At a corner sharper than this the rover stops on the waypoint and turns on the spot; "
       "0 disables pivot turns (every corner is driven through)."),
    _p("CORNER_RATE", REAL32, _F.corner_turn_rate_dps, 1.0, 180.0, "deg/s", "mission",
       "Turn rate a drive-through corner is planned for: sets how early the turn onto the next leg "
       "starts (the tangent length of that arc)."),
    _p("NAV_FOLLOWER", INT8, 0, 0, 1, "", "navigation",
       "Which follower drives AUTO, RTL and GUIDED legs: 0 ours (cross-track PID on the Kalman pose, braking "
       "stops, pivots), 1 the paper's published method (moving average of raw fixes, eq. 6-11), kept as a "
       "baseline. A change takes effect at the next leg start (a driving mode restarts its leg at once).",
       values="0:Companion,1:Paper"),
    # --- cross-track PID (paper eq. 8) ----------------------------------------------------------
    _p("XTRK_P", REAL32, _G.kp, 0.0, 5.0, "duty/m", "xtrack",
       "Cross-track PID proportional gain: left/right duty difference per metre off the line."),
    _p("XTRK_I", REAL32, _G.ki, 0.0, 2.0, "duty/(m.s)", "xtrack",
       "Cross-track PID integral gain (trims out a steady pull, e.g. one weaker side)."),
    _p("XTRK_D", REAL32, _G.kd, 0.0, 10.0, "duty.s/m", "xtrack",
       "Cross-track PID derivative gain, on the cross-track rate from speed and heading."),
    _p("XTRK_IMAX", REAL32, _G.integral_limit, 0.0, 1.0, "duty", "xtrack",
       "Bound on the integral term (anti-windup)."),
    _p("XTRK_I_BAND", REAL32, _G.integral_band, 0.0, 100.0, "m", "xtrack",
       "The integral only accumulates while the rover is closer to the line than this."),
    _p("XTRK_OUT_MAX", REAL32, _G.output_limit, 0.0, 1.0, "duty", "xtrack",
       "Bound on the PID output (the steering compensation)."),
    _p("XTRK_APPR_ANG", REAL32, _F.max_approach_angle_deg, 1.0, 90.0, "deg", "xtrack",
       "Far from the line, the rover approaches it at no more than this angle."),
    _p("XTRK_SCHED_MAX", REAL32, _F.max_gain_schedule, 1.0, 10.0, "", "xtrack",
       "Largest factor the cross-track gains are scaled up by when the rover is slower than "
       "CRUISE_SPEED (for example braking for a stop)."),
    # --- motors and speed (mixer, paper eq. 9) ---------------------------------------------
    _p("MOT_THR_MIN", INT8, round(MixerLimits().min_duty * 100), 0, 20, "%", "motor",
       "Smallest duty the autopilot applies while driving: what overcomes the motors' starting torque."),
    _p("MOT_THR_MAX", INT8, round(MixerLimits().max_duty * 100), 30, 100, "%", "motor",
       "Largest duty the autopilot applies."),
    _p("MOT_FULL_SPEED", REAL32, _F.full_speed_mps, 0.1, 20.0, "m/s", "motor",
       "Speed at 100 % duty on flat ground (the rover's calibration): converts target speeds to duty."),
    _p("BRAKE_DECEL", REAL32, _F.brake_decel_mps2, 0.01, 5.0, "m/s/s", "motor",
       "Deceleration the speed profile plans for when slowing for a stop or a corner."),
    _p("STOP_LEAD", REAL32, _F.stop_lead_s, 0.0, 5.0, "s", "motor",
       "How long the rover keeps rolling after the motors go neutral; a stop waypoint is declared "
       "reached this long before the rover gets there."),
    _p("SETTLE_SPEED", REAL32, _F.settle_speed_mps, 0.0, 1.0, "m/s", "motor",
       "Below this speed (and turning slower than 5 deg/s) a stopped rover counts as standing still."),
    _p("SETTLE_TIMEOUT", REAL32, _F.settle_timeout_s, 0.0, 30.0, "s", "motor",
       "Longest wait for the rover to stand still on a stop waypoint before it carries on."),
    # --- pivot turns ------------------------------------------------------------------------
    _p("PIVOT_P", REAL32, _F.pivot_gain_per_deg, 0.0, 0.2, "duty/deg", "pivot",
       "Pivot turn duty per degree of heading error."),
    _p("PIVOT_DUTY_MIN", REAL32, _F.pivot_min_duty, 0.0, 1.0, "duty", "pivot",
       "Smallest duty of a pivot turn (turning on the spot needs more than driving)."),
    _p("PIVOT_DUTY_MAX", REAL32, _F.pivot_max_duty, 0.0, 1.0, "duty", "pivot",
       "Largest duty of a pivot turn."),
    _p("PIVOT_DONE_ANG", REAL32, _F.pivot_done_deg, 0.1, 45.0, "deg", "pivot",
       "A pivot turn ends when the heading is this close to the next leg's bearing."),
    _p("PIVOT_LEAD", REAL32, _F.pivot_lead_s, 0.0, 5.0, "s", "pivot",
       "A pivot turn ends early by what the rover still turns in this time (its turn-rate lag)."),
    # --- pose estimator -----------------------------------------------------------------------
    _p("GPS_POS_SIGMA", REAL32, _E.gps_pos_sigma_m, 0.001, 50.0, "m", "estimator",
       "White part of the receiver's position noise, per axis (NEO-6M 0.7, RTK 0.015)."),
    _p("GPS_VEL_SIGMA", REAL32, _E.gps_vel_sigma_mps, 0.001, 10.0, "m/s", "estimator",
       "Noise of the receiver's Doppler velocity, per axis."),
    _p("GPS_LATENCY", REAL32, _E.latency_s, 0.0, 2.0, "s", "estimator",
       "Age of a fix when it arrives; the fix is moved forward along the velocity by this much."),
    _p("EST_DRIFT_PSD", REAL32, _E.pos_drift_psd_m2_per_s, 0.0, 1.0, "m^2/s", "estimator",
       "Random-walk density of the position state: how fast the estimate follows the receiver's slowly "
       "drifting bias."),
    _p("EST_ACCEL_PSD", REAL32, _E.accel_psd_m2_per_s3, 0.0001, 100.0, "m^2/s^3", "estimator",
       "Acceleration noise density of the constant-velocity model."),
    _p("EST_GATE_CHI2", REAL32, _E.gate_chi2, 1.0, 1e9, "", "estimator",
       "Innovation gate: a fix whose squared Mahalanobis distance (2 dof) is above this is rejected as a "
       "glitch (18.4 is p = 1e-4)."),
    _p("EST_REACQ_TIME", REAL32, _E.reacquire_after_s, 0.1, 60.0, "s", "estimator",
       "Fixes that keep failing the gate for this long while agreeing with each other re-initialise the "
       "filter there."),
    _p("EST_REACQ_DIST", REAL32, _E.reacquire_agree_m, 0.01, 100.0, "m", "estimator",
       "How close consecutive gated-out fixes must be to count as agreeing."),
    _p("EST_NHC_ENABLE", INT8, int(_E.use_nhc), 0, 1, "", "estimator",
       "Use the non-holonomic constraint (a skid-steer rover moves along its heading).",
       values="0:Disabled,1:Enabled"),
    _p("EST_NHC_HDG_SIG", REAL32, _E.nhc_heading_sigma_deg, 0.01, 90.0, "deg", "estimator",
       "Compass heading error assumed by the non-holonomic constraint."),
    _p("EST_NHC_SLIP", REAL32, _E.nhc_slip_sigma_mps, 0.0, 5.0, "m/s", "estimator",
       "Sideways slip the non-holonomic constraint allows."),
    _p("EST_HDG_BIAS_TAU", REAL32, _E.compass_bias_tau_s, 0.1, 3600.0, "s", "estimator",
       "Time constant of the compass bias learnt from the GPS course while driving straight."),
    _p("EST_HDG_MIN_SPD", REAL32, _E.compass_bias_min_speed_mps, 0.0, 10.0, "m/s", "estimator",
       "Compass bias is learnt only above this speed."),
    _p("EST_HDG_MAX_YAW", REAL32, _E.compass_bias_max_yaw_rate_dps, 0.0, 90.0, "deg/s", "estimator",
       "Compass bias is learnt only while turning slower than this."),
    _p("COMPASS_DEC", REAL32, 0.0, -math.pi, math.pi, "rad", "compass",
       "Magnetic declination (east positive), added to the compass heading to give true heading. "
       "Radians, as in ArduPilot."),
    # --- failsafes and arming (ArduPilot names) ----------------------------------------------
    _p("FS_ACTION", INT8, 2, 0, 2, "", "failsafe",
       "What the vehicle does on a failsafe event.", values="0:Nothing,1:RTL,2:Hold"),
    _p("FS_TIMEOUT", REAL32, 1.5, 1.0, 100.0, "s", "failsafe",
       "GPS lost: with no valid fix for this long while driving, the rover holds (whatever FS_ACTION: RTL "
       "needs a position). A lost base link holds at once (the base's own watchdog stops it in 0.5 s)."),
    _p("FS_GCS_ENABLE", INT8, 0, 0, 1, "", "failsafe",
       "Take FS_ACTION when no ground station heartbeat arrives for FS_GCS_TIMEOUT.",
       values="0:Disabled,1:Enabled"),
    _p("FS_GCS_TIMEOUT", REAL32, 5.0, 2.0, 120.0, "s", "failsafe",
       "Time without a ground station heartbeat before the GCS failsafe triggers."),
    _p("FENCE_ENABLE", INT8, 0, 0, 1, "", "fence",
       "Enforce the uploaded geofence (inclusion and exclusion polygons and circles): arming is refused "
       "outside it, and leaving it in AUTO or GUIDED takes FENCE_ACTION.",
       values="0:Disabled,1:Enabled"),
    _p("FENCE_ACTION", INT8, 2, 0, 2, "", "fence",
       "What the rover does when it leaves the fence in AUTO or GUIDED (MANUAL is left to the driver). "
       "Hold is the default: RTL drives a straight leg home, which may cross an exclusion area.",
       values="0:Report only,1:RTL,2:Hold"),
    _p("ARMING_CHECK", INT32, 1, 0, 1, "", "arming",
       "Pre-arm checks (GPS fix, base link, valid mission): 1 runs them all, 0 skips them. Arming is "
       "refused while the base's hardware e-stop input is active, even with 0 or a force-arm; an accepted "
       "arm clears the base's kill latch (docs/safety.md). Bits other than 'all' are not supported.",
       values="0:Disabled,1:All"),
)

_BY_NAME: dict[str, int] = {d.name: i for i, d in enumerate(PARAM_DEFS)}
if len(_BY_NAME) != len(PARAM_DEFS):
    raise RuntimeError("duplicate parameter names in PARAM_DEFS")

#: Estimator settings per receiver, as a user sets them for the GPS fitted (docs/parameters.md):
#: what the estimator assumes about the receiver comes from parameters, never from the simulator.
RECEIVER_PRESETS: dict[str, dict[str, float]] = {
    "neo6m": {},  # the defaults are the u-blox NEO-6M's (2.5 m CEP, slowly drifting bias)
    "neo6m-sbas": {},
    "rtk": {"GPS_POS_SIGMA": 0.015, "GPS_VEL_SIGMA": 0.03, "EST_DRIFT_PSD": 1e-5, "EST_GATE_CHI2": 40.0,
            "EST_REACQ_DIST": 0.3},  # a ZED-F9P with an RTK fixed solution
    "perfect": {"GPS_POS_SIGMA": 0.005, "GPS_VEL_SIGMA": 0.01, "EST_DRIFT_PSD": 1e-6, "EST_ACCEL_PSD": 4.0,
                "EST_GATE_CHI2": 1e9},  # the simulator's error-free receiver (the oracle)
}

#: Parameters ``follower_config_from`` reads: rebuild the follower's config when one changes.
FOLLOWER_PARAMS = frozenset(
    d.name for d in PARAM_DEFS if d.group in ("mission", "xtrack", "motor", "pivot")
)
#: Parameters that ``build_legs`` bakes into the legs: rebuild the legs when one changes.
LEG_PARAMS = frozenset({"CRUISE_SPEED", "WP_SPEED", "WP_RADIUS", "WP_PIVOT_ANGLE"})
#: Parameters ``estimator_config_from`` reads.
ESTIMATOR_PARAMS = frozenset(d.name for d in PARAM_DEFS if d.group == "estimator")


# ---------------------------------------------------------------------------------------------
# Values


class ParamError(ValueError):
    """A value or name refused; ``error`` is the MAV_PARAM_ERROR code to report."""

    def __init__(self, message: str, error: int) -> None:
        super().__init__(message)
        self.error = error


def _fmt(value: float) -> str:
    if value == math.floor(value) and abs(value) < 1e15:
        return str(int(value))
    return f"{value:.7g}"


def _shortest_float32(value: float) -> float:
    """The shortest decimal that reads back as the same float32 (0.44999998807907104 -> 0.45): what
    the person typed into the ground station, which sent it as a float32."""
    return float(np.format_float_positional(np.float32(value), unique=True, trim="-"))


def find_def(name: str) -> ParamDef | None:
    i = _BY_NAME.get(name)
    return None if i is None else PARAM_DEFS[i]


def check_value(defn: ParamDef, value: Any) -> float:
    """``value`` as this parameter stores it, or ParamError (out of range, not whole, not a number)."""
    bad = mavlink.MAV_PARAM_ERROR_VALUE_OUT_OF_RANGE
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise ParamError(f"{defn.name}: {value!r} is not a number", bad)
    v = float(value)
    if not math.isfinite(v):
        raise ParamError(f"{defn.name}: {_fmt_any(v)} is not a usable value", bad)
    if defn.is_integer:
        nearest = math.floor(v + 0.5)
        if abs(v - nearest) > 1e-6 * max(1.0, abs(v)):
            raise ParamError(f"{defn.name} takes whole numbers, got {v:.7g}", bad)
        v = float(nearest)
    if not defn.min_value <= v <= defn.max_value:
        units = f" {defn.units}" if defn.units else ""
        raise ParamError(f"{defn.name} {_fmt(v)} is outside {defn.range_text()}{units}", bad)
    return v


def _fmt_any(v: float) -> str:
    return "NaN" if math.isnan(v) else ("inf" if v > 0 else "-inf") if math.isinf(v) else _fmt(v)


def encode_param_value(defn: ParamDef, value: float) -> float:
    """C-cast encoding (ArduPilot): the float *is* the number, whatever ``param_type`` says."""
    return float(int(value)) if defn.is_integer else float(value)


def decode_param_value(defn: ParamDef, wire_value: float) -> float:
    """A received C-cast ``param_value`` as the value to check: integers as whole numbers, reals as
    the shortest decimal of the float32 (so 0.45 stays 0.45, not 0.44999998807907104)."""
    if defn.is_integer or not math.isfinite(wire_value):
        return float(wire_value)
    return _shortest_float32(wire_value)


@dataclass(frozen=True, slots=True)
class ParamChanged:
    """A parameter took a new value (the event the vehicle rebuilds its configs on)."""

    name: str
    old_value: float
    new_value: float


class Params(Mapping[str, float]):
    """The current value of every parameter in ``PARAM_DEFS`` order; ``version`` counts changes.

    ``defaults`` replaces some defaults (validated), e.g. a simulator picking the estimator settings
    of an RTK receiver; values equal to the defaults are not written to the file.
    """

    def __init__(self, values: Mapping[str, float] | None = None, defaults: Mapping[str, float] | None = None) -> None:
        self.defs = PARAM_DEFS
        self._defaults = [d.default for d in PARAM_DEFS]
        for name, value in (defaults or {}).items():
            defn = self._def(name)
            self._defaults[_BY_NAME[name]] = check_value(defn, value)
        self._values = list(self._defaults)
        self.version = 0
        for name, value in (values or {}).items():
            self.set(name, value)
        self.version = 0

    # Mapping interface
    def __getitem__(self, name: str) -> float:
        i = _BY_NAME.get(name)
        if i is None:
            raise KeyError(name)
        return self._values[i]

    def __iter__(self) -> Iterator[str]:
        return (d.name for d in self.defs)

    def __len__(self) -> int:
        return len(self.defs)

    def _def(self, name: str) -> ParamDef:
        defn = find_def(name)
        if defn is None:
            raise ParamError(f"no parameter named {name!r}", mavlink.MAV_PARAM_ERROR_DOES_NOT_EXIST)
        return defn

    def index_of(self, name: str) -> int | None:
        return _BY_NAME.get(name)

    def default(self, name: str) -> float:
        self._def(name)
        return self._defaults[_BY_NAME[name]]

    def set(self, name: str, value: float) -> ParamChanged | None:
        """Set one value; returns the change, or None when the value was already that. Raises
        ParamError (unknown name, bad value) and then changes nothing."""
        defn = self._def(name)
        v = check_value(defn, value)
        i = _BY_NAME[name]
        old = self._values[i]
        if v == old:
            return None
        self._values[i] = v
        self.version += 1
        return ParamChanged(name, old, v)

    def non_default(self) -> dict[str, float]:
        return {d.name: v for d, v, dv in zip(self.defs, self._values, self._defaults, strict=True) if v != dv}


# ---------------------------------------------------------------------------------------------
# Values -> navigation configs


def _get(params: Mapping[str, float], name: str) -> float:
    value = params.get(name)
    if value is None:
        defn = find_def(name)
        assert defn is not None, name
        return defn.default
    return float(value)


def follower_config_from(params: Mapping[str, float], base: FollowerConfig | None = None) -> FollowerConfig:
    """The follower's config for these values (missing names read as defaults). Fields no parameter
    covers keep ``base``'s value."""
    b = base if base is not None else FollowerConfig()

    def g(name: str) -> float:
        return _get(params, name)

    wp_speed = g("WP_SPEED")
    pivot_angle = g("WP_PIVOT_ANGLE")
    return dataclasses.replace(
        b,
        cruise_speed_mps=wp_speed if wp_speed > 0.0 else g("CRUISE_SPEED"),
        full_speed_mps=g("MOT_FULL_SPEED"),
        wp_radius_m=g("WP_RADIUS"),
        # ArduPilot: 0 disables pivots. A turn is never more than 180 degrees.
        pivot_angle_deg=pivot_angle if pivot_angle > 0.0 else 180.0,
        xtrack_gains=PidGains(kp=g("XTRK_P"), ki=g("XTRK_I"), kd=g("XTRK_D"), integral_limit=g("XTRK_IMAX"),
                              output_limit=g("XTRK_OUT_MAX"), integral_band=g("XTRK_I_BAND")),
        corner_turn_rate_dps=g("CORNER_RATE"),
        max_approach_angle_deg=g("XTRK_APPR_ANG"),
        max_gain_schedule=g("XTRK_SCHED_MAX"),
        limits=MixerLimits(min_duty=g("MOT_THR_MIN") / 100.0, max_duty=g("MOT_THR_MAX") / 100.0),
        brake_decel_mps2=g("BRAKE_DECEL"),
        stop_lead_s=g("STOP_LEAD"),
        settle_speed_mps=g("SETTLE_SPEED"),
        settle_timeout_s=g("SETTLE_TIMEOUT"),
        pivot_gain_per_deg=g("PIVOT_P"),
        pivot_max_duty=g("PIVOT_DUTY_MAX"),
        pivot_min_duty=g("PIVOT_DUTY_MIN"),
        pivot_done_deg=g("PIVOT_DONE_ANG"),
        pivot_lead_s=g("PIVOT_LEAD"),
    )


def estimator_config_from(params: Mapping[str, float], base: EstimatorConfig | None = None) -> EstimatorConfig:
    """The estimator's config for these values (missing names read as defaults)."""
    b = base if base is not None else EstimatorConfig()

    def g(name: str) -> float:
        return _get(params, name)

    return dataclasses.replace(
        b,
        gps_pos_sigma_m=g("GPS_POS_SIGMA"),
        gps_vel_sigma_mps=g("GPS_VEL_SIGMA"),
        pos_drift_psd_m2_per_s=g("EST_DRIFT_PSD"),
        accel_psd_m2_per_s3=g("EST_ACCEL_PSD"),
        latency_s=g("GPS_LATENCY"),
        gate_chi2=g("EST_GATE_CHI2"),
        reacquire_after_s=g("EST_REACQ_TIME"),
        reacquire_agree_m=g("EST_REACQ_DIST"),
        nhc_heading_sigma_deg=g("EST_NHC_HDG_SIG"),
        nhc_slip_sigma_mps=g("EST_NHC_SLIP"),
        use_nhc=g("EST_NHC_ENABLE") != 0.0,
        compass_bias_tau_s=g("EST_HDG_BIAS_TAU"),
        compass_bias_min_speed_mps=g("EST_HDG_MIN_SPD"),
        compass_bias_max_yaw_rate_dps=g("EST_HDG_MAX_YAW"),
    )


def compass_declination_deg(params: Mapping[str, float]) -> float:
    """COMPASS_DEC (radians, as ArduPilot) in degrees, for the compass reader."""
    return math.degrees(_get(params, "COMPASS_DEC"))


def param_values_from_configs(follower: FollowerConfig | None = None,
                              estimator: EstimatorConfig | None = None) -> dict[str, float]:
    """The parameter values that give these configs (the inverse of the two functions above), e.g.
    as ``Params(defaults=...)`` for a simulated receiver. WP_SPEED is left at 0."""
    out: dict[str, float] = {}
    if follower is not None:
        f, xg = follower, follower.xtrack_gains
        out.update({
            "CRUISE_SPEED": f.cruise_speed_mps, "MOT_FULL_SPEED": f.full_speed_mps, "WP_RADIUS": f.wp_radius_m,
            "WP_PIVOT_ANGLE": float(round(f.pivot_angle_deg)) if f.pivot_angle_deg < 180.0 else 0.0,
            "XTRK_P": xg.kp, "XTRK_I": xg.ki, "XTRK_D": xg.kd, "XTRK_IMAX": xg.integral_limit,
            "XTRK_OUT_MAX": xg.output_limit, "XTRK_I_BAND": xg.integral_band,
            "CORNER_RATE": f.corner_turn_rate_dps, "XTRK_APPR_ANG": f.max_approach_angle_deg,
            "XTRK_SCHED_MAX": f.max_gain_schedule, "MOT_THR_MIN": float(round(f.limits.min_duty * 100.0)),
            "MOT_THR_MAX": float(round(f.limits.max_duty * 100.0)), "BRAKE_DECEL": f.brake_decel_mps2,
            "STOP_LEAD": f.stop_lead_s, "SETTLE_SPEED": f.settle_speed_mps, "SETTLE_TIMEOUT": f.settle_timeout_s,
            "PIVOT_P": f.pivot_gain_per_deg, "PIVOT_DUTY_MAX": f.pivot_max_duty, "PIVOT_DUTY_MIN": f.pivot_min_duty,
            "PIVOT_DONE_ANG": f.pivot_done_deg, "PIVOT_LEAD": f.pivot_lead_s,
        })
    if estimator is not None:
        e = estimator
        out.update({
            "GPS_POS_SIGMA": e.gps_pos_sigma_m, "GPS_VEL_SIGMA": e.gps_vel_sigma_mps,
            "EST_DRIFT_PSD": e.pos_drift_psd_m2_per_s, "EST_ACCEL_PSD": e.accel_psd_m2_per_s3,
            "GPS_LATENCY": e.latency_s, "EST_GATE_CHI2": e.gate_chi2, "EST_REACQ_TIME": e.reacquire_after_s,
            "EST_REACQ_DIST": e.reacquire_agree_m, "EST_NHC_HDG_SIG": e.nhc_heading_sigma_deg,
            "EST_NHC_SLIP": e.nhc_slip_sigma_mps, "EST_NHC_ENABLE": 1.0 if e.use_nhc else 0.0,
            "EST_HDG_BIAS_TAU": e.compass_bias_tau_s, "EST_HDG_MIN_SPD": e.compass_bias_min_speed_mps,
            "EST_HDG_MAX_YAW": e.compass_bias_max_yaw_rate_dps,
        })
    return out


# ---------------------------------------------------------------------------------------------
# The file


@dataclass(frozen=True, slots=True)
class LoadResult:
    values: dict[str, float]  # valid, known values from the file (pass to Params(values=...))
    warnings: tuple[str, ...]


class ParamFile:
    """Parameters as JSON, ``{"format": ..., "version": 1, "params": {NAME: value}}``, holding the
    values that differ from the defaults (a parameter left at its default follows the default of the
    running version). Saved atomically (temporary file, fsync, rename) through the runtime's IO port
    (``companion.io.storage.StateDir`` on the file's directory, unless ``storage`` is given), which
    reports a refused write as a ``WriteFailed`` value, never an exception."""

    def __init__(self, path: str | os.PathLike[str], storage: StateWriter | None = None) -> None:
        self.path = Path(path)
        self._storage: StateWriter = storage if storage is not None else StateDir(self.path.parent)

    def load(self) -> LoadResult:
        """Never raises for bad content: a missing file is no values; a corrupt one is no values, a
        warning, and the file moved aside to ``NAME.corrupt`` so the next save does not destroy it;
        unknown names and bad values are skipped with a warning each."""
        warnings: list[str] = []
        try:
            text = self.path.read_text(encoding="utf-8")
        except FileNotFoundError:
            return LoadResult({}, ())
        except (OSError, UnicodeDecodeError) as exc:
            return self._corrupt(f"cannot be read ({exc})")
        try:
            doc = json.loads(text)
        except json.JSONDecodeError as exc:
            return self._corrupt(f"is not valid JSON ({exc})")
        if not isinstance(doc, dict) or not isinstance(doc.get("params"), dict):
            return self._corrupt('has no "params" object')
        if doc.get("format") not in (None, PARAM_FILE_FORMAT):
            return self._corrupt(f"is not a parameter file (format {doc.get('format')!r})")
        values: dict[str, float] = {}
        for name, raw in doc["params"].items():
            defn = find_def(name)
            if defn is None:
                warnings.append(f"{self.path.name}: unknown parameter {name!r} ignored")
                continue
            try:
                values[name] = check_value(defn, raw)
            except ParamError as exc:
                warnings.append(f"{self.path.name}: {exc}; using the default {_fmt(defn.default)}")
        for w in warnings:
            log.warning("%s", w)
        return LoadResult(values, tuple(warnings))

    def _corrupt(self, why: str) -> LoadResult:
        aside = self.path.with_name(self.path.name + ".corrupt")
        moved = ""
        with contextlib.suppress(OSError):
            os.replace(self.path, aside)
            moved = f"; it was moved to {aside.name}"
        message = f"parameter file {self.path.name} {why}: all parameters are at their defaults{moved}"
        log.warning("%s", message)
        return LoadResult({}, (message,))

    def save(self, params: Params) -> WriteFailed | None:
        """Write the non-default values atomically: None when they are on the disk, else why not
        (the file then holds the values of the last save that succeeded)."""
        out: dict[str, float | int] = {}
        for name, value in params.non_default().items():
            defn = find_def(name)
            assert defn is not None
            out[name] = int(value) if defn.is_integer else value
        doc = {"format": PARAM_FILE_FORMAT, "version": PARAM_FILE_VERSION, "params": out}
        return self._storage.write_text(self.path.name, json.dumps(doc, indent=2, sort_keys=True) + "\n")


# ---------------------------------------------------------------------------------------------
# The protocol


@dataclass(frozen=True, slots=True)
class Outgoing:
    """A message to send: on ``link`` (the one its request came in on), or on every ground-station
    link when ``link`` is None."""

    message: mavlink.MAVLink_message
    link: Hashable | None = None


@dataclass(frozen=True, slots=True)
class StatusText:
    """Something a person should read (send as STATUSTEXT)."""

    severity: int
    text: str


@dataclass(frozen=True, slots=True)
class ParamOutput:
    messages: tuple[Outgoing, ...] = ()
    changes: tuple[ParamChanged, ...] = ()
    texts: tuple[StatusText, ...] = ()


_EMPTY = ParamOutput()


@dataclass(slots=True)
class _Stream:
    next_index: int
    tokens_bytes: float
    last_s: float


@dataclass
class ParamService:
    """The MAVLink parameter protocol, sans-IO.

    ``handle(msg, now_s, link)`` takes PARAM_REQUEST_LIST, PARAM_REQUEST_READ and PARAM_SET (other
    messages give an empty output) addressed to ``sysid``/``compid`` or to 0. ``tick(now_s)`` returns
    the next PARAM_VALUE of every link's running list download, paced by a token bucket of
    ``stream_bytes_per_s`` (per link; ``set_link_rate`` for a faster or slower link) and at most
    ``max_per_tick`` per call. ``save`` is called after every accepted change (pass
    ``ParamFile.save``); when it returns a ``WriteFailed`` (disk full, read-only, I/O error) the
    value is still in effect, PARAM_VALUE still shows it, and an ERROR status text says it is not
    saved and why ("Param WP_RADIUS set but not saved: disk full"); the next save that succeeds
    writes every unsaved value too, as the file holds them all.
    """

    params: Params
    sysid: int = 1
    compid: int = 1
    save: Callable[[Params], WriteFailed | None] | None = None
    stream_bytes_per_s: float = DEFAULT_STREAM_BYTES_PER_S
    max_per_tick: int = DEFAULT_MAX_PER_TICK
    send_param_error: bool = True
    _streams: dict[Hashable, _Stream] = field(default_factory=dict, init=False, repr=False)
    _link_rates: dict[Hashable, float] = field(default_factory=dict, init=False, repr=False)

    # ----- inputs -----------------------------------------------------------------------------
    def handle(self, msg: mavlink.MAVLink_message, now_s: float, link: Hashable = None) -> ParamOutput:
        """One received message. ``link`` names the link it came in on (any hashable); replies for
        that link carry it. With a single link, leave it None: then every reply is "to all links"."""
        kind = msg.get_type()
        if kind not in ("PARAM_REQUEST_LIST", "PARAM_REQUEST_READ", "PARAM_SET"):
            return _EMPTY
        if not self._for_us(msg):
            return _EMPTY
        if kind == "PARAM_REQUEST_LIST":
            self._streams[link] = _Stream(0, float(PARAM_VALUE_WIRE_BYTES), now_s)
            return _EMPTY
        if kind == "PARAM_REQUEST_READ":
            return self._on_read(msg, link)
        return self._on_set(msg, link)

    def set_local(self, name: str, value: float) -> ParamOutput:
        """A change made on the vehicle (CLI, config): applied, saved and broadcast like a PARAM_SET.
        Raises ParamError for an unknown name or a bad value."""
        change = self.params.set(name, value)
        return self._accepted(name, change)

    def set_link_rate(self, link: Hashable, bytes_per_s: float) -> None:
        """The parameter-stream budget for one link (e.g. 30 % of a radio's bytes per second)."""
        if not bytes_per_s > 0.0:
            raise ValueError(f"bytes_per_s must be positive, got {bytes_per_s}")
        self._link_rates[link] = bytes_per_s

    def forget_link(self, link: Hashable) -> None:
        self._streams.pop(link, None)
        self._link_rates.pop(link, None)

    # ----- outputs ----------------------------------------------------------------------------
    def tick(self, now_s: float) -> list[Outgoing]:
        out: list[Outgoing] = []
        count = len(self.params.defs)
        for link, stream in list(self._streams.items()):
            rate = self._link_rates.get(link, self.stream_bytes_per_s)
            burst = float(PARAM_VALUE_WIRE_BYTES * max(1, self.max_per_tick))
            stream.tokens_bytes = min(burst, stream.tokens_bytes + rate * max(0.0, now_s - stream.last_s))
            stream.last_s = now_s
            sent = 0
            while (stream.next_index < count and sent < self.max_per_tick
                   and stream.tokens_bytes >= PARAM_VALUE_WIRE_BYTES):
                out.append(Outgoing(self._value_message(stream.next_index), link))
                stream.next_index += 1
                stream.tokens_bytes -= PARAM_VALUE_WIRE_BYTES
                sent += 1
            if stream.next_index >= count:
                del self._streams[link]
        return out

    @property
    def streaming(self) -> bool:
        """True while some link's list download is not finished."""
        return bool(self._streams)

    def next_tick_s(self, now_s: float) -> float | None:
        """When ``tick`` will next have something to send (None: nothing queued)."""
        best: float | None = None
        for link, stream in self._streams.items():
            rate = self._link_rates.get(link, self.stream_bytes_per_s)
            missing = PARAM_VALUE_WIRE_BYTES - (stream.tokens_bytes + rate * max(0.0, now_s - stream.last_s))
            t = now_s if missing <= 0.0 else now_s + missing / rate
            best = t if best is None else min(best, t)
        return best

    # ----- internals --------------------------------------------------------------------------
    def _for_us(self, msg: mavlink.MAVLink_message) -> bool:
        return msg.target_system in (0, self.sysid) and msg.target_component in (0, self.compid)

    def _value_message(self, index: int) -> mavlink.MAVLink_param_value_message:
        defn = self.params.defs[index]
        value = encode_param_value(defn, self.params[defn.name])
        return mavlink.MAVLink_param_value_message(defn.name.encode("ascii"), value, defn.param_type,
                                                   len(self.params.defs), index)

    def _error_message(self, msg: mavlink.MAVLink_message, name: str, index: int,
                       error: int) -> mavlink.MAVLink_param_error_message:
        return mavlink.MAVLink_param_error_message(msg.get_srcSystem(), msg.get_srcComponent(),
                                                   name.encode("ascii", errors="replace")[:PARAM_ID_MAX_CHARS],
                                                   index, error)

    def _on_read(self, msg: mavlink.MAVLink_message, link: Hashable) -> ParamOutput:
        name = _param_id(msg.param_id)
        index = int(msg.param_index)
        if index >= 0:
            if index >= len(self.params.defs):
                return self._errors(msg, link, name, index, mavlink.MAV_PARAM_ERROR_DOES_NOT_EXIST)
        else:
            found = self.params.index_of(name)
            if found is None:
                return self._errors(msg, link, name, -1, mavlink.MAV_PARAM_ERROR_DOES_NOT_EXIST)
            index = found
        return ParamOutput(messages=(Outgoing(self._value_message(index), link),))

    def _on_set(self, msg: mavlink.MAVLink_message, link: Hashable) -> ParamOutput:
        name = _param_id(msg.param_id)
        defn = find_def(name)
        if defn is None:
            out = self._errors(msg, link, name, -1, mavlink.MAV_PARAM_ERROR_DOES_NOT_EXIST)
            text = StatusText(mavlink.MAV_SEVERITY_WARNING, f"Param set: no parameter {name or '(empty)'}")
            return dataclasses.replace(out, texts=(text,))
        wire = float(msg.param_value)
        try:
            change = self.params.set(name, decode_param_value(defn, wire))
        except ParamError as exc:
            kept = self.params[name]
            messages = [Outgoing(self._value_message(_BY_NAME[name]), link)]
            if self.send_param_error:
                messages.append(Outgoing(self._error_message(msg, name, -1, exc.error), link))
            text = f"Param {exc}; kept {_fmt(kept)}"
            return ParamOutput(messages=tuple(messages),
                               texts=(StatusText(mavlink.MAV_SEVERITY_WARNING, text[:250]),))
        return self._accepted(name, change)

    def _accepted(self, name: str, change: ParamChanged | None) -> ParamOutput:
        texts: list[StatusText] = []
        if change is not None and self.save is not None:
            failed = self.save(self.params)
            if failed is not None:
                texts.append(StatusText(mavlink.MAV_SEVERITY_ERROR,
                                        f"Param {name} set but not saved: {failed.reason.value}"[:250]))
        defn = find_def(name)
        if change is not None and defn is not None and defn.reboot_required:
            texts.append(StatusText(mavlink.MAV_SEVERITY_INFO, f"{name} takes effect after a restart"))
        return ParamOutput(messages=(Outgoing(self._value_message(_BY_NAME[name]), None),),
                           changes=() if change is None else (change,), texts=tuple(texts))

    def _errors(self, msg: mavlink.MAVLink_message, link: Hashable, name: str, index: int,
                error: int) -> ParamOutput:
        if not self.send_param_error:
            return _EMPTY
        return ParamOutput(messages=(Outgoing(self._error_message(msg, name, index, error), link),))


def _param_id(raw: str | bytes) -> str:
    """pymavlink decodes char[16] to str (up to the first NUL); be lenient with bytes too."""
    if isinstance(raw, bytes | bytearray):
        raw = bytes(raw).split(b"\x00", 1)[0].decode("ascii", errors="replace")
    return raw.split("\x00", 1)[0].strip()


# ---------------------------------------------------------------------------------------------
# Docs


def markdown_table(defs: Iterable[ParamDef] = PARAM_DEFS) -> str:
    """The parameter table of docs/parameters.md (a test keeps the two identical)."""
    lines = ["| Name | Default | Range | Units | Type | Meaning |", "|---|---|---|---|---|---|"]
    for d in defs:
        meaning = d.description + (f" Values: {d.values.replace(',', ', ')}." if d.values else "")
        lines.append(f"| `{d.name}` | {_fmt(d.default)} | {d.range_text()} | {d.units} | {d.type_name} | "
                     f"{meaning.replace('|', '/')} |")
    return "\n".join(lines) + "\n"
