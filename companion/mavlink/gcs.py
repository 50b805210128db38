"""The ground-station side of the vehicle: addressing, routing to services, and the telemetry schedules.

Owns who hears what and when: which messages are ours, which service takes each (commands:
companion.mavlink.commands; parameters, missions), the stream rates, the bandwidth budget and
the hold-back during mission transfers. What each telemetry message says is
companion.mavlink.telemetry (pure functions of one ``VehicleSnapshot`` per tick).

Sans-IO: ``receive(msg, link, now_s)`` takes one
decoded pymavlink message (ardupilotmega dialect) from a ground-station link and ``tick(now_s)``
runs the schedules; both return ``Outbound`` entries (a message, and the link to send it on, or
None for every link). The runtime encodes them with its MAVLink object (our system id,
component 1) and writes them.

The rover speaks ArduPilot Rover's dialect of MAVLink: HEARTBEAT with MAV_TYPE_GROUND_ROVER and
MAV_AUTOPILOT_ARDUPILOTMEGA and its custom modes, so QGroundControl loads its ArduRover support
and MAVSDK and MAVProxy agree on modes and parameter encoding. Messages addressed to system 0 or
to us, and component 0 or 1, are ours.
"""

from __future__ import annotations

import math
from collections.abc import Hashable, Mapping
from dataclasses import dataclass
from types import MappingProxyType
from typing import Any

from pymavlink.dialects.v20 import ardupilotmega as mavlink

from companion.mavlink import telemetry
from companion.mavlink.commands import COMMAND_HANDLERS, Command, handle_command, handle_set_mode
from companion.mavlink.telemetry import RawFix, VehicleSnapshot
from companion.mavlink.texts import event_text, refusal_text
from companion.mission.protocol import (
    CurrentChanged as MissionCurrentChanged,
)
from companion.mission.protocol import (
    GuidedItemReceived,
    MissionChanged,
    MissionEvent,
    MissionProtocol,
    RequestRefused,
    TransferFailed,
)
from companion.mission.store import MissionStore
from companion.nav.fence import Fence
from companion.nav.geo import haversine_m
from companion.params import ParamService, estimator_config_from, follower_config_from
from companion.params import StatusText as ParamText
from companion.refusals import MessageNotStreamed
from companion.vehicle import (
    ACCEPTED,
    UNSUPPORTED,
    BaseState,
    CurrentChanged,
    HomeChanged,
    ItemReached,
    ModeChanged,
    Result,
    Vehicle,
    VehicleEvent,
)

COMPONENT_ID = 1
STATUSTEXT_LEN = 50
# Mission seq 0 is home and is never driven (ArduPilot's convention). An upload whose seq 0 lies
# farther than this from home (or from the rover, before home is set) numbered a waypoint 0, as
# MAVSDK's Mission plugin does: the vehicle warns that it will not be driven. Above GPS error.
HOME_ITEM_TOLERANCE_M = 10.0

# Default telemetry rates (Hz) and the REQUEST_DATA_STREAM groups they belong to (ArduPilot's).
DEFAULT_RATES_HZ = {
    "SYS_STATUS": 1.0,
    "GPS_RAW_INT": 2.0,
    "GLOBAL_POSITION_INT": 4.0,
    "ATTITUDE": 4.0,
    "VFR_HUD": 2.0,
    "NAV_CONTROLLER_OUTPUT": 2.0,
    "POSITION_TARGET_GLOBAL_INT": 2.0,
    "MISSION_CURRENT": 1.0,
    "SERVO_OUTPUT_RAW": 2.0,
    "RELAY_STATUS": 2.0,
    "BATTERY_STATUS": 0.5,
    "HOME_POSITION": 0.2,
    "EXTENDED_SYS_STATE": 0.5,
}
STREAM_GROUPS = {
    mavlink.MAV_DATA_STREAM_EXTENDED_STATUS: ("SYS_STATUS", "GPS_RAW_INT", "MISSION_CURRENT",
                                              "NAV_CONTROLLER_OUTPUT", "POSITION_TARGET_GLOBAL_INT",
                                              "BATTERY_STATUS", "EXTENDED_SYS_STATE"),
    mavlink.MAV_DATA_STREAM_RC_CHANNELS: ("SERVO_OUTPUT_RAW", "RELAY_STATUS"),
    mavlink.MAV_DATA_STREAM_POSITION: ("GLOBAL_POSITION_INT",),
    mavlink.MAV_DATA_STREAM_EXTRA1: ("ATTITUDE",),
    mavlink.MAV_DATA_STREAM_EXTRA2: ("VFR_HUD",),
    mavlink.MAV_DATA_STREAM_EXTRA3: ("HOME_POSITION",),
}
MESSAGE_IDS = {name: getattr(mavlink, f"MAVLINK_MSG_ID_{name}") for name in DEFAULT_RATES_HZ}
MESSAGE_NAMES = {v: k for k, v in MESSAGE_IDS.items()}
# Approximate MAVLink 2 frame sizes, for the bandwidth budget.
FRAME_BYTES = {"SYS_STATUS": 43, "GPS_RAW_INT": 42, "GLOBAL_POSITION_INT": 40, "ATTITUDE": 40, "VFR_HUD": 32,
               "NAV_CONTROLLER_OUTPUT": 38, "MISSION_CURRENT": 14, "SERVO_OUTPUT_RAW": 33, "RELAY_STATUS": 20,
               "BATTERY_STATUS": 48, "HOME_POSITION": 64, "EXTENDED_SYS_STATE": 14, "POSITION_TARGET_GLOBAL_INT": 63}
# While a mission transfer runs on a link, bulk telemetry is held back on that link so the
# stop-and-wait exchange has the radio to itself; HEARTBEAT goes on, and these at most this often.
TRANSFER_TELEMETRY_HZ = {"GLOBAL_POSITION_INT": 1.0}
TRANSFER_MESSAGES = frozenset({"MISSION_COUNT", "MISSION_ITEM_INT", "MISSION_ITEM", "MISSION_REQUEST_LIST",
                               "MISSION_REQUEST_INT", "MISSION_REQUEST"})
TRANSFER_HOLD_S = 2.0  # a link counts as transferring this long after its last transfer message
MANUAL_AXIS_UNUSED = 32767  # MANUAL_CONTROL: INT16_MAX, "this axis is invalid"


@dataclass(frozen=True, slots=True)
class Outbound:
    message: Any
    link: Hashable | None = None  # None: every ground-station link
    skip_links: frozenset[Hashable] = frozenset()  # with link None: every link but these


def statustext_chunks(severity: int, text: str, chunk_id: int) -> list[Any]:
    """STATUSTEXT carries 50 characters; longer texts go in numbered chunks (MAVLink 2 id/chunk_seq)."""
    raw = text.encode("utf-8", "replace")
    if len(raw) <= STATUSTEXT_LEN:
        return [mavlink.MAVLink_statustext_message(severity, raw, 0, 0)]
    pieces = [raw[i:i + STATUSTEXT_LEN] for i in range(0, len(raw), STATUSTEXT_LEN)]
    return [mavlink.MAVLink_statustext_message(severity, p, chunk_id, n) for n, p in enumerate(pieces)]


class GcsEndpoint:
    """The rover as ground stations see it: takes their messages, routes each, runs the telemetry schedules.

    :param boot_s: when the companion started (``time_boot_ms`` is 0 there).
    :param link_bytes_per_s: the radio's throughput; telemetry keeps within 40 % of it.
    """

    def __init__(self, vehicle: Vehicle, store: MissionStore, mission: MissionProtocol, params: ParamService,
                 system_id: int = 1, boot_s: float = 0.0, link_bytes_per_s: float = 5760.0) -> None:
        self.vehicle = vehicle
        self.store = store
        self.mission = mission
        self.params = params
        self.system_id = system_id
        self.boot_s = boot_s
        self.link_bytes_per_s = link_bytes_per_s
        self._rates_hz = dict(DEFAULT_RATES_HZ)  # changed only through _set_rate (it resets the caches below)
        self._streamed: tuple[tuple[str, float], ...] = ()  # (name, rate) of every stream above 0 Hz
        self._streamed_bytes_per_s = 0.0  # what they take of the link at their nominal rates
        self._frame_overhead_bytes = 0  # added to each frame: a signature's 13 bytes when telemetry is signed
        self._next_due: dict[str, float] = {}
        self._next_stream_s = -math.inf  # the earliest _next_due of a streamed message (-inf: one is new)
        self._rates_changed()
        self._next_heartbeat_s = 0.0
        self._backoff = 1.0
        self._chunk_id = 0
        self._transfer_links: dict[Hashable, float] = {}  # link -> its last mission transfer message
        self._transfer_sent_s: dict[str, float] = {}
        self.last_fix: RawFix | None = None
        self.motor_duty: tuple[float, float] = (0.0, 0.0)
        self.base_voltage_v = math.nan
        self.base_currents_a: tuple[float, float] = (math.nan, math.nan)
        self.commands_unsupported = 0
        for mission_type in (mavlink.MAV_MISSION_TYPE_FENCE, mavlink.MAV_MISSION_TYPE_RALLY):
            self._apply_stored(mission_type)  # what the store loaded at start
        vehicle.use_cursor(store)  # the store's cursor is the only one: the vehicle's runner drives by it

    def _apply_stored(self, mission_type: int) -> None:
        """Hand the vehicle the stored fence or rally points (at start, and after each upload)."""
        items = self.store.items(mission_type)
        if mission_type == mavlink.MAV_MISSION_TYPE_FENCE:
            self.vehicle.set_fence(Fence.from_items(items))
        elif mission_type == mavlink.MAV_MISSION_TYPE_RALLY:
            self.vehicle.set_rally(tuple((item.lat_deg, item.lon_deg) for item in items))

    # ----- inputs from the runtime ----------------------------------------------------------
    def receive(self, msg: Any, link: Hashable, now_s: float) -> list[Outbound]:
        mtype = msg.get_type()
        if mtype == "BAD_DATA":
            return []
        if getattr(msg, "get_srcSystem", lambda: 0)() == self.system_id and \
                msg.get_srcComponent() == COMPONENT_ID:
            return []  # our own echo
        if mtype == "HEARTBEAT":
            if msg.type == mavlink.MAV_TYPE_GCS:
                self.vehicle.on_gcs_heartbeat(now_s)
            return []
        if mtype == "RADIO_STATUS":
            self._on_radio_status(msg)
            return []
        if not self._for_us(msg):
            return []
        if mtype in ("COMMAND_LONG", "COMMAND_INT"):
            return self._on_command(msg, link, now_s)
        if mtype == "SET_MODE":
            result = handle_set_mode(self, msg.base_mode, msg.custom_mode, now_s).result
            ack = mavlink.MAVLink_command_ack_message(mavlink.MAVLINK_MSG_ID_SET_MODE, result.code, 0, 0,
                                                      msg.get_srcSystem(), msg.get_srcComponent())
            out = [Outbound(ack, link)]
            return out + self._refusal(result)
        if mtype == "REQUEST_DATA_STREAM":
            self.request_data_stream(msg.req_stream_id, msg.req_message_rate, bool(msg.start_stop))
            return []
        if mtype == "MANUAL_CONTROL":
            # INT16_MAX marks an axis the sender does not use (common.xml): it drives nothing, as
            # ArduPilot's manual_override releases such a channel. Its address is ``target`` (a
            # system id, no component), which the check above does not see: ArduPilot's test.
            if msg.target != self.system_id:
                return []
            y, r, z = (0 if v == MANUAL_AXIS_UNUSED else v for v in (msg.y, msg.r, msg.z))
            steering = y if y != 0 else r
            self.vehicle.on_manual_control(z / 1000.0, steering / 1000.0, now_s)
            return []
        if mtype == "FILE_TRANSFER_PROTOCOL":
            return [Outbound(self._ftp_nak(msg), link)]
        if mtype.startswith("PARAM_"):
            out = self.params.handle(msg, now_s, link)
            result = [Outbound(o.message, o.link) for o in out.messages]
            if out.changes:
                values = self.params.params
                self.vehicle.set_params(values, follower_config_from(values), estimator_config_from(values))
            for text in out.texts:
                result += self._statustext(text.severity, text.text)
            return result
        if mtype.startswith("MISSION_"):
            if mtype in TRANSFER_MESSAGES:
                self._transfer_links[link] = now_s
            return self._mission_outputs(self.mission.receive(msg, now_s), link, now_s)
        return []

    def on_gps_fix(self, fix: RawFix) -> None:
        self.last_fix = fix

    def on_motor_outputs(self, left: float, right: float) -> None:
        self.motor_duty = (left, right)

    def on_base_status(self, state: BaseState, voltage_v: float, currents_a: tuple[float, float]) -> None:
        self.base_voltage_v = voltage_v
        self.base_currents_a = currents_a

    def on_vehicle_events(self, events: tuple[VehicleEvent, ...], now_s: float) -> list[Outbound]:
        return self._events(events, now_s)

    def on_param_texts(self, texts: list[ParamText]) -> list[Outbound]:
        out: list[Outbound] = []
        for text in texts:
            out += self._statustext(text.severity, text.text)
        return out

    # ----- schedules ------------------------------------------------------------------------
    def tick(self, now_s: float) -> list[Outbound]:
        """HEARTBEAT at 1 Hz, the due telemetry, and the mission and parameter services' timers.

        Cheap when nothing is due (the lockstep simulator calls it every cycle): one snapshot of
        the vehicle only when a message is built, the streams' loop only once one of them is due,
        the mission and parameter services' timers only while they have work.
        """
        out: list[Outbound] = []
        snap: VehicleSnapshot | None = None
        if now_s >= self._next_heartbeat_s:
            snap = self.snapshot(now_s)
            out.append(Outbound(telemetry.heartbeat(snap)))
            self._next_heartbeat_s = now_s + 1.0
        if self._streamed and now_s >= self._next_stream_s:
            out += self._due_telemetry(now_s, snap)
        elif self._transfer_links and not self.mission.busy:
            self._transfer_links.clear()  # as transfer_links() would: the transfer is over
        if not self.mission.timers_idle:
            out += self._mission_outputs(self.mission.tick(now_s), None, now_s)
        if self.params.streaming:
            out += [Outbound(o.message, o.link) for o in self.params.tick(now_s)]
        return out

    def _due_telemetry(self, now_s: float, snap: VehicleSnapshot | None) -> list[Outbound]:
        """Build every streamed message that is due (from one snapshot) and schedule its next."""
        out: list[Outbound] = []
        scale = self._budget_scale()
        held = self.transfer_links(now_s)
        next_stream_s = math.inf
        for name, rate in self._streamed:
            due = self._next_due.get(name, now_s)
            if now_s >= due:
                if snap is None:
                    snap = self.snapshot(now_s)
                msg = telemetry.BUILDERS[name](snap)
                if msg is not None:
                    out.append(Outbound(msg, skip_links=self._held_from(name, held, now_s)))
                due = self._next_due[name] = max(due + scale / rate, now_s)
            next_stream_s = min(next_stream_s, due)
        self._next_stream_s = next_stream_s
        return out

    def transfer_links(self, now_s: float) -> frozenset[Hashable]:
        """Links with a mission transfer in progress: bulk telemetry is held back on them."""
        if not self.mission.busy:
            self._transfer_links.clear()
            return frozenset()
        return frozenset(k for k, t in self._transfer_links.items() if now_s - t <= TRANSFER_HOLD_S)

    def _held_from(self, name: str, held: frozenset[Hashable], now_s: float) -> frozenset[Hashable]:
        """The links a due telemetry message skips: the transferring ones, unless it is one of the
        few kept at a low rate and that rate allows it now."""
        if not held:
            return held
        rate = TRANSFER_TELEMETRY_HZ.get(name)
        if rate is not None and now_s - self._transfer_sent_s.get(name, -math.inf) >= 1.0 / rate:
            self._transfer_sent_s[name] = now_s
            return frozenset()
        return held

    # ----- telemetry (built by companion.mavlink.telemetry from one snapshot) ----------------
    def snapshot(self, now_s: float) -> VehicleSnapshot:
        """The vehicle, the mission store and what the endpoint was told of the sensors, at ``now_s``."""
        return VehicleSnapshot.take(self.vehicle, self.store, now_s, boot_s=self.boot_s, last_fix=self.last_fix,
                                    motor_duty=self.motor_duty, base_voltage_v=self.base_voltage_v,
                                    base_currents_a=self.base_currents_a)

    def build(self, name: str, now_s: float) -> Any:
        """The streamed message ``name`` as it would be sent at ``now_s`` (None: nothing to say)."""
        return telemetry.BUILDERS[name](self.snapshot(now_s))

    def heartbeat(self, now_s: float) -> Any:
        return telemetry.heartbeat(self.snapshot(now_s))

    def _msg_mission_current(self, now_s: float) -> Any:
        return telemetry.mission_current(self.snapshot(now_s))

    def _msg_home_position(self, now_s: float) -> Any:
        return telemetry.home_position(self.snapshot(now_s))

    def autopilot_version(self) -> Any:
        return telemetry.autopilot_version(self.system_id)

    # ----- commands -------------------------------------------------------------------------
    def _on_command(self, msg: Any, link: Hashable, now_s: float) -> list[Outbound]:
        """COMMAND_LONG / COMMAND_INT: the handler from companion.mavlink.commands, then the ack, what
        the handler sends, a refusal's text and the vehicle's events."""
        command = Command.from_message(msg)
        if command.command not in COMMAND_HANDLERS:
            self.commands_unsupported += 1
        reply = handle_command(self, command, now_s)
        result = reply.result
        out = [Outbound(self._ack(msg, result), link)]
        out += [Outbound(m, link) for m in reply.replies]
        out += reply.outputs
        out += self._refusal(result)  # PreArm is said once, as its CRITICAL event
        out += self._events(self.vehicle.take_events(), now_s)
        return out

    def set_mission_current(self, seq: int, now_s: float) -> tuple[Result, list[Outbound]]:
        """DO_SET_MISSION_CURRENT for the command table: the result, and the mission's outputs."""
        outputs: list[Outbound] = []
        result = self._set_current(seq, now_s, outputs)
        return result, outputs

    def _set_current(self, seq: int, now_s: float, extra: list[Outbound]) -> Result:
        if seq == -1:
            return Result(ACCEPTED)
        result = self.vehicle.set_current(seq)
        if result.ok:
            sc = self.mission.set_current(seq)
            extra += self._mission_outputs(sc.outputs, None, now_s, apply_current=False)
        return result

    def requested_message(self, msg_id: int, now_s: float) -> Any:
        """The message REQUEST_MESSAGE asks for, built now (None: not one this vehicle sends)."""
        if msg_id == mavlink.MAVLINK_MSG_ID_AUTOPILOT_VERSION:
            return self.autopilot_version()
        if msg_id == mavlink.MAVLINK_MSG_ID_HEARTBEAT:
            return self.heartbeat(now_s)
        name = MESSAGE_NAMES.get(msg_id)
        if name is None:
            return None
        return self.build(name, now_s)

    @property
    def rates_hz(self) -> Mapping[str, float]:
        """Each stream's rate (Hz, 0: stopped), read-only: SET_MESSAGE_INTERVAL and REQUEST_DATA_STREAM set them."""
        return MappingProxyType(self._rates_hz)

    def set_message_interval(self, msg_id: int, interval_us: float) -> Result:
        """SET_MESSAGE_INTERVAL: -1 stops the stream, 0 restores its default, else at most 50 Hz."""
        name = MESSAGE_NAMES.get(msg_id)
        if name is None:
            return Result(UNSUPPORTED, MessageNotStreamed(msg_id))
        if interval_us < 0:
            self._set_rate(name, 0.0)
        elif interval_us == 0:
            self._set_rate(name, DEFAULT_RATES_HZ[name])
        else:
            self._set_rate(name, min(50.0, 1e6 / interval_us))
        return Result(ACCEPTED)

    def request_data_stream(self, stream_id: int, rate_hz: float, start: bool) -> None:
        names = [n for group in STREAM_GROUPS.values() for n in group] if stream_id == mavlink.MAV_DATA_STREAM_ALL \
            else list(STREAM_GROUPS.get(stream_id, ()))
        for name in names:
            self._set_rate(name, min(50.0, float(rate_hz)) if start and rate_hz > 0 else 0.0)

    def _set_rate(self, name: str, rate_hz: float) -> None:
        """A stream's new rate: it is due at the next tick, and the streams' caches are rebuilt."""
        self._rates_hz[name] = rate_hz
        self._next_due.pop(name, None)
        self._rates_changed()

    def set_frame_overhead(self, extra_bytes: int) -> None:
        """Bytes every frame carries besides FRAME_BYTES (a MAVLink 2 signature: 13), for the budget."""
        self._frame_overhead_bytes = extra_bytes
        self._rates_changed()

    def _rates_changed(self) -> None:
        self._streamed = tuple((n, r) for n, r in self._rates_hz.items() if r > 0.0)
        self._streamed_bytes_per_s = sum((FRAME_BYTES[n] + self._frame_overhead_bytes) * r for n, r in self._streamed)
        self._next_stream_s = -math.inf

    def _ack(self, msg: Any, result: Result) -> Any:
        return mavlink.MAVLink_command_ack_message(msg.command, result.code, 0, 0, msg.get_srcSystem(),
                                                  msg.get_srcComponent())

    @staticmethod
    def _ftp_nak(msg: Any) -> Any:
        """MAVLink FTP is not offered: NAK every request at once, so MAVProxy and QGC fall back to
        PARAM_REQUEST_LIST instead of waiting for a timeout."""
        req = bytes(msg.payload)
        seq = int.from_bytes(req[0:2], "little")
        session = req[2] if len(req) > 2 else 0
        opcode = req[3] if len(req) > 3 else 0
        payload = bytearray(251)
        payload[0:2] = ((seq + 1) & 0xFFFF).to_bytes(2, "little")
        payload[2] = session
        payload[3] = 129  # NAK
        payload[4] = 1  # size
        payload[5] = opcode  # req_opcode
        payload[12] = 1  # kErrFail
        return mavlink.MAVLink_file_transfer_protocol_message(0, msg.get_srcSystem(), msg.get_srcComponent(),
                                                              list(payload))

    # ----- events ---------------------------------------------------------------------------
    def _statustext(self, severity: int, text: str, link: Hashable | None = None) -> list[Outbound]:
        self._chunk_id = (self._chunk_id % 65535) + 1
        return [Outbound(m, link) for m in statustext_chunks(severity, text, self._chunk_id)]

    def _refusal(self, result: Result, link: Hashable | None = None) -> list[Outbound]:
        """A refused request's WARNING, worded by companion.mavlink.texts (none when it was said already)."""
        text = refusal_text(result.refusal) if not result.ok else None
        return self._statustext(mavlink.MAV_SEVERITY_WARNING, text, link) if text else []

    def _events(self, events: tuple[VehicleEvent, ...], now_s: float) -> list[Outbound]:
        out: list[Outbound] = []
        for ev in events:
            said = event_text(ev)  # the sentence, if the event is said (companion.mavlink.texts)
            if said is not None:
                out += self._statustext(*said)
            if isinstance(ev, ItemReached):
                out.append(Outbound(self.mission.item_reached_msg(ev.seq)))
            elif isinstance(ev, CurrentChanged):  # the runner moved the store's cursor: say so
                out.append(Outbound(self._msg_mission_current(now_s)))
            elif isinstance(ev, ModeChanged):
                out.append(Outbound(self.heartbeat(now_s)))
            elif isinstance(ev, HomeChanged):
                # Home is in force whether or not the disk takes it (a full SD card never stops
                # the loop): a refused write is a value, said once per change.
                failed = self.store.set_home(ev.lat_deg, ev.lon_deg, ev.alt_m, locked=self.vehicle.home_locked)
                if failed is not None:
                    out += self._statustext(mavlink.MAV_SEVERITY_ERROR,
                                            f"Home set but not saved: {failed.reason.value}")
                msg = self._msg_home_position(now_s)
                if msg is not None:
                    out.append(Outbound(msg))
        return out

    def _mission_outputs(self, outputs: list[Any], link: Hashable | None, now_s: float,
                         apply_current: bool = True) -> list[Outbound]:
        out: list[Outbound] = []
        for item in outputs:
            if not isinstance(item, MissionEvent):
                out.append(Outbound(item, link))
                continue
            if isinstance(item, MissionChanged) and item.mission_type == mavlink.MAV_MISSION_TYPE_MISSION:
                self.vehicle.set_mission(self.store.mission())
                out += self._events(self.vehicle.take_events(), now_s)
                out += self._home_item_warning(link, now_s)
            elif isinstance(item, MissionChanged):
                self._apply_stored(item.mission_type)
            elif isinstance(item, MissionCurrentChanged) and apply_current:
                self.vehicle.set_current(item.seq)
                out += self._events(self.vehicle.take_events(), now_s)
            elif isinstance(item, TransferFailed | RequestRefused):
                out += self._statustext(item.severity if hasattr(item, "severity") else 4, item.text, link)
            elif isinstance(item, GuidedItemReceived):
                result = self.vehicle.goto(item.item.lat_deg, item.item.lon_deg, now_s)
                code = mavlink.MAV_MISSION_ACCEPTED if result.ok else mavlink.MAV_MISSION_DENIED
                out.append(Outbound(self.mission.guided_ack_msg(item, code), link))
                out += self._refusal(result, link)
        return out

    def _home_item_warning(self, link: Hashable | None, now_s: float) -> list[Outbound]:
        """A WARNING when the uploaded seq 0 (home, not driven) is far from home or the rover."""
        home = self.store.home
        where = self.vehicle.home[:2] if self.vehicle.home is not None else self.vehicle.position_ll(now_s)
        if home is None or self.store.item_count == 0 or where is None:
            return []
        off_m = haversine_m(home.lat_deg, home.lon_deg, *where)
        if off_m <= HOME_ITEM_TOLERANCE_M:
            return []
        return self._statustext(mavlink.MAV_SEVERITY_WARNING, f"Mission seq 0 is home, {off_m:.0f} m away: not driven",
                                link)

    def _on_radio_status(self, msg: Any) -> None:
        self.mission.radio_link = True  # final MISSION_ACKs are repeated over a radio (see MissionProtocol)
        # SiK radios report their transmit buffer's free space in percent: back off while it fills.
        if msg.txbuf < 30:
            self._backoff = min(8.0, self._backoff * 2.0)
        elif msg.txbuf > 70:
            self._backoff = max(1.0, self._backoff / 1.5)

    def _budget_scale(self) -> float:
        """Stretch every interval so telemetry stays within 40 % of the link (room for missions)."""
        budget = 0.4 * self.link_bytes_per_s
        return max(1.0, self._streamed_bytes_per_s / budget) * self._backoff

    def _for_us(self, msg: Any) -> bool:
        ts = getattr(msg, "target_system", 0)
        tc = getattr(msg, "target_component", 0)
        return ts in (0, self.system_id) and tc in (0, COMPONENT_ID)
