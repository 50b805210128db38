"""GcsEndpoint holds bulk telemetry back on a link while a mission transfer runs on it.

HEARTBEAT keeps going, GLOBAL_POSITION_INT drops to 1 Hz, events are untouched, other links keep
every stream, and everything resumes once the transfer ends (final ACK, or the protocol going idle).
"""

from __future__ import annotations

from typing import Any

from pymavlink.dialects.v20 import ardupilotmega as mavlink

from companion.mavlink.gcs import GcsEndpoint, Outbound
from companion.mission.protocol import MissionProtocol
from companion.mission.store import MissionStore
from companion.params import Params, ParamService
from tests.vehicle_helpers import make_vehicle

RADIO = "radio"
OTHER = "udp"
GCS = mavlink.MAVLink(None, srcSystem=255, srcComponent=190)


def endpoint() -> GcsEndpoint:
    params = Params()
    store = MissionStore(None)
    store.load()
    return GcsEndpoint(make_vehicle(params), store, MissionProtocol(store), ParamService(params))


def from_gcs(msg: Any) -> Any:
    """The message as the runtime hands it over: decoded from the bytes a GCS sent."""
    return mavlink.MAVLink(None).decode(bytearray(msg.pack(GCS)))


def waypoint(seq: int) -> Any:
    return from_gcs(mavlink.MAVLink_mission_item_int_message(
        1, 1, seq, mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT if seq else mavlink.MAV_FRAME_GLOBAL, 16, 0, 1,
        0.0, 0.0, 0.0, 0.0, 384064500 + 100 * seq, -1107919200, 0.0, 0))


def run(ep: GcsEndpoint, t0_s: float, t1_s: float, dt_s: float = 0.01) -> list[tuple[float, Outbound]]:
    out: list[tuple[float, Outbound]] = []
    t = t0_s
    while t < t1_s:
        out += [(t, o) for o in ep.tick(t)]
        t += dt_s
    return out


def on_link(out: list[tuple[float, Outbound]], link: str) -> dict[str, int]:
    """Message counts a link receives (the runtime's rule for link, skip_links)."""
    counts: dict[str, int] = {}
    for _, o in out:
        if o.message is None:
            continue
        if o.link == link or (o.link is None and link not in o.skip_links):
            name = o.message.get_type()
            counts[name] = counts.get(name, 0) + 1
    return counts


def test_upload_holds_bulk_telemetry_on_its_link_and_resumes_after() -> None:
    ep = endpoint()
    before = run(ep, 0.0, 4.0)
    assert on_link(before, RADIO)["ATTITUDE"] >= 15  # 4 Hz default

    replies = ep.receive(from_gcs(mavlink.MAVLink_mission_count_message(1, 1, 3, 0)), RADIO, 4.0)
    assert [r.message.get_type() for r in replies] == ["MISSION_REQUEST_INT"]
    assert ep.transfer_links(4.0) == {RADIO}
    during = run(ep, 4.0, 5.95, dt_s=0.05)  # the GCS is slow; the vehicle re-requests meanwhile
    radio = on_link(during, RADIO)
    assert radio["HEARTBEAT"] >= 1
    assert radio.get("GLOBAL_POSITION_INT", 0) <= 2  # at most 1 Hz
    for name in ("ATTITUDE", "VFR_HUD", "SYS_STATUS", "GPS_RAW_INT", "SERVO_OUTPUT_RAW"):
        assert name not in radio, name
    assert radio["MISSION_REQUEST_INT"] >= 1  # the vehicle's retries are not held back
    other = on_link(during, OTHER)
    assert other["ATTITUDE"] >= 6  # a link with no transfer keeps its streams

    # A GCS silent for longer than its own timeout has given up: the streams come back.
    assert on_link(run(ep, 6.5, 8.5, dt_s=0.05), RADIO)["ATTITUDE"] >= 6


def test_hold_ends_with_the_transfer() -> None:
    ep = endpoint()
    run(ep, 0.0, 1.0)
    t = 1.0
    ep.receive(from_gcs(mavlink.MAVLink_mission_count_message(1, 1, 3, 0)), RADIO, t)
    for seq in range(3):
        t += 0.1
        assert ep.transfer_links(t) == {RADIO}
        replies = ep.receive(waypoint(seq), RADIO, t)
    assert replies[0].message.get_type() == "MISSION_ACK"
    assert replies[0].message.type == mavlink.MAV_MISSION_ACCEPTED
    assert ep.transfer_links(t) == frozenset()
    after = on_link(run(ep, t, t + 2.0), RADIO)
    assert after["ATTITUDE"] >= 7

    # A download holds too, until the GCS's final ACK.
    t += 2.0
    ep.receive(from_gcs(mavlink.MAVLink_mission_request_list_message(1, 1, 0)), RADIO, t)
    assert ep.transfer_links(t) == {RADIO}
    held = on_link(run(ep, t, t + 1.0), RADIO)
    assert "ATTITUDE" not in held
    ep.receive(from_gcs(mavlink.MAVLink_mission_ack_message(1, 1, mavlink.MAV_MISSION_ACCEPTED, 0)), RADIO, t + 1.0)
    assert ep.transfer_links(t + 1.0) == frozenset()
    assert on_link(run(ep, t + 1.0, t + 2.0), RADIO)["ATTITUDE"] >= 3


def test_an_abandoned_transfer_releases_the_link() -> None:
    ep = endpoint()
    t = 0.0
    ep.receive(from_gcs(mavlink.MAVLink_mission_count_message(1, 1, 3, 0)), RADIO, t)
    for seq in range(3):  # a stored mission: an empty one's download would end at MISSION_COUNT 0
        t += 0.1
        ep.receive(waypoint(seq), RADIO, t)
    t += 1.0
    ep.receive(from_gcs(mavlink.MAVLink_mission_request_list_message(1, 1, 0)), RADIO, t)
    assert ep.mission.busy and ep.transfer_links(t) == {RADIO}
    out = run(ep, t, t + 12.0, dt_s=0.05)  # no request ever follows: MISSION_COUNT retries, then gives up
    held = [o for s, o in out if s < t + 1.5]
    assert "ATTITUDE" not in on_link([(0.0, o) for o in held], RADIO)
    assert not ep.mission.busy
    assert ep.transfer_links(t + 12.0) == frozenset()
    late = [o for s, o in out if s >= t + 10.0]
    assert on_link([(0.0, o) for o in late], RADIO).get("ATTITUDE", 0) >= 4
