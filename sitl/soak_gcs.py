"""The soak's two ground stations: pymavlink clients that keep a mission looping, and watch.

Sans-IO and clock-free, as ``sitl.lockstep_gcs``: ``poll(now_s)`` returns the bytes to send now,
``receive(data, now_s)`` takes what came from the vehicle (both hear everything on the shared
link, and each takes only what is addressed to it or to everyone). The soak
(``sitl.soak``) runs them in lockstep through the radio model, or on UDP sockets against the
real-time SITL, on the simulated clock either way.

* ``SoakOperator`` (system 255, component 190, as QGroundControl): asks for ArduPilot's telemetry
  streams at QGC's rates, uploads the plan's fence, rally points and mission with the mission
  protocol (MISSION_COUNT again after QGC's 1.5 s ack timeout), arms, MISSION_START. When
  MISSION_CURRENT reports the mission complete it starts it again with MISSION_START, every
  ``reupload_every``-th time after uploading the mission again. A hold that is not the end (a
  GPS dropout, say) is answered as an operator does, after ``resume_after_s``: AUTO again; a
  disarmed rover is armed again. Commands are repeated every second until acknowledged.
* ``SoakObserver`` (system 254, component 190: a second operator, e.g. MAVProxy on another
  laptop): says HEARTBEAT, reads one parameter every ``param_every_s`` (PARAM_REQUEST_READ by
  index, cycling) and downloads the mission every ``download_every_s`` (QGC's download: the item
  retry 0.25 s, at most 5 tries).

Everything they count is bounded (counters, not lists), since the soak measures memory.
"""

from __future__ import annotations

import dataclasses
import enum
from collections import Counter
from dataclasses import dataclass, field
from typing import Any

from pymavlink.dialects.v20 import ardupilotmega as mavlink

from companion.mission.items import Mission, MissionItem
from companion.mission.protocol import Peer, item_to_message
from sitl.gcs_client import QGC_STREAM_RATES_HZ

__all__ = ["OperatorPhase", "SoakObserver", "SoakOperator"]

VEHICLE_SYSTEM_ID = 1
VEHICLE_COMPONENT_ID = 1
VEHICLE = Peer(VEHICLE_SYSTEM_ID, VEHICLE_COMPONENT_ID)
OPERATOR_SYSTEM_ID = 255
OBSERVER_SYSTEM_ID = 254
GCS_COMPONENT_ID = 190
HEARTBEAT_S = 1.0
COMMAND_RETRY_S = 1.0
ACK_TIMEOUT_S = 1.5  # QGC's: MISSION_COUNT again when no request came
UPLOAD_STALL_S = 10.0  # no request for this long: the upload is started again (counted)
ITEM_RETRY_S = 0.25  # QGC's download item retry
ITEM_TRIES = 5
AUTO_MODE = 10
HOLD_MODE = 4


class OperatorPhase(enum.Enum):
    UPLOAD = "upload"
    ARM = "arm"
    START = "start"
    RUNNING = "running"


@dataclass(slots=True)
class _Pending:
    """A COMMAND_LONG repeated every ``COMMAND_RETRY_S`` until its COMMAND_ACK."""

    command: int
    params: tuple[float, ...]
    sent_s: float | None = None


@dataclass(slots=True)
class _Client:
    system_id: int
    received: Counter = field(default_factory=Counter)  # message type -> count, ours and broadcast
    bad_data: int = 0
    texts: Counter = field(default_factory=Counter)  # STATUSTEXT -> count (a bounded set of sentences)
    seq_gaps: int = 0  # vehicle packets missed, from its MAVLink sequence numbers
    _mav: Any = None
    _out: list[bytes] = field(default_factory=list)
    _next_heartbeat_s: float = 0.0
    _last_seq: dict = field(default_factory=dict)
    _chunks: dict = field(default_factory=dict)  # STATUSTEXT id -> the pieces so far (MAVLink 2 chunking)

    def __post_init__(self) -> None:
        self._mav = mavlink.MAVLink(None, srcSystem=self.system_id, srcComponent=GCS_COMPONENT_ID)
        self._mav.robust_parsing = True

    def _send(self, msg: Any) -> None:
        self._out.append(msg.pack(self._mav))
        self._mav.seq = (self._mav.seq + 1) % 256  # pack() does not count; a GCS numbers its packets

    def _take_out(self) -> bytes:
        data = b"".join(self._out)
        self._out.clear()
        return data

    def _heartbeat(self, now_s: float) -> None:
        if now_s >= self._next_heartbeat_s:
            self._next_heartbeat_s = now_s + HEARTBEAT_S
            self._send(mavlink.MAVLink_heartbeat_message(mavlink.MAV_TYPE_GCS, mavlink.MAV_AUTOPILOT_INVALID,
                                                         0, 0, mavlink.MAV_STATE_ACTIVE, 3))

    def _for_me(self, msg: Any) -> bool:
        target = getattr(msg, "target_system", 0)
        return target in (0, self.system_id)

    def receive(self, data: bytes, now_s: float) -> None:
        if not data:
            return
        for msg in self._mav.parse_buffer(data) or []:
            mtype = msg.get_type()
            if mtype == "BAD_DATA":
                self.bad_data += 1
                continue
            src = (msg.get_srcSystem(), msg.get_srcComponent())
            seq = msg.get_seq()
            last = self._last_seq.get(src)
            if last is not None:
                self.seq_gaps += (seq - last - 1) % 256
            self._last_seq[src] = seq
            if src[0] != VEHICLE_SYSTEM_ID or not self._for_me(msg):
                continue  # the radios' RADIO_STATUS is counted as heard, then ignored; others' answers too
            self.received[mtype] += 1
            if mtype == "STATUSTEXT":
                self._on_statustext(msg)
            self._on_message(msg, mtype, now_s)

    def _on_statustext(self, msg: Any) -> None:
        """Count each sentence once, its 50-character chunks joined (a chunk lost on the radio loses the
        sentence; its other chunks are dropped when the next sentence starts)."""
        text = msg.text
        chunk_id = getattr(msg, "id", 0)
        if chunk_id == 0:
            self.texts[text] += 1
            return
        pieces = self._chunks.setdefault(chunk_id, [])
        if getattr(msg, "chunk_seq", 0) != len(pieces):
            self._chunks.pop(chunk_id, None)
            return
        pieces.append(text)
        if len(text) < 50:  # the last chunk is the short one
            self.texts["".join(self._chunks.pop(chunk_id))] += 1
        for stale in [k for k in self._chunks if k != chunk_id]:
            del self._chunks[stale]

    def _on_message(self, msg: Any, mtype: str, now_s: float) -> None:
        """What the client does with a message for it."""

    def report(self) -> dict:
        return {"system_id": self.system_id, "messages": sum(self.received.values()),
                "by_type": dict(sorted(self.received.items())), "bad_data": self.bad_data,
                "vehicle_packets_missed": self.seq_gaps, "statustexts": dict(self.texts.most_common(12))}


@dataclass(slots=True)
class _Upload:
    mission_type: int
    items: list[MissionItem]
    started_s: float | None = None
    count_sent_s: float | None = None
    last_request_s: float | None = None


@dataclass(slots=True)
class SoakOperator(_Client):
    """The QGC-like operator that loops the mission; see the module docstring."""

    system_id: int = OPERATOR_SYSTEM_ID
    mission: Mission | None = None
    fence: tuple[MissionItem, ...] = ()
    rally: tuple[MissionItem, ...] = ()
    reupload_every: int = 3
    resume_after_s: float = 10.0
    phase: OperatorPhase = OperatorPhase.UPLOAD
    starts: int = 0  # MISSION_START accepted
    completions: int = 0  # MISSION_CURRENT said complete after a start
    uploads_ok: int = 0
    uploads_refused: int = 0
    uploads_restarted: int = 0
    resumes: int = 0  # AUTO again after a hold that was not the end
    rearms: int = 0
    acks_refused: int = 0
    _uploads: list[_Upload] = field(default_factory=list)
    _pending: _Pending | None = None
    _streams_asked: bool = False
    _armed: bool = False
    _mode: int | None = None
    _mission_state: int | None = None
    _started_s: float | None = None
    _seen_active: bool = False
    _held_since_s: float | None = None

    def __post_init__(self) -> None:
        _Client.__post_init__(self)
        if self.mission is None:
            raise ValueError("the operator needs a mission to loop")
        self._queue_uploads(first=True)

    def _queue_uploads(self, first: bool) -> None:
        assert self.mission is not None
        todo = [(mavlink.MAV_MISSION_TYPE_FENCE, list(self.fence)), (mavlink.MAV_MISSION_TYPE_RALLY, list(self.rally))]
        todo = todo if first else []
        todo.append((mavlink.MAV_MISSION_TYPE_MISSION, [self.mission.home, *self.mission.items]))
        self._uploads = [_Upload(t, items) for t, items in todo if items]
        self.phase = OperatorPhase.UPLOAD

    def poll(self, now_s: float) -> bytes:
        self._heartbeat(now_s)
        if not self._streams_asked:
            self._streams_asked = True
            for stream, rate in QGC_STREAM_RATES_HZ.items():
                self._send(mavlink.MAVLink_request_data_stream_message(VEHICLE_SYSTEM_ID, VEHICLE_COMPONENT_ID,
                                                                       stream, rate, 1))
        if self.phase is OperatorPhase.UPLOAD:
            self._poll_upload(now_s)
        elif self.phase is OperatorPhase.ARM and self._pending is None:
            self._pending = _Pending(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, (1.0,))
        elif self.phase is OperatorPhase.START and self._pending is None:
            self._pending = _Pending(mavlink.MAV_CMD_MISSION_START, (0.0, 0.0))
        elif self.phase is OperatorPhase.RUNNING:
            self._watch(now_s)
        p = self._pending
        if p is not None and (p.sent_s is None or now_s - p.sent_s >= COMMAND_RETRY_S):
            p.sent_s = now_s
            args = [*p.params, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0][:7]
            self._send(mavlink.MAVLink_command_long_message(VEHICLE_SYSTEM_ID, VEHICLE_COMPONENT_ID, p.command, 0,
                                                            *args))
        return self._take_out()

    def _poll_upload(self, now_s: float) -> None:
        if not self._uploads:
            self.phase = OperatorPhase.START if self._armed else OperatorPhase.ARM
            return
        up = self._uploads[0]
        if up.started_s is None:
            up.started_s = now_s
        if up.last_request_s is not None and now_s - up.last_request_s > UPLOAD_STALL_S:
            self.uploads_restarted += 1  # QGC would have failed it; the operator presses Upload again
            up.last_request_s = None
            up.count_sent_s = None
        if up.last_request_s is None and (up.count_sent_s is None or now_s - up.count_sent_s >= ACK_TIMEOUT_S):
            up.count_sent_s = now_s
            self._send(mavlink.MAVLink_mission_count_message(VEHICLE_SYSTEM_ID, VEHICLE_COMPONENT_ID, len(up.items),
                                                             up.mission_type))

    def _watch(self, now_s: float) -> None:
        """The mission runs: start it again at its end; answer a hold or a disarm as an operator."""
        if not self._armed:
            self.rearms += 1
            self.phase = OperatorPhase.ARM
            return
        if self._mission_state == mavlink.MISSION_STATE_ACTIVE:
            self._seen_active = True
        if self._seen_active and self._mission_state == mavlink.MISSION_STATE_COMPLETE:
            self.completions += 1
            self._seen_active = False
            if self.reupload_every > 0 and self.completions % self.reupload_every == 0:
                self._queue_uploads(first=False)
            else:
                self.phase = OperatorPhase.START
            return
        if self._mode is not None and self._mode != AUTO_MODE:
            if self._held_since_s is None:
                self._held_since_s = now_s
            elif now_s - self._held_since_s >= self.resume_after_s and self._pending is None:
                self.resumes += 1
                self._held_since_s = None
                self._pending = _Pending(mavlink.MAV_CMD_DO_SET_MODE,
                                         (float(mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED), float(AUTO_MODE)))
        else:
            self._held_since_s = None

    def _on_message(self, msg: Any, mtype: str, now_s: float) -> None:
        if mtype == "HEARTBEAT":
            self._armed = bool(msg.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED)
            self._mode = msg.custom_mode
        elif mtype == "MISSION_CURRENT":
            self._mission_state = msg.mission_state
        elif mtype in ("MISSION_REQUEST_INT", "MISSION_REQUEST"):
            self._on_request(msg, now_s)
        elif mtype == "MISSION_ACK":
            self._on_mission_ack(msg)
        elif mtype == "COMMAND_ACK":
            self._on_command_ack(msg, now_s)

    def _on_request(self, msg: Any, now_s: float) -> None:
        if self.phase is not OperatorPhase.UPLOAD or not self._uploads:
            return
        up = self._uploads[0]
        if msg.mission_type != up.mission_type or not 0 <= msg.seq < len(up.items):
            return
        up.last_request_s = now_s
        item = dataclasses.replace(up.items[msg.seq], seq=msg.seq)
        self._send(item_to_message(item, peer=VEHICLE, mission_type=msg.mission_type))

    def _on_mission_ack(self, msg: Any) -> None:
        if self.phase is not OperatorPhase.UPLOAD or not self._uploads:
            return
        up = self._uploads[0]
        if msg.mission_type != up.mission_type or up.count_sent_s is None:
            return
        if msg.type == mavlink.MAV_MISSION_ACCEPTED:
            self.uploads_ok += 1
            self._uploads.pop(0)
        else:  # refused (another GCS uploading, say): the operator tries again
            self.uploads_refused += 1
            up.last_request_s = None
            up.count_sent_s = None

    def _on_command_ack(self, msg: Any, now_s: float) -> None:
        p = self._pending
        if p is None or msg.command != p.command:
            return
        self._pending = None
        if msg.result != mavlink.MAV_RESULT_ACCEPTED:
            self.acks_refused += 1  # asked again at the next poll (arming before the position settles)
            return
        if p.command == mavlink.MAV_CMD_COMPONENT_ARM_DISARM:
            self._armed = True
            self.phase = OperatorPhase.START
        elif p.command == mavlink.MAV_CMD_MISSION_START:
            self.starts += 1
            self._started_s = now_s
            self._seen_active = False
            self._mission_state = None  # the next MISSION_CURRENT says how the new run goes
            self._mode = AUTO_MODE
            self.phase = OperatorPhase.RUNNING
        elif p.command == mavlink.MAV_CMD_DO_SET_MODE:
            self._mode = AUTO_MODE

    def report(self) -> dict:
        out = _Client.report(self)
        out.update({"role": "operator (QGC-like: all streams, loops the mission)", "mission_starts": self.starts,
                    "missions_completed_seen": self.completions, "uploads_ok": self.uploads_ok,
                    "uploads_refused": self.uploads_refused, "uploads_restarted": self.uploads_restarted,
                    "resumes_after_hold": self.resumes, "rearms": self.rearms,
                    "commands_refused": self.acks_refused, "phase": self.phase.value})
        return out


@dataclass(slots=True)
class _Download:
    started_s: float
    count: int | None = None
    items: set[int] = field(default_factory=set)
    asked_s: float = 0.0
    tries: int = 0


@dataclass(slots=True)
class SoakObserver(_Client):
    """The second ground station: heartbeats, a parameter read now and then, mission downloads."""

    system_id: int = OBSERVER_SYSTEM_ID
    param_every_s: float = 20.0
    download_every_s: float = 90.0
    params_asked: int = 0
    params_answered: int = 0
    downloads_ok: int = 0
    downloads_failed: int = 0
    _next_param_s: float = 5.0
    _param_index: int = 0
    _param_count: int | None = None
    _next_download_s: float = 30.0
    _download: _Download | None = None

    def poll(self, now_s: float) -> bytes:
        self._heartbeat(now_s)
        if now_s >= self._next_param_s:
            self._next_param_s = now_s + self.param_every_s
            self.params_asked += 1
            index = self._param_index % self._param_count if self._param_count else 0
            self._param_index += 1
            self._send(mavlink.MAVLink_param_request_read_message(VEHICLE_SYSTEM_ID, VEHICLE_COMPONENT_ID, b"",
                                                                  index))
        d = self._download
        if d is None and now_s >= self._next_download_s:
            self._next_download_s = now_s + self.download_every_s
            d = self._download = _Download(now_s)
            self._ask(d, now_s)
        elif d is not None and now_s - d.asked_s >= (ACK_TIMEOUT_S if d.count is None else ITEM_RETRY_S):
            if d.tries >= ITEM_TRIES:
                self.downloads_failed += 1
                self._download = None
            else:
                self._ask(d, now_s)
        return self._take_out()

    def _ask(self, d: _Download, now_s: float) -> None:
        d.asked_s = now_s
        d.tries += 1
        mission = mavlink.MAV_MISSION_TYPE_MISSION
        if d.count is None:
            self._send(mavlink.MAVLink_mission_request_list_message(VEHICLE_SYSTEM_ID, VEHICLE_COMPONENT_ID, mission))
            return
        seq = min(set(range(d.count)) - d.items)
        self._send(mavlink.MAVLink_mission_request_int_message(VEHICLE_SYSTEM_ID, VEHICLE_COMPONENT_ID, seq, mission))

    def _on_message(self, msg: Any, mtype: str, now_s: float) -> None:
        if mtype == "PARAM_VALUE":
            self._param_count = msg.param_count
            self.params_answered += 1
            return
        d = self._download
        if d is None or getattr(msg, "mission_type", None) != mavlink.MAV_MISSION_TYPE_MISSION:
            return
        if mtype == "MISSION_COUNT" and d.count is None:
            d.count = msg.count
            d.tries = 0
            if d.count == 0:
                self._finish(ok=True)
            else:
                self._ask(d, now_s)
        elif mtype == "MISSION_ITEM_INT" and d.count is not None and msg.seq not in d.items:
            d.items.add(msg.seq)
            d.tries = 0
            if len(d.items) == d.count:
                self._finish(ok=True)
            else:
                self._ask(d, now_s)

    def _finish(self, ok: bool) -> None:
        self._send(mavlink.MAVLink_mission_ack_message(VEHICLE_SYSTEM_ID, VEHICLE_COMPONENT_ID,
                                                      mavlink.MAV_MISSION_ACCEPTED, mavlink.MAV_MISSION_TYPE_MISSION))
        if ok:
            self.downloads_ok += 1
        self._download = None

    def report(self) -> dict:
        out = _Client.report(self)
        out.update({"role": "observer (second GCS: parameter reads, mission downloads)",
                    "params_asked": self.params_asked, "params_answered": self.params_answered,
                    "downloads_ok": self.downloads_ok, "downloads_failed": self.downloads_failed})
        return out
