"""The lockstep simulator's ground station: what an operator does in QGroundControl, as MAVLink bytes.

Sans-IO and clock-free: ``poll(now_s)`` returns the bytes to send now, ``receive(data, now_s)``
takes the vehicle's bytes. It follows a fixed script, as a person would before a run:

1. say HEARTBEAT (MAV_TYPE_GCS) every second, and ask for no telemetry streams
   (REQUEST_DATA_STREAM all, stop: the run is scored from the truth, not from telemetry), or,
   with ``stream_rates_hz``, for those streams at those rates, as QGC does on connecting;
2. set ``param_sets`` (PARAM_SET, as QGC's parameter editor sends it; every PARAM_VALUE echo is
   kept in ``param_values``), then upload the plan's fence, then its rally points, then the
   mission, each with the MAVLink
   mission protocol (MISSION_COUNT, an item for every MISSION_REQUEST_INT, MISSION_ACK), as QGC
   does (resending MISSION_COUNT when no request comes);
3. arm (COMPONENT_ARM_DISARM) once a second until the vehicle accepts (its pre-arm checks pass
   when the position has settled), then switch to AUTO (DO_SET_MODE 10): the mission starts;
4. at ``kill_at_s``, if given, QGC's Emergency Stop (ARM_DISARM p1=0 p2=21196).

Every message received is counted by type from the first one on (``received``, ``first_rx_s``),
GPS_RAW_INT by fix type (``gps_fix_types``), and the last NAMED_VALUE_FLOAT of each name is kept.
Every COMMAND_ACK and STATUSTEXT is kept (``acks``, ``texts``) for the report and the tests.
MISSION_ITEM_REACHED and each change of MISSION_CURRENT are kept with their times (``items_reached``,
``currents``), as a ground station's mission progress follows them.
"""

from __future__ import annotations

import dataclasses
import enum
from dataclasses import dataclass, field
from typing import Any

from pymavlink.dialects.v20 import ardupilotmega as mavlink

from companion.mission.items import Mission, MissionItem
from companion.mission.protocol import Peer, item_to_message

GCS_SYSTEM_ID = 255
GCS_COMPONENT_ID = 190
VEHICLE_SYSTEM_ID = 1
VEHICLE_COMPONENT_ID = 1
VEHICLE = Peer(VEHICLE_SYSTEM_ID, VEHICLE_COMPONENT_ID)
COUNT_RESEND_S = 1.5  # QGC's ack timeout
ARM_RETRY_S = 1.0
EMERGENCY_DISARM_MAGIC = 21196
AUTO_MODE = 10


class Phase(enum.Enum):
    UPLOAD = "upload"
    ARM = "arm"
    AUTO = "auto"
    STARTED = "started"
    FAILED = "failed"


@dataclass(slots=True)
class _Upload:
    mission_type: int
    items: list[MissionItem]
    sent_count_s: float | None = None


@dataclass(slots=True)
class LockstepGcs:
    """One scripted ground station; see the module docstring."""

    mission: Mission
    fence: tuple[MissionItem, ...] = ()
    rally: tuple[MissionItem, ...] = ()
    kill_at_s: float | None = None
    stream_rates_hz: dict[int, int] | None = None
    param_sets: dict[str, float] = field(default_factory=dict)
    phase: Phase = Phase.UPLOAD
    started_at_s: float | None = None
    killed_at_s: float | None = None
    failure: str = ""
    acks: list[tuple[int, int]] = field(default_factory=list)  # (command, result)
    texts: list[str] = field(default_factory=list)
    items_reached: list[tuple[float, int]] = field(default_factory=list)  # MISSION_ITEM_REACHED: (time, seq)
    currents: list[tuple[float, int]] = field(default_factory=list)  # MISSION_CURRENT seq changes: (time, seq)
    param_values: dict[str, float] = field(default_factory=dict)  # PARAM_VALUE echoes, by name
    received: dict[str, int] = field(default_factory=dict)
    first_rx_s: float | None = None
    gps_fix_types: dict[int, int] = field(default_factory=dict)  # GPS_RAW_INT fix_type -> messages
    named_values: dict[str, float] = field(default_factory=dict)  # NAMED_VALUE_FLOAT: the last of each name
    _mav: Any = None
    _uploads: list[_Upload] = field(default_factory=list)
    _next_heartbeat_s: float = 0.0
    _next_arm_s: float = 0.0
    _mode_sent_s: float | None = None
    _out: list[bytes] = field(default_factory=list)
    _streams_stopped: bool = False
    _params_sent: bool = False

    def __post_init__(self) -> None:
        self._mav = mavlink.MAVLink(None, srcSystem=GCS_SYSTEM_ID, srcComponent=GCS_COMPONENT_ID)
        self._mav.robust_parsing = True
        mission_items = [self.mission.home, *self.mission.items]
        for mission_type, items in ((mavlink.MAV_MISSION_TYPE_FENCE, list(self.fence)),
                                    (mavlink.MAV_MISSION_TYPE_RALLY, list(self.rally)),
                                    (mavlink.MAV_MISSION_TYPE_MISSION, mission_items)):
            if items:
                self._uploads.append(_Upload(mission_type, items))

    @property
    def mav(self) -> Any:
        """The ground station's MAVLink encoder (system 255, component 190), for other senders on its link."""
        return self._mav

    # ----- bytes out --------------------------------------------------------------------------
    def _send(self, msg: Any) -> None:
        self._out.append(msg.pack(self._mav))

    def _command(self, command: int, *params: float) -> None:
        p = [*params, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0][:7]
        self._send(mavlink.MAVLink_command_long_message(VEHICLE_SYSTEM_ID, VEHICLE_COMPONENT_ID, command, 0, *p))

    def poll(self, now_s: float) -> bytes:
        if now_s >= self._next_heartbeat_s:
            self._send(mavlink.MAVLink_heartbeat_message(mavlink.MAV_TYPE_GCS, mavlink.MAV_AUTOPILOT_INVALID,
                                                         0, 0, mavlink.MAV_STATE_ACTIVE, 3))
            self._next_heartbeat_s = now_s + 1.0
            if not self._streams_stopped:
                self._streams_stopped = True
                if self.stream_rates_hz is None:
                    self._send(mavlink.MAVLink_request_data_stream_message(
                        VEHICLE_SYSTEM_ID, VEHICLE_COMPONENT_ID, mavlink.MAV_DATA_STREAM_ALL, 0, 0))
                for stream, rate in (self.stream_rates_hz or {}).items():
                    self._send(mavlink.MAVLink_request_data_stream_message(
                        VEHICLE_SYSTEM_ID, VEHICLE_COMPONENT_ID, stream, rate, 1))
        if self.param_sets and not self._params_sent:
            self._params_sent = True
            for name, value in self.param_sets.items():
                self._send(mavlink.MAVLink_param_set_message(VEHICLE_SYSTEM_ID, VEHICLE_COMPONENT_ID, name.encode(),
                                                             value, mavlink.MAV_PARAM_TYPE_REAL32))
        if self.phase == Phase.UPLOAD:
            upload = self._uploads[0] if self._uploads else None
            if upload is None:
                self.phase = Phase.ARM
            elif upload.sent_count_s is None or now_s - upload.sent_count_s >= COUNT_RESEND_S:
                upload.sent_count_s = now_s
                self._send(mavlink.MAVLink_mission_count_message(VEHICLE_SYSTEM_ID, VEHICLE_COMPONENT_ID,
                                                                 len(upload.items), upload.mission_type))
        if self.phase == Phase.ARM and now_s >= self._next_arm_s:
            self._next_arm_s = now_s + ARM_RETRY_S
            self._command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1.0)
        if self.phase == Phase.AUTO and (self._mode_sent_s is None or now_s - self._mode_sent_s >= ARM_RETRY_S):
            self._mode_sent_s = now_s
            self._command(mavlink.MAV_CMD_DO_SET_MODE, mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, AUTO_MODE)
        if self.kill_at_s is not None and self.killed_at_s is None and now_s >= self.kill_at_s:
            self.killed_at_s = now_s
            self._command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 0.0, EMERGENCY_DISARM_MAGIC)
        if not self._out:
            return b""
        data = b"".join(self._out)
        self._out.clear()
        return data

    # ----- bytes in ---------------------------------------------------------------------------
    def receive(self, data: bytes, now_s: float) -> None:
        if not data:
            return
        for msg in self._mav.parse_buffer(data) or []:
            mtype = msg.get_type()
            if self.first_rx_s is None:
                self.first_rx_s = now_s
            self.received[mtype] = self.received.get(mtype, 0) + 1
            if mtype in ("MISSION_REQUEST_INT", "MISSION_REQUEST"):
                self._on_request(msg)
            elif mtype == "MISSION_ACK":
                self._on_mission_ack(msg)
            elif mtype == "COMMAND_ACK":
                self._on_command_ack(msg, now_s)
            elif mtype == "STATUSTEXT":
                self.texts.append(msg.text)
            elif mtype == "MISSION_ITEM_REACHED":
                self.items_reached.append((now_s, msg.seq))
            elif mtype == "MISSION_CURRENT" and (not self.currents or self.currents[-1][1] != msg.seq):
                self.currents.append((now_s, msg.seq))
            elif mtype == "GPS_RAW_INT":
                self.gps_fix_types[msg.fix_type] = self.gps_fix_types.get(msg.fix_type, 0) + 1
            elif mtype == "NAMED_VALUE_FLOAT":
                self.named_values[msg.name] = msg.value
            elif mtype == "PARAM_VALUE":
                self.param_values[msg.param_id] = msg.param_value

    def _on_request(self, msg: Any) -> None:
        if not self._uploads or msg.mission_type != self._uploads[0].mission_type:
            return
        items = self._uploads[0].items
        if not 0 <= msg.seq < len(items):
            return
        item = items[msg.seq]
        self._send(item_to_message(dataclasses.replace(item, seq=msg.seq), peer=VEHICLE, mission_type=msg.mission_type))

    def _on_mission_ack(self, msg: Any) -> None:
        if not self._uploads or msg.mission_type != self._uploads[0].mission_type:
            return
        if msg.type != mavlink.MAV_MISSION_ACCEPTED:
            self.phase = Phase.FAILED
            self.failure = f"upload of mission type {msg.mission_type} refused: MAV_MISSION_RESULT {msg.type}"
            return
        self._uploads.pop(0)

    def _on_command_ack(self, msg: Any, now_s: float) -> None:
        self.acks.append((msg.command, msg.result))
        if msg.result != mavlink.MAV_RESULT_ACCEPTED:
            return
        if msg.command == mavlink.MAV_CMD_COMPONENT_ARM_DISARM and self.phase == Phase.ARM:
            self.phase = Phase.AUTO
        elif msg.command == mavlink.MAV_CMD_DO_SET_MODE and self.phase == Phase.AUTO:
            self.phase = Phase.STARTED
            self.started_at_s = now_s
