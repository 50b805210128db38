"""The MAVLink mission protocol, vehicle side, as a sans-IO state machine (h11 style).

This module owns the mission transfers between ground stations and the ``MissionStore``:
upload, download, clear, set current, for the three MAV_MISSION_TYPEs (0 mission, 1 fence,
2 rally), with MISSION_ITEM_INT and legacy MISSION_ITEM. It has no sockets, threads, sleeps or
clocks: ``MissionProtocol.receive(msg, now_s)`` takes one decoded pymavlink message and the time,
``tick(now_s)`` runs the timers, and both return a list of outputs in order, each either a
pymavlink message to send (the caller encodes it with its own ``MAVLink`` object, which sets our
system and component ids) or a ``MissionEvent`` for the vehicle. Messages are addressed (their
target_system/target_component name the ground station); a runtime with several links sends
them on the link that GCS was last heard on, or on all of them.

Behaviour (ArduPilot's vehicle side, with QGroundControl's and MAVProxy's timings in mind):

* Addressing: messages whose target_system is neither ours nor 0 (broadcast), or whose
  target_component is neither ours nor 0, are ignored; so are messages we sent ourselves.
* Upload (GCS -> vehicle): MISSION_COUNT starts it; we ask for items one at a time, in order,
  with MISSION_REQUEST_INT (MISSION_REQUEST once the GCS has answered with a legacy
  MISSION_ITEM); both item messages are accepted for either request. Each item is validated as
  it arrives (``store.validate_upload_item``); the first bad one ends the upload with a
  MISSION_ACK carrying its precise MAV_MISSION_RESULT. After the last item the whole list is
  validated and saved (``MissionStore.replace``) and MISSION_ACK ACCEPTED is sent. The stored
  list changes only then: a failed, cancelled or abandoned upload leaves the old one, which the
  vehicle keeps flying. The store writes through the runtime's IO port
  (``MissionStore.begin_replace``). On the rover the port writes on its own thread: the upload
  then waits in ``UploadState.SAVING`` (a repeat of the last item is ignored, a new MISSION_COUNT
  or MISSION_CLEAR_ALL of that type is denied) and ``tick`` sends the final MISSION_ACK once the
  write's result has come, or MAV_MISSION_ERROR after ``MissionTiming.save_timeout_s`` (a write
  that lands after that is undone: the store writes the old list again). A synchronous port
  answers in the same call. A refused write (disk full, read-only, I/O error) is a ``WriteFailed``
  value: the upload then ends with MISSION_ACK MAV_MISSION_ERROR and a ``TransferFailed`` event
  carrying the failure (an ERROR STATUSTEXT, "could not be saved (disk full); the old one is
  kept"), and no ``MissionChanged``, so the vehicle keeps the old list too. A clear the disk refuses is
  answered the same way. Mission seq 0 is home and is stored as such (ArduPilot convention).
  Count 0 clears (a mission keeps its home). A count above ``MissionStore.max_items`` gets
  MAV_MISSION_NO_SPACE.
* Upload retries: the wanted item is asked for again ``MissionTiming.item_retry_s`` (default
  0.5 s) after the last request, at most ``item_retries`` (default 5) times in a row; then the
  upload is abandoned with MISSION_ACK MAV_MISSION_OPERATION_CANCELLED (as ArduPilot does on its
  upload timeout) and a ``TransferFailed`` event. The interval is below QGroundControl's 1.5 s
  ack timeout (after sending an item QGC waits that long for the next request, then fails the
  upload), so a lost request or item is recovered before QGC gives up, and above a SiK radio's
  round trip, so a healthy link sees no duplicate requests. QGC's own 0.25 s item retry is for
  its downloads. With ``adaptive_retry`` the interval follows the measured round trip instead
  (``retry_interval_s``: 1.5 x the uploading GCS's smoothed request -> item time plus 20 ms,
  between ``min_item_retry_s`` and ``item_retry_s``); the runtime uses that, with 0.25 s and 30
  retries (``companion.runtime.LINK_MISSION_TIMING``).
* Upload sequence: a duplicate (seq below the wanted one, e.g. the GCS answering a request we
  repeated) is ignored, because the request for the wanted item is already on its way; an item
  ahead of the wanted one is ignored and the wanted one requested again at once (it counts as a
  retry). A duplicate of the last item after completion (our final ACK was lost) gets the final
  ACK again, for ``final_ack_repeat_s``. After an upload that needed a retry or got a duplicate,
  the final ACK is also repeated ``final_ack_repeats`` times (default 0), ``item_retry_s`` apart,
  until the GCS starts another transfer (QGC never repeats its last item).
* Aborts: a MISSION_ACK from the uploading GCS cancels its upload; a new MISSION_COUNT from it
  restarts (QGC repeats MISSION_COUNT when it hears no request); MISSION_CLEAR_ALL from it
  cancels and clears. Nothing is stored in any of these cases.
* Concurrent uploads: one per mission type at a time. While one GCS uploads, MISSION_COUNT,
  items and MISSION_CLEAR_ALL of that type from another GCS get MAV_MISSION_DENIED (ArduPilot's
  rule); the first upload goes on. Uploads of different types are independent.
* Download (vehicle -> GCS): MISSION_REQUEST_LIST snapshots the list and answers MISSION_COUNT;
  MISSION_REQUEST_INT / MISSION_REQUEST get MISSION_ITEM_INT / MISSION_ITEM from the snapshot,
  in any order and any number at once (MAVProxy asks for several). If no request follows,
  MISSION_COUNT is sent again after ``count_retry_s`` (1.5 s, QGC's ack timeout), at most
  ``count_retries`` times. The GCS's final MISSION_ACK ends the download; without one (MAVProxy)
  it ends quietly ``download_idle_s`` after the last request. Once a seq has been asked for
  twice in a download (the link loses packets), every answer from then on is sent
  ``download_copies`` times (default 1), ``copy_spacing_s`` apart. A count of 0 ends the
  download at once: no request can follow, and MAVProxy, which sends no ACK, would print every
  repeated count. A request outside any download is answered from the stored list (stateless, as ArduPilot does);
  a seq beyond the list gets MISSION_ACK MAV_MISSION_INVALID_SEQUENCE. Downloads are allowed
  during an upload of the same type (ArduPilot denies them): the snapshot is the stored list,
  which the upload has not touched. A MISSION_ACK from a GCS that both downloads and uploads
  one type ends the download if it is ACCEPTED and cancels the upload otherwise.
* MISSION_CLEAR_ALL (mission_type 255 = all three) clears and answers MISSION_ACK ACCEPTED.
* MISSION_SET_CURRENT and ``set_current(seq)`` (for MAV_CMD_DO_SET_MISSION_CURRENT) make item
  seq (1..N) current and answer MISSION_CURRENT; an out-of-range seq leaves it unchanged, still
  answers MISSION_CURRENT (the unchanged seq, per the mission protocol) and returns a
  ``RequestRefused`` event for a STATUSTEXT.
* Guided goto: a MISSION_ITEM(_INT) with current=2 (QGC's "go to location") is not part of an
  upload: a valid NAV_WAYPOINT becomes a ``GuidedItemReceived`` event and the vehicle answers it
  with ``guided_ack_msg``; current=3 (altitude change) is not for a rover: MAV_MISSION_UNSUPPORTED.
* MISSION_WRITE_PARTIAL_LIST and MISSION_REQUEST_PARTIAL_LIST: MAV_MISSION_UNSUPPORTED.

Errors: nothing a ground station sends raises; every refusal is a MISSION_ACK result code plus
an event with a sentence for STATUSTEXT. ``MissionProtocolError`` means a bug here (a transition
missing from the tables), never a peer's fault. All transitions are in ``UPLOAD_TRANSITIONS`` and
``DOWNLOAD_TRANSITIONS``; the handlers only pick the trigger.
"""

from __future__ import annotations

import enum
import math
from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass, field
from typing import NamedTuple, TypeAlias, TypeVar

from pymavlink.dialects.v20 import ardupilotmega as mavlink

from companion.io.storage import PendingWrite, WriteFailed, WriteFailure
from companion.mission import items as mi
from companion.mission.items import MissionItem
from companion.mission.store import (
    MISSION_TYPES,
    MissionStore,
    mission_type_name,
    validate_upload_item,
)
from companion.mission.validate import MissionError, command_label, validate_item

__all__ = [
    "DOWNLOAD_TRANSITIONS",
    "HANDLED_MESSAGES",
    "UPLOAD_TRANSITIONS",
    "CurrentChanged",
    "DownloadState",
    "GuidedItemReceived",
    "MissionChanged",
    "MissionEvent",
    "MissionProtocol",
    "MissionProtocolError",
    "MissionTiming",
    "Output",
    "Peer",
    "RequestRefused",
    "SetCurrentResult",
    "TransferFailed",
    "Trigger",
    "UploadState",
    "events_of",
    "item_from_message",
    "item_to_message",
    "messages_of",
    "next_state",
]

MAV_MISSION_TYPE_ALL = mavlink.MAV_MISSION_TYPE_ALL
UINT16_MAX = 65535
_INT32_MIN = -(2**31)
_INT32_MAX = 2**31 - 1
_FLOAT32_MAX = 3.4028234663852886e38
CURRENT_GUIDED = 2
CURRENT_CHANGE_ALT = 3


class MissionProtocolError(RuntimeError):
    """A bug in this module: a (state, trigger) pair missing from a transition table."""


# ---------------------------------------------------------------------------------------------
# Values: peers, timing, events


class Peer(NamedTuple):
    """A ground station: the system and component ids its messages come from."""

    system: int
    component: int

    def __str__(self) -> str:
        return f"{self.system}/{self.component}"


SPURIOUS_RETRY_SRTT_GROWTH = 1.25  # per duplicate item: a few items to catch a slowed link up


@dataclass(frozen=True, slots=True, kw_only=True)
class MissionTiming:
    """Timeouts and retries, in seconds and counts (see the module docstring for why).

    :param item_retry_s: upload: ask again for the wanted item after this long (default 0.5 s,
        under QGC's 1.5 s ack timeout).
    :param item_retries: upload: requests repeated in a row before the upload is abandoned
        (default 5, QGC's retry count); abandoned after (item_retries + 1) * item_retry_s.
    :param count_retry_s: download: send MISSION_COUNT again after this long without a request
        (default 1.5 s).
    :param count_retries: download: how many times MISSION_COUNT is repeated (default 3).
    :param download_idle_s: download: forget it this long after the last request (default 5 s;
        for GCSs that send no final MISSION_ACK, like MAVProxy).
    :param final_ack_repeat_s: upload: for this long after completion a duplicate of the last
        item gets the final MISSION_ACK again (default 5 s).
    :param final_ack_repeats: upload: the final MISSION_ACK of a completed upload that needed a
        retry or got a duplicate (the link loses packets) is sent this many more times,
        ``item_retry_s`` apart, until the GCS starts another transfer (default 0).
        QGroundControl never repeats its last item: if the ACK is lost it fails the upload after
        its 1.5 s ack timeout, so on a lossy radio the vehicle repeats the ACK instead.
    :param download_copies: download: once a download has seen a repeated request (the link
        loses packets), every item is sent this many times, ``copy_spacing_s`` apart so that the
        copies travel in different radio frames (default 1: once).
    :param copy_spacing_s: download: time between those copies (default 0.05 s).
    :param adaptive_retry: upload: ask again after 1.5 x the smoothed round trip (request sent ->
        item received, measured on exchanges without a retry, 20 ms added), kept between
        ``min_item_retry_s`` and ``item_retry_s`` (default False: always ``item_retry_s``). On a
        lossy radio this gives the GCS many more requests inside its ack timeout, without
        duplicate requests on a healthy link.
    :param min_item_retry_s: upload: the shortest adaptive retry interval (default 0.1 s).
    :param save_timeout_s: upload: the longest wait for the store's write of a completed upload
        (state SAVING); then MAV_MISSION_ERROR, the old list kept (default 5 s, inside QGC's
        1.5 s ack timeout times its 5 retries of the last item).
    """

    item_retry_s: float = 0.5
    item_retries: int = 5
    count_retry_s: float = 1.5
    count_retries: int = 3
    download_idle_s: float = 5.0
    final_ack_repeat_s: float = 5.0
    final_ack_repeats: int = 0
    download_copies: int = 1
    copy_spacing_s: float = 0.05
    adaptive_retry: bool = False
    min_item_retry_s: float = 0.1
    save_timeout_s: float = 5.0

    def __post_init__(self) -> None:
        for name in ("item_retry_s", "count_retry_s", "download_idle_s", "final_ack_repeat_s", "copy_spacing_s",
                     "min_item_retry_s", "save_timeout_s"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0.0):
                raise ValueError(f"{name} must be a positive number of seconds, not {value}")
        for name in ("item_retries", "count_retries", "final_ack_repeats"):
            if getattr(self, name) < 0:
                raise ValueError(f"{name} must not be negative")
        if self.download_copies < 1:
            raise ValueError("download_copies must be at least 1")

    @property
    def upload_abandon_s(self) -> float:
        """Silence after the last request before an upload is abandoned."""
        return (self.item_retries + 1) * self.item_retry_s


def _check_mission_type(mission_type: int) -> None:
    if mission_type not in MISSION_TYPES:
        raise ValueError(f"mission_type must be 0, 1 or 2, not {mission_type}")


@dataclass(frozen=True, slots=True, kw_only=True)
class MissionEvent:
    """Base of everything the protocol tells the vehicle (as opposed to messages to send)."""


@dataclass(frozen=True, slots=True, kw_only=True)
class MissionChanged(MissionEvent):
    """The stored list of ``mission_type`` was replaced (upload completed, or cleared)."""

    mission_type: int
    count: int

    def __post_init__(self) -> None:
        _check_mission_type(self.mission_type)
        if self.count < 0:
            raise ValueError("count must not be negative")


@dataclass(frozen=True, slots=True, kw_only=True)
class CurrentChanged(MissionEvent):
    """A ground station made mission item ``seq`` current: fly it next."""

    seq: int

    def __post_init__(self) -> None:
        if self.seq < 0:
            raise ValueError("seq must not be negative")


@dataclass(frozen=True, slots=True, kw_only=True)
class TransferFailed(MissionEvent):
    """An upload ended without changing the stored list; ``text`` is for STATUSTEXT.

    :param result: the MAV_MISSION_RESULT that was sent to the GCS.
    :param reason: what went wrong, for a person.
    :param severity: MAV_SEVERITY for the STATUSTEXT.
    :param write_failure: set when the list was valid but the disk refused it (the result is
        then MAV_MISSION_ERROR), None for every other failure.
    """

    mission_type: int
    result: int
    reason: str
    severity: int = mavlink.MAV_SEVERITY_WARNING
    write_failure: WriteFailed | None = None

    def __post_init__(self) -> None:
        _check_mission_type(self.mission_type)

    @property
    def text(self) -> str:
        return f"{mission_type_name(self.mission_type).capitalize()} upload failed: {self.reason}"


@dataclass(frozen=True, slots=True, kw_only=True)
class RequestRefused(MissionEvent):
    """A request was refused (denied upload, bad seq, unknown type); ``text`` is for STATUSTEXT.

    :param mission_type: the type asked for, as sent (may be an unknown one).
    :param result: the MAV_MISSION_RESULT sent, or for set current the MAV_RESULT returned.
    """

    mission_type: int
    result: int
    reason: str
    severity: int = mavlink.MAV_SEVERITY_WARNING

    @property
    def text(self) -> str:
        return f"{mission_type_name(self.mission_type).capitalize()}: {self.reason}"


@dataclass(frozen=True, slots=True, kw_only=True)
class GuidedItemReceived(MissionEvent):
    """A "go to this point" item (MISSION_ITEM(_INT) with current=2), already validated.

    The vehicle decides (is GUIDED possible?) and answers with ``MissionProtocol.guided_ack_msg``.
    """

    item: MissionItem
    peer: Peer
    legacy: bool = False


Output: TypeAlias = mavlink.MAVLink_message | MissionEvent


def messages_of(outputs: Iterable[Output]) -> list[mavlink.MAVLink_message]:
    """The messages to send, in order."""
    return [out for out in outputs if isinstance(out, mavlink.MAVLink_message)]


def events_of(outputs: Iterable[Output]) -> list[MissionEvent]:
    """The events for the vehicle, in order."""
    return [out for out in outputs if isinstance(out, MissionEvent)]


@dataclass(frozen=True, slots=True)
class SetCurrentResult:
    """What ``set_current`` did: ``result`` is a MAV_RESULT for the COMMAND_ACK of
    MAV_CMD_DO_SET_MISSION_CURRENT; ``outputs`` are to be handled as ``receive``'s."""

    result: int
    outputs: tuple[Output, ...]

    @property
    def accepted(self) -> bool:
        return self.result == mavlink.MAV_RESULT_ACCEPTED


# ---------------------------------------------------------------------------------------------
# Conversion between MissionItem and MISSION_ITEM(_INT)


def _int32(value: float) -> int:
    if not math.isfinite(value):
        return 0
    return max(_INT32_MIN, min(_INT32_MAX, round(value)))


def _float32(value: float) -> float:
    if math.isfinite(value) and abs(value) > _FLOAT32_MAX:
        return math.copysign(math.inf, value)
    return value


def item_from_message(msg: mavlink.MAVLink_message) -> MissionItem:
    """A MissionItem from MISSION_ITEM_INT (x/y in degE7, raw in frame MISSION) or MISSION_ITEM."""
    x: float = msg.x
    y: float = msg.y
    if msg.get_type() == "MISSION_ITEM_INT" and msg.frame != mi.MAV_FRAME_MISSION:
        x, y = msg.x / 1e7, msg.y / 1e7
    return MissionItem(
        seq=msg.seq,
        command=msg.command,
        frame=msg.frame,
        param1=msg.param1,
        param2=msg.param2,
        param3=msg.param3,
        param4=msg.param4,
        lat_deg=float(x),
        lon_deg=float(y),
        alt_m=msg.z,
        autocontinue=bool(msg.autocontinue),
    )


def item_to_message(
    item: MissionItem, *, peer: Peer, mission_type: int, current: bool = False, legacy: bool = False
) -> mavlink.MAVLink_message:
    """MISSION_ITEM_INT (or MISSION_ITEM if ``legacy``) carrying ``item``, addressed to ``peer``."""
    params = [_float32(p) for p in (item.param1, item.param2, item.param3, item.param4)]
    if legacy:
        return mavlink.MAVLink_mission_item_message(
            peer.system,
            peer.component,
            item.seq,
            item.frame,
            item.command,
            int(current),
            int(item.autocontinue),
            *params,
            _float32(item.lat_deg),
            _float32(item.lon_deg),
            _float32(item.alt_m),
            mission_type,
        )
    scale = 1.0 if item.frame == mi.MAV_FRAME_MISSION else 1e7
    return mavlink.MAVLink_mission_item_int_message(
        peer.system,
        peer.component,
        item.seq,
        item.frame,
        item.command,
        int(current),
        int(item.autocontinue),
        *params,
        _int32(item.lat_deg * scale),
        _int32(item.lon_deg * scale),
        _float32(item.alt_m),
        mission_type,
    )


# ---------------------------------------------------------------------------------------------
# States and the transition tables


class UploadState(enum.Enum):
    IDLE = "idle"
    RECEIVING = "receiving"
    SAVING = "saving"  # every item came: the list is being written, the final MISSION_ACK waits for it


class DownloadState(enum.Enum):
    IDLE = "idle"
    COUNT_SENT = "count sent"  # MISSION_COUNT sent, no request yet
    SENDING = "sending"  # requests are being answered


class Trigger(enum.Enum):
    START = "start"  # upload: MISSION_COUNT > 0 accepted; download: MISSION_REQUEST_LIST
    ITEM = "item"  # upload: the wanted item arrived; download: a request answered
    RETRY = "retry"  # a timer repeated our last message
    SAVE = "save"  # upload: the last item came and is valid; its list is handed to the disk
    COMPLETE = "complete"  # upload: stored (or count 0); download: the GCS's final ACK
    FAIL = "fail"  # upload: refused or invalid; nothing stored
    CANCEL = "cancel"  # upload: the GCS cancelled (ACK, CLEAR_ALL)
    GIVE_UP = "give up"  # retries exhausted (upload: abandoned; download: no request came)
    GO_QUIET = "go quiet"  # download: no request for download_idle_s (MAVProxy sends no ACK)


_U, _D, _T = UploadState, DownloadState, Trigger

UPLOAD_TRANSITIONS: dict[UploadState, dict[Trigger, UploadState]] = {
    _U.IDLE: {_T.START: _U.RECEIVING, _T.COMPLETE: _U.IDLE, _T.FAIL: _U.IDLE},
    _U.RECEIVING: {
        _T.START: _U.RECEIVING,
        _T.ITEM: _U.RECEIVING,
        _T.RETRY: _U.RECEIVING,
        _T.SAVE: _U.SAVING,
        _T.COMPLETE: _U.IDLE,
        _T.FAIL: _U.IDLE,
        _T.CANCEL: _U.IDLE,
        _T.GIVE_UP: _U.IDLE,
    },
    _U.SAVING: {_T.COMPLETE: _U.IDLE, _T.FAIL: _U.IDLE},
}

DOWNLOAD_TRANSITIONS: dict[DownloadState, dict[Trigger, DownloadState]] = {
    _D.IDLE: {_T.START: _D.COUNT_SENT, _T.ITEM: _D.IDLE},
    _D.COUNT_SENT: {
        _T.START: _D.COUNT_SENT,
        _T.RETRY: _D.COUNT_SENT,
        _T.ITEM: _D.SENDING,
        _T.COMPLETE: _D.IDLE,
        _T.GIVE_UP: _D.IDLE,
    },
    _D.SENDING: {
        _T.START: _D.COUNT_SENT,
        _T.ITEM: _D.SENDING,
        _T.COMPLETE: _D.IDLE,
        _T.GO_QUIET: _D.IDLE,
    },
}


_State = TypeVar("_State", UploadState, DownloadState)


def next_state(table: Mapping[_State, Mapping[Trigger, _State]], state: _State, trigger: Trigger) -> _State:
    """The state after ``trigger`` in ``state``; MissionProtocolError if the table has no such move."""
    try:
        return table[state][trigger]
    except KeyError:
        raise MissionProtocolError(f"no transition from {state} on {trigger}") from None


@dataclass(slots=True)
class _Upload:
    state: UploadState = UploadState.IDLE
    peer: Peer | None = None
    count: int = 0
    received: list[MissionItem] = field(default_factory=list)
    legacy: bool = False
    last_request_s: float = 0.0
    retries: int = 0
    # The last completed upload, to repeat its final ACK if the GCS repeats its last item.
    done_peer: Peer | None = None
    done_count: int = 0
    done_result: int = 0
    done_s: float = -math.inf
    acks_left: int = 0  # final ACK repeats still to send (MissionTiming.final_ack_repeats)
    srtt_s: float | None = None  # smoothed request -> item round trip (kept across uploads of one peer)
    srtt_peer: Peer | None = None  # whose uploads measured srtt_s (each GCS may be on its own link)
    lossy: bool = False  # this upload needed a retry or got a duplicate
    next_ack_s: float = math.inf
    saving: PendingWrite | None = None  # SAVING: the store's write of the received list
    save_s: float = 0.0  # when it was handed over

    def move(self, trigger: Trigger) -> None:
        self.state = next_state(UPLOAD_TRANSITIONS, self.state, trigger)
        if self.state is UploadState.IDLE:
            self.peer, self.count, self.received, self.legacy, self.retries = None, 0, [], False, 0
            self.saving = None

    @property
    def next_seq(self) -> int:
        return len(self.received)


@dataclass(slots=True)
class _Download:
    state: DownloadState = DownloadState.IDLE
    peer: Peer | None = None
    snapshot: tuple[MissionItem, ...] = ()
    last_send_s: float = 0.0
    count_sends: int = 0
    answered: set[int] = field(default_factory=set)  # seqs sent in this download
    lossy: bool = False  # a seq was asked for twice: send items MissionTiming.download_copies times
    copies: list[tuple[float, mavlink.MAVLink_message]] = field(default_factory=list)  # (due_s, item)

    def move(self, trigger: Trigger) -> None:
        self.state = next_state(DOWNLOAD_TRANSITIONS, self.state, trigger)
        if self.state is DownloadState.IDLE:
            self.peer, self.snapshot, self.count_sends = None, (), 0
            self.answered, self.lossy, self.copies = set(), False, []


HANDLED_MESSAGES = frozenset(
    {
        "MISSION_COUNT",
        "MISSION_ITEM_INT",
        "MISSION_ITEM",
        "MISSION_REQUEST_LIST",
        "MISSION_REQUEST_INT",
        "MISSION_REQUEST",
        "MISSION_ACK",
        "MISSION_CLEAR_ALL",
        "MISSION_SET_CURRENT",
        "MISSION_WRITE_PARTIAL_LIST",
        "MISSION_REQUEST_PARTIAL_LIST",
    }
)


def _being_saved(up: _Upload) -> str:
    return f"denied: the upload from {up.peer} is being saved"


def _not_saved(failed: WriteFailed) -> str:
    return f"could not be saved ({failed.reason.value}); the old one is kept"


# ---------------------------------------------------------------------------------------------
# The protocol


class MissionProtocol:
    """The vehicle's side of the mission protocol for every ground station, over one store.

    :param store: the mission, fence and rally; replaced only by complete, valid uploads.
    :param system_id: our MAVLink system id (messages for other systems are ignored).
    :param component_id: our component id (1, the autopilot, for ArduPilot ground stations).
    :param timing: timeouts and retries; ``MissionTiming()`` by default.
    """

    def __init__(
        self,
        store: MissionStore,
        *,
        system_id: int = 1,
        component_id: int = mavlink.MAV_COMP_ID_AUTOPILOT1,
        timing: MissionTiming | None = None,
    ) -> None:
        if not 1 <= system_id <= 255:
            raise ValueError(f"system_id must be 1..255, not {system_id}")
        if not 1 <= component_id <= 255:
            raise ValueError(f"component_id must be 1..255, not {component_id}")
        self.store = store
        self.system_id = system_id
        self.component_id = component_id
        self.timing = MissionTiming() if timing is None else timing
        # A telemetry radio is in the path (the GCS endpoint saw RADIO_STATUS): its losses are random,
        # so a clean upload's final ACK can be lost as well, and is repeated like a lossy one's.
        self.radio_link = False
        self._uploads = {t: _Upload() for t in MISSION_TYPES}
        self._downloads = {t: _Download() for t in MISSION_TYPES}
        self._handlers: dict[str, Callable[[mavlink.MAVLink_message, Peer, float], list[Output]]] = {
            "MISSION_COUNT": self._on_count,
            "MISSION_ITEM_INT": self._on_item,
            "MISSION_ITEM": self._on_item,
            "MISSION_REQUEST_LIST": self._on_request_list,
            "MISSION_REQUEST_INT": self._on_request,
            "MISSION_REQUEST": self._on_request,
            "MISSION_ACK": self._on_ack,
            "MISSION_CLEAR_ALL": self._on_clear_all,
            "MISSION_SET_CURRENT": self._on_set_current,
            "MISSION_WRITE_PARTIAL_LIST": self._on_unsupported,
            "MISSION_REQUEST_PARTIAL_LIST": self._on_unsupported,
        }

    # -- state, for the vehicle, tests and docs ---------------------------------------------

    def upload_state(self, mission_type: int) -> UploadState:
        _check_mission_type(mission_type)
        return self._uploads[mission_type].state

    def download_state(self, mission_type: int) -> DownloadState:
        _check_mission_type(mission_type)
        return self._downloads[mission_type].state

    def uploading_peer(self, mission_type: int) -> Peer | None:
        _check_mission_type(mission_type)
        return self._uploads[mission_type].peer

    @property
    def busy(self) -> bool:
        """True while any transfer is in progress (e.g. to leave the radio room)."""
        uploading = any(u.state is not UploadState.IDLE for u in self._uploads.values())
        return uploading or any(d.state is not DownloadState.IDLE for d in self._downloads.values())

    @property
    def timers_idle(self) -> bool:
        """True when ``tick`` has nothing to do: no transfer, no final ACK to repeat, no copy queued."""
        for up in self._uploads.values():
            if up.state is not UploadState.IDLE or up.acks_left > 0:
                return False
        return all(down.state is DownloadState.IDLE and not down.copies for down in self._downloads.values())

    # -- inputs ---------------------------------------------------------------------------

    def receive(self, msg: mavlink.MAVLink_message, now_s: float) -> list[Output]:
        """Handle one decoded message received at ``now_s``; return what to send and report."""
        handler = self._handlers.get(msg.get_type())
        if handler is None:
            return []
        peer = Peer(msg.get_srcSystem(), msg.get_srcComponent())
        if peer == (self.system_id, self.component_id) or not self._for_us(msg):
            return []
        if msg.get_type() in ("MISSION_COUNT", "MISSION_REQUEST_LIST", "MISSION_CLEAR_ALL"):
            for up in self._uploads.values():  # a new transfer: stale final ACKs would end it
                if up.done_peer == peer:
                    up.acks_left = 0
        return handler(msg, peer, now_s)

    def tick(self, now_s: float) -> list[Output]:
        """Run the retry and timeout timers at ``now_s``; call it often (10 Hz or more)."""
        out: list[Output] = []
        for mission_type in MISSION_TYPES:
            out += self._tick_upload(mission_type, now_s)
            out += self._tick_download(mission_type, now_s)
        return out

    def set_current(self, seq: int) -> SetCurrentResult:
        """Make mission item ``seq`` (1..N) current, for MISSION_SET_CURRENT and
        MAV_CMD_DO_SET_MISSION_CURRENT; seq -1 keeps the current item (the command's meaning).

        Always outputs MISSION_CURRENT; adds ``CurrentChanged`` or ``RequestRefused``.
        """
        if seq == -1 and self.store.item_count:
            return SetCurrentResult(mavlink.MAV_RESULT_ACCEPTED, (self.mission_current_msg(),))
        try:
            self.store.set_current(seq)
        except MissionError as exc:
            refused = RequestRefused(
                mission_type=0, result=mavlink.MAV_RESULT_DENIED, reason=f"cannot set current item: {exc.problem}"
            )
            return SetCurrentResult(mavlink.MAV_RESULT_DENIED, (self.mission_current_msg(), refused))
        return SetCurrentResult(mavlink.MAV_RESULT_ACCEPTED, (self.mission_current_msg(), CurrentChanged(seq=seq)))

    # -- message helpers for the vehicle ----------------------------------------------------

    def mission_current_msg(
        self, *, mission_state: int | None = None, mission_mode: int = 0
    ) -> mavlink.MAVLink_mission_current_message:
        """MISSION_CURRENT: the current seq and the item total (home not counted; 65535 = none).

        :param mission_state: MISSION_STATE (the vehicle knows whether it runs); by default
            NO_MISSION without items, UNKNOWN otherwise.
        :param mission_mode: 0 unknown, 1 in a mission mode, 2 suspended.
        """
        total = self.store.item_count
        if mission_state is None:
            mission_state = mavlink.MISSION_STATE_UNKNOWN if total else mavlink.MISSION_STATE_NO_MISSION
        return mavlink.MAVLink_mission_current_message(
            self.store.current_seq, total if total else UINT16_MAX, mission_state, mission_mode
        )

    @staticmethod
    def item_reached_msg(seq: int) -> mavlink.MAVLink_mission_item_reached_message:
        """MISSION_ITEM_REACHED for ``seq`` (send it for every item, DO_ commands included)."""
        return mavlink.MAVLink_mission_item_reached_message(seq)

    def guided_ack_msg(self, event: GuidedItemReceived, result: int) -> mavlink.MAVLink_mission_ack_message:
        """The MISSION_ACK answering a guided item: MAV_MISSION_ACCEPTED, or ERROR if refused."""
        return self._ack(event.peer, result, 0)

    # -- addressing -----------------------------------------------------------------------

    def _for_us(self, msg: mavlink.MAVLink_message) -> bool:
        target_system = getattr(msg, "target_system", 0)
        target_component = getattr(msg, "target_component", 0)
        return target_system in (0, self.system_id) and target_component in (0, self.component_id)

    @staticmethod
    def _ack(peer: Peer, result: int, mission_type: int) -> mavlink.MAVLink_mission_ack_message:
        return mavlink.MAVLink_mission_ack_message(peer.system, peer.component, result, mission_type)

    def _refuse(self, peer: Peer, mission_type: int, result: int, reason: str) -> list[Output]:
        return [
            self._ack(peer, result, mission_type),
            RequestRefused(mission_type=mission_type, result=result, reason=reason),
        ]

    def _unknown_type(self, peer: Peer, mission_type: int) -> list[Output]:
        return self._refuse(
            peer, mission_type, mavlink.MAV_MISSION_UNSUPPORTED, "not supported (0 mission, 1 fence, 2 rally)"
        )

    # -- upload ---------------------------------------------------------------------------

    def _on_count(self, msg: mavlink.MAVLink_message, peer: Peer, now_s: float) -> list[Output]:
        mission_type = msg.mission_type
        if mission_type not in MISSION_TYPES:
            return self._unknown_type(peer, mission_type)
        up = self._uploads[mission_type]
        if up.state is UploadState.SAVING:
            return self._refuse(peer, mission_type, mavlink.MAV_MISSION_DENIED, _being_saved(up))
        if up.state is UploadState.RECEIVING and up.peer != peer:
            return self._refuse(
                peer,
                mission_type,
                mavlink.MAV_MISSION_DENIED,
                f"upload from {peer} denied: {up.peer} is uploading",
            )
        limit = self.store.max_items(mission_type)
        if msg.count > limit:
            up.move(Trigger.FAIL)
            reason = f"{msg.count} items do not fit (at most {limit})"
            return self._fail(peer, mission_type, mavlink.MAV_MISSION_NO_SPACE, reason)
        if msg.count == 0:
            up.move(Trigger.COMPLETE)
            changed = self._clear(mission_type)
            if isinstance(changed, WriteFailed):
                return self._fail(peer, mission_type, mavlink.MAV_MISSION_ERROR, _not_saved(changed), failure=changed)
            return [self._ack(peer, mavlink.MAV_MISSION_ACCEPTED, mission_type), changed]
        up.move(Trigger.START)
        up.peer, up.count, up.received, up.legacy, up.retries = peer, msg.count, [], False, 0
        up.lossy = False
        if up.srtt_peer != peer:
            # Another GCS's round trip (say over UDP, when this one is on the radio) would set a
            # retry interval below this link's round trip, and, as only exchanges without a retry
            # are measured, it would never be corrected: every item would be asked for twice.
            up.srtt_s, up.srtt_peer = None, peer
        return [self._request(mission_type, up, now_s)]
        return [self._request(mission_type, up, now_s)]

    def _request(self, mission_type: int, up: _Upload, now_s: float) -> mavlink.MAVLink_message:
        assert up.peer is not None
        up.last_request_s = now_s
        message = mavlink.MAVLink_mission_request_message if up.legacy else mavlink.MAVLink_mission_request_int_message
        return message(up.peer.system, up.peer.component, up.next_seq, mission_type)

    def _on_item(self, msg: mavlink.MAVLink_message, peer: Peer, now_s: float) -> list[Output]:
        mission_type = msg.mission_type
        legacy = msg.get_type() == "MISSION_ITEM"
        if msg.current == CURRENT_GUIDED and mission_type == 0:
            return self._guided(msg, peer, legacy)
        if msg.current == CURRENT_CHANGE_ALT and mission_type == 0:
            reason = "altitude change items (current=3) are not supported by a rover"
            return self._refuse(peer, mission_type, mavlink.MAV_MISSION_UNSUPPORTED, reason)
        if mission_type not in MISSION_TYPES:
            return self._unknown_type(peer, mission_type)
        up = self._uploads[mission_type]
        if up.state is UploadState.IDLE:
            return self._repeat_final_ack(up, msg.seq, peer, mission_type, now_s)
        if up.state is UploadState.SAVING:  # the uploader's repeat of its last item: the ACK is coming
            return [] if peer == up.peer else self._refuse(peer, mission_type, mavlink.MAV_MISSION_DENIED,
                                                           _being_saved(up))
        if peer != up.peer:
            reason = f"item from {peer} denied: {up.peer} is uploading"
            return self._refuse(peer, mission_type, mavlink.MAV_MISSION_DENIED, reason)
        if msg.seq < up.next_seq:
            up.lossy = True
            if msg.seq == up.next_seq - 1 and up.srtt_s is not None and self.timing.adaptive_retry:
                # Both requests for that item were answered, so the retry was spurious: the round
                # trip is longer than the estimate, which Karn's rule alone would never correct.
                up.srtt_s *= SPURIOUS_RETRY_SRTT_GROWTH
            return []  # a duplicate; the request for the wanted item is on its way
        if msg.seq > up.next_seq:
            return self._retry_or_abandon(mission_type, up, now_s)
        if legacy:
            up.legacy = True
        item = item_from_message(msg)
        try:
            validate_upload_item(mission_type, item)
        except MissionError as exc:
            up.move(Trigger.FAIL)
            return self._fail(peer, mission_type, exc.result_code, f"item {item.seq}: {exc.problem}")
        up.received.append(item)
        if up.retries == 0:  # Karn's rule: only exchanges without a retry measure the round trip
            sample_s = now_s - up.last_request_s
            up.srtt_s = sample_s if up.srtt_s is None else 0.875 * up.srtt_s + 0.125 * sample_s
        up.retries = 0
        if up.next_seq < up.count:
            up.move(Trigger.ITEM)
            return [self._request(mission_type, up, now_s)]
        return self._complete(mission_type, up, now_s)

    def _complete(self, mission_type: int, up: _Upload, now_s: float) -> list[Output]:
        assert up.peer is not None
        peer, items = up.peer, tuple(up.received)
        try:
            saving = self.store.begin_replace(mission_type, items)
        except MissionError as exc:
            up.move(Trigger.FAIL)
            return self._fail(
                peer, mission_type, exc.result_code, str(exc).removeprefix("upload: "), now_s=now_s, count=len(items)
            )
        if not saving.done:  # written off the loop: the final ACK waits in SAVING (``_tick_upload``)
            up.move(Trigger.SAVE)
            up.saving, up.save_s = saving, now_s
            return []
        return self._saved(mission_type, up, saving.failed, now_s)

    def _saved(self, mission_type: int, up: _Upload, failed: WriteFailed | None, now_s: float) -> list[Output]:
        """The final MISSION_ACK of an upload whose write has a result: ACCEPTED (the store keeps
        the list) or MAV_MISSION_ERROR (the old list stays)."""
        assert up.peer is not None
        peer, items = up.peer, tuple(up.received)
        if failed is not None:
            up.move(Trigger.FAIL)
            return self._fail(
                peer, mission_type, mavlink.MAV_MISSION_ERROR, _not_saved(failed), now_s=now_s, count=len(items),
                failure=failed,
            )
        up.move(Trigger.COMPLETE)
        self._remember(up, peer, len(items), mavlink.MAV_MISSION_ACCEPTED, now_s)
        up.acks_left = self.timing.final_ack_repeats if up.lossy or self.radio_link else 0
        up.next_ack_s = now_s + self.timing.item_retry_s
        return [
            self._ack(peer, mavlink.MAV_MISSION_ACCEPTED, mission_type),
            MissionChanged(mission_type=mission_type, count=len(items)),
        ]

    def _fail(
        self,
        peer: Peer,
        mission_type: int,
        result: int,
        reason: str,
        *,
        now_s: float | None = None,
        count: int = 0,
        failure: WriteFailed | None = None,
    ) -> list[Output]:
        if now_s is not None:
            self._remember(self._uploads[mission_type], peer, count, result, now_s)
        return [
            self._ack(peer, result, mission_type),
            TransferFailed(
                mission_type=mission_type,
                result=result,
                reason=reason,
                severity=mavlink.MAV_SEVERITY_WARNING if failure is None else mavlink.MAV_SEVERITY_ERROR,
                write_failure=failure,
            ),
        ]

    @staticmethod
    def _remember(up: _Upload, peer: Peer, count: int, result: int, now_s: float) -> None:
        up.done_peer, up.done_count, up.done_result, up.done_s = peer, count, result, now_s

    def _repeat_final_ack(self, up: _Upload, seq: int, peer: Peer, mission_type: int, now_s: float) -> list[Output]:
        recent = now_s - up.done_s <= self.timing.final_ack_repeat_s
        if recent and peer == up.done_peer and up.done_count > 0 and seq == up.done_count - 1:
            return [self._ack(peer, up.done_result, mission_type)]
        return []

    def _retry_or_abandon(self, mission_type: int, up: _Upload, now_s: float) -> list[Output]:
        assert up.peer is not None
        if up.retries < self.timing.item_retries:
            up.retries += 1
            up.lossy = True
            up.move(Trigger.RETRY)
            return [self._request(mission_type, up, now_s)]
        peer, wanted, requests = up.peer, up.next_seq, up.retries + 1
        up.move(Trigger.GIVE_UP)
        reason = f"no item {wanted} from {peer} after {requests} requests; the old one is kept"
        return self._fail(peer, mission_type, mavlink.MAV_MISSION_OPERATION_CANCELLED, reason)

    def _tick_upload(self, mission_type: int, now_s: float) -> list[Output]:
        up = self._uploads[mission_type]
        if up.state is UploadState.IDLE and up.acks_left > 0 and now_s >= up.next_ack_s:
            assert up.done_peer is not None
            up.acks_left -= 1
            up.next_ack_s = now_s + self.timing.item_retry_s
            return [self._ack(up.done_peer, up.done_result, mission_type)]
        if up.state is UploadState.SAVING:
            assert up.saving is not None
            if up.saving.done:
                return self._saved(mission_type, up, up.saving.failed, now_s)
            if now_s - up.save_s < self.timing.save_timeout_s:
                return []
            self.store.abandon(mission_type)
            return self._saved(mission_type, up, WriteFailed(up.saving.name, WriteFailure.TIMED_OUT), now_s)
        if up.state is not UploadState.RECEIVING or now_s - up.last_request_s < self.retry_interval_s(mission_type):
            return []
        return self._retry_or_abandon(mission_type, up, now_s)

    def retry_interval_s(self, mission_type: int) -> float:
        """How long an upload of ``mission_type`` waits for the wanted item before asking again."""
        t = self.timing
        srtt_s = self._uploads[mission_type].srtt_s
        if not t.adaptive_retry or srtt_s is None:
            return t.item_retry_s
        return min(t.item_retry_s, max(t.min_item_retry_s, 1.5 * srtt_s + 0.02))

    def _guided(self, msg: mavlink.MAVLink_message, peer: Peer, legacy: bool) -> list[Output]:
        item = item_from_message(msg)
        try:
            if item.command != mi.MAV_CMD_NAV_WAYPOINT:
                raise MissionError(
                    "guided",
                    f"{command_label(item.command)} cannot be a go-to point (use NAV_WAYPOINT 16)",
                    result_code=mavlink.MAV_MISSION_UNSUPPORTED,
                )
            validate_item(item, "guided")
        except MissionError as exc:
            return self._refuse(peer, 0, exc.result_code, f"go-to point refused: {exc.problem}")
        return [GuidedItemReceived(item=item, peer=peer, legacy=legacy)]

    # -- acks and clear -------------------------------------------------------------------

    def _on_ack(self, msg: mavlink.MAVLink_message, peer: Peer, now_s: float) -> list[Output]:
        mission_type = msg.mission_type
        if mission_type not in MISSION_TYPES:
            return []
        up, down = self._uploads[mission_type], self._downloads[mission_type]
        downloading = down.state is not DownloadState.IDLE and down.peer == peer
        uploading = up.state is UploadState.RECEIVING and up.peer == peer
        if downloading and (msg.type == mavlink.MAV_MISSION_ACCEPTED or not uploading):
            down.move(Trigger.COMPLETE)
            return []
        if uploading:
            up.move(Trigger.CANCEL)
            reason = f"cancelled by {peer} (MISSION_ACK {msg.type}); the old one is kept"
            return [
                TransferFailed(
                    mission_type=mission_type, result=msg.type, reason=reason, severity=mavlink.MAV_SEVERITY_NOTICE
                )
            ]
        return []

    def _on_clear_all(self, msg: mavlink.MAVLink_message, peer: Peer, now_s: float) -> list[Output]:
        requested = msg.mission_type
        if requested == MAV_MISSION_TYPE_ALL:
            types: tuple[int, ...] = MISSION_TYPES
        elif requested in MISSION_TYPES:
            types = (requested,)
        else:
            return self._unknown_type(peer, requested)
        for mission_type in types:
            up = self._uploads[mission_type]
            if up.state is UploadState.SAVING:
                return self._refuse(peer, requested, mavlink.MAV_MISSION_DENIED, _being_saved(up))
            if up.state is UploadState.RECEIVING and up.peer != peer:
                reason = f"clear from {peer} denied: {up.peer} is uploading the {mission_type_name(mission_type)}"
                return self._refuse(peer, requested, mavlink.MAV_MISSION_DENIED, reason)
        for mission_type in types:
            up = self._uploads[mission_type]
            if up.state is UploadState.RECEIVING:
                up.move(Trigger.CANCEL)
        changes: list[Output] = []
        for mission_type in types:
            changed = self._clear(mission_type)
            if isinstance(changed, WriteFailed):
                failed = TransferFailed(
                    mission_type=mission_type,
                    result=mavlink.MAV_MISSION_ERROR,
                    reason=_not_saved(changed),
                    severity=mavlink.MAV_SEVERITY_ERROR,
                    write_failure=changed,
                )
                return [self._ack(peer, mavlink.MAV_MISSION_ERROR, requested), *changes, failed]
            changes.append(changed)
        return [self._ack(peer, mavlink.MAV_MISSION_ACCEPTED, requested), *changes]

    def _clear(self, mission_type: int) -> MissionChanged | WriteFailed:
        """Clear one type: the change, or why the disk refused it (then nothing changed)."""
        failed = self.store.clear(mission_type)
        if failed is not None:
            return failed
        return MissionChanged(mission_type=mission_type, count=self.store.count(mission_type))

    def _on_set_current(self, msg: mavlink.MAVLink_message, peer: Peer, now_s: float) -> list[Output]:
        return list(self.set_current(msg.seq).outputs)

    def _on_unsupported(self, msg: mavlink.MAVLink_message, peer: Peer, now_s: float) -> list[Output]:
        reason = f"{msg.get_type()} is not supported (upload or download the whole list)"
        return self._refuse(peer, msg.mission_type, mavlink.MAV_MISSION_UNSUPPORTED, reason)

    # -- download -------------------------------------------------------------------------

    def _on_request_list(self, msg: mavlink.MAVLink_message, peer: Peer, now_s: float) -> list[Output]:
        mission_type = msg.mission_type
        if mission_type not in MISSION_TYPES:
            return self._unknown_type(peer, mission_type)
        down = self._downloads[mission_type]
        down.move(Trigger.START)
        down.peer, down.snapshot, down.count_sends = peer, self.store.items(mission_type), 0
        count = self._send_count(mission_type, down, now_s)
        if not down.snapshot:
            down.move(Trigger.COMPLETE)
        return [count]

    def _send_count(self, mission_type: int, down: _Download, now_s: float) -> mavlink.MAVLink_message:
        assert down.peer is not None
        down.last_send_s = now_s
        down.count_sends += 1
        return mavlink.MAVLink_mission_count_message(
            down.peer.system, down.peer.component, len(down.snapshot), mission_type
        )

    def _on_request(self, msg: mavlink.MAVLink_message, peer: Peer, now_s: float) -> list[Output]:
        mission_type = msg.mission_type
        if mission_type not in MISSION_TYPES:
            return self._unknown_type(peer, mission_type)
        down = self._downloads[mission_type]
        in_download = down.state is not DownloadState.IDLE and down.peer == peer
        items = down.snapshot if in_download else self.store.items(mission_type)
        if msg.seq >= len(items):
            reason = f"item {msg.seq} requested by {peer} does not exist (count {len(items)})"
            return self._refuse(peer, mission_type, mavlink.MAV_MISSION_INVALID_SEQUENCE, reason)
        if in_download:
            down.move(Trigger.ITEM)
            down.last_send_s = now_s
        item = items[msg.seq]
        current = mission_type == 0 and item.seq == self.store.current_seq
        legacy = msg.get_type() == "MISSION_REQUEST"
        answer = item_to_message(item, peer=peer, mission_type=mission_type, current=current, legacy=legacy)
        if in_download:
            down.lossy = down.lossy or msg.seq in down.answered
            down.answered.add(msg.seq)
            if down.lossy:
                spacing_s = self.timing.copy_spacing_s
                down.copies += [(now_s + k * spacing_s, answer) for k in range(1, self.timing.download_copies)]
        return [answer]

    def _tick_download(self, mission_type: int, now_s: float) -> list[Output]:
        down = self._downloads[mission_type]
        if down.copies and down.copies[0][0] <= now_s:
            due = [m for t, m in down.copies if t <= now_s]
            down.copies = [(t, m) for t, m in down.copies if t > now_s]
            return due
        elapsed_s = now_s - down.last_send_s
        if down.state is DownloadState.COUNT_SENT and elapsed_s >= self.timing.count_retry_s:
            if down.count_sends > self.timing.count_retries:
                down.move(Trigger.GIVE_UP)
                return []
            down.move(Trigger.RETRY)
            return [self._send_count(mission_type, down, now_s)]
        if down.state is DownloadState.SENDING and elapsed_s >= self.timing.download_idle_s:
            down.move(Trigger.GO_QUIET)
        return []
