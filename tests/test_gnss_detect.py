"""The receiver detector of the baud search (companion.io.gnss_detect): valid UBX and NMEA frames found,
split anywhere; seeded random and mutated bytes never taken for a frame; checksums as pyubx2 and pynmeagps
compute them."""

from __future__ import annotations

import random

from pynmeagps.nmeahelpers import calc_checksum as nmea_checksum
from pyubx2 import GET, UBXMessage
from pyubx2.ubxhelpers import calc_checksum as ubx_checksum

from companion.io.gnss_detect import FrameKind, GnssDetector
from sitl.gps import format_gga, format_rmc

GGA = format_gga("120000.00", ("3824.37800", "11047.50800"), 1, 8, 0.9, 1400.0)
RMC = format_rmc("120000.00", "010624", ("3824.37800", "11047.50800"), 0.5, 90.0)
PVT = UBXMessage("NAV", "NAV-PVT", GET, iTOW=1000, fixType=3, gnssFixOk=1, numSV=8, lat=38.4, lon=-110.8).serialize()
ACK = UBXMessage("ACK", "ACK-ACK", GET, clsID=6, msgID=1).serialize()
EMPTY = UBXMessage("MON", "MON-VER", 2).serialize()  # a zero-length payload


def _found(chunks: list[bytes]) -> FrameKind | None:
    det = GnssDetector()
    for chunk in chunks:
        kind = det.feed(chunk)
        if kind is not None:
            return kind
    return None


def test_valid_frames_are_found_split_anywhere_after_garbage() -> None:
    rng = random.Random(1)
    for frame, kind in ((GGA, FrameKind.NMEA), (RMC, FrameKind.NMEA), (PVT, FrameKind.UBX), (ACK, FrameKind.UBX),
                        (EMPTY, FrameKind.UBX)):
        for _ in range(50):
            data = bytes(rng.randrange(256) for _ in range(rng.randrange(40))) + frame
            cuts = sorted(rng.sample(range(1, len(data)), min(3, len(data) - 1)))
            chunks = [data[a:b] for a, b in zip([0, *cuts], [*cuts, len(data)], strict=True)]
            assert _found(chunks) is kind, data


def test_a_frame_with_any_one_bit_flipped_is_not_found() -> None:
    for frame in (GGA, RMC, PVT, ACK, EMPTY):
        for i in range(len(frame)):
            for bit in range(8):
                bad = bytearray(frame)
                bad[i] ^= 1 << bit
                assert _found([bytes(bad)]) is None, (frame, i, bit)


def test_fuzz_seeded_random_bytes_are_never_a_receiver() -> None:
    rng = random.Random(7)
    det = GnssDetector()
    for _ in range(400):  # 400 kB in reads of up to 2 kB
        assert det.feed(rng.randbytes(rng.randrange(1, 2048))) is None
    # biased towards the frames' own bytes: syncs, "$", "*", hex digits, CR LF
    alphabet = b"\xb5\x62\x01\x05\x06\x0a\x00$*,.0123456789ABCDEFGPN\r\n"
    for _ in range(200):
        assert det.feed(bytes(rng.choice(alphabet) for _ in range(1000))) is None
    assert det.feed(GGA) is FrameKind.NMEA  # and it still works


def test_fuzz_well_framed_candidates_agree_with_the_libraries_checksums() -> None:
    rng = random.Random(8)
    hits = {FrameKind.UBX: 0, FrameKind.NMEA: 0}
    for _ in range(3000):
        body = bytes((rng.randrange(256), rng.randrange(256)))
        payload = rng.randbytes(rng.choice((0, 1, 4, 40, 92)))
        body += len(payload).to_bytes(2, "little") + payload
        right = ubx_checksum(body)
        ck = right if rng.random() < 0.5 else rng.randbytes(2)
        assert (_found([b"\xb5\x62" + body + ck]) is FrameKind.UBX) == (ck == right)
        hits[FrameKind.UBX] += ck == right
        text = "".join(rng.choice("GPNRMCA,.0123456789-") for _ in range(rng.randrange(1, 70)))
        right_hex = nmea_checksum(text)
        given = right_hex if rng.random() < 0.5 else f"{rng.randrange(256):02X}"
        sentence = f"${text}*{given}\r\n".encode()
        assert (_found([sentence]) is FrameKind.NMEA) == (given == right_hex)
        hits[FrameKind.NMEA] += given == right_hex
    assert min(hits.values()) > 1000  # both branches were exercised


def test_lower_case_hex_a_missing_crlf_and_an_overlong_sentence_are_refused() -> None:
    text = GGA.decode().rstrip()
    assert _found([text.encode()]) is None  # no CR LF
    body = next(b for b in (f"GPTXT,{k}" for k in range(100)) if not nmea_checksum(b).isdigit())
    ck = nmea_checksum(body)
    assert _found([f"${body}*{ck}\r\n".encode()]) is FrameKind.NMEA
    assert _found([f"${body}*{ck.lower()}\r\n".encode()]) is None
    long_body = "GPTXT," + "A" * 90
    assert _found([f"${long_body}*{nmea_checksum(long_body)}\r\n".encode()]) is None
    big = b"\x01\x07" + (1100).to_bytes(2, "little") + bytes(1100)
    assert _found([b"\xb5\x62" + big + ubx_checksum(big)]) is None
