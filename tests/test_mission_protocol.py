"""Tests for the sans-IO mission protocol, driven by real pymavlink peers.

Every message crosses real MAVLink 2 bytes: the ground stations encode with pymavlink's
``MAVLink`` objects (system 255 / component 190 unless said otherwise), the vehicle side parses
those bytes, feeds the decoded message to ``MissionProtocol``, encodes its outputs with its own
``MAVLink`` (system 1 / component 1), and every ground station parses them and keeps what is
addressed to it, as on a shared radio link. So framing, field types (float32 params, degE7
coordinates) and CRC_EXTRA are the real ones. Time only moves when a test says so.

Covers: upload of the bundled MDRS course (whole buffers and byte by byte), download equal to
upload, legacy MISSION_ITEM, per-item result codes with the old mission kept, abandoned and
cancelled uploads, restarts, duplicate and out-of-order items, a lost final ACK, MAVProxy-style
downloads, clear, set current, fence and rally, two ground stations, addressing, persistence, a
failing save, guided items, a lossy link, and a real pymavlink ``mavutil`` GCS over UDP.
"""

from __future__ import annotations

import os
import random
import select
import socket
import threading
from collections.abc import Callable, Iterator
from dataclasses import replace
from pathlib import Path
from typing import Any

import pytest
from pymavlink.dialects.v20 import ardupilotmega as mavlink

import companion.data
from companion.io.storage import WriteFailure
from companion.mission import items as mi
from companion.mission import plan_files
from companion.mission.items import MissionItem
from companion.mission.plan_files import format_wpl, load_mission
from companion.mission.protocol import (
    DOWNLOAD_TRANSITIONS,
    UPLOAD_TRANSITIONS,
    CurrentChanged,
    DownloadState,
    GuidedItemReceived,
    MissionChanged,
    MissionEvent,
    MissionProtocol,
    MissionProtocolError,
    MissionTiming,
    Peer,
    RequestRefused,
    TransferFailed,
    Trigger,
    UploadState,
    events_of,
    messages_of,
    next_state,
)
from companion.mission.store import (
    MAV_CMD_NAV_FENCE_CIRCLE_EXCLUSION,
    MAV_CMD_NAV_FENCE_POLYGON_VERTEX_INCLUSION,
    MAV_CMD_NAV_FENCE_RETURN_POINT,
    MAV_CMD_NAV_RALLY_POINT,
    MissionStore,
)

MDRS = Path(companion.data.__file__).parent / "courses" / "mdrs_urc.plan"
VEHICLE = Peer(1, 1)
GCS = Peer(255, 190)
STEP_S = 1 / 16  # a binary fraction: tick times add up exactly

# --------------------------------------------------------------------------------------------
# Scaffolding: a shared link with real MAVLink bytes


class Bus:
    """The vehicle (a MissionProtocol) and any number of ground stations on one link.

    :param drop: optional predicate called once per frame, True drops it (a lossy radio).
    :param byte_by_byte: the vehicle parses one byte at a time (as from a serial port).
    """

    def __init__(
        self,
        protocol: MissionProtocol,
        *,
        drop: Callable[[], bool] | None = None,
        byte_by_byte: bool = False,
    ) -> None:
        self.protocol = protocol
        self.now_s = 0.0
        self.events: list[MissionEvent] = []
        self.gcss: list[Gcs] = []
        self.drop = drop or (lambda: False)
        self.byte_by_byte = byte_by_byte
        self._vehicle_tx = mavlink.MAVLink(None, srcSystem=VEHICLE.system, srcComponent=VEHICLE.component)
        self._vehicle_rx = mavlink.MAVLink(None)
        self.frames_to_gcs = 0

    def gcs(self, system: int = GCS.system, component: int = GCS.component) -> Gcs:
        end = Gcs(self, system, component)
        self.gcss.append(end)
        return end

    def to_vehicle(self, data: bytes) -> None:
        if self.drop():
            return
        if self.byte_by_byte:
            decoded = [m for b in data if (m := self._vehicle_rx.parse_char(bytes([b]))) is not None]
        else:
            decoded = self._vehicle_rx.parse_buffer(data) or []
        for msg in decoded:
            self.from_vehicle(self.protocol.receive(msg, self.now_s))

    def from_vehicle(self, outputs: list[Any]) -> None:
        self.events += events_of(outputs)
        for msg in messages_of(outputs):
            data = msg.pack(self._vehicle_tx)
            self._vehicle_tx.seq = (self._vehicle_tx.seq + 1) % 256
            self.frames_to_gcs += 1
            if self.drop():
                continue
            for end in self.gcss:
                end.hear(data)

    def tick(self, dt_s: float = STEP_S) -> None:
        self.now_s += dt_s
        self.from_vehicle(self.protocol.tick(self.now_s))

    def advance(self, duration_s: float) -> None:
        for _ in range(round(duration_s / STEP_S)):
            self.tick()

    def take_events(self) -> list[MissionEvent]:
        events, self.events = self.events, []
        return events


class Gcs:
    """A ground station: a pymavlink encoder and parser; keeps what is addressed to it."""

    def __init__(self, bus: Bus, system: int, component: int) -> None:
        self.bus = bus
        self.peer = Peer(system, component)
        self.mav = mavlink.MAVLink(None, srcSystem=system, srcComponent=component)
        self._rx = mavlink.MAVLink(None)
        self.inbox: list[mavlink.MAVLink_message] = []
        self.log: list[tuple[float, mavlink.MAVLink_message]] = []

    def hear(self, data: bytes) -> None:
        for msg in self._rx.parse_buffer(data) or []:
            assert msg.get_type() != "BAD_DATA", msg
            assert (msg.get_srcSystem(), msg.get_srcComponent()) == VEHICLE
            target = (
                getattr(msg, "target_system", self.peer.system),
                getattr(msg, "target_component", self.peer.component),
            )
            if target == self.peer:
                self.inbox.append(msg)
                self.log.append((self.bus.now_s, msg))

    def send(self, msg: mavlink.MAVLink_message) -> list[mavlink.MAVLink_message]:
        """Send one message; return what came back at once (addressed to us)."""
        data = msg.pack(self.mav)
        self.mav.seq = (self.mav.seq + 1) % 256
        self.bus.to_vehicle(data)
        return self.take()

    def take(self) -> list[mavlink.MAVLink_message]:
        inbox, self.inbox = self.inbox, []
        return inbox


def wire(msg: mavlink.MAVLink_message) -> mavlink.MAVLink_message:
    """``msg`` as a receiver decodes it (float32 params and all)."""
    (decoded,) = mavlink.MAVLink(None).parse_buffer(msg.pack(mavlink.MAVLink(None, srcSystem=255, srcComponent=190)))
    return decoded


ITEM_FIELDS = (
    "seq",
    "frame",
    "command",
    "autocontinue",
    "param1",
    "param2",
    "param3",
    "param4",
    "x",
    "y",
    "z",
    "mission_type",
)


def fields(msg: mavlink.MAVLink_message) -> tuple[Any, ...]:
    return tuple(getattr(msg, name) for name in ITEM_FIELDS)


def types(msgs: list[mavlink.MAVLink_message]) -> list[str]:
    return [m.get_type() for m in msgs]


# --------------------------------------------------------------------------------------------
# Scaffolding: what a ground station sends (written from the MAVLink spec, not protocol.py)


def item_int(item: MissionItem, mission_type: int = 0, target: Peer = VEHICLE, **changes: Any) -> Any:
    item = replace(item, **changes)
    scale = 1 if item.frame == mi.MAV_FRAME_MISSION else 10**7
    return mavlink.MAVLink_mission_item_int_message(
        target.system,
        target.component,
        item.seq,
        item.frame,
        item.command,
        int(item.seq == 0),
        int(item.autocontinue),
        item.param1,
        item.param2,
        item.param3,
        item.param4,
        round(item.lat_deg * scale),
        round(item.lon_deg * scale),
        item.alt_m,
        mission_type,
    )


def item_float(item: MissionItem, mission_type: int = 0, target: Peer = VEHICLE) -> Any:
    return mavlink.MAVLink_mission_item_message(
        target.system,
        target.component,
        item.seq,
        item.frame,
        item.command,
        0,
        int(item.autocontinue),
        item.param1,
        item.param2,
        item.param3,
        item.param4,
        item.lat_deg,
        item.lon_deg,
        item.alt_m,
        mission_type,
    )


def count_msg(n: int, mission_type: int = 0, target: Peer = VEHICLE) -> Any:
    return mavlink.MAVLink_mission_count_message(target.system, target.component, n, mission_type)


def ack_msg(result: int, mission_type: int = 0, target: Peer = VEHICLE) -> Any:
    return mavlink.MAVLink_mission_ack_message(target.system, target.component, result, mission_type)


def request_int(seq: int, mission_type: int = 0, target: Peer = VEHICLE) -> Any:
    return mavlink.MAVLink_mission_request_int_message(target.system, target.component, seq, mission_type)


def request_list(mission_type: int = 0, target: Peer = VEHICLE) -> Any:
    return mavlink.MAVLink_mission_request_list_message(target.system, target.component, mission_type)


def mdrs_items() -> tuple[MissionItem, ...]:
    mission = load_mission(MDRS)
    return (mission.home, *mission.items)


def mdrs_msgs() -> list[Any]:
    return [item_int(item) for item in mdrs_items()]


def upload(
    gcs: Gcs, msgs: list[Any], mission_type: int = 0, *, max_s: float = 60.0, resend_count_s: float | None = None
) -> Any:
    """Upload as QGC does: send MISSION_COUNT, answer every request, return the final MISSION_ACK.

    With ``resend_count_s``, MISSION_COUNT is repeated while no request has come (QGC's retry).
    """
    bus = gcs.bus
    inbox = gcs.send(count_msg(len(msgs), mission_type))
    requested = False
    last_count_s = bus.now_s
    while bus.now_s < max_s:
        replies: list[Any] = []
        for msg in inbox:
            if msg.get_type() in ("MISSION_REQUEST_INT", "MISSION_REQUEST") and msg.mission_type == mission_type:
                requested = True
                replies += gcs.send(msgs[msg.seq])
            elif msg.get_type() == "MISSION_ACK" and msg.mission_type == mission_type:
                return msg
        inbox = replies
        if not inbox:
            if resend_count_s is not None and not requested and bus.now_s - last_count_s >= resend_count_s:
                last_count_s = bus.now_s
                inbox += gcs.send(count_msg(len(msgs), mission_type))
            bus.tick()
            inbox += gcs.take()
    raise AssertionError("upload did not end")


def download(gcs: Gcs, mission_type: int = 0, *, legacy: bool = False, final_ack: bool = True) -> list[Any]:
    """Download as QGC does: MISSION_REQUEST_LIST, one request at a time, a final MISSION_ACK."""
    (count,) = gcs.send(request_list(mission_type))
    assert count.get_type() == "MISSION_COUNT"
    assert count.mission_type == mission_type
    got = []
    for seq in range(count.count):
        if legacy:
            request = mavlink.MAVLink_mission_request_message(1, 1, seq, mission_type)
        else:
            request = request_int(seq, mission_type)
        (item,) = gcs.send(request)
        assert item.get_type() == ("MISSION_ITEM" if legacy else "MISSION_ITEM_INT")
        got.append(item)
    if final_ack:
        assert gcs.send(ack_msg(mavlink.MAV_MISSION_ACCEPTED, mission_type)) == []
    return got


@pytest.fixture
def store() -> MissionStore:
    return MissionStore()


@pytest.fixture
def bus(store: MissionStore) -> Bus:
    return Bus(MissionProtocol(store, system_id=1, component_id=1))


@pytest.fixture
def gcs(bus: Bus) -> Gcs:
    return bus.gcs()


def stored_mdrs(bus: Bus, gcs: Gcs) -> tuple[MissionItem, ...]:
    """Upload the MDRS course and return what the store keeps."""
    ack = upload(gcs, mdrs_msgs())
    assert ack.type == mavlink.MAV_MISSION_ACCEPTED
    bus.take_events()
    return bus.protocol.store.items(0)


# --------------------------------------------------------------------------------------------
# Upload


@pytest.mark.parametrize("byte_by_byte", [False, True], ids=["buffers", "byte-by-byte"])
def test_upload_of_the_mdrs_course(store: MissionStore, byte_by_byte: bool) -> None:
    bus = Bus(MissionProtocol(store), byte_by_byte=byte_by_byte)
    gcs = bus.gcs()
    msgs = mdrs_msgs()
    requests: list[int] = []
    inbox = gcs.send(count_msg(len(msgs)))
    ack = None
    while ack is None:
        (reply,) = inbox
        if reply.get_type() == "MISSION_ACK":
            ack = reply
            break
        assert reply.get_type() == "MISSION_REQUEST_INT"
        assert (reply.target_system, reply.target_component, reply.mission_type) == (255, 190, 0)
        requests.append(reply.seq)
        inbox = gcs.send(msgs[reply.seq])
    assert requests == [0, 1, 2, 3, 4, 5]  # one at a time, in order
    assert (ack.type, ack.mission_type, ack.target_system, ack.target_component) == (0, 0, 255, 190)
    assert bus.take_events() == [MissionChanged(mission_type=0, count=6)]
    expected = mdrs_items()
    got = store.items(0)
    assert [(i.seq, i.command, i.frame, i.autocontinue) for i in got] == [
        (i.seq, i.command, i.frame, i.autocontinue) for i in expected
    ]
    for mine, theirs in zip(got, expected, strict=True):
        assert mine.lat_deg == pytest.approx(theirs.lat_deg, abs=0.6e-7)  # degE7 on the wire
        assert mine.lon_deg == pytest.approx(theirs.lon_deg, abs=0.6e-7)
    assert got[0].frame == mi.MAV_FRAME_GLOBAL  # home at seq 0, stored as home
    mission = store.mission()
    assert mission is not None and len(mission.items) == 5
    assert bus.protocol.upload_state(0) is UploadState.IDLE
    assert not bus.protocol.busy


def test_download_equals_upload(bus: Bus, gcs: Gcs) -> None:
    msgs = mdrs_msgs()
    assert upload(gcs, msgs).type == mavlink.MAV_MISSION_ACCEPTED
    got = download(gcs)
    assert [fields(m) for m in got] == [fields(wire(m)) for m in msgs]
    assert [m.current for m in got] == [0, 1, 0, 0, 0, 0]  # item 1 is current
    assert bus.protocol.download_state(0) is DownloadState.IDLE  # the final ACK ended it


def test_legacy_mission_item_upload_switches_to_mission_request(bus: Bus, gcs: Gcs, store: MissionStore) -> None:
    items = mdrs_items()
    inbox = gcs.send(count_msg(len(items)))
    kinds = []
    while True:
        (reply,) = inbox
        if reply.get_type() == "MISSION_ACK":
            break
        kinds.append(reply.get_type())
        inbox = gcs.send(item_float(items[reply.seq]))
    assert reply.type == mavlink.MAV_MISSION_ACCEPTED
    assert kinds == ["MISSION_REQUEST_INT"] + ["MISSION_REQUEST"] * 5
    for mine, theirs in zip(store.items(0), items, strict=True):
        assert mine.lat_deg == pytest.approx(theirs.lat_deg, abs=5e-6)  # float32 degrees
        assert mine.lon_deg == pytest.approx(theirs.lon_deg, abs=1e-5)
    legacy = download(gcs, legacy=True)
    assert [m.get_type() for m in legacy] == ["MISSION_ITEM"] * 6
    assert [(m.x, m.y) for m in legacy] == [(wire(item_float(i)).x, wire(item_float(i)).y) for i in items]


def test_item_int_and_legacy_item_may_be_mixed(bus: Bus, gcs: Gcs, store: MissionStore) -> None:
    items = mdrs_items()
    msgs = [item_float(i) if i.seq % 2 else item_int(i) for i in items]
    assert upload(gcs, msgs).type == mavlink.MAV_MISSION_ACCEPTED
    assert len(store.items(0)) == 6


BAD_ITEMS = [
    pytest.param(3, {"lat_deg": 95.0}, mavlink.MAV_MISSION_INVALID_PARAM5_X, "latitude 95.0", id="lat-95"),
    pytest.param(2, {"command": 22}, mavlink.MAV_MISSION_UNSUPPORTED, "command 22 is not supported", id="takeoff"),
    pytest.param(4, {"frame": 1}, mavlink.MAV_MISSION_UNSUPPORTED_FRAME, "frame 1 is not supported", id="local-frame"),
    pytest.param(1, {"param1": -2.0}, mavlink.MAV_MISSION_INVALID_PARAM1, "hold time", id="negative-hold"),
    pytest.param(5, {"param2": -1.0}, mavlink.MAV_MISSION_INVALID_PARAM2, "acceptance radius", id="negative-radius"),
    pytest.param(2, {"alt_m": float("inf")}, mavlink.MAV_MISSION_INVALID_PARAM7, "altitude inf", id="alt-inf"),
    pytest.param(
        0,
        {"command": mi.MAV_CMD_NAV_RETURN_TO_LAUNCH},
        mavlink.MAV_MISSION_UNSUPPORTED,
        "seq 0 is home and must be a NAV_WAYPOINT",
        id="home-not-waypoint",
    ),
]


@pytest.mark.parametrize(("bad_seq", "change", "code", "phrase"), BAD_ITEMS)
def test_bad_item_gets_its_result_code_and_keeps_the_old_mission(
    bus: Bus, gcs: Gcs, bad_seq: int, change: dict[str, Any], code: int, phrase: str
) -> None:
    old = stored_mdrs(bus, gcs)
    items = list(mdrs_items())
    items[bad_seq] = replace(items[bad_seq], **change)
    msgs = [item_int(i) for i in items]
    sent: list[int] = []
    inbox = gcs.send(count_msg(len(msgs)))
    while True:
        (reply,) = inbox
        if reply.get_type() == "MISSION_ACK":
            break
        sent.append(reply.seq)
        inbox = gcs.send(msgs[reply.seq])
    assert sent[-1] == bad_seq  # the ACK came right after the bad item: nothing more asked for
    assert reply.type == code
    (failed,) = bus.take_events()
    assert isinstance(failed, TransferFailed)
    assert failed.result == code
    assert phrase in failed.reason
    assert failed.text.startswith(f"Mission upload failed: item {bad_seq}: ")
    assert bus.protocol.store.items(0) == old
    assert bus.protocol.upload_state(0) is UploadState.IDLE
    assert [fields(m) for m in download(gcs)] == [fields(wire(m)) for m in mdrs_msgs()]


def test_too_many_items_is_no_space(bus: Bus, gcs: Gcs) -> None:
    old = stored_mdrs(bus, gcs)
    (ack,) = gcs.send(count_msg(1001))
    assert (ack.get_type(), ack.type) == ("MISSION_ACK", mavlink.MAV_MISSION_NO_SPACE)
    (failed,) = bus.take_events()
    assert isinstance(failed, TransferFailed) and "1001 items do not fit (at most 1000)" in failed.reason
    assert bus.protocol.store.items(0) == old
    bus.advance(5.0)
    assert gcs.take() == []


def test_the_700_waypoint_benchmark_mission_fits(bus: Bus, gcs: Gcs, store: MissionStore) -> None:
    home = mdrs_items()[0]
    items = [home] + [
        MissionItem(
            seq=i, command=16, lat_deg=38.4 + i * 1e-5, lon_deg=-110.79, frame=mi.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT
        )
        for i in range(1, 701)
    ]
    assert upload(gcs, [item_int(i) for i in items]).type == mavlink.MAV_MISSION_ACCEPTED
    assert store.item_count == 700


def test_count_zero_clears_but_keeps_home(bus: Bus, gcs: Gcs, store: MissionStore) -> None:
    old = stored_mdrs(bus, gcs)
    (ack,) = gcs.send(count_msg(0))
    assert (ack.get_type(), ack.type) == ("MISSION_ACK", mavlink.MAV_MISSION_ACCEPTED)
    assert bus.take_events() == [MissionChanged(mission_type=0, count=1)]
    assert store.items(0) == old[:1]
    assert store.current_seq == 0


def test_abandoned_upload_is_retried_then_cancelled_and_the_old_mission_kept(bus: Bus, gcs: Gcs) -> None:
    old = stored_mdrs(bus, gcs)
    gcs.log.clear()
    (first,) = gcs.send(count_msg(6))
    assert (first.get_type(), first.seq) == ("MISSION_REQUEST_INT", 0)
    bus.advance(10.0)  # the GCS is gone: no item ever comes
    timeline = [(round(t, 2), m.get_type(), getattr(m, "seq", None), getattr(m, "type", None)) for t, m in gcs.log]
    assert timeline == [
        (0.0, "MISSION_REQUEST_INT", 0, None),
        (0.5, "MISSION_REQUEST_INT", 0, None),
        (1.0, "MISSION_REQUEST_INT", 0, None),
        (1.5, "MISSION_REQUEST_INT", 0, None),
        (2.0, "MISSION_REQUEST_INT", 0, None),
        (2.5, "MISSION_REQUEST_INT", 0, None),
        (3.0, "MISSION_ACK", None, mavlink.MAV_MISSION_OPERATION_CANCELLED),
    ]
    (failed,) = bus.take_events()
    assert isinstance(failed, TransferFailed)
    assert failed.result == mavlink.MAV_MISSION_OPERATION_CANCELLED
    assert "no item 0 from 255/190 after 6 requests; the old one is kept" in failed.text
    assert bus.protocol.store.items(0) == old
    assert bus.protocol.upload_state(0) is UploadState.IDLE
    assert bus.protocol.timing.upload_abandon_s == 3.0


def test_upload_abandoned_half_way_keeps_the_old_mission(bus: Bus, gcs: Gcs) -> None:
    old = stored_mdrs(bus, gcs)
    msgs = mdrs_msgs()
    gcs.send(count_msg(6))
    gcs.send(msgs[0])
    (reply,) = gcs.send(msgs[1])
    assert reply.seq == 2
    bus.advance(2.9)
    assert [m.seq for m in gcs.take()] == [2, 2, 2, 2, 2]
    bus.advance(0.2)
    (ack,) = gcs.take()
    assert ack.type == mavlink.MAV_MISSION_OPERATION_CANCELLED
    assert isinstance(bus.take_events()[0], TransferFailed)
    assert bus.protocol.store.items(0) == old


def test_progress_resets_the_retry_count(bus: Bus, gcs: Gcs) -> None:
    """A slow but steady GCS (each item after 4 repeats) is never abandoned."""
    msgs = mdrs_msgs()
    inbox = gcs.send(count_msg(len(msgs)))
    while True:
        bus.advance(2.0)  # four repeats of the request
        repeats = gcs.take()
        assert len(repeats) == 4 and {m.seq for m in repeats} == {inbox[0].seq}
        inbox = gcs.send(msgs[inbox[0].seq])
        if inbox[0].get_type() == "MISSION_ACK":
            break
    assert inbox[0].type == mavlink.MAV_MISSION_ACCEPTED


def test_gcs_ack_mid_transfer_aborts_and_keeps_the_old_mission(bus: Bus, gcs: Gcs) -> None:
    old = stored_mdrs(bus, gcs)
    msgs = mdrs_msgs()
    gcs.send(count_msg(6))
    gcs.send(msgs[0])
    gcs.send(msgs[1])
    assert gcs.send(ack_msg(mavlink.MAV_MISSION_OPERATION_CANCELLED)) == []
    (cancelled,) = bus.take_events()
    assert isinstance(cancelled, TransferFailed)
    assert cancelled.severity == mavlink.MAV_SEVERITY_NOTICE
    assert "cancelled by 255/190" in cancelled.reason
    assert bus.protocol.upload_state(0) is UploadState.IDLE
    assert gcs.send(msgs[2]) == []  # a late item of the cancelled upload is ignored
    bus.advance(5.0)
    assert gcs.take() == []  # no more requests
    assert bus.protocol.store.items(0) == old
    assert bus.take_events() == []


def test_new_count_mid_transfer_restarts(bus: Bus, gcs: Gcs, store: MissionStore) -> None:
    msgs = mdrs_msgs()
    gcs.send(count_msg(6))
    gcs.send(msgs[0])
    gcs.send(msgs[1])
    gcs.send(msgs[2])
    assert upload(gcs, msgs[:3]).type == mavlink.MAV_MISSION_ACCEPTED
    assert bus.take_events() == [MissionChanged(mission_type=0, count=3)]
    assert len(store.items(0)) == 3


def test_qgc_repeats_count_when_the_first_request_is_lost(store: MissionStore) -> None:
    frames = iter([False, True] + [False] * 100)  # drop the vehicle's first MISSION_REQUEST_INT
    slow = MissionTiming(item_retry_s=2.0)  # so that QGC's 1.5 s MISSION_COUNT retry comes first
    bus = Bus(MissionProtocol(store, timing=slow), drop=lambda: next(frames))
    gcs = bus.gcs()
    ack = upload(gcs, mdrs_msgs(), resend_count_s=1.5)
    assert ack.type == mavlink.MAV_MISSION_ACCEPTED
    assert bus.now_s < slow.item_retry_s  # restarted by the repeated MISSION_COUNT, not by our retry
    assert store.count(0) == 6


def test_duplicate_and_out_of_order_items(bus: Bus, gcs: Gcs, store: MissionStore) -> None:
    msgs = mdrs_msgs()
    (req,) = gcs.send(count_msg(6))
    assert req.seq == 0
    (req,) = gcs.send(msgs[0])
    assert req.seq == 1
    assert gcs.send(msgs[0]) == []  # duplicate: ignored, the request for 1 is on its way
    (req,) = gcs.send(msgs[3])  # ahead: ignored, 1 asked for again at once
    assert (req.get_type(), req.seq) == ("MISSION_REQUEST_INT", 1)
    (req,) = gcs.send(msgs[1])
    assert req.seq == 2
    for seq in (2, 3, 4):
        (req,) = gcs.send(msgs[seq])
        assert req.seq == seq + 1
        assert gcs.send(msgs[seq]) == []
    (ack,) = gcs.send(msgs[5])
    assert ack.type == mavlink.MAV_MISSION_ACCEPTED
    assert [fields(m) for m in download(gcs)] == [fields(wire(m)) for m in msgs]


def test_lost_final_ack_is_repeated_for_a_repeated_last_item(bus: Bus, gcs: Gcs) -> None:
    msgs = mdrs_msgs()
    assert upload(gcs, msgs).type == mavlink.MAV_MISSION_ACCEPTED
    bus.advance(1.0)
    (again,) = gcs.send(msgs[5])
    assert (again.get_type(), again.type) == ("MISSION_ACK", mavlink.MAV_MISSION_ACCEPTED)
    assert gcs.send(msgs[4]) == []  # only the last item means "I did not hear your ACK"
    bus.advance(5.0)
    assert gcs.send(msgs[5]) == []
    assert bus.take_events() == [MissionChanged(mission_type=0, count=6)]  # stored once


def test_item_without_an_upload_is_ignored(bus: Bus, gcs: Gcs) -> None:
    assert gcs.send(mdrs_msgs()[2]) == []
    assert bus.take_events() == []


def test_lossy_link_still_transfers_exactly(store: MissionStore) -> None:
    rng = random.Random(7)
    dropped = []

    def drop() -> bool:
        dropped.append(rng.random() < 0.2)  # 20 % of frames lost, each direction
        return dropped[-1]

    bus = Bus(MissionProtocol(store), drop=drop)
    gcs = bus.gcs()
    items = [mdrs_items()[0]] + [
        MissionItem(seq=i, command=16, lat_deg=38.4 + i * 1e-5, lon_deg=-110.79 - i * 1e-5) for i in range(1, 31)
    ]
    msgs = [item_int(i) for i in items]
    ack = upload(gcs, msgs, resend_count_s=1.5)
    assert ack.type == mavlink.MAV_MISSION_ACCEPTED
    assert sum(dropped) > 10  # the retries did real work
    assert store.count(0) == 31
    assert [(i.seq, round(i.lat_deg * 1e7), round(i.lon_deg * 1e7)) for i in store.items(0)] == [
        (m.seq, m.x, m.y) for m in msgs
    ]


# --------------------------------------------------------------------------------------------
# Download


def test_mavproxy_style_download_several_requests_and_no_final_ack(bus: Bus, gcs: Gcs) -> None:
    msgs = mdrs_msgs()
    stored_mdrs(bus, gcs)
    (count,) = gcs.send(request_list())
    assert count.count == 6
    got: dict[int, Any] = {}
    for batch in ([0, 1, 2, 3, 4], [5]):  # up to 5 requests in flight, answered in one go
        replies = [reply for seq in batch for reply in gcs.send(request_int(seq))]
        got.update((m.seq, m) for m in replies)
        bus.tick()
    assert [fields(got[s]) for s in range(6)] == [fields(wire(m)) for m in msgs]
    assert bus.protocol.download_state(0) is DownloadState.SENDING
    gcs.log.clear()
    bus.advance(6.0)  # no final ACK: the download just ends
    assert gcs.log == []
    assert bus.protocol.download_state(0) is DownloadState.IDLE
    assert bus.take_events() == []
    assert [fields(m) for m in download(gcs)] == [fields(wire(m)) for m in msgs]  # and works again


def test_requests_in_any_order_and_repeated(bus: Bus, gcs: Gcs) -> None:
    msgs = mdrs_msgs()
    stored_mdrs(bus, gcs)
    gcs.send(request_list())
    order = [5, 0, 3, 3, 1, 4, 2, 0]
    got = [gcs.send(request_int(seq))[0] for seq in order]
    assert [fields(m) for m in got] == [fields(wire(msgs[s])) for s in order]


def test_count_is_resent_when_no_request_comes(bus: Bus, gcs: Gcs) -> None:
    stored_mdrs(bus, gcs)
    gcs.log.clear()
    gcs.send(request_list())
    bus.advance(10.0)
    assert [(round(t, 2), m.get_type(), m.count) for t, m in gcs.log] == [
        (0.0, "MISSION_COUNT", 6),
        (1.5, "MISSION_COUNT", 6),
        (3.0, "MISSION_COUNT", 6),
        (4.5, "MISSION_COUNT", 6),
    ]
    assert bus.protocol.download_state(0) is DownloadState.IDLE


def test_request_beyond_the_list_is_invalid_sequence(bus: Bus, gcs: Gcs) -> None:
    stored_mdrs(bus, gcs)
    gcs.send(request_list())
    (ack,) = gcs.send(request_int(6))
    assert (ack.get_type(), ack.type) == ("MISSION_ACK", mavlink.MAV_MISSION_INVALID_SEQUENCE)
    (refused,) = bus.take_events()
    assert isinstance(refused, RequestRefused) and "item 6 requested by 255/190 does not exist" in refused.text


def test_empty_store_downloads_count_zero(bus: Bus, gcs: Gcs) -> None:
    assert download(gcs) == []
    assert download(gcs, 1) == []
    assert bus.protocol.download_state(0) is DownloadState.IDLE


def test_empty_list_count_is_not_repeated_to_a_gcs_that_sends_no_ack(bus: Bus, gcs: Gcs) -> None:
    """MAVProxy's `wp list` / `fence list` of an empty list: one MISSION_COUNT 0, and no ACK after it."""
    for mission_type in (0, 1, 2):
        gcs.log.clear()
        (count,) = gcs.send(request_list(mission_type))
        assert (count.count, count.mission_type) == (0, mission_type)
        assert bus.protocol.download_state(mission_type) is DownloadState.IDLE
        bus.advance(10.0)
        assert gcs.log == [(bus.now_s - 10.0, count)]


def test_request_without_a_list_is_answered_from_the_store(bus: Bus, gcs: Gcs) -> None:
    stored_mdrs(bus, gcs)
    (item,) = gcs.send(request_int(2))
    assert fields(item) == fields(wire(mdrs_msgs()[2]))
    assert bus.protocol.download_state(0) is DownloadState.IDLE


def test_download_during_an_upload_shows_the_old_mission(bus: Bus, gcs: Gcs) -> None:
    stored_mdrs(bus, gcs)
    other = bus.gcs(system=254)
    short = mdrs_msgs()[:3]
    other.send(count_msg(3))
    other.send(short[0])
    got = download(gcs)
    assert len(got) == 6
    other.send(short[1])
    (ack,) = other.send(short[2])
    assert ack.type == mavlink.MAV_MISSION_ACCEPTED
    assert len(download(gcs)) == 3


def test_download_snapshot_is_consistent_while_the_mission_changes(bus: Bus, gcs: Gcs) -> None:
    stored_mdrs(bus, gcs)
    (count,) = gcs.send(request_list())
    first = gcs.send(request_int(0))[0]
    other = bus.gcs(system=254)
    assert upload(other, mdrs_msgs()[:2]).type == mavlink.MAV_MISSION_ACCEPTED
    rest = [gcs.send(request_int(seq))[0] for seq in range(1, count.count)]
    assert [fields(m) for m in [first, *rest]] == [fields(wire(m)) for m in mdrs_msgs()]


# --------------------------------------------------------------------------------------------
# Clear, set current, reached


def test_clear_all_keeps_home_and_clear_all_types(bus: Bus, gcs: Gcs, store: MissionStore) -> None:
    stored_mdrs(bus, gcs)
    assert upload(gcs, fence_msgs(), 1).type == mavlink.MAV_MISSION_ACCEPTED
    assert upload(gcs, rally_msgs(), 2).type == mavlink.MAV_MISSION_ACCEPTED
    bus.take_events()
    (ack,) = gcs.send(mavlink.MAVLink_mission_clear_all_message(1, 1, 0))
    assert (ack.get_type(), ack.type, ack.mission_type) == ("MISSION_ACK", mavlink.MAV_MISSION_ACCEPTED, 0)
    assert bus.take_events() == [MissionChanged(mission_type=0, count=1)]
    assert store.count(0) == 1 and store.count(1) == 5
    (ack,) = gcs.send(mavlink.MAVLink_mission_clear_all_message(1, 1, mavlink.MAV_MISSION_TYPE_ALL))
    assert (ack.type, ack.mission_type) == (mavlink.MAV_MISSION_ACCEPTED, 255)
    assert bus.take_events() == [
        MissionChanged(mission_type=0, count=1),
        MissionChanged(mission_type=1, count=0),
        MissionChanged(mission_type=2, count=0),
    ]
    assert [store.count(t) for t in (0, 1, 2)] == [1, 0, 0]
    assert len(download(gcs)) == 1


def test_clear_all_from_the_uploader_cancels_its_upload(bus: Bus, gcs: Gcs, store: MissionStore) -> None:
    stored_mdrs(bus, gcs)
    gcs.send(count_msg(6))
    (ack,) = gcs.send(mavlink.MAVLink_mission_clear_all_message(1, 1, 0))
    assert ack.type == mavlink.MAV_MISSION_ACCEPTED
    assert bus.protocol.upload_state(0) is UploadState.IDLE
    assert store.count(0) == 1


def test_set_current_by_message(bus: Bus, gcs: Gcs, store: MissionStore) -> None:
    stored_mdrs(bus, gcs)
    (current,) = gcs.send(mavlink.MAVLink_mission_set_current_message(1, 1, 3))
    assert (current.get_type(), current.seq, current.total) == ("MISSION_CURRENT", 3, 5)
    assert bus.take_events() == [CurrentChanged(seq=3)]
    assert store.current_seq == 3
    (current,) = gcs.send(mavlink.MAVLink_mission_set_current_message(1, 1, 9))
    assert current.seq == 3  # unchanged
    (refused,) = bus.take_events()
    assert isinstance(refused, RequestRefused)
    assert refused.text == "Mission: cannot set current item: seq 9 is not a mission item (items are 1..5; 0 is home)"
    assert [m.current for m in download(gcs)] == [0, 0, 0, 1, 0, 0]


def test_set_current_for_the_command_handler(bus: Bus, gcs: Gcs, store: MissionStore) -> None:
    protocol = bus.protocol
    empty = protocol.set_current(1)
    assert empty.result == mavlink.MAV_RESULT_DENIED and not empty.accepted
    stored_mdrs(bus, gcs)
    done = protocol.set_current(4)
    assert done.accepted and done.result == mavlink.MAV_RESULT_ACCEPTED
    message, event = done.outputs
    assert isinstance(message, mavlink.MAVLink_mission_current_message) and message.seq == 4
    assert event == CurrentChanged(seq=4)
    home = protocol.set_current(0)
    assert home.result == mavlink.MAV_RESULT_DENIED
    assert isinstance(home.outputs[1], RequestRefused)
    keep = protocol.set_current(-1)
    assert keep.accepted and len(keep.outputs) == 1 and store.current_seq == 4


def test_mission_current_and_item_reached_messages(bus: Bus, gcs: Gcs) -> None:
    protocol = bus.protocol
    none = wire(protocol.mission_current_msg())
    assert (none.seq, none.total, none.mission_state) == (0, 65535, mavlink.MISSION_STATE_NO_MISSION)
    stored_mdrs(bus, gcs)
    current = wire(protocol.mission_current_msg(mission_state=mavlink.MISSION_STATE_ACTIVE, mission_mode=1))
    assert (current.seq, current.total, current.mission_state, current.mission_mode) == (1, 5, 3, 1)
    assert wire(protocol.mission_current_msg()).mission_state == mavlink.MISSION_STATE_UNKNOWN
    reached = wire(MissionProtocol.item_reached_msg(5))
    assert (reached.get_type(), reached.seq) == ("MISSION_ITEM_REACHED", 5)


# --------------------------------------------------------------------------------------------
# Fence and rally


def fence_items() -> list[MissionItem]:
    square = [(38.4060, -110.7925), (38.4060, -110.7895), (38.4080, -110.7895), (38.4080, -110.7925)]
    items = [
        MissionItem(
            seq=i,
            command=MAV_CMD_NAV_FENCE_POLYGON_VERTEX_INCLUSION,
            frame=mi.MAV_FRAME_GLOBAL,
            param1=4,
            lat_deg=lat,
            lon_deg=lon,
        )
        for i, (lat, lon) in enumerate(square)
    ]
    items.append(
        MissionItem(
            seq=4,
            command=MAV_CMD_NAV_FENCE_CIRCLE_EXCLUSION,
            frame=mi.MAV_FRAME_GLOBAL,
            param1=3.5,
            lat_deg=38.407,
            lon_deg=-110.791,
        )
    )
    return items


def fence_msgs() -> list[Any]:
    return [item_int(i, 1) for i in fence_items()]


def rally_msgs() -> list[Any]:
    points = [(38.40650, -110.79190, 2.0), (38.40750, -110.79010, 3.0)]
    return [
        item_int(
            MissionItem(
                seq=i,
                command=MAV_CMD_NAV_RALLY_POINT,
                frame=mi.MAV_FRAME_GLOBAL_RELATIVE_ALT,
                lat_deg=la,
                lon_deg=lo,
                alt_m=a,
            ),
            2,
        )
        for i, (la, lo, a) in enumerate(points)
    ]


def test_fence_and_rally_round_trip(bus: Bus, gcs: Gcs, store: MissionStore) -> None:
    mission = stored_mdrs(bus, gcs)
    fence = fence_msgs()
    ack = upload(gcs, fence, 1)
    assert (ack.type, ack.mission_type) == (mavlink.MAV_MISSION_ACCEPTED, 1)
    ack = upload(gcs, rally_msgs(), 2)
    assert (ack.type, ack.mission_type) == (mavlink.MAV_MISSION_ACCEPTED, 2)
    assert bus.take_events() == [MissionChanged(mission_type=1, count=5), MissionChanged(mission_type=2, count=2)]
    assert [fields(m) for m in download(gcs, 1)] == [fields(wire(m)) for m in fence]
    assert [fields(m) for m in download(gcs, 2)] == [fields(wire(m)) for m in rally_msgs()]
    assert all(m.current == 0 for m in download(gcs, 2))
    assert store.items(0) == mission  # the mission is untouched


def test_fence_with_a_return_point_and_an_incomplete_polygon(bus: Bus, gcs: Gcs, store: MissionStore) -> None:
    ret = MissionItem(
        seq=3, command=MAV_CMD_NAV_FENCE_RETURN_POINT, frame=mi.MAV_FRAME_GLOBAL, lat_deg=38.4, lon_deg=-110.8
    )
    short = [item_int(i, 1) for i in fence_items()[:3]] + [item_int(ret, 1)]
    ack = upload(gcs, short, 1)
    assert ack.type == mavlink.MAV_MISSION_INVALID_PARAM1  # judged on the whole fence, at the end
    (failed,) = bus.take_events()
    assert isinstance(failed, TransferFailed) and failed.text.startswith("Fence upload failed:")
    assert "polygon starting at seq 0 has 4 vertices" in failed.reason
    assert store.items(1) == ()


def test_fence_item_in_a_mission_upload_is_unsupported(bus: Bus, gcs: Gcs) -> None:
    msgs = mdrs_msgs()
    msgs[2] = item_int(fence_items()[0], 0, seq=2)
    assert upload(gcs, msgs).type == mavlink.MAV_MISSION_UNSUPPORTED


def test_uploads_of_different_types_run_side_by_side(bus: Bus, gcs: Gcs, store: MissionStore) -> None:
    mission, fence = mdrs_msgs(), fence_msgs()
    (req_m,) = gcs.send(count_msg(len(mission), 0))
    (req_f,) = gcs.send(count_msg(len(fence), 1))
    done = set()
    while len(done) < 2:
        if 0 not in done:
            (req_m,) = gcs.send(mission[req_m.seq])
            if req_m.get_type() == "MISSION_ACK":
                done.add(0)
        if 1 not in done:
            (req_f,) = gcs.send(fence[req_f.seq])
            if req_f.get_type() == "MISSION_ACK":
                done.add(1)
    assert (store.count(0), store.count(1)) == (6, 5)


# --------------------------------------------------------------------------------------------
# Several ground stations, addressing


def test_second_gcs_is_denied_while_one_uploads(bus: Bus, gcs: Gcs, store: MissionStore) -> None:
    old = stored_mdrs(bus, gcs)
    other = bus.gcs(system=254, component=190)
    msgs = mdrs_msgs()
    (req,) = gcs.send(count_msg(6))
    (denied,) = other.send(count_msg(2))
    assert (denied.get_type(), denied.type) == ("MISSION_ACK", mavlink.MAV_MISSION_DENIED)
    assert (denied.target_system, denied.target_component) == (254, 190)
    (refused,) = bus.take_events()
    assert isinstance(refused, RequestRefused) and "upload from 254/190 denied: 255/190 is uploading" in refused.text
    (denied,) = other.send(msgs[0])
    assert denied.type == mavlink.MAV_MISSION_DENIED
    (denied,) = other.send(mavlink.MAVLink_mission_clear_all_message(1, 1, 0))
    assert denied.type == mavlink.MAV_MISSION_DENIED
    assert other.send(ack_msg(mavlink.MAV_MISSION_OPERATION_CANCELLED)) == []  # cannot cancel another's upload
    assert gcs.take() == []  # nothing of that reached the first GCS
    assert bus.protocol.uploading_peer(0) == GCS
    while req.get_type() != "MISSION_ACK":
        (req,) = gcs.send(msgs[req.seq])
    assert req.type == mavlink.MAV_MISSION_ACCEPTED
    assert store.count(0) == len(old)
    assert upload(other, msgs[:2]).type == mavlink.MAV_MISSION_ACCEPTED  # its turn now


def test_messages_for_other_systems_are_ignored(bus: Bus, gcs: Gcs) -> None:
    assert gcs.send(count_msg(3, target=Peer(2, 1))) == []
    assert gcs.send(count_msg(3, target=Peer(1, 50))) == []
    assert gcs.send(request_list(target=Peer(7, 0))) == []
    assert bus.protocol.upload_state(0) is UploadState.IDLE
    (count,) = gcs.send(request_list(target=Peer(0, 0)))  # broadcast
    assert count.get_type() == "MISSION_COUNT"
    (req,) = gcs.send(count_msg(1, target=Peer(1, 0)))
    assert req.get_type() == "MISSION_REQUEST_INT"


def test_our_own_messages_are_ignored(store: MissionStore) -> None:
    protocol = MissionProtocol(store)
    encoder = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
    (echo,) = mavlink.MAVLink(None).parse_buffer(count_msg(3, target=Peer(0, 0)).pack(encoder))
    assert protocol.receive(echo, 0.0) == []


def test_other_messages_are_not_ours(bus: Bus, gcs: Gcs) -> None:
    assert gcs.send(mavlink.MAVLink_heartbeat_message(6, 8, 0, 0, 4, 3)) == []
    assert gcs.send(mavlink.MAVLink_param_request_list_message(1, 1)) == []


@pytest.mark.parametrize(
    "msg",
    [
        count_msg(3, mission_type=3),
        request_list(mission_type=9),
        request_int(0, mission_type=4),
        mavlink.MAVLink_mission_clear_all_message(1, 1, 7),
        mavlink.MAVLink_mission_write_partial_list_message(1, 1, 0, 2, 0),
        mavlink.MAVLink_mission_request_partial_list_message(1, 1, 0, 2, 0),
    ],
    ids=lambda m: m.get_type(),
)
def test_unsupported_types_and_requests_are_refused(bus: Bus, gcs: Gcs, msg: Any) -> None:
    (ack,) = gcs.send(msg)
    assert (ack.get_type(), ack.type) == ("MISSION_ACK", mavlink.MAV_MISSION_UNSUPPORTED)
    (refused,) = bus.take_events()
    assert isinstance(refused, RequestRefused) and "not supported" in refused.text


# --------------------------------------------------------------------------------------------
# Guided items


def test_guided_goto_item_becomes_an_event(bus: Bus, gcs: Gcs, store: MissionStore) -> None:
    old = stored_mdrs(bus, gcs)
    point = MissionItem(seq=0, command=16, frame=mi.MAV_FRAME_GLOBAL_RELATIVE_ALT, lat_deg=38.4071, lon_deg=-110.7905)
    assert gcs.send(_current(item_int(point), 2)) == []
    (event,) = bus.take_events()
    assert isinstance(event, GuidedItemReceived)
    assert event.peer == GCS and not event.legacy
    assert event.item.lat_deg == pytest.approx(38.4071) and event.item.lon_deg == pytest.approx(-110.7905)
    bus.from_vehicle([bus.protocol.guided_ack_msg(event, mavlink.MAV_MISSION_ACCEPTED)])
    (ack,) = gcs.take()
    assert (ack.type, ack.mission_type, ack.target_system) == (mavlink.MAV_MISSION_ACCEPTED, 0, 255)
    assert store.items(0) == old  # not part of the mission
    (ack,) = gcs.send(_current(item_int(replace(point, lat_deg=95.0)), 2))
    assert ack.type == mavlink.MAV_MISSION_INVALID_PARAM5_X
    (ack,) = gcs.send(_current(item_int(replace(point, command=mi.MAV_CMD_NAV_RETURN_TO_LAUNCH)), 2))
    assert ack.type == mavlink.MAV_MISSION_UNSUPPORTED
    (ack,) = gcs.send(_current(item_int(point), 3))
    assert ack.type == mavlink.MAV_MISSION_UNSUPPORTED


def _current(msg: Any, current: int) -> Any:
    msg.current = current
    return msg


# --------------------------------------------------------------------------------------------
# Persistence


def test_uploaded_lists_survive_a_restart(tmp_path: Path) -> None:
    store = MissionStore(tmp_path)
    bus = Bus(MissionProtocol(store))
    gcs = bus.gcs()
    assert upload(gcs, mdrs_msgs()).type == mavlink.MAV_MISSION_ACCEPTED
    assert upload(gcs, fence_msgs(), 1).type == mavlink.MAV_MISSION_ACCEPTED
    assert upload(gcs, rally_msgs(), 2).type == mavlink.MAV_MISSION_ACCEPTED
    restarted = MissionStore(tmp_path)
    assert restarted.load() == ()
    for mission_type in (0, 1, 2):
        assert restarted.items(mission_type) == store.items(mission_type)
    bus2 = Bus(MissionProtocol(restarted))
    gcs2 = bus2.gcs()
    assert [fields(m) for m in download(gcs2)] == [fields(wire(m)) for m in mdrs_msgs()]
    assert [fields(m) for m in download(gcs2, 1)] == [fields(wire(m)) for m in fence_msgs()]


def test_failed_save_answers_error_and_keeps_the_old_mission(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    store = MissionStore(tmp_path)
    bus = Bus(MissionProtocol(store))
    gcs = bus.gcs()
    old = stored_mdrs(bus, gcs)
    before = (tmp_path / "mission.json").read_bytes()

    def boom(*args: Any, **kwargs: Any) -> None:
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(plan_files.os, "replace", boom)
    ack = upload(gcs, mdrs_msgs()[:3])
    assert ack.type == mavlink.MAV_MISSION_ERROR
    (failed,) = bus.take_events()
    assert isinstance(failed, TransferFailed)
    assert "could not be saved (disk full); the old one is kept" in failed.text
    assert failed.write_failure is not None and failed.write_failure.reason is WriteFailure.NO_SPACE
    (ack,) = gcs.send(count_msg(0))  # clearing fails the same way
    assert ack.type == mavlink.MAV_MISSION_ERROR
    (ack,) = gcs.send(mavlink.MAVLink_mission_clear_all_message(1, 1, 255))
    assert ack.type == mavlink.MAV_MISSION_ERROR
    monkeypatch.undo()
    assert store.items(0) == old
    assert (tmp_path / "mission.json").read_bytes() == before


# --------------------------------------------------------------------------------------------
# The state machine itself


def test_transition_tables_cover_every_state_and_refuse_the_rest() -> None:
    assert set(UPLOAD_TRANSITIONS) == set(UploadState)
    assert set(DOWNLOAD_TRANSITIONS) == set(DownloadState)
    for table in (UPLOAD_TRANSITIONS, DOWNLOAD_TRANSITIONS):
        for targets in table.values():
            assert set(targets.values()) <= set(table)
    assert next_state(UPLOAD_TRANSITIONS, UploadState.IDLE, Trigger.START) is UploadState.RECEIVING
    with pytest.raises(MissionProtocolError, match="no transition from UploadState.IDLE on Trigger.ITEM"):
        next_state(UPLOAD_TRANSITIONS, UploadState.IDLE, Trigger.ITEM)


def test_constructor_and_timing_are_validated(store: MissionStore) -> None:
    with pytest.raises(ValueError, match="system_id"):
        MissionProtocol(store, system_id=0)
    with pytest.raises(ValueError, match="component_id"):
        MissionProtocol(store, component_id=256)
    with pytest.raises(ValueError, match="item_retry_s"):
        MissionTiming(item_retry_s=0.0)
    with pytest.raises(ValueError, match="count_retries"):
        MissionTiming(count_retries=-1)
    with pytest.raises(ValueError):
        MissionChanged(mission_type=5, count=1)
    with pytest.raises(TypeError):
        MissionChanged(0, 1)  # type: ignore[misc]  # keyword-only, as h11's events


def test_custom_timing_is_used(store: MissionStore) -> None:
    bus = Bus(MissionProtocol(store, timing=MissionTiming(item_retry_s=0.25, item_retries=2)))
    gcs = bus.gcs()
    gcs.send(count_msg(2))
    bus.advance(1.0)
    assert types(gcs.take()) == ["MISSION_REQUEST_INT", "MISSION_REQUEST_INT", "MISSION_ACK"]


def test_other_system_and_component_ids(store: MissionStore) -> None:
    protocol = MissionProtocol(store, system_id=42, component_id=1)
    gcs_mav = mavlink.MAVLink(None, srcSystem=255, srcComponent=190)
    parser = mavlink.MAVLink(None)
    (msg,) = parser.parse_buffer(count_msg(1, target=Peer(1, 1)).pack(gcs_mav))
    assert protocol.receive(msg, 0.0) == []
    (msg,) = parser.parse_buffer(count_msg(1, target=Peer(42, 1)).pack(gcs_mav))
    (req,) = protocol.receive(msg, 0.0)
    assert (req.get_type(), req.target_system) == ("MISSION_REQUEST_INT", 255)


# --------------------------------------------------------------------------------------------
# A real pymavlink mavutil GCS over UDP


@pytest.fixture
def mavutil_v2() -> Iterator[Any]:
    """pymavlink's mavutil with the MAVLink 2 ardupilotmega dialect (global state, restored)."""
    from pymavlink import mavutil

    had_env = "MAVLINK20" in os.environ
    old_dialect = mavutil.current_dialect
    os.environ["MAVLINK20"] = "1"
    mavutil.set_dialect("ardupilotmega")
    try:
        yield mavutil
    finally:
        if not had_env:
            del os.environ["MAVLINK20"]
        mavutil.set_dialect(old_dialect)


class UdpVehicle:
    """Test scaffolding: the protocol behind a UDP socket, driven by a thread with a real clock."""

    def __init__(self, protocol: MissionProtocol, gcs_port: int) -> None:
        self.protocol = protocol
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self.gcs_addr = ("127.0.0.1", gcs_port)
        self.events: list[MissionEvent] = []
        self._tx = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
        self._rx = mavlink.MAVLink(None)
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)

    def __enter__(self) -> UdpVehicle:
        self._thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self._stop.set()
        self._thread.join(timeout=5.0)
        self.sock.close()

    def _emit(self, outputs: list[Any]) -> None:
        self.events += events_of(outputs)
        for msg in messages_of(outputs):
            self.sock.sendto(msg.pack(self._tx), self.gcs_addr)
            self._tx.seq = (self._tx.seq + 1) % 256

    def _run(self) -> None:
        import time

        start = time.monotonic()
        heartbeat_s = -1.0
        while not self._stop.is_set():
            now_s = time.monotonic() - start
            if now_s - heartbeat_s >= 0.5:  # lets mavutil's udpin learn our address
                heartbeat_s = now_s
                hb = mavlink.MAVLink_heartbeat_message(10, 3, 0, 0, 3, 3)
                self.sock.sendto(hb.pack(self._tx), self.gcs_addr)
            ready, _, _ = select.select([self.sock], [], [], 0.02)
            if ready:
                data = self.sock.recv(65535)
                for msg in self._rx.parse_buffer(data) or []:
                    self._emit(self.protocol.receive(msg, now_s))
            self._emit(self.protocol.tick(time.monotonic() - start))


def test_real_mavutil_gcs_over_udp(mavutil_v2: Any, tmp_path: Path) -> None:
    from pymavlink import mavwp

    probe = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    probe.bind(("127.0.0.1", 0))
    port = probe.getsockname()[1]
    probe.close()
    master = mavutil_v2.mavlink_connection(f"udpin:127.0.0.1:{port}", source_system=255, source_component=190)
    store = MissionStore(tmp_path)
    try:
        with UdpVehicle(MissionProtocol(store), port) as vehicle:
            assert master.wait_heartbeat(timeout=5) is not None
            master.target_system, master.target_component = 1, 1
            # Load a WPL file with pymavlink's own MAVWPLoader, upload it as MAVProxy does.
            wpl = tmp_path / "mdrs.waypoints"
            wpl.write_text(format_wpl(load_mission(MDRS)))
            loader = mavwp.MAVWPLoader(target_system=1, target_component=1)
            assert loader.load(str(wpl)) == 6
            master.waypoint_count_send(loader.count())
            ack = None
            while ack is None:
                msg = master.recv_match(
                    type=["MISSION_REQUEST", "MISSION_REQUEST_INT", "MISSION_ACK"], blocking=True, timeout=5
                )
                assert msg is not None, "the vehicle stopped answering"
                if msg.get_type() == "MISSION_ACK":
                    ack = msg
                else:
                    master.mav.send(loader.wp(msg.seq))
            assert ack.type == mavutil_v2.mavlink.MAV_MISSION_ACCEPTED
            # Download with MISSION_REQUEST_INT, several at once as MAVProxy does, no final ACK.
            master.waypoint_request_list_send()
            count = master.recv_match(type="MISSION_COUNT", blocking=True, timeout=5)
            assert count is not None and count.count == 6
            for seq in range(count.count):
                master.mav.mission_request_int_send(1, 1, seq, 0)
            got = {}
            while len(got) < count.count:
                msg = master.recv_match(type="MISSION_ITEM_INT", blocking=True, timeout=5)
                assert msg is not None
                got[msg.seq] = msg
            for seq, item in enumerate(mdrs_items()):
                assert (got[seq].command, got[seq].frame) == (item.command, item.frame)
                assert got[seq].x == pytest.approx(item.lat_deg * 1e7, abs=20)  # via float32 MISSION_ITEM
                assert got[seq].y == pytest.approx(item.lon_deg * 1e7, abs=40)
        assert any(isinstance(e, MissionChanged) for e in vehicle.events)
    finally:
        master.close()
    assert MissionStore(tmp_path).load() == ()
    assert store.count(0) == 6
