"""The base link's fast parser gives what pymavlink's own parser gives, for good, mutated and random bytes."""

from __future__ import annotations

import os
import random

import pytest

from companion.mavlink.base_dialect import dialect
from companion.mavlink.fastparse import fast_pack, fast_parser, x25_crc

FastMAVLink = fast_parser(dialect)


def _slow_crc(data: bytes) -> int:
    crc = 0xFFFF
    for b in data:
        tmp = b ^ (crc & 0xFF)
        tmp = (tmp ^ (tmp << 4)) & 0xFF
        crc = (crc >> 8) ^ (tmp << 8) ^ (tmp << 3) ^ (tmp >> 4)
    return crc & 0xFFFF


def test_crc_is_mavlinks_x25() -> None:
    rng = random.Random(1)
    for _ in range(500):
        data = bytes(rng.randrange(256) for _ in range(rng.randrange(0, 90)))
        assert x25_crc(data) == _slow_crc(data)
        assert x25_crc(data) == dialect.x25crc(data).crc


def _frames(rng: random.Random, n: int) -> list[bytes]:
    """A companion's and a base's traffic: motor commands, kills, LEDs, statuses, heartbeats."""
    companion = dialect.MAVLink(None, srcSystem=1, srcComponent=191)
    base = dialect.MAVLink(None, srcSystem=1, srcComponent=158)
    out = []
    for k in range(n):
        kind = rng.randrange(6)
        if kind == 0:
            msg = dialect.MAVLink_base_motor_command_message(1, 158, rng.randint(-1000, 1000), rng.randint(-1000, 1000),
                                                            k & 0xFFFF, rng.randint(0, 1))
            out.append(bytes(msg.pack(companion)))
        elif kind == 1:
            out.append(bytes(dialect.MAVLink_base_kill_message(1, 158).pack(companion)))
        elif kind == 2:
            out.append(bytes(dialect.MAVLink_heartbeat_message(18, 8, 0, rng.randrange(16), 4, 3).pack(base)))
        elif kind == 3:
            out.append(bytes(dialect.MAVLink_base_led_message(1, 158, rng.randrange(4)).pack(companion)))
        elif kind == 4:
            out.append(bytes(dialect.MAVLink_base_outputs_message(
                1, 158, [rng.choice((0, 500, 1500, 2500)) for _ in range(3)], rng.randrange(16)).pack(companion)))
        else:  # the status with its echo of the outputs (an array in the extension fields), or an older base's
            echo = ([rng.choice((0, 1100, 1900)) for _ in range(3)], rng.randrange(16)) if rng.random() < 0.7 else ()
            out.append(bytes(dialect.MAVLink_base_status_message(*[rng.randrange(0, 200) for _ in range(16)],
                                                                 *echo).pack(base)))
    return out


def _parse_all(parser: dialect.MAVLink, chunks: list[bytes]) -> list[tuple]:
    got = []
    for chunk in chunks:
        for m in parser.parse_buffer(chunk) or []:
            if m.get_type() == "BAD_DATA":
                got.append(("BAD", bytes(m.data), m.reason))
            else:
                got.append((m.get_type(), m.get_srcSystem(), m.get_srcComponent(), m.get_seq(),
                            tuple(getattr(m, f) for f in m.fieldnames), bytes(m.get_msgbuf())))
    return got


def _chunked(data: bytes, rng: random.Random) -> list[bytes]:
    chunks, i = [], 0
    while i < len(data):
        n = rng.choice((1, 3, 12, 40, 200, 1000))
        chunks.append(data[i:i + n])
        i += n
    return chunks


@pytest.mark.parametrize("seed", range(12))
def test_same_messages_as_pymavlink(seed: int) -> None:
    rng = random.Random(seed)
    frames = _frames(rng, 60)
    data = bytearray(b"".join(frames))
    if seed % 3 == 1:  # mutate: flipped bits, cut frames, garbage between frames
        for _ in range(20):
            data[rng.randrange(len(data))] ^= 1 << rng.randrange(8)
    elif seed % 3 == 2:
        data = bytearray(os.urandom(50)) + data[: len(data) // 2] + os.urandom(30) + data[len(data) // 2 + 7:]
    chunks = _chunked(bytes(data), rng)
    slow = dialect.MAVLink(None)
    slow.robust_parsing = True
    fast = FastMAVLink(None)
    fast.robust_parsing = True
    assert _parse_all(fast, chunks) == _parse_all(slow, chunks)
    assert fast.total_packets_received == slow.total_packets_received


def test_random_bytes_never_raise_and_match() -> None:
    rng = random.Random(99)
    for _ in range(50):
        data = bytes(rng.randrange(256) for _ in range(rng.randrange(1, 400)))
        if rng.random() < 0.5:
            data = b"\xfd" + data
        slow = dialect.MAVLink(None)
        slow.robust_parsing = True
        fast = FastMAVLink(None)
        fast.robust_parsing = True
        chunks = _chunked(data, rng)
        assert _parse_all(fast, chunks) == _parse_all(slow, chunks)


@pytest.mark.parametrize("seed", range(4))
def test_fast_pack_gives_pymavlinks_frames(seed: int) -> None:
    rng = random.Random(seed)
    mav = dialect.MAVLink(None, srcSystem=1, srcComponent=191)
    mav.seq = rng.randrange(256)
    for _ in range(50):
        msg = rng.choice([
            dialect.MAVLink_base_motor_command_message(1, 158, rng.randint(-1000, 1000), rng.randint(-1000, 1000),
                                                       rng.randrange(65536), rng.randint(0, 1)),
            dialect.MAVLink_base_kill_message(1, 158),
            dialect.MAVLink_base_led_message(1, 158, rng.randrange(4)),
            dialect.MAVLink_heartbeat_message(18, 8, 0, rng.randrange(16), 4, 3),
            dialect.MAVLink_base_status_message(*[rng.randrange(0, 200) for _ in range(16)]),
            dialect.MAVLink_base_status_message(*([0] * 16)),
            dialect.MAVLink_base_status_message(*[rng.randrange(0, 200) for _ in range(16)],
                                                [rng.randrange(65536) for _ in range(3)], rng.randrange(256)),
            dialect.MAVLink_base_outputs_message(1, 158, [rng.randrange(65536) for _ in range(3)], rng.randrange(16)),
        ])
        assert fast_pack(mav, msg) == bytes(msg.pack(mav))


@pytest.mark.parametrize("seed", range(6))
def test_empty_reads_between_chunks_change_nothing(seed: int) -> None:
    """The runtime hands the parser every pass's bytes, often none: the fast parser's shortcut for
    an empty read leaves it in the state pymavlink's parser is left in (a mutated stream, so
    partial frames and, when not robust, the prefix-error flag are in play)."""
    rng = random.Random(seed)
    data = bytearray(b"".join(_frames(rng, 40)))
    for _ in range(10):
        data[rng.randrange(len(data))] ^= 1 << rng.randrange(8)
    # A lone bad byte leaves a non-robust parser with the prefix-error flag up and nothing buffered.
    chunks = [b"\x00", b"", b"\x00"] + [c for chunk in _chunked(bytes(data), rng) for c in (chunk, b"", b"")]
    slow, fast = dialect.MAVLink(None), FastMAVLink(None)
    slow.robust_parsing = fast.robust_parsing = seed % 2 == 0

    def outcome(parser: dialect.MAVLink, chunk: bytes) -> object:
        try:
            return _parse_all(parser, [chunk])
        except dialect.MAVError as e:
            return ("raised", str(e))

    for chunk in chunks:
        assert outcome(fast, chunk) == outcome(slow, chunk)
        assert (fast.have_prefix_error, fast.buf_len(), fast.expected_length, fast.total_bytes_received) == (
            slow.have_prefix_error, slow.buf_len(), slow.expected_length, slow.total_bytes_received)


def test_frames_with_arrays_take_the_fast_path() -> None:
    """BASE_STATUS carries the echo of the outputs (an array extension field) at 10 Hz, BASE_OUTPUTS an array:
    both are decoded and packed by the fast path, not handed to pymavlink's byte-at-a-time parser."""
    from companion.mavlink import fastparse

    simple = fastparse._simple_types(dialect)
    for msg_id in (dialect.MAVLINK_MSG_ID_BASE_STATUS, dialect.MAVLINK_MSG_ID_BASE_OUTPUTS):
        assert simple[msg_id][-1] is not None  # decoded by slices of the unpacked tuple
        assert fastparse._packing(dialect.mavlink_map[msg_id]) != ()
