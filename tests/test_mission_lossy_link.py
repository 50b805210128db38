"""Mission protocol behaviour for lossy radios (MissionTiming.final_ack_repeats, download_copies),
and the timing the runtime uses on its links (``LINK_MISSION_TIMING``)."""

from __future__ import annotations

from typing import Any

import pytest
from pymavlink.dialects.v20 import ardupilotmega as mavlink

from companion.mission.protocol import MissionProtocol, MissionTiming
from companion.mission.store import MissionStore
from companion.runtime import LINK_MISSION_TIMING

GCS = mavlink.MAVLink(None, srcSystem=255, srcComponent=190)


def from_gcs(msg: Any) -> Any:
    return mavlink.MAVLink(None).decode(bytearray(msg.pack(GCS)))


def item(seq: int) -> Any:
    return from_gcs(mavlink.MAVLink_mission_item_int_message(
        1, 1, seq, mavlink.MAV_FRAME_GLOBAL_RELATIVE_ALT if seq else mavlink.MAV_FRAME_GLOBAL, 16, 0, 1,
        0.0, 0.0, 0.0, 0.0, 384064500 + 100 * seq, -1107919200, 0.0, 0))


def protocol(**timing: Any) -> MissionProtocol:
    store = MissionStore(None)
    store.load()
    return MissionProtocol(store, timing=MissionTiming(**timing))


def messages(outputs: list[Any]) -> list[Any]:
    return [o for o in outputs if isinstance(o, mavlink.MAVLink_message)]


def ticks(p: MissionProtocol, t0_s: float, t1_s: float, dt_s: float = 0.01) -> list[tuple[float, Any]]:
    out = []
    t = t0_s
    while t < t1_s:
        out += [(round(t, 2), m) for m in messages(p.tick(t))]
        t += dt_s
    return out


def upload(p: MissionProtocol, n: int, t_s: float = 0.0, lossy: bool = False) -> float:
    """A clean upload, or with ``lossy`` one where the GCS answered a repeated request twice."""
    p.receive(from_gcs(mavlink.MAVLink_mission_count_message(1, 1, n, 0)), t_s)
    for seq in range(n):
        t_s += 0.1
        out = messages(p.receive(item(seq), t_s))
        if lossy and seq == 0:
            assert messages(p.receive(item(0), t_s + 0.01)) == []  # a duplicate
    assert out[-1].get_type() == "MISSION_ACK" and out[-1].type == mavlink.MAV_MISSION_ACCEPTED
    return t_s


def test_final_ack_is_repeated_then_stops() -> None:
    p = protocol(item_retry_s=0.25, final_ack_repeats=3)
    done_s = upload(p, 3, lossy=True)
    acks = ticks(p, done_s, done_s + 3.0)
    assert [m.get_type() for _, m in acks] == ["MISSION_ACK"] * 3
    assert [m.type for _, m in acks] == [mavlink.MAV_MISSION_ACCEPTED] * 3
    assert [round(t - done_s, 2) for t, _ in acks] == [0.25, 0.5, 0.75]
    assert all((m.target_system, m.target_component) == (255, 190) for _, m in acks)


def test_final_ack_repeats_stop_when_the_gcs_starts_another_transfer() -> None:
    p = protocol(item_retry_s=0.25, final_ack_repeats=3)
    done_s = upload(p, 3, lossy=True)
    assert len(ticks(p, done_s, done_s + 0.3)) == 1
    (count,) = messages(p.receive(from_gcs(mavlink.MAVLink_mission_request_list_message(1, 1, 0)), done_s + 0.3))
    assert count.get_type() == "MISSION_COUNT"
    assert [m.get_type() for _, m in ticks(p, done_s + 0.3, done_s + 1.2)] == []  # no ACK inside the download


def test_no_final_ack_repeats_by_default_or_after_a_clean_upload() -> None:
    p = protocol()
    done_s = upload(p, 2, lossy=True)
    assert ticks(p, done_s, done_s + 3.0) == []
    p = protocol(item_retry_s=0.25, final_ack_repeats=3)  # MAVProxy would print every repeat
    done_s = upload(p, 3)
    assert ticks(p, done_s, done_s + 3.0) == []
    p.receive(from_gcs(mavlink.MAVLink_mission_count_message(1, 1, 2, 0)), done_s + 3.0)
    assert ticks(p, done_s + 3.0, done_s + 3.3)[0][1].get_type() == "MISSION_REQUEST_INT"  # a retry: lossy
    p.receive(item(0), done_s + 3.35)
    (ack,) = messages(p.receive(item(1), done_s + 3.4))
    assert ack.get_type() == "MISSION_ACK"
    assert [m.get_type() for _, m in ticks(p, done_s + 3.4, done_s + 4.4)] == ["MISSION_ACK"] * 3


def test_over_a_radio_even_a_clean_uploads_final_ack_is_repeated() -> None:
    """A radio's losses are random: the one final ACK of a clean upload is lost as often as any frame,
    and QGroundControl then fails an upload the vehicle stored. Once RADIO_STATUS was seen, repeat it."""
    p = protocol(item_retry_s=0.25, final_ack_repeats=3)
    p.radio_link = True
    done_s = upload(p, 3)
    assert [m.get_type() for _, m in ticks(p, done_s, done_s + 3.0)] == ["MISSION_ACK"] * 3


def test_the_endpoint_marks_its_mission_protocol_on_a_radio_link() -> None:
    from tests.vehicle_helpers import build_endpoint

    gcs = build_endpoint()
    assert gcs.mission.radio_link is False
    radio = mavlink.MAVLink(None, srcSystem=51, srcComponent=68)
    status = mavlink.MAVLink(None).decode(bytearray(
        mavlink.MAVLink_radio_status_message(200, 180, 90, 40, 30, 0, 0).pack(radio)))
    gcs.receive(status, "radio", 0.0)
    assert gcs.mission.radio_link is True


def test_download_sends_copies_once_a_request_is_repeated() -> None:
    p = protocol(download_copies=3, copy_spacing_s=0.05)
    t = upload(p, 4) + 5.0
    p.receive(from_gcs(mavlink.MAVLink_mission_request_list_message(1, 1, 0)), t)
    req = lambda seq: from_gcs(mavlink.MAVLink_mission_request_int_message(1, 1, seq, 0))  # noqa: E731
    assert [m.seq for m in messages(p.receive(req(0), t + 0.1))] == [0]
    assert ticks(p, t + 0.1, t + 0.3) == []  # a clean link: one copy
    assert [m.seq for m in messages(p.receive(req(1), t + 0.3))] == [1]
    assert [m.seq for m in messages(p.receive(req(1), t + 0.55))] == [1]  # the GCS asked again: lossy
    copies = ticks(p, t + 0.55, t + 0.8)
    assert [m.seq for _, m in copies] == [1, 1]
    assert [s - t for s, _ in copies] == [pytest.approx(0.6, abs=0.011), pytest.approx(0.65, abs=0.011)]
    assert [m.seq for m in messages(p.receive(req(2), t + 0.8))] == [2]
    assert [m.seq for _, m in ticks(p, t + 0.8, t + 1.0)] == [2, 2]  # from now on every item thrice
    p.receive(from_gcs(mavlink.MAVLink_mission_request_int_message(1, 1, 3, 0)), t + 1.0)
    p.receive(from_gcs(mavlink.MAVLink_mission_ack_message(1, 1, mavlink.MAV_MISSION_ACCEPTED, 0)), t + 1.01)
    assert ticks(p, t + 1.01, t + 1.5) == []  # the download is over: pending copies are dropped


def test_link_timing_gives_qgc_six_requests_inside_its_ack_timeout() -> None:
    t = LINK_MISSION_TIMING
    assert 1.5 / t.item_retry_s >= 6
    assert t.upload_abandon_s >= 5.0
    assert t.final_ack_repeats >= 3 and t.download_copies >= 2


def test_adaptive_retry_follows_the_measured_round_trip() -> None:
    p = protocol(item_retry_s=0.25, adaptive_retry=True, min_item_retry_s=0.1)
    assert p.retry_interval_s(0) == 0.25  # nothing measured yet
    p.receive(from_gcs(mavlink.MAVLink_mission_count_message(1, 1, 30, 0)), 0.0)
    t = 0.0
    for seq in range(20):  # each item 0.08 s after its request
        t += 0.08
        p.receive(item(seq), t)
    assert p.retry_interval_s(0) == pytest.approx(1.5 * 0.08 + 0.02)
    requests = ticks(p, t, t + 0.5)
    assert [round(s - t, 2) for s, _ in requests][:2] == [pytest.approx(0.14, abs=0.011),
                                                          pytest.approx(0.28, abs=0.021)]
    assert all(m.seq == 20 for _, m in requests)
    slow = protocol(item_retry_s=0.25, adaptive_retry=True)
    slow.receive(from_gcs(mavlink.MAVLink_mission_count_message(1, 1, 3, 0)), 0.0)
    slow.receive(item(0), 0.6)  # a slow link: never above item_retry_s
    assert slow.retry_interval_s(0) == 0.25


def test_adaptive_retry_is_measured_per_ground_station() -> None:
    p = protocol(item_retry_s=0.25, adaptive_retry=True, min_item_retry_s=0.1)
    p.receive(from_gcs(mavlink.MAVLink_mission_count_message(1, 1, 3, 0)), 0.0)
    for seq in range(3):  # a GCS on a fast link: the interval drops to its minimum
        p.receive(item(seq), 0.001 * (seq + 1))
    assert p.retry_interval_s(0) == 0.1
    other = mavlink.MAVLink(None, srcSystem=254, srcComponent=190)

    def from_other(msg: Any) -> Any:
        return mavlink.MAVLink(None).decode(bytearray(msg.pack(other)))

    (request,) = messages(p.receive(from_other(mavlink.MAVLink_mission_count_message(1, 1, 3, 0)), 1.0))
    assert (request.target_system, request.seq) == (254, 0)
    assert p.retry_interval_s(0) == 0.25  # a new GCS, maybe on the radio: nothing measured for it yet
    p.receive(from_other(mavlink.MAVLink_mission_ack_message(1, 1, mavlink.MAV_MISSION_OPERATION_CANCELLED, 0)), 1.1)
    (request,) = messages(p.receive(from_gcs(mavlink.MAVLink_mission_count_message(1, 1, 3, 0)), 2.0))
    assert (request.target_system, request.seq) == (255, 0)
    assert p.retry_interval_s(0) == 0.25  # and the first GCS starts over too


def _upload_over_a_link(p: MissionProtocol, n: int, rtt_of_seq: Any) -> tuple[dict[int, int], bool]:
    """A GCS that answers every request after the link's round trip; returns requests per seq."""
    requests: dict[int, int] = {}
    pending: list[tuple[float, int]] = []
    done = False

    def handle(outputs: list[Any], t_s: float) -> None:
        nonlocal done
        for m in messages(outputs):
            if m.get_type() in ("MISSION_REQUEST_INT", "MISSION_REQUEST"):
                requests[m.seq] = requests.get(m.seq, 0) + 1
                pending.append((t_s + rtt_of_seq(m.seq), m.seq))
            elif m.get_type() == "MISSION_ACK":
                done = m.type == mavlink.MAV_MISSION_ACCEPTED

    handle(p.receive(from_gcs(mavlink.MAVLink_mission_count_message(1, 1, n, 0)), 0.0), 0.0)
    t_s = 0.0
    while not done and t_s < 120.0:
        t_s = round(t_s + 0.005, 3)
        for due_s, seq in sorted(pending):
            if due_s <= t_s:
                pending.remove((due_s, seq))
                handle(p.receive(item(seq), t_s), t_s)
        handle(p.tick(t_s), t_s)
    return requests, done


def test_a_round_trip_that_grows_mid_upload_stops_costing_double_requests() -> None:
    """Karn's rule keeps retried exchanges out of the round-trip estimate, so a link that slows
    down (a SiK radio's buffer filling) would be asked everything twice for ever; a duplicate
    item (both requests were answered: the retry was spurious) raises the estimate instead."""
    p = MissionProtocol(MissionStore(None), timing=LINK_MISSION_TIMING)
    p.store.load()
    requests, done = _upload_over_a_link(p, 80, lambda seq: 0.04 if seq < 20 else 0.18)
    assert done
    assert all(requests[s] == 1 for s in range(1, 20)), requests  # fast link: one request each
    assert any(requests[s] > 1 for s in range(20, 30)), "the slow-down costs a few spurious retries"
    assert all(requests[s] == 1 for s in range(40, 80)), requests  # then one each again
