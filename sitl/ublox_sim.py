"""The simulated u-blox receiver's configuration: what it answers to UBX on its port, and what it then sends.

This module owns the configuration state of a simulated receiver (``sitl.gps.GpsReceiver`` asks it
which messages to send and at what rate) and its answers to the UBX the companion writes, as the
real parts answer:

* MON-VER polled: the model's software and hardware versions and extensions (``NEO_6M``:
  ``7.03 (45969)``, HW ``00040007``; ``NEO_M8N``: ``ROM CORE 3.01 (107888)``, HW ``00080000``;
  ``ZED_F9P``: HW ``00190000``, ``MOD=ZED-F9P``).
* CFG-MSG (3- or 8-byte form; 2 bytes is a poll, answered with the rates): ACK-ACK for a message
  the model has, ACK-NAK for one it has not (NAV-PVT on the NEO-6M, NAV-SOL on the F9P).
* CFG-RATE: ACK-ACK within the model's range (the NEO-6M 200-1000 ms, 5 Hz at most; the F9P
  50-1000 ms), else NAK. CFG-SBAS: the NEO-6M only.
* CFG-VALSET: ACK-NAK on the NEO-6M (u-blox 9 and later only); on the F9P ACK-ACK for the keys
  pyubx2 knows (the rate, NAV-PVT, NMEA output and RTCM3 input of UART1 take effect, other keys
  are taken without effect), NAK for a frame it cannot decode.
* CFG-CFG with a save mask and battery-backed RAM or flash among its devices: ACK-ACK, and the settings
  as they are then are what a power cycle comes back to (``after_power_cycle``); without a save, the
  factory defaults.
* CFG-PRT for UART1 (20 bytes) with a standard baud (4800 to 921600): ACK-ACK, sent at the old baud, and
  then UART1 runs at the new one (``baud``; while the companion's port is at another baud, when the rig
  sets ``GpsReceiver.line_baud``, each end reads the other's bytes as a UART at the wrong baud does:
  ``sitl.uart_wire``). Other ports: ACK
  without effect; another baud: NAK. A power cycle comes back at the saved or factory baud.
* Anything else of class CFG: ACK-NAK. Other classes: no answer.

A receiver starts at its factory defaults (``factory=True``: 1 Hz, the six NMEA sentences on, no
UBX output; the F9P also takes RTCM3 in, as shipped) or "set up by hand" as the simulator's
options say (its rate, NMEA or UBX). ``UbxSplitter`` cuts UBX frames out of the port's input and
hands the rest (RTCM3) on, as the receiver's protocol demultiplexer does.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

from pyubx2 import GET, SET, UBXMessage, UBXReader
from pyubx2.exceptions import UBXMessageError, UBXParseError, UBXTypeError

__all__ = ["GPS_STARTS", "NEO_6M", "NEO_M8N", "ZED_F9P", "SimUbloxConfig", "UbloxIdentity", "UbxSplitter", "ublox_for",
           "ubx_epoch"]

UBX_SYNC = b"\xb5\x62"
RTCM_PREAMBLE = 0xD3
MAX_UBX_PAYLOAD = 1024
CLASS_NAV, CLASS_ACK, CLASS_CFG, CLASS_MON, CLASS_NMEA = 0x01, 0x05, 0x06, 0x0A, 0xF0
NAV_POSLLH, NAV_SOL, NAV_PVT, NAV_VELNED, NAV_DOP = 0x02, 0x06, 0x07, 0x12, 0x04
NMEA_IDS = {"GGA": 0x00, "GLL": 0x01, "GSA": 0x02, "GSV": 0x03, "RMC": 0x04, "VTG": 0x05}
_FIXED_LENGTHS = {0x00: 20, 0x08: 6, 0x16: 8}  # CFG-PRT, CFG-RATE, CFG-SBAS: another length is refused
STANDARD_BAUDS = frozenset({4800, 9600, 19200, 38400, 57600, 115200, 230400, 460800, 921600})
_PARSE_ERRORS = (UBXParseError, UBXMessageError, UBXTypeError, ValueError, KeyError, IndexError, TypeError,
                 AttributeError)


@dataclass(frozen=True, slots=True)
class UbloxIdentity:
    """One receiver model: MON-VER's strings and what it supports."""

    name: str
    sw_version: str
    hw_version: str
    extensions: tuple[str, ...]
    nav_messages: frozenset[int]
    valset: bool
    """CFG-VALSET (u-blox 9 and later)."""
    sbas_msg: bool
    """CFG-SBAS (u-blox 6-8)."""
    min_rate_ms: int
    rtcm_in_default: bool
    ignores_rate: bool = False
    """A quirk for tests: CFG-RATE acknowledged and not applied (why ArduPilot reads the rate back)."""
    factory_baud: int = 9600
    """UART1's baud as shipped (the NEO-6M 9600, the ZED-F9P 38400)."""


NEO_6M = UbloxIdentity("neo-6m", "7.03 (45969)", "00040007", ("PROTVER 14.00",),
                       frozenset({NAV_POSLLH, NAV_SOL, NAV_VELNED, NAV_DOP}), valset=False, sbas_msg=True,
                       min_rate_ms=200, rtcm_in_default=False)
#: A NEO-M8N (u-blox 8, protocol 18): NAV-PVT and CFG-MSG, no CFG-VALSET; 10 Hz with concurrent GNSS.
NEO_M8N = UbloxIdentity("neo-m8n", "ROM CORE 3.01 (107888)", "00080000",
                        ("FWVER=SPG 3.01", "PROTVER=18.00", "GPS;GLO;GAL;BDS", "SBAS;IMES;QZSS"),
                        frozenset({NAV_POSLLH, NAV_SOL, NAV_PVT, NAV_VELNED, NAV_DOP}), valset=False, sbas_msg=True,
                        min_rate_ms=100, rtcm_in_default=False)
ZED_F9P = UbloxIdentity("zed-f9p", "EXT CORE 1.00 (0fa0ae)", "00190000",
                        ("ROM BASE 0x118B2060", "FWVER=HPG 1.32", "PROTVER=27.31", "MOD=ZED-F9P",
                         "GPS;GLO;GAL;BDS", "SBAS;QZSS"),
                        frozenset({NAV_POSLLH, NAV_PVT, NAV_VELNED, NAV_DOP}), valset=True,
                        sbas_msg=False, min_rate_ms=50, rtcm_in_default=True, factory_baud=38400)


GPS_STARTS = ("by-hand", "factory")


def ublox_for(gps_model: str, gps_start: str) -> UbloxIdentity | None:
    """The u-blox a simulator's ``--gps-start factory`` receiver is (the ZED-F9P for ``rtk``, else a NEO-6M);
    None for ``by-hand``: the receiver as the options set it, hearing no UBX."""
    if gps_start not in GPS_STARTS:
        raise ValueError(f"unknown GPS start {gps_start!r}: choose one of {', '.join(GPS_STARTS)}")
    if gps_start == "by-hand":
        return None
    return ZED_F9P if gps_model == "rtk" else NEO_6M


def _pad(text: str, n: int) -> bytes:
    return text.encode("ascii")[:n].ljust(n, b"\x00")


def _ack(acked: bool, cls: int, mid: int) -> bytes:
    return UBXMessage("ACK", "ACK-ACK" if acked else "ACK-NAK", GET, clsID=cls, msgID=mid).serialize()


@dataclass
class SimUbloxConfig:
    """The receiver's current settings and its answers to configuration (``handle``)."""

    identity: UbloxIdentity
    rate_ms: int = 1000
    nmea_out: set[str] = field(default_factory=lambda: set(NMEA_IDS))
    ubx_out: set[int] = field(default_factory=set)
    sbas: bool = True
    rtcm_in: bool = False
    acks: int = 0
    naks: int = 0
    changes: int = 0
    """Settings changed by configuration (the receiver reschedules its epochs when the rate changes)."""
    baud: int = 9600
    """UART1's baud now."""
    pending_baud: int | None = None
    """A CFG-PRT acknowledged: the baud UART1 switches to once that ACK is sent."""
    saved: tuple[int, frozenset[str], frozenset[int], bool, bool, int] | None = None
    """What CFG-CFG saved (rate, NMEA, UBX, SBAS, RTCM3 in); None: nothing, a power cycle restores the factory's."""
    saves: int = 0

    @classmethod
    def factory(cls, identity: UbloxIdentity) -> SimUbloxConfig:
        return cls(identity, rtcm_in=identity.rtcm_in_default, baud=identity.factory_baud)

    @classmethod
    def by_hand(cls, identity: UbloxIdentity, rate_hz: float, protocol: str) -> SimUbloxConfig:
        """Set up by hand as the simulator's options say: the rate, and NMEA (RMC, GGA) or UBX only."""
        if protocol == "ubx":
            nav = {NAV_PVT} if NAV_PVT in identity.nav_messages else {NAV_POSLLH, NAV_VELNED, NAV_SOL, NAV_DOP}
            return cls(identity, round(1000 / rate_hz), set(), nav, rtcm_in=identity.rtcm_in_default)
        return cls(identity, round(1000 / rate_hz), {"RMC", "GGA"}, set(), rtcm_in=identity.rtcm_in_default)

    @property
    def rate_hz(self) -> float:
        return 1000.0 / self.rate_ms

    def after_power_cycle(self) -> SimUbloxConfig:
        """The configuration after the receiver lost power: what was saved to flash, else the factory's."""
        if self.saved is None:
            return SimUbloxConfig.factory(self.identity)
        rate_ms, nmea, ubx, sbas, rtcm_in, baud = self.saved
        return SimUbloxConfig(self.identity, rate_ms, set(nmea), set(ubx), sbas, rtcm_in, baud=baud,
                              saved=self.saved)

    def handle(self, frame: bytes) -> bytes:
        """One checksum-valid UBX frame from the port -> the receiver's answer (b"" for none)."""
        cls, mid, length = frame[2], frame[3], frame[4] | (frame[5] << 8)
        if cls == CLASS_MON and mid == 0x04 and length == 0:
            return self._version()
        if cls != CLASS_CFG:
            return b""
        payload = frame[6:-2]
        if mid == 0x01:  # CFG-MSG, by its length (pyubx2 reads every length as the 8-byte form)
            if length == 2:
                return self._msg_poll(payload[0], payload[1])
            if length in (3, 8):  # the rate on this port; the 8-byte form's second rate is UART1's
                return self._answer(self._set_msg(payload[0], payload[1], payload[2 if length == 3 else 3]),
                                    cls, mid)
            return self._answer(False, cls, mid)
        if _FIXED_LENGTHS.get(mid, length) != length:
            return self._answer(False, cls, mid)
        try:
            msg = UBXReader.parse(frame, msgmode=SET)
        except _PARSE_ERRORS:
            return self._answer(False, cls, mid)
        try:
            ok = self._apply(msg)
        except _PARSE_ERRORS:  # a payload of the wrong length decodes without its fields
            ok = False
        return self._answer(ok, cls, mid)

    def _apply(self, msg: object) -> bool:
        ident = self.identity
        name = getattr(msg, "identity", "")
        if name == "CFG-RATE":
            if not (ident.min_rate_ms <= int(msg.measRate) <= 1000 and int(msg.navRate) == 1):
                return False
            if not ident.ignores_rate:
                self._set_rate(int(msg.measRate))
            return True
        if name == "CFG-SBAS":
            if ident.sbas_msg:
                self.sbas = bool(msg.enabled)
            return ident.sbas_msg
        if name == "CFG-VALSET":
            return ident.valset and self._valset(msg)
        if name == "CFG-PRT":
            if int(msg.portID) != 1:
                return True  # another port: taken, nothing here changes
            if int(msg.baudRate) not in STANDARD_BAUDS:
                return False
            if int(msg.baudRate) != self.baud:
                self.pending_baud = int(msg.baudRate)
                self.changes += 1
            return True
        if name == "CFG-CFG":
            if bytes(msg.saveMask) != b"\x00\x00\x00\x00" and (msg.devBBR or msg.devFlash):
                self.saved = (self.rate_ms, frozenset(self.nmea_out), frozenset(self.ubx_out), self.sbas, self.rtcm_in,
                              self.pending_baud or self.baud)
                self.saves += 1
            return True
        return False

    # ----- private ----------------------------------------------------------------------------
    def _answer(self, ok: bool, cls: int, mid: int) -> bytes:
        if ok:
            self.acks += 1
        else:
            self.naks += 1
        return _ack(ok, cls, mid)

    def _version(self) -> bytes:
        ident = self.identity
        payload = _pad(ident.sw_version, 30) + _pad(ident.hw_version, 10) + b"".join(
            _pad(ext, 30) for ext in ident.extensions)
        return UBXMessage("MON", "MON-VER", GET, payload=payload).serialize()

    def _msg_poll(self, cls: int, mid: int) -> bytes:
        rate = self._rate(cls, mid)
        if rate is None:
            return self._answer(False, CLASS_CFG, 0x01)
        return UBXMessage("CFG", "CFG-MSG", GET, msgClass=cls, msgID=mid, rateUART1=rate).serialize()

    def _rate(self, cls: int, mid: int) -> int | None:
        if cls == CLASS_NAV and mid in self.identity.nav_messages:
            return int(mid in self.ubx_out)
        names = {v: k for k, v in NMEA_IDS.items()}
        if cls == CLASS_NMEA and mid in names:
            return int(names[mid] in self.nmea_out)
        return None

    def _set_msg(self, cls: int, mid: int, rate: int) -> bool:
        if self._rate(cls, mid) is None:
            return False  # a message this model does not have
        if cls == CLASS_NAV:
            self._toggle(self.ubx_out, mid, rate > 0)
        else:
            name = next(k for k, v in NMEA_IDS.items() if v == mid)
            self._toggle(self.nmea_out, name, rate > 0)
        return True

    def _toggle(self, out: set, item: object, on: bool) -> None:
        if (item in out) != on:
            self.changes += 1
            (out.add if on else out.discard)(item)

    def _set_rate(self, rate_ms: int) -> None:
        if rate_ms != self.rate_ms:
            self.rate_ms = rate_ms
            self.changes += 1

    def _valset(self, msg: object) -> bool:
        for key, value in vars(msg).items():
            if not key.startswith("CFG_"):
                continue
            if key == "CFG_RATE_MEAS":
                if not self.identity.min_rate_ms <= int(value) <= 1000:
                    return False
                self._set_rate(int(value))
            elif key == "CFG_MSGOUT_UBX_NAV_PVT_UART1":
                self._toggle(self.ubx_out, NAV_PVT, int(value) > 0)
            elif key == "CFG_UART1OUTPROT_NMEA":
                for name in NMEA_IDS:
                    self._toggle(self.nmea_out, name, bool(value))
            elif key == "CFG_UART1INPROT_RTCM3X" and self.rtcm_in != bool(value):
                self.rtcm_in = bool(value)
                self.changes += 1
        return True


def ubx_epoch(messages: set[int], itow_ms: int, pos_deg: tuple[float, float] | None, alt_m: float,
              vel_e_mps: float, vel_n_mps: float, num_sats: int, hdop: float, quality: int) -> bytes:
    """The UBX navigation messages of one epoch that are switched on, in the order a u-blox sends them.

    ``pos_deg`` None is an epoch without a fix; ``quality`` is the GGA quality (2 SBAS/DGPS, 4 RTK
    fixed, 5 RTK float), which gives diffSoln and NAV-PVT's carrSoln."""
    fix = pos_deg is not None
    lat, lon = pos_deg if fix else (0.0, 0.0)
    speed_mps = math.hypot(vel_e_mps, vel_n_mps)
    heading_deg = math.degrees(math.atan2(vel_e_mps, vel_n_mps)) % 360.0 if fix else 0.0
    hacc_mm = round(hdop * 2500) if fix else 4_294_967
    diff = int(fix and quality in (2, 4, 5))
    carr = {4: 2, 5: 1}.get(quality, 0) if fix else 0
    out = []
    if NAV_PVT in messages:
        out.append(UBXMessage("NAV", "NAV-PVT", GET, iTOW=itow_ms, fixType=3 if fix else 0, gnssFixOk=int(fix),
                              diffSoln=diff, carrSoln=carr, numSV=num_sats, lon=lon, lat=lat,
                              height=round(alt_m * 1000), hMSL=round(alt_m * 1000), hAcc=hacc_mm, vAcc=hacc_mm * 2,
                              velN=round(vel_n_mps * 1000), velE=round(vel_e_mps * 1000),
                              gSpeed=round(speed_mps * 1000), headMot=heading_deg, sAcc=100, headAcc=1.0,
                              pDOP=min(99.99, hdop * 1.6)))
    if NAV_SOL in messages:
        out.append(UBXMessage("NAV", "NAV-SOL", GET, iTOW=itow_ms, gpsFix=3 if fix else 0, gpsfixOK=int(fix),
                              diffSoln=diff, numSV=num_sats, pDOP=min(99.99, hdop * 1.6)))
    if NAV_POSLLH in messages:
        out.append(UBXMessage("NAV", "NAV-POSLLH", GET, iTOW=itow_ms, lon=lon, lat=lat, height=round(alt_m * 1000),
                              hMSL=round(alt_m * 1000), hAcc=hacc_mm, vAcc=hacc_mm * 2))
    if NAV_VELNED in messages:
        out.append(UBXMessage("NAV", "NAV-VELNED", GET, iTOW=itow_ms, velN=round(vel_n_mps * 100),
                              velE=round(vel_e_mps * 100), velD=0, speed=round(speed_mps * 100),
                              gSpeed=round(speed_mps * 100), heading=heading_deg, sAcc=10, cAcc=1.0))
    if NAV_DOP in messages:
        out.append(UBXMessage("NAV", "NAV-DOP", GET, iTOW=itow_ms, hDOP=min(99.99, hdop), pDOP=min(99.99, hdop * 1.6)))
    return b"".join(m.serialize() for m in out)


def _ubx_checksum(body: bytes) -> bytes:
    ck_a = ck_b = 0
    for byte in body:
        ck_a = (ck_a + byte) & 0xFF
        ck_b = (ck_b + ck_a) & 0xFF
    return bytes((ck_a, ck_b))


class UbxSplitter:
    """The receiver's input demultiplexer: ``feed(data) -> (ubx_frames, other_bytes)``.

    UBX frames (checksum-valid) are cut out; RTCM3 frames (0xD3, 10-bit length) and any other bytes
    are passed on whole, in order, so the RTCM3 framer downstream sees exactly what is not UBX.
    A partial frame at the end is held for the next call.
    """

    def __init__(self) -> None:
        self._buf = bytearray()
        self.ubx_frames = 0
        self.bad_ubx = 0

    def feed(self, data: bytes) -> tuple[list[bytes], bytes]:
        buf = self._buf
        buf += data
        frames: list[bytes] = []
        other = bytearray()
        i = 0
        n = len(buf)
        while i < n:
            b = buf[i]
            if b == UBX_SYNC[0]:
                if i + 1 >= n:
                    break  # the second sync byte may come next
                if buf[i + 1] != UBX_SYNC[1]:
                    other.append(b)
                    i += 1
                    continue
                if i + 6 > n:
                    break
                length = buf[i + 4] | (buf[i + 5] << 8)
                if length > MAX_UBX_PAYLOAD:
                    self.bad_ubx += 1
                    other.append(b)
                    i += 1
                    continue
                end = i + 8 + length
                if end > n:
                    break
                frame = bytes(buf[i:end])
                if _ubx_checksum(frame[2:-2]) != frame[-2:]:
                    self.bad_ubx += 1
                    other.append(b)
                    i += 1
                    continue
                frames.append(frame)
                self.ubx_frames += 1
                i = end
            elif b == RTCM_PREAMBLE:
                if i + 3 > n:
                    break
                end = i + 3 + (((buf[i + 1] & 0x03) << 8) | buf[i + 2]) + 3
                if end > n:
                    break
                other += buf[i:end]  # the RTCM3 framer checks its CRC
                i = end
            else:
                other.append(b)
                i += 1
        del buf[:i]
        return frames, bytes(other)
