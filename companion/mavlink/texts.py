"""Sentences for people, made from the vehicle's typed events and refusals at the ground-station edge.

Owns the words of every STATUSTEXT the vehicle's events turn into: ``event_text(event)`` gives the
(MAV_SEVERITY, text) of an event, or None for events that are not said (a mode change is shown by
the HEARTBEAT, an item reached by MISSION_ITEM_REACHED); ``refusal_text`` words why a request was
refused (companion.refusals). Nothing in companion/ reads these sentences
back for a decision: the decisions are the enums the events carry.
"""

from __future__ import annotations

from pymavlink.dialects.v20 import ardupilotmega as mavlink

from companion.commander import ArmTrigger, FailsafeKind, FlightMode, Guard
from companion.gps_health import GpsChange, GpsProblem
from companion.gps_rtcm import CorrectionsEvent
from companion.io.mpu9255 import ImuFault
from companion.io.ntrip import NtripRefusal
from companion.io.storage import WriteFailed
from companion.io.ublox_config import SEARCH_BAUDS, SILENCE_S, ConfigEvent, ConfigEventKind
from companion.mavlink.base import BasePortEvent
from companion.mavlink.signing import SetupOutcome, SetupResult, SigningCounts
from companion.nav.fence import BreachKind, FenceBreach
from companion.nav.fence_legs import LegCrossing
from companion.outputs import SERVO_CHANNELS, AuxOutputs, OutputKind, OutputProblem, OutputRefusal
from companion.outputs_echo import EchoProblem
from companion.refusals import (
    BadPosition,
    EstopEngaged,
    GuardFailed,
    InvalidParam,
    MessageNotStreamed,
    MissionCrossesFence,
    MissionStartRefused,
    NoPosition,
    NoSuchItem,
    ParamExpected,
    PrearmRefused,
    Refusal,
    Request,
    SpeedImpossible,
    UnsupportedMode,
)
from companion.safety import BaseKillSource, KillRequest
from companion.status_light import GoalState
from companion.vehicle import (
    Armed,
    BaseKillCleared,
    BaseKillLatched,
    BaseLinkUp,
    BaseOutputsNotApplied,
    DelayUntilUtc,
    Disarmed,
    DrivingBack,
    EstopPressed,
    FailsafeCleared,
    FailsafeTriggered,
    GoalArrived,
    GotoReached,
    GpsDegraded,
    GpsRecovered,
    KillRequested,
    LegsCrossFence,
    MissionComplete,
    MissionItemFailed,
    PrearmFailed,
    PrearmProblem,
    RtlArrived,
    RtlTarget,
    VehicleEvent,
)

__all__ = ["base_port_text", "corrections_text", "ntrip_text", "event_text", "failsafe_text", "gps_text", "kill_text",
           "leg_text", "outputs_echo_text", "prearm_text",
           "refusal_text", "setup_signing_text", "signing_counts_text", "signing_not_saved_text", "unsaved_home_text",
           "unsaved_params_text", "ublox_text"]

_KILL_REQUEST_WORDS = {KillRequest.EMERGENCY_STOP: "Emergency stop",
                       KillRequest.FLIGHT_TERMINATION: "Flight termination"}
_KILL_SOURCE_WORDS = {BaseKillSource.NONE: "unknown source", BaseKillSource.COMMAND: "companion command",
                      BaseKillSource.ESTOP_INPUT: "hardware e-stop input"}

_FAILSAFE_WORDS = {FailsafeKind.GPS_LOST: "GPS lost", FailsafeKind.BASE_LINK_LOST: "Base link lost",
                   FailsafeKind.GCS_LOST: "Ground station lost", FailsafeKind.FENCE_BREACH: "Fence breach",
                   FailsafeKind.BATTERY_LOW: "Battery low", FailsafeKind.BATTERY_CRITICAL: "Battery critical",
                   FailsafeKind.HEADING_LOST: "Heading lost"}
_RESPONSE_WORDS = {FlightMode.HOLD: "holding", FlightMode.RTL: "returning home"}
_CLEARED_WORDS = {FailsafeKind.GCS_LOST: "Ground station link regained", FailsafeKind.GPS_LOST: "GPS regained",
                  FailsafeKind.BASE_LINK_LOST: "Base link up", FailsafeKind.FENCE_BREACH: "Back inside the fence",
                  FailsafeKind.BATTERY_LOW: "Battery no longer low",
                  FailsafeKind.BATTERY_CRITICAL: "Battery no longer critical",
                  FailsafeKind.HEADING_LOST: "Heading regained"}

_PREARM_WORDS = {PrearmProblem.NO_GPS_FIX: "no GPS fix", PrearmProblem.GPS_NOT_FOUND: "GPS not found at any baud",
                 PrearmProblem.POSITION_NOT_SETTLED: "position estimate not "
                 "settled", PrearmProblem.NO_COMPASS: "no compass", PrearmProblem.BASE_LINK_DOWN: "base link down",
                 PrearmProblem.ESTOP_ENGAGED: "hardware e-stop engaged",
                 PrearmProblem.NO_MISSION: "no mission with a waypoint", PrearmProblem.FENCE_BREACH: "fence",
                 PrearmProblem.GPS_DEGRADED: "GPS degraded", PrearmProblem.GPS_HDOP_HIGH: "GPS HDOP over "
                 "GPS_HDOP_GOOD",
                 PrearmProblem.BATTERY_LOW: "battery below BATT_LOW_VOLT",
                 PrearmProblem.BATTERY_CRITICAL: "battery below BATT_CRT_VOLT",
                 PrearmProblem.IMU_STARTING: "IMU starting, keep still",
                 PrearmProblem.COMPASS_CALIBRATING: "compass calibration running",
                 PrearmProblem.ACCEL_CALIBRATING: "accel calibration running",
                 PrearmProblem.NO_RTK: "GPS not RTK (ARMING_RTK 1)",
                 PrearmProblem.RTK_NOT_FIXED: "GPS not RTK fixed (ARMING_RTK 2)"}
_IMU_FAULT_WORDS = {ImuFault.NO_DEVICE: "IMU not found on I2C", ImuFault.WRONG_DEVICE: "IMU not an MPU-9250/9255",
                    ImuFault.NO_MAGNETOMETER: "IMU compass (AK8963) missing", ImuFault.SILENT: "IMU silent"}


def prearm_text(problems: tuple[PrearmProblem, ...], breach: FenceBreach | None = None,
                imu_fault: ImuFault | None = None) -> str:
    """"PreArm: <problem>, <problem>": the fence problem says which zone ("fence: outside ..."), the IMU's
    what is wrong with it ("IMU not found on I2C")."""
    words = [_IMU_FAULT_WORDS[imu_fault or ImuFault.NO_DEVICE] if p is PrearmProblem.IMU_FAILED else
             _PREARM_WORDS[p] + (f": {breach}" if p is PrearmProblem.FENCE_BREACH and breach else "")
             for p in problems]
    return "PreArm: " + ", ".join(words)


# The events said in a fixed sentence, by their type.
_FIXED_TEXTS: dict[type, tuple[int, str]] = {
    BaseLinkUp: (mavlink.MAV_SEVERITY_INFO, "Base link up"),
    EstopPressed: (mavlink.MAV_SEVERITY_EMERGENCY, "Hardware e-stop pressed: motors killed"),
    MissionComplete: (mavlink.MAV_SEVERITY_INFO, "Mission complete: stopped on the last waypoint"),
    GotoReached: (mavlink.MAV_SEVERITY_INFO, "Reached the go-to point"),
}
_DISARMED_TEXTS = {ArmTrigger.DISARM: (mavlink.MAV_SEVERITY_INFO, "Disarmed"),
                   ArmTrigger.BASE_KILLED: (mavlink.MAV_SEVERITY_CRITICAL, "Base killed: disarmed")}


def kill_text(event: KillRequested | BaseKillLatched | BaseKillCleared) -> tuple[int, str]:
    """The STATUSTEXT (severity, text) for a kill-latch event: words are made here, from the enums."""
    if isinstance(event, KillRequested):
        return mavlink.MAV_SEVERITY_CRITICAL, f"{_KILL_REQUEST_WORDS[event.request]}: disarmed, killing the base"
    if isinstance(event, BaseKillLatched):
        source = _KILL_SOURCE_WORDS[event.source]
        if event.source is BaseKillSource.COMMAND and event.request is not None:
            source = _KILL_REQUEST_WORDS[event.request].lower()
        return mavlink.MAV_SEVERITY_CRITICAL, f"Base kill latched: {source}"  # one STATUSTEXT (50 chars)
    return mavlink.MAV_SEVERITY_INFO, "Base kill cleared"


_GPS_PROBLEM_WORDS = {GpsProblem.NO_FIX: "GPS lost", GpsProblem.GLITCHES: "GPS fixes rejected",
                      GpsProblem.HDOP: "GPS HDOP {hdop:.1f}", GpsProblem.COVARIANCE: "Position uncertain"}


def gps_text(event: GpsDegraded | GpsRecovered) -> tuple[int, str]:
    """The GPS failsafe's states: riding through on the estimate, and back (resuming, or waiting)."""
    if isinstance(event, GpsDegraded):
        return (mavlink.MAV_SEVERITY_WARNING,
                f"{_gps_problem(event.gps)}: driving on estimate up to {event.gps.ride_s:.0f} s")
    outage = f"GPS regained after {event.outage_s:.1f} s"
    if event.resumed is not None:
        return mavlink.MAV_SEVERITY_NOTICE, f"{outage}: resuming {event.resumed.name}"
    if event.held:
        return mavlink.MAV_SEVERITY_NOTICE, f"{outage}: holding, select a mode"
    return mavlink.MAV_SEVERITY_INFO, outage


def _gps_problem(gps: GpsChange) -> str:
    return _GPS_PROBLEM_WORDS[gps.problem or GpsProblem.NO_FIX].format(hdop=gps.hdop or 0.0)


def failsafe_text(event: FailsafeTriggered) -> tuple[int, str]:
    """What a failsafe did: "<what>: <holding | returning home>", or only what, when it was reported."""
    words = _FAILSAFE_WORDS[event.kind]
    if event.gps is not None:  # "GPS lost 12.0 s: holding", "Position uncertain (2.3 m): holding"
        words = _gps_problem(event.gps)
        words += f" ({event.gps.sigma_m:.1f} m)" if event.gps.sigma_m is not None else f" {event.gps.outage_s:.1f} s"
    if event.breach is not None:
        words += f": {event.breach}"
    if event.battery_v is not None:
        words += f" ({event.battery_v:.2f} V)"
    if event.kind is FailsafeKind.BASE_LINK_LOST:  # the base stops by itself: that is what matters
        return mavlink.MAV_SEVERITY_CRITICAL, f"{words}: motors stopped by the base watchdog"
    if event.mode is None:
        severity = mavlink.MAV_SEVERITY_CRITICAL if event.kind is FailsafeKind.FENCE_BREACH \
            else mavlink.MAV_SEVERITY_WARNING
        return severity, words
    return mavlink.MAV_SEVERITY_CRITICAL, f"{words}: {_RESPONSE_WORDS[event.mode]}"


_BASE_PORT_TEXTS = {
    BasePortEvent.ABSENT: (mavlink.MAV_SEVERITY_CRITICAL, "Base port not found: motors off, retrying"),
    BasePortEvent.LOST: (mavlink.MAV_SEVERITY_CRITICAL, "Base port lost: reopening when it returns"),
    BasePortEvent.OPENED: (mavlink.MAV_SEVERITY_NOTICE, "Base port open"),
}


def base_port_text(event: BasePortEvent) -> tuple[int, str]:
    """The STATUSTEXT (severity, text) for what happened to the base's serial port."""
    return _BASE_PORT_TEXTS[event]


def event_text(event: VehicleEvent) -> tuple[int, str] | None:
    """The STATUSTEXT (severity, text) an event is said as, or None when it is not said."""
    if isinstance(event, BaseLinkUp) and event.restored:
        return mavlink.MAV_SEVERITY_NOTICE, "Base link restored"
    fixed = _FIXED_TEXTS.get(type(event))
    if fixed is not None:
        return fixed
    if isinstance(event, Armed):
        return mavlink.MAV_SEVERITY_INFO, "Armed (forced)" if event.forced else "Armed"
    if isinstance(event, Disarmed):
        return _DISARMED_TEXTS[event.trigger]
    if isinstance(event, PrearmFailed):
        return mavlink.MAV_SEVERITY_CRITICAL, prearm_text(event.problems, event.breach, event.imu_fault)
    if isinstance(event, RtlTarget):
        if event.previous_goal:
            return mavlink.MAV_SEVERITY_INFO, f"RTL back to the previous goal, {_goal_words(event.goal_seq)}"
        return mavlink.MAV_SEVERITY_INFO, f"RTL to rally point {event.rally_index}, nearer than home"
    if isinstance(event, RtlArrived):
        if event.previous_goal:
            return mavlink.MAV_SEVERITY_INFO, f"Back at the previous goal, {_goal_words(event.goal_seq)}"
        where = "Home reached" if event.rally_index is None else f"Reached rally point {event.rally_index}"
        return mavlink.MAV_SEVERITY_INFO, where
    if isinstance(event, GoalArrived):
        return mavlink.MAV_SEVERITY_INFO, _GOAL_WORDS[event.state].format(goal=_goal_words(event.seq))
    if isinstance(event, DrivingBack):
        end = "stern first" if event.reverse else "bow first"
        return mavlink.MAV_SEVERITY_INFO, f"{_goal_words(event.seq).capitalize()}: {event.dist_m:.1f} m off, " \
            f"driving back {end}"
    if isinstance(event, DelayUntilUtc):
        if event.delay_s is None:
            return mavlink.MAV_SEVERITY_WARNING, (f"Mission item {event.seq}: no UTC time from the GPS yet, "
                                                  "not delaying")
        return mavlink.MAV_SEVERITY_INFO, f"Delaying {int(event.delay_s)} sec"  # ArduPilot's words
    if isinstance(event, MissionItemFailed):
        return mavlink.MAV_SEVERITY_WARNING, f"Mission item {event.seq}: {output_refusal_text(event.refusal)}"
    if isinstance(event, KillRequested | BaseKillLatched | BaseKillCleared):
        return kill_text(event)
    if isinstance(event, BaseOutputsNotApplied):
        return mavlink.MAV_SEVERITY_WARNING, outputs_echo_text(event)
    if isinstance(event, FailsafeTriggered):
        return failsafe_text(event)
    if isinstance(event, LegsCrossFence):
        return mavlink.MAV_SEVERITY_CRITICAL, f"{leg_text(event.leg)}: holding"
    if isinstance(event, FailsafeCleared):
        return mavlink.MAV_SEVERITY_INFO, _CLEARED_WORDS[event.kind]
    if isinstance(event, GpsDegraded | GpsRecovered):
        return gps_text(event)
    return None


_GOAL_WORDS = {GoalState.ARRIVED: "Goal reached, {goal}: light flashing green",
               GoalState.WAITING: "Waiting at goal, {goal}: flashing green"}


def _goal_words(seq: int | None) -> str:
    return "go-to point" if seq is None else f"waypoint {seq}"


_GUARD_WORDS = {Guard.POSITION: "{mode} needs a GPS position", Guard.MISSION: "{mode} needs a mission with at least "
                "one waypoint", Guard.HOME: "{mode} needs a home position"}
_MISSION_START_WORDS = {Guard.MISSION: "no mission with a waypoint", Guard.ARMED: "arm first"}
_REQUEST_WORDS = {Request.GO_TO: "Go to", Request.SET_HOME: "Set home"}
_NO_POSITION_WORDS = {Request.GO_TO: "no GPS position yet", Request.SET_HOME: "no position yet"}


_LEG_WORDS = {BreachKind.INSIDE_EXCLUSION_POLYGON: "crosses exclusion polygon",
              BreachKind.INSIDE_EXCLUSION_CIRCLE: "crosses exclusion circle",
              BreachKind.OUTSIDE_INCLUSION_POLYGON: "leaves inclusion polygon",
              BreachKind.OUTSIDE_INCLUSION_CIRCLE: "leaves inclusion circle"}


def leg_text(leg: LegCrossing) -> str:
    """"Leg 3->4 crosses exclusion polygon 1"; a first leg from where the rover stands is "rover->1"."""
    start = "rover" if leg.from_seq is None else str(leg.from_seq)
    if leg.no_path:  # planning around zones (OA_TYPE 2) found none keeping OA_MARGIN_MAX
        return f"Leg {start}->{leg.to_seq}: {_NO_PATH_WORDS[leg.breach.kind]} {leg.breach.zone}"
    return f"Leg {start}->{leg.to_seq} {_LEG_WORDS[leg.breach.kind]} {leg.breach.zone}"


_NO_PATH_WORDS = {BreachKind.INSIDE_EXCLUSION_POLYGON: "no path round exclusion polygon",
                  BreachKind.INSIDE_EXCLUSION_CIRCLE: "no path round exclusion circle",
                  BreachKind.OUTSIDE_INCLUSION_POLYGON: "no path inside inclusion polygon",
                  BreachKind.OUTSIDE_INCLUSION_CIRCLE: "no path inside inclusion circle"}


_EXPECTED_WORDS = {ParamExpected.ZERO_OR_ONE: "use 0 or 1", ParamExpected.WHOLE_NUMBER: "use a whole number",
                   ParamExpected.FINITE: "use a finite number",
                   ParamExpected.CUSTOM_MODE_FLAG: "set the custom mode flag (1)"}


def _command_name(command: int) -> str:
    if command == mavlink.MAVLINK_MSG_ID_SET_MODE:
        return "SET_MODE"
    entry = mavlink.enums["MAV_CMD"].get(command)
    return entry.name.removeprefix("MAV_CMD_") if entry is not None else f"Command {command}"


def invalid_param_text(refusal: InvalidParam) -> str:
    """'DO_SET_MODE param2 nan refused: use a whole number' (a bad argument, nothing done)."""
    value = f"{refusal.value:g}" if isinstance(refusal.value, float) else str(refusal.value)
    return f"{_command_name(refusal.command)} param{refusal.index} {value} refused: " \
           f"{_EXPECTED_WORDS[refusal.expected]}"


def output_refusal_text(refusal: OutputRefusal) -> str:
    """'Servo 5: 2500 us outside SERVO5_MIN-MAX 1100-1900', 'Relay 7 does not exist: use 0-3'."""
    what = "Servo" if refusal.kind is OutputKind.SERVO else "Relay"
    low, high = f"{refusal.low:g}", f"{refusal.high:g}"
    if refusal.problem is OutputProblem.NO_SUCH_OUTPUT:
        return f"{what} {refusal.number} does not exist: use {low}-{high}"
    if refusal.problem is OutputProblem.PWM_OUT_OF_RANGE:
        return f"Servo {refusal.number}: {refusal.value:g} us outside SERVO{refusal.number}_MIN-MAX {low}-{high}"
    if refusal.problem is OutputProblem.BAD_COUNT:
        return f"{what} {refusal.number} repeat count {refusal.value:g}: use -1 or 0-{high}"
    return f"{what} {refusal.number} repeat cycle {refusal.value:g} s: use {low}-{high} s"


_ECHO_WORDS = {EchoProblem.KILL_LATCHED: "Base kill latched", EchoProblem.WATCHDOG_TRIPPED: "Base watchdog tripped",
               EchoProblem.NOT_APPLIED: "Base did not apply outputs"}


def _output_differences(requested: AuxOutputs, applied: AuxOutputs) -> list[str]:
    """Each output the base shows otherwise than asked, as it shows it: 'servo 5 0 us', 'relay 2 off'."""
    words = [f"servo {channel} {shown} us" for channel, asked, shown
             in zip(SERVO_CHANNELS, requested.servo_pwm_us, applied.servo_pwm_us, strict=True) if asked != shown]
    words += [f"relay {i} {'on' if shown else 'off'}" for i, (asked, shown)
              in enumerate(zip(requested.relays, applied.relays, strict=True)) if asked != shown]
    return words


def outputs_echo_text(event: BaseOutputsNotApplied) -> str:
    """'Base kill latched: relay 2 off', 'Base did not apply outputs: servo 5 0 us (+1)': why, and the first
    output the base shows otherwise than asked (one STATUSTEXT, 50 characters)."""
    differences = _output_differences(event.requested, event.applied)
    more = f" (+{len(differences) - 1})" if len(differences) > 1 else ""
    return f"{_ECHO_WORDS[event.problem]}: {differences[0] if differences else 'outputs differ'}{more}"


def refusal_text(refusal: Refusal | None) -> str | None:
    """The WARNING a refused request is answered with, or None: no reason, or one already said (PreArm)."""
    if refusal is None or isinstance(refusal, PrearmRefused):
        return None
    if isinstance(refusal, EstopEngaged):
        return "Arm: hardware e-stop engaged"
    if isinstance(refusal, UnsupportedMode):
        return f"Mode {refusal.custom_mode} is not supported: use MANUAL, HOLD, AUTO, RTL or GUIDED"
    if isinstance(refusal, GuardFailed):
        return _GUARD_WORDS.get(refusal.guard, "{mode} cannot be entered").format(mode=refusal.mode.name)
    if isinstance(refusal, MissionStartRefused):
        return "Mission start: " + _MISSION_START_WORDS.get(refusal.guard, "refused")
    if isinstance(refusal, NoSuchItem):
        return f"Mission item {refusal.seq} does not exist (mission has {refusal.count} items)"
    if isinstance(refusal, BadPosition):
        return f"{_REQUEST_WORDS[refusal.request]}: bad position {refusal.lat_deg}, {refusal.lon_deg}"
    if isinstance(refusal, NoPosition):
        return f"{_REQUEST_WORDS[refusal.request]}: {_NO_POSITION_WORDS[refusal.request]}"
    if isinstance(refusal, SpeedImpossible):
        return f"Change speed: {refusal.speed_mps} m/s is not possible"
    if isinstance(refusal, MessageNotStreamed):
        return f"Message {refusal.msg_id} is not streamed by this vehicle"
    if isinstance(refusal, MissionCrossesFence):
        return leg_text(refusal.leg)
    if isinstance(refusal, InvalidParam):
        return invalid_param_text(refusal)
    if isinstance(refusal, OutputRefusal):
        return output_refusal_text(refusal)
    return "Flight termination is cleared by arming, not by param1=0"  # TerminationNotCleared


def handler_failed_text(msg_type: str, failures: int) -> tuple[int, str]:
    """A ground-station packet whose handler raised (a bug; the packet was dropped, the loop went on)."""
    return mavlink.MAV_SEVERITY_ERROR, f"Bug: {msg_type} dropped ({failures}x), see log"


def signing_counts_text(counts: SigningCounts) -> tuple[int, str]:
    """What signing refused since the start (said at most every 10 s): "Signing dropped 3 unsigned, ..."."""
    parts = [f"{n} {words}" for n, words in ((counts.unsigned, "unsigned"), (counts.bad_signature, "bad signature"),
                                             (counts.replay, "replayed"), (counts.setup_refused, "SETUP_SIGNING"))
             if n]
    text = f"Signing dropped {', '.join(parts) or 'nothing'} since start"
    if counts.unsigned_kills:
        text += f"; took {counts.unsigned_kills} unsigned kill(s)"
    return mavlink.MAV_SEVERITY_WARNING, text


def setup_signing_text(result: SetupResult) -> tuple[int, str]:
    """The answer to an accepted SETUP_SIGNING (MAVLink has no ack for it)."""
    what = "Signing key changed" if result.outcome is SetupOutcome.KEY_SET else "Signing turned off"
    if result.not_saved is not None:
        return (mavlink.MAV_SEVERITY_ERROR,
                f"{what} ({result.link_name}) but not saved: {result.not_saved.reason.value}; lost at restart")
    return mavlink.MAV_SEVERITY_NOTICE, f"{what} ({result.link_name})"


def signing_not_saved_text(failed: WriteFailed) -> tuple[int, str]:
    return mavlink.MAV_SEVERITY_ERROR, f"Signing timestamp not saved: {failed.reason.value}"


def unsaved_home_text(failed: WriteFailed) -> tuple[int, str]:
    """A home save the disk refused after the home took effect (the write ran off the loop)."""
    return mavlink.MAV_SEVERITY_ERROR, f"Home set but not saved: {failed.reason.value}"


def unsaved_params_text(names: tuple[str, ...], failed: WriteFailed) -> tuple[int, str]:
    """A parameter save the disk refused after the values took effect (the write ran off the loop)."""
    what = f"Param {names[0]}" if len(names) == 1 else f"Params {', '.join(names) or '(none changed)'}"
    return mavlink.MAV_SEVERITY_ERROR, f"{what} set but not saved: {failed.reason.value}"[:250]


def corrections_text(event: CorrectionsEvent, age_s: float) -> tuple[int, str]:
    """RTK corrections stopped or came back (companion.gps_rtcm): the receiver falls back to float, then 3D."""
    if event is CorrectionsEvent.LOST:
        return mavlink.MAV_SEVERITY_WARNING, f"RTK corrections lost for {age_s:.0f} s: fix will degrade"
    return mavlink.MAV_SEVERITY_INFO, "RTK corrections resumed"


def ublox_text(event: ConfigEvent) -> tuple[int, str]:
    """The u-blox receiver's configuration at start (companion.io.ublox_config), ArduPilot's words where it has them."""
    version = event.version
    model = version.model if version is not None else "u-blox"
    kind = event.kind
    if kind is ConfigEventKind.FOUND:
        frame = event.frame.value if event.frame is not None else "data"
        return mavlink.MAV_SEVERITY_INFO, f"GPS: receiver found at {event.baud} baud ({frame})"
    if kind is ConfigEventKind.NOT_FOUND:
        return mavlink.MAV_SEVERITY_WARNING, f"GPS: no receiver at any baud {min(SEARCH_BAUDS)}-{max(SEARCH_BAUDS)}"
    if kind is ConfigEventKind.SILENT:
        return mavlink.MAV_SEVERITY_WARNING, f"GPS: receiver silent {SILENCE_S:g} s: searching bauds"
    if kind is ConfigEventKind.DETECTED and version is not None:
        return mavlink.MAV_SEVERITY_INFO, f"GPS: {model} HW {version.hw_version} SW {version.sw_version}"[:50]
    if kind is ConfigEventKind.NAK:
        return mavlink.MAV_SEVERITY_WARNING, f"GPS: config not acknowledged: {event.what}"
    if kind is ConfigEventKind.NO_ANSWER:
        return mavlink.MAV_SEVERITY_WARNING, f"GPS: no answer to config: {event.what}"
    if kind is ConfigEventKind.NO_RECEIVER:
        return mavlink.MAV_SEVERITY_WARNING, "GPS: no u-blox answer (MON-VER): not configured"
    if kind is ConfigEventKind.UNKNOWN_RECEIVER:
        return mavlink.MAV_SEVERITY_WARNING, f"GPS: {model} not known: not configured"[:50]
    if kind is ConfigEventKind.RECEIVER_RESET:
        return mavlink.MAV_SEVERITY_WARNING, "GPS: receiver lost its settings: configuring again"
    if kind is ConfigEventKind.BAUD_CHANGED:
        return mavlink.MAV_SEVERITY_INFO, f"GPS: {model} moved to {event.baud} baud"[:50]
    if kind is ConfigEventKind.RATE_LOW:
        return mavlink.MAV_SEVERITY_WARNING, f"GPS: {event.rate_hz or 0.0:.1f} Hz, not the {event.set_rate_hz:g} Hz set"
    if event.failed:
        return mavlink.MAV_SEVERITY_WARNING, f"GPS: {model} configured, {len(event.failed)} refused"[:50]
    return mavlink.MAV_SEVERITY_INFO, f"GPS: {model} configured at {event.set_rate_hz:g} Hz"[:50]


def ntrip_text(refusal: NtripRefusal) -> tuple[int, str]:
    """The NTRIP caster said no (companion.io.ntrip): no corrections from it."""
    return mavlink.MAV_SEVERITY_WARNING, f"NTRIP: {refusal.value}"
