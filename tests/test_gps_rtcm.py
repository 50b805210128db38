"""RTK corrections on their way to the receiver (companion.gps_rtcm): ArduPilot's reassembly rules,
the RTCM3 framer, de-duplication across links, and fuzzing of both parsers."""

from __future__ import annotations

import random
from datetime import UTC, datetime

import pytest
from pymavlink.dialects.v20 import ardupilotmega as mavlink
from pyrtcm import RTCMReader
from pyrtcm.rtcmhelpers import calc_crc24q

from companion.gps_rtcm import (
    CORRECTIONS_LOST_S,
    FRAGMENT_BYTES,
    CorrectionsEvent,
    FragmentAssembler,
    Rtcm3Framer,
    RtcmInjector,
    crc24q,
)
from sitl.rtcm_base import QgcRtcmSender, RtcmBase, RtcmSpec, ecef_of, parse_rtcm_spec, rtcm_frame

MDRS = (38.40645, -110.79192)
START = datetime(2024, 6, 1, 12, tzinfo=UTC)


def frag(index: int, sequence: int) -> int:
    return 1 | (index << 1) | (sequence << 3)


def blob(n: int, seed: int = 0) -> bytes:
    return random.Random(seed).randbytes(n)


def base_frames(seconds: int, seed: int = 1, size: int = 500) -> list[bytes]:
    base = RtcmBase(seed, RtcmSpec(bytes=size), ecef_m=ecef_of(*MDRS), start_utc=START)
    return [f for t in range(seconds) for f in base.poll(float(t))]


# ----- reassembly: ArduPilot's handle_gps_rtcm_fragment --------------------------------------
def test_unfragmented_data_is_injected_at_once() -> None:
    assembler = FragmentAssembler()
    data = blob(57)
    assert assembler.push(5 << 3, data) == data  # bit 0 clear: whatever the sequence bits say
    assert assembler.counters.fragments_used == 0


def test_fragments_out_of_order_make_the_message() -> None:
    message = blob(2 * FRAGMENT_BYTES + 40)
    parts = [message[i:i + FRAGMENT_BYTES] for i in range(0, len(message), FRAGMENT_BYTES)]
    assembler = FragmentAssembler()
    assert assembler.push(frag(2, 7), parts[2]) is None  # the short last one first: count known, 0 and 1 missing
    assert assembler.push(frag(0, 7), parts[0]) is None
    assert assembler.push(frag(1, 7), parts[1]) == message
    assert assembler.counters.fragments_used == 3


def test_a_new_sequence_drops_the_partial_message() -> None:
    old, new = blob(300, 1), blob(250, 2)
    assembler = FragmentAssembler()
    assert assembler.push(frag(0, 3), old[:180]) is None
    assert assembler.push(frag(0, 4), new[:180]) is None  # sequence 4: the partial of 3 is dropped
    assert assembler.counters.fragments_discarded == 1
    assert assembler.push(frag(1, 3), old[180:]) is None  # back to 3: drops 4's, and 3 lacks its fragment 0
    assert assembler.push(frag(0, 4), new[:180]) is None
    assert assembler.push(frag(1, 4), new[180:]) == new
    assert assembler.counters.fragments_discarded == 3  # 3's first, 4's first, 3's second


def test_a_repeated_slot_with_other_data_drops_the_partial_the_same_data_is_ignored() -> None:
    message = blob(200)
    assembler = FragmentAssembler()
    assert assembler.push(frag(0, 1), message[:180]) is None
    assert assembler.push(frag(0, 1), message[:180]) is None  # a repeat (a lossy link's retry): ignored
    assert assembler.counters.fragments_repeated == 1 and assembler.counters.fragments_discarded == 0
    other = blob(180, 9)
    assert assembler.push(frag(0, 1), other) is None  # same slot, other data: the partial is dropped ...
    assert assembler.counters.fragments_discarded == 1
    # ... and the new data starts a partial of its own, which the next fragment completes (ArduPilot
    # cannot tell which is right; the receiver's CRC check drops a frame made of both).
    assert assembler.push(frag(1, 1), message[180:]) == other + message[180:]
    assert assembler.push(frag(0, 1), message[:180]) is None
    assert assembler.push(frag(1, 1), message[180:]) == message


def test_an_exact_multiple_of_180_needs_a_zero_length_terminator() -> None:
    message = blob(360)
    assembler = FragmentAssembler()
    assert assembler.push(frag(0, 2), message[:180]) is None
    assert assembler.push(frag(1, 2), message[180:]) is None  # full: more may follow
    assert assembler.push(frag(2, 2), b"") == message  # the terminator ends it


def test_four_full_fragments_are_a_whole_720_byte_message() -> None:
    message = blob(720)
    assembler = FragmentAssembler()
    for index in (3, 1, 0):
        assert assembler.push(frag(index, 9), message[180 * index:180 * (index + 1)]) is None
    assert assembler.push(frag(2, 9), message[360:540]) == message


def test_a_length_above_the_field_is_an_invalid_packet() -> None:
    injector = RtcmInjector()
    assert injector.on_rtcm_data("radio", 0, 181, bytes(180), 0.0) == []
    assert injector.on_inject_data("radio", 111, bytes(110), 0.0) == []
    assert injector.counters.invalid_packets == 2 and injector.counters.messages_injected == 0
    assert injector.on_inject_data("radio", 3, b"abc" + bytes(107), 1.0) == [b"abc"]


# ----- the RTCM3 frames of the simulated base ------------------------------------------------
def test_crc24q_is_pyrtcms() -> None:
    for n in (0, 1, 3, 100, 1029):
        data = blob(n, n)
        assert crc24q(data) == calc_crc24q(data)


def test_base_frames_are_real_rtcm3_at_a_u_blox_base_rate() -> None:
    frames = base_frames(10)
    kinds = [RTCMReader.parse(f).identity for f in frames]  # pyrtcm checks the CRC and decodes every field
    assert kinds.count("1005") == 2 and kinds.count("1230") == 10
    assert all(kinds.count(k) == 10 for k in ("1077", "1087", "1097", "1127"))
    assert 450 <= sum(map(len, frames)) / 10 <= 560  # about 500 bytes a second
    tow_ms = ((START - datetime(1980, 1, 6, tzinfo=UTC)).total_seconds() + 18) * 1000 % 604_800_000
    assert tow_ms == RTCMReader.parse(frames[1]).DF004  # the GPS MSM carries the epoch's GPS time of week


def test_rtcm_spec_parsing() -> None:
    assert parse_rtcm_spec("off") is None
    assert parse_rtcm_spec("rate_hz=1,bytes=500") == RtcmSpec(1.0, 500)
    assert parse_rtcm_spec("bytes=1500") == RtcmSpec(1.0, 1500)
    for bad in ("rate=1", "bytes=abc", "rate_hz=0", "bytes=50", "bytes=1.5", "rate_hz=nan"):
        with pytest.raises(ValueError):
            parse_rtcm_spec(bad)


def test_framer_finds_frames_split_anywhere_among_noise() -> None:
    frames = base_frames(3)
    rng = random.Random(4)
    stream = b"".join(rng.randbytes(rng.randint(0, 40)).replace(b"\xd3", b"\x00") + f for f in frames)
    framer = Rtcm3Framer()
    got: list[bytes] = []
    i = 0
    while i < len(stream):  # in pieces of 1..50 bytes
        n = rng.randint(1, 50)
        got += framer.feed(stream[i:i + n])
        i += n
    assert got == frames


def test_framer_skips_a_frame_whose_crc_fails() -> None:
    good = rtcm_frame(b"\x3e\xd0" + bytes(10))
    bad = bytearray(good)
    bad[5] ^= 0x01
    framer = Rtcm3Framer()
    assert framer.feed(bytes(bad) + good) == [good]
    assert framer.bad_frames == 1


# ----- GPS_RTCM_DATA as QGC sends it, one link and two ---------------------------------------
def qgc_packets(frames: list[bytes]) -> list:
    """What a pymavlink ground station sends (QGC's fragmenting), decoded as the vehicle decodes it."""
    sender_mav = mavlink.MAVLink(None, srcSystem=255, srcComponent=190)
    sender = QgcRtcmSender(sender_mav)
    parser = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
    wire = b"".join(sender.pack(f) for f in frames)
    return parser.parse_buffer(wire)


def test_qgc_fragments_of_a_large_base_are_reassembled_to_the_same_frames() -> None:
    frames = base_frames(4, size=1500)  # an NTRIP-sized stream: MSM7 frames over 180 bytes
    assert any(len(f) > FRAGMENT_BYTES for f in frames)
    frames = [f for f in frames if len(f) % FRAGMENT_BYTES]  # QGC sends no terminator after a 180 x n frame
    injector = RtcmInjector()
    out = []
    for t, msg in enumerate(qgc_packets(frames)):
        out += injector.on_rtcm_data("radio", msg.flags, msg.len, bytes(msg.data), float(t))
    assert out == frames
    assert injector.counters.fragments_discarded == 0


def test_two_links_carrying_the_same_corrections_inject_each_frame_once() -> None:
    frames = base_frames(6)
    packets = qgc_packets(frames)
    injector = RtcmInjector()
    out: list[bytes] = []
    for t, msg in enumerate(packets):
        for link in ("radio", "wifi"):  # both ground stations forward the same base
            out += injector.on_rtcm_data(link, msg.flags, msg.len, bytes(msg.data), float(t))
    assert injector.multi_link
    # Each once, the first too (injected before the second link was seen); a 1005 that repeats the
    # one 31 frames before is within the 32 remembered, so it is dropped as well (as in ArduPilot).
    unique = [f for i, f in enumerate(frames) if f not in frames[max(0, i - 32):i]]
    assert len(unique) < len(frames) and out == unique
    assert injector.counters.frames_duplicate == 2 * len(frames) - len(unique)
    # Frames only one link brings still go through.
    extra = [f for f in base_frames(2, seed=7) if f not in frames]  # (its 1005 is the same station's)
    for msg in qgc_packets(extra):
        out += injector.on_rtcm_data("wifi", msg.flags, msg.len, bytes(msg.data), 99.0)
    assert out[-len(extra):] == extra


def test_corrections_lost_and_resumed_are_said_once_each() -> None:
    injector = RtcmInjector()
    assert injector.check(100.0) is None  # none ever came: nothing to say
    injector.on_inject_data("radio", 10, bytes(110), 0.0)
    assert injector.check(CORRECTIONS_LOST_S) is None
    assert injector.check(CORRECTIONS_LOST_S + 0.1) is CorrectionsEvent.LOST
    assert injector.check(CORRECTIONS_LOST_S + 1.0) is None
    injector.on_inject_data("radio", 10, bytes(110), 8.0)
    assert injector.check(8.0) is CorrectionsEvent.RESUMED
    assert injector.age_s(9.5) == pytest.approx(1.5)


# ----- fuzz ------------------------------------------------------------------------------------
def test_fuzz_the_reassembler_and_injector() -> None:
    rng = random.Random(11)
    injector = RtcmInjector()
    for i in range(20_000):
        length = rng.choice((0, 1, 179, 180, 181, 255, rng.randint(0, 255)))
        data = rng.randbytes(180)
        link = rng.choice(("a", "a", "a", "b")) if i > 10_000 else "a"  # the second half multi-link
        for message in injector.on_rtcm_data(link, rng.getrandbits(8), length, data, float(i)):
            assert 0 < len(message) <= 4 * FRAGMENT_BYTES
        injector.on_inject_data(link, rng.randint(0, 255), rng.randbytes(110), float(i))
    assert injector.counters.invalid_packets > 0 and injector.counters.fragments_discarded > 0


def test_fuzz_the_framer_with_mutated_frames() -> None:
    rng = random.Random(12)
    frames = base_frames(5)
    framer = Rtcm3Framer()
    found = 0
    for _ in range(3000):
        frame = bytearray(rng.choice(frames))
        kind = rng.randrange(5)  # 4: the frame as it is
        if kind == 0:
            frame[rng.randrange(len(frame))] ^= 1 << rng.randrange(8)
        elif kind == 1:
            frame = frame[:rng.randrange(len(frame))]
        elif kind == 2:
            frame[1:3] = rng.randbytes(2)
        elif kind == 3:
            frame = bytearray(rng.randbytes(rng.randint(1, 300)))
        for out in framer.feed(bytes(frame)):
            found += 1
            assert crc24q(out[:-3]) == int.from_bytes(out[-3:], "big")
    assert framer.bad_frames > 0 and found > 0
    # After the garbage, whole frames come through again (a pending false start is at most 1029 bytes).
    recovered = [out for _ in range(10) for out in framer.feed(frames[1])]
    assert recovered and set(recovered) == {frames[1]}
