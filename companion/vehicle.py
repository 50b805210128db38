"""The vehicle state machine: modes, arming, failsafes, and which legs are being driven.

Owns what the rover is doing. It is sans-IO: fed sensor readings, base status and operator
requests with the time they happened, and asked once per control cycle for the motor outputs
(``step``). Every request returns a MAV_RESULT and, when refused, why; everything worth telling the
operator comes back as typed events (``Armed``, ``PrearmFailed``, ``RtlArrived`` ...), which the
ground-station edge (companion.mavlink.texts) words. Nothing here makes a sentence.

Modes are ArduPilot Rover's custom modes, so QGroundControl, MAVProxy and MAVSDK show and switch
them without plugins: MANUAL (teleoperation from MANUAL_CONTROL), HOLD, AUTO (the stored
mission), RTL (a straight leg to the nearest of home and the rally points) and GUIDED (go to a
point). The pose estimator runs in every mode; a leg follower is built when a driving mode starts
and thrown away when it ends. A geofence, when enabled, is checked in every step.
"""

from __future__ import annotations

import dataclasses
import enum
import math
from collections.abc import Mapping
from dataclasses import dataclass

from companion.battery import BatteryLevel, BatteryMonitor
from companion.commander import (
    ACCEPTED,
    DENIED,
    DRIVING_MODES,
    FAILED,
    TEMPORARILY_REJECTED,
    UNSUPPORTED,
    ArmConditions,
    ArmGuard,
    ArmState,
    ArmTrigger,
    Conditions,
    FailsafeAction,
    FailsafeKind,
    FlightMode,
    Guard,
    ModeDecision,
    ModeReason,
    ModeTrigger,
    arm_change,
    arm_refusal,
    failsafe_mode_change,
    mode_change,
    request_trigger,
)
from companion.gps_health import GpsChange, GpsHealth, GpsState, hdop_good_limit
from companion.io.mpu9255 import ImuFault
from companion.mission.items import (
    MAV_CMD_DO_CHANGE_SPEED,
    MAV_CMD_NAV_DELAY,
    MAV_CMD_NAV_WAYPOINT,
    Mission,
    MissionItem,
)
from companion.mission.runner import (
    S_PER_DAY,
    SPEED_DEFAULT,
    CurrentChanged,
    Cursor,
    HomeRequest,
    ItemReached,
    MemoryCursor,
    MissionRunner,
    Plan,
    RelayOutput,
    RunnerEvent,
    ServoOutput,
    Visit,
    delays_until_time_of_day,
    wait_s,
    waits,
)
from companion.nav.estimator import EstimatorConfig, Pose, PoseEstimator
from companion.nav.fence import Fence, FenceBreach
from companion.nav.fence_legs import LegCrossing, first_leg_crossing
from companion.nav.follower import Follower, FollowerConfig, FollowerOutput
from companion.nav.followers import FollowerKind, make_follower, retune
from companion.nav.geo import LocalFrame, haversine_m, opposite_deg
from companion.nav.loiter import KeeperState, PositionKeeper, loiter_config_from
from companion.nav.mixer import STOP, MotorCommand, Setpoint, Teleop, to_duty
from companion.nav.planner import OA_TYPE_DIJKSTRA, PlannedRoute, ZoneMap, plan_route
from companion.outputs import ALL_OFF, AuxOutputs, AuxOutputState, OutputRefusal
from companion.outputs_echo import EchoProblem, OutputsEcho
from companion.refusals import (
    BadPosition,
    EstopEngaged,
    GuardFailed,
    MissionCrossesFence,
    MissionStartRefused,
    NoPosition,
    NoSuchItem,
    PrearmRefused,
    Request,
    Result,
    SpeedImpossible,
    UnsupportedMode,
)
from companion.safety import BaseAction, BaseKillSource, KillRequest
from companion.status_light import GoalState

__all__ = ["ACCEPTED", "DENIED", "DRIVING_MODES", "FAILED", "TEMPORARILY_REJECTED", "UNSUPPORTED", "FlightMode",
           "ModeReason", "Result", "Vehicle"]  # the MAV_RESULT codes and modes are the commander's, re-exported

GPS_TIMEOUT_S = 2.0  # GPS healthy (pre-arm, SYS_STATUS): the latest fix valid and this fresh
HEADING_TIMEOUT_S = 2.0  # no heading (compass or IMU) for this long while driving: the heading failsafe holds
BASE_TIMEOUT_S = 1.0
MANUAL_TIMEOUT_S = 0.5  # teleoperation goes neutral when MANUAL_CONTROL stops arriving
GCS_FS_CONTINUE_IN_AUTO = 2  # FS_GCS_ENABLE: the GCS failsafe is only reported while AUTO drives


class PrearmProblem(enum.Enum):
    """Why arming is refused (ARMING_CHECK), in the order they are told."""

    NO_GPS_FIX = "no_gps_fix"
    GPS_NOT_FOUND = "gps_not_found"  # no fix, and the u-blox baud search heard no receiver at any baud
    GPS_DEGRADED = "gps_degraded"  # fixes arrive but the GPS health is not OK (companion.gps_health)
    GPS_HDOP_HIGH = "gps_hdop_high"  # the last fix's HDOP over GPS_HDOP_GOOD
    POSITION_NOT_SETTLED = "position_not_settled"
    NO_COMPASS = "no_compass"
    IMU_FAILED = "imu_failed"  # the configured IMU is missing, another part, or silent (PrearmFailed.imu_fault)
    IMU_STARTING = "imu_starting"  # measuring the gyro's offset at rest / the AHRS converging
    COMPASS_CALIBRATING = "compass_calibrating"  # an onboard compass calibration runs (as ArduPilot refuses)
    ACCEL_CALIBRATING = "accel_calibrating"  # QGC's accelerometer or level calibration runs (as ArduPilot refuses)
    NO_RTK = "no_rtk"  # ARMING_RTK 1: the last fix is neither RTK float nor fixed
    RTK_NOT_FIXED = "rtk_not_fixed"  # ARMING_RTK 2: the last fix is not RTK fixed
    BASE_LINK_DOWN = "base_link_down"
    ESTOP_ENGAGED = "estop_engaged"  # the base's hardware e-stop input
    NO_MISSION = "no_mission"  # AUTO with no mission that has a waypoint
    FENCE_BREACH = "fence_breach"  # outside the fence (the vehicle's fence_breach says where)
    BATTERY_LOW = "battery_low"  # below BATT_LOW_VOLT now (companion.battery)
    BATTERY_CRITICAL = "battery_critical"  # below BATT_CRT_VOLT now


@dataclass(frozen=True, slots=True)
class Armed:
    forced: bool  # the pre-arm checks were skipped (p2=2989)


@dataclass(frozen=True, slots=True)
class Disarmed:
    """Disarmed by the operator (ArmTrigger.DISARM) or because the base latched its kill (BASE_KILLED)."""

    trigger: ArmTrigger


@dataclass(frozen=True, slots=True)
class PrearmFailed:
    """An arm request refused by the pre-arm checks: every problem, and the breach for FENCE_BREACH."""

    problems: tuple[PrearmProblem, ...]
    breach: FenceBreach | None = None
    imu_fault: ImuFault | None = None  # for IMU_FAILED: what is wrong


@dataclass(frozen=True, slots=True)
class BaseLinkUp:
    """The base's BASE_STATUS arrives: for the first time, or again after the link was lost (``restored``)."""

    restored: bool = False


@dataclass(frozen=True, slots=True)
class EstopPressed:
    """The base's hardware e-stop input became active: the base kills the motors by itself."""


@dataclass(frozen=True, slots=True)
class MissionComplete:
    """AUTO stopped on the last waypoint."""


@dataclass(frozen=True, slots=True)
class LegsCrossFence:
    """The mission AUTO drove was replaced by one whose ``leg`` crosses the fence (FENCE_ENABLE): the rover holds."""

    leg: LegCrossing


@dataclass(frozen=True, slots=True)
class RtlTarget:
    """RTL drives to this rally point (from 1), nearer than home, or (RTL_TARGET 3) back to the previous
    goal: the mission item ``goal_seq`` reached last, or the last go-to point (``rally_index`` and ``goal_seq``
    None)."""

    rally_index: int | None
    goal_seq: int | None = None
    previous_goal: bool = False


@dataclass(frozen=True, slots=True)
class RtlArrived:
    """RTL arrived: home (None), the rally point (from 1), or the previous goal (``previous_goal``)."""

    rally_index: int | None
    goal_seq: int | None = None
    previous_goal: bool = False


class RtlDestination(enum.IntEnum):
    """RTL_TARGET: where RTL drives."""

    NEAREST_RALLY_OR_HOME = 0  # ArduPilot Rover's RTL (RALLY_INCL_HOME 1): the nearest of home and the rally points
    HOME = 1  # home only, whatever rally points are stored
    NEAREST_RALLY = 2  # the nearest rally point, home only when there is none (ArduPilot's RALLY_INCL_HOME 0)
    PREVIOUS_GOAL = 3  # back to the last goal reached (URC's abort), home before any


@dataclass(frozen=True, slots=True)
class PreviousGoal:
    """The last goal the rover arrived at: a mission item (``seq``) or a go-to point (``seq`` None)."""

    lat_deg: float
    lon_deg: float
    seq: int | None


@dataclass(frozen=True, slots=True)
class GoalArrived:
    """The rover is at a goal and the light flashes green: arrived (``state`` ARRIVED: the mission's last
    item or a go-to point, ``seq`` None) or held there by a waiting item (WAITING)."""

    state: GoalState
    seq: int | None


@dataclass(frozen=True, slots=True)
class DelayUntilUtc:
    """A NAV_DELAY (``seq``) holds the rover until a UTC time of day, ``delay_s`` from now; ``delay_s`` None:
    the time of day is not known yet (no GPS time), so it does not wait, as ArduPilot without a clock."""

    seq: int
    delay_s: float | None


@dataclass(frozen=True, slots=True)
class DrivingBack:
    """Waiting at a goal (LOIT_WAITS 1), the rover is ``dist_m`` from it by the position keeping's reckoning
    (companion.nav.loiter), more than LOIT_RADIUS: it drives back, the stern first when ``reverse``. ``seq``: the
    waiting mission item; None: GUIDED's go-to point."""

    seq: int | None
    dist_m: float
    reverse: bool


@dataclass(frozen=True, slots=True)
class GotoReached:
    """GUIDED arrived at the go-to point."""


@dataclass(frozen=True, slots=True)
class ModeChanged:
    mode: FlightMode
    reason: ModeReason


@dataclass(frozen=True, slots=True)
class FailsafeTriggered:
    """A failsafe fired: ``mode`` is the mode it switched to (None: only reported, the mode stays)."""

    kind: FailsafeKind
    mode: FlightMode | None
    breach: FenceBreach | None = None  # for FENCE_BREACH: which zone
    battery_v: float | None = None  # for BATTERY_LOW and BATTERY_CRITICAL: the voltage then
    gps: GpsChange | None = None  # for GPS_LOST: what was wrong, and for how long


@dataclass(frozen=True, slots=True)
class GpsDegraded:
    """The GPS is lost or degraded (``gps.problem``) while driving: the rover drives on its estimate, for at most
    ``gps.ride_s`` since the last good fix."""

    gps: GpsChange


@dataclass(frozen=True, slots=True)
class GpsRecovered:
    """Good fixes again after ``outage_s``. ``held``: the GPS failsafe had held the rover; ``resumed``: the mode
    it went back to by itself (FS_GPS_RESUME), None when it holds for the operator (or was not held)."""

    outage_s: float
    held: bool
    resumed: FlightMode | None = None


@dataclass(frozen=True, slots=True)
class FailsafeCleared:
    """The condition a failsafe watched is gone (the ground station's heartbeat is back)."""

    kind: FailsafeKind


@dataclass(frozen=True, slots=True)
class HomeChanged:
    lat_deg: float
    lon_deg: float
    alt_m: float


@dataclass(frozen=True, slots=True)
class KillRequested:
    """The vehicle disarmed and asked the base to latch its kill (the GCS endpoint words it)."""

    request: KillRequest


@dataclass(frozen=True, slots=True)
class BaseKillLatched:
    """A BASE_STATUS showed the base's kill latched, and what set it."""

    source: BaseKillSource
    request: KillRequest | None  # our command that asked for it, if any


@dataclass(frozen=True, slots=True)
class MissionItemFailed:
    """A mission's DO_ item could not be carried out when it ran (the mission goes on): its servo or relay
    output was refused (a pulse width outside SERVOn_MIN..MAX, which can change after the upload)."""

    seq: int
    refusal: OutputRefusal


@dataclass(frozen=True, slots=True)
class BaseKillCleared:
    """A BASE_STATUS showed the base's latch released."""


@dataclass(frozen=True, slots=True)
class BaseOutputsNotApplied:
    """The servo and relay outputs the base echoes disagreed with the ones asked for beyond the grace
    (companion.outputs_echo): why, as the base's flags say, and both states. Once per disagreement."""

    problem: EchoProblem
    requested: AuxOutputs
    applied: AuxOutputs


VehicleEvent = (Armed | Disarmed | PrearmFailed | BaseLinkUp | EstopPressed | MissionComplete | RtlTarget | RtlArrived
                | GotoReached | GoalArrived | DelayUntilUtc | DrivingBack | ItemReached | CurrentChanged
                | MissionItemFailed
                | ModeChanged | FailsafeTriggered | FailsafeCleared
                | GpsDegraded | GpsRecovered
                | HomeChanged | KillRequested | BaseKillLatched | BaseKillCleared | BaseOutputsNotApplied
                | LegsCrossFence)


@dataclass(frozen=True, slots=True)
class BaseState:
    connected: bool
    killed: bool = False
    estop_input: bool = False
    battery_v: float = math.nan
    kill_source: BaseKillSource = BaseKillSource.NONE
    watchdog_tripped: bool = False
    applied: AuxOutputs | None = None  # the servo and relay outputs the base echoes; None: it does not
    statuses: int = 0  # BASE_STATUS frames received so far (the vehicle compares each new echo once)


@dataclass(frozen=True, slots=True)
class StepOutput:
    command: MotorCommand
    armed: bool  # what to tell the base: outputs follow commands only when armed
    events: tuple[VehicleEvent, ...]
    nav: FollowerOutput | None
    base_action: BaseAction = BaseAction.NONE  # carried out by the runtime on this cycle
    aux: AuxOutputs = ALL_OFF  # the servo and relay outputs the base must show (companion.outputs)


class Vehicle:
    def __init__(self, params: Mapping[str, float], follower_config: FollowerConfig,
                 estimator_config: EstimatorConfig, mission: Mission | None = None,
                 home: tuple[float, float, float] | None = None) -> None:
        self.params = params
        self.follower_config = follower_config
        self.estimator_config = estimator_config
        self._events: list[VehicleEvent] = []
        self.mode = FlightMode.HOLD
        self.mode_reason = ModeReason.START  # why the last mode change happened (the commander's reasons)
        self.armed = False
        # The mission runner; its cursor is the mission store's once a GcsEndpoint binds it (use_cursor).
        self.runner = MissionRunner(mission, MemoryCursor(1), self._on_runner_event)
        # AUTO's segment: the visits the follower drives (runner.plan), which one its leg is on, and a wait
        self._plan = Plan((), ends=True)
        self._segment: tuple[Visit, ...] = ()
        self._leg_visits: list[int] = []  # follower leg index -> index in _segment
        self._visit_index = 0
        self._wait: _Wait | None = None
        self.loiter_config = loiter_config_from(params)
        self._keeper: PositionKeeper | None = None  # keeping the rover at its goal while it waits (LOIT_WAITS)
        self._reverse = False  # the segment is driven backwards (DO_SET_REVERSE)
        self.home = home  # (lat, lon, alt) or None until set
        self.home_locked = False  # set by a ground station (DO_SET_HOME): arming no longer moves it
        self.frame: LocalFrame | None = None
        self.estimator: PoseEstimator | None = None
        self.follower: Follower | None = None
        self._follower_kind = FollowerKind.COMPANION  # the kind of the follower built last
        self.guided_target: tuple[float, float] | None = None
        self.speed_override_mps: float | None = None
        self.base = BaseState(connected=False)
        self._base_seen = False  # the base link was up once: a later link-up is a restoration
        self.kill_request: KillRequest | None = None  # our kill command, until an accepted arm clears it
        self._base_action = BaseAction.NONE  # decided, not yet taken by the runtime
        self._last_fix_s: float | None = None
        self._last_fix_valid = False
        self._last_hdop: float | None = None
        self._last_quality: int | None = None  # the last valid fix's GGA quality (ARMING_RTK)
        self.gps_health = GpsHealth(params)  # lost or degraded, ride-through, recovery
        self._gps_held_from: FlightMode | None = None  # the mode the GPS failsafe held the rover in
        self._commanded_speed_mps = 0.0  # the motor command as a speed, lagged as the motors follow it
        self._command_target_mps = 0.0  # the last motor command as a speed (0: stopped or turning on the spot)
        self._speed_t_s: float | None = None
        self._manual: tuple[float, float] = (0.0, 0.0)
        self._manual_s: float | None = None
        self._last_gcs_s: float | None = None
        self._gcs_failsafe = False
        self.battery = BatteryMonitor(params)  # low and critical voltage from BASE_STATUS
        self.outputs = AuxOutputState(params)  # the servo and relay outputs (DO_SET_SERVO ... DO_REPEAT_RELAY)
        self.echo = OutputsEcho()  # what the base says it applied of them
        self._battery_level_at_arm = BatteryLevel.OK  # the level reached before the last accepted arm
        self.fence = Fence()
        self.rally_points: tuple[tuple[float, float], ...] = ()  # RTL goes to the nearest of these and home
        self._rtl_rally: int | None = None  # the rally point (from 1) the current RTL drives to; None: home
        self._rtl_goal: PreviousGoal | None = None  # the previous goal the current RTL drives to (RTL_TARGET 3)
        self.previous_goal: PreviousGoal | None = None  # the last goal reached: RTL_TARGET 3 drives back to it
        self._waiting_at: int | None = None  # the mission item holding the rover at its goal (set_waiting_at_goal)
        self._utc_at: tuple[float, float] | None = None  # (UTC s of day, vehicle time) of the latest fix with a time
        self._goto_arrived = False  # GUIDED stopped at its go-to point, until the next one or a mode change
        self._now_s = 0.0  # the latest time the vehicle was told of (GPS fix or step)
        self.fence_breach: FenceBreach | None = None  # what is wrong while the rover is outside the fence
        self._zone_map: ZoneMap | None = None  # the fence's free space with OA_MARGIN_MAX (planning around zones)
        self.route: PlannedRoute | None = None  # the route the follower drives (its detours), while planning is on
        self._zone_map_used: ZoneMap | None = None  # the zones the follower's legs were planned around
        self._last_nav: FollowerOutput | None = None
        self._heading_deg: float | None = None
        self._heading_s: float | None = None  # when the last heading arrived
        self._heading_failsafe = False
        self.gps_receiver_missing = False  # the runtime's u-blox baud search found nothing (on_gps_receiver)
        self.imu_configured = False  # an IMU is the heading source (the runtime says so, and how it is)
        self.imu_ready = False
        self.imu_fault: ImuFault | None = None
        self.compass_calibrating = False  # set by the runtime while QGC's compass calibration runs
        self.accel_calibrating = False  # set by the runtime while an accelerometer calibration runs

    # ----- the mission runner's state ------------------------------------------------------
    @property
    def mission(self) -> Mission | None:
        return self.runner.mission

    @property
    def current_seq(self) -> int:
        """The mission item being driven or next: the one cursor (the store's, once bound)."""
        return self.runner.current_seq

    @property
    def mission_finished(self) -> bool:
        return self.runner.finished

    @property
    def goal_state(self) -> GoalState:
        """At a goal (companion.status_light): WAITING while a waiting item holds the rover there in AUTO,
        ARRIVED after a completed mission (in HOLD, until the next mode change) or at a reached go-to point."""
        if self._waiting_at is not None and self.armed and self.mode == FlightMode.AUTO:
            return GoalState.WAITING
        if self.mission_finished and self.mode == FlightMode.HOLD:
            return GoalState.ARRIVED
        if self._goto_arrived and self.mode == FlightMode.GUIDED:
            return GoalState.ARRIVED
        return GoalState.NONE

    def set_waiting_at_goal(self, seq: int | None) -> None:
        """A mission item that waits at its goal (NAV_LOITER_TIME, NAV_DELAY) holds the rover now (``seq``), or
        no longer (None): the light flashes green while it waits (GoalArrived is told once per wait). Cleared by
        any mode change."""
        if seq is not None and seq != self._waiting_at:
            self._events.append(GoalArrived(GoalState.WAITING, seq))
        self._waiting_at = seq

    def use_cursor(self, cursor: Cursor) -> None:
        """Drive by this cursor (the mission store's), the only one: MISSION_CURRENT reports it."""
        self.runner.cursor = cursor

    # ----- sensor and link inputs -----------------------------------------------------------
    def on_gps(self, lat_deg: float | None, lon_deg: float | None, speed_mps: float | None,
               course_deg: float | None, valid: bool, now_s: float, hdop: float | None = None,
               quality: int | None = None, utc_s_of_day: float | None = None) -> None:
        """One fix. A valid fix whose HDOP is over FS_GPS_HDOP is not used (as no fix). ``quality``: the
        receiver's solution (GGA quality: 1 standalone, 2 DGPS, 4 RTK fixed, 5 RTK float), which the
        estimator weights the fix by. ``utc_s_of_day``: the fix's UTC time (the vehicle's time of day)."""
        self._now_s = max(self._now_s, now_s)
        if utc_s_of_day is not None and math.isfinite(utc_s_of_day):
            self._utc_at = (utc_s_of_day, now_s)
        reported_valid = valid
        self._last_hdop = hdop if valid else None
        self._last_quality = quality if valid else None
        valid = valid and self.gps_health.hdop_usable(hdop)
        if valid and lat_deg is not None and lon_deg is not None:
            if self.frame is None:
                # The local frame's origin is the first fix (as ArduPilot's EKF origin).
                self.frame = LocalFrame(lat_deg, lon_deg)
                self.estimator = PoseEstimator(self.frame, self.estimator_config)
            self._last_fix_s = now_s
        self._last_fix_valid = valid
        if self._keeper is not None and valid and speed_mps is not None and course_deg is not None \
                and math.isfinite(speed_mps) and math.isfinite(course_deg):
            self._keeper.on_ground_velocity(speed_mps, course_deg, now_s)  # a push shows here, the bias does not
        if self.estimator is not None:
            if self._heading_deg is not None and self.estimator.heading_deg is None:
                self.estimator.on_compass(self._heading_deg, now_s)
            if self.driving_reversed:  # the course is the heading's opposite: it would teach the compass 180 deg
                speed_mps = course_deg = None
            accepted = self.estimator.on_gps(lat_deg, lon_deg, speed_mps, course_deg, valid, now_s, quality)
            self.gps_health.on_fix(reported_valid, hdop, accepted, now_s)
            reset = self.estimator.take_position_reset()
            if reset is not None and self.follower is not None:
                self.follower.on_position_reset(*reset)
        if self.follower is not None:
            self.follower.on_fix(lat_deg, lon_deg, valid, now_s)

    def on_compass(self, heading_deg: float, now_s: float) -> None:
        """A true heading: the NMEA compass's, or the IMU's AHRS."""
        self._heading_deg = heading_deg
        self._heading_s = now_s
        if self.estimator is not None:
            self.estimator.on_compass(heading_deg, now_s)
        if self.follower is not None:
            self.follower.on_heading(opposite_deg(heading_deg) if self.driving_reversed else heading_deg, now_s)

    def on_yaw_rate(self, yaw_rate_dps: float, now_s: float) -> None:
        """The IMU's gyro turn rate (clockwise positive), for the estimator."""
        if self.estimator is not None:
            self.estimator.on_yaw_rate(yaw_rate_dps, now_s)

    def on_gps_receiver(self, missing: bool) -> None:
        """The u-blox baud search's verdict: ``missing`` while no receiver was heard at any baud."""
        self.gps_receiver_missing = missing

    def on_imu_status(self, ready: bool, fault: ImuFault | None) -> None:
        """The configured IMU's state: ``fault`` while it is missing or failed; not ``ready`` while starting."""
        self.imu_configured = True
        self.imu_ready = ready and fault is None
        self.imu_fault = fault

    @property
    def follower_kind(self) -> FollowerKind:
        """The follower NAV_FOLLOWER asks for (built at the next leg start)."""
        try:
            return FollowerKind(int(self.params.get("NAV_FOLLOWER", 0.0)))
        except ValueError:
            return FollowerKind.COMPANION

    def on_base(self, state: BaseState, now_s: float) -> None:
        was = self.base
        self.base = state
        if was.connected and not state.connected:
            self._failsafe(FailsafeKind.BASE_LINK_LOST, FailsafeAction.HOLD)
        elif state.connected and not was.connected:
            self._events.append(BaseLinkUp(restored=self._base_seen))
        self._base_seen = self._base_seen or state.connected
        if state.estop_input and not was.estop_input:
            self._events.append(EstopPressed())
        if state.killed and not was.killed:
            self._events.append(BaseKillLatched(state.kill_source, self.kill_request))
            self.outputs.all_off()  # the base turned them off: they stay off until set again
            if self.armed:
                self._arm_transition(ArmTrigger.BASE_KILLED)
                self.follower = None
                self._events.append(Disarmed(ArmTrigger.BASE_KILLED))
        elif was.killed and not state.killed and state.connected:
            self._events.append(BaseKillCleared())
        if state.statuses != was.statuses:  # a new BASE_STATUS: its echo against what was asked (after a kill's off)
            requested = self.outputs.outputs
            problem = self.echo.on_status(state.applied, requested, killed=state.killed,
                                          watchdog_tripped=state.watchdog_tripped)
            if problem is not None and state.applied is not None:
                self._events.append(BaseOutputsNotApplied(problem, requested, state.applied))

    def on_manual_control(self, throttle: float, steering: float, now_s: float) -> None:
        """Teleoperation input, each in [-1, 1]: throttle forward, steering positive to the right."""
        self._manual = (max(-1.0, min(1.0, throttle)), max(-1.0, min(1.0, steering)))
        self._manual_s = now_s

    def on_gcs_heartbeat(self, now_s: float) -> None:
        self._last_gcs_s = now_s
        if self._gcs_failsafe:
            self._gcs_failsafe = False
            self._events.append(FailsafeCleared(FailsafeKind.GCS_LOST))

    def set_params(self, params: Mapping[str, float], follower_config: FollowerConfig,
                   estimator_config: EstimatorConfig) -> None:
        """New parameter values: gains act on the next control cycle, leg settings on rebuilt legs."""
        legs_changed = dataclasses.replace(follower_config, xtrack_gains=self.follower_config.xtrack_gains) != \
            self.follower_config
        self.params = params
        self.loiter_config = loiter_config_from(params)
        self.battery.params = params
        self.gps_health.params = params
        self.outputs.params = params
        self.follower_config = follower_config
        if estimator_config != self.estimator_config:
            self.estimator_config = estimator_config
            if self.estimator is not None:
                self.estimator.config = estimator_config
        kind_changed = self.follower is not None and self._follower_kind != self.follower_kind
        # Planning around zones switched, or its margin changed: the legs are planned again.
        kind_changed = kind_changed or (self.follower is not None and self.zone_map != self._zone_map_used)
        if self.follower is not None:
            self.follower.set_config(follower_config)
            retune(self.follower, params)  # the peers' own parameters (PX4's, ArduPilot's names)
            if (legs_changed or kind_changed) and self.mode in DRIVING_MODES:
                self._start_follower(self.mode)

    def set_rally(self, points: tuple[tuple[float, float], ...]) -> None:
        """New stored rally points (lat, lon): RTL drives to the nearest of them and home, as ArduPilot."""
        self.rally_points = tuple(points)

    @property
    def rtl_destination(self) -> RtlDestination:
        """What RTL_TARGET asks RTL to drive to (an unknown value: ArduPilot's, the nearest of home and rally)."""
        try:
            return RtlDestination(int(self.params.get("RTL_TARGET", 0.0)))
        except ValueError:
            return RtlDestination.NEAREST_RALLY_OR_HOME

    def _choose_rtl_target(self, now_s: float) -> MissionItem:
        """RTL's one leg, by RTL_TARGET: home, the nearest rally point (with or without home), or the previous goal."""
        home = self._home_item()
        best, rally = (home.lat_deg, home.lon_deg), None
        self._rtl_goal = None
        destination = self.rtl_destination
        here = self.position_ll(now_s)
        if destination is RtlDestination.PREVIOUS_GOAL:
            if self.previous_goal is not None:
                self._rtl_goal = self.previous_goal
                best = (self.previous_goal.lat_deg, self.previous_goal.lon_deg)
        elif destination is not RtlDestination.HOME and here is not None and self.rally_points:
            best_m = haversine_m(*here, *best) if destination is RtlDestination.NEAREST_RALLY_OR_HOME else math.inf
            for i, point in enumerate(self.rally_points, start=1):
                dist_m = haversine_m(*here, *point)
                if dist_m < best_m:
                    best, best_m, rally = point, dist_m, i
        self._rtl_rally = rally
        return dataclasses.replace(home, seq=1, lat_deg=best[0], lon_deg=best[1])

    def set_fence(self, fence: Fence) -> None:
        """A new stored fence (after an upload completed and validated, or at start).

        While driving with OA_TYPE 2 the legs are planned again around the new zones, from where the
        rover is; a leg with no path around them holds the rover (LegsCrossFence names it)."""
        changed = fence != self.fence
        self.fence = fence
        self.fence_breach = None
        if changed and self.armed and self.mode in DRIVING_MODES and self.zone_map is not None:
            self._start_follower(self.mode)

    @property
    def fence_enabled(self) -> bool:
        return self.params.get("FENCE_ENABLE", 0.0) != 0.0 and self.fence.present

    def set_mission(self, mission: Mission | None) -> None:
        """A new stored mission (only after an upload completed and validated).

        It starts at its first item, unless it replaces the mission being driven (AUTO, armed),
        which goes on at the same seq if there still is one: otherwise a DO_SET_MODE AUTO (MAVSDK's
        start_mission, MAVProxy's "mode auto") after a finished mission resumed the new one at
        the old mission's last seq.
        """
        self.runner.replace(mission, driving=self.mode == FlightMode.AUTO and self.armed)
        if self.mode == FlightMode.AUTO and self.armed:
            crossing = self.mission_crossing(self.current_seq, self._now_s) if self.fence_enabled else None
            if mission is None or not self._nav_items(mission):
                self._fire(ModeTrigger.MISSION_CLEARED)
            elif crossing is not None:  # checked as a switch to AUTO is (the legs_in_fence guard)
                self._events.append(LegsCrossFence(crossing))
                self._fire(ModeTrigger.LEGS_CROSS_FENCE)
            else:
                self._start_follower(FlightMode.AUTO)

    # ----- operator requests ----------------------------------------------------------------
    def prearm_failures(self, now_s: float) -> list[PrearmProblem]:
        problems = []
        if not self._gps_ok(now_s):
            problems.append(PrearmProblem.GPS_NOT_FOUND if self.gps_receiver_missing else PrearmProblem.NO_GPS_FIX)
        elif not self.gps_health.healthy:
            problems.append(PrearmProblem.GPS_DEGRADED)
        elif self._last_hdop is not None and self._last_hdop > hdop_good_limit(self.params):
            problems.append(PrearmProblem.GPS_HDOP_HIGH)
        elif not self._position_settled(now_s):
            problems.append(PrearmProblem.POSITION_NOT_SETTLED)
        rtk_required = self.params.get("ARMING_RTK", 0.0)
        if rtk_required and problems[-1:] not in ([PrearmProblem.NO_GPS_FIX], [PrearmProblem.GPS_NOT_FOUND]):
            if rtk_required >= 2 and self._last_quality != 4:
                problems.append(PrearmProblem.RTK_NOT_FIXED)
            elif self._last_quality not in (4, 5):
                problems.append(PrearmProblem.NO_RTK)
        if self.imu_configured and self.imu_fault is not None:
            problems.append(PrearmProblem.IMU_FAILED)
        elif self.imu_configured and not self.imu_ready:
            problems.append(PrearmProblem.IMU_STARTING)
        elif self._heading_deg is None:
            problems.append(PrearmProblem.NO_COMPASS)
        if self.compass_calibrating:
            problems.append(PrearmProblem.COMPASS_CALIBRATING)
        if self.accel_calibrating:
            problems.append(PrearmProblem.ACCEL_CALIBRATING)
        if not self.base.connected:
            problems.append(PrearmProblem.BASE_LINK_DOWN)
        if self.base.estop_input:
            problems.append(PrearmProblem.ESTOP_ENGAGED)
        if self.mode == FlightMode.AUTO and (self.mission is None or not self._nav_items(self.mission)):
            problems.append(PrearmProblem.NO_MISSION)
        if self.fence_breach is not None:  # found by the last step's fence check
            problems.append(PrearmProblem.FENCE_BREACH)
        battery = self.battery.below(self.base.battery_v)
        if battery is not BatteryLevel.OK:
            problems.append(PrearmProblem.BATTERY_CRITICAL if battery is BatteryLevel.CRITICAL
                            else PrearmProblem.BATTERY_LOW)
        return problems

    def arm(self, now_s: float, force: bool = False) -> Result:
        if self.armed:
            return Result(ACCEPTED)
        problems = self.prearm_failures(now_s)
        crossing = self.arming_crossing(now_s)
        failed = arm_refusal(ArmConditions(
            estop_input=self.base.estop_input, prearm_ok=not problems,
            checks_skipped=force or self.params.get("ARMING_CHECK", 1.0) == 0.0,
            mission_clear_of_fence=crossing is None))
        if failed is ArmGuard.ESTOP_RELEASED:
            return Result(DENIED, EstopEngaged())
        if failed is ArmGuard.PREARM_CHECKS:
            self._events.append(PrearmFailed(tuple(problems), self.fence_breach, self.imu_fault))
            return Result(DENIED, PrearmRefused())
        if failed is ArmGuard.MISSION_CLEAR_OF_FENCE:
            return Result(DENIED, MissionCrossesFence(crossing))
        self._arm_transition(ArmTrigger.ARM)
        if self.kill_request is not None or self.base.killed:
            # The latch rule (docs/safety.md): only an accepted arm clears the base's kill.
            self.kill_request = None
            self._base_action = BaseAction.CLEAR_KILL
        if not self.home_locked and self.estimator is not None and self.estimator.has_position:
            self._set_home_here(now_s)  # home is where the rover is armed (ArduPilot's, as it follows it)
        self._battery_level_at_arm = self.battery.level
        self._events.append(Armed(forced=force))
        if self.mode in DRIVING_MODES:
            self._start_follower(self.mode)
        return Result(ACCEPTED)

    def disarm(self, now_s: float, force: bool = False, emergency: bool = False) -> Result:
        """Disarm; ``emergency`` (QGC's Emergency Stop, 21196) also latches the base's kill."""
        if emergency:
            return self.kill(KillRequest.EMERGENCY_STOP)
        if not self.armed:
            return Result(ACCEPTED)
        self._arm_transition(ArmTrigger.DISARM)
        self.follower = None
        self._events.append(Disarmed(ArmTrigger.DISARM))
        return Result(ACCEPTED)

    def kill(self, request: KillRequest) -> Result:
        """Disarm and latch the base's kill, armed or not (E-stop, DO_FLIGHTTERMINATION).

        A repeat before the next accepted arm (a ground station repeats the kill until it hears the
        ack) is accepted and sends BASE_KILL again, but keeps the first request and says nothing
        more: one STATUSTEXT per kill, not one per copy."""
        repeat = self.kill_request is not None
        self._arm_transition(ArmTrigger.KILL)
        self.follower = None
        self._base_action = BaseAction.KILL
        self.outputs.all_off()  # a drill or beacon stops with the motors, and stays off after the re-arm
        if not repeat:
            self.kill_request = request
            self._events.append(KillRequested(request))
        return Result(ACCEPTED)

    # ----- the auxiliary servo and relay outputs (companion.outputs) -----------------------------
    def set_servo(self, channel: int, pwm_us: int, now_s: float) -> Result:
        """DO_SET_SERVO: servo ``channel`` (5-7) to ``pwm_us`` (within SERVOn_MIN..MAX), armed or not; the base
        shows it within a control cycle. Also the entry point for the mission item."""
        return self._output_result(self.outputs.set_servo(channel, pwm_us))

    def repeat_servo(self, channel: int, pwm_us: int, count: int, period_s: float, now_s: float) -> Result:
        """DO_REPEAT_SERVO: ``pwm_us`` and the trim in turn, ``count`` cycles of ``period_s`` (-1: forever)."""
        return self._output_result(self.outputs.repeat_servo(channel, pwm_us, count, period_s, now_s))

    def set_relay(self, instance: int, state: int, now_s: float) -> Result:
        """DO_SET_RELAY: relay ``instance`` (0-3) off (0), on (1) or toggled (any other whole number)."""
        return self._output_result(self.outputs.set_relay(instance, state))

    def repeat_relay(self, instance: int, count: int, period_s: float, now_s: float) -> Result:
        """DO_REPEAT_RELAY: toggle ``count`` cycles of ``period_s`` (-1: forever), ending where it started."""
        return self._output_result(self.outputs.repeat_relay(instance, count, period_s, now_s))

    @staticmethod
    def _output_result(refusal: OutputRefusal | None) -> Result:
        return Result(ACCEPTED) if refusal is None else Result(DENIED, refusal)

    @property
    def shown_outputs(self) -> AuxOutputs:
        """The servo and relay outputs as the ground station is shown them: what the base last said it applied,
        or what is asked of it from a base that does not say."""
        return self.echo.applied if self.echo.applied is not None else self.outputs.outputs

    def take_base_action(self) -> BaseAction:
        """What the base must do since the last call (the runtime's, once after a command and each step)."""
        action, self._base_action = self._base_action, BaseAction.NONE
        return action

    def set_mode(self, custom_mode: int, now_s: float) -> Result:
        try:
            mode = FlightMode(custom_mode)
        except ValueError:
            return Result(UNSUPPORTED, UnsupportedMode(custom_mode))
        legs_from = self.current_seq if mode == FlightMode.AUTO else None
        decision = self._fire(request_trigger(mode), self._conditions(legs_from))
        if decision.ok:
            return Result(ACCEPTED)
        if decision.failed is Guard.LEGS_IN_FENCE:
            crossing = self.mission_crossing(self.current_seq, now_s)
            assert crossing is not None
            return Result(decision.code, MissionCrossesFence(crossing))
        return Result(decision.code, GuardFailed(mode, decision.failed))

    def mission_start(self, now_s: float, first_seq: int = 0) -> Result:
        restart = self.runner.finished or self.mode != FlightMode.AUTO
        legs_from = first_seq if first_seq > 0 else (1 if restart else self.current_seq)
        decision = mode_change(self.mode, ModeTrigger.MISSION_START, self._conditions(legs_from))
        if decision.failed is Guard.LEGS_IN_FENCE:
            crossing = self.mission_crossing(legs_from, now_s)
            assert crossing is not None
            return Result(decision.code, MissionCrossesFence(crossing))
        if not decision.ok:
            return Result(decision.code, MissionStartRefused(decision.failed))
        self.runner.start(first_seq, restart=self.runner.finished or self.mode != FlightMode.AUTO)
        if self.mode == FlightMode.AUTO:
            self._start_follower(FlightMode.AUTO)
        else:
            self._fire(ModeTrigger.MISSION_START)
        return Result(ACCEPTED)

    def set_current(self, seq: int) -> Result:
        if self.mode == FlightMode.AUTO and self.armed and self.fence_enabled and 1 <= seq <= self.runner.count:
            crossing = self.mission_crossing(seq, self._now_s)  # driving on from there must not cross the fence
            if crossing is not None:
                return Result(DENIED, MissionCrossesFence(crossing))
        if not self.runner.set_current(seq):
            return Result(DENIED, NoSuchItem(seq, self.runner.count))
        if self.mode == FlightMode.AUTO and self.armed:
            self._start_follower(FlightMode.AUTO)
        return Result(ACCEPTED)

    def goto(self, lat_deg: float, lon_deg: float, now_s: float) -> Result:
        """GUIDED: drive to a point (DO_REPOSITION, or MISSION_ITEM_INT with current=2)."""
        if not (math.isfinite(lat_deg) and math.isfinite(lon_deg) and abs(lat_deg) <= 90 and abs(lon_deg) <= 180):
            return Result(DENIED, BadPosition(Request.GO_TO, lat_deg, lon_deg))
        decision = mode_change(self.mode, ModeTrigger.GO_TO, self._conditions())
        if not decision.ok:
            return Result(decision.code, NoPosition(Request.GO_TO))
        self.guided_target = (lat_deg, lon_deg)
        self._goto_arrived = False
        self._keeper = None
        if self.mode != FlightMode.GUIDED:
            self._fire(ModeTrigger.GO_TO)
        else:
            self._start_follower(FlightMode.GUIDED)
        return Result(ACCEPTED)

    def set_home(self, lat_deg: float, lon_deg: float, alt_m: float, now_s: float, use_current: bool = False) -> Result:
        if use_current:
            if self.estimator is None or not self.estimator.has_position:
                return Result(TEMPORARILY_REJECTED, NoPosition(Request.SET_HOME))
            self._set_home_here(now_s)
            self.home_locked = True
            return Result(ACCEPTED)
        if not (math.isfinite(lat_deg) and math.isfinite(lon_deg) and abs(lat_deg) <= 90 and abs(lon_deg) <= 180):
            return Result(DENIED, BadPosition(Request.SET_HOME, lat_deg, lon_deg))
        self.home = (lat_deg, lon_deg, alt_m)
        self.home_locked = True
        self._events.append(HomeChanged(lat_deg, lon_deg, alt_m))
        return Result(ACCEPTED)

    def change_speed(self, speed_mps: float) -> Result:
        if not math.isfinite(speed_mps) or speed_mps > 10.0:
            return Result(DENIED, SpeedImpossible(speed_mps))
        if speed_mps <= 0.0:  # -1, -2 or 0: back to the mission's own speed (ArduPilot ignores 0)
            self.speed_override_mps = None
        else:
            self.speed_override_mps = speed_mps
        if self.follower is not None:
            self.follower.speed_override_mps = self.speed_override_mps
        return Result(ACCEPTED)

    # ----- the control cycle ----------------------------------------------------------------
    def step(self, now_s: float) -> StepOutput:
        self._now_s = now_s
        self._check_failsafes(now_s)
        if self.home is None and not self.armed and self._position_settled(now_s):
            # A home as soon as the position is good, as ArduPilot sets one: ground stations wait
            # for it (MAVSDK's health.is_home_position_ok, which its examples wait for to start).
            self._set_home_here(now_s)
        setpoint: Setpoint = STOP
        nav: FollowerOutput | None = None
        keeper_reverse = False
        if self.armed and self.base.connected and not self.base.killed:
            if self.mode == FlightMode.MANUAL:
                setpoint = self._manual_setpoint(now_s)
            elif self.mode == FlightMode.AUTO and self._wait is not None:
                self._check_wait(now_s)  # held at a goal: neutral, or driving back to it (LOIT_WAITS)
                if self._wait is not None:
                    setpoint, keeper_reverse = self._keep_position(now_s)
            elif self.mode == FlightMode.GUIDED and self._goto_arrived:
                setpoint, keeper_reverse = self._keep_position(now_s)
            elif self.mode in DRIVING_MODES and self.follower is not None and self.estimator is not None:
                if not self.gps_health.healthy:  # riding a dropout through: the motors' speed, the compass
                    self.estimator.on_dead_reckoning(self._commanded_speed_mps, now_s)
                elif self._command_target_mps == 0.0:  # stopped, or turning on the spot: coasting to rest
                    self.estimator.on_motors_stopped(self._commanded_speed_mps, now_s)
                pose = self.estimator.pose(now_s)
                if self.driving_reversed:  # the follower drives the rear as its front (DO_SET_REVERSE)
                    pose = dataclasses.replace(pose, heading_deg=opposite_deg(pose.heading_deg))
                nav = self.follower.update(pose, now_s)
                setpoint = nav.setpoint
                if self.mode == FlightMode.AUTO:
                    self.runner.tick(now_s, nav.wp_dist_m)  # the CONDITION_ item holding the DO_ items back
                self._on_nav(nav, now_s)
        self._last_nav = nav
        command = to_duty(setpoint, self.follower_config.limits)  # the one mixer, every mode's setpoint
        if (nav is not None and self.driving_reversed) or keeper_reverse:
            # Backwards, the follower's left wheel is the rover's right one, and its forward is backward.
            command = MotorCommand(-command.right, -command.left)
        self._lag_commanded_speed(command, now_s)
        self.outputs.update(now_s)
        self.echo.asked(self.outputs.outputs)
        return StepOutput(command, self.armed, self.take_events(), nav, self.take_base_action(),
                          self.outputs.outputs)

    def take_events(self) -> tuple[VehicleEvent, ...]:
        """Events since the last call (a request's consequences are delivered right after it)."""
        events = tuple(self._events)
        self._events.clear()
        return events

    # ----- state for telemetry --------------------------------------------------------------
    @property
    def active(self) -> bool:
        """Armed and able to move: QGroundControl shows its emergency stop only then."""
        return self.armed

    def pose(self, now_s: float) -> Pose | None:
        if self.estimator is None or not self.estimator.has_position:
            return None
        return self.estimator.pose(now_s)

    def position_ll(self, now_s: float) -> tuple[float, float] | None:
        pose = self.pose(now_s)
        if pose is None or self.frame is None:
            return None
        return self.frame.to_ll(pose.e_m, pose.n_m)

    @property
    def heading_deg(self) -> float | None:
        if self.estimator is not None and self.estimator.heading_deg is not None:
            return self.estimator.heading_deg
        return self._heading_deg

    @property
    def last_nav(self) -> FollowerOutput | None:
        return self._last_nav

    @property
    def keeping_nav(self) -> tuple[float, float, tuple[float, float]] | None:
        """While a wait's position keeping drives back to the goal: the bearing to it (deg), the distance (m) and
        the goal (lat, lon), for NAV_CONTROLLER_OUTPUT and POSITION_TARGET_GLOBAL_INT; None otherwise."""
        keeper = self._keeper
        if keeper is None or keeper.state is KeeperState.STANDING or keeper.target_en is None or self.frame is None:
            return None
        return keeper.bearing_deg, keeper.dist_m, self.frame.to_ll(*keeper.target_en)

    @property
    def nav_target_ll(self) -> tuple[float, float] | None:
        """The end of the leg the follower drove on the last cycle: a waypoint, or a detour's corner."""
        nav, follower = self._last_nav, self.follower
        if nav is None or follower is None or not 0 <= nav.leg_index < len(follower.legs):
            return None
        leg = follower.legs[nav.leg_index]
        return leg.lat_deg, leg.lon_deg

    def gps_ok(self, now_s: float) -> bool:
        """A fresh valid fix and the GPS health OK (SYS_STATUS's GPS bit)."""
        return self._gps_ok(now_s) and self.gps_health.healthy

    # ----- internals ------------------------------------------------------------------------
    def _arm_transition(self, trigger: ArmTrigger) -> None:
        """Arm or disarm as the commander's ARM_TRANSITIONS says (no entry: nothing changes)."""
        new = arm_change(ArmState.ARMED if self.armed else ArmState.DISARMED, trigger)
        if new is not None:
            self.armed = new is ArmState.ARMED

    def _conditions(self, legs_from: int | None = None) -> Conditions:
        """The guards' inputs; ``legs_from``: the mission is to be driven from this seq (the fence-legs guard)."""
        legs_in_fence = True
        if legs_from is not None and self.armed and self.fence_enabled:
            legs_in_fence = self.mission_crossing(legs_from, self._now_s) is None
        return Conditions(has_position=self.estimator is not None and self.gps_health.state is not GpsState.LOST,
                          has_mission=self.mission is not None and bool(self._nav_items(self.mission)),
                          has_home=self.home is not None, armed=self.armed, legs_in_fence=legs_in_fence)

    def arming_crossing(self, now_s: float) -> LegCrossing | None:
        """Disarmed in AUTO with FENCE_ENABLE: the leg for which an arm now would be refused, or None.
        SYS_STATUS's pre-arm bit is clear while there is one (QGC does not say "Ready to arm")."""
        if self.armed or self.mode != FlightMode.AUTO or not self.fence_enabled:
            return None
        return self.mission_crossing(self.current_seq, now_s)

    def mission_crossing(self, from_seq: int, now_s: float) -> LegCrossing | None:
        """The first leg of the mission driven from item ``from_seq`` that breaks the stored fence, or None.

        The first leg starts where the rover is (home before a position is known), as AUTO drives it.
        """
        if self.mission is None:
            return None
        home = self.home[:2] if self.home is not None else (self.mission.home.lat_deg, self.mission.home.lon_deg)
        here = self.position_ll(now_s)
        items = self._legs_from(from_seq)
        zones = self.zone_map
        if zones is not None:  # OA_TYPE 2: only a leg with no path around the zones is refused
            route = plan_route(zones, here if here is not None else home, None if here is not None else 0,
                               items, home)
            return route if isinstance(route, LegCrossing) else None
        return first_leg_crossing(self.fence, here if here is not None else home, None if here is not None else 0,
                                  items, home)

    @property
    def zone_map(self) -> ZoneMap | None:
        """With OA_TYPE 2 and FENCE_ENABLE: the zones inflated by OA_MARGIN_MAX that legs are planned around."""
        if not self.fence_enabled or int(self.params.get("OA_TYPE", 0.0)) != OA_TYPE_DIJKSTRA:
            return None
        margin_m = float(self.params.get("OA_MARGIN_MAX", 5.0))
        if self._zone_map is None or self._zone_map.fence != self.fence or self._zone_map.margin_m != margin_m:
            self._zone_map = ZoneMap.build(self.fence, margin_m)
        return self._zone_map

    def mission_seq(self, seq: int) -> int:
        """The mission item a follower's leg belongs to: a detour's corner is on the leg to its item."""
        return self.route.corner_of.get(seq, seq) if self.route is not None else seq

    def _fire(self, trigger: ModeTrigger, conditions: Conditions | None = None) -> ModeDecision:
        """Ask the commander's table; enter the mode it gives (the only place the mode changes)."""
        decision = mode_change(self.mode, trigger, conditions if conditions is not None else self._conditions())
        if decision.mode is not None:
            self._enter(decision)
        return decision

    def _failsafe(self, kind: FailsafeKind, action: int, breach: FenceBreach | None = None,
                  battery_v: float | None = None, gps: GpsChange | None = None) -> None:
        """A failsafe fired: the event that says so, then the commander's response (maybe none)."""
        decision = failsafe_mode_change(self.mode, kind, action, self._conditions())
        self._events.append(FailsafeTriggered(kind, decision.mode, breach, battery_v, gps))
        if decision.mode is not None:
            self._enter(decision)

    def _enter(self, decision: ModeDecision) -> None:
        assert decision.mode is not None and decision.reason is not None
        mode = decision.mode
        self.mode = mode
        self.mode_reason = decision.reason
        self.follower = None
        self._waiting_at = None
        self._wait = None
        self._keeper = None
        self._goto_arrived = False
        self._events.append(ModeChanged(mode, decision.reason))
        if mode in DRIVING_MODES and self.armed:
            self._start_follower(mode)

    def _position_settled(self, now_s: float) -> bool:
        return self.estimator is not None and self.estimator.has_position and \
            self.estimator.pose(now_s).pos_sigma_m <= 1.5

    def _gps_ok(self, now_s: float) -> bool:
        return self._last_fix_s is not None and now_s - self._last_fix_s < GPS_TIMEOUT_S and self._last_fix_valid

    def _set_home_here(self, now_s: float) -> None:
        ll = self.position_ll(now_s)
        if ll is None:
            return
        self.home = (ll[0], ll[1], 0.0)
        self._events.append(HomeChanged(ll[0], ll[1], 0.0))

    @staticmethod
    def _nav_items(mission: Mission) -> list[MissionItem]:
        return [item for item in mission.items if item.is_nav]

    def _start_follower(self, mode: FlightMode, from_seq: int | None = None) -> None:
        """Build legs for a driving mode; the first leg starts where the rover believes it is.
        AUTO drives the runner's next segment, from ``from_seq`` (the cursor by default)."""
        assert self.frame is not None
        self.follower = None
        home_item = self._home_item()
        if mode == FlightMode.AUTO:
            assert self.mission is not None
            segment = self._auto_segment(home_item, from_seq)
            if segment is None:
                return
            mission = segment
        elif mode == FlightMode.RTL:
            target = self._choose_rtl_target(self._now_s)
            if self._rtl_rally is not None or self._rtl_goal is not None:
                goal = self._rtl_goal
                self._events.append(RtlTarget(self._rtl_rally, goal.seq if goal else None, goal is not None))
            mission = Mission(home=home_item, items=(target,))
        else:
            if self.guided_target is None:
                return  # GUIDED with no target yet: stand still
            lat, lon = self.guided_target
            target = MissionItem(seq=1, command=MAV_CMD_NAV_WAYPOINT, lat_deg=lat, lon_deg=lon)
            mission = Mission(home=home_item, items=(target,))
        self.route = None
        zones = self._zone_map_used = self.zone_map
        if zones is not None:
            here = self.position_ll(self._now_s)
            start = here if here is not None else (home_item.lat_deg, home_item.lon_deg)
            route = plan_route(zones, start, None, mission.items, (home_item.lat_deg, home_item.lon_deg))
            if isinstance(route, LegCrossing):  # a fence changed, or RTL or GUIDED has no way round
                self._events.append(LegsCrossFence(route))
                self._fire(ModeTrigger.LEGS_CROSS_FENCE)
                return
            self.route = route
            mission = dataclasses.replace(mission, items=route.items)
        self._follower_kind = self.follower_kind
        self.follower = make_follower(self._follower_kind, mission, self.frame, self.follower_config, self.params)
        if self.follower is None:
            return
        self.follower.speed_override_mps = self.speed_override_mps
        if mode == FlightMode.AUTO:
            self._segment_started()

    # ----- AUTO: segments, waits and the DO_ items' effects (companion.mission.runner) --------------
    def _auto_segment(self, home_item: MissionItem, from_seq: int | None) -> Mission | None:
        """What the follower drives next: the planned visits up to one that waits or ends the mission, as a
        mission of waypoints (None when there is nothing to drive: a NAV_DELAY waits where the rover is)."""
        assert self.mission is not None
        self._wait = None
        self._keeper = None
        self.set_waiting_at_goal(None)
        plan = self._plan = self.runner.plan(from_seq)
        self._segment, self._leg_visits, self._visit_index = (), [], 0
        self._reverse = plan.reverse
        if not plan.visits:
            return None
        if plan.visits[0].nav.command == MAV_CMD_NAV_DELAY:
            self._segment = plan.visits[:1]
            self.runner.visit_started(plan.visits[0], self._now_s)
            self._begin_wait(plan.visits[0])
            return None
        driven = plan.visits[:-1] if plan.visits[-1].nav.command == MAV_CMD_NAV_DELAY else plan.visits
        self._segment = driven
        items: list[MissionItem] = []
        default_mps = self.mission.cruise_speed_mps or self.follower_config.cruise_speed_mps
        for visit in driven:
            items.extend(dataclasses.replace(item, param2=default_mps) if item.param2 == SPEED_DEFAULT else item
                         for item in visit.dos if item.command == MAV_CMD_DO_CHANGE_SPEED)
            items.append(_driven_item(visit.nav))
        speed = self.runner.speed_mps or self.mission.cruise_speed_mps
        return Mission(home=home_item, items=tuple(items), cruise_speed_mps=speed)

    @property
    def driving_reversed(self) -> bool:
        """AUTO drives the rover backwards along its legs (DO_SET_REVERSE 1): the follower steers the rear; or a
        wait's position keeping drives back to the goal stern first (LOIT_TYPE)."""
        keeper = self._keeper
        if keeper is not None and keeper.reverse and keeper.state is not KeeperState.STANDING:
            return True  # driving back to the goal stern first (LOIT_TYPE)
        return self._reverse and self.mode == FlightMode.AUTO and self.follower is not None

    def _segment_started(self) -> None:
        """Map the follower's legs to the segment's visits (a detour's corners belong to the visit they lead
        to; one visit can come back in a lap), and start the first."""
        assert self.follower is not None
        index = 0
        self._leg_visits = []
        for leg in self.follower.legs:
            seq = self.mission_seq(leg.seq)
            while index < len(self._segment) - 1 and self._segment[index].nav.seq != seq:
                index += 1
            self._leg_visits.append(index)
            if leg.seq == seq and index < len(self._segment) - 1:
                index += 1
        self._visit_index = 0
        self.runner.visit_started(self._segment[0], self._now_s)

    def _visit_of_leg(self, leg_index: int) -> int:
        return self._leg_visits[leg_index] if 0 <= leg_index < len(self._leg_visits) else len(self._segment) - 1

    def _on_auto_leg(self, nav: FollowerOutput, now_s: float) -> None:
        """AUTO's follower output: visits reached (a waiting one only once its wait is over) and started."""
        if not self._segment:
            return
        if nav.reached_seq is not None and self.mission_seq(nav.reached_seq) == nav.reached_seq:
            # (a detour's corner is no mission item: nothing is reported for it)
            self._goal_reached(nav.reached_seq)
            if not waits(self._segment[self._visit_index].nav):
                self.runner.reached(nav.reached_seq)  # verified
        # The next leg is current at once past a drive-through corner, and only once the pivot
        # is done at a stop waypoint: the follower moves on then, with no reached_seq.
        if nav.finished:
            return
        index = self._visit_of_leg(nav.leg_index)
        if index != self._visit_index:
            self._visit_index = index
            self.runner.visit_started(self._segment[index], now_s)
            truncated = not self._plan.ends and not waits(self._segment[-1].nav)
            if truncated and index >= len(self._segment) - 2:
                self._start_follower(FlightMode.AUTO)  # a long run of visits (a lap forever): plan on from here

    def _segment_done(self, now_s: float) -> None:
        """The follower stopped at the segment's last visit: wait there, drive the next segment, or end."""
        last = self._segment[-1] if self._segment else None
        self.follower = None
        if last is not None and waits(last.nav):
            self._begin_wait(last)
        elif last is None or (self._plan.ends and last == self._plan.visits[-1]):
            self._mission_done()
        else:
            self._advance(last.next_seq)

    def _advance(self, from_seq: int) -> None:
        """Drive on from ``from_seq``, or end the mission when no navigation item is left there."""
        if not self.runner.plan(from_seq, max_visits=1).visits:
            self._plan = self.runner.plan(from_seq)
            self._mission_done()
            return
        self._start_follower(FlightMode.AUTO, from_seq)

    def utc_s_of_day(self, now_s: float) -> float | None:
        """The UTC time of day at ``now_s``, from the latest fix that carried one; None before any did."""
        if self._utc_at is None:
            return None
        utc_s, at_s = self._utc_at
        return (utc_s + now_s - at_s) % S_PER_DAY

    def _begin_wait(self, visit: Visit) -> None:
        """Hold the rover at the goal for the visit's time, the light flashing green: motors neutral, or (LOIT_WAITS 1)
        driving back to the goal when pushed off it."""
        self._wait = _Wait(visit)
        item = visit.nav
        # The goal the rover keeps to: the item's location, or (NAV_DELAY) where it stands when the wait begins.
        target = self.frame.to_en(item.lat_deg, item.lon_deg) if item.has_location and self.frame is not None \
            else None
        self._keeper = PositionKeeper(target)
        self.set_waiting_at_goal(visit.nav.seq)

    def _keep_position(self, now_s: float) -> tuple[Setpoint, bool]:
        """Waiting at a goal: stand, or (LOIT_WAITS 1, beyond LOIT_RADIUS) drive back to it (companion.nav.loiter).
        Only on a good position: riding a GPS dropout through, the rover stands. The setpoint, and whether the
        stern leads (the wheel command is turned round as for DO_SET_REVERSE)."""
        keeper = self._keeper
        if keeper is None or not self.loiter_config.at_waits or self.estimator is None \
                or not self.estimator.has_position or not self.gps_health.healthy:
            if keeper is not None:
                keeper.state = KeeperState.STANDING
            return STOP, False
        out = keeper.update(self.estimator.pose(now_s), now_s, self.loiter_config, self.follower_config)
        if out.started:
            self._events.append(DrivingBack(self._waiting_at if self.mode == FlightMode.AUTO else None,
                                            out.dist_m, out.reverse))
        return out.setpoint, out.reverse

    def _check_wait(self, now_s: float) -> None:
        wait = self._wait
        assert wait is not None
        if wait.since_s is None:  # the first control cycle held: the wait starts now
            utc_s = self.utc_s_of_day(now_s)
            wait.since_s, wait.duration_s = now_s, wait_s(wait.visit.nav, utc_s)
            if delays_until_time_of_day(wait.visit.nav):
                self._events.append(DelayUntilUtc(wait.visit.nav.seq, None if utc_s is None else wait.duration_s))
        self.runner.tick(now_s, 0.0)
        if now_s - wait.since_s < wait.duration_s:
            return
        self._wait = None
        self._keeper = None
        self.set_waiting_at_goal(None)
        self.runner.reached(wait.visit.nav.seq)
        self._advance(wait.visit.next_seq)

    def _legs_from(self, from_seq: int) -> list[MissionItem]:
        """The items AUTO would drive from ``from_seq``, in the order it drives them (jumps followed, every lap
        of a finite jump; a lap repeated forever twice): the fence checks their legs."""
        count = self.runner.count
        plan = self.runner.plan(from_seq, max_visits=4 * count + 4, through_waits=True)
        return [_driven_item(visit.nav) for visit in plan.visits if visit.nav.command != MAV_CMD_NAV_DELAY]

    def _on_runner_event(self, event: RunnerEvent) -> None:
        """The runner's reports, and the DO_ items' effects carried out as a ground station's commands are
        (DO_SET_HOME, the servo and relay outputs)."""
        now_s = self._now_s
        if isinstance(event, HomeRequest):
            if event.use_current:
                self.set_home(0.0, 0.0, 0.0, now_s, use_current=True)
            else:
                self.set_home(event.lat_deg, event.lon_deg, event.alt_m, now_s)
            return
        if isinstance(event, ServoOutput):
            result = self.set_servo(event.channel, event.pwm_us, now_s) if event.repeat is None else \
                self.repeat_servo(event.channel, event.pwm_us, event.repeat, event.cycle_s, now_s)
        elif isinstance(event, RelayOutput):
            result = self.set_relay(event.relay, event.state, now_s) if event.repeat is None else \
                self.repeat_relay(event.relay, event.repeat, event.cycle_s, now_s)
        else:
            self._events.append(event)
            return
        if isinstance(result.refusal, OutputRefusal):
            self._events.append(MissionItemFailed(event.seq, result.refusal))

    def _home_item(self) -> MissionItem:
        if self.home is not None:
            lat, lon, alt = self.home
        elif self.mission is not None:
            lat, lon, alt = self.mission.home.lat_deg, self.mission.home.lon_deg, self.mission.home.alt_m
        else:
            assert self.frame is not None
            lat, lon, alt = self.frame.origin_lat_deg, self.frame.origin_lon_deg, 0.0
        return MissionItem(seq=0, command=MAV_CMD_NAV_WAYPOINT, lat_deg=lat, lon_deg=lon, alt_m=alt)

    def _mission_done(self) -> None:
        self.runner.complete(self._plan.trailing)
        self._events.append(MissionComplete())
        last = self.previous_goal.seq if self.previous_goal is not None else None
        self._fire(ModeTrigger.MISSION_COMPLETE)
        if self.goal_state is GoalState.ARRIVED:
            self._events.append(GoalArrived(GoalState.ARRIVED, last))

    def _on_nav(self, nav: FollowerOutput, now_s: float) -> None:
        if self.mode == FlightMode.AUTO:
            self._on_auto_leg(nav, now_s)
        if nav.finished:
            if self.mode == FlightMode.AUTO:
                self._segment_done(now_s)
            elif self.mode == FlightMode.RTL:
                goal = self._rtl_goal
                self._events.append(RtlArrived(self._rtl_rally, goal.seq if goal else None, goal is not None))
                self._fire(ModeTrigger.HOME_REACHED)
            elif self.mode == FlightMode.GUIDED:
                self._events.append(GotoReached())
                if self.guided_target is not None:
                    self.previous_goal = PreviousGoal(*self.guided_target, None)
                    if self.frame is not None:
                        self._keeper = PositionKeeper(self.frame.to_en(*self.guided_target))
                self.guided_target = None
                self.follower = None
                self._goto_arrived = True
                self._events.append(GoalArrived(GoalState.ARRIVED, None))

    def _goal_reached(self, seq: int) -> None:
        """A mission item with a position was reached: the goal RTL_TARGET 3 drives back to."""
        item = next((i for i in self.mission.items if i.seq == seq), None) if self.mission is not None else None
        if item is not None and item.is_nav and math.isfinite(item.lat_deg) and math.isfinite(item.lon_deg) \
                and (item.lat_deg, item.lon_deg) != (0.0, 0.0):
            self.previous_goal = PreviousGoal(item.lat_deg, item.lon_deg, seq)

    def _manual_setpoint(self, now_s: float) -> Setpoint:
        if self._manual_s is None or now_s - self._manual_s > MANUAL_TIMEOUT_S:
            return STOP
        return Teleop(*self._manual)

    def _check_failsafes(self, now_s: float) -> None:
        self._check_gps(now_s)
        self._check_heading(now_s)
        gcs_enable = int(self.params.get("FS_GCS_ENABLE", 0.0))
        timeout = self.params.get("FS_GCS_TIMEOUT", 5.0)
        if (gcs_enable and self.armed and not self._gcs_failsafe and self._last_gcs_s is not None
                and now_s - self._last_gcs_s > timeout):
            self._gcs_failsafe = True
            # FS_GCS_ENABLE 2 (ArduPilot's "Enabled Continue with Mission in Auto"): AUTO goes on, reported.
            continuing = gcs_enable == GCS_FS_CONTINUE_IN_AUTO and self.mode == FlightMode.AUTO
            action = FailsafeAction.REPORT if continuing else int(self.params.get("FS_ACTION", 2.0))
            self._failsafe(FailsafeKind.GCS_LOST, action)
        self._check_battery(now_s)
        self._check_fence(now_s)

    def _check_heading(self, now_s: float) -> None:
        """The heading failsafe: no compass or IMU heading for HEADING_TIMEOUT_S, or the IMU failed, while
        driving: hold (no leg can be followed without a heading, RTL neither). Cleared when it is back."""
        lost = (self._heading_s is None or now_s - self._heading_s > HEADING_TIMEOUT_S
                or (self.imu_configured and self.imu_fault is not None))
        if not lost:
            if self._heading_failsafe:
                self._heading_failsafe = False
                self._events.append(FailsafeCleared(FailsafeKind.HEADING_LOST))
            return
        if self.armed and self.mode in DRIVING_MODES:  # also when a driving mode is selected again meanwhile
            self._heading_failsafe = True
            self._failsafe(FailsafeKind.HEADING_LOST, FailsafeAction.HOLD)

    def _check_battery(self, now_s: float) -> None:
        """ArduPilot's battery failsafe (companion.battery): BATT_FS_LOW_ACT, then BATT_FS_CRT_ACT."""
        reached = self.battery.update(self.base.battery_v, now_s, self.armed)
        if reached is BatteryLevel.LOW:
            self._failsafe(FailsafeKind.BATTERY_LOW, int(self.params.get("BATT_FS_LOW_ACT", 0.0)),
                           battery_v=self.base.battery_v)
        elif reached is BatteryLevel.CRITICAL:
            self._failsafe(FailsafeKind.BATTERY_CRITICAL, int(self.params.get("BATT_FS_CRT_ACT", 0.0)),
                           battery_v=self.base.battery_v)

    @property
    def active_failsafes(self) -> frozenset[FailsafeKind]:
        """The failsafes in effect now (HEARTBEAT says MAV_STATE_CRITICAL while there is one, as ArduPilot).

        A battery level reached before the last arm is not counted (SYS_STATUS and BATTERY_STATUS still
        say it): QGroundControl shows its emergency stop only to a vehicle it saw ACTIVE after arming,
        and a latched level would keep a re-armed rover CRITICAL from its first heartbeat on.
        """
        active = set()
        if self._gcs_failsafe:
            active.add(FailsafeKind.GCS_LOST)
        if self._heading_failsafe:
            active.add(FailsafeKind.HEADING_LOST)
        if self.armed and self.gps_health.state is GpsState.LOST:
            active.add(FailsafeKind.GPS_LOST)
        if self.battery.level > self._battery_level_at_arm:
            active.add(FailsafeKind.BATTERY_CRITICAL if self.battery.level is BatteryLevel.CRITICAL
                       else FailsafeKind.BATTERY_LOW)
        return frozenset(active)

    def _check_gps(self, now_s: float) -> None:
        """The GPS failsafe (companion.gps_health): ride a dropout through on the estimate, hold past
        FS_DR_TIMEOUT (or with the estimate too uncertain), and when the GPS is back resume the mode it
        held (FS_GPS_RESUME 1) or wait for the operator (0)."""
        sigma_m = self.estimator.pose(now_s).pos_sigma_m if self.estimator is not None else math.inf
        change = self.gps_health.update(now_s, sigma_m)
        driving = self.armed and self.mode in DRIVING_MODES
        if change is not None and change.state is GpsState.DEGRADED and driving:
            self._events.append(GpsDegraded(change))
        elif change is not None and change.state is GpsState.OK and change.was is not GpsState.OK:
            self._gps_recovered(change, driving)
        if driving and self.gps_health.state is GpsState.LOST:
            # Also when the operator selects a driving mode again while it is lost (RTL needs a position too).
            held_from = self.mode
            gps = change if change is not None else self.gps_health.lost_change(now_s)
            self._failsafe(FailsafeKind.GPS_LOST, FailsafeAction.HOLD, gps=gps)
            if self.mode == FlightMode.HOLD:
                self._gps_held_from = held_from

    def _lag_commanded_speed(self, command: MotorCommand, now_s: float) -> None:
        """The speed the motors are commanded (mean duty x MOT_FULL_SPEED), through about their 0.3 s lag."""
        target_mps = 0.5 * (command.left + command.right) * self.follower_config.full_speed_mps
        self._command_target_mps = target_mps
        dt_s = max(0.0, now_s - self._speed_t_s) if self._speed_t_s is not None else 0.0
        self._speed_t_s = now_s
        self._commanded_speed_mps += (target_mps - self._commanded_speed_mps) * (1.0 - math.exp(-dt_s / 0.3))

    def _gps_recovered(self, change: GpsChange, driving: bool) -> None:
        held_from, self._gps_held_from = self._gps_held_from, None
        held = (held_from is not None and self.armed and self.mode == FlightMode.HOLD
                and self.mode_reason == ModeReason.GPS_LOST)  # nobody changed the mode since
        if not held and not driving:
            return
        resumed = None
        if held and self.params.get("FS_GPS_RESUME", 1.0) != 0.0:
            assert held_from is not None
            if self._fire(_GPS_RESUME[held_from]).mode is not None:
                resumed = held_from
        self._events.append(GpsRecovered(change.outage_s, held, resumed))

    def _check_fence(self, now_s: float) -> None:
        """ArduPilot Rover's fence: on a breach while armed, FENCE_ACTION (report, RTL or hold).

        MANUAL is left alone (the driver brings the rover back), and so is an RTL already heading
        home. A breach is reported once; leaving the fence again after coming back is a new one.
        """
        if not self.fence_enabled:
            self.fence_breach = None
            return
        ll = self.position_ll(now_s)
        breach = self.fence.breach_of(*ll) if ll is not None else None
        was, self.fence_breach = self.fence_breach, breach  # also while disarmed: SYS_STATUS shows it
        if breach is None or was is not None or not self.armed:
            return
        self._failsafe(FailsafeKind.FENCE_BREACH, int(self.params.get("FENCE_ACTION", 2.0)), breach)


@dataclass(slots=True)
class _Wait:
    """AUTO holds the rover at ``visit`` for its wait, ``duration_s`` (runner.wait_s; NAV_LOITER_UNLIM for
    ever), from the first control cycle it held (``since_s``), when the duration is worked out."""

    visit: Visit
    since_s: float | None = None
    duration_s: float = 0.0


def _driven_item(item: MissionItem) -> MissionItem:
    """A visit as the followers drive it: to its location and stop there when it waits (the vehicle holds,
    not the follower: every follower stops on its last leg); RTL as it is."""
    if item.has_location:
        return MissionItem(seq=item.seq, command=MAV_CMD_NAV_WAYPOINT, frame=item.frame, param2=item.param2
                           if item.command == MAV_CMD_NAV_WAYPOINT else 0.0, lat_deg=item.lat_deg,
                           lon_deg=item.lon_deg, alt_m=item.alt_m, autocontinue=item.autocontinue)
    return item


_GPS_RESUME = {FlightMode.AUTO: ModeTrigger.GPS_RESUME_AUTO, FlightMode.RTL: ModeTrigger.GPS_RESUME_RTL,
               FlightMode.GUIDED: ModeTrigger.GPS_RESUME_GUIDED}


def distance_home_m(vehicle: Vehicle, now_s: float) -> float | None:
    ll = vehicle.position_ll(now_s)
    if ll is None or vehicle.home is None:
        return None
    return haversine_m(ll[0], ll[1], vehicle.home[0], vehicle.home[1])
