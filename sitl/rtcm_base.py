"""A simulated RTK base station: real RTCM3 frames at a u-blox base's rates, and QGC's GPS_RTCM_DATA fragments.

This module owns the correction source of the simulator. ``RtcmBase`` sends, as a ZED-F9P base
in fixed mode does (docs/simulator.md, RTK): 1005 (the station's antenna position) every 5 s, and
each second one MSM7 observation message per constellation (1077 GPS, 1087 GLONASS, 1097 Galileo,
1127 BeiDou) and 1230 (GLONASS code-phase biases). Frames are built bit by bit to RTCM 10403.3
(``msm7_payload`` and friends) with the CRC-24Q, so pyrtcm decodes them; the satellites in view
are drawn per seed and the observation values are noise (nothing downstream solves with them).
The number of satellites is chosen so that a second of corrections is about ``bytes_per_s``
(500 B/s by default; the MSM7 messages take 14.6 bytes per satellite with one signal).
Each MSM's epoch time is the base's GPS time of the epoch, so a receiver can tell a correction's
age from it, as a real one does.

``QgcRtcmSender`` wraps each frame into GPS_RTCM_DATA as QGroundControl's RTCMMavlink does: a
frame up to 180 bytes goes unfragmented (flags bit 0 clear) with a sequence number, a longer one
in fragments of 180 bytes (flags: fragmented, fragment index, sequence), each packet sent once,
no rate limit, the sequence counted per frame. ``parse_rtcm_spec`` reads ``--rtcm rate_hz=1,bytes=500`` (or ``off``).
"""

from __future__ import annotations

import math
import random
from dataclasses import dataclass
from datetime import UTC, datetime
from typing import Any

from companion.gps_rtcm import FRAGMENT_BYTES, RTCM3_PREAMBLE, crc24q

__all__ = [
    "BASE_STATION_ID",
    "MSM7_TYPES",
    "QgcRtcmSender",
    "RtcmBase",
    "RtcmSpec",
    "RtcmSpecError",
    "msg_1005_payload",
    "msg_1230_payload",
    "msm7_payload",
    "ecef_of",
    "parse_rtcm_spec",
    "rtcm_frame",
]

BASE_STATION_ID = 1
MSM7_TYPES = (1077, 1087, 1097, 1127)  # GPS, GLONASS, Galileo, BeiDou
STATION_PERIOD_S = 5.0  # 1005 at 0.2 Hz
MSM7_HEADER_BITS = 169  # up to and including the satellite and signal masks
MSM7_SAT_BITS = 36
MSM7_CELL_BITS = 80
_GPS_EPOCH = datetime(1980, 1, 6, tzinfo=UTC)
_GPS_UTC_LEAP_S = 18
_MS_PER_WEEK = 604_800_000
_MS_PER_DAY = 86_400_000
_BDS_GPS_OFFSET_MS = 14_000  # BeiDou time runs 14 s behind GPS time
_GLONASS_UTC_OFFSET_MS = 3 * 3_600_000  # GLONASS time is UTC(SU), Moscow time
MIN_SATS, MAX_SATS = 4, 16  # per constellation


class _Bits:
    """Big-endian bit writer (RTCM3 data fields)."""

    __slots__ = ("value", "n")

    def __init__(self) -> None:
        self.value = 0
        self.n = 0

    def put(self, width: int, value: int) -> None:
        self.value = (self.value << width) | (value & ((1 << width) - 1))
        self.n += width

    def bytes(self) -> bytes:
        pad = -self.n % 8
        return (self.value << pad).to_bytes((self.n + pad) // 8, "big")


def rtcm_frame(payload: bytes) -> bytes:
    """Preamble, reserved bits and 10-bit length, the payload, and its CRC-24Q."""
    if len(payload) > 1023:
        raise ValueError(f"an RTCM3 payload is at most 1023 bytes: {len(payload)}")
    head = bytes((RTCM3_PREAMBLE, len(payload) >> 8, len(payload) & 0xFF)) + payload
    return head + crc24q(head).to_bytes(3, "big")


def msg_1005_payload(station_id: int, ecef_m: tuple[float, float, float]) -> bytes:
    """1005: the stationary base's antenna reference point (ECEF, 0.1 mm units)."""
    b = _Bits()
    b.put(12, 1005)
    b.put(12, station_id)
    b.put(6, 0)  # ITRF realisation year
    b.put(1, 1)  # GPS
    b.put(1, 1)  # GLONASS
    b.put(1, 1)  # Galileo
    b.put(1, 0)  # a physical reference station
    b.put(38, round(ecef_m[0] * 10_000))
    b.put(1, 0)  # single receiver oscillator
    b.put(1, 0)  # reserved
    b.put(38, round(ecef_m[1] * 10_000))
    b.put(2, 0)  # quarter cycle indicator
    b.put(38, round(ecef_m[2] * 10_000))
    return b.bytes()


def msg_1230_payload(station_id: int, rng: random.Random) -> bytes:
    """1230: GLONASS code-phase biases, all four signals."""
    b = _Bits()
    b.put(12, 1230)
    b.put(12, station_id)
    b.put(1, 1)  # biases aligned
    b.put(3, 0)
    b.put(4, 0b1111)
    for _ in range(4):
        b.put(16, rng.randint(-2000, 2000))  # 0.02 m units
    return b.bytes()


def msm7_payload(message_type: int, station_id: int, epoch_field: int, sats: list[int], n_signals: int,
                 rng: random.Random) -> bytes:
    """An MSM7 message: header, satellite and signal masks, cell mask (every cell present), and the
    satellite (36 bits) and signal (80 bits per cell) data, filled with plausible noise."""
    if message_type not in MSM7_TYPES:
        raise ValueError(f"not an MSM7 type: {message_type}")
    if not sats or not all(1 <= s <= 64 for s in sats) or not 1 <= n_signals <= 32 or len(sats) * n_signals > 64:
        raise ValueError(f"bad MSM7 satellites {sats} x {n_signals} signals")
    b = _Bits()
    b.put(12, message_type)
    b.put(12, station_id)
    b.put(30, epoch_field)
    b.put(1, 0)  # the last MSM of this epoch for this constellation
    b.put(3, 0)  # IODS
    b.put(7, 0)  # reserved
    b.put(2, 0)  # clock steering
    b.put(2, 0)  # external clock
    b.put(1, 0)  # divergence-free smoothing
    b.put(3, 0)  # smoothing interval
    sat_mask = 0
    for s in sats:
        sat_mask |= 1 << (64 - s)
    b.put(64, sat_mask)
    b.put(32, ((1 << n_signals) - 1) << (31 - n_signals))  # signal ids 2.. (L1C/E1C/B1I first)
    n_cells = len(sats) * n_signals
    b.put(n_cells, (1 << n_cells) - 1)
    ints = rng.choices(range(64, 90), k=len(sats))
    for v in ints:
        b.put(8, v)  # rough range, whole milliseconds
    for _ in sats:
        b.put(4, rng.randint(0, 13) if message_type == 1087 else 0)  # GLONASS frequency channel + 7
    for _ in sats:
        b.put(10, rng.getrandbits(10))  # rough range modulo 1 ms
    for _ in sats:
        b.put(14, rng.randint(-800, 800))  # rough phase range rate, m/s
    for _ in range(n_cells):
        b.put(20, rng.randint(-300_000, 300_000))  # fine pseudorange
    for _ in range(n_cells):
        b.put(24, rng.randint(-4_000_000, 4_000_000))  # fine phase range
    for _ in range(n_cells):
        b.put(10, rng.randint(500, 700))  # lock time indicator
    for _ in range(n_cells):
        b.put(1, 0)  # half-cycle ambiguity
    for _ in range(n_cells):
        b.put(10, rng.randint(600, 800))  # CNR, 1/16 dB-Hz
    for _ in range(n_cells):
        b.put(15, rng.randint(-5000, 5000))  # fine phase range rate
    return b.bytes()


def msm7_frame_bytes(n_sats: int, n_signals: int = 1) -> int:
    cells = n_sats * n_signals
    bits = MSM7_HEADER_BITS + cells + n_sats * MSM7_SAT_BITS + cells * MSM7_CELL_BITS
    return math.ceil(bits / 8) + 6


class RtcmSpecError(ValueError):
    """A bad ``--rtcm`` value; the message says which key and why."""


@dataclass(frozen=True, slots=True)
class RtcmSpec:
    """The correction source's rate and size: ``rate_hz`` epochs a second of about ``bytes`` each."""

    rate_hz: float = 1.0
    bytes: int = 500

    def __post_init__(self) -> None:
        if not 0.1 <= self.rate_hz <= 10.0:
            raise RtcmSpecError(f"rate_hz must be 0.1..10: {self.rate_hz}")
        if not 150 <= self.bytes <= 4000:
            raise RtcmSpecError(f"bytes must be 150..4000 per epoch: {self.bytes}")


def parse_rtcm_spec(text: str) -> RtcmSpec | None:
    """``off`` -> None; ``rate_hz=1,bytes=500`` (either key may be left out) -> an RtcmSpec."""
    text = text.strip()
    if text in ("off", "none", ""):
        return None
    if text == "on":
        return RtcmSpec()
    values: dict[str, float] = {}
    for part in text.split(","):
        key, sep, value = part.partition("=")
        key = key.strip()
        if not sep or key not in ("rate_hz", "bytes"):
            raise RtcmSpecError(f"--rtcm takes off, on, or rate_hz=R,bytes=B: {part!r}")
        try:
            values[key] = float(value)
        except ValueError as exc:
            raise RtcmSpecError(f"--rtcm {key} must be a number: {value!r}") from exc
        if not math.isfinite(values[key]):
            raise RtcmSpecError(f"--rtcm {key} must be finite: {value!r}")
    size = values.get("bytes", 500.0)
    if size != int(size):
        raise RtcmSpecError(f"--rtcm bytes must be whole: {size}")
    return RtcmSpec(rate_hz=values.get("rate_hz", 1.0), bytes=int(size))


def _sat_counts(target_bytes: int) -> list[int]:
    """Satellites per constellation (GPS, GLONASS, Galileo, BeiDou) for about ``target_bytes`` an epoch."""
    fixed = 18 + round(25 / STATION_PERIOD_S)  # 1230, and 1005 spread over its period
    per_sat = MSM7_SAT_BITS + MSM7_CELL_BITS + 1
    overhead = len(MSM7_TYPES) * (6 + MSM7_HEADER_BITS / 8)
    total = max(len(MSM7_TYPES) * MIN_SATS, round((target_bytes - fixed - overhead) * 8 / per_sat))
    share = (0.32, 0.22, 0.24, 0.22)
    counts = [max(MIN_SATS, min(MAX_SATS, round(total * s))) for s in share]
    return counts


def ecef_of(lat_deg: float, lon_deg: float, alt_m: float = 0.0) -> tuple[float, float, float]:
    """WGS84 geodetic -> ECEF metres (the base's antenna position for 1005)."""
    a, f = 6_378_137.0, 1.0 / 298.257223563
    e2 = f * (2.0 - f)
    lat, lon = math.radians(lat_deg), math.radians(lon_deg)
    n = a / math.sqrt(1.0 - e2 * math.sin(lat) ** 2)
    return ((n + alt_m) * math.cos(lat) * math.cos(lon), (n + alt_m) * math.cos(lat) * math.sin(lon),
            (n * (1.0 - e2) + alt_m) * math.sin(lat))


def gps_ms_of(start_utc: datetime, t_s: float) -> int:
    """GPS milliseconds since the GPS epoch at simulated time ``t_s``."""
    start = start_utc.replace(tzinfo=UTC) if start_utc.tzinfo is None else start_utc.astimezone(UTC)
    return round(((start - _GPS_EPOCH).total_seconds() + _GPS_UTC_LEAP_S + t_s) * 1000.0)


class RtcmBase:
    """The base station: ``poll(t_s)`` returns the frames it has sent by ``t_s`` (oldest first).

    :param spec: epoch rate and size (``RtcmSpec``; default 1 Hz, about 500 bytes).
    :param ecef_m: the antenna's ECEF position, sent in 1005.
    :param start_utc: UTC at simulated time 0 (the receiver's clock, for the epoch times).
    """

    def __init__(self, seed: int, spec: RtcmSpec | None = None, *, ecef_m: tuple[float, float, float],
                 start_utc: datetime, station_id: int = BASE_STATION_ID) -> None:
        self.spec = spec if spec is not None else RtcmSpec()
        self.ecef_m = ecef_m
        self.start_utc = start_utc
        self.station_id = station_id
        self._rng = random.Random(f"rtcm-base-{seed}")
        counts = _sat_counts(self.spec.bytes)
        self._sats = [sorted(self._rng.sample(range(1, 33), n)) for n in counts]
        self._next_k = 0
        self._next_station_s = 0.0
        self.frames_sent = 0
        self.bytes_sent = 0

    def _epoch_fields(self, gps_ms: int) -> dict[int, int]:
        tow = gps_ms % _MS_PER_WEEK
        utc_ms = gps_ms - _GPS_UTC_LEAP_S * 1000
        glo_ms = (utc_ms + _GLONASS_UTC_OFFSET_MS) % _MS_PER_WEEK
        glo = (glo_ms // _MS_PER_DAY) << 27 | (glo_ms % _MS_PER_DAY)  # DF416 day of week (Sunday 0), DF034 ms
        bds = (gps_ms - _BDS_GPS_OFFSET_MS) % _MS_PER_WEEK
        return {1077: tow, 1087: glo, 1097: tow, 1127: bds}

    def epoch_frames(self, t_s: float) -> list[bytes]:
        """Every frame of the epoch at ``t_s`` (1005 when due)."""
        rng = self._rng
        frames = []
        if t_s + 1e-9 >= self._next_station_s:
            frames.append(rtcm_frame(msg_1005_payload(self.station_id, self.ecef_m)))
            self._next_station_s = t_s + STATION_PERIOD_S
        fields = self._epoch_fields(gps_ms_of(self.start_utc, t_s))
        for msg_type, sats in zip(MSM7_TYPES, self._sats, strict=True):
            frames.append(rtcm_frame(msm7_payload(msg_type, self.station_id, fields[msg_type], sats, 1, rng)))
        frames.append(rtcm_frame(msg_1230_payload(self.station_id, rng)))
        return frames

    def poll(self, t_s: float) -> list[bytes]:
        """The frames of every epoch due by ``t_s`` (epochs at multiples of 1/rate_hz)."""
        out: list[bytes] = []
        rate = self.spec.rate_hz
        while self._next_k / rate <= t_s + 1e-9:
            out += self.epoch_frames(self._next_k / rate)
            self._next_k += 1
        self.frames_sent += len(out)
        self.bytes_sent += sum(len(f) for f in out)
        return out


class QgcRtcmSender:
    """GPS_RTCM_DATA packets for RTCM frames, as QGroundControl's RTCMMavlink sends them.

    :param mav: a pymavlink ``MAVLink`` object (the ground station's system and component).
    """

    def __init__(self, mav: Any) -> None:
        from pymavlink.dialects.v20 import ardupilotmega as mavlink  # the simulator's side only

        self._mavlink = mavlink
        self._mav = mav
        self._sequence = 0
        self.packets_sent = 0

    def messages(self, frame: bytes) -> list[Any]:
        """The GPS_RTCM_DATA messages that carry one frame: under 180 bytes in one unfragmented
        packet, else in 180-byte fragments; like QGC, no zero-length terminator after a frame of
        exactly 180 or 360 bytes (the vehicle never completes such a frame: QGC's behaviour)."""
        mavlink = self._mavlink
        seq = self._sequence & 0x1F
        self._sequence = (self._sequence + 1) % 32
        if len(frame) < FRAGMENT_BYTES:
            return [mavlink.MAVLink_gps_rtcm_data_message(seq << 3, len(frame), frame.ljust(FRAGMENT_BYTES, b"\0"))]
        out = []
        for index, start in enumerate(range(0, len(frame), FRAGMENT_BYTES)):
            piece = frame[start:start + FRAGMENT_BYTES]
            flags = (1 | (index << 1) | (seq << 3)) & 0xFF  # a fifth fragment wraps to index 0, as in QGC
            out.append(mavlink.MAVLink_gps_rtcm_data_message(flags, len(piece), piece.ljust(FRAGMENT_BYTES, b"\0")))
        return out

    def pack(self, frame: bytes) -> bytes:
        """The packed bytes of every GPS_RTCM_DATA for one frame."""
        msgs = self.messages(frame)
        self.packets_sent += len(msgs)
        return b"".join(m.pack(self._mav) for m in msgs)
