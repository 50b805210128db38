"""Simulated GPS receivers: seeded error models and the NMEA (or UBX) byte stream a real receiver would send.

This module owns the GPS models of the simulator (``GPS_MODELS``: "neo6m", "neo6m-sbas", "rtk",
"perfect"), the NMEA RMC/GGA formatting, and ``GpsReceiver``, which the lockstep loop steps with the
true rover state and which returns the bytes due on the receiver's serial line at that time.

Error model, per horizontal axis (east, north), in metres:

* white noise of ``white_sigma_m`` per epoch, plus
* a first-order Gauss-Markov bias of stationary ``bias_sigma_m`` and correlation time ``bias_tau_s``,
  advanced with the exact discretisation b' = b*exp(-dt/tau) + sigma*sqrt(1-exp(-2 dt/tau))*N(0,1)
  and started from its stationary distribution, so any epoch rate gives the same statistics;
* multipath jumps (a Poisson process of ``multipath_rate_hz``): an offset of 10-30 m in a random
  direction for 0.4-2 s; a new jump during one replaces it;
* dropouts (a Poisson process of ``dropout_rate_hz``) of 2-10 s, during which the receiver sends
  no-fix sentences (RMC status V, GGA quality 0, empty position fields); ``scheduled_dropouts_s``
  adds dropouts at given (start, end) sim times, for tests that need one at a known moment.

The combined per-axis sigma s = sqrt(white^2 + bias^2) gives CEP = sqrt(2 ln 2) * s = 1.1774 * s
(the u-blox NEO-6M datasheet: 2.5 m CEP, 2.0 m with SBAS). Each receiver draws from its own
``random.Random`` streams derived from its seed (noise, events), so the same seed gives the same
bytes, and turning the event rates off does not change the noise sequence.
"""

from __future__ import annotations

import dataclasses
import math
import random
from collections import deque
from collections.abc import Iterable
from dataclasses import dataclass
from datetime import UTC, datetime, timedelta

from companion.nav.geo import LocalFrame
from sitl.rtk import RTK_ERROR_MODELS, CarrierSolution, RtkEngine
from sitl.uart_wire import misread
from sitl.ublox_sim import NAV_PVT, SimUbloxConfig, UbloxIdentity, UbxSplitter, ubx_epoch

__all__ = [
    "CEP_PER_SIGMA",
    "GPS_MODELS",
    "FixRecord",
    "GpsErrorModel",
    "GpsModelSpec",
    "GpsReceiver",
    "MultipathEvent",
    "GPS_PROTOCOLS",
    "format_gga",
    "format_rmc",
    "format_ubx_epoch",
    "gps_error_stats",
    "nmea_sentence",
    "time_field",
]

CEP_PER_SIGMA = math.sqrt(2.0 * math.log(2.0))  # 1.1774: median radius of a circular 2-D Gaussian
KNOT_MPS = 1852.0 / 3600.0
DEFAULT_START_UTC = datetime(2024, 6, 1, 12, 0, 0, tzinfo=UTC)
_EPS_S = 1e-6  # tolerance for comparing sim times with epoch and delivery times
_CS_PER_DAY = 8_640_000
_MS_PER_WEEK = 604_800_000
GPS_EPOCH = datetime(1980, 1, 6, tzinfo=UTC)
GPS_UTC_LEAP_S = 18
GPS_PROTOCOLS = ("nmea", "ubx")
RTK_BASE_STATION_ID = 1  # the simulated base's RTCM station id (sitl.rtcm_base), in GGA field 14


@dataclass(frozen=True, slots=True)
class GpsModelSpec:
    """Parameters of one receiver model. Use ``dataclasses.replace`` to derive variants in tests."""

    name: str
    white_sigma_m: float
    """Per-axis white noise, each epoch."""
    bias_sigma_m: float
    """Per-axis stationary sigma of the Gauss-Markov bias."""
    bias_tau_s: float
    """Correlation time of the bias."""
    vel_sigma_mps: float
    """Per-axis white noise on the velocity the speed and course are computed from."""
    alt_sigma_m: float
    fix_quality: int
    """GGA quality reported with a fix: 1 GPS, 2 SBAS, 4 RTK fixed."""
    hdop: float
    hdop_sigma: float
    sats_min: int
    sats_max: int
    minute_decimals: int
    """Decimals of the minutes in NMEA lat/lon: 5 on the NEO-6M, 7 for cm-level receivers."""
    latency_s: float = 0.1
    """From the epoch (measurement time) to the sentences on the serial line."""
    multipath_rate_hz: float = 0.0
    multipath_min_m: float = 10.0
    multipath_max_m: float = 30.0
    multipath_min_s: float = 0.4
    multipath_max_s: float = 2.0
    dropout_rate_hz: float = 0.0
    dropout_min_s: float = 2.0
    dropout_max_s: float = 10.0
    scheduled_dropouts_s: tuple[tuple[float, float], ...] = ()
    """(start_s, end_s) of dropouts at fixed sim times, besides the random ones (they draw no random number)."""

    def __post_init__(self) -> None:
        for name in ("white_sigma_m", "bias_sigma_m", "vel_sigma_mps", "alt_sigma_m", "latency_s"):
            if not getattr(self, name) >= 0.0:
                raise ValueError(f"{name} must be >= 0: {getattr(self, name)}")
        if not self.bias_tau_s > 0.0:
            raise ValueError(f"bias_tau_s must be > 0: {self.bias_tau_s}")
        if not (self.multipath_rate_hz >= 0.0 and self.dropout_rate_hz >= 0.0):
            raise ValueError("event rates must be >= 0")
        if any(not 0.0 <= start < end for start, end in self.scheduled_dropouts_s):
            raise ValueError(f"scheduled dropouts need 0 <= start < end: {self.scheduled_dropouts_s}")
        if not 0 <= self.sats_min <= self.sats_max <= 99:
            raise ValueError(f"bad satellite range {self.sats_min}..{self.sats_max}")
        if not 1 <= self.minute_decimals <= 9:
            raise ValueError(f"minute_decimals must be 1..9: {self.minute_decimals}")

    @property
    def sigma_m(self) -> float:
        """Combined per-axis sigma of the steady error (white and bias)."""
        return math.hypot(self.white_sigma_m, self.bias_sigma_m)

    @property
    def nominal_cep_m(self) -> float:
        """CEP (median horizontal error) of the steady error, without multipath."""
        return CEP_PER_SIGMA * self.sigma_m


GPS_MODELS: dict[str, GpsModelSpec] = {
    "neo6m": GpsModelSpec(
        name="neo6m",
        white_sigma_m=0.7,
        bias_sigma_m=2.0,
        bias_tau_s=120.0,
        vel_sigma_mps=0.1,
        alt_sigma_m=3.0,
        fix_quality=1,
        hdop=1.2,
        hdop_sigma=0.08,
        sats_min=6,
        sats_max=10,
        minute_decimals=5,
        multipath_rate_hz=1.0 / 300.0,
        dropout_rate_hz=1.0 / 600.0,
    ),
    "neo6m-sbas": GpsModelSpec(
        name="neo6m-sbas",
        white_sigma_m=0.56,
        bias_sigma_m=1.6,
        bias_tau_s=120.0,
        vel_sigma_mps=0.1,
        alt_sigma_m=2.5,
        fix_quality=2,
        hdop=1.1,
        hdop_sigma=0.08,
        sats_min=7,
        sats_max=11,
        minute_decimals=5,
        multipath_rate_hz=1.0 / 300.0,
        dropout_rate_hz=1.0 / 600.0,
    ),
    "rtk": GpsModelSpec(
        name="rtk",
        white_sigma_m=0.012,
        bias_sigma_m=0.012,
        bias_tau_s=30.0,
        vel_sigma_mps=0.02,
        alt_sigma_m=0.03,
        fix_quality=4,
        hdop=0.7,
        hdop_sigma=0.05,
        sats_min=14,
        sats_max=20,
        minute_decimals=7,
    ),
    "perfect": GpsModelSpec(
        name="perfect",
        white_sigma_m=0.0,
        bias_sigma_m=0.0,
        bias_tau_s=1.0,
        vel_sigma_mps=0.0,
        alt_sigma_m=0.0,
        fix_quality=4,  # RTK fixed, the nearest real solution: the estimator weights it by GPS_POS_SIGMA alone
        hdop=0.8,
        hdop_sigma=0.0,
        sats_min=12,
        sats_max=12,
        minute_decimals=7,
    ),
}


@dataclass(frozen=True, slots=True)
class FixRecord:
    """Truth and measurement of one epoch, for reports. Measured values are those sent in NMEA."""

    epoch_t_s: float
    valid: bool
    meas_lat_deg: float | None
    meas_lon_deg: float | None
    true_lat_deg: float
    true_lon_deg: float
    horizontal_error_m: float
    """Distance measured-true in the receiver's local frame; NaN without a fix."""
    multipath: bool
    """A multipath jump was active at this epoch."""


@dataclass(frozen=True, slots=True)
class MultipathEvent:
    """One multipath jump: the horizontal offset (east_m, north_m) added from start_t_s for duration_s."""

    start_t_s: float
    duration_s: float
    east_m: float
    north_m: float


def gps_error_stats(fixes: Iterable[FixRecord]) -> tuple[float, float]:
    """(rms_m, cep_m) of the horizontal error of the valid fixes; CEP is the median. NaN if none."""
    errors = sorted(f.horizontal_error_m for f in fixes if f.valid)
    n = len(errors)
    if n == 0:
        return math.nan, math.nan
    rms_m = math.sqrt(math.fsum(e * e for e in errors) / n)
    mid = n // 2
    cep_m = errors[mid] if n % 2 else 0.5 * (errors[mid - 1] + errors[mid])
    return rms_m, cep_m


class GpsErrorModel:
    """Steady horizontal error (white noise plus Gauss-Markov bias per axis), without events.

    Public so tests can check the statistics over long runs without formatting NMEA:
    ``advance(dt_s)`` moves the bias ``dt_s`` forward (exact discretisation) and returns a new
    (east_m, north_m) error sample; ``bias_e_m``/``bias_n_m`` are the current bias.
    """

    __slots__ = ("_rng", "_white", "_sigma", "_tau", "_dt_s", "_phi", "_drive", "bias_e_m", "bias_n_m")

    def __init__(self, spec: GpsModelSpec, rng: random.Random) -> None:
        self._rng = rng
        self._white = spec.white_sigma_m
        self._sigma = spec.bias_sigma_m
        self._tau = spec.bias_tau_s
        self._dt_s = -1.0
        self._phi = 0.0
        self._drive = 0.0
        gauss = rng.gauss
        self.bias_e_m = gauss(0.0, self._sigma) if self._sigma > 0.0 else 0.0
        self.bias_n_m = gauss(0.0, self._sigma) if self._sigma > 0.0 else 0.0

    def advance(self, dt_s: float) -> tuple[float, float]:
        """Move the bias dt_s forward and return this epoch's (east_m, north_m) error (bias + white)."""
        if dt_s != self._dt_s:  # cache: the receiver always advances by one epoch period
            self._dt_s = dt_s
            self._phi = math.exp(-dt_s / self._tau)
            self._drive = self._sigma * math.sqrt(max(0.0, 1.0 - self._phi * self._phi))
        gauss = self._rng.gauss
        if self._sigma > 0.0 and dt_s > 0.0:
            phi, drive = self._phi, self._drive
            self.bias_e_m = self.bias_e_m * phi + drive * gauss(0.0, 1.0)
            self.bias_n_m = self.bias_n_m * phi + drive * gauss(0.0, 1.0)
        white = self._white
        if white > 0.0:
            return self.bias_e_m + white * gauss(0.0, 1.0), self.bias_n_m + white * gauss(0.0, 1.0)
        return self.bias_e_m, self.bias_n_m


def nmea_sentence(body: str) -> bytes:
    """'GPGGA,...' -> b'$GPGGA,...*hh\\r\\n' with its checksum (XOR of the body's bytes)."""
    raw = body.encode("ascii")
    check = 0
    for byte in raw:
        check ^= byte
    return b"$" + raw + b"*%02X\r\n" % check


def time_field(cs_of_day: int) -> str:
    """Centiseconds of the UTC day -> the NMEA time field 'hhmmss.ss'."""
    hh, rem = divmod(cs_of_day, 360_000)
    mm, rem = divmod(rem, 6_000)
    ss, cc = divmod(rem, 100)
    return f"{hh:02d}{mm:02d}{ss:02d}.{cc:02d}"


def _angle_fields(value_deg: float, deg_digits: int, decimals: int, pos: str, neg: str) -> tuple[str, float]:
    """Signed degrees -> ('ddmm.mmmmm,N', the quantised degrees that string stands for)."""
    scale = 10**decimals
    units = round(abs(value_deg) * 60.0 * scale)  # integer units of 10^-decimals minutes: no 60.0 carry
    deg, rem = divmod(units, 60 * scale)
    minutes, frac = divmod(rem, scale)
    hemi = neg if value_deg < 0.0 and units else pos
    text = f"{deg:0{deg_digits}d}{minutes:02d}.{frac:0{decimals}d},{hemi}"
    quantised = units / (60.0 * scale)
    return text, -quantised if hemi == neg else quantised


def format_rmc(
    time_hhmmss: str,
    date_ddmmyy: str,
    lat_lon_fields: tuple[str, str] | None,
    speed_mps: float,
    course_deg: float,
    talker: str = "GP",
) -> bytes:
    """RMC as a u-blox NEO-6M sends it (NMEA 2.3, with mode); ``lat_lon_fields`` None -> status V.

    :param time_hhmmss: UTC time field, 'hhmmss.ss' (see ``time_field``).
    :param lat_lon_fields: ('ddmm.mmmmm,N', 'dddmm.mmmmm,E') as from the receiver's formatter.
    """
    if lat_lon_fields is None:
        return nmea_sentence(f"{talker}RMC,{time_hhmmss},V,,,,,,,{date_ddmmyy},,,N")
    course = round(course_deg % 360.0, 2)
    if course >= 360.0:
        course = 0.0
    lat, lon = lat_lon_fields
    return nmea_sentence(
        f"{talker}RMC,{time_hhmmss},A,{lat},{lon},{speed_mps / KNOT_MPS:.3f},{course:.2f},{date_ddmmyy},,,A"
    )


def format_gga(
    time_hhmmss: str,
    lat_lon_fields: tuple[str, str] | None,
    quality: int,
    num_sats: int,
    hdop: float,
    alt_m: float,
    geoid_sep_m: float = 0.0,
    talker: str = "GP",
    diff_age_s: float | None = None,
    diff_station: int | None = None,
) -> bytes:
    """GGA as a u-blox NEO-6M sends it; ``lat_lon_fields`` None -> quality 0 and empty position.

    ``diff_age_s`` and ``diff_station`` fill the age of the differential corrections and the base's id
    (fields 13 and 14), as an RTK receiver does while it uses corrections."""
    if lat_lon_fields is None:
        return nmea_sentence(f"{talker}GGA,{time_hhmmss},,,,,0,{num_sats:02d},99.99,,,,,,")
    lat, lon = lat_lon_fields
    age = f"{diff_age_s:.1f}" if diff_age_s is not None else ""
    station = f"{diff_station:04d}" if diff_station is not None else ""
    return nmea_sentence(
        f"{talker}GGA,{time_hhmmss},{lat},{lon},{quality},{num_sats:02d},{hdop:.2f},{alt_m:.1f},M,{geoid_sep_m:.1f},M,"
        f"{age},{station}"
    )


def format_ubx_epoch(itow_ms: int, pos_deg: tuple[float, float] | None, alt_m: float, vel_e_mps: float,
                     vel_n_mps: float, num_sats: int, hdop: float, diff: bool = False) -> bytes:
    """One epoch as a NEO-6M sends it in UBX (it has no NAV-PVT): NAV-SOL, NAV-POSLLH, NAV-VELNED, NAV-DOP.

    ``pos_deg`` None is an epoch without a fix (gpsFix 0, position 0/0 with a huge hAcc).
    """
    from pyubx2 import GET, UBXMessage  # only the UBX receiver needs it

    fix = pos_deg is not None
    lat, lon = pos_deg if fix else (0.0, 0.0)
    speed_mps = math.hypot(vel_e_mps, vel_n_mps)
    heading_deg = math.degrees(math.atan2(vel_e_mps, vel_n_mps)) % 360.0
    hacc_mm = round(hdop * 2500) if fix else 4_294_967  # ~ CEP-ish scale; 4 km when there is no fix
    msgs = (
        UBXMessage("NAV", "NAV-SOL", GET, iTOW=itow_ms, gpsFix=3 if fix else 0, gpsfixOK=int(fix),
                   diffSoln=int(diff and fix), numSV=num_sats, pDOP=min(99.99, hdop * 1.6)),
        UBXMessage("NAV", "NAV-POSLLH", GET, iTOW=itow_ms, lon=lon, lat=lat, height=round(alt_m * 1000),
                   hMSL=round(alt_m * 1000), hAcc=hacc_mm, vAcc=hacc_mm * 2),
        UBXMessage("NAV", "NAV-VELNED", GET, iTOW=itow_ms, velN=round(vel_n_mps * 100),
                   velE=round(vel_e_mps * 100), velD=0, speed=round(speed_mps * 100), gSpeed=round(speed_mps * 100),
                   heading=heading_deg if fix else 0.0, sAcc=10, cAcc=1.0),
        UBXMessage("NAV", "NAV-DOP", GET, iTOW=itow_ms, hDOP=min(99.99, hdop), pDOP=min(99.99, hdop * 1.6)),
    )
    return b"".join(m.serialize() for m in msgs)


class GpsReceiver:
    """One simulated receiver: call ``step`` with the truth at each physics step, get serial bytes back.

    :param model: a key of ``GPS_MODELS`` or a ``GpsModelSpec``.
    :param seed: seeds every random stream of this receiver.
    :param rate_hz: measurement rate, 1 to 5 Hz (the NEO-6M's range); epochs are at exact multiples
        of 1/rate_hz of sim time.
    :param start_utc: UTC at sim time 0 (naive datetimes are taken as UTC); default 2024-06-01 12:00.
    :param origin_lat_deg: origin of the local frame used to turn metres of error into degrees.
    :param rtk: the ZED-F9P's RTK engine (``sitl.rtk``): the solution, its error and GGA quality
        follow the RTCM3 corrections written to the port (``receive``). None: the model's own
        error and quality at every epoch (for the ``rtk`` model: RTK fixed whatever arrives, the
        old receiver, kept for rigs that need a steady receiver and have no base station).
    :param ublox: the u-blox model this receiver answers UBX configuration as (``sitl.ublox_sim``:
        ``NEO_6M``, ``ZED_F9P``); its output then follows that configuration. None: UBX written to
        the port is not heard (a receiver set up by hand with its UBX input off), as before.
    :param factory_start: with ``ublox``, start at the factory defaults (1 Hz, NMEA) rather than as
        ``rate_hz`` and ``protocol`` say.
    """

    def __init__(
        self,
        model: str | GpsModelSpec,
        seed: int,
        rate_hz: float = 5.0,
        start_utc: datetime | None = None,
        *,
        origin_lat_deg: float,
        origin_lon_deg: float,
        protocol: str = "nmea",
        rtk: RtkEngine | None = None,
        ublox: UbloxIdentity | None = None,
        factory_start: bool = False,
    ) -> None:
        if protocol not in GPS_PROTOCOLS:
            raise ValueError(f"unknown GPS protocol {protocol!r}; known: {', '.join(GPS_PROTOCOLS)}")
        self.protocol = protocol
        if isinstance(model, str):
            if model not in GPS_MODELS:
                raise ValueError(f"unknown GPS model {model!r}; known: {sorted(GPS_MODELS)}")
            model = GPS_MODELS[model]
        if not 1.0 <= rate_hz <= 5.0:
            raise ValueError(f"GPS rate must be 1..5 Hz: {rate_hz}")
        self.spec = model
        self.ublox: SimUbloxConfig | None = None
        if ublox is not None:
            self.ublox = SimUbloxConfig.factory(ublox) if factory_start else \
                SimUbloxConfig.by_hand(ublox, rate_hz, protocol)
            rate_hz = self.ublox.rate_hz
        self._splitter = UbxSplitter()  # UBX written to the port, cut from the RTCM3
        self._answers: list[bytes] = []  # the receiver's answers to configuration, due at the next step
        self.line_baud: int | None = None  # the companion's port's baud, when the rig models it (None: any)
        self.baud_mismatch_bytes = 0  # bytes sent either way at another baud than the receiver's (misread)
        self.framing_errors = 0  # of the bytes read at the wrong baud, those with a low stop bit (sitl.uart_wire)
        self._wire_rng = random.Random(f"gps-wire-{seed}")
        self._ublox_changes = 0
        self.rate_hz = float(rate_hz)
        self.period_s = 1.0 / self.rate_hz
        self.latency_s = model.latency_s
        self.frame = LocalFrame(origin_lat_deg, origin_lon_deg)
        start = start_utc if start_utc is not None else DEFAULT_START_UTC
        start = start.replace(tzinfo=UTC) if start.tzinfo is None else start.astimezone(UTC)
        self._start_date = start.date()
        midnight = datetime(start.year, start.month, start.day, tzinfo=UTC)
        self._start_cs = round((start - midnight).total_seconds() * 100.0)
        self._start_gps_ms = round(((start - GPS_EPOCH).total_seconds() + GPS_UTC_LEAP_S) * 1000.0)
        self._date_day = -1
        self._date_text = ""

        self._rng = random.Random(f"gps-noise-{seed}")
        self._event_rng = random.Random(f"gps-events-{seed}")
        self.error_model = GpsErrorModel(model, self._rng)
        self._sats = self._rng.randint(model.sats_min, model.sats_max)

        self._started = False
        self._next_k = 0  # index of the next epoch to sample
        self._next_epoch_t_s = math.inf
        self._last_epoch_t_s: float | None = None
        self._queue: deque[tuple[float, bytes]] = deque()
        self.fixes: list[FixRecord] = []
        self.multipath_events: list[MultipathEvent] = []
        self.dropout_events: list[tuple[float, float]] = []
        """(start_t_s, end_t_s) of each dropout."""
        self._mp_next_t_s = math.inf
        self._mp_end_t_s = -math.inf
        self._mp_e_m = 0.0
        self._mp_n_m = 0.0
        self._drop_next_t_s = math.inf
        self._drop_end_t_s = -math.inf
        self.rtk = rtk
        self._solution_errors: dict[CarrierSolution, GpsErrorModel] = {}
        if rtk is not None:  # FIXED is the model's own error (the rtk figures); the others their own streams
            for solution in (CarrierSolution.FLOAT, CarrierSolution.NONE):
                err = RTK_ERROR_MODELS[solution]
                spec = dataclasses.replace(model, white_sigma_m=err.white_sigma_m, bias_sigma_m=err.bias_sigma_m,
                                           bias_tau_s=err.bias_tau_s)
                self._solution_errors[solution] = GpsErrorModel(spec, random.Random(f"gps-{solution.name}-{seed}"))

    def receive(self, data: bytes, t_s: float) -> None:
        """Bytes written to the receiver's port (UBX configuration, RTCM3 corrections), arriving at ``t_s``."""
        if not data:
            return
        cfg = self.ublox
        if cfg is not None and self.line_baud is not None and self.line_baud != cfg.baud:
            data = self._misread(data, self.line_baud, cfg.baud)  # what the receiver's UART makes of it
        frames, other = self._splitter.feed(data)
        if cfg is not None:
            for frame in frames:
                answer = cfg.handle(frame)
                if answer:
                    self._answers.append(answer)
            if cfg.changes != self._ublox_changes:
                self._ublox_changes = cfg.changes
                self._reschedule(cfg.rate_hz, t_s)
        if self.rtk is not None and other and (cfg is None or cfg.rtcm_in):
            self.rtk.receive(other, t_s)

    def power_cycle(self, t_s: float) -> None:
        """The receiver alone loses power and comes back at ``t_s``: a u-blox model is at its factory defaults
        again (its settings were in RAM), or at what CFG-CFG saved to its flash."""
        if self.ublox is not None:
            self.ublox = self.ublox.after_power_cycle()
            self._ublox_changes = 0
            self._reschedule(self.ublox.rate_hz, t_s)

    def _reschedule(self, rate_hz: float, t_s: float) -> None:
        """A new measurement rate from the next multiple of its period after ``t_s``."""
        if rate_hz == self.rate_hz:
            return
        self.rate_hz = rate_hz
        self.period_s = 1.0 / rate_hz
        if self._started:
            self._next_k = math.floor(t_s * rate_hz + 1e-6) + 1
            self._next_epoch_t_s = self._next_k / rate_hz

    def step(
        self, t_s: float, lat_deg: float, lon_deg: float, alt_m: float, vel_e_mps: float, vel_n_mps: float
    ) -> bytes:
        """Sample the epochs in (previous t_s, t_s] with this truth; return the bytes due by t_s."""
        if not self._started:
            self._start(t_s)
        if self._next_epoch_t_s <= t_s + _EPS_S:
            rate_hz = self.rate_hz
            k = self._next_k
            epoch_t_s = self._next_epoch_t_s
            while epoch_t_s <= t_s + _EPS_S:
                self._sample(epoch_t_s, lat_deg, lon_deg, alt_m, vel_e_mps, vel_n_mps)
                k += 1
                epoch_t_s = k / rate_hz
            self._next_k = k
            self._next_epoch_t_s = epoch_t_s
        queue = self._queue
        answers = b""
        if self._answers:
            answers = b"".join(self._answers)
            self._answers.clear()
        out = [answers]
        while queue and queue[0][0] <= t_s + _EPS_S:
            out.append(queue.popleft()[1])
        return self._on_the_wire(b"".join(out))

    def _on_the_wire(self, data: bytes) -> bytes:
        """This step's bytes as the companion's port receives them: misread by its UART when its baud
        (``line_baud``, if the rig sets it) is not the receiver's; then a CFG-PRT just acknowledged takes
        effect."""
        cfg = self.ublox
        if cfg is None:
            return data
        if data and self.line_baud is not None and self.line_baud != cfg.baud:
            data = self._misread(data, cfg.baud, self.line_baud)
        if cfg.pending_baud is not None:  # the ACK went out at the old baud; now the UART switches
            cfg.baud, cfg.pending_baud = cfg.pending_baud, None
        return data

    def _misread(self, data: bytes, tx_baud: int, rx_baud: int) -> bytes:
        """``data`` sent at ``tx_baud`` as a UART at ``rx_baud`` reads it (``sitl.uart_wire``), counted."""
        self.baud_mismatch_bytes += len(data)
        wire = misread(data, tx_baud, rx_baud, self._wire_rng)
        self.framing_errors += wire.framing_errors
        return wire.data

    def _start(self, t_s: float) -> None:
        """First step: the first epoch is the first multiple of the period at or after t_s."""
        k = math.ceil(t_s * self.rate_hz - 1e-6)
        self._started = True
        self._next_k = k
        self._next_epoch_t_s = first = k / self.rate_hz
        ev = self._event_rng
        if self.spec.multipath_rate_hz > 0.0:
            self._mp_next_t_s = first + ev.expovariate(self.spec.multipath_rate_hz)
        if self.spec.dropout_rate_hz > 0.0:
            self._drop_next_t_s = first + ev.expovariate(self.spec.dropout_rate_hz)

    def _events(self, epoch_t_s: float) -> tuple[bool, bool]:
        """Advance the multipath and dropout processes to this epoch: (multipath active, dropped)."""
        spec = self.spec
        ev = self._event_rng
        while self._mp_next_t_s <= epoch_t_s:
            start = self._mp_next_t_s
            dist_m = ev.uniform(spec.multipath_min_m, spec.multipath_max_m)
            direction = ev.uniform(0.0, 2.0 * math.pi)
            duration_s = ev.uniform(spec.multipath_min_s, spec.multipath_max_s)
            self._mp_e_m = dist_m * math.sin(direction)
            self._mp_n_m = dist_m * math.cos(direction)
            self._mp_end_t_s = start + duration_s
            self.multipath_events.append(MultipathEvent(start, duration_s, self._mp_e_m, self._mp_n_m))
            self._mp_next_t_s = start + ev.expovariate(spec.multipath_rate_hz)
        while self._drop_next_t_s <= epoch_t_s:
            start = self._drop_next_t_s
            end = start + ev.uniform(spec.dropout_min_s, spec.dropout_max_s)
            self._drop_end_t_s = max(self._drop_end_t_s, end)
            self.dropout_events.append((start, end))
            self._drop_next_t_s = start + ev.expovariate(spec.dropout_rate_hz)
        scheduled = any(start <= epoch_t_s < end for start, end in spec.scheduled_dropouts_s)
        return epoch_t_s < self._mp_end_t_s, scheduled or epoch_t_s < self._drop_end_t_s

    def _date(self, day: int) -> str:
        if day != self._date_day:
            self._date_day = day
            self._date_text = (self._start_date + timedelta(days=day)).strftime("%d%m%y")
        return self._date_text

    def _sample(
        self,
        epoch_t_s: float,
        lat_deg: float,
        lon_deg: float,
        alt_m: float,
        vel_e_mps: float,
        vel_n_mps: float,
    ) -> None:
        spec = self.spec
        rng = self._rng
        gauss = rng.gauss
        last = self._last_epoch_t_s
        dt_s = self.period_s if last is None else epoch_t_s - last
        err_e_m, err_n_m = self.error_model.advance(dt_s)
        self._last_epoch_t_s = epoch_t_s
        quality = spec.fix_quality
        diff_age_s: float | None = None
        if self.rtk is not None:
            other = {solution: model.advance(dt_s) for solution, model in self._solution_errors.items()}
            gps_tow_ms = (self._start_gps_ms + round(epoch_t_s * 1000.0)) % _MS_PER_WEEK
            solution = self.rtk.solution(epoch_t_s, gps_tow_ms)
            quality = solution.gga_quality
            if solution is not CarrierSolution.FIXED:
                err_e_m, err_n_m = other[solution]
            if solution is not CarrierSolution.NONE:
                diff_age_s = self.rtk.age_s(epoch_t_s, gps_tow_ms)
        multipath, dropped = self._events(epoch_t_s)
        if rng.random() < 0.01:  # a satellite rises or sets now and then
            self._sats = min(spec.sats_max, max(spec.sats_min, self._sats + rng.choice((-1, 1))))

        cs = self._start_cs + round(epoch_t_s * 100.0)
        day, cs_of_day = divmod(cs, _CS_PER_DAY)
        date = self._date(day)
        time = time_field(cs_of_day)
        # Draw all noise before branching, so dropouts do not shift the noise sequence.
        vel_sigma = spec.vel_sigma_mps
        if vel_sigma > 0.0:
            vel_e_mps += gauss(0.0, vel_sigma)
            vel_n_mps += gauss(0.0, vel_sigma)
        meas_alt_m = alt_m + gauss(0.0, spec.alt_sigma_m) if spec.alt_sigma_m > 0.0 else alt_m
        hdop = spec.hdop + gauss(0.0, spec.hdop_sigma) if spec.hdop_sigma > 0.0 else spec.hdop
        itow_ms = (self._start_gps_ms + round(epoch_t_s * 1000.0)) % _MS_PER_WEEK
        if dropped:
            # A scheduled dropout draws nothing: the random events after it stay those of the seed.
            num_sats = self._event_rng.randint(0, 3) if epoch_t_s < self._drop_end_t_s else 0
            if self.ublox is not None:
                data = self._configured(itow_ms, time, date, None, None, alt_m, 0.0, 0.0, num_sats, 99.9, 0, None)
                self.fixes.append(FixRecord(epoch_t_s, False, None, None, lat_deg, lon_deg, math.nan, multipath))
                self._queue.append((epoch_t_s + self.latency_s, data))
                return
            if self.protocol == "ubx":
                data = ubx_epoch({NAV_PVT}, itow_ms, None, alt_m, 0.0, 0.0, num_sats, 99.9, 0) \
                    if self.rtk is not None else format_ubx_epoch(itow_ms, None, alt_m, 0.0, 0.0, num_sats, 99.9)
                self.fixes.append(FixRecord(epoch_t_s, False, None, None, lat_deg, lon_deg, math.nan, multipath))
                self._queue.append((epoch_t_s + self.latency_s, data))
                return
            data = format_rmc(time, date, None, 0.0, 0.0) + format_gga(time, None, 0, num_sats, 0.0, 0.0)
            self.fixes.append(FixRecord(epoch_t_s, False, None, None, lat_deg, lon_deg, math.nan, multipath))
            self._queue.append((epoch_t_s + self.latency_s, data))
            return

        frame = self.frame
        true_e_m, true_n_m = frame.to_en(lat_deg, lon_deg)
        if multipath:
            err_e_m += self._mp_e_m
            err_n_m += self._mp_n_m
        meas_lat, meas_lon = frame.to_ll(true_e_m + err_e_m, true_n_m + err_n_m)
        if self.ublox is not None and self.ublox.ubx_out:
            q_lat, q_lon = round(meas_lat * 1e7) / 1e7, round(meas_lon * 1e7) / 1e7  # UBX: 1e-7 degree
            q_e_m, q_n_m = frame.to_en(q_lat, q_lon)
            error_m = math.hypot(q_e_m - true_e_m, q_n_m - true_n_m)
            fields = None
            if self.ublox.nmea_out:
                decimals = spec.minute_decimals
                fields = (_angle_fields(meas_lat, 2, decimals, "N", "S")[0],
                          _angle_fields(meas_lon, 3, decimals, "E", "W")[0])
            data = self._configured(itow_ms, time, date, (q_lat, q_lon), fields, meas_alt_m, vel_e_mps, vel_n_mps,
                                    self._sats, max(0.5, hdop), quality, diff_age_s)
            self.fixes.append(FixRecord(epoch_t_s, True, q_lat, q_lon, lat_deg, lon_deg, error_m, multipath))
            self._queue.append((epoch_t_s + self.latency_s, data))
            return
        if self.protocol == "ubx" and self.ublox is None:
            q_lat, q_lon = round(meas_lat * 1e7) / 1e7, round(meas_lon * 1e7) / 1e7  # UBX: 1e-7 degree
            q_e_m, q_n_m = frame.to_en(q_lat, q_lon)
            error_m = math.hypot(q_e_m - true_e_m, q_n_m - true_n_m)
            if self.rtk is not None:  # the ZED-F9P: NAV-PVT, its carrSoln the RTK solution of this epoch
                data = ubx_epoch({NAV_PVT}, itow_ms, (q_lat, q_lon), meas_alt_m, vel_e_mps, vel_n_mps, self._sats,
                                 max(0.5, hdop), quality)
            else:
                data = format_ubx_epoch(itow_ms, (q_lat, q_lon), meas_alt_m, vel_e_mps, vel_n_mps, self._sats,
                                        max(0.5, hdop), diff=quality in (2, 4, 5))
            self.fixes.append(FixRecord(epoch_t_s, True, q_lat, q_lon, lat_deg, lon_deg, error_m, multipath))
            self._queue.append((epoch_t_s + self.latency_s, data))
            return
        decimals = spec.minute_decimals
        lat_text, q_lat = _angle_fields(meas_lat, 2, decimals, "N", "S")
        lon_text, q_lon = _angle_fields(meas_lon, 3, decimals, "E", "W")
        q_e_m, q_n_m = frame.to_en(q_lat, q_lon)
        error_m = math.hypot(q_e_m - true_e_m, q_n_m - true_n_m)
        speed_mps = math.hypot(vel_e_mps, vel_n_mps)
        course_deg = math.degrees(math.atan2(vel_e_mps, vel_n_mps))
        fields = (lat_text, lon_text)
        if self.ublox is not None:  # configured for NMEA only (or nothing at all)
            data = self._configured(itow_ms, time, date, None, fields, meas_alt_m, vel_e_mps, vel_n_mps, self._sats,
                                    max(0.5, hdop), quality, diff_age_s)
        else:
            data = format_rmc(time, date, fields, speed_mps, course_deg) + format_gga(
                time, fields, quality, self._sats, max(0.5, hdop), meas_alt_m, diff_age_s=diff_age_s,
                diff_station=None if diff_age_s is None else RTK_BASE_STATION_ID,
            )
        self.fixes.append(FixRecord(epoch_t_s, True, q_lat, q_lon, lat_deg, lon_deg, error_m, multipath))
        self._queue.append((epoch_t_s + self.latency_s, data))

    def _configured(self, itow_ms: int, time: str, date: str, pos_deg: tuple[float, float] | None,
                    fields: tuple[str, str] | None, alt_m: float, vel_e_mps: float, vel_n_mps: float, num_sats: int,
                    hdop: float, quality: int, diff_age_s: float | None) -> bytes:
        """One epoch as the u-blox model's configuration says: its UBX messages, then RMC and GGA when on
        (the other factory sentences, GLL/GSA/GSV/VTG, are not simulated)."""
        cfg = self.ublox
        assert cfg is not None
        fix = fields is not None or pos_deg is not None
        out = ubx_epoch(cfg.ubx_out, itow_ms, pos_deg if fix else None, alt_m, vel_e_mps, vel_n_mps, num_sats, hdop,
                        quality) if cfg.ubx_out else b""
        if "RMC" in cfg.nmea_out:
            out += format_rmc(time, date, fields, math.hypot(vel_e_mps, vel_n_mps),
                              math.degrees(math.atan2(vel_e_mps, vel_n_mps)))
        if "GGA" in cfg.nmea_out:
            out += format_gga(time, fields, quality if fields is not None else 0, num_sats, hdop, alt_m,
                              diff_age_s=diff_age_s, diff_station=None if diff_age_s is None else RTK_BASE_STATION_ID)
        return out
