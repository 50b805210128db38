"""Sans-IO configuration of a u-blox receiver at start, as ArduPilot's GPS_AUTO_CONFIG does.

This module owns what the companion asks of a u-blox receiver on its port, in which order, and how
it decides that each request took: ``UbloxConfigurator`` is fed the port's bytes (``on_bytes``, for the
baud search), the UBX frames the port delivered (``on_frame``) and the clock (``poll``) and returns the
bytes to write, the baud to set the port to, and typed events
(``ConfigEvent``) for the runtime to say. Messages are built and parsed by pyubx2.

The sequence:

0. **Find the baud** (``SEARCHING``; a UART whose baud the ``gps`` URL gives, as ArduPilot's
   AP_GPS::detect_instance does): listen at the URL's baud, then at each of ``SEARCH_BAUDS``
   (AP_GPS::_baudrates) from its second, round and round, ``BAUD_PROBE_S`` (GPS_BAUD_TIME_MS) each, until
   the bytes read there (``on_bytes``) hold a checksum-valid UBX or NMEA frame (``companion.io.gnss_detect``;
   at a wrong baud a UART reads garbage): ``FOUND`` at that baud. Nothing is written meanwhile (a factory
   u-blox sends NMEA every second on its own; ArduPilot sends its init blobs, we do not). Once every baud was
   listened to, ``NOT_FOUND`` is said once and ``receiver_missing`` holds (a pre-arm failure) until one is
   found. A receiver on its own USB port (no baud) or a link that is not a UART is not searched: detection
   begins once anything was heard (``WAITING``, ``heard``).
1. **Detect**: poll UBX-MON-VER; its hardware version gives the generation (ArduPilot and PX4 read
   the same field): ``00040005``/``00040007`` u-blox 5/6 (the NEO-6M: no NAV-PVT), ``00070000``
   u-blox 7, ``00080000`` M8, ``00190000`` F9 and M9, ``000A0000`` M10. Unanswered, the poll is
   repeated every ``ack_timeout_s`` ``detect_tries`` times, then said once (``NO_RECEIVER``) and
   repeated every ``redetect_s`` (a receiver powered later is still configured).
2. **Configure**, one request at a time, each answered by UBX-ACK-ACK or ACK-NAK for its class and
   id; without an answer in ``ack_timeout_s`` it is sent again, ``tries`` times in all, then
   reported (``NO_ANSWER``) and the next request follows. A NAK is reported (``NAK``) at once.

   * u-blox 5/6: CFG-MSG NAV-POSLLH, NAV-VELNED, NAV-SOL, NAV-DOP at every epoch (what
     ``companion.io.ubx`` merges into one fix), then the six default NMEA sentences off, CFG-SBAS
     (GPS_SBAS_MODE: 1 on with ranging and corrections, 0 off, 2 not sent), CFG-RATE GPS_RATE_MS
     (ArduPilot's name and default, 200 ms: 5 Hz).
   * u-blox 7 / M8: CFG-MSG NAV-PVT at every epoch, the NMEA sentences off, CFG-SBAS, CFG-RATE.
   * F9 / M9 / M10 (CFG-VALSET, RAM layer): CFG-MSGOUT-UBX_NAV_PVT on the port, the port's NMEA
     output off, on an F9 (RTK) CFG-<port>INPROT-RTCM3X on (corrections in), CFG-RATE-MEAS
     GPS_RATE_MS. SBAS is left as the receiver has it (its CFG-SIGNAL keys restart the GNSS engine).
   * Last, with GPS_SAVE_CFG 1: CFG-CFG saving the whole configuration to the receiver's battery-backed
     RAM and flash (ArduPilot's save), so a receiver powered without the companion keeps it.

   NMEA is turned off only once the UBX solution messages were acknowledged: a receiver that
   refuses them keeps sending the NMEA the companion also reads. The rate goes last: at 9600 baud
   the factory NMEA set at 5 Hz would overflow the receiver's output before it was turned off.
3. **Check the rate**: ArduPilot reads CFG-RATE back because a receiver may ACK a rate it does not
   apply; here the fixes that arrive (``on_fix``) are counted over ``RATE_CHECK_S`` from
   ``RATE_SETTLE_S`` after the rate was acknowledged, and fewer than 80 % of 5 Hz is said
   (``RATE_LOW``): a rate not applied, or a baud rate too slow for the messages.
4. **Again** (``restart``) when the receiver shows it lost its settings: NMEA arrives after it was
   turned off (a power cycle or brown-out of the receiver alone; its RAM settings are gone).

**The baud rate** (GPS_UBX_BAUD, ours; 0 by default: the receiver stays at the baud it was found at): a
receiver on UART1 found at another baud is moved to GPS_UBX_BAUD first, as ArduPilot moves its u-blox (to
230400, by its init blob): CFG-PRT on UART1 (8N1, UBX + NMEA + RTCM3 in, UBX + NMEA out) at the new baud; the
receiver answers ACK-ACK at the old one and then switches, and on that ACK the output says ``baud`` (the
runtime sets its port to it before writing anything else) and the rest follows at the new rate. An
unanswered or refused CFG-PRT is reported and the rest goes on at the old baud. A configured receiver that
then sends nothing for ``SILENCE_S`` (GPS_TIMEOUT_MS; it restarted at its own baud and is read as garbage, or
its cable came off) is said ``SILENT`` and searched for again from the URL's baud. The baud must carry the
solution at 5 Hz (the NEO-6M's set is 830 bytes a second, 86 % of 9600 baud; NAV-PVT 500): too slow shows
as ``RATE_LOW``.
Without GPS_SAVE_CFG the settings go to RAM only (VALSET layer RAM), so they are made again at every
start and a receiver set up by hand keeps its own saved configuration. ``enabled`` False
(GPS_AUTO_CONFIG 0) sends nothing at all and never changes the port's baud (receivers set up by hand).
"""

from __future__ import annotations

import enum
from dataclasses import dataclass

from pyubx2 import GET, POLL, SET, UBXMessage, UBXReader
from pyubx2.exceptions import UBXMessageError, UBXParseError, UBXTypeError

from companion.io.gnss_detect import FrameKind, GnssDetector

__all__ = [
    "ConfigEvent",
    "ConfigEventKind",
    "ConfigOutput",
    "ConfigState",
    "ConfigStep",
    "Generation",
    "ReceiverVersion",
    "SbasMode",
    "UbloxConfigurator",
    "UbxPort",
    "generation_of",
    "port_for_device",
]

UBX_SYNC = b"\xb5\x62"
CLASS_NAV, CLASS_ACK, CLASS_CFG, CLASS_MON, CLASS_NMEA = 0x01, 0x05, 0x06, 0x0A, 0xF0
ACK_NAK, ACK_ACK = 0x00, 0x01
MON_VER = 0x04
CFG_PRT, CFG_MSG, CFG_RATE, CFG_CFG, CFG_SBAS, CFG_VALSET = 0x00, 0x01, 0x08, 0x09, 0x16, 0x8A
NAV_POSLLH, NAV_SOL, NAV_PVT, NAV_VELNED, NAV_DOP = 0x02, 0x06, 0x07, 0x12, 0x04
#: The NMEA sentences a u-blox receiver sends by default (class 0xF0): GGA, GLL, GSA, GSV, RMC, VTG.
DEFAULT_NMEA = (("GGA", 0x00), ("GLL", 0x01), ("GSA", 0x02), ("GSV", 0x03), ("RMC", 0x04), ("VTG", 0x05))
RATE_MS = 200  # 5 Hz, ArduPilot's GPS_RATE_MS default
RATE_SETTLE_S = 2.0  # after the rate's ACK, before its fixes are counted
RATE_CHECK_S = 3.0  # fixes counted over this long
RATE_LOW_SHARE = 0.8  # fewer than this share of the rate's fixes is said
MAX_FRAME_BYTES = 8 + 1024
VALSET_LAYER_RAM = 1
#: ArduPilot's AP_GPS::_baudrates, in its order: after the port's own baud, the search goes on from the second.
SEARCH_BAUDS = (9600, 115200, 4800, 19200, 38400, 57600, 230400, 460800)
BAUD_PROBE_S = 1.2  # ArduPilot's GPS_BAUD_TIME_MS: how long each baud is listened to
SILENCE_S = 4.0  # ArduPilot's GPS_TIMEOUT_MS: configured, then nothing from the receiver this long: search again


class Generation(enum.Enum):
    """What the receiver understands, from MON-VER's hardware version."""

    U6 = 6
    """u-blox 5 and 6 (the NEO-6M): CFG-MSG, no NAV-PVT."""
    U7_M8 = 8
    """u-blox 7 and M8: CFG-MSG and NAV-PVT."""
    GEN9 = 9
    """F9, M9, M10: CFG-VALSET (u-blox 9 and later only)."""


class SbasMode(enum.IntEnum):
    """GPS_SBAS_MODE, ArduPilot's values."""

    DISABLED = 0
    ENABLED = 1
    NO_CHANGE = 2


class UbxPort(enum.Enum):
    """The receiver's port the companion is wired to (the CFG-VALSET keys name it)."""

    UART1 = "UART1"
    UART2 = "UART2"
    USB = "USB"


_HW_GENERATIONS = {"00040005": Generation.U6, "00040007": Generation.U6, "00070000": Generation.U7_M8,
                   "00080000": Generation.U7_M8, "00190000": Generation.GEN9, "000A0000": Generation.GEN9}


def generation_of(hw_version: str) -> Generation | None:
    """MON-VER's hwVersion -> the generation; None for one not known here (not configured)."""
    return _HW_GENERATIONS.get(hw_version.strip().upper())


@dataclass(frozen=True, slots=True)
class ReceiverVersion:
    """MON-VER's answer."""

    sw_version: str
    hw_version: str
    extensions: tuple[str, ...]
    generation: Generation | None

    @property
    def model(self) -> str:
        """'ZED-F9P' from a MOD= extension, else the generation's name."""
        for ext in self.extensions:
            if ext.startswith("MOD="):
                return ext[4:]
        names = {Generation.U6: "u-blox 6", Generation.U7_M8: "u-blox 7/M8", Generation.GEN9: "u-blox 9"}
        return names[self.generation] if self.generation is not None else f"u-blox HW {self.hw_version}"

    @property
    def takes_rtcm(self) -> bool:
        """An F9 (high-precision firmware): it takes RTCM3 corrections on its port."""
        return self.generation is Generation.GEN9 and any(
            "F9" in ext or "HPG" in ext for ext in self.extensions)


@dataclass(frozen=True, slots=True)
class ConfigStep:
    """One request: what it is (``what``, at most 20 characters, said in texts), its frame, and the
    class and id its ACK names."""

    what: str
    frame: bytes
    msg_class: int
    msg_id: int
    solution: bool = False
    """A UBX solution message: NMEA is turned off only when every one of these was acknowledged."""
    nmea_off: bool = False
    rate: bool = False
    """The measurement rate: its fixes are counted once acknowledged."""
    baud: int | None = None
    """CFG-PRT: the baud the receiver moves to once it acknowledged."""


class ConfigEventKind(enum.Enum):
    FOUND = "found"
    """The baud search heard a valid frame (``baud``, ``frame``)."""
    NOT_FOUND = "not_found"
    """Every baud of the search listened to, no valid frame: no receiver (a pre-arm failure until found)."""
    SILENT = "silent"
    """Configured, then silent for SILENCE_S (a power cycle back at its own baud, a cable): searched again."""
    DETECTED = "detected"
    NAK = "nak"
    NO_ANSWER = "no_answer"
    NO_RECEIVER = "no_receiver"
    UNKNOWN_RECEIVER = "unknown_receiver"
    CONFIGURED = "configured"
    RECEIVER_RESET = "receiver_reset"
    RATE_LOW = "rate_low"
    BAUD_CHANGED = "baud_changed"


@dataclass(frozen=True, slots=True)
class ConfigEvent:
    kind: ConfigEventKind
    what: str = ""
    """The step (NAK, NO_ANSWER)."""
    version: ReceiverVersion | None = None
    """DETECTED, UNKNOWN_RECEIVER, CONFIGURED."""
    failed: tuple[str, ...] = ()
    """CONFIGURED: the steps that did not take."""
    rate_hz: float | None = None
    """RATE_LOW: the fixes a second that came."""
    set_rate_hz: float = 1000.0 / RATE_MS
    """CONFIGURED, RATE_LOW: the rate asked for (GPS_RATE_MS)."""
    baud: int | None = None
    """BAUD_CHANGED: the port's new baud; FOUND: the baud the receiver was found at."""
    frame: FrameKind | None = None
    """FOUND: what was heard there."""


@dataclass(frozen=True, slots=True)
class ConfigOutput:
    send: bytes = b""
    events: tuple[ConfigEvent, ...] = ()
    baud: int | None = None
    """Set the port to this baud before writing ``send`` (the receiver moved)."""


class ConfigState(enum.Enum):
    OFF = "off"
    SEARCHING = "searching"
    """A UART: listening at one baud after the other (SEARCH_BAUDS) for a valid frame."""
    WAITING = "waiting"
    """Not a UART (the receiver's USB, an unknown baud): nothing heard from the receiver yet."""
    DETECTING = "detecting"
    CONFIGURING = "configuring"
    DONE = "done"
    NO_RECEIVER = "no_receiver"


def _cfg_msg(msg_class: int, msg_id: int, rate: int) -> bytes:
    # The 8-byte form: the rate on UART1 and USB (where a Pi meets a receiver), off on the others.
    return UBXMessage("CFG", "CFG-MSG", SET, msgClass=msg_class, msgID=msg_id, rateUART1=rate,
                      rateUSB=rate).serialize()


def _valset(*pairs: tuple[str, int]) -> bytes:
    return UBXMessage.config_set(VALSET_LAYER_RAM, 0, list(pairs)).serialize()


def _rate_what(rate_ms: int) -> str:
    return f"{1000.0 / rate_ms:g} Hz rate"


#: CFG-CFG: save every section (ArduPilot's SAVE_CFG_ALL) to battery-backed RAM and flash.
SAVE_CFG_FRAME = UBXMessage("CFG", "CFG-CFG", SET, saveMask=b"\xff\xff\x00\x00", clearMask=b"\x00\x00\x00\x00",
                            loadMask=b"\x00\x00\x00\x00", devBBR=1, devFlash=1).serialize()


def cfg_prt_frame(baud: int) -> bytes:
    """CFG-PRT for UART1: 8N1 at ``baud``, UBX, NMEA and RTCM3 in, UBX and NMEA out."""
    return UBXMessage("CFG", "CFG-PRT", SET, portID=1, charLen=3, parity=4, nStopBits=0, baudRate=baud, inUBX=1,
                      inNMEA=1, inRTCM3=1, outUBX=1, outNMEA=1).serialize()


def steps_for(version: ReceiverVersion, port: UbxPort = UbxPort.UART1, rate_ms: int = RATE_MS,
              sbas: SbasMode = SbasMode.ENABLED, save: bool = False,
              move_to_baud: int | None = None) -> tuple[ConfigStep, ...]:
    """The requests for this receiver, in order."""
    steps = _steps(version, port, rate_ms, sbas)
    if move_to_baud is not None and port is UbxPort.UART1:
        steps = (ConfigStep(f"{move_to_baud} baud", cfg_prt_frame(move_to_baud), CLASS_CFG, CFG_PRT,
                            baud=move_to_baud), *steps)
    if save:
        steps += (ConfigStep("save to flash", SAVE_CFG_FRAME, CLASS_CFG, CFG_CFG),)
    return steps


def _steps(version: ReceiverVersion, port: UbxPort, rate_ms: int, sbas: SbasMode) -> tuple[ConfigStep, ...]:
    gen = version.generation
    if gen is Generation.GEN9:
        p = port.value
        steps = [
            ConfigStep("NAV-PVT output", _valset((f"CFG_MSGOUT_UBX_NAV_PVT_{p}", 1)), CLASS_CFG, CFG_VALSET,
                       solution=True),
            ConfigStep("NMEA output off", _valset((f"CFG_{p}OUTPROT_NMEA", 0)), CLASS_CFG, CFG_VALSET,
                       nmea_off=True),
        ]
        if version.takes_rtcm:
            steps.append(ConfigStep("RTCM3 input", _valset((f"CFG_{p}INPROT_RTCM3X", 1)), CLASS_CFG, CFG_VALSET))
        steps.append(ConfigStep(_rate_what(rate_ms), _valset(("CFG_RATE_MEAS", rate_ms), ("CFG_RATE_NAV", 1)),
                                CLASS_CFG, CFG_VALSET, rate=True))
        return tuple(steps)
    if gen is Generation.U6:
        nav = (("NAV-POSLLH", NAV_POSLLH), ("NAV-VELNED", NAV_VELNED), ("NAV-SOL", NAV_SOL), ("NAV-DOP", NAV_DOP))
    else:
        nav = (("NAV-PVT", NAV_PVT),)
    steps = [ConfigStep(f"{name} output", _cfg_msg(CLASS_NAV, msg_id, 1), CLASS_CFG, CFG_MSG, solution=True)
             for name, msg_id in nav]
    steps += [ConfigStep(f"NMEA {name} off", _cfg_msg(CLASS_NMEA, msg_id, 0), CLASS_CFG, CFG_MSG, nmea_off=True)
              for name, msg_id in DEFAULT_NMEA]
    if sbas is SbasMode.ENABLED:
        steps.append(ConfigStep("SBAS on", UBXMessage("CFG", "CFG-SBAS", SET, enabled=1, range=1, diffCorr=1,
                                                      maxSBAS=3).serialize(), CLASS_CFG, CFG_SBAS))
    elif sbas is SbasMode.DISABLED:
        steps.append(ConfigStep("SBAS off", UBXMessage("CFG", "CFG-SBAS", SET, enabled=0, range=0, diffCorr=0,
                                                       maxSBAS=3).serialize(), CLASS_CFG, CFG_SBAS))
    steps.append(ConfigStep(_rate_what(rate_ms), UBXMessage("CFG", "CFG-RATE", SET, measRate=rate_ms, navRate=1,
                                                            timeRef=1).serialize(), CLASS_CFG, CFG_RATE, rate=True))
    return tuple(steps)


def port_for_device(device: str) -> UbxPort:
    """The receiver's port from the companion's device (its real path, symlinks resolved): a USB CDC-ACM
    device or a by-id name of u-blox's own USB is the receiver's USB port; anything else (the Pi's UART, a
    USB-serial adapter) is wired to its UART1."""
    return UbxPort.USB if "ttyACM" in device or "u-blox" in device.lower() else UbxPort.UART1


def _text(raw: object) -> str:
    data = raw if isinstance(raw, bytes) else b""
    return data.split(b"\x00", 1)[0].decode("ascii", "replace").strip()


def parse_version(msg: object) -> ReceiverVersion:
    """A parsed MON-VER (pyubx2) -> ``ReceiverVersion``."""
    hw = _text(getattr(msg, "hwVersion", b""))
    exts = tuple(_text(getattr(msg, name)) for name in sorted(vars(msg)) if name.startswith("extension"))
    return ReceiverVersion(_text(getattr(msg, "swVersion", b"")), hw, exts, generation_of(hw))


MON_VER_POLL = UBXMessage("MON", "MON-VER", POLL).serialize()


class UbloxConfigurator:
    """Find, detect and configure one u-blox receiver: ``poll(now)``, ``on_bytes(data, now)``, ``on_frame``.

    :param enabled: False (GPS_AUTO_CONFIG 0): nothing is ever sent and the baud never changes; state ``OFF``.
    :param port: the receiver's port the companion is on (CFG-VALSET keys name it).
    :param ack_timeout_s: how long each request waits for its ACK (or MON-VER for its answer).
    :param tries: sends of one request before it is reported unanswered.
    :param detect_tries: MON-VER polls before the receiver is said not to answer.
    :param redetect_s: after that, how often MON-VER is polled again.
    :param rate_ms: GPS_RATE_MS, the measurement period asked for.
    :param sbas: GPS_SBAS_MODE.
    :param save: GPS_SAVE_CFG 1: the configuration saved to the receiver's flash (CFG-CFG) at the end.
    :param port_baud: the baud the companion's port is opened at (the ``gps`` URL's), where the search
        begins; None: not a UART (nothing to search: detection waits for any byte, ``WAITING``).
    :param move_to_baud: GPS_UBX_BAUD: a receiver found at another baud is moved there (0: left where found).

    Counters: ``frames`` (UBX frames looked at), ``bad_frames`` (not a frame pyubx2 accepts), ``probes``
    (bauds listened to), ``searches`` (searches begun).
    """

    def __init__(self, enabled: bool = True, port: UbxPort = UbxPort.UART1, ack_timeout_s: float = 1.0,
                 tries: int = 3, detect_tries: int = 5, redetect_s: float = 10.0, rate_ms: int = RATE_MS,
                 sbas: SbasMode = SbasMode.ENABLED, save: bool = False, port_baud: int | None = None,
                 move_to_baud: int = 0) -> None:
        if not (ack_timeout_s > 0.0 and tries >= 1 and detect_tries >= 1 and redetect_s > 0.0):
            raise ValueError("ack_timeout_s and redetect_s must be > 0, tries and detect_tries >= 1")
        if not 25 <= rate_ms <= 1000:
            raise ValueError(f"rate_ms must be 25..1000: {rate_ms}")
        if port_baud is not None and port_baud <= 0:
            raise ValueError(f"port_baud must be positive: {port_baud}")
        self.rate_ms = rate_ms
        self.sbas = sbas
        self.save = save
        self.port_baud = port_baud
        self.move_to_baud = move_to_baud
        self.baud = port_baud  # the baud the port is at now
        self.enabled = enabled
        self.port = port
        self.ack_timeout_s = ack_timeout_s
        self.tries = tries
        self.detect_tries = detect_tries
        self.redetect_s = redetect_s
        self.version: ReceiverVersion | None = None
        self.steps: tuple[ConfigStep, ...] = ()
        self.acked: list[str] = []
        self.failed: list[str] = []
        self._index = 0
        self._sent = 0  # sends of the current request (or MON-VER polls)
        self._deadline_s = float("-inf")  # when the current request is due again; -inf: send at once
        self.frames = 0
        self.bad_frames = 0
        self.restarts = 0
        self._rate_check_s: float | None = None  # when the fixes' count began (the rate was acknowledged)
        self._rate_fixes = 0
        self.measured_rate_hz: float | None = None
        self._detector = GnssDetector()
        self._probe_end_s: float | None = None  # when the baud listened to now is given up; None: not begun
        self._probes_this_search = 0
        self._next_search_index = 1  # ArduPilot's: the port's baud first, then the list from its second
        self.probes = 0
        self.searches = 0
        self.found_baud: int | None = None
        self.receiver_missing = False
        """Every baud was listened to and nothing valid heard (cleared when found): a pre-arm failure."""
        self._last_heard_s: float | None = None  # a fix, an ACK or MON-VER: the receiver is there
        self.state = ConfigState.OFF
        if enabled:
            self.state = ConfigState.SEARCHING if self.searches_bauds else ConfigState.WAITING
            self.searches = int(self.searches_bauds)

    @property
    def searches_bauds(self) -> bool:
        """A UART at a known baud: the receiver's baud is searched (its own USB port has none)."""
        return self.enabled and self.port_baud is not None and self.port is not UbxPort.USB

    @property
    def nmea_off(self) -> bool:
        """Configured with its NMEA output off (every NMEA-off request acknowledged)."""
        offs = [s.what for s in self.steps if s.nmea_off]
        return self.state is ConfigState.DONE and bool(offs) and all(w in self.acked for w in offs)

    def restart(self, now_s: float) -> ConfigOutput:
        """The receiver lost its settings (NMEA again after ``nmea_off``): detect and configure it again."""
        if self.state is ConfigState.OFF:
            return ConfigOutput()
        self.restarts += 1
        self._forget()
        self.state = ConfigState.DETECTING
        out = self.poll(now_s)
        return ConfigOutput(out.send, (ConfigEvent(ConfigEventKind.RECEIVER_RESET), *out.events))

    @property
    def current(self) -> ConfigStep | None:
        if self.state is not ConfigState.CONFIGURING or self._index >= len(self.steps):
            return None
        return self.steps[self._index]

    # ----- inputs -----------------------------------------------------------------------------
    def heard(self) -> None:
        """The receiver sent something: detection may begin (at the next ``poll``). Searching, only a valid
        frame counts (``on_bytes``)."""
        if self.state is ConfigState.WAITING:
            self.state = ConfigState.DETECTING

    def on_bytes(self, data: bytes, now_s: float) -> ConfigOutput:
        """Bytes read from the port, at ``baud``: searching, a valid UBX or NMEA frame in them finds the
        receiver here (and MON-VER is asked at once); waiting, any byte is the receiver heard."""
        if not data:
            return ConfigOutput()
        if self.state is ConfigState.WAITING:
            self.heard()
            return ConfigOutput()
        if self.state is not ConfigState.SEARCHING:
            return ConfigOutput()
        kind = self._detector.feed(data)
        if kind is None:
            return ConfigOutput()
        self.found_baud = self.baud
        self.receiver_missing = False
        self._last_heard_s = now_s
        self._probe_end_s = None
        self.state = ConfigState.DETECTING
        self._sent = 0
        self._deadline_s = float("-inf")
        out = self.poll(now_s)
        return ConfigOutput(out.send, (ConfigEvent(ConfigEventKind.FOUND, baud=self.baud, frame=kind),
                                       *out.events), out.baud)

    def on_fix(self, now_s: float) -> None:
        """A fix arrived from the receiver (counted to check the rate it was given)."""
        self._last_heard_s = now_s
        start = self._rate_check_s
        if start is not None and start <= now_s < start + RATE_CHECK_S:
            self._rate_fixes += 1

    def poll(self, now_s: float) -> ConfigOutput:
        """What is due at ``now_s``: the next baud, a first request, a repeat after a timeout, the next step,
        the rate's check, a search again after a configured receiver fell silent."""
        if self.state is ConfigState.SEARCHING:
            return self._search(now_s)
        if self.state in (ConfigState.DONE, ConfigState.NO_RECEIVER) and self.searches_bauds and \
                self._last_heard_s is not None and now_s - self._last_heard_s > SILENCE_S:
            self._forget()
            self._begin_search()
            out = self._search(now_s)
            return ConfigOutput(out.send, (ConfigEvent(ConfigEventKind.SILENT, version=self.version), *out.events),
                                out.baud)
        start = self._rate_check_s
        if start is not None and now_s >= start + RATE_CHECK_S:
            self._rate_check_s = None
            self.measured_rate_hz = self._rate_fixes / RATE_CHECK_S
            if self.measured_rate_hz < RATE_LOW_SHARE * 1000.0 / self.rate_ms:
                return ConfigOutput(events=(ConfigEvent(ConfigEventKind.RATE_LOW, _rate_what(self.rate_ms),
                                                        self.version, rate_hz=self.measured_rate_hz,
                                                        set_rate_hz=1000.0 / self.rate_ms),))
        if self.state in (ConfigState.OFF, ConfigState.WAITING, ConfigState.DONE) or now_s < self._deadline_s:
            return ConfigOutput()
        if self.state in (ConfigState.DETECTING, ConfigState.NO_RECEIVER):
            events: tuple[ConfigEvent, ...] = ()
            if self.state is ConfigState.DETECTING and self._sent >= self.detect_tries:
                self.state = ConfigState.NO_RECEIVER
                events = (ConfigEvent(ConfigEventKind.NO_RECEIVER, "MON-VER"),)
            self._sent += 1
            wait = self.ack_timeout_s if self.state is ConfigState.DETECTING else self.redetect_s
            self._deadline_s = now_s + wait
            return ConfigOutput(MON_VER_POLL, events)
        step = self.current
        assert step is not None
        if self._sent >= self.tries:
            self.failed.append(step.what)
            return self._advance(now_s, (ConfigEvent(ConfigEventKind.NO_ANSWER, step.what),))
        self._sent += 1
        self._deadline_s = now_s + self.ack_timeout_s
        return ConfigOutput(step.frame)

    def on_frame(self, frame: bytes, now_s: float) -> ConfigOutput:
        """A UBX frame from the port (sync to checksum). ACKs and MON-VER are used; others ignored."""
        if self.state is ConfigState.OFF or len(frame) < 8 or frame[:2] != UBX_SYNC:
            return ConfigOutput()
        cls, mid = frame[2], frame[3]
        if not ((cls == CLASS_ACK and mid in (ACK_ACK, ACK_NAK)) or (cls == CLASS_MON and mid == MON_VER)):
            return ConfigOutput()
        self.frames += 1
        if len(frame) > MAX_FRAME_BYTES:
            self.bad_frames += 1
            return ConfigOutput()
        try:
            msg = UBXReader.parse(frame, msgmode=GET)
        except (UBXParseError, UBXMessageError, UBXTypeError, ValueError, KeyError, IndexError, TypeError):
            self.bad_frames += 1
            return ConfigOutput()
        self._last_heard_s = now_s
        if cls == CLASS_MON:
            return self._on_version(parse_version(msg), now_s)
        return self._on_ack(mid == ACK_ACK, frame, now_s)

    # ----- private ----------------------------------------------------------------------------
    def _forget(self) -> None:
        """What was learnt of the receiver and asked of it: gone (it is detected again)."""
        self.version = None
        self.steps = ()
        self.acked.clear()
        self.failed.clear()
        self._index = self._sent = 0
        self._deadline_s = float("-inf")
        self._rate_check_s = None

    def _begin_search(self) -> None:
        self.state = ConfigState.SEARCHING
        self.searches += 1
        self._probe_end_s = None
        self._probes_this_search = 0
        self._next_search_index = 1

    def _search(self, now_s: float) -> ConfigOutput:
        """Listen at the port's baud first, then at each of SEARCH_BAUDS in turn, BAUD_PROBE_S each; once
        all were listened to without a valid frame, say so (once) and go on round them."""
        if self._probe_end_s is None:  # the search begins at the URL's baud
            self._probe_end_s = now_s + BAUD_PROBE_S
            self._probes_this_search = 1
            self.probes += 1
            self._detector.reset()
            if self.baud != self.port_baud:
                self.baud = self.port_baud
                return ConfigOutput(baud=self.baud)
            return ConfigOutput()
        if now_s < self._probe_end_s:
            return ConfigOutput()
        events: tuple[ConfigEvent, ...] = ()
        if self._probes_this_search == len(SEARCH_BAUDS) + 1 and not self.receiver_missing:
            self.receiver_missing = True  # the URL's baud and every one of the list: nothing there
            events = (ConfigEvent(ConfigEventKind.NOT_FOUND),)
        self.baud = SEARCH_BAUDS[self._next_search_index]
        self._next_search_index = (self._next_search_index + 1) % len(SEARCH_BAUDS)
        self._probes_this_search += 1
        self.probes += 1
        self._probe_end_s = now_s + BAUD_PROBE_S
        self._detector.reset()
        return ConfigOutput(events=events, baud=self.baud)

    def _on_version(self, version: ReceiverVersion, now_s: float) -> ConfigOutput:
        if self.state not in (ConfigState.DETECTING, ConfigState.NO_RECEIVER):
            return ConfigOutput()  # an answer to a repeated poll: already detected
        self.version = version
        if version.generation is None:
            self.state = ConfigState.DONE
            return ConfigOutput(events=(ConfigEvent(ConfigEventKind.UNKNOWN_RECEIVER, version=version),))
        move = self.move_to_baud if self._moves_from(self.baud) else None
        self.steps = steps_for(version, self.port, self.rate_ms, self.sbas, self.save, move)
        self.state = ConfigState.CONFIGURING
        self._index = 0
        self._sent = 0
        self._deadline_s = float("-inf")
        out = self.poll(now_s)
        return ConfigOutput(out.send, (ConfigEvent(ConfigEventKind.DETECTED, version=version), *out.events))

    def _on_ack(self, acked: bool, frame: bytes, now_s: float) -> ConfigOutput:
        step = self.current
        # ACK payload: the class and id of the request it answers (frame bytes 6 and 7).
        if step is None or self._sent == 0 or len(frame) < 10 or (frame[6], frame[7]) != (step.msg_class, step.msg_id):
            return ConfigOutput()
        if acked:
            self.acked.append(step.what)
            if step.rate:
                self._rate_check_s, self._rate_fixes = now_s + RATE_SETTLE_S, 0
            if step.baud is not None:  # acknowledged at the old baud; it has switched: follow it
                self.baud = step.baud
                out = self._advance(now_s, (ConfigEvent(ConfigEventKind.BAUD_CHANGED, step.what, self.version,
                                                        baud=step.baud),))
                return ConfigOutput(out.send, out.events, baud=step.baud)
            return self._advance(now_s, ())
        self.failed.append(step.what)
        return self._advance(now_s, (ConfigEvent(ConfigEventKind.NAK, step.what),))

    def _moves_from(self, baud: int | None) -> bool:
        """A receiver at ``baud`` is to be moved to GPS_UBX_BAUD (on UART1, at a known other baud)."""
        return self.port is UbxPort.UART1 and baud is not None and self.move_to_baud > 0 and \
            baud != self.move_to_baud

    def _advance(self, now_s: float, events: tuple[ConfigEvent, ...]) -> ConfigOutput:
        self._index += 1
        self._sent = 0
        self._deadline_s = float("-inf")
        solution_failed = any(s.solution and s.what in self.failed for s in self.steps)
        while self._index < len(self.steps) and solution_failed and self.steps[self._index].nmea_off:
            self._index += 1  # keep the NMEA: the UBX solution did not take
        if self._index >= len(self.steps):
            self.state = ConfigState.DONE
            done = ConfigEvent(ConfigEventKind.CONFIGURED, version=self.version, failed=tuple(self.failed),
                               set_rate_hz=1000.0 / self.rate_ms)
            return ConfigOutput(events=(*events, done))
        out = self.poll(now_s)
        return ConfigOutput(out.send, (*events, *out.events))
