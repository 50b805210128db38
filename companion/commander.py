"""The commander: arming, modes and failsafes as explicit transition tables.

Owns the rules of what the rover may do, as h11 keeps its connection states: every mode change is a
(mode, trigger) entry of ``MODE_TRANSITIONS``, every arming change an (arm state, trigger) entry of
``ARM_TRANSITIONS`` (an arm must also pass ``ARM_GUARDS``, in order), and what a failsafe does is an
entry of ``FAILSAFE_RESPONSES``. A missing entry is an illegal transition: a request is refused with
a MAV_RESULT, a failsafe changes no mode (it is only reported). Guards (``MODE_GUARDS``) are
conditions on the vehicle that a target mode needs; a guard that fails refuses the change with the
guard's MAV_RESULT. docs/modes.md draws these tables, and tests/test_commander.py reads them.

The commander holds no vehicle state: ``mode_change``, ``arm_change`` and ``arm_refusal`` are pure
functions of the tables, the current state and a ``Conditions`` / ``ArmConditions`` snapshot.
Reasons and refusals are enums; the sentences a person reads are made from them at the
ground-station edge (companion.mavlink.texts).
"""

from __future__ import annotations

import enum
from collections.abc import Mapping
from dataclasses import dataclass

__all__ = [
    "ACCEPTED", "ARM_GUARDS", "ARM_TRANSITIONS", "DENIED", "DRIVING_MODES", "FAILED", "FAILSAFE_RESPONSES",
    "GUARD_RESULTS", "MODE_GUARDS", "MODE_TRANSITIONS", "TEMPORARILY_REJECTED", "TRIGGER_REASONS", "UNSUPPORTED",
    "ArmConditions", "ArmGuard", "ArmState", "ArmTrigger", "Conditions", "FailsafeAction", "FailsafeKind",
    "FlightMode", "Guard", "ModeDecision", "ModeReason", "ModeTrigger", "arm_change", "arm_refusal",
    "failsafe_mode_change", "failsafe_trigger", "mode_change", "mode_table_markdown", "request_trigger",
]

# MAV_RESULT
ACCEPTED = 0
TEMPORARILY_REJECTED = 1
DENIED = 2
UNSUPPORTED = 3
FAILED = 4


class FlightMode(enum.IntEnum):
    """ArduPilot Rover custom_mode numbers."""

    MANUAL = 0
    HOLD = 4
    AUTO = 10
    RTL = 11
    GUIDED = 15


DRIVING_MODES = (FlightMode.AUTO, FlightMode.RTL, FlightMode.GUIDED)


class ModeReason(enum.Enum):
    """Why the mode changed (``ModeChanged.reason``; ``Vehicle.mode_reason`` keeps the last one)."""

    START = "start"  # the mode at power-on (HOLD), before any change
    REQUESTED = "requested"  # a ground station selected it (SET_MODE, DO_SET_MODE)
    MISSION_START = "mission_start"  # MAV_CMD_MISSION_START
    GO_TO = "go_to"  # DO_REPOSITION or a guided MISSION_ITEM (current=2)
    MISSION_COMPLETE = "mission_complete"  # AUTO finished its last item
    MISSION_CLEARED = "mission_cleared"  # the mission being driven was replaced by one with no waypoint
    LEGS_CROSS_FENCE = "legs_cross_fence"  # it was replaced by one whose legs cross the fence (FENCE_ENABLE)
    HOME_REACHED = "home_reached"  # RTL arrived (at home or the nearer rally point)
    GPS_LOST = "gps_lost"
    GPS_RECOVERED = "gps_recovered"  # the GPS failsafe's HOLD ended by itself (FS_GPS_RESUME 1)
    BASE_LINK_LOST = "base_link_lost"
    GCS_LOST = "gcs_lost"
    FENCE_BREACH = "fence_breach"
    HEADING_LOST = "heading_lost"  # no heading (compass or IMU) while driving
    BATTERY_FAILSAFE = "battery_failsafe"  # BATT_FS_LOW_ACT or BATT_FS_CRT_ACT (ArduPilot's BATTERY_FAILSAFE)


class ModeTrigger(enum.Enum):
    """What can change the mode: requests, mission progress and failsafe responses."""

    SELECT_MANUAL = "select_manual"
    SELECT_HOLD = "select_hold"
    SELECT_AUTO = "select_auto"
    SELECT_RTL = "select_rtl"
    SELECT_GUIDED = "select_guided"
    MISSION_START = "mission_start"
    GO_TO = "go_to"
    MISSION_COMPLETE = "mission_complete"
    MISSION_CLEARED = "mission_cleared"
    LEGS_CROSS_FENCE = "legs_cross_fence"
    HOME_REACHED = "home_reached"
    GPS_LOST = "gps_lost"
    GPS_RESUME_AUTO = "gps_resume_auto"  # the GPS is back after its failsafe held AUTO (FS_GPS_RESUME 1)
    GPS_RESUME_RTL = "gps_resume_rtl"
    GPS_RESUME_GUIDED = "gps_resume_guided"
    BASE_LINK_LOST = "base_link_lost"
    HEADING_LOST = "heading_lost"
    GCS_LOST_HOLD = "gcs_lost_hold"
    GCS_LOST_RTL = "gcs_lost_rtl"
    FENCE_BREACH_HOLD = "fence_breach_hold"
    FENCE_BREACH_RTL = "fence_breach_rtl"
    BATTERY_HOLD = "battery_hold"
    BATTERY_RTL = "battery_rtl"


TRIGGER_REASONS: Mapping[ModeTrigger, ModeReason] = {
    ModeTrigger.SELECT_MANUAL: ModeReason.REQUESTED,
    ModeTrigger.SELECT_HOLD: ModeReason.REQUESTED,
    ModeTrigger.SELECT_AUTO: ModeReason.REQUESTED,
    ModeTrigger.SELECT_RTL: ModeReason.REQUESTED,
    ModeTrigger.SELECT_GUIDED: ModeReason.REQUESTED,
    ModeTrigger.MISSION_START: ModeReason.MISSION_START,
    ModeTrigger.GO_TO: ModeReason.GO_TO,
    ModeTrigger.MISSION_COMPLETE: ModeReason.MISSION_COMPLETE,
    ModeTrigger.MISSION_CLEARED: ModeReason.MISSION_CLEARED,
    ModeTrigger.LEGS_CROSS_FENCE: ModeReason.LEGS_CROSS_FENCE,
    ModeTrigger.HOME_REACHED: ModeReason.HOME_REACHED,
    ModeTrigger.GPS_LOST: ModeReason.GPS_LOST,
    ModeTrigger.GPS_RESUME_AUTO: ModeReason.GPS_RECOVERED,
    ModeTrigger.GPS_RESUME_RTL: ModeReason.GPS_RECOVERED,
    ModeTrigger.GPS_RESUME_GUIDED: ModeReason.GPS_RECOVERED,
    ModeTrigger.BASE_LINK_LOST: ModeReason.BASE_LINK_LOST,
    ModeTrigger.HEADING_LOST: ModeReason.HEADING_LOST,
    ModeTrigger.GCS_LOST_HOLD: ModeReason.GCS_LOST,
    ModeTrigger.GCS_LOST_RTL: ModeReason.GCS_LOST,
    ModeTrigger.FENCE_BREACH_HOLD: ModeReason.FENCE_BREACH,
    ModeTrigger.FENCE_BREACH_RTL: ModeReason.FENCE_BREACH,
    ModeTrigger.BATTERY_HOLD: ModeReason.BATTERY_FAILSAFE,
    ModeTrigger.BATTERY_RTL: ModeReason.BATTERY_FAILSAFE,
}

_SELECT = {
    FlightMode.MANUAL: ModeTrigger.SELECT_MANUAL,
    FlightMode.HOLD: ModeTrigger.SELECT_HOLD,
    FlightMode.AUTO: ModeTrigger.SELECT_AUTO,
    FlightMode.RTL: ModeTrigger.SELECT_RTL,
    FlightMode.GUIDED: ModeTrigger.SELECT_GUIDED,
}
_ALL = tuple(FlightMode)
_M, _H, _A, _R, _G = FlightMode.MANUAL, FlightMode.HOLD, FlightMode.AUTO, FlightMode.RTL, FlightMode.GUIDED


def _rows() -> dict[FlightMode, dict[ModeTrigger, FlightMode]]:
    table: dict[FlightMode, dict[ModeTrigger, FlightMode]] = {mode: {} for mode in _ALL}
    for mode in _ALL:
        row = table[mode]
        for target, trigger in _SELECT.items():
            if target != mode:  # selecting the mode the rover is in is accepted and changes nothing
                row[trigger] = target
        row[ModeTrigger.MISSION_START] = _A  # in AUTO: the mission restarts, the mode is entered again
        row[ModeTrigger.GO_TO] = _G  # in GUIDED: a new target
        if mode not in (_H, _R):  # ArduPilot Rover takes no GCS failsafe action in HOLD or RTL
            row[ModeTrigger.GCS_LOST_RTL] = _R  # FS_ACTION 1
            row[ModeTrigger.GCS_LOST_HOLD] = _H  # FS_ACTION 2, MANUAL included
        if mode != _R:
            row[ModeTrigger.BATTERY_RTL] = _R  # BATT_FS_*_ACT 1, from any mode (ArduPilot's)
        if mode != _H:
            row[ModeTrigger.BATTERY_HOLD] = _H  # BATT_FS_*_ACT 2, an RTL included
    table[_A][ModeTrigger.MISSION_COMPLETE] = _H
    table[_A][ModeTrigger.MISSION_CLEARED] = _H
    table[_A][ModeTrigger.LEGS_CROSS_FENCE] = _H
    table[_R][ModeTrigger.LEGS_CROSS_FENCE] = _H  # planning around zones (OA_TYPE 2) found no path home
    table[_G][ModeTrigger.LEGS_CROSS_FENCE] = _H  # ... or to the go-to point
    table[_R][ModeTrigger.HOME_REACHED] = _H
    for mode in DRIVING_MODES:  # MANUAL is left to the driver, HOLD already stands still
        table[mode][ModeTrigger.GPS_LOST] = _H
        table[mode][ModeTrigger.BASE_LINK_LOST] = _H
        table[mode][ModeTrigger.HEADING_LOST] = _H  # no heading: no leg can be followed, RTL neither
    # Only from HOLD: the vehicle fires these only while the GPS failsafe's HOLD is still in effect.
    table[_H][ModeTrigger.GPS_RESUME_AUTO] = _A
    table[_H][ModeTrigger.GPS_RESUME_RTL] = _R
    table[_H][ModeTrigger.GPS_RESUME_GUIDED] = _G
    for mode in (_A, _G):  # ArduPilot Rover: a fence breach in MANUAL (or an RTL already going home) is reported
        table[mode][ModeTrigger.FENCE_BREACH_HOLD] = _H
        table[mode][ModeTrigger.FENCE_BREACH_RTL] = _R
    return table


MODE_TRANSITIONS: Mapping[FlightMode, Mapping[ModeTrigger, FlightMode]] = _rows()
"""mode -> trigger -> new mode. A missing entry: a request is refused, a failsafe only reported."""


class Guard(enum.Enum):
    """A condition a target mode needs; its MAV_RESULT when it fails is ``GUARD_RESULTS``'s."""

    POSITION = "position"  # the estimator has a GPS position
    MISSION = "mission"  # a stored mission with at least one waypoint
    HOME = "home"  # a home position
    ARMED = "armed"  # MISSION_START needs the rover armed
    LEGS_IN_FENCE = "legs_in_fence"  # armed with FENCE_ENABLE: no mission leg crosses the fence


MODE_GUARDS: Mapping[ModeTrigger, tuple[Guard, ...]] = {
    ModeTrigger.SELECT_AUTO: (Guard.POSITION, Guard.MISSION, Guard.LEGS_IN_FENCE),
    ModeTrigger.SELECT_RTL: (Guard.POSITION, Guard.HOME),
    ModeTrigger.SELECT_GUIDED: (Guard.POSITION,),
    ModeTrigger.MISSION_START: (Guard.MISSION, Guard.ARMED, Guard.LEGS_IN_FENCE),
    ModeTrigger.GO_TO: (Guard.POSITION,),
    ModeTrigger.GCS_LOST_RTL: (Guard.POSITION, Guard.HOME),
    ModeTrigger.GPS_RESUME_AUTO: (Guard.POSITION, Guard.MISSION),
    ModeTrigger.GPS_RESUME_RTL: (Guard.POSITION, Guard.HOME),
    ModeTrigger.GPS_RESUME_GUIDED: (Guard.POSITION,),
    ModeTrigger.FENCE_BREACH_RTL: (Guard.HOME,),
    ModeTrigger.BATTERY_RTL: (Guard.POSITION, Guard.HOME),
}
GUARD_RESULTS: Mapping[Guard, int] = {
    Guard.POSITION: TEMPORARILY_REJECTED, Guard.MISSION: DENIED, Guard.HOME: DENIED, Guard.ARMED: DENIED,
    Guard.LEGS_IN_FENCE: DENIED,
}


@dataclass(frozen=True, slots=True)
class Conditions:
    """What the guards look at, taken from the vehicle when a trigger arrives."""

    has_position: bool
    has_mission: bool
    has_home: bool
    armed: bool
    legs_in_fence: bool = True  # False: armed, FENCE_ENABLE, and a leg of the mission crosses the fence

    def holds(self, guard: Guard) -> bool:
        return {Guard.POSITION: self.has_position, Guard.MISSION: self.has_mission, Guard.HOME: self.has_home,
                Guard.ARMED: self.armed, Guard.LEGS_IN_FENCE: self.legs_in_fence}[guard]


@dataclass(frozen=True, slots=True)
class ModeDecision:
    """The commander's answer: the mode to enter (None: stay), or the MAV_RESULT and failed guard."""

    code: int
    mode: FlightMode | None = None
    reason: ModeReason | None = None
    failed: Guard | None = None  # the guard that refused it; None with a refusal: no such transition

    @property
    def ok(self) -> bool:
        return self.code == ACCEPTED


def request_trigger(mode: FlightMode) -> ModeTrigger:
    """The trigger of a ground station selecting ``mode``."""
    return _SELECT[mode]


def mode_change(mode: FlightMode, trigger: ModeTrigger, conditions: Conditions) -> ModeDecision:
    """Look (mode, trigger) up: the new mode, or why not. Guards are tried in the table's order."""
    if trigger == _SELECT[mode]:
        return ModeDecision(ACCEPTED)  # already in it: accepted, nothing changes
    target = MODE_TRANSITIONS[mode].get(trigger)
    if target is None:
        return ModeDecision(DENIED)
    for guard in MODE_GUARDS.get(trigger, ()):
        if not conditions.holds(guard):
            return ModeDecision(GUARD_RESULTS[guard], failed=guard)
    return ModeDecision(ACCEPTED, target, TRIGGER_REASONS[trigger])


class FailsafeKind(enum.Enum):
    """What a failsafe watches (``FailsafeTriggered.kind``)."""

    GPS_LOST = "gps_lost"  # lost or degraded past FS_DR_TIMEOUT, or the estimate too uncertain (gps_health)
    BASE_LINK_LOST = "base_link_lost"  # BASE_STATUS stopped arriving
    HEADING_LOST = "heading_lost"  # no compass or IMU heading for HEADING_TIMEOUT_S, or the IMU failed
    GCS_LOST = "gcs_lost"  # no ground-station HEARTBEAT for FS_GCS_TIMEOUT (FS_GCS_ENABLE)
    FENCE_BREACH = "fence_breach"  # outside the fence (FENCE_ENABLE)
    BATTERY_LOW = "battery_low"  # below BATT_LOW_VOLT for BATT_LOW_TIMER (BATT_FS_LOW_ACT)
    BATTERY_CRITICAL = "battery_critical"  # below BATT_CRT_VOLT for BATT_LOW_TIMER (BATT_FS_CRT_ACT)


class FailsafeAction(enum.IntEnum):
    """FS_ACTION, FENCE_ACTION and BATT_FS_LOW_ACT / BATT_FS_CRT_ACT values (ArduPilot Rover's)."""

    REPORT = 0
    RTL = 1
    HOLD = 2


FAILSAFE_RESPONSES: Mapping[tuple[FailsafeKind, FailsafeAction], ModeTrigger] = {
    (FailsafeKind.GPS_LOST, FailsafeAction.HOLD): ModeTrigger.GPS_LOST,
    (FailsafeKind.BASE_LINK_LOST, FailsafeAction.HOLD): ModeTrigger.BASE_LINK_LOST,
    (FailsafeKind.HEADING_LOST, FailsafeAction.HOLD): ModeTrigger.HEADING_LOST,
    (FailsafeKind.GCS_LOST, FailsafeAction.HOLD): ModeTrigger.GCS_LOST_HOLD,
    (FailsafeKind.GCS_LOST, FailsafeAction.RTL): ModeTrigger.GCS_LOST_RTL,
    (FailsafeKind.FENCE_BREACH, FailsafeAction.HOLD): ModeTrigger.FENCE_BREACH_HOLD,
    (FailsafeKind.FENCE_BREACH, FailsafeAction.RTL): ModeTrigger.FENCE_BREACH_RTL,
    (FailsafeKind.BATTERY_LOW, FailsafeAction.HOLD): ModeTrigger.BATTERY_HOLD,
    (FailsafeKind.BATTERY_LOW, FailsafeAction.RTL): ModeTrigger.BATTERY_RTL,
    (FailsafeKind.BATTERY_CRITICAL, FailsafeAction.HOLD): ModeTrigger.BATTERY_HOLD,
    (FailsafeKind.BATTERY_CRITICAL, FailsafeAction.RTL): ModeTrigger.BATTERY_RTL,
}
"""(kind, action) -> the mode trigger it fires; REPORT (and GPS or base loss: always HOLD) has none."""


def failsafe_trigger(kind: FailsafeKind, action: int) -> ModeTrigger | None:
    """The trigger a failsafe fires for an action parameter value (unknown values act as HOLD)."""
    try:
        chosen = FailsafeAction(action)
    except ValueError:
        chosen = FailsafeAction.HOLD
    return FAILSAFE_RESPONSES.get((kind, chosen))


def failsafe_mode_change(mode: FlightMode, kind: FailsafeKind, action: int,
                         conditions: Conditions) -> ModeDecision:
    """What a failsafe does: its trigger's transition; an RTL whose guards fail falls back to HOLD."""
    trigger = failsafe_trigger(kind, action)
    if trigger is None:
        return ModeDecision(DENIED)
    decision = mode_change(mode, trigger, conditions)
    if not decision.ok and decision.failed is not None and trigger in _RTL_FALLBACK:
        decision = mode_change(mode, _RTL_FALLBACK[trigger], conditions)
    return decision


_RTL_FALLBACK = {ModeTrigger.GCS_LOST_RTL: ModeTrigger.GCS_LOST_HOLD,
                 ModeTrigger.FENCE_BREACH_RTL: ModeTrigger.FENCE_BREACH_HOLD,
                 ModeTrigger.BATTERY_RTL: ModeTrigger.BATTERY_HOLD}


class ArmState(enum.Enum):
    DISARMED = "disarmed"
    ARMED = "armed"


class ArmTrigger(enum.Enum):
    ARM = "arm"  # COMPONENT_ARM_DISARM p1=1 (pre-arm checks apply unless forced or ARMING_CHECK=0)
    DISARM = "disarm"  # p1=0
    KILL = "kill"  # E-stop (p2=21196) or DO_FLIGHTTERMINATION: disarm and latch the base
    BASE_KILLED = "base_killed"  # BASE_STATUS shows the base latched (its e-stop input, or our kill)


ARM_TRANSITIONS: Mapping[ArmState, Mapping[ArmTrigger, ArmState]] = {
    ArmState.DISARMED: {ArmTrigger.ARM: ArmState.ARMED, ArmTrigger.KILL: ArmState.DISARMED},
    ArmState.ARMED: {ArmTrigger.DISARM: ArmState.DISARMED, ArmTrigger.KILL: ArmState.DISARMED,
                     ArmTrigger.BASE_KILLED: ArmState.DISARMED},
}
"""arm state -> trigger -> new state. A missing entry changes nothing (arming when armed is accepted)."""


def arm_change(state: ArmState, trigger: ArmTrigger) -> ArmState | None:
    """The new arm state, or None when the trigger does not change it."""
    return ARM_TRANSITIONS[state].get(trigger)


class ArmGuard(enum.Enum):
    """A condition ``ArmTrigger.ARM`` needs (docs/safety.md's latch rule 4, docs/modes.md)."""

    ESTOP_RELEASED = "estop released"  # the base's hardware e-stop input: nothing skips it
    PREARM_CHECKS = "pre-arm checks"  # skipped by a force-arm (param2 2989) or ARMING_CHECK = 0
    MISSION_CLEAR_OF_FENCE = "mission clear of fence"  # AUTO's legs vs the fence: FENCE_ENABLE is its switch


ARM_GUARDS: tuple[ArmGuard, ...] = (ArmGuard.ESTOP_RELEASED, ArmGuard.PREARM_CHECKS, ArmGuard.MISSION_CLEAR_OF_FENCE)
"""The guards of an arm, in the order they are checked: the first that fails refuses (DENIED)."""


@dataclass(frozen=True, slots=True)
class ArmConditions:
    """What the arm guards read, a snapshot the vehicle takes at the request."""

    estop_input: bool  # the base reports its e-stop input active
    prearm_ok: bool  # every pre-arm check passes
    checks_skipped: bool  # a force-arm, or ARMING_CHECK = 0
    mission_clear_of_fence: bool  # no leg of the mission AUTO would drive crosses the fence (or no fence)

    def holds(self, guard: ArmGuard) -> bool:
        if guard is ArmGuard.ESTOP_RELEASED:
            return not self.estop_input
        if guard is ArmGuard.PREARM_CHECKS:
            return self.prearm_ok or self.checks_skipped
        return self.mission_clear_of_fence


def arm_refusal(conditions: ArmConditions) -> ArmGuard | None:
    """The first arm guard that fails, or None: the arm may go ahead."""
    return next((guard for guard in ARM_GUARDS if not conditions.holds(guard)), None)


def mode_table_markdown() -> str:
    """``MODE_TRANSITIONS`` as a Markdown table (trigger rows, mode columns, with guards): docs/modes.md's."""
    modes = tuple(FlightMode)
    lines = ["| trigger (reason) | guards | " + " | ".join(m.name for m in modes) + " |",
             "|---|---|" + "---|" * len(modes)]
    for trigger in ModeTrigger:
        guards = ", ".join(g.value for g in MODE_GUARDS.get(trigger, ())) or "-"
        cells = []
        for mode in modes:
            target = MODE_TRANSITIONS[mode].get(trigger)
            cells.append(target.name if target is not None else ("=" if trigger == _SELECT.get(mode) else "-"))
        lines.append(f"| {trigger.value} ({TRIGGER_REASONS[trigger].value}) | {guards} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"
