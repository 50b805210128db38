"""The compass/motor interference calibration ("compassmot"), started as Mission Planner starts it: the MAVLink side.

Owns MAV_CMD_PREFLIGHT_CALIBRATION with param6 = 1 (and every other param 0) for our rover, after ArduPilot's
Copter (``mavlink_compassmot``): answered ACCEPTED at once, "Starting calibration" and the compensation's
type said; COMPASSMOT_STATUS (177) at 2 Hz (throttle in tenths of a percent, current, interference in percent,
the throttle type's compensation so far in milligauss); at the end "Calibration successful" and the parameters
saved (``companion.nav.compass_mot.CompassMotFit.params``: COMPASS_MOT_TYPE 1, COMPASS_MOT_X/Y/Z,
COMPASS_PMOT_EN 1, COMPASS_PMOT1/2_X/Y/Z), or "Failed" and nothing changed, each with a second COMMAND_ACK
(ACCEPTED or FAILED), as ArduPilot answers the command when its loop ends.

Unlike Copter, where the pilot raises the throttle stick, the companion runs the motors itself, through
``PROFILE``: each motor alone at 25, 50 and 75 % forward, then back, then both together forward, each step
held ``STEP_S`` with the neutral between directions, the readings of a step taken from ``SETTLE_S`` after
its start (ArduPilot's per-motor calibration waits 0.5 s too). The rover must stand with its wheels off the
ground. The duty the runtime commands comes from ``duty``; the runtime sends it to the base with the motors
enabled while the vehicle stays disarmed (arming is refused meanwhile, as during the other calibrations).

Refused (``CompassMotRefusal``, with a STATUSTEXT): armed, no IMU running, moving (wheels on the ground, or
carried), another calibration running, the base link down or its kill latched. Stopped at once, motors
neutral, nothing saved (``CompassMotStop``): MAV_CMD_PREFLIGHT_CALIBRATION with all params 0 (cancel), a kill,
the IMU failing, the base link lost, or motion (the wheels touched the ground). A COMMAND_ACK from a ground
station (QGC's Next, Mission Planner's Finish; ArduPilot ends its loop on any) ends it early as ArduPilot
does: motors neutral, and what was measured saved if it fits (both motors run), else "Failed". Sans-IO:
each call returns a ``CompassMotOutput``.
"""

from __future__ import annotations

import enum
import math
from collections.abc import Sequence
from dataclasses import dataclass, field

from pymavlink.dialects.v20 import ardupilotmega as mavlink

from companion.io.mpu9255 import MagCalibration
from companion.nav.compass_mot import CompassMotFit

__all__ = ["PROFILE", "CompassMotOutput", "CompassMotRefusal", "CompassMotService", "CompassMotStop",
           "is_compassmot"]

LEVELS = (0.25, 0.5, 0.75)
PROFILE: tuple[tuple[float, float], ...] = (
    ((0.0, 0.0),)
    + tuple((d, 0.0) for d in LEVELS) + ((0.0, 0.0),) + tuple((-d, 0.0) for d in LEVELS) + ((0.0, 0.0),)
    + tuple((0.0, d) for d in LEVELS) + ((0.0, 0.0),) + tuple((0.0, -d) for d in LEVELS) + ((0.0, 0.0),)
    + tuple((d, d) for d in LEVELS) + ((0.0, 0.0),)
)
"""The (left, right) duty of each step."""
STEP_S = 1.5
SETTLE_S = 0.5
STATUS_EVERY_S = 0.5
EXPECTED_FIELD_UT = 50.0  # when the field with the motors off is not measured yet (the interference's base)


def is_compassmot(params: Sequence[float]) -> bool:
    """MAV_CMD_PREFLIGHT_CALIBRATION asking for the compass/motor calibration: param6 = 1, the rest 0."""
    return len(params) >= 7 and params[5] == 1.0 and all(p == 0.0 for i, p in enumerate(params) if i != 5)


class CompassMotRefusal(enum.Enum):
    ARMED = "armed"
    NO_IMU = "no_imu"
    MOVING = "moving"
    CALIBRATING = "calibrating"  # another calibration runs (or this one)
    NO_BASE = "no_base"  # the base link is down or its kill latched: the motors cannot run


class CompassMotStop(enum.Enum):
    DONE = "done"
    GCS_ACK = "gcs_ack"  # a COMMAND_ACK from a ground station (Mission Planner's Finish)
    CANCELLED = "cancelled"
    KILLED = "killed"
    IMU_FAILED = "imu_failed"
    BASE_LOST = "base_lost"
    MOVED = "moved"  # the rover moved: its wheels are on the ground


REFUSAL_TEXT = {  # a STATUSTEXT carries 50 characters
    CompassMotRefusal.ARMED: "Compassmot: disarm first",
    CompassMotRefusal.NO_IMU: "Compassmot: no IMU running",
    CompassMotRefusal.MOVING: "Compassmot: rover moving; lift wheels, hold still",
    CompassMotRefusal.CALIBRATING: "Compassmot: another calibration is running",
    CompassMotRefusal.NO_BASE: "Compassmot: base not connected or killed",
}
STOP_TEXT = {
    CompassMotStop.GCS_ACK: "Compassmot ended by the ground station",
    CompassMotStop.CANCELLED: "Compassmot cancelled",
    CompassMotStop.KILLED: "Compassmot stopped: kill",
    CompassMotStop.IMU_FAILED: "Compassmot stopped: IMU failed",
    CompassMotStop.BASE_LOST: "Compassmot stopped: base link lost",
    CompassMotStop.MOVED: "Compassmot stopped: rover moved (wheels down?)",
}


@dataclass
class CompassMotOutput:
    messages: list[tuple[int | None, mavlink.MAVLink_message]] = field(default_factory=list)  # (link, message)
    texts: list[tuple[int, str]] = field(default_factory=list)  # (severity, text) for every ground station
    params: dict[str, float] = field(default_factory=dict)  # to set and save
    stopped: CompassMotStop | None = None


class CompassMotService:
    def __init__(self) -> None:
        self.link: int | None = None
        self._started_s: float | None = None
        self._calibration = MagCalibration()
        self._duties: list[tuple[float, float]] = []
        self._fields: list[tuple[float, float, float]] = []
        self._next_status_s = 0.0
        self._fit: CompassMotFit | None = None
        self.last_stop: CompassMotStop | None = None

    @property
    def running(self) -> bool:
        return self._started_s is not None

    def command(self, link: int, now_s: float, *, armed: bool, imu_running: bool, moving: bool,
                other_calibration: bool, base_ready: bool,
                calibration: MagCalibration) -> tuple[int, CompassMotRefusal | None, CompassMotOutput]:
        """The command: its MAV_RESULT, the refusal (None when started) and what to say."""
        out = CompassMotOutput()
        refusal = None
        if armed:
            refusal = CompassMotRefusal.ARMED
        elif not imu_running:
            refusal = CompassMotRefusal.NO_IMU
        elif self.running or other_calibration:
            refusal = CompassMotRefusal.CALIBRATING
        elif moving:
            refusal = CompassMotRefusal.MOVING
        elif not base_ready:
            refusal = CompassMotRefusal.NO_BASE
        if refusal is not None:
            out.texts.append((mavlink.MAV_SEVERITY_CRITICAL, REFUSAL_TEXT[refusal]))
            return mavlink.MAV_RESULT_TEMPORARILY_REJECTED, refusal, out
        self.link = link
        self._started_s = now_s
        self._calibration = calibration
        self._duties, self._fields = [], []
        self._fit = None
        self._next_status_s = now_s
        self.last_stop = None
        out.texts += [(mavlink.MAV_SEVERITY_INFO, "Starting calibration"), (mavlink.MAV_SEVERITY_INFO, "Throttle"),
                      (mavlink.MAV_SEVERITY_INFO, f"Compassmot: wheels off ground; motors run "
                                                  f"{len(PROFILE) * STEP_S:.0f} s")]
        return mavlink.MAV_RESULT_ACCEPTED, None, out

    def duty(self, now_s: float) -> tuple[float, float] | None:
        """The (left, right) duty to command now; None when not running (the vehicle's own command stands)."""
        step = self._step(now_s)
        return None if step is None else PROFILE[step]

    def on_mag(self, raw_ut: tuple[float, float, float], now_s: float) -> None:
        """A raw compass reading (ASA-adjusted, uncalibrated) taken at ``now_s``."""
        step = self._step(now_s)
        if step is None or self._started_s is None:
            return
        if now_s - self._started_s - step * STEP_S < SETTLE_S:
            return  # the motors are still reaching the step's duty
        self._duties.append(PROFILE[step])
        self._fields.append(self._calibration.apply(raw_ut))

    def tick(self, now_s: float) -> CompassMotOutput:
        """COMPASSMOT_STATUS while running, and the end when the profile is over."""
        out = CompassMotOutput()
        if self._started_s is None:
            return out
        if now_s - self._started_s >= len(PROFILE) * STEP_S:
            return self._finish()
        if now_s >= self._next_status_s:
            self._next_status_s = now_s + STATUS_EVERY_S
            out.messages.append((self.link, self._status(now_s)))
        return out

    def stop(self, reason: CompassMotStop) -> CompassMotOutput:
        """Stop before the end: motors neutral, nothing saved, FAILED; but a ground station's COMMAND_ACK (QGC's
        Next, Mission Planner's Finish) ends it as ArduPilot's does, saving what was measured when the fit
        can be made (both motors run through their duties), else "Failed"."""
        out = CompassMotOutput()
        if self._started_s is None:
            return out
        if reason is CompassMotStop.GCS_ACK:
            out = self._finish()
            out.stopped = self.last_stop = reason
            out.texts.insert(0, (mavlink.MAV_SEVERITY_INFO, STOP_TEXT[reason]))
            return out
        self._started_s = None
        self.last_stop = out.stopped = reason
        out.texts.append((mavlink.MAV_SEVERITY_CRITICAL, STOP_TEXT[reason]))
        out.messages.append((self.link, self._ack(mavlink.MAV_RESULT_FAILED)))
        return out

    # ----- internals --------------------------------------------------------------------------------
    def _step(self, now_s: float) -> int | None:
        if self._started_s is None:
            return None
        k = int((now_s - self._started_s) // STEP_S)
        return k if 0 <= k < len(PROFILE) else None

    def _finish(self) -> CompassMotOutput:
        out = CompassMotOutput()
        self._started_s = None
        fit = CompassMotFit.from_samples(self._duties, self._fields)
        self.last_stop = out.stopped = CompassMotStop.DONE
        if fit is None:
            out.texts.append((mavlink.MAV_SEVERITY_NOTICE, "Failed"))
            out.messages.append((self.link, self._ack(mavlink.MAV_RESULT_FAILED)))
            return out
        self._fit = fit
        out.params.update(fit.params())
        out.messages.append((self.link, self._status_of(fit)))
        out.texts.append((mavlink.MAV_SEVERITY_INFO,
                          f"Motor interference {fit.interference_pct():.0f}% at full throttle"))
        out.texts.append((mavlink.MAV_SEVERITY_INFO, "Calibration successful"))
        out.messages.append((self.link, self._ack(mavlink.MAV_RESULT_ACCEPTED)))
        return out

    def _status(self, now_s: float) -> mavlink.MAVLink_message:
        duty = self.duty(now_s) or (0.0, 0.0)
        fit = CompassMotFit.from_samples(self._duties, self._fields) if len(self._duties) >= 20 else None
        if fit is None:
            return mavlink.MAVLink_compassmot_status_message(self._throttle_dpct(duty), 0.0, 0, 0.0, 0.0, 0.0)
        return self._status_of(fit, duty)

    def _status_of(self, fit: CompassMotFit, duty: tuple[float, float] = (0.0, 0.0)) -> mavlink.MAVLink_message:
        t = fit.throttle_ut
        pct = fit.interference_pct()
        return mavlink.MAVLink_compassmot_status_message(
            self._throttle_dpct(duty), 0.0, min(65535, int(round(pct))) if math.isfinite(pct) else 0,
            10.0 * t[0], 10.0 * t[1], 10.0 * t[2])

    @staticmethod
    def _throttle_dpct(duty: tuple[float, float]) -> int:
        return int(round(1000.0 * max(abs(duty[0]), abs(duty[1]))))

    @staticmethod
    def _ack(result: int) -> mavlink.MAVLink_message:
        return mavlink.MAVLink_command_ack_message(mavlink.MAV_CMD_PREFLIGHT_CALIBRATION, result)
