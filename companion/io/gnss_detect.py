"""Sans-IO detector of a GNSS receiver on a serial port: is there a whole, checksum-valid UBX or NMEA frame?

This module owns the test the baud search (``companion.io.ublox_config``) applies to each baud: bytes
read at a wrong baud are garbage, and a receiver is taken as found at this baud only once one frame
passes its checksum, as ArduPilot's AP_GPS_UBLOX::_detect and AP_GPS_NMEA::_detect do. Byte by byte,
so a frame split across reads is still seen:

* UBX: 0xB5 0x62, class, id, a little-endian length up to ``MAX_UBX_PAYLOAD``, the payload, and the
  8-bit Fletcher checksum over class to payload.
* NMEA 0183: ``$``, 1 to ``MAX_NMEA_BODY`` printable characters (no ``$`` or ``*``), ``*``, the XOR of the
  body as two upper-case hex digits, then CR LF.

``feed`` returns which protocol completed a valid frame first (``FrameKind``), or None.
"""

from __future__ import annotations

import enum

__all__ = ["FrameKind", "GnssDetector"]

MAX_UBX_PAYLOAD = 1024
MAX_NMEA_BODY = 80  # 82 characters a sentence, "$" and CR LF included, less "*hh" ... generous by 3
_HEX = b"0123456789ABCDEF"


class FrameKind(enum.Enum):
    UBX = "UBX"
    NMEA = "NMEA"


class _Ubx:
    """AP_GPS_UBLOX::_detect's state machine."""

    def __init__(self) -> None:
        self.step = 0
        self.length = 0
        self.left = 0
        self.ck_a = self.ck_b = 0

    def _sum(self, byte: int) -> None:
        self.ck_a = (self.ck_a + byte) & 0xFF
        self.ck_b = (self.ck_b + self.ck_a) & 0xFF

    def feed(self, byte: int) -> bool:
        step = self.step
        if step == 0:
            self.step = 1 if byte == 0xB5 else 0
        elif step == 1:
            self.step = 2 if byte == 0x62 else (1 if byte == 0xB5 else 0)
        elif step in (2, 3):  # class, id
            if step == 2:
                self.ck_a = self.ck_b = 0
            self._sum(byte)
            self.step += 1
        elif step == 4:
            self._sum(byte)
            self.length = byte
            self.step = 5
        elif step == 5:
            self._sum(byte)
            self.length |= byte << 8
            if self.length > MAX_UBX_PAYLOAD:
                self.step = 0
            else:
                self.left = self.length
                self.step = 6 if self.length else 7
        elif step == 6:
            self._sum(byte)
            self.left -= 1
            if self.left == 0:
                self.step = 7
        elif step == 7:
            self.step = 8 if byte == self.ck_a else (1 if byte == 0xB5 else 0)
        else:
            self.step = 0
            if byte == self.ck_b:
                return True
            self.step = 1 if byte == 0xB5 else 0
        return False


class _Nmea:
    """AP_GPS_NMEA::_detect's test, with the CR LF that ends every sentence."""

    def __init__(self) -> None:
        self.step = 0  # 0 waiting for $, 1 body, 2 and 3 the checksum's digits, 4 CR, 5 LF
        self.xor = 0
        self.count = 0
        self.given = 0

    def feed(self, byte: int) -> bool:
        if byte == 0x24:  # "$" starts a sentence wherever it comes
            self.step, self.xor, self.count = 1, 0, 0
            return False
        step = self.step
        if step == 1:
            if byte == 0x2A:  # "*"
                self.step = 2 if self.count else 0
            elif 0x20 <= byte <= 0x7E and self.count < MAX_NMEA_BODY:
                self.xor ^= byte
                self.count += 1
            else:
                self.step = 0
        elif step in (2, 3):
            digit = _HEX.find(bytes((byte,)))
            if digit < 0:
                self.step = 0
            else:
                self.given = (self.given << 4 | digit) if step == 3 else digit
                self.step += 1
                if step == 3 and self.given != self.xor:
                    self.step = 0
        elif step == 4:
            self.step = 5 if byte == 0x0D else 0
        elif step == 5:
            self.step = 0
            return byte == 0x0A
        return False


class GnssDetector:
    """Feed it the port's bytes; it says when a valid UBX or NMEA frame completed. ``reset`` at a new baud.

    Counters: ``bytes_seen`` since the last reset.
    """

    def __init__(self) -> None:
        self._ubx = _Ubx()
        self._nmea = _Nmea()
        self.bytes_seen = 0

    def reset(self) -> None:
        """Forget any frame begun (the bytes after a baud change are another stream)."""
        self._ubx = _Ubx()
        self._nmea = _Nmea()
        self.bytes_seen = 0

    def feed(self, data: bytes) -> FrameKind | None:
        """The first valid frame these bytes complete (the rest is not looked at), or None."""
        ubx, nmea = self._ubx.feed, self._nmea.feed
        for i, byte in enumerate(data):
            if ubx(byte):
                self.bytes_seen += i + 1
                return FrameKind.UBX
            if nmea(byte):
                self.bytes_seen += i + 1
                return FrameKind.NMEA
        self.bytes_seen += len(data)
        return None
