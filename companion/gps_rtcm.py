"""RTK corrections from ground stations to the GPS receiver: sans-IO reassembly, framing and de-duplication.

This module owns what happens to GPS_RTCM_DATA (and the older GPS_INJECT_DATA) between a ground
station's link and the receiver's serial port, as ArduPilot does it (AP_GPS::handle_gps_rtcm_data,
handle_gps_rtcm_fragment, parse_rtcm_injection):

* ``flags`` bit 0 says the message is fragmented, bits 1-2 are the fragment index (0-3), bits 3-7
  the sequence (0-31). Unfragmented data is injected at once.
* Fragments of 180 bytes go into a 720-byte buffer at 180 x index, in any order. A fragment of a
  new sequence, or one in a slot already filled with other data, drops the partial message (its
  fragments are counted as discarded); the same fragment again is ignored. The message is complete
  when a fragment shorter than 180 bytes has arrived with every earlier slot filled, or when all
  four are full: a message of an exact multiple of 180 bytes needs a zero-length terminator.
* A ``len`` above the field's size is an invalid packet, dropped.
* Once corrections arrive on more than one link (a radio and a Wi-Fi link, two ground stations),
  every link's bytes go through its own RTCM3 framer (preamble 0xD3, 10-bit length, CRC-24Q) and
  a whole frame is injected only if its CRC-32 is not among the last 32 injected (unfragmented
  and reassembled messages included), so the receiver gets each correction once whichever link
  brings it first.

``RtcmInjector`` is fed decoded fields with the link and time, and returns the bytes to write to
the receiver's port (one ``bytes`` per whole message); it keeps the time of the last injection,
from which the runtime reports the corrections' age. ``Rtcm3Framer`` is the incremental RTCM3
frame cutter used for the multi-link path (and by the simulated receiver). Nothing here does IO
or reads a clock.
"""

from __future__ import annotations

import enum
import math
import zlib
from collections import deque
from collections.abc import Hashable
from dataclasses import dataclass

__all__ = [
    "CORRECTIONS_LOST_S",
    "FRAGMENT_BYTES",
    "INJECT_DATA_BYTES",
    "RTCM3_PREAMBLE",
    "CorrectionsEvent",
    "FragmentAssembler",
    "Rtcm3Framer",
    "RtcmCounters",
    "RtcmInjector",
    "crc24q",
]

FRAGMENT_BYTES = 180  # GPS_RTCM_DATA.data
MAX_FRAGMENTS = 4
INJECT_DATA_BYTES = 110  # GPS_INJECT_DATA.data
RTCM3_PREAMBLE = 0xD3
RTCM3_MAX_PAYLOAD = 1023  # 10-bit length field
RTCM3_OVERHEAD = 6  # preamble, 2 length bytes, 3 CRC bytes
SENT_CRC_HISTORY = 32  # ArduPilot's rtcm.sent_crc[32]
FRAMER_BUFFER_BYTES = 2 * (RTCM3_MAX_PAYLOAD + RTCM3_OVERHEAD)
# Corrections older than this are said lost: a ZED-F9P keeps its fixed solution for a few seconds
# without them (then float, then 3D after about 20 s), so the operator hears it while it still holds.
CORRECTIONS_LOST_S = 5.0


class CorrectionsEvent(enum.Enum):
    """A change the operator is told about (companion.mavlink.texts.corrections_text)."""

    LOST = "lost"  # none for CORRECTIONS_LOST_S after some had come
    RESUMED = "resumed"  # they come again after LOST


def _crc24q_table() -> tuple[int, ...]:
    poly = 0x1864CFB
    table = []
    for byte in range(256):
        crc = byte << 16
        for _ in range(8):
            crc <<= 1
            if crc & 0x1000000:
                crc ^= poly
        table.append(crc & 0xFFFFFF)
    return tuple(table)


_CRC24Q = _crc24q_table()


def crc24q(data: bytes | bytearray | memoryview) -> int:
    """CRC-24Q (the RTCM3 frame check), table-driven; equals ``pyrtcm.rtcmhelpers.calc_crc24q``."""
    crc = 0
    table = _CRC24Q
    for byte in data:
        crc = ((crc << 8) & 0xFFFFFF) ^ table[(crc >> 16) ^ byte]
    return crc


@dataclass(slots=True)
class RtcmCounters:
    """What the corrections path did, for logs, tests and the bench."""

    packets: int = 0  # GPS_RTCM_DATA and GPS_INJECT_DATA taken
    invalid_packets: int = 0  # len above the data field
    fragments_used: int = 0
    fragments_discarded: int = 0
    fragments_repeated: int = 0  # the same fragment again, ignored
    messages_injected: int = 0
    bytes_injected: int = 0
    frames_duplicate: int = 0  # multi-link: a frame another link already brought
    frames_bad_crc: int = 0  # multi-link: bytes that were not a whole RTCM3 frame


class FragmentAssembler:
    """One link's GPS_RTCM_DATA reassembly buffer, by ArduPilot's rules (see the module docstring)."""

    __slots__ = ("_buffer", "_received", "_sequence", "_count", "_total", "counters")

    def __init__(self, counters: RtcmCounters | None = None) -> None:
        self._buffer = bytearray(FRAGMENT_BYTES * MAX_FRAGMENTS)
        self._received = 0  # bit i: slot i filled
        self._sequence = 0
        self._count = 0  # fragments in the message, once known
        self._total = 0
        self.counters = counters if counters is not None else RtcmCounters()

    def push(self, flags: int, data: bytes) -> bytes | None:
        """Take one packet's ``flags`` and payload (``len`` bytes of ``data``); the whole message if complete."""
        if not flags & 1:
            return bytes(data)
        fragment = (flags >> 1) & 0x03
        sequence = (flags >> 3) & 0x1F
        start = FRAGMENT_BYTES * fragment
        n = len(data)
        counters = self.counters
        if self._received:
            new_sequence = self._sequence != sequence
            seen_slot = bool(self._received & (1 << fragment))
            if not new_sequence and seen_slot and self._buffer[start:start + n] == data:
                counters.fragments_repeated += 1
                return None
            if new_sequence or seen_slot:
                counters.fragments_discarded += self._received.bit_count()
                self._received = 0
                self._count = 0
        self._sequence = sequence
        self._received |= 1 << fragment
        self._buffer[start:start + n] = data
        if n < FRAGMENT_BYTES:
            self._count = fragment + 1
            self._total = start + n
        elif self._received == 0x0F:
            self._count = MAX_FRAGMENTS
            self._total = FRAGMENT_BYTES * MAX_FRAGMENTS
        if self._count and self._received == (1 << self._count) - 1:
            counters.fragments_used += self._received.bit_count()
            self._received = 0
            self._count = 0
            return bytes(self._buffer[:self._total])
        return None


class Rtcm3Framer:
    """Cut a byte stream (split anywhere, with noise) into whole RTCM3 frames whose CRC-24Q holds.

    ``feed(data)`` returns the frames completed, each with its preamble, length and CRC, as the
    receiver wants them. Bytes that are not part of a valid frame are skipped (a preamble byte
    whose frame fails its CRC is passed over, and the search goes on from the next byte); at most
    ``FRAMER_BUFFER_BYTES`` are held. ``bad_frames`` counts frames that failed their CRC.
    """

    __slots__ = ("_buf", "bad_frames", "frames")

    def __init__(self) -> None:
        self._buf = bytearray()
        self.bad_frames = 0
        self.frames = 0

    def feed(self, data: bytes) -> list[bytes]:
        buf = self._buf
        buf += data
        out: list[bytes] = []
        while True:
            start = buf.find(RTCM3_PREAMBLE)
            if start < 0:
                buf.clear()
                break
            if start:
                del buf[:start]
            if len(buf) < 3:
                break
            if buf[1] & 0xFC:  # the six reserved bits are zero
                del buf[:1]
                continue
            length = ((buf[1] & 0x03) << 8) | buf[2]
            end = 3 + length + 3
            if len(buf) < end:
                break
            frame = bytes(buf[:end])
            if crc24q(frame[:-3]) != int.from_bytes(frame[-3:], "big"):
                self.bad_frames += 1
                del buf[:1]
                continue
            del buf[:end]
            self.frames += 1
            out.append(frame)
        if len(buf) > FRAMER_BUFFER_BYTES:  # cannot happen with a 10-bit length; a bound all the same
            del buf[:len(buf) - FRAMER_BUFFER_BYTES]
        return out


class RtcmInjector:
    """Corrections from every ground-station link, turned into the bytes for the receiver's port.

    ``on_rtcm_data(link, flags, length, data, now_s)`` for GPS_RTCM_DATA, ``on_inject_data(link,
    length, data, now_s)`` for GPS_INJECT_DATA; both return the messages to write, oldest first.
    ``last_injected_s`` is when bytes last went to the receiver (NaN before).
    """

    def __init__(self) -> None:
        self.counters = RtcmCounters()
        self._assemblers: dict[Hashable, FragmentAssembler] = {}
        self._framers: dict[Hashable, Rtcm3Framer] = {}
        self._links: set[Hashable] = set()
        self._sent_crcs: deque[int] = deque(maxlen=SENT_CRC_HISTORY)
        self.last_injected_s = math.nan
        self.port_dropped_bytes = 0  # what the receiver's port could not take (counted by the runtime)
        self._lost = False

    @property
    def multi_link(self) -> bool:
        """Corrections have come on more than one link: each link is framed and de-duplicated."""
        return len(self._links) > 1

    def age_s(self, now_s: float) -> float:
        """Seconds since corrections last went to the receiver; NaN if they never did."""
        return now_s - self.last_injected_s

    def check(self, now_s: float) -> CorrectionsEvent | None:
        """LOST once corrections have stopped for CORRECTIONS_LOST_S, RESUMED when they are back; else None."""
        if math.isnan(self.last_injected_s):
            return None
        stale = now_s - self.last_injected_s > CORRECTIONS_LOST_S
        if stale != self._lost:
            self._lost = stale
            return CorrectionsEvent.LOST if stale else CorrectionsEvent.RESUMED
        return None

    def on_rtcm_data(self, link: Hashable, flags: int, length: int, data: bytes, now_s: float) -> list[bytes]:
        """One GPS_RTCM_DATA: its ``flags``, ``len`` and ``data`` field (the first ``length`` bytes count)."""
        self.counters.packets += 1
        if not 0 <= length <= min(FRAGMENT_BYTES, len(data)):
            self.counters.invalid_packets += 1
            return []
        data = bytes(data[:length])
        self._links.add(link)
        if self.multi_link:
            return self._framed(link, data, now_s)
        assembler = self._assemblers.get(link)
        if assembler is None:
            assembler = self._assemblers[link] = FragmentAssembler(self.counters)
        message = assembler.push(flags, data)
        return self._inject([message], now_s) if message else []

    def on_inject_data(self, link: Hashable, length: int, data: bytes, now_s: float) -> list[bytes]:
        """One GPS_INJECT_DATA (unfragmented, for the receiver as it is)."""
        self.counters.packets += 1
        if not 0 <= length <= min(INJECT_DATA_BYTES, len(data)):
            self.counters.invalid_packets += 1
            return []
        return self._inject([bytes(data[:length])], now_s) if length else []

    def on_stream(self, link: Hashable, data: bytes, now_s: float) -> list[bytes]:
        """Bytes of an RTCM3 stream (an NTRIP caster): framed and de-duplicated with the other links."""
        self._links.add(link)
        return self._framed(link, data, now_s)

    def _framed(self, link: Hashable, data: bytes, now_s: float) -> list[bytes]:
        framer = self._framers.get(link)
        if framer is None:
            framer = self._framers[link] = Rtcm3Framer()
        bad_before = framer.bad_frames
        fresh = []
        for frame in framer.feed(data):
            if zlib.crc32(frame) in self._sent_crcs:
                self.counters.frames_duplicate += 1
                continue
            fresh.append(frame)
        self.counters.frames_bad_crc += framer.bad_frames - bad_before
        return self._inject(fresh, now_s)

    def _inject(self, messages: list[bytes], now_s: float) -> list[bytes]:
        out = [m for m in messages if m]
        # Every injection is remembered, the single-link ones too (ArduPilot only remembers the
        # framed ones): the frame a second link brings just after the first one's is not sent twice.
        self._sent_crcs.extend(zlib.crc32(m) for m in out)
        if out:
            self.counters.messages_injected += len(out)
            self.counters.bytes_injected += sum(len(m) for m in out)
            self.last_injected_s = now_s
        return out
