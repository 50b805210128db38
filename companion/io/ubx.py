"""Sans-IO reader for a u-blox receiver's port: NMEA and UBX interleaved, merged ``GpsFix`` values out.

This module owns the split of one byte stream into UBX frames and NMEA text, the checksum check of
UBX frames, and the turning of UBX navigation messages into the same ``GpsFix`` the NMEA reader
gives. Frames are cut here (sync 0xB5 0x62, class, id, little-endian length, payload, 8-bit
Fletcher checksum) because a stream split anywhere and mixed with NMEA needs that anyway; payloads
are decoded by pyubx2, which knows every message's layout and scaling.

Navigation solutions understood:

* NAV-PVT (u-blox 7, M8, M9, M10): the whole epoch in one message.
* The NEO-6M's set (it has no NAV-PVT): NAV-POSLLH (position), NAV-VELNED (velocity), NAV-SOL
  (fix type, satellites) and NAV-DOP (HDOP), merged into one fix by their iTOW. An epoch is
  emitted once it has every message type the previous epoch had (so a receiver configured for
  POSLLH and SOL only is not held back waiting for a VELNED), or when a newer epoch begins; the
  first epoch, before that set is known, is emitted when the second begins.

Frames of the ACK and MON classes (answers to the configuration, ``companion.io.ublox_config``)
are kept in ``control_frames`` for the runtime to take (``take_control_frames``), at most
``MAX_CONTROL_FRAMES`` between two takes.

Once any UBX position has arrived, NMEA fixes are dropped (and counted in ``nmea_fixes_dropped``):
a receiver that sends both would otherwise put every epoch into the Kalman filter twice, and
count it as two independent measurements.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

from pyubx2 import UBXReader
from pyubx2.exceptions import UBXParseError

from companion.io.nmea import GpsFix, NmeaReader

__all__ = ["GnssReader", "UBX_SYNC", "GPS_UTC_LEAP_S"]

UBX_SYNC = b"\xb5\x62"
MAX_UBX_PAYLOAD = 1024  # the navigation messages are < 100 bytes; a longer length field is noise
GPS_UTC_LEAP_S = 18  # GPS time runs ahead of UTC by this since 2017 (for messages that carry only iTOW)
_S_PER_WEEK = 604_800
_S_PER_DAY = 86_400
# Without NAV-SOL (fix flags), a POSLLH is taken as a fix when its horizontal accuracy is better
# than this: a receiver without a fix keeps reporting a stale position with hAcc growing to km.
POSLLH_ONLY_MAX_HACC_M = 50.0
_NAV_FIX_TYPES = (2, 3, 4)  # 2D, 3D, GNSS + dead reckoning
CONTROL_CLASSES = (0x05, 0x0A)  # ACK, MON: what the receiver answers to its configuration
MAX_CONTROL_FRAMES = 64


def _ubx_checksum(body: bytes) -> bytes:
    ck_a = ck_b = 0
    for byte in body:
        ck_a = (ck_a + byte) & 0xFF
        ck_b = (ck_b + ck_a) & 0xFF
    return bytes((ck_a, ck_b))


def _utc_of_itow(itow_ms: int) -> float:
    return round(((itow_ms / 1000.0) - GPS_UTC_LEAP_S) % _S_PER_WEEK % _S_PER_DAY, 3)


@dataclass
class _Epoch:
    """The NEO-6M-style messages of one iTOW seen so far (mutable, private)."""

    itow_ms: int
    seen: set[str] = field(default_factory=set)
    lat_deg: float | None = None
    lon_deg: float | None = None
    alt_m: float | None = None
    hacc_m: float | None = None
    fix_type: int | None = None
    fix_ok: bool | None = None
    diff: bool = False
    num_sats: int | None = None
    hdop: float | None = None
    speed_mps: float | None = None
    course_deg: float | None = None

    def to_fix(self) -> GpsFix:
        has_pos = self.lat_deg is not None and self.lon_deg is not None
        if self.fix_ok is not None:
            valid = has_pos and bool(self.fix_ok) and self.fix_type in _NAV_FIX_TYPES
        else:
            valid = has_pos and self.hacc_m is not None and self.hacc_m < POSLLH_ONLY_MAX_HACC_M
        quality = None if self.fix_ok is None else (0 if not valid else (2 if self.diff else 1))
        if self.fix_type == 1 and self.fix_ok is not None:  # dead reckoning only
            quality = 6
        return GpsFix(
            utc_time_s=round(_utc_of_itow(self.itow_ms), 3), lat_deg=self.lat_deg if has_pos else None,
            lon_deg=self.lon_deg if has_pos else None, alt_m=self.alt_m, fix_quality=quality,
            num_sats=self.num_sats, hdop=self.hdop, speed_mps=self.speed_mps, course_deg=self.course_deg,
            valid=valid,
        )


class GnssReader:
    """Buffer a receiver's bytes; return ``GpsFix`` values from UBX navigation messages or NMEA.

    Counters: ``ubx_frames`` (checksum-valid frames of any class), ``bad_frames`` (bad checksum,
    impossible length, or a payload pyubx2 cannot decode), ``nmea_fixes_dropped`` (NMEA fixes
    ignored because the receiver also sends UBX positions). ``nmea`` is the NMEA reader used for
    the text between frames (its own counters count bad sentences).
    """

    def __init__(self, nmea: NmeaReader | None = None) -> None:
        self.nmea = nmea if nmea is not None else NmeaReader()
        self._buf = bytearray()
        self._epoch: _Epoch | None = None
        self._expected: set[str] | None = None  # message types of one epoch; learnt from the first
        self._emitted_itow: int | None = None
        self.ubx_seen = False
        self.ubx_frames = 0
        self.bad_frames = 0
        self.nmea_fixes_dropped = 0
        self.control_frames: list[bytes] = []

    def take_control_frames(self) -> list[bytes]:
        """The ACK and MON frames since the last call, oldest first."""
        frames, self.control_frames = self.control_frames, []
        return frames

    def feed(self, data: bytes) -> list[GpsFix]:
        """Consume bytes (split anywhere); return the fixes they complete, oldest first."""
        buf = self._buf
        buf += data
        out: list[GpsFix] = []
        text = bytearray()
        while buf:
            start = buf.find(UBX_SYNC)
            if start < 0:
                keep = 1 if buf[-1:] == UBX_SYNC[:1] else 0  # a sync split across two reads
                text += buf[: len(buf) - keep]
                del buf[: len(buf) - keep]
                break
            text += buf[:start]
            del buf[:start]
            if len(buf) < 6:
                break
            length = buf[4] | (buf[5] << 8)
            if length > MAX_UBX_PAYLOAD:
                self.bad_frames += 1
                del buf[:2]  # not a frame: look for the next sync
                continue
            end = 6 + length + 2
            if len(buf) < end:
                break
            frame = bytes(buf[:end])
            if _ubx_checksum(frame[2:-2]) != frame[-2:]:
                self.bad_frames += 1
                del buf[:2]
                continue
            del buf[:end]
            if text:  # NMEA that came before this frame first, to keep the order of fixes
                self._nmea(bytes(text), out)
                text.clear()
            self._frame(frame, out)
        if text:
            self._nmea(bytes(text), out)
        return out

    def flush(self) -> list[GpsFix]:
        """Emit the incomplete epoch now (end of stream, or a caller-side timeout)."""
        out: list[GpsFix] = []
        if self._epoch is not None:
            self._emit(self._epoch, out)
        return out

    # ----- private --------------------------------------------------------------------------
    def _nmea(self, text: bytes, out: list[GpsFix]) -> None:
        for fix in self.nmea.feed(text):
            if self.ubx_seen:
                self.nmea_fixes_dropped += 1
            else:
                out.append(fix)

    def _frame(self, frame: bytes, out: list[GpsFix]) -> None:
        self.ubx_frames += 1
        if frame[2] != 0x01:  # only the NAV class carries the solution; ACK and MON go to the configurator
            if frame[2] in CONTROL_CLASSES and len(self.control_frames) < MAX_CONTROL_FRAMES:
                self.control_frames.append(frame)
            return
        try:
            msg = UBXReader.parse(frame)
        except (UBXParseError, ValueError, KeyError, IndexError):  # unknown id or short payload
            self.bad_frames += 1
            return
        kind = msg.identity
        if kind == "NAV-PVT":
            self._pvt(msg, out)
        elif kind in ("NAV-POSLLH", "NAV-VELNED", "NAV-SOL", "NAV-DOP"):
            self._part(kind, msg, out)

    def _pvt(self, msg: Any, out: list[GpsFix]) -> None:
        self.ubx_seen = True
        out.extend(self.flush())
        fix_type = int(msg.fixType)
        ok = bool(msg.gnssFixOk) and fix_type in _NAV_FIX_TYPES
        carrier = int(getattr(msg, "carrSoln", 0))
        if not ok:
            quality = 0
        elif carrier == 2:
            quality = 4  # RTK fixed
        elif carrier == 1:
            quality = 5  # RTK float
        else:
            quality = 2 if msg.diffSoln else 1
        if msg.validTime:
            utc = msg.hour * 3600 + msg.min * 60 + msg.second + msg.nano * 1e-9
        else:
            utc = _utc_of_itow(int(msg.iTOW))
        out.append(GpsFix(
            utc_time_s=utc, lat_deg=float(msg.lat), lon_deg=float(msg.lon), alt_m=msg.hMSL / 1000.0,
            fix_quality=quality, num_sats=int(msg.numSV), hdop=None, speed_mps=msg.gSpeed / 1000.0,
            course_deg=float(msg.headMot) % 360.0, valid=ok,
        ))

    def _part(self, kind: str, msg: Any, out: list[GpsFix]) -> None:
        itow = int(msg.iTOW)
        if itow == self._emitted_itow:
            # A message of an epoch already emitted: the receiver sends more than we waited for.
            # Wait for it from the next epoch on; this one is not emitted twice.
            if self._expected is not None:
                self._expected.add(kind)
            return
        epoch = self._epoch
        if epoch is not None and epoch.itow_ms != itow:
            self._expected = set(epoch.seen)  # what one epoch of this receiver holds
            self._emit(epoch, out)
            epoch = None
        if epoch is None:
            epoch = self._epoch = _Epoch(itow)
        epoch.seen.add(kind)
        if kind == "NAV-POSLLH":
            self.ubx_seen = True
            epoch.lat_deg, epoch.lon_deg = float(msg.lat), float(msg.lon)
            epoch.alt_m = msg.hMSL / 1000.0
            epoch.hacc_m = msg.hAcc / 1000.0
        elif kind == "NAV-VELNED":
            epoch.speed_mps = msg.gSpeed / 100.0
            epoch.course_deg = float(msg.heading) % 360.0
        elif kind == "NAV-SOL":
            epoch.fix_type = int(msg.gpsFix)
            epoch.fix_ok = bool(msg.gpsfixOK)
            epoch.diff = bool(msg.diffSoln)
            epoch.num_sats = int(msg.numSV)
        else:  # NAV-DOP
            epoch.hdop = float(msg.hDOP)
        if self._expected is not None and self._expected <= epoch.seen:
            self._emit(epoch, out)

    def _emit(self, epoch: _Epoch, out: list[GpsFix]) -> None:
        self._epoch = None
        self._emitted_itow = epoch.itow_ms
        out.append(epoch.to_fix())
