"""Vehicle parameters: the table, the current values, their file, and the MAVLink parameter protocol.

This module owns everything a ground station can tune:

* ``PARAM_DEFS``, the table of definitions (name of at most 16 characters, MAV_PARAM_TYPE, default,
  range, units, description), assembled from the declarations: each parameter is declared once, beside
  what it feeds (``companion.param_decl``): on the field of ``FollowerConfig`` / ``EstimatorConfig`` it
  feeds, or, when a module reads it directly, in ``DIRECT_PARAMS`` below with that module as its
  ``consumer``; only the protocol's index order is kept here. Names are ArduPilot Rover's where the
  meaning (and unit) is the same,
  so QGroundControl, MAVProxy and Mission Planner show them with their own ArduRover metadata:
  SYSID_THISMAV, WP_RADIUS, WP_SPEED, CRUISE_SPEED, WP_PIVOT_ANGLE, MOT_THR_MIN/MAX (percent),
  FS_ACTION, FS_TIMEOUT, FS_GCS_ENABLE, FS_GCS_TIMEOUT, ARMING_CHECK, COMPASS_DEC (radians). Our own
  names cover the rest: XTRK_* (cross-track PID), PIVOT_*, MOT_FULL_SPEED, BRAKE_DECEL, STOP_LEAD,
  SETTLE_*, CORNER_RATE, GPS_* and EST_* (the pose estimator).
* ``Params``, the current values (a read-only ``Mapping[str, float]``) with validation and a
  ``version`` counter that goes up on every change.
* ``follower_config_from`` / ``estimator_config_from`` (and the inverse ``param_values_from_configs``),
  derived from the same declarations, which turn values into the navigation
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

from companion import param_decl
from companion.io.storage import StateDir, StateWriter, WriteFailed
from companion.nav.board_orientation import ORIENTATION_VALUES, Rotation
from companion.nav.estimator import EstimatorConfig
from companion.nav.follower import LEG_CONFIG_FIELDS, FollowerConfig
from companion.nav.l1 import L1Config
from companion.nav.loiter import LoiterConfig
from companion.nav.pure_pursuit import PurePursuitConfig
from companion.param_decl import ParamDef, config_from, declared_defs, declared_fields, fmt_number, values_from_config

__all__ = [
    "CONFIG_PARAMS",
    "CONFIG_TYPES",
    "DIRECT_PARAMS",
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
    "board_orientation",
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
if (INT8, INT16, INT32, REAL32) != (param_decl.INT8, param_decl.INT16, param_decl.INT32, param_decl.REAL32):
    raise RuntimeError("companion.param_decl's type numbers are not MAVLink's MAV_PARAM_TYPE")
PARAM_ID_MAX_CHARS = param_decl.PARAM_ID_MAX_CHARS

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


def _direct(name: str, param_type: int, default: float, lo: float, hi: float, units: str, group: str,
            consumer: str, description: str, values: str = "", reboot: bool = False) -> ParamDef:
    return ParamDef(name, param_type, default, lo, hi, units, description, group, values, reboot, consumer)


#: Parameters no config field declares: settings of the vehicle as a whole (identity, follower choice,
#: compass, failsafes, fence, arming), each read by the module ``consumer`` names. They are declared here,
#: in one list, rather than in those modules: the vehicle and the runtime hold no config dataclass these
#: could sit beside, and a test (tests/test_param_consumers.py) proves each is read by the module named.
DIRECT_PARAMS: tuple[ParamDef, ...] = (
    _direct("SYSID_THISMAV", INT16, 1, 1, 255, "", "system", "companion.runtime",
            "MAVLink system id of this vehicle. Takes effect when the companion restarts.", reboot=True),
    _direct("NAV_FOLLOWER", INT8, 0, 0, 3, "", "navigation", "companion.vehicle",
            "Which follower drives AUTO, RTL and GUIDED legs: 0 ours (cross-track PID on the Kalman pose, braking "
            "stops, pivots), 1 the paper's published method (moving average of raw fixes, eq. 6-11), kept as a "
            "baseline, 2 PX4's pure pursuit (PP_*, RD_*, RO_*, NAV_ACC_RAD), 3 ArduPilot's L1 with Rover's "
            "pivots (NAVL1_*, WP_PIVOT_RATE, ATC_STR_*, ATC_DECEL_MAX); the peers steer on the same Kalman pose. "
            "A change takes effect at the next leg start (a driving mode restarts its leg at once).",
            values="0:Companion,1:Paper,2:Pure pursuit (PX4),3:L1 (ArduPilot)"),
    _direct("COMPASS_DEC", REAL32, 0.0, -math.pi, math.pi, "rad", "compass", "companion.runtime",
            "Magnetic declination (east positive), added to the compass heading to give true heading. "
            "Radians, as in ArduPilot. With COMPASS_AUTODEC 1 the companion sets it from the position "
            "(companion.nav.declination)."),
    _direct("COMPASS_AUTODEC", INT8, 1, 0, 1, "", "compass", "companion.runtime",
            "Automatic declination, as ArduPilot's: 1 sets COMPASS_DEC from the first good GPS fix by the World "
            "Magnetic Model (WMM2025), and again when the rover is more than 10 km from where it was last set "
            "(said by STATUSTEXT; set in RAM, not saved, as ArduPilot's); 0 keeps the COMPASS_DEC the user set.",
            values="0:Disabled,1:Enabled"),
    _direct("COMPASS_OFS_X", REAL32, 0.0, -400.0, 400.0, "mGauss", "compass", "companion.io.mpu9255",
            "IMU compass hard-iron offset, body X (forward, right, down), added to the raw field before "
            "the soft-iron matrix, as ArduPilot's (10 mGauss = 1 uT). Set by a compass calibration."),
    _direct("COMPASS_OFS_Y", REAL32, 0.0, -400.0, 400.0, "mGauss", "compass", "companion.io.mpu9255",
            "IMU compass hard-iron offset, body Y (forward, right, down), added to the raw field before "
            "the soft-iron matrix, as ArduPilot's (10 mGauss = 1 uT). Set by a compass calibration."),
    _direct("COMPASS_OFS_Z", REAL32, 0.0, -400.0, 400.0, "mGauss", "compass", "companion.io.mpu9255",
            "IMU compass hard-iron offset, body Z (forward, right, down), added to the raw field before "
            "the soft-iron matrix, as ArduPilot's (10 mGauss = 1 uT). Set by a compass calibration."),
    _direct("COMPASS_DIA_X", REAL32, 1.0, 0.0, 3.0, "", "compass", "companion.io.mpu9255",
            "IMU compass soft-iron matrix, diagonal XX (0 reads as 1, as ArduPilot's)."),
    _direct("COMPASS_DIA_Y", REAL32, 1.0, 0.0, 3.0, "", "compass", "companion.io.mpu9255",
            "IMU compass soft-iron matrix, diagonal YY (0 reads as 1, as ArduPilot's)."),
    _direct("COMPASS_DIA_Z", REAL32, 1.0, 0.0, 3.0, "", "compass", "companion.io.mpu9255",
            "IMU compass soft-iron matrix, diagonal ZZ (0 reads as 1, as ArduPilot's)."),
    _direct("COMPASS_ODI_X", REAL32, 0.0, -1.0, 1.0, "", "compass", "companion.io.mpu9255",
            "IMU compass soft-iron matrix, off-diagonal XY (and its mirror), as ArduPilot's."),
    _direct("COMPASS_ODI_Y", REAL32, 0.0, -1.0, 1.0, "", "compass", "companion.io.mpu9255",
            "IMU compass soft-iron matrix, off-diagonal XZ (and its mirror), as ArduPilot's."),
    _direct("COMPASS_ODI_Z", REAL32, 0.0, -1.0, 1.0, "", "compass", "companion.io.mpu9255",
            "IMU compass soft-iron matrix, off-diagonal YZ (and its mirror), as ArduPilot's."),
    _direct("INS_ACCOFFS_X", REAL32, 0.0, -3.5, 3.5, "m/s/s", "ins", "companion.io.mpu9255",
            "IMU accelerometer offset, body X (forward, right, down), subtracted before the scale, as "
            "ArduPilot's. Set by the accelerometer calibration (MAV_CMD_PREFLIGHT_CALIBRATION param5 1 or 4)."),
    _direct("INS_ACCOFFS_Y", REAL32, 0.0, -3.5, 3.5, "m/s/s", "ins", "companion.io.mpu9255",
            "IMU accelerometer offset, body Y (forward, right, down), subtracted before the scale, as "
            "ArduPilot's. Set by the accelerometer calibration (MAV_CMD_PREFLIGHT_CALIBRATION param5 1 or 4)."),
    _direct("INS_ACCOFFS_Z", REAL32, 0.0, -3.5, 3.5, "m/s/s", "ins", "companion.io.mpu9255",
            "IMU accelerometer offset, body Z (forward, right, down), subtracted before the scale, as "
            "ArduPilot's. Set by the accelerometer calibration (MAV_CMD_PREFLIGHT_CALIBRATION param5 1 or 4)."),
    _direct("INS_ACCSCAL_X", REAL32, 1.0, 0.8, 1.2, "", "ins", "companion.io.mpu9255",
            "IMU accelerometer scale, body X, applied after the offset, as ArduPilot's (0 reads as 1). Set by "
            "the six-position accelerometer calibration (MAV_CMD_PREFLIGHT_CALIBRATION param5 1)."),
    _direct("INS_ACCSCAL_Y", REAL32, 1.0, 0.8, 1.2, "", "ins", "companion.io.mpu9255",
            "IMU accelerometer scale, body Y, applied after the offset, as ArduPilot's (0 reads as 1). Set by "
            "the six-position accelerometer calibration (MAV_CMD_PREFLIGHT_CALIBRATION param5 1)."),
    _direct("INS_ACCSCAL_Z", REAL32, 1.0, 0.8, 1.2, "", "ins", "companion.io.mpu9255",
            "IMU accelerometer scale, body Z, applied after the offset, as ArduPilot's (0 reads as 1). Set by "
            "the six-position accelerometer calibration (MAV_CMD_PREFLIGHT_CALIBRATION param5 1)."),
    _direct("AHRS_TRIM_X", REAL32, 0.0, -0.1745, 0.1745, "rad", "ahrs", "companion.io.mpu9255",
            "The IMU board's roll on the rover (right side down positive), turned out of every sample, as "
            "ArduPilot's. Set by the level calibration (param5 2) or the six-position one."),
    _direct("AHRS_TRIM_Y", REAL32, 0.0, -0.1745, 0.1745, "rad", "ahrs", "companion.io.mpu9255",
            "The IMU board's pitch on the rover (nose up positive), turned out of every sample, as ArduPilot's. "
            "Set by the level calibration (param5 2) or the six-position one."),
    _direct("AHRS_ORIENTATION", INT8, 0, 0, 43, "", "ahrs", "companion.runtime",
            "How the IMU board is mounted on the rover, as ArduPilot's (QGC: Sensors, Autopilot Orientation): the "
            "rotation from the board's axes to the rover's (Yaw90: its arrow points right; Roll180: upside down), "
            "applied to the gyro, accelerometer and compass before the calibrations and the AHRS. Takes effect "
            "at once, but not while armed or calibrating (then at the disarm or the calibration's end). The "
            "calibrations are in the rover's axes: calibrate again after a change.",
            values=ORIENTATION_VALUES),
    _direct("COMPASS_MOT_TYPE", INT8, 0, 0, 1, "", "compass", "companion.nav.compass_mot",
            "IMU compass motor interference compensation, as ArduPilot's: 0 off, 1 by throttle (COMPASS_MOT times "
            "the mean of the two motors' duties, added to the corrected field). COMPASS_PMOT_EN 1 takes precedence. "
            "Set by the compass/motor calibration (MAV_CMD_PREFLIGHT_CALIBRATION param6 1).",
            values="0:Disabled,1:Use Throttle"),
    *(_direct(f"COMPASS_MOT_{a}", REAL32, 0.0, -1000.0, 1000.0, "mGauss", "compass", "companion.nav.compass_mot",
              f"IMU compass motor interference at full throttle, body {a}: multiplied by the throttle (the mean "
              "duty, -1..1) and added to the corrected field, as ArduPilot's (COMPASS_MOT_TYPE 1).")
      for a in "XYZ"),
    _direct("COMPASS_PMOT_EN", INT8, 0, 0, 1, "", "compass", "companion.nav.compass_mot",
            "Per-motor compass interference compensation (ArduPilot's Compass_PerMotor, with a signed, linear "
            "duty: the motors reverse in pivots): COMPASS_PMOT1 times the left duty plus COMPASS_PMOT2 times the "
            "right, added to the corrected field instead of COMPASS_MOT's. Set by the compass/motor calibration.",
            values="0:Disabled,1:Enabled"),
    *(_direct(f"COMPASS_PMOT{m}_{a}", REAL32, 0.0, -1000.0, 1000.0, "mGauss", "compass",
              "companion.nav.compass_mot",
              f"IMU compass interference of the {side} motor at full forward duty, body {a} (negated: added to "
              "the corrected field, times the motor's signed duty).")
      for m, side in ((1, "left"), (2, "right")) for a in "XYZ"),
    _direct("GPS_AUTO_CONFIG", INT8, 1, 0, 1, "", "gps", "companion.runtime",
            "Configure a u-blox receiver at start, as ArduPilot's: on a UART find its baud (the gps URL's, then "
            "ArduPilot's list 115200, 4800, 19200, 38400, 57600, 230400, 460800, 9600, 1.2 s each, until a valid "
            "UBX or NMEA frame is read; none at any: a pre-arm failure), detect it (MON-VER), then NAV-PVT (u-blox "
            "7 and later) or NAV-POSLLH/VELNED/SOL/DOP (u-blox 6) at GPS_RATE_MS, NMEA off, SBAS as GPS_SBAS_MODE, "
            "and on a ZED-F9P RTCM3 input (CFG-VALSET), each acknowledged or said in a STATUSTEXT; in RAM at every "
            "start (and saved to flash with GPS_SAVE_CFG 1). 0 sends the receiver nothing and keeps the gps URL's "
            "baud (one set up by hand). ArduPilot's 2 (DroneCAN as "
            "well) is not offered. Takes effect when the companion restarts.",
            values="0:Disabled,1:Enabled", reboot=True),
    _direct("GPS_RATE_MS", INT16, 200, 50, 200, "ms", "gps", "companion.runtime",
            "The measurement period GPS_AUTO_CONFIG gives a u-blox receiver (CFG-RATE, or CFG-RATE-MEAS on a "
            "u-blox 9), as ArduPilot's: 200 is 5 Hz, 100 10 Hz (a NEO-6M refuses under 200, which is said). "
            "Takes effect when the companion restarts.", reboot=True),
    _direct("GPS_SBAS_MODE", INT8, 1, 0, 2, "", "gps", "companion.runtime",
            "SBAS on a u-blox 6/7/M8 that GPS_AUTO_CONFIG configures (CFG-SBAS): 1 on with ranging and "
            "corrections (ours by default; ArduPilot's default is 2), 0 off, 2 left as the receiver has it. A "
            "u-blox 9 keeps its own. Takes effect when the companion restarts.",
            values="0:Disabled,1:Enabled,2:NoChange", reboot=True),
    _direct("GPS_UBX_BAUD", INT32, 0, 0, 460800, "", "gps", "companion.runtime",
            "0 (default): the receiver stays at the baud GPS_AUTO_CONFIG's search found it at. A baud (115200): a "
            "u-blox on a UART found at another baud is moved to it first (CFG-PRT, acknowledged at the old baud), "
            "and the port follows, as ArduPilot moves its u-blox; said ('GPS: ... moved to 115200 baud'). Takes "
            "effect when the companion restarts.", values="0:Keep,38400:38400,57600:57600,115200:115200,"
            "230400:230400", reboot=True),
    _direct("GPS_SAVE_CFG", INT8, 0, 0, 1, "", "gps", "companion.runtime",
            "1: after configuring a u-blox receiver (GPS_AUTO_CONFIG), save its whole configuration to its "
            "battery-backed RAM and flash (CFG-CFG, acknowledged or said), so it starts configured even without "
            "the companion. 0 (default): RAM only, made again at every start. ArduPilot's 2 (save when needed) "
            "is not offered. Takes effect when the companion restarts.",
            values="0:Do not save,1:Save", reboot=True),
    _direct("ARMING_RTK", INT8, 0, 0, 2, "", "arming", "companion.vehicle",
            "Arming waits for an RTK solution (the receiver's own: GGA quality 5/4, NAV-PVT carrSoln 1/2): 0 not "
            "required, 1 RTK float or fixed, 2 RTK fixed (\"PreArm: GPS not RTK fixed (ARMING_RTK 2)\"). Checked at "
            "arming only; a fix that degrades while driving is weighted by its solution (the estimator).",
            values="0:Not required,1:RTK float or fixed,2:RTK fixed"),
    _direct("FS_ACTION", INT8, 2, 0, 2, "", "failsafe", "companion.vehicle",
            "What the vehicle does on a failsafe event.", values="0:Nothing,1:RTL,2:Hold"),
    _direct("FS_TIMEOUT", REAL32, 1.5, 1.0, 100.0, "s", "failsafe", "companion.gps_health",
            "GPS lost or degraded: with no good fix (valid, HDOP within FS_GPS_HDOP, accepted by the estimator) "
            "for this long the GPS counts as lost and the rover drives on its estimate (FS_DR_TIMEOUT); after a "
            "hold, good fixes must come this long before it drives again. A lost base link holds at once (the "
            "base's own watchdog stops it in 0.5 s)."),
    _direct("FS_DR_TIMEOUT", REAL32, 12.0, 0.0, 120.0, "s", "failsafe", "companion.gps_health",
            "Dead reckoning: how long after the last good fix the rover may drive on its estimate before the GPS "
            "failsafe holds it (whatever FS_ACTION: RTL needs a position). 12 s rides through the NEO-6M's "
            "2-10 s dropouts; 0 holds as soon as the GPS counts as lost (docs/safety.md)."),
    _direct("FS_GPS_RESUME", INT8, 1, 0, 1, "", "failsafe", "companion.vehicle",
            "When the GPS is back after its failsafe held the rover: 1 resumes the mode it held (AUTO goes on "
            "with the mission), 0 holds until the operator selects a mode. Only if nobody changed the mode "
            "meanwhile.", values="0:Wait for the operator,1:Resume"),
    _direct("FS_GPS_HDOP", INT16, 500, 100, 9999, "", "failsafe", "companion.gps_health",
            "HDOP x 100 over which a fix is not used: it counts as no fix for the GPS failsafe."),
    _direct("FS_GPS_GLITCH", INT8, 5, 1, 100, "", "failsafe", "companion.gps_health",
            "This many fixes in a row rejected by the estimator's gate (EST_GATE_CHI2) and the GPS counts as "
            "degraded: the rover drives on its estimate (FS_DR_TIMEOUT)."),
    _direct("FS_EST_SIGMA", REAL32, 2.0, 0.1, 100.0, "m", "failsafe", "companion.gps_health",
            "The estimate's position sigma over which the GPS failsafe holds at once, whatever the time since "
            "the last good fix."),
    _direct("GPS_HDOP_GOOD", INT16, 140, 100, 900, "", "arming", "companion.gps_health",
            "HDOP x 100 a fix must be within to arm (the pre-arm check), as ArduPilot's."),
    _direct("FS_GCS_ENABLE", INT8, 0, 0, 2, "", "failsafe", "companion.vehicle",
            "Take FS_ACTION (armed, not in HOLD or RTL) when no ground station heartbeat arrives for "
            "FS_GCS_TIMEOUT; 2 lets a mission in AUTO go on and only reports it. When heartbeats return the "
            "failsafe clears and the mode stays: select AUTO again to resume.",
            values="0:Disabled,1:Enabled,2:Enabled Continue with Mission in Auto"),
    _direct("FS_GCS_TIMEOUT", REAL32, 5.0, 2.0, 120.0, "s", "failsafe", "companion.vehicle",
            "Time without a ground station heartbeat before the GCS failsafe triggers."),
    _direct("FENCE_ENABLE", INT8, 0, 0, 1, "", "fence", "companion.vehicle",
            "Enforce the uploaded geofence (inclusion and exclusion polygons and circles): arming is refused "
            "outside it, and leaving it in AUTO or GUIDED takes FENCE_ACTION.",
            values="0:Disabled,1:Enabled"),
    _direct("FENCE_ACTION", INT8, 2, 0, 2, "", "fence", "companion.vehicle",
            "What the rover does when it leaves the fence in AUTO or GUIDED (MANUAL is left to the driver). "
            "Hold is the default: RTL drives a straight leg home, which may cross an exclusion area.",
            values="0:Report only,1:RTL,2:Hold"),
    _direct("OA_TYPE", INT8, 0, 0, 2, "", "fence", "companion.vehicle",
            "Planning around zones: 2 (Dijkstra, ArduPilot's name) replaces a leg of AUTO, RTL or GUIDED that would "
            "enter an exclusion zone or leave the inclusion fence by the shortest path around the zones inflated "
            "by OA_MARGIN_MAX (FENCE_ENABLE must be 1); a leg with no such path is refused at arming, or holds "
            "the rover when the fence changes while driving. 0 drives straight legs and refuses a mission whose "
            "legs cross the fence. ArduPilot's 1 (BendyRuler) is not offered and acts as 0.",
            values="0:Disabled,2:Dijkstra"),
    _direct("OA_MARGIN_MAX", REAL32, 5.0, 0.0, 100.0, "m", "fence", "companion.vehicle",
            "With OA_TYPE 2: how far the planned path keeps from every zone's edge (the zones are inflated by "
            "this much). A waypoint inside the margin is still reached, straight from or to the path."),
    _direct("BATT_LOW_VOLT", REAL32, 0.0, 0.0, 100.0, "V", "battery", "companion.battery",
            "Battery voltage (BASE_STATUS) below which, for BATT_LOW_TIMER while armed, the low-battery failsafe "
            "takes BATT_FS_LOW_ACT; arming is refused below it. 0 disables it (ArduPilot Rover's default). "
            "SYS_STATUS calls the battery unhealthy below it."),
    _direct("BATT_CRT_VOLT", REAL32, 0.0, 0.0, 100.0, "V", "battery", "companion.battery",
            "Battery voltage below which, for BATT_LOW_TIMER while armed, the critical-battery failsafe takes "
            "BATT_FS_CRT_ACT; arming is refused below it. 0 disables it."),
    _direct("BATT_LOW_TIMER", INT32, 10, 0, 120, "s", "battery", "companion.battery",
            "How long the voltage must stay below BATT_LOW_VOLT or BATT_CRT_VOLT before the failsafe triggers "
            "(a motor start's sag does not). 0 disables the voltage failsafes."),
    _direct("BATT_FS_LOW_ACT", INT8, 0, 0, 2, "", "battery", "companion.vehicle",
            "What the rover does when the battery failsafe reaches low. Battery failsafes stay until restart. "
            "ArduPilot's 3-5 (SmartRTL, Terminate) are not offered.",
            values="0:None,1:RTL,2:Hold"),
    _direct("BATT_FS_CRT_ACT", INT8, 0, 0, 2, "", "battery", "companion.vehicle",
            "What the rover does when the battery failsafe reaches critical.",
            values="0:None,1:RTL,2:Hold"),
    _direct("ARMING_CHECK", INT32, 1, 0, 1, "", "arming", "companion.vehicle",
            "Pre-arm checks (GPS fix, base link, valid mission): 1 runs them all, 0 skips them. Arming is "
            "refused while the base's hardware e-stop input is active, even with 0 or a force-arm; an accepted "
            "arm clears the base's kill latch (docs/safety.md). Bits other than 'all' are not supported.",
            values="0:Disabled,1:All"),
    _direct("RTL_TARGET", INT8, 0, 0, 3, "", "failsafe", "companion.vehicle",
            "Where RTL drives (the mode, and every failsafe whose action is RTL): 0 the nearest of home and the "
            "rally points (ArduPilot Rover's RTL with RALLY_INCL_HOME 1), 1 home only, 2 the nearest rally point "
            "(home when none is stored: ArduPilot's RALLY_INCL_HOME 0), 3 the previous goal, the mission waypoint "
            "or go-to point the rover reached last (the URC abort; home before any). Read when RTL starts.",
            values="0:Nearest rally point or home,1:Home,2:Nearest rally point,3:Previous goal"),
)


def _aux_servo_params(channel: int, pin: str) -> tuple[ParamDef, ...]:
    """SERVOn_MIN / _MAX / _TRIM of one of the base's auxiliary servo outputs (ArduPilot's names and defaults)."""
    return (
        _direct(f"SERVO{channel}_MIN", INT16, 1100, 500, 2500, "PWM", "outputs", "companion.outputs",
                f"Lowest pulse width DO_SET_SERVO and DO_REPEAT_SERVO may set on servo {channel} (the base's {pin}); "
                "a request below it is refused, not clamped."),
        _direct(f"SERVO{channel}_MAX", INT16, 1900, 500, 2500, "PWM", "outputs", "companion.outputs",
                f"Highest pulse width DO_SET_SERVO and DO_REPEAT_SERVO may set on servo {channel}; a request above "
                "it is refused."),
        _direct(f"SERVO{channel}_TRIM", INT16, 1500, 500, 2500, "PWM", "outputs", "companion.outputs",
                f"Servo {channel}'s rest position: DO_REPEAT_SERVO cycles between its PWM and this, and ends here. "
                "The servo has no pulses at all until a command sets one, and none after a kill."),
    )


DIRECT_PARAMS += _aux_servo_params(5, "D46") + _aux_servo_params(6, "D45") + _aux_servo_params(7, "D44")

#: The configs the vehicle builds from parameters, and the parameters each one's fields declare.
CONFIG_TYPES: tuple[type, ...] = (FollowerConfig, EstimatorConfig, PurePursuitConfig, L1Config, LoiterConfig)

# The protocol's index order, which ground stations see (the order of the table before the declarations
# moved beside their configs). Only the order lives here: a declaration missing from it, or a name here
# that nothing declares, stops the import. Append new parameters at the end of their group only when no
# ground station caches by index across versions (QGC and MAVProxy do not).
_INDEX_ORDER = (
    "SYSID_THISMAV",
    "CRUISE_SPEED", "WP_SPEED", "WP_RADIUS", "WP_PIVOT_ANGLE", "CORNER_RATE", "NAV_FOLLOWER",
    "CORNER_TYPE", "CORNER_FF", "ATC_TURN_MAX_G",
    "XTRK_P", "XTRK_I", "XTRK_D", "XTRK_IMAX", "XTRK_I_BAND", "XTRK_OUT_MAX", "XTRK_APPR_ANG", "XTRK_SCHED_MAX",
    "XTRK_RATE_TAU",
    "MOT_THR_MIN", "MOT_THR_MAX", "MOT_FULL_SPEED", "BRAKE_DECEL", "STOP_LEAD", "SETTLE_SPEED", "SETTLE_TIMEOUT",
    "PIVOT_P", "PIVOT_DUTY_MIN", "PIVOT_DUTY_MAX", "PIVOT_DONE_ANG", "PIVOT_LEAD",
    "PP_LOOKAHD_GAIN", "PP_LOOKAHD_MIN", "PP_LOOKAHD_MAX", "NAV_ACC_RAD", "RD_TRANS_DRV_TRN", "RD_TRANS_TRN_DRV",
    "RO_YAW_P", "RO_YAW_RATE_LIM", "RO_DECEL_LIM", "RO_JERK_LIM", "RD_WHEEL_TRACK",
    "NAVL1_PERIOD", "NAVL1_DAMPING", "NAVL1_XTRACK_I", "WP_PIVOT_RATE", "ATC_STR_ANG_P", "ATC_STR_RAT_FF",
    "ATC_DECEL_MAX",
    "GPS_POS_SIGMA", "GPS_VEL_SIGMA", "GPS_LATENCY", "EST_DRIFT_PSD", "EST_ACCEL_PSD", "EST_GATE_CHI2",
    "EST_REACQ_TIME", "EST_REACQ_DIST", "EST_NHC_ENABLE", "EST_NHC_HDG_SIG", "EST_NHC_SLIP", "EST_HDG_BIAS_TAU",
    "EST_HDG_MIN_SPD", "EST_HDG_MAX_YAW", "EST_DR_SPD_SIG",
    "COMPASS_DEC", "COMPASS_AUTODEC", "COMPASS_OFS_X", "COMPASS_OFS_Y", "COMPASS_OFS_Z", "COMPASS_DIA_X",
    "COMPASS_DIA_Y", "COMPASS_DIA_Z", "COMPASS_ODI_X", "COMPASS_ODI_Y", "COMPASS_ODI_Z",
    "INS_ACCOFFS_X", "INS_ACCOFFS_Y", "INS_ACCOFFS_Z", "INS_ACCSCAL_X", "INS_ACCSCAL_Y", "INS_ACCSCAL_Z",
    "AHRS_TRIM_X", "AHRS_TRIM_Y", "AHRS_ORIENTATION",
    "COMPASS_MOT_TYPE", "COMPASS_MOT_X", "COMPASS_MOT_Y", "COMPASS_MOT_Z", "COMPASS_PMOT_EN",
    "COMPASS_PMOT1_X", "COMPASS_PMOT1_Y", "COMPASS_PMOT1_Z", "COMPASS_PMOT2_X", "COMPASS_PMOT2_Y", "COMPASS_PMOT2_Z",
    "FS_ACTION", "FS_TIMEOUT", "FS_GCS_ENABLE", "FS_GCS_TIMEOUT", "FENCE_ENABLE", "FENCE_ACTION",
    "OA_TYPE", "OA_MARGIN_MAX",
    "FS_DR_TIMEOUT", "FS_GPS_RESUME", "FS_GPS_HDOP", "FS_GPS_GLITCH", "FS_EST_SIGMA", "GPS_HDOP_GOOD",
    "BATT_LOW_VOLT", "BATT_CRT_VOLT", "BATT_LOW_TIMER", "BATT_FS_LOW_ACT", "BATT_FS_CRT_ACT", "ARMING_CHECK",
    "ARMING_RTK",
    "RTL_TARGET",
    "LOIT_WAITS", "LOIT_TYPE", "LOIT_RADIUS", "LOIT_SPEED_GAIN", "LOIT_DR_TAU",
    "SERVO5_MIN", "SERVO5_MAX", "SERVO5_TRIM", "SERVO6_MIN", "SERVO6_MAX", "SERVO6_TRIM",
    "SERVO7_MIN", "SERVO7_MAX", "SERVO7_TRIM",
    "GPS_AUTO_CONFIG", "GPS_RATE_MS", "GPS_SBAS_MODE", "GPS_SAVE_CFG", "GPS_UBX_BAUD",
    "EST_REST_SIG",
    "CORNER_CUT",
)


def _ordered_defs(declared: Iterable[ParamDef], order: Iterable[str]) -> tuple[ParamDef, ...]:
    by_name: dict[str, ParamDef] = {}
    for d in declared:
        if d.name in by_name:
            raise RuntimeError(f"parameter {d.name} is declared twice")
        by_name[d.name] = d
    names = list(order)
    if len(set(names)) != len(names) or set(names) != set(by_name):
        raise RuntimeError(f"the index order and the declarations differ: {sorted(set(names) ^ set(by_name))}")
    return tuple(by_name[n] for n in names)


#: Parameters each config's fields declare (its "from parameters" mapping reads exactly these).
CONFIG_PARAMS: dict[type, frozenset[str]] = {
    t: frozenset(d.name for d in declared_defs(t)) for t in CONFIG_TYPES
}
PARAM_DEFS: tuple[ParamDef, ...] = _ordered_defs(
    (*(d for t in CONFIG_TYPES for d in declared_defs(t)), *DIRECT_PARAMS), _INDEX_ORDER)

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
FOLLOWER_PARAMS = CONFIG_PARAMS[FollowerConfig]
#: Parameters that ``build_legs`` bakes into the legs: rebuild the legs when one changes.
LEG_PARAMS = frozenset(
    p.name for path, decl in declared_fields(FollowerConfig) if path[0] in LEG_CONFIG_FIELDS for p in decl.params
)
#: Parameters ``estimator_config_from`` reads.
ESTIMATOR_PARAMS = CONFIG_PARAMS[EstimatorConfig]


# ---------------------------------------------------------------------------------------------
# Values


class ParamError(ValueError):
    """A value or name refused; ``error`` is the MAV_PARAM_ERROR code to report."""

    def __init__(self, message: str, error: int) -> None:
        super().__init__(message)
        self.error = error


_fmt = fmt_number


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
    the shortest decimal of the float32 (so 0.45 stays 0.45, not 0.44999998807907104), and a bound of the
    range as the bound itself (COMPASS_DEC's pi reaches us as float32 3.1415927, above the double pi)."""
    if defn.is_integer or not math.isfinite(wire_value):
        return float(wire_value)
    for bound in (defn.min_value, defn.max_value):
        if np.float32(wire_value) == np.float32(bound):
            return bound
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
        self._ram_only: dict[str, float] = {}  # name -> the value its file keeps (set without saving)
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

    def get(self, name: str, default: float | None = None) -> float | None:  # type: ignore[override]
        # Mapping's get goes through __getitem__ and a KeyError; the vehicle reads a dozen values a cycle.
        i = _BY_NAME.get(name)
        return default if i is None else self._values[i]

    def __contains__(self, name: object) -> bool:
        return name in _BY_NAME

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

    def set(self, name: str, value: float, persist: bool = True) -> ParamChanged | None:
        """Set one value; returns the change, or None when the value was already that. Raises
        ParamError (unknown name, bad value) and then changes nothing. ``persist`` False: in effect, but the
        parameter file keeps the value it had (ArduPilot's ``set`` without ``save``), until a persistent set."""
        defn = self._def(name)
        v = check_value(defn, value)
        i = _BY_NAME[name]
        old = self._values[i]
        if persist:
            self._ram_only.pop(name, None)
        elif name not in self._ram_only and v != old:
            self._ram_only[name] = old
        if v == old:
            return None
        self._values[i] = v
        self.version += 1
        return ParamChanged(name, old, v)

    def non_default(self) -> dict[str, float]:
        return {d.name: v for d, v, dv in zip(self.defs, self._values, self._defaults, strict=True) if v != dv}

    def persistent_non_default(self) -> dict[str, float]:
        """What the parameter file holds: ``non_default`` with the values set without saving replaced by those
        they replaced."""
        out = {}
        for d, v, dv in zip(self.defs, self._values, self._defaults, strict=True):
            kept = self._ram_only.get(d.name, v)
            if kept != dv:
                out[d.name] = kept
        return out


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
    """The follower's config for these values (missing names read as defaults), from the parameters its
    fields declare. Fields no parameter covers keep ``base``'s value."""
    return config_from(FollowerConfig, lambda name: _get(params, name), base)


def estimator_config_from(params: Mapping[str, float], base: EstimatorConfig | None = None) -> EstimatorConfig:
    """The estimator's config for these values (missing names read as defaults)."""
    return config_from(EstimatorConfig, lambda name: _get(params, name), base)


def board_orientation(params: Mapping[str, float]) -> Rotation:
    """AHRS_ORIENTATION as the rotation it names (companion.nav.board_orientation)."""
    return Rotation(int(_get(params, "AHRS_ORIENTATION")))


def compass_declination_deg(params: Mapping[str, float]) -> float:
    """COMPASS_DEC (radians, as ArduPilot) in degrees, for the compass reader."""
    return math.degrees(_get(params, "COMPASS_DEC"))


def param_values_from_configs(follower: FollowerConfig | None = None,
                              estimator: EstimatorConfig | None = None) -> dict[str, float]:
    """The parameter values that give these configs (the inverse of the two functions above), e.g.
    as ``Params(defaults=...)`` for a simulated receiver. WP_SPEED is 0 (the speed is CRUISE_SPEED)."""
    out: dict[str, float] = {}
    for config in (follower, estimator):
        if config is not None:
            out.update(values_from_config(config))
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
        self._handed: dict[str, float | int] = {}  # the values of the last save handed to the port
        self._failures: list[tuple[tuple[str, ...], WriteFailed]] = []

    def load(self) -> LoadResult:
        """Never raises for bad content: a missing file is no values; a corrupt one (not JSON, no
        "params" object, another format or version) is no values, a warning, and the file moved
        aside to ``NAME.corrupt-<UTC time>`` so the next save does not destroy it;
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
        if doc.get("version", PARAM_FILE_VERSION) != PARAM_FILE_VERSION:
            return self._corrupt(f"has version {doc.get('version')!r}, not {PARAM_FILE_VERSION}")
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
        kept = self._storage.set_aside(self.path.name)
        moved = f"; it could not be kept aside ({kept.reason.value})" if isinstance(kept, WriteFailed) \
            else f"; it was moved to {kept}"
        message = f"parameter file {self.path.name} {why}: all parameters are at their defaults{moved}"
        log.warning("%s", message)
        return LoadResult({}, (message,))

    def save(self, params: Params) -> WriteFailed | None:
        """Write the non-default values atomically: None when they are on the disk, else why not
        (the file then holds the values of the last save that succeeded)."""
        out: dict[str, float | int] = {}
        for name, value in params.persistent_non_default().items():
            defn = find_def(name)
            assert defn is not None
            out[name] = int(value) if defn.is_integer else value
        doc = {"format": PARAM_FILE_FORMAT, "version": PARAM_FILE_VERSION, "params": out}
        changed = tuple(sorted(n for n in out.keys() | self._handed.keys() if out.get(n) != self._handed.get(n)))
        self._handed = out
        pending = self._storage.submit(self.path.name, json.dumps(doc, indent=2, sort_keys=True) + "\n")
        if pending.done:
            return pending.failed
        # A background port (the rover's): the result comes on a later pass (``take_failures``).
        pending.on_done = lambda done: None if done.failed is None else self._failures.append((changed, done.failed))
        return None

    def take_failures(self) -> list[tuple[tuple[str, ...], WriteFailed]]:
        """Saves refused after ``save`` had returned (a background port): the names that save
        changed, and why; once each."""
        failures, self._failures = self._failures, []
        return failures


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

    def set_local(self, name: str, value: float, save: bool = True) -> ParamOutput:
        """A change made on the vehicle (CLI, config, a calibration): applied, saved and broadcast like a
        PARAM_SET; ``save`` False keeps the value the file has (ArduPilot's ``set`` without ``save``:
        COMPASS_AUTODEC's declination), whatever is saved later. Raises ParamError for an unknown name or a bad
        value."""
        change = self.params.set(name, value, persist=save)
        return self._accepted(name, change, save)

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

    def _accepted(self, name: str, change: ParamChanged | None, save: bool = True) -> ParamOutput:
        texts: list[StatusText] = []
        if change is not None and self.save is not None and save:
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
